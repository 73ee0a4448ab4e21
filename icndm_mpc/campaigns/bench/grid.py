"""Running a grid: :func:`run_grid` on any ``concurrent.futures.Executor`` (a local process pool
or a Dask cluster, :func:`make_executor`), with a per-cell cache that makes a rerun resume.

Every finished cell is written to ``<out>/cells/<label>-<key>.json``, keyed by a hash of its full
configuration (:attr:`~icndm_mpc.campaigns.bench.spec.CellSpec.key`), so a rerun of an interrupted
grid
only computes the missing cells. A cell that raises is recorded with ``status: "failed"`` and
its error; the rest of the grid completes.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import json
import multiprocessing
import os
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

from icndm_mpc._core.errors import ConfigError
from icndm_mpc._core.io import write_json
from icndm_mpc.campaigns.bench.cell import run_cell
from icndm_mpc.campaigns.bench.spec import BenchConfig, CellSpec, cells_of

__all__ = ["cache_path", "cached_records", "make_executor", "run_cells", "run_grid"]


@contextlib.contextmanager
def make_executor(scheduler: str | None = None, n_workers: int = 2) -> Iterator[cf.Executor]:
    """An executor for a grid: a local process pool, or a Dask cluster's executor.

    Parameters
    ----------
    scheduler
        ``None`` for a local ``ProcessPoolExecutor`` (spawned workers, so that no torch state
        is forked); otherwise a Dask scheduler address such as ``tcp://HOST:PORT``.
    n_workers
        Processes of the local pool (ignored for Dask, whose cluster decides).
    """
    if scheduler is None:
        if isinstance(n_workers, bool) or int(n_workers) < 1:
            raise ConfigError(f"n_workers: expected an integer >= 1, got {n_workers!r}")
        ctx = multiprocessing.get_context("spawn")
        with cf.ProcessPoolExecutor(max_workers=int(n_workers), mp_context=ctx) as ex:
            yield ex
        return
    try:
        from distributed import Client
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise ConfigError(
            "scheduler: a Dask address needs the 'distributed' package "
            "(pip install 'icndm-mpc[distributed]')"
        ) from exc
    client = Client(scheduler)
    try:
        yield client.get_executor()
    finally:
        client.close()


def cache_path(cache_dir: Path, spec: CellSpec) -> Path:
    """The cache file of ``spec`` in ``cache_dir``: ``<label>-<key>.json``.

    Parameters
    ----------
    cache_dir
        The grid's ``cells`` folder.
    spec
        The cell.

    Returns
    -------
    pathlib.Path
    """
    return cache_dir / f"{spec.label}-{spec.key}.json"


def cached_records(
    specs: Sequence[CellSpec], out_dir: str | os.PathLike,
    reuse_from: Sequence[str | os.PathLike] = (),
) -> list[dict[str, Any]]:
    """The cached records of ``specs`` in ``out_dir/cells`` (else in a ``reuse_from``
    folder's, as :func:`run_grid` would reuse them, without copying); a cell in none is
    ``status: "missing"`` (not run)."""
    out: list[dict[str, Any]] = []
    for spec in specs:
        rec = None
        for folder in (out_dir, *reuse_from):
            try:
                rec = json.loads(cache_path(Path(folder) / "cells", spec).read_text())
            except (OSError, ValueError):
                continue
            if folder != out_dir:
                rec["reused_from"] = str(folder)
            break
        if rec is None:
            rec = {"system": spec.system, "model": spec.model, "seed": spec.seed,
                   "candidate": getattr(spec, "candidate", spec.model), "key": spec.key,
                   "status": "missing"}
        out.append(rec)
    return out


def _cached(path: Path, spec: CellSpec, retry_failed: bool) -> dict[str, Any] | None:
    """The reusable cached record of ``spec`` at ``path``, or ``None`` (compute it)."""
    if not path.exists():
        return None
    try:
        rec = json.loads(path.read_text())
    except (OSError, ValueError):
        return None  # a corrupt cache entry is recomputed
    if rec and rec.get("key") == spec.key and (rec.get("status") == "ok" or not retry_failed):
        return {**rec, "cached": True}
    return None


def _reused(
    spec: CellSpec, cache: Path, reuse_from: Sequence[str | os.PathLike]
) -> dict[str, Any] | None:
    """The ``ok`` record of ``spec`` in another grid's cache, copied into ``cache``."""
    for other in reuse_from:
        rec = _cached(cache_path(Path(other) / "cells", spec), spec, retry_failed=True)
        if rec is not None:
            rec = {**rec, "reused_from": str(other)}
            rec.pop("cached", None)
            write_json(cache_path(cache, spec), rec, indent=1, sort_keys=True)
            return {**rec, "cached": True}
    return None


def _crashed(spec: CellSpec, exc: Exception) -> dict[str, Any]:
    """The record of a cell whose worker raised (a crashed process, a lost Dask worker)."""
    return {
        "system": spec.system,
        "model": spec.model,
        "seed": spec.seed,
        "key": spec.key,
        "spec": spec.to_json(),
        "status": "failed",
        "error": f"{type(exc).__name__}: {exc}",
    }


def _summary_line(spec: CellSpec, rec: dict[str, Any]) -> str:
    """The progress message of a finished cell."""
    if rec["status"] != "ok":
        return str(rec.get("error"))
    return f"mse_1step={rec.get('mse_1step')} " + " ".join(
        f"mse_{h}={rec.get(f'mse_{h}')}" for h in spec.horizons
    )


def run_grid(
    config: BenchConfig,
    out_dir: str | os.PathLike,
    executor: cf.Executor | None = None,
    *,
    n_workers: int = 2,
    retry_failed: bool = True,
    cell_fn: Callable[[CellSpec], dict[str, Any]] = run_cell,
    log: Callable[[str], None] | None = print,
    reuse_from: Sequence[str | os.PathLike] = (),
) -> list[dict[str, Any]]:
    """Run (or resume) every cell of ``config``; return the records in grid order.

    Parameters
    ----------
    config
        The grid.
    out_dir
        Folder; finished cells are cached in ``out_dir/cells``.
    executor
        Where to run the cells; a local spawned process pool of ``n_workers`` when ``None``.
    n_workers
        Size of that local pool.
    retry_failed
        Rerun cells whose cached record is ``failed`` (the default); ``ok`` cells are reused.
    cell_fn
        The function run per cell (a module-level function, so that it pickles).
    log
        Progress messages (``None``: silent).
    reuse_from
        Other grids' folders whose cached ``ok`` cells are reused where a cell is identical
        (same key); a reused record is copied into ``out_dir/cells`` (with ``reused_from``), so
        that ``out_dir`` stands alone.

    Returns
    -------
    list of dict
        One record per cell (see :func:`run_cell`), with ``cached`` true where it was reused.
    """
    return run_cells(cells_of(config), out_dir, executor, name=config.name,
                     n_workers=n_workers, retry_failed=retry_failed, cell_fn=cell_fn, log=log,
                     reuse_from=reuse_from)


def run_cells(
    specs: Sequence[CellSpec],
    out_dir: str | os.PathLike,
    executor: cf.Executor | None = None,
    *,
    name: str = "grid",
    n_workers: int = 2,
    retry_failed: bool = True,
    cell_fn: Callable[[CellSpec], dict[str, Any]] = run_cell,
    log: Callable[[str], None] | None = print,
    reuse_from: Sequence[str | os.PathLike] = (),
) -> list[dict[str, Any]]:
    """Run (or resume) a list of cells that is not a :class:`BenchConfig` product (the model
    choice); :func:`run_grid` is this on ``cells_of(config)``. Parameters as there, and
    ``name`` labels the progress messages."""
    cache = Path(out_dir) / "cells"
    cache.mkdir(parents=True, exist_ok=True)
    records: dict[str, dict[str, Any]] = {}
    todo = []
    for spec in specs:
        rec = _cached(cache_path(cache, spec), spec, retry_failed)
        if rec is None:
            rec = _reused(spec, cache, reuse_from)
        if rec is None:
            todo.append(spec)
        else:
            records[spec.key] = rec
    say = log or (lambda _msg: None)
    say(f"{name}: {len(specs)} cells, {len(specs) - len(todo)} cached, {len(todo)} to run")

    def finish(spec: CellSpec, rec: dict[str, Any]) -> None:
        rec["cached"] = False
        # Atomic: an interrupted run never leaves half a cell.
        write_json(cache_path(cache, spec), rec, indent=1, sort_keys=True)
        records[spec.key] = rec
        say(
            f"  [{len(records)}/{len(specs)}] {spec.label} {rec['status']} "
            f"({rec.get('wall_s', 0.0):.1f} s) {_summary_line(spec, rec)}"
        )

    if todo:
        with contextlib.ExitStack() as stack:
            ex = executor or stack.enter_context(make_executor(None, n_workers))
            futures = {ex.submit(cell_fn, spec): spec for spec in todo}
            for fut in cf.as_completed(futures):
                spec = futures[fut]
                try:
                    rec = fut.result()
                except Exception as exc:  # a crashed worker too
                    rec = _crashed(spec, exc)
                finish(spec, rec)
    return [records[s.key] for s in specs]
