"""Small file helpers shared by every writer: atomic writes, one JSON policy, Markdown tables.

Every output of the toolkit goes through :func:`staged_outputs` (a group of files, all or
nothing, checked before the swap) or :func:`staged_dir` (a folder as a whole,
:func:`replace_dir`).

One policy for JSON: numpy scalars and arrays become Python numbers and lists, paths become
strings, dataclasses become dicts, non-finite floats become ``null`` (so every file the toolkit
writes is strict JSON), and anything else is a ``TypeError`` naming the type instead of a
silent ``repr``.
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import glob
import json
import math
import os
import shutil
import signal
import tempfile
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np

__all__ = ["REPORT_MARKER", "atomic_write", "atomic_write_npz", "atomic_write_text",
           "check_writable", "dumps_json", "finish_interrupted", "jsonable", "markdown_table",
           "owned_dir", "replace_dir", "report_dir", "staged_dir", "staged_outputs",
           "write_json"]

#: The file that marks a folder as a report of the toolkit (``track``, ``torque``, the tracking
#: scenarios): a later run may replace such a folder as a whole, never a folder without it.
REPORT_MARKER = ".icndm-report"


def atomic_write(path: str | os.PathLike, write: Callable[[IO[bytes]], Any],
                 check: Callable[[Path], Any] | None = None) -> None:
    """Call ``write(file)`` on a temporary binary file beside ``path``, then rename it over.

    ``check(temporary_path)``, when given, runs on the written file before the swap (it loads
    it back; an exception refuses it). A failed write leaves ``path`` as it was and no
    temporary file behind (:func:`staged_outputs`; an ``OSError`` becomes an
    :class:`~icndm_mpc._core.errors.OutputError` that says so). The file gets the permissions
    of a plain ``open(path, "w")``: ``0666`` less the user's umask.
    """
    with staged_outputs(path) as (tmp,):
        with open(tmp, "wb") as fh:
            write(fh)
        if check is not None:
            check(tmp)


@contextlib.contextmanager
def staged_outputs(*paths: str | os.PathLike) -> Iterator[tuple[Path, ...]]:
    """Write a group of output files all or nothing: the one write path of every command.

    Yields one temporary path per target (``.NAME.PID.XXXX.tmp`` in the target's folder, so
    the swap is a rename); the caller writes each (by path, or ``open(tmp, "wb")``) and checks
    what it wrote (loads it back) inside the ``with``. On a normal exit each file is synced,
    then all are renamed over their targets together: with more than one target a journal
    (``.FIRST.commit``) names the renames first, so that a kill between two renames is rolled
    forward by :func:`finish_interrupted` (which readers of a pair call) and never leaves a
    new file beside an old one. Catchable signals (SIGINT, SIGTERM, SIGHUP) wait until the
    renames are done.

    On any exception nothing is renamed, the temporaries are removed and the targets are left
    as they were; an ``OSError`` (full disk, read-only folder, a missing folder) is re-raised as
    :class:`~icndm_mpc._core.errors.OutputError`, one line that says so. Temporaries of killed
    processes (their pid gone) are removed by the next write of the same target.

    Example (the exported model and its card, a pair)::

        with staged_outputs(path, path.with_suffix(".json")) as (tmp_model, tmp_card):
            write_model(tmp_model)
            tmp_card.write_text(card)
            load_model(tmp_model)  # refuses a truncated file before anything is replaced
    """
    from icndm_mpc._core.errors import OutputError

    targets = [Path(p) for p in paths]
    temps: list[Path] = []
    try:
        for target in targets:
            _remove_stale(target)
            fd, tmp = tempfile.mkstemp(dir=target.parent,
                                       prefix=f".{target.name}.{os.getpid()}.", suffix=".tmp")
            temps.append(Path(tmp))
            if hasattr(os, "fchmod"):  # mkstemp makes 0600; a written file follows the umask
                os.fchmod(fd, 0o666 & ~_umask())
            os.close(fd)
        yield tuple(temps)
        for tmp in temps:
            _fsync(tmp)
        _commit(list(zip(temps, targets, strict=True)))
    except OSError as exc:
        if isinstance(exc, OutputError):
            raise
        names = ", ".join(t.name for t in targets)
        before = (f"the previous {names} left as {'they were' if len(targets) > 1 else 'it was'}"
                  if any(t.exists() for t in targets) else "nothing written")
        where = f": {exc.filename}" if exc.filename else ""
        raise OutputError(f"{targets[0]}: could not write {names} "
                          f"({exc.strerror or exc}{where}); {before}") from exc
    finally:
        for tmp in temps:
            tmp.unlink(missing_ok=True)


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _journal(first: Path) -> Path:
    return first.with_name(f".{first.name}.commit")


def _commit(pairs: list[tuple[Path, Path]]) -> None:
    """Rename each temporary over its target, journalled when there are several."""
    journal = _journal(pairs[0][1]) if len(pairs) > 1 else None
    if journal is not None:  # names only: the files share one folder per target
        text = json.dumps([[str(t), str(f)] for t, f in pairs])
        fd, tmp = tempfile.mkstemp(dir=journal.parent, prefix=journal.name, suffix=".tmp")
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, journal)
    with _signals_held():
        for tmp, target in pairs:
            os.replace(tmp, target)
        if journal is not None:
            journal.unlink(missing_ok=True)


def finish_interrupted(first: str | os.PathLike) -> None:
    """Complete a group write of :func:`staged_outputs` whose first target is ``first`` and
    that was killed between its renames (roll forward: every rename the journal names whose
    temporary is still there); nothing when none was interrupted. Readers of a pair (an
    exported model and its card, a dataset's ``.npz`` and ``.json``) call it before reading."""
    journal = _journal(Path(first))
    try:
        pairs = json.loads(journal.read_text())
    except (OSError, ValueError):
        return
    try:
        for tmp, target in pairs:
            if Path(tmp).exists():
                os.replace(tmp, target)
        journal.unlink(missing_ok=True)
    except OSError:  # a read-only folder: the reader reads what is there
        pass


@contextlib.contextmanager
def _signals_held() -> Iterator[None]:
    """SIGINT, SIGTERM and SIGHUP deferred for the block (where the platform can)."""
    if not hasattr(signal, "pthread_sigmask"):
        yield
        return
    held = {signal.SIGINT, signal.SIGTERM, signal.SIGHUP}
    old = signal.pthread_sigmask(signal.SIG_BLOCK, held)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _remove_stale(target: Path) -> None:
    """Remove temporaries of ``target`` left by processes that are gone (killed writers)."""
    try:
        leftovers = list(target.parent.glob(f".{glob.escape(target.name)}.*.tmp"))
    except OSError:
        return
    for tmp in leftovers:
        pid = tmp.name[len(target.name) + 2:].split(".", 1)[0]
        if pid.isdigit() and not _alive(int(pid)):
            tmp.unlink(missing_ok=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:  # someone else's process: alive
        return True
    return True


@contextlib.contextmanager
def staged_dir(out: str | os.PathLike,
               swap: Callable[[Path, Path], Any] | None = None) -> Iterator[Path]:
    """Write a folder output as a whole: yields a new folder beside ``out``
    (``.NAME.PID.XXXX.stage``) to write into; on a normal exit it takes the place of ``out``
    (:func:`replace_dir`, or ``swap(stage, out)``). On any exception the staging folder is
    removed and ``out`` is left as it was; an ``OSError`` (full disk, read-only folder) becomes
    one :class:`~icndm_mpc._core.errors.OutputError` naming ``out`` that says so.

    Example::

        with staged_dir(args.out) as stage:
            write_everything(stage)
    """
    from icndm_mpc._core.errors import OutputError

    out = Path(out)
    stage = None
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        stage = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.{os.getpid()}.",
                                      suffix=".stage"))
        yield stage
        (swap or replace_dir)(stage, out)
    except OSError as exc:
        cause = exc.__cause__ if isinstance(exc, OutputError) else exc
        reason = getattr(cause, "strerror", None) or " ".join(str(exc).split())
        before = "the previous folder left as it was" if out.exists() else "nothing written"
        raise OutputError(f"{out}: could not write it ({reason}); {before}") from exc
    finally:
        if stage is not None:
            shutil.rmtree(stage, ignore_errors=True)


def check_writable(out: str | os.PathLike) -> Path:
    """Check, before any work, that ``out`` can be written: its nearest existing ancestor is a
    folder in which a file can be created (and removed). Returns ``out`` as a path.

    Raises
    ------
    OutputError
        When an ancestor of ``out`` is a file, or the folder refuses a new file (read-only,
        full, no permission); nothing is written.
    """
    from icndm_mpc._core.errors import OutputError

    out = Path(out)
    base = out.parent
    while not base.exists() and base != base.parent:
        base = base.parent
    if not base.is_dir():
        raise OutputError(f"{out}: could not write it ({base} is a file, expected a folder); "
                          "nothing written")
    try:
        fd, probe = tempfile.mkstemp(dir=base, prefix=f".{out.name}.{os.getpid()}.",
                                     suffix=".tmp")
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise OutputError(f"{out}: could not write it ({exc.strerror or exc}: {base}); nothing "
                          "written") from exc
    return out


def owned_dir(out: str | os.PathLike, marker: str, command: str,
              force: bool | None = None) -> bool:
    """Whether ``command`` may replace the output folder ``out`` as a whole: it is absent,
    empty or a previous output of its own (it holds the file ``marker``).

    ``force`` ``None``: the command has no ``--force`` (a user's non-empty folder is refused);
    ``True``: a user's non-empty folder is taken (the function returns ``False``: the caller
    then replaces only the entries it writes and keeps the rest). The outputs are checked to be
    writable (:func:`check_writable`) before any work.

    Raises
    ------
    ConfigError
        When ``out`` is a file, or a non-empty folder without ``marker`` and not ``force``.
    OutputError
        When ``out`` cannot be written.
    """
    from icndm_mpc._core.errors import ConfigError

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out}: expected a folder (absent, empty or a previous "
                          f"{command} output), got a file")
    check_writable(out)
    if not out.exists() or (out / marker).is_file() or not any(out.iterdir()):
        return True
    if not force:
        raise ConfigError(
            f"--out {out}: expected an empty folder or a previous {command} output (marked "
            f"{marker}), got a folder of other files; {command} never deletes what it did not "
            "write: choose another folder"
            + (", or --force to replace only the files it writes" if force is False else ""))
    return False


@contextlib.contextmanager
def report_dir(out: str | os.PathLike, command: str) -> Iterator[Path]:
    """A report folder written as a whole: :func:`owned_dir` (a folder of the user's is
    refused, one of :data:`REPORT_MARKER` replaced), then :func:`staged_dir` with the marker
    in it. A failure or a kill leaves the previous report as it was."""
    owned_dir(out, REPORT_MARKER, command)
    with staged_dir(out) as stage:
        (stage / REPORT_MARKER).write_text(f"written by icndm-mpc {command}: a later run "
                                           "replaces this folder as a whole\n")
        yield stage


def replace_dir(stage: str | os.PathLike, out: str | os.PathLike) -> None:
    """Put the finished folder ``stage`` in the place of ``out`` (absent or a folder), as one
    step where the system can (Linux ``renameat2(RENAME_EXCHANGE)``), else two renames; the
    previous folder is removed afterwards. ``stage`` must be beside ``out`` (one file system).
    """
    stage, out = Path(stage), Path(out)
    if not out.exists():
        os.replace(stage, out)
        return
    with _signals_held():
        if not _exchange(stage, out):  # two renames: a kill between them leaves both folders
            old = out.with_name(f".{out.name}.replaced")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(out, old)
            os.replace(stage, out)
            stage = old
    shutil.rmtree(stage, ignore_errors=True)


def _exchange(a: Path, b: Path) -> bool:
    """Swap folders ``a`` and ``b`` in one step (Linux ``renameat2(RENAME_EXCHANGE)``)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    return renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0


def _umask() -> int:
    """The process's umask, read without changing it where the system tells it (Linux)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)  # elsewhere: set and restore (not atomic with other threads)
    os.umask(mask)
    return mask


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    data = text.encode()
    atomic_write(path, lambda fh: fh.write(data))


def atomic_write_npz(path: str | os.PathLike, **arrays: Any) -> None:
    """Write ``arrays`` as one ``.npz`` (``np.savez``) to ``path`` atomically."""
    atomic_write(path, lambda fh: np.savez(fh, **arrays))


def jsonable(obj: Any) -> Any:
    """``obj`` converted to plain JSON types under the package's one policy (module docstring)."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [jsonable(v) for v in obj]
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return jsonable(dataclasses.asdict(obj))
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return jsonable(obj.item())
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if obj is None or isinstance(obj, bool | int | float | str):
        return obj
    raise TypeError(f"JSON: expected numbers, strings, lists, dicts or arrays, got {type(obj)!r}")


def dumps_json(obj: Any, indent: int | None = 2, sort_keys: bool = False) -> str:
    """Strict JSON text of ``obj`` under the package's policy, with a trailing newline."""
    return json.dumps(jsonable(obj), indent=indent, sort_keys=sort_keys, allow_nan=False) + "\n"


def write_json(path: str | os.PathLike, obj: Any, indent: int | None = 2,
               sort_keys: bool = False) -> None:
    """Write ``obj`` as strict JSON to ``path`` atomically."""
    atomic_write_text(path, dumps_json(obj, indent=indent, sort_keys=sort_keys))


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A GitHub Markdown table; cells are ``str()``-ed, ``|`` inside a cell is escaped."""
    def cell(v: Any) -> str:
        return str(v).replace("|", "\\|")

    width = len(header)
    for i, row in enumerate(rows):
        if len(row) != width:
            raise ValueError(f"markdown_table: row {i} has {len(row)} cells, header has {width}")
    lines = ["| " + " | ".join(cell(h) for h in header) + " |", "|" + "---|" * width]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)
