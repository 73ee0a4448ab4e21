"""Where a training run writes: a fresh sibling folder, a lock, and the final swap into ``--out``.

A run never writes into ``OUT`` itself. It writes into ``OUT.unfinished`` (marked by
``UNFINISHED.json``, which :func:`check_finished` refuses with the command that resumes it) and,
when it has finished, swaps that folder with ``OUT`` in one step (weights, model, card and
``last.pt`` together), so a killed run leaves the previous ``OUT`` byte-identical.
:func:`output_lock` holds an exclusive ``flock`` on ``.OUT.lock`` (the owner's pid written
inside) for the whole run: a second process writing to the same ``OUT`` is refused with a line
naming the first. The kernel drops the lock when its process ends, even on SIGKILL, so the file
a killed run leaves behind never blocks; a run that ends removes it.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from collections.abc import Iterator
from pathlib import Path

from icndm_mpc._core.errors import ModelFileError, TrainingError
from icndm_mpc._core.io import replace_dir, write_json

__all__ = ["MARKER", "TRAINING_FILES", "begin", "check_finished", "output_lock", "promote",
           "staging_dir"]

#: The file that marks a folder as an unfinished training run.
MARKER = "UNFINISHED.json"
#: What a training run writes; other files of an existing ``OUT`` are carried into the new one.
TRAINING_FILES = ("weights.pt", "model.json", "card.json", "last.pt", "last.json", MARKER)


def staging_dir(out: str | os.PathLike) -> Path:
    """The sibling folder a run into ``out`` writes to: ``OUT.unfinished``."""
    out = Path(out).resolve()
    return out.with_name(out.name + ".unfinished")


def check_finished(path: Path) -> None:
    """Raise :class:`ModelFileError` when ``path`` is an unfinished training run's folder."""
    marker = path / MARKER
    if not marker.is_file():
        return
    try:
        info = json.loads(marker.read_text())
        resume = info["resume"]
    except (OSError, ValueError, KeyError, TypeError):
        resume = "the training command with --resume"
    raise ModelFileError(
        f"{path}: an unfinished training run (killed, failed or still running), not a model; "
        f"resume it with: {resume}"
    )


@contextlib.contextmanager
def output_lock(out: str | os.PathLike) -> Iterator[Path]:
    """Hold the exclusive lock of training output ``out`` (``.OUT.lock`` beside it).

    The lock is an ``flock`` on the file, which the kernel drops when its process ends (even on
    SIGKILL). The owner removes the file while still holding it, so a process that locked the
    removed file checks that its file is still the one at the path and otherwise tries again.

    Raises
    ------
    TrainingError
        When another process holds it (its pid in the message).
    """
    import fcntl  # POSIX; the toolkit targets Linux

    out = Path(out).resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    path = out.with_name(f".{out.name}.lock")
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            owner = os.pread(fd, 64, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise TrainingError(
                f"{out}: in use by another training run (pid {owner}, lock {path}); wait for it "
                "to end or choose another --out"
            ) from None
        try:
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)  # locked a file its owner had just removed: take the new one
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield path
    finally:
        path.unlink(missing_ok=True)
        os.close(fd)  # releases the flock


def _check_out(out: Path) -> None:
    """``out`` is absent, empty or a model folder (it is replaced as a whole at the end)."""
    if not out.exists():
        return
    if not out.is_dir():
        raise TrainingError(f"--out {out}: expected a folder, got a file")
    if any(out.iterdir()) and not (out / "model.json").is_file():
        raise TrainingError(f"--out {out}: holds files but no model.json; a run replaces the "
                            "whole folder, so expected an empty or a model folder")


def begin(out: Path, *, resume: bool, resume_command: str) -> Path:
    """Prepare the staging folder of a run into ``out``; return it.

    A fresh run starts an empty staging folder (a leftover one is discarded). ``resume`` continues
    the staging folder, or a copy of a finished ``out`` holding ``last.pt``.
    """
    out = Path(out).resolve()
    _check_out(out)
    stage = staging_dir(out)
    if resume:
        if not (stage / "last.pt").is_file() and (out / "last.pt").is_file():
            shutil.rmtree(stage, ignore_errors=True)
            shutil.copytree(out, stage)
        if not (stage / "last.pt").is_file():
            raise TrainingError(f"resume: expected {stage}/last.pt (or {out}/last.pt) from an "
                                "earlier run, found none")
    else:
        shutil.rmtree(stage, ignore_errors=True)
        stage.mkdir(parents=True)
    if not (resume and (stage / MARKER).is_file()):  # a resume keeps the run's own command
        write_json(stage / MARKER, {"out": str(out), "resume": resume_command,
                                    "pid": os.getpid()})
    return stage


def promote(stage: Path, out: Path) -> None:
    """Replace ``out`` by the finished staging folder ``stage`` (files of ``out`` that training
    does not write, e.g. a README, are carried over)."""
    out = Path(out).resolve()
    if out.is_dir():
        for item in out.iterdir():
            if item.name not in TRAINING_FILES and not (stage / item.name).exists():
                if item.is_dir():
                    shutil.copytree(item, stage / item.name)
                else:
                    shutil.copy2(item, stage / item.name)
    (stage / MARKER).unlink(missing_ok=True)
    replace_dir(stage, out)
