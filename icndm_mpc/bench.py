"""Benchmark grids (system x model x seed) on any ``concurrent.futures.Executor``.

A grid is a list of independent *cells*. Each cell generates its data from its seed, splits it by
trajectory, trains one model with the grid's common budget, and evaluates it on the test split:
1-step and H-step open-loop rollout MSE on states normalised by the training split, and the
rollout MSE with zero-mean Gaussian noise added to the model's inputs (the input-noise sweep).

Cells run on a local process pool by default, or on a Dask cluster through
``distributed.Client(address).get_executor()``. A cell that raises is recorded with
``status: "failed"`` and its error; the rest of the grid completes. Every finished cell is written
to ``<out>/cells/<name>.json`` keyed by a hash of its full configuration, so a rerun of an
interrupted grid only computes the missing cells.

Note on the contraction prior: a model that is contracting for every constant input has a unique,
globally attracting trajectory for each input, so it cannot represent a limit cycle (Van der Pol
at constant input) or chaos (the chaotic Duffing, the switching Lorenz). The report states this
next to the numbers of those systems; the benchmark measures what the prior costs there.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import hashlib
import json
import math
import multiprocessing
import os
import time
import traceback
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from icndm_mpc._validate import from_mapping, positive
from icndm_mpc.errors import ConfigError

__all__ = [
    "CODE_VERSION",
    "DataSpec",
    "BenchConfig",
    "CellSpec",
    "cells_of",
    "run_cell",
    "run_grid",
    "make_executor",
    "summarize",
    "write_report",
    "paper_config",
    "run_paper",
    "PAPER_TABLE1",
]

#: Bumped whenever a change alters what a cell computes; part of every cache key.
CODE_VERSION = 1

#: The seed paper's Table 1 (200-step rollout MSE), quoted for comparison in reports.
PAPER_TABLE1: dict[str, dict[str, float]] = {
    "duffing": {"icndm": 1.02e-3, "node": 1.89e-1},
    "vanderpol": {"icndm": 1.89e-3, "node": 3.45e-1},
}

#: Plants whose vector field depends on something that is not in ``(x, u)``: no ``f(x, u)``
#: model sees it, so long rollouts of every model lose track of it.
HIDDEN_TIME_DEPENDENCE: dict[str, str] = {
    "duffing_chaotic": "the forcing gamma cos(omega t) is a function of absolute time, not an "
    "input",
    "lorenz": "the parameter regime switches on a random schedule that is not an input",
}

#: Systems whose behaviour at constant input is not a single attracting trajectory.
NON_CONTRACTING_SYSTEMS: dict[str, str] = {
    "vanderpol": "a stable limit cycle",
    "duffing_chaotic": "chaos (forced double well)",
    "lorenz": "chaos (switching Lorenz attractor)",
}


def _int_tuple(values: Any, name: str, minimum: int) -> tuple[int, ...]:
    seq = (values,) if isinstance(values, int) else tuple(values)
    if not seq or any(isinstance(v, bool) or int(v) != v or int(v) < minimum for v in seq):
        raise ConfigError(
            f"{name}: expected a non-empty list of integers >= {minimum}, got {values!r}"
        )
    return tuple(int(v) for v in seq)


@dataclass(frozen=True)
class DataSpec:
    """How a cell generates and splits its data.

    Attributes
    ----------
    n_trajectories
        Simulated trajectories (split by trajectory, never inside one).
    n_steps
        Samples per trajectory; must cover the longest rollout horizon.
    fractions
        Train / validation / test fractions of the trajectories.
    """

    n_trajectories: int = 12
    n_steps: int = 400
    fractions: tuple[float, float, float] = (0.6, 0.2, 0.2)

    def __post_init__(self) -> None:
        _int_tuple(self.n_trajectories, "n_trajectories", 3)
        _int_tuple(self.n_steps, "n_steps", 2)
        fr = tuple(float(f) for f in self.fractions)
        if len(fr) != 3 or min(fr) <= 0 or not math.isclose(sum(fr), 1.0):
            raise ConfigError(
                f"fractions: expected three positive numbers summing to 1, got {self.fractions!r}"
            )
        object.__setattr__(self, "fractions", fr)


@dataclass(frozen=True, eq=False)
class BenchConfig:
    """A benchmark grid: every system x every model x every seed, one training budget.

    Attributes
    ----------
    name
        Label of the grid (report title).
    systems
        Plant names of :func:`icndm_mpc.systems.get_system`.
    models
        Keys of :data:`icndm_mpc.nn.MODEL_TYPES`.
    seeds
        One cell per seed: the seed drives the data, the split, the initialisation, the noise.
    data
        ``system -> DataSpec``; systems not listed use ``DataSpec()``.
    train
        Keyword arguments of :class:`icndm_mpc.training.TrainConfig`, the same for every model
        (this *is* the common budget); its ``seed`` is replaced by each cell's seed.
    model_hparams
        ``model -> constructor keyword arguments`` (architecture only).
    horizons
        Rollout horizons (samples) evaluated on every system.
    extra_horizons
        ``system -> further horizons`` (the PMSM's 500 steps).
    noise_sigmas
        Input-noise standard deviations, in units of the training split's per-channel input std.
    noise_horizon
        Rollout horizon of the noise sweep.
    trace
        ``system -> (state name, steps)``: store this state's rollout of test trajectory 0 for a
        figure (the PMSM's 500-step ``i_q``).
    """

    name: str
    systems: tuple[str, ...]
    models: tuple[str, ...]
    seeds: tuple[int, ...] = (0, 1, 2)
    data: Mapping[str, DataSpec] = field(default_factory=dict)
    train: Mapping[str, Any] = field(default_factory=dict)
    model_hparams: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    horizons: tuple[int, ...] = (200,)
    extra_horizons: Mapping[str, tuple[int, ...]] = field(default_factory=dict)
    noise_sigmas: tuple[float, ...] = (0.0, 0.05, 0.1, 0.2, 0.5)
    noise_horizon: int = 200
    trace: Mapping[str, tuple[str, int]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for attr in ("systems", "models"):
            vals = getattr(self, attr)
            if isinstance(vals, str) or not vals or not all(isinstance(v, str) for v in vals):
                raise ConfigError(f"{attr}: expected a non-empty list of names, got {vals!r}")
            if len(set(vals)) != len(vals):
                raise ConfigError(f"{attr}: expected distinct names, got {list(vals)}")
            object.__setattr__(self, attr, tuple(vals))
        object.__setattr__(self, "seeds", _int_tuple(self.seeds, "seeds", 0))
        object.__setattr__(self, "horizons", _int_tuple(self.horizons, "horizons", 1))
        object.__setattr__(
            self, "noise_horizon", _int_tuple(self.noise_horizon, "noise_horizon", 1)[0]
        )
        sig = tuple(positive(s, "noise_sigmas", allow_zero=True) for s in self.noise_sigmas)
        object.__setattr__(self, "noise_sigmas", sig)
        data = {}
        for k, v in dict(self.data).items():
            data[k] = v if isinstance(v, DataSpec) else from_mapping(DataSpec, v, f"data[{k!r}]")
        object.__setattr__(self, "data", data)
        extra = {
            k: _int_tuple(v, f"extra_horizons[{k!r}]", 1)
            for k, v in dict(self.extra_horizons).items()
        }
        object.__setattr__(self, "extra_horizons", extra)
        trace = {}
        for k, v in dict(self.trace).items():
            if len(v) != 2 or not isinstance(v[0], str):
                raise ConfigError(f"trace[{k!r}]: expected (state name, steps), got {v!r}")
            trace[k] = (v[0], _int_tuple(v[1], f"trace[{k!r}] steps", 1)[0])
        object.__setattr__(self, "trace", trace)
        object.__setattr__(self, "train", dict(self.train))
        object.__setattr__(
            self, "model_hparams", {k: dict(v) for k, v in dict(self.model_hparams).items()}
        )
        unknown = sorted(set(self.model_hparams) - set(self.models))
        if unknown:
            raise ConfigError(
                f"model_hparams: unknown model(s) {unknown}; expected a subset of "
                f"{list(self.models)}"
            )
        for name in set(self.data) | set(self.extra_horizons) | set(self.trace):
            if name not in self.systems:
                raise ConfigError(
                    f"per-system setting for {name!r}: expected one of {list(self.systems)}"
                )
        for s in self.systems:
            trace_steps = (self.trace[s][1],) if s in self.trace else ()
            need = max(
                self.horizons + self.extra_horizons.get(s, ()) + (self.noise_horizon,) + trace_steps
            )
            have = self.data_for(s).n_steps
            if have < need:
                raise ConfigError(
                    f"data[{s!r}].n_steps: expected >= {need} (longest horizon), got {have}"
                )

    def data_for(self, system: str) -> DataSpec:
        return self.data.get(system, DataSpec())

    def to_json(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "systems": list(self.systems),
            "models": list(self.models),
            "seeds": list(self.seeds),
            "data": {s: asdict(self.data_for(s)) for s in self.systems},
            "train": self.train,
            "model_hparams": self.model_hparams,
            "horizons": list(self.horizons),
            "extra_horizons": {k: list(v) for k, v in self.extra_horizons.items()},
            "noise_sigmas": list(self.noise_sigmas),
            "noise_horizon": self.noise_horizon,
            "trace": {k: list(v) for k, v in self.trace.items()},
            "code_version": CODE_VERSION,
        }


@dataclass(frozen=True)
class CellSpec:
    """Everything one cell needs; plain data, so that it pickles to any worker."""

    system: str
    model: str
    seed: int
    data: dict[str, Any]
    train: dict[str, Any]
    hparams: dict[str, Any]
    horizons: tuple[int, ...]
    noise_sigmas: tuple[float, ...]
    noise_horizon: int
    trace: tuple[str, int] | None = None

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["horizons"] = list(self.horizons)
        d["noise_sigmas"] = list(self.noise_sigmas)
        d["trace"] = list(self.trace) if self.trace else None
        d["data"] = {k: list(v) if isinstance(v, tuple) else v for k, v in self.data.items()}
        return d

    @property
    def key(self) -> str:
        """Hash of the configuration, the resolved ``TrainConfig`` (so that a change of its
        defaults invalidates the cache) and :data:`CODE_VERSION`: the cache key."""
        blob = json.dumps(
            {"spec": self.to_json(), "train": _budget(self.train), "code": CODE_VERSION},
            sort_keys=True,
        )
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    @property
    def label(self) -> str:
        return f"{self.system}-{self.model}-s{self.seed}"


def cells_of(config: BenchConfig) -> list[CellSpec]:
    """The cells of a grid, in system, model, seed order."""
    out = []
    for s in config.systems:
        horizons = tuple(sorted(set(config.horizons + config.extra_horizons.get(s, ()))))
        for m in config.models:
            for seed in config.seeds:
                out.append(
                    CellSpec(
                        system=s,
                        model=m,
                        seed=seed,
                        data=asdict(config.data_for(s)),
                        train=dict(config.train),
                        hparams=dict(config.model_hparams.get(m, {})),
                        horizons=horizons,
                        noise_sigmas=config.noise_sigmas,
                        noise_horizon=config.noise_horizon,
                        trace=config.trace.get(s),
                    )
                )
    return out


def _finite(v: float) -> float | None:
    """JSON has no inf/NaN: a diverged rollout is stored as ``None`` (and flagged)."""
    v = float(v)
    return v if math.isfinite(v) else None


def _evaluate(model: Any, dataset: Any, horizon: int) -> tuple[float, float]:
    """``(mse_1step, mse_H)`` of :func:`icndm_mpc.training.evaluate` (the project's metric)."""
    from icndm_mpc.training import evaluate

    out = evaluate(model, dataset, horizon)
    return float(out["mse_1step"]), float(out["mse_h"])


def run_cell(spec: CellSpec | Mapping[str, Any]) -> dict[str, Any]:
    """Run one cell and return its record; never raises for an error inside the cell.

    Parameters
    ----------
    spec
        The cell (or its ``to_json()`` form).

    Returns
    -------
    dict
        ``system, model, seed, key, status`` (``ok``/``failed``), ``mse_1step``, ``mse_<H>``
        per horizon, ``noise`` (``sigma -> MSE``), ``diverged`` (metrics that were not finite),
        timings, parameter count, ``trace`` where asked, or ``error`` and ``traceback``.
    """
    if not isinstance(spec, CellSpec):
        spec = CellSpec(
            **{
                **spec,
                "horizons": tuple(spec["horizons"]),
                "noise_sigmas": tuple(spec["noise_sigmas"]),
                "trace": tuple(spec["trace"]) if spec.get("trace") else None,
            }
        )
    record: dict[str, Any] = {
        "system": spec.system,
        "model": spec.model,
        "seed": spec.seed,
        "key": spec.key,
        "spec": spec.to_json(),
    }
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        record.update(_compute_cell(spec))
        record["status"] = "ok"
    except Exception as exc:  # a failed cell is a result
        record.update(
            status="failed",
            error=f"{type(exc).__name__}: {exc}",
            traceback=traceback.format_exc(limit=8),
        )
    record["wall_s"] = time.perf_counter() - t0
    record["cpu_s"] = time.process_time() - c0  # one thread: the core-seconds the cell cost
    return record


def _compute_cell(spec: CellSpec) -> dict[str, Any]:
    import torch

    from icndm_mpc.data import Dataset, Normalization, simulate_dataset, split
    from icndm_mpc.nn import MODEL_TYPES
    from icndm_mpc.training import TrainConfig, fit, rollout

    # One thread per cell: the grid's parallelism is across cells, and it keeps runs identical
    # on any executor (the thread count changes the order of float reductions).
    torch.set_num_threads(1)
    if spec.model not in MODEL_TYPES:
        raise ConfigError(f"model: expected one of {sorted(MODEL_TYPES)}, got {spec.model!r}")
    out: dict[str, Any] = {}
    t = time.perf_counter()
    ds = simulate_dataset(
        spec.system, spec.data["n_trajectories"], spec.data["n_steps"], seed=spec.seed
    )
    train, val, test = split(ds, tuple(spec.data["fractions"]), seed=spec.seed)
    out["data_s"] = time.perf_counter() - t
    out["n_train_val_test"] = [train.n_trajectories, val.n_trajectories, test.n_trajectories]
    norm = Normalization.from_dataset(train)
    torch.manual_seed(spec.seed)  # the initialisation
    model = MODEL_TYPES[spec.model](ds.n_states, ds.n_inputs, norm=norm.as_dict(), **spec.hparams)
    out["n_params"] = int(sum(p.numel() for p in model.parameters()))
    config = from_mapping(TrainConfig, {**spec.train, "seed": spec.seed}, "train")
    t = time.perf_counter()
    result = fit(model, train, val, config, progress=False)
    out["train_s"] = time.perf_counter() - t
    model = result.model.eval()
    hist = result.history
    out["train"] = {
        "best_epoch": result.best_epoch,
        "best_val_mse": _finite(result.best_val_mse),
        "first_l_pred": _finite(hist[0]["l_pred"]) if hist else None,
        "last_l_pred": _finite(hist[-1]["l_pred"]) if hist else None,
        "last_violation_fraction": _finite(hist[-1]["violation_fraction"]) if hist else None,
    }
    t = time.perf_counter()
    diverged = []
    for h in spec.horizons:
        mse1, mse_h = _evaluate(model, test, h)
        out["mse_1step"] = _finite(mse1)
        out[f"mse_{h}"] = _finite(mse_h)
        diverged += [k for k in ("mse_1step", f"mse_{h}") if out[k] is None]
    rng = np.random.default_rng([spec.seed, 0x5EED])
    noise = {}
    for sigma in spec.noise_sigmas:
        eps = rng.standard_normal(test.u.shape) * sigma * norm.u_std
        noisy = Dataset(test.x, test.u + eps, test.ts, dict(test.meta))
        noise[repr(float(sigma))] = _finite(_evaluate(model, noisy, spec.noise_horizon)[1])
    out["noise"] = noise
    out["diverged"] = sorted(set(diverged))
    if spec.trace:
        state, steps = spec.trace
        names = list(test.meta.get("state_names", []))
        if state not in names:
            raise ConfigError(f"trace state: expected one of {names}, got {state!r}")
        j = names.index(state)
        pred = rollout(model, test.x[:1, 0], test.u[:1, :steps], test.ts)
        units = list(test.meta.get("state_units") or [""] * len(names))
        out["trace"] = {
            "state": state,
            "unit": units[j],
            "t": (np.arange(steps + 1) * test.ts).tolist(),
            "true": test.x[0, : steps + 1, j].tolist(),
            "pred": [_finite(v) for v in pred[0, :, j]],
        }
    out["eval_s"] = time.perf_counter() - t
    return out


# --------------------------------------------------------------------------------------------
# Running a grid
# --------------------------------------------------------------------------------------------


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


def _cache_path(cache_dir: Path, spec: CellSpec) -> Path:
    return cache_dir / f"{spec.label}-{spec.key}.json"


def _write_json(path: Path, data: Any) -> None:
    tmp = path.with_name(path.name + f".tmp{os.getpid()}")
    tmp.write_text(json.dumps(data, indent=1, sort_keys=True, allow_nan=False))
    os.replace(tmp, path)  # atomic: an interrupted run never leaves half a cell


def run_grid(
    config: BenchConfig,
    out_dir: str | os.PathLike,
    executor: cf.Executor | None = None,
    *,
    n_workers: int = 2,
    retry_failed: bool = True,
    cell_fn: Callable[[CellSpec], dict[str, Any]] = run_cell,
    log: Callable[[str], None] | None = print,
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

    Returns
    -------
    list of dict
        One record per cell (see :func:`run_cell`), with ``cached`` true where it was reused.
    """
    cache = Path(out_dir) / "cells"
    cache.mkdir(parents=True, exist_ok=True)
    specs = cells_of(config)
    records: dict[str, dict[str, Any]] = {}
    todo = []
    for spec in specs:
        path = _cache_path(cache, spec)
        if path.exists():
            try:
                rec = json.loads(path.read_text())
            except (OSError, ValueError):
                rec = None  # a corrupt cache entry is recomputed
            if (
                rec
                and rec.get("key") == spec.key
                and (rec.get("status") == "ok" or not retry_failed)
            ):
                records[spec.key] = {**rec, "cached": True}
                continue
        todo.append(spec)
    say = log or (lambda _msg: None)
    say(f"{config.name}: {len(specs)} cells, {len(specs) - len(todo)} cached, {len(todo)} to run")

    def finish(spec: CellSpec, rec: dict[str, Any]) -> None:
        rec["cached"] = False
        _write_json(_cache_path(cache, spec), rec)
        records[spec.key] = rec
        msg = (
            rec.get("error")
            if rec["status"] != "ok"
            else (
                f"mse_1step={rec.get('mse_1step')} "
                + " ".join(f"mse_{h}={rec.get(f'mse_{h}')}" for h in spec.horizons)
            )
        )
        say(
            f"  [{len(records)}/{len(specs)}] {spec.label} {rec['status']} "
            f"({rec.get('wall_s', 0.0):.1f} s) {msg}"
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
                    rec = {
                        "system": spec.system,
                        "model": spec.model,
                        "seed": spec.seed,
                        "key": spec.key,
                        "spec": spec.to_json(),
                        "status": "failed",
                        "error": f"{type(exc).__name__}: {exc}",
                    }
                finish(spec, rec)
    return [records[s.key] for s in specs]


# --------------------------------------------------------------------------------------------
# Summaries and report
# --------------------------------------------------------------------------------------------


def _metric_names(records: Sequence[Mapping[str, Any]]) -> list[str]:
    hs = sorted(
        {int(k[4:]) for r in records for k in r if k.startswith("mse_") and k[4:].isdigit()}
    )
    return ["mse_1step", *[f"mse_{h}" for h in hs]]


def summarize(records: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Mean and sample std over seeds per (system, model) and metric.

    A metric is summarised over the seeds where it is finite; ``n_diverged`` counts the others,
    and ``n_failed`` the seeds whose cell failed. Both are shown in the table, never dropped.
    """
    groups: dict[tuple[str, str], list[Mapping[str, Any]]] = {}
    for r in records:
        groups.setdefault((r["system"], r["model"]), []).append(r)
    out = []
    for (system, model), rs in groups.items():
        ok = [r for r in rs if r.get("status") == "ok"]
        row: dict[str, Any] = {
            "system": system,
            "model": model,
            "n_seeds": len(rs),
            "n_failed": len(rs) - len(ok),
        }
        for name in _metric_names(ok):
            vals = [r.get(name) for r in ok if name in r]
            finite = [float(v) for v in vals if v is not None]
            std = float(np.std(finite, ddof=1)) if len(finite) > 1 else 0.0
            row[name] = {
                "mean": float(np.mean(finite)) if finite else None,
                "std": std if finite else None,
                "n": len(finite),
                "n_diverged": len(vals) - len(finite),
            }
        sigmas = sorted({float(s) for r in ok for s in r.get("noise", {})})
        row["noise"] = {}
        for s in sigmas:
            vals = [r.get("noise", {}).get(repr(s)) for r in ok]
            finite = [v for v in vals if v is not None]
            row["noise"][repr(s)] = {
                "mean": float(np.mean(finite)) if finite else None,
                "n_diverged": len(vals) - len(finite),
            }
        for key in ("train_s", "cpu_s", "wall_s"):
            vals = [r[key] for r in ok if key in r]
            row[key] = float(np.mean(vals)) if vals else None
        row["n_params"] = ok[0].get("n_params") if ok else None
        out.append(row)
    return out


def _fmt(stat: Mapping[str, Any] | None) -> str:
    if not stat or stat["mean"] is None:
        return "diverged" if stat and stat["n_diverged"] else "-"
    n = stat["n"]
    s = f"{stat['mean']:.3g}" + (f" +- {stat['std']:.2g}" if n > 1 else " (1 seed)")
    if stat["n_diverged"]:
        s += f" ({stat['n_diverged']}/{stat['n'] + stat['n_diverged']} diverged)"
    return s


def _budget(train: Mapping[str, Any]) -> dict[str, Any]:
    """The full training settings (defaults filled in), as every cell ran them."""
    from icndm_mpc.training import TrainConfig

    try:
        full = asdict(from_mapping(TrainConfig, dict(train), "train"))
    except ConfigError:
        return dict(train)
    full.pop("seed", None)  # per cell: the cell's seed
    return full


def write_report(
    records: Sequence[Mapping[str, Any]],
    config: BenchConfig,
    out_dir: str | os.PathLike,
    *,
    runs: Sequence[Mapping[str, Any]] = (),
    notes: str = "",
) -> Path:
    """Write ``report.md``, ``results.json`` and the figures of a grid; return ``report.md``.

    Parameters
    ----------
    records
        The cell records of :func:`run_grid`.
    config
        The grid that made them (stored in ``results.json``).
    out_dir
        Report folder.
    runs
        One entry per invocation that built the grid (``wall_s``, ``computed``, ``reused``,
        ``where``), so that a resumed grid still states what its cells cost.
    notes
        Markdown appended to the report (setup, machine).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary = summarize(records)
    budget = _budget(config.train)
    lean = [{k: v for k, v in r.items() if k != "traceback"} for r in records]
    _write_json(
        out / "results.json",
        {
            "config": config.to_json(),
            "train_config": budget,
            "cells": lean,
            "summary": summary,
            "runs": list(runs),
        },
    )
    figures = _figures(records, summary, config, out)
    ok = [r for r in records if r.get("status") == "ok"]
    metrics = _metric_names(ok) or ["mse_1step", *[f"mse_{h}" for h in config.horizons]]
    main = f"mse_{config.horizons[0]}"
    steps = budget.get("epochs", 0) * budget.get("steps_per_epoch", 0)
    lines = [f"# Benchmark: {config.name}", ""]
    lines += [
        "Open-loop prediction error on the **test** split (trajectories never seen in training "
        "or validation), on states normalised by the training split's mean and std "
        "(`icndm_mpc.training.evaluate`). `mse_H`: mean squared error over every predicted "
        "sample of H-step rollouts started from the measured state, over consecutive "
        "non-overlapping windows, with the recorded (zero-order-held) inputs; `mse_1step`: the "
        "same for one step. Mean +- sample std over seeds "
        f"{list(config.seeds)}; the seed drives the data, the split, the initialisation, the "
        "training windows and the input noise. The kept checkpoint is the epoch with the lowest "
        "validation rollout error; nothing was tuned on the test split.",
        "",
        "## Budget (identical for every model)",
        "",
        f"- training per cell: {budget.get('epochs')} epochs x {budget.get('steps_per_epoch')} "
        f"AdamW steps = {steps} steps of {budget.get('batch_size')} windows x "
        f"{budget.get('window')} samples, lr {budget.get('lr')} cosine to "
        f"{budget.get('lr_min')}; the same `TrainConfig` for all models, the ICNDM alone adds "
        "its contraction and input-Jacobian losses (the baselines have none)",
        f"- full `TrainConfig`: `{json.dumps(budget, sort_keys=True)}`",
    ]
    for s in config.systems:
        d = config.data_for(s)
        lines.append(
            f"- data `{s}`: {d.n_trajectories} trajectories x {d.n_steps} steps, split "
            f"{d.fractions} (train/val/test) by trajectory"
        )
    lines.append(
        f"- architectures: `{json.dumps(config.model_hparams, sort_keys=True)}` "
        "(each class's defaults otherwise; parameter counts in the table)"
    )
    cpu = [r["cpu_s"] for r in records if r.get("cpu_s") is not None]
    if cpu:
        lines.append(
            f"- cost: {sum(cpu):.0f} CPU core-s over {len(cpu)} cells (mean {np.mean(cpu):.1f} s, "
            f"max {max(cpu):.1f} s per cell, one thread each), i.e. about "
            f"{sum(cpu) / 120:.1f} min on 2 free cores"
        )
    for i, run in enumerate(runs, 1):
        lines.append(
            f"- run {i}: wall {run.get('wall_s', 0):.0f} s, {run.get('computed')} cells computed, "
            f"{run.get('reused')} reused from the cache ({run.get('where', '?')})"
        )
    lines += ["", "## Results", ""]
    header = "| system | model | params | " + " | ".join(metrics)
    lines += [header + " | train s | cpu s/cell | failed |", "|" + "---|" * (len(metrics) + 6)]
    for row in summary:
        cells = [_fmt(row.get(m)) for m in metrics]
        train = f"{row['train_s']:.1f}" if row["train_s"] is not None else "-"
        cpu = f"{row['cpu_s']:.1f}" if row["cpu_s"] is not None else "-"
        lines.append(
            f"| {row['system']} | {row['model']} | {row['n_params'] or '-'} | "
            + " | ".join(cells)
            + f" | {train} | {cpu} | {row['n_failed']}/{row['n_seeds']} |"
        )
    sigmas = [repr(float(s)) for s in config.noise_sigmas]
    if sigmas:
        lines += [
            "",
            f"## Input-noise sweep ({config.noise_horizon}-step rollout MSE, mean over seeds)",
            "",
            "Zero-mean Gaussian noise of std `sigma_u` x (training input std, per channel) is "
            "added to the model's inputs; the truth is the recorded trajectory (clean inputs).",
            "",
            "| system | model | " + " | ".join(f"sigma_u={s}" for s in sigmas) + " |",
            "|" + "---|" * (len(sigmas) + 2),
        ]
        for row in summary:
            vals = []
            for s in sigmas:
                st = row["noise"].get(s)
                vals.append(
                    "-" if not st else "diverged" if st["mean"] is None else f"{st['mean']:.3g}"
                )
            lines.append(f"| {row['system']} | {row['model']} | " + " | ".join(vals) + " |")
    lines += ["", f"## Per system ({main})", ""]
    for s in config.systems:
        rows = {r["model"]: r for r in summary if r["system"] == s}
        ranked, unranked = _ranking(rows, main)
        text = f"- **{s}**: "
        if ranked:
            text += "ranking " + " < ".join(f"`{m}`" for m in ranked) + "."
        if unranked:
            text += (
                " Diverged or failed in some seed (not ranked): "
                + ", ".join(f"`{m}`" for m in unranked)
                + "."
            )
        lines.append(text)
        if "icndm" in ranked:
            beaten = ranked[ranked.index("icndm") + 1 :] + unranked
            lines.append(
                f"  ICNDM {'wins' if ranked[0] == 'icndm' else 'does not win'}"
                + (f" (best: `{ranked[0]}`)" if ranked[0] != "icndm" else "")
                + "; it beats "
                + (", ".join(f"`{m}`" for m in beaten) or "none")
                + "."
            )
        if s in NON_CONTRACTING_SYSTEMS:
            lines.append(
                f"  Note: at constant input this system has {NON_CONTRACTING_SYSTEMS[s]}. A "
                "model that is contracting for every constant input has one globally attracting "
                "trajectory per input, so it *cannot* represent this behaviour: part of the "
                "ICNDM's error here is the price of its prior (compare it with the unconstrained "
                "baselines)."
            )
        if s in HIDDEN_TIME_DEPENDENCE:
            lines.append(
                f"  Note: {HIDDEN_TIME_DEPENDENCE[s]}; every model here is `f(x, u)`, so none can "
                "follow it over a long rollout."
            )
        if s in PAPER_TABLE1:
            ref = ", ".join(f"{m} {v:.3g}" for m, v in PAPER_TABLE1[s].items())
            ours = ", ".join(
                f"{m} {_fmt(rows[m].get('mse_200'))}" for m in PAPER_TABLE1[s] if m in rows
            )
            lines.append(f"  Seed paper, Table 1 (200-step MSE): {ref}; here: {ours or '-'}.")
    failed = [r for r in records if r.get("status") != "ok"]
    if failed:
        lines += ["", "## Failed cells", ""]
        lines += [
            f"- {r['system']} / {r['model']} / seed {r['seed']}: `{r.get('error')}`" for r in failed
        ]
    if figures:
        lines += ["", "## Figures", ""]
        lines += [f"![{f.stem}]({f.name})" for f in figures]
    if notes:
        lines += ["", notes.strip()]
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def _ranking(rows: Mapping[str, Mapping[str, Any]], metric: str) -> tuple[list[str], list[str]]:
    """Models ordered by mean ``metric``, and those not ranked (failed or diverged seeds)."""
    ranked, unranked = [], []
    for m, row in rows.items():
        stat = row.get(metric)
        bad = not stat or stat["mean"] is None or stat["n_diverged"] or row["n_failed"]
        (unranked if bad else ranked).append(m)
    ranked.sort(key=lambda m: rows[m][metric]["mean"])
    return ranked, unranked


def _figures(
    records: Sequence[Mapping[str, Any]],
    summary: Sequence[Mapping[str, Any]],
    config: BenchConfig,
    out: Path,
) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    systems = [s for s in config.systems if any(r["system"] == s and r["noise"] for r in summary)]
    if systems and len(config.noise_sigmas) > 1:
        fig, axes = plt.subplots(1, len(systems), figsize=(3.6 * len(systems), 3.2), squeeze=False)
        for ax, s in zip(axes[0], systems, strict=True):
            for row in (r for r in summary if r["system"] == s):
                sig = sorted(float(k) for k in row["noise"])
                val = [row["noise"][repr(k)]["mean"] for k in sig]
                val = [np.nan if v is None else v for v in val]  # diverged: a gap
                ax.plot(sig, val, marker="o", label=row["model"])
            ax.set_yscale("log")
            ax.set_title(s)
            ax.set_xlabel("input noise sigma_u (x train std)")
        axes[0][0].set_ylabel(f"{config.noise_horizon}-step rollout MSE")
        axes[0][-1].legend(fontsize=7)
        fig.tight_layout()
        paths.append(out / "noise_sweep.png")
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)
    for s in config.trace:
        traced = [
            r
            for r in records
            if r["system"] == s
            and r.get("status") == "ok"
            and r.get("trace")
            and r["seed"] == config.seeds[0]
        ]
        if not traced:
            continue
        tr0 = traced[0]["trace"]
        fig, ax = plt.subplots(figsize=(8, 3.6))
        t_ms = np.asarray(tr0["t"]) * 1e3
        true = np.asarray(tr0["true"])
        ax.plot(t_ms, true, "k", lw=2.2, label="truth")
        for r in traced:
            pred = np.asarray([np.nan if v is None else v for v in r["trace"]["pred"]])
            ax.plot(t_ms, pred, lw=1.1, label=r["model"])
        span = true.max() - true.min()
        ax.set_ylim(true.min() - 0.5 * span, true.max() + 0.5 * span)  # a divergent model
        ax.set_xlabel("t [ms]")  # must not hide truth
        ax.set_ylabel(f"{tr0['state']} [{tr0['unit']}]" if tr0.get("unit") else tr0["state"])
        ax.set_title(
            f"{s}: {len(t_ms) - 1}-step open-loop rollout, test trajectory 0, "
            f"seed {config.seeds[0]}"
        )
        ax.legend(fontsize=7, ncol=4)
        fig.tight_layout()
        paths.append(out / f"{s}_{tr0['state']}_rollout.png")
        fig.savefig(paths[-1], dpi=110)
        plt.close(fig)
    return paths


# --------------------------------------------------------------------------------------------
# The paper's grid
# --------------------------------------------------------------------------------------------

PAPER_SYSTEMS = ("duffing", "duffing_chaotic", "vanderpol", "lorenz", "pmsm")
PAPER_MODELS = ("icndm", "node", "ncde", "icode", "csode", "dnn")


def paper_config(quick: bool = False) -> BenchConfig:
    """The seed paper's benchmark: 5 systems x 6 models, quick (10 min) or full (90 min).

    Sized for 2 free CPU cores (two cells at a time, one torch thread each) from the measured
    CPU time per optimiser step (about 0.05 s for the baselines, 0.13 s for the ICNDM with its
    contraction loss, batch 64 x 20 samples). The quick grid (one seed, 200 steps per cell) is a
    smoke-scale run: its numbers show the pipeline and coarse trends, not converged models. The
    full grid: three seeds, 900 steps of 30-sample windows per cell.
    """
    common = {
        "batch_size": 64,
        "lr": 5e-3,
        "lr_min": 1e-5,
        "val_horizon": 100,
        "val_windows": 16,
        "monitor_samples": 512,
        "n_contraction": 128,
        "cert_samples": 0,  # certification is not part of the benchmark (see `certify`)
    }
    if quick:
        train = {**common, "epochs": 10, "steps_per_epoch": 20, "window": 20}
        data = {s: DataSpec(10, 260) for s in PAPER_SYSTEMS}
        data["pmsm"] = DataSpec(10, 560)
        seeds: tuple[int, ...] = (0,)
    else:
        train = {**common, "epochs": 30, "steps_per_epoch": 30, "window": 30}
        data = {s: DataSpec(20, 400) for s in PAPER_SYSTEMS}
        data["pmsm"] = DataSpec(20, 600)
        seeds = (0, 1, 2)
    hparams: dict[str, dict[str, Any]] = {}
    return BenchConfig(
        name="paper benchmarks (quick)" if quick else "paper benchmarks",
        systems=PAPER_SYSTEMS,
        models=PAPER_MODELS,
        seeds=seeds,
        data=data,
        train=train,
        model_hparams=hparams,
        horizons=(200,),
        extra_horizons={"pmsm": (500,)},
        noise_sigmas=(0.0, 0.05, 0.1, 0.2, 0.5),
        noise_horizon=200,
        trace={"pmsm": ("i_q", 500)},
    )


def run_paper(
    out_dir: str | os.PathLike,
    *,
    quick: bool = False,
    scheduler: str | None = None,
    n_workers: int = 2,
    log: Callable[[str], None] | None = print,
) -> Path:
    """Run (or resume) the paper's grid and write its report; return ``report.md``."""
    config = paper_config(quick)
    t0 = time.perf_counter()
    with make_executor(scheduler, n_workers) as ex:
        records = run_grid(config, out_dir, ex, log=log)
    where = (
        f"Dask scheduler {scheduler}" if scheduler else f"local process pool, {n_workers} workers"
    )
    run = {
        "wall_s": time.perf_counter() - t0,
        "computed": sum(not r.get("cached") for r in records),
        "reused": sum(bool(r.get("cached")) for r in records),
        "where": f"{where}, {os.cpu_count()} CPU cores visible",
    }
    notes = (
        "**Quick configuration**: one seed, 200 optimiser steps per cell and a test split of two "
        "trajectories. It checks the pipeline end to end; its numbers are not converged models "
        "and carry no seed spread, so they must not be quoted as the benchmark result (that is "
        "the full configuration, `icndm-mpc bench paper --out DIR`)."
        if quick
        else ""
    )
    runs = [*_previous_runs(out_dir, config), run]
    return write_report(records, config, out_dir, runs=runs, notes=notes)


def _previous_runs(out_dir: str | os.PathLike, config: BenchConfig) -> list[dict[str, Any]]:
    """The run history of an earlier report of the same grid in ``out_dir`` (else empty)."""
    try:
        old = json.loads((Path(out_dir) / "results.json").read_text())
    except (OSError, ValueError):
        return []
    if old.get("config") != json.loads(json.dumps(config.to_json())):  # tuples -> lists
        return []
    if "runs" in old:
        return list(old["runs"])
    if old.get("wall_s") is not None:  # reports written before run histories existed
        cells = old.get("cells", [])
        return [
            {
                "wall_s": old["wall_s"],
                "computed": sum(not c.get("cached") for c in cells),
                "reused": sum(bool(c.get("cached")) for c in cells),
                "where": "local process pool, 2 workers",
            }
        ]
    return []
