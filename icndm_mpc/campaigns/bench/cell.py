"""One benchmark cell: generate data from the seed, split it, train one model with the grid's
budget, and evaluate it on the test split (rollout errors, input-noise sweep, a trace)."""

from __future__ import annotations

import math
import time
import traceback
from collections.abc import Mapping
from typing import Any

import numpy as np

from icndm_mpc._core.errors import ConfigError
from icndm_mpc._core.validate import from_mapping
from icndm_mpc.campaigns.bench.spec import CellSpec

__all__ = ["finite", "run_cell"]


def finite(v: float) -> float | None:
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
        spec = CellSpec.from_json(spec)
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


def _train(spec: CellSpec, train: Any, val: Any, out: dict[str, Any]) -> Any:
    """Build (:func:`~icndm_mpc.training.build_model`) and fit the cell's model."""
    from icndm_mpc.training import TrainConfig, build_model, fit

    model = build_model(spec.model, train, seed=spec.seed, **spec.hparams)
    out["n_params"] = int(sum(p.numel() for p in model.parameters()))
    config = from_mapping(TrainConfig, {**spec.train, "seed": spec.seed}, "train")
    t = time.perf_counter()
    result = fit(model, train, val, config, progress=False)
    out["train_s"] = time.perf_counter() - t
    hist = result.history
    out["train"] = {
        "best_epoch": result.best_epoch,
        "best_val_mse": finite(result.best_val_mse),
        "first_l_pred": finite(hist[0]["l_pred"]) if hist else None,
        "last_l_pred": finite(hist[-1]["l_pred"]) if hist else None,
        "last_violation_fraction": finite(hist[-1]["violation_fraction"]) if hist else None,
    }
    return result.model.eval()


def _errors(spec: CellSpec, model: Any, test: Any, u_std: np.ndarray,
            out: dict[str, Any]) -> None:
    """Rollout errors per horizon and the input-noise sweep on the test split."""
    from icndm_mpc.data import Dataset

    diverged = []
    for h in spec.horizons:
        mse1, mse_h = _evaluate(model, test, h)
        out["mse_1step"] = finite(mse1)
        out[f"mse_{h}"] = finite(mse_h)
        diverged += [k for k in ("mse_1step", f"mse_{h}") if out[k] is None]
    rng = np.random.default_rng([spec.seed, 0x5EED])
    noise = {}
    for sigma in spec.noise_sigmas:
        eps = rng.standard_normal(test.u.shape) * sigma * u_std
        noisy = Dataset(test.x, test.u + eps, test.ts, dict(test.meta))
        noise[repr(float(sigma))] = finite(_evaluate(model, noisy, spec.noise_horizon)[1])
    out["noise"] = noise
    out["diverged"] = sorted(set(diverged))


def _trace(spec: CellSpec, model: Any, test: Any) -> dict[str, Any]:
    """The rollout of one state over test trajectory 0 (for the report's figure)."""
    from icndm_mpc.training import rollout

    state, steps = spec.trace
    names = list(test.meta.get("state_names", []))
    if state not in names:
        raise ConfigError(f"trace state: expected one of {names}, got {state!r}")
    j = names.index(state)
    pred = rollout(model, test.x[:1, 0], test.u[:1, :steps], test.ts)
    units = list(test.meta.get("state_units") or [""] * len(names))
    return {
        "state": state,
        "unit": units[j],
        "t": (np.arange(steps + 1) * test.ts).tolist(),
        "true": test.x[0, : steps + 1, j].tolist(),
        "pred": [finite(v) for v in pred[0, :, j]],
    }


def _compute_cell(spec: CellSpec) -> dict[str, Any]:
    """The cell's results (without the bookkeeping of :func:`run_cell`)."""
    import torch

    from icndm_mpc.data import Normalization, simulate_dataset, split

    # One thread per cell: the grid's parallelism is across cells, and it keeps runs identical
    # on any executor (the thread count changes the order of float reductions).
    torch.set_num_threads(1)
    out: dict[str, Any] = {}
    t = time.perf_counter()
    ds = simulate_dataset(
        spec.system, spec.data["n_trajectories"], spec.data["n_steps"], seed=spec.seed
    )
    train, val, test = split(ds, tuple(spec.data["fractions"]), seed=spec.seed)
    out["data_s"] = time.perf_counter() - t
    out["n_train_val_test"] = [train.n_trajectories, val.n_trajectories, test.n_trajectories]
    model = _train(spec, train, val, out)
    t = time.perf_counter()
    _errors(spec, model, test, Normalization.from_dataset(train).u_std, out)
    if spec.trace:
        out["trace"] = _trace(spec, model, test)
    out["eval_s"] = time.perf_counter() - t
    return out
