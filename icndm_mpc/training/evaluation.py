"""Evaluation of trained models: open-loop :func:`rollout`, :func:`evaluate` (1-step and
H-step errors, docs/design.md section 6) and :func:`certify_checkpoint`."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np
import torch

from icndm_mpc._core.errors import ConfigError, ModelFileError, ShapeError
from icndm_mpc._core.validate import as_array
from icndm_mpc.contraction import Certificate, Domain, certify, rated_domain
from icndm_mpc.data import Dataset
from icndm_mpc.nn.base import DynamicsModel
from icndm_mpc.training.checkpoint import load_checkpoint
from icndm_mpc.training.config import TrainConfig

__all__ = ["normalized_mse", "val_mse", "violation_fraction", "certify_checkpoint",
           "certificate_coverage", "check_dataset", "check_same_data", "data_coverage",
           "evaluate", "rollout", "rollout_windows"]


def normalized_mse(
    pred: np.ndarray, true: np.ndarray, x_mean: np.ndarray, x_std: np.ndarray
) -> float:
    """Mean squared error on states normalised by the training set's mean and std.

    Parameters
    ----------
    pred, true
        Arrays of the same shape ``(..., n)`` in physical units.
    x_mean, x_std
        Training-set statistics, shape (n,).

    Returns
    -------
    float
        ``mean(((pred - true) / x_std) ** 2)`` (the mean cancels; it is taken for symmetry
        with the normalisation of the models and checked for shape).
    """
    pred = as_array(pred, "pred", finite=False)
    true = as_array(true, "true")
    if pred.shape != true.shape:
        raise ShapeError(f"pred: expected shape {true.shape} (as true), got {pred.shape}")
    n = true.shape[-1]
    x_mean = as_array(x_mean, "x_mean", (n,))
    x_std = as_array(x_std, "x_std", (n,))
    if np.any(x_std <= 0):
        raise ConfigError(f"x_std: expected standard deviations > 0, got {x_std.tolist()}")
    err = ((pred - x_mean) - (true - x_mean)) / x_std
    return float(np.mean(err**2))


def val_mse(model: DynamicsModel, xw: np.ndarray, uw: np.ndarray, ts: float,
            cfg: TrainConfig) -> float:
    """Validation error: rollout MSE on normalised states over the windows ``xw``, ``uw``.

    Parameters
    ----------
    model
        The model (rolled out in float32 as trained, with ``cfg.substeps`` and ``cfg.method``).
    xw, uw
        Windows of :func:`~icndm_mpc.training.evaluation.rollout_windows`.
    ts
        Sample time, s.
    cfg
        The training settings.

    Returns
    -------
    float
    """
    with torch.no_grad():
        pred = model.rollout(torch.as_tensor(xw[:, 0], dtype=torch.float32),
                             torch.as_tensor(uw, dtype=torch.float32), ts,
                             cfg.substeps, cfg.method)
    norm = model.normalization()
    return normalized_mse(pred[:, 1:].double().numpy(), xw[:, 1:], norm["x_mean"], norm["x_std"])


def violation_fraction(model: DynamicsModel, xm: torch.Tensor, um: torch.Tensor,
                       beta: float) -> float:
    """Fraction of the samples ``xm``, ``um`` where the model is not contracting at ``beta``.

    Parameters
    ----------
    model
        A model with a metric (``has_metric``).
    xm, um
        States and inputs, physical units.
    beta
        Contraction rate, 1/s.

    Returns
    -------
    float
    """
    from icndm_mpc.contraction import psi, spectral_barrier, time_unit

    with torch.no_grad():
        p, m, _ = psi(model, xm, um)
        lam = spectral_barrier(p, m, beta * time_unit(model))
    return float((lam > 0).float().mean())


def rollout(
    model: DynamicsModel, x0: np.ndarray, u: np.ndarray, ts: float, substeps: int = 1
) -> np.ndarray:
    """Open-loop float64 rollout in numpy: ``x0`` (B, n), ``u`` (B, T, m) -> (B, T + 1, n).

    Parameters
    ----------
    model
        The model (a float64 copy is rolled out; ``model`` is left as it is).
    x0
        Initial states (B, n), physical units.
    u
        Zero-order-held inputs (B, T, m).
    ts
        Sample time, s.
    substeps
        Solver steps per sample.

    Returns
    -------
    numpy.ndarray
        States at the sample instants, (B, T + 1, n).
    """
    m64 = copy.deepcopy(model).double().eval()
    with torch.no_grad():
        out = m64.rollout(
            torch.as_tensor(np.asarray(x0, dtype=np.float64)),
            torch.as_tensor(np.asarray(u, dtype=np.float64)),
            float(ts), substeps=substeps,
        )
    return out.numpy()


def check_dataset(model: DynamicsModel, ds: Dataset, name: str) -> None:
    """Raise :class:`~icndm_mpc._core.errors.ShapeError` unless ``ds`` has the model's dimensions.

    Parameters
    ----------
    model, ds
        The model and the dataset.
    name
        The dataset's name in the message.
    """
    if ds.n_states != model.n_states or ds.n_inputs != model.n_inputs:
        raise ShapeError(
            f"{name}: expected {model.n_states} states and {model.n_inputs} inputs (the model's), "
            f"got {ds.n_states} and {ds.n_inputs}"
        )


def _motor(meta: dict[str, Any]) -> tuple[Any, Any]:
    """``(motor name, plant parameters)`` of dataset metadata (``None`` where not recorded)."""
    motor = meta.get("motor") if isinstance(meta.get("motor"), dict) else {}
    return motor.get("name"), motor.get("params", meta.get("params"))


def check_same_data(info: dict[str, Any], ds: Dataset, where: str) -> None:
    """Raise :class:`ConfigError` unless ``ds`` is data of the model's kind (``info``:
    its ``model.json``): the same sample time, names, units and (where both record one) motor.

    Parameters
    ----------
    info
        The checkpoint's ``model.json`` record.
    ds
        The dataset.
    where
        The dataset's name in the message.
    """
    meta = dict(info.get("dataset_meta") or {})
    ts = info.get("ts")
    if ts is not None and not np.isclose(ds.ts, float(ts), rtol=1e-9, atol=0.0):
        raise ConfigError(f"{where}: expected data sampled at ts = {float(ts):g} s (the model's), "
                          f"got ts = {ds.ts:g} s")
    for key in ("state_names", "state_units", "input_names", "input_units", "exogenous_inputs"):
        if key in meta and key in ds.meta and list(meta[key]) != list(ds.meta[key]):
            raise ConfigError(f"{where}: expected {key} {list(meta[key])} (the model's), got "
                              f"{list(ds.meta[key])}")
    (name_m, par_m), (name_d, par_d) = _motor(meta), _motor(ds.meta)
    if name_m is not None and name_d is not None and name_m != name_d:
        raise ConfigError(f"{where}: expected data of motor {name_m!r} (the model's), got motor "
                          f"{name_d!r}")
    if par_m is not None and par_d is not None and par_m != par_d:
        diff = [k for k in sorted(set(par_m) | set(par_d)) if par_m.get(k) != par_d.get(k)]
        shown = ", ".join(f"{k} = {par_d.get(k)!r} (model: {par_m.get(k)!r})" for k in diff[:4])
        raise ConfigError(f"{where}: expected data of the model's motor, got other motor "
                          f"parameters: {shown}")


def rollout_windows(
    ds: Dataset, horizon: int, count: int | None
) -> tuple[np.ndarray, np.ndarray]:
    """Consecutive non-overlapping windows of ``horizon`` steps of every trajectory.

    Parameters
    ----------
    ds
        Trajectories.
    horizon
        Samples per window.
    count
        Keep this many windows, evenly spread over all of them (deterministic); ``None``: all.

    Returns
    -------
    x, u
        States (W, horizon + 1, n), the first of each the window's start, and inputs
        (W, horizon, m).

    Raises
    ------
    ShapeError
        When the trajectories are shorter than ``horizon``.
    """
    if ds.n_steps < horizon:
        raise ShapeError(f"dataset: expected >= {horizon} steps per trajectory, got {ds.n_steps}")
    starts = np.arange(0, ds.n_steps - horizon + 1, horizon)
    pairs = [(i, s) for i in range(ds.n_trajectories) for s in starts]
    if count is not None and count < len(pairs):
        pick = np.linspace(0, len(pairs) - 1, count).round().astype(int)
        pairs = [pairs[p] for p in pick]
    u = np.stack([ds.u[i, s : s + horizon] for i, s in pairs])
    x = np.stack([ds.x[i, s : s + horizon + 1] for i, s in pairs])
    return x, u


def evaluate(
    model: DynamicsModel, dataset: Dataset, horizon: int, substeps: int = 1
) -> dict[str, Any]:
    """1-step and H-step open-loop rollout errors (docs/design.md section 6).

    States are normalised by the model's folded-in (training) statistics. The H-step error
    averages over consecutive non-overlapping windows of ``horizon`` samples started from the
    measured state, over every predicted sample 1..H.

    Parameters
    ----------
    model
        The model (evaluated in float64).
    dataset
        Trajectories with the model's dimensions, at least ``horizon`` samples long.
    horizon
        Rollout horizon H in samples.
    substeps
        Solver steps per sample.

    Returns
    -------
    dict
        ``mse_1step``, ``mse_h``, ``horizon``, ``n_windows``, ``rmse_h`` (per state, physical
        units), ``range`` (per state, max - min of the dataset) and ``rmse_h_rel_range``.
    """
    check_dataset(model, dataset, "dataset")
    if int(horizon) < 1:
        raise ConfigError(f"horizon: expected an integer >= 1, got {horizon!r}")
    horizon = int(horizon)
    norm = model.normalization()
    n, m = dataset.n_states, dataset.n_inputs
    x1 = dataset.x[:, :-1].reshape(-1, n)
    u1 = dataset.u.reshape(-1, 1, m)
    pred1 = rollout(model, x1, u1, dataset.ts, substeps)[:, 1]
    mse1 = normalized_mse(pred1, dataset.x[:, 1:].reshape(-1, n), norm["x_mean"], norm["x_std"])
    xw, uw = rollout_windows(dataset, horizon, None)
    pred = rollout(model, xw[:, 0], uw, dataset.ts, substeps)
    mse_h = normalized_mse(pred[:, 1:], xw[:, 1:], norm["x_mean"], norm["x_std"])
    rmse = np.sqrt(np.mean((pred[:, 1:] - xw[:, 1:]) ** 2, axis=(0, 1)))
    rng = dataset.x.reshape(-1, n).max(0) - dataset.x.reshape(-1, n).min(0)
    return {
        "mse_1step": mse1,
        "mse_h": mse_h,
        "horizon": horizon,
        "n_windows": int(xw.shape[0]),
        "rmse_h": rmse.tolist(),
        "range": rng.tolist(),
        "rmse_h_rel_range": (rmse / np.maximum(rng, 1e-300)).tolist(),
    }


def certify_checkpoint(
    path: str | Path,
    beta: float | None = None,
    n_samples: int = 20000,
    n_pairs: int = 32,
    horizon: int | None = None,
    seed: int = 0,
) -> Certificate:
    """Certificate of a checkpoint on its stored domain (training data box plus margin).

    Parameters
    ----------
    path
        A checkpoint folder (:func:`~icndm_mpc.training.save_checkpoint`).
    beta
        Contraction rate, 1/s; the training config's ``beta`` when omitted.
    n_samples, n_pairs
        Domain samples of the spectral check and trajectory pairs of the rollout check.
    horizon
        Least pair horizon in samples (the config's ``cert_horizon`` when omitted); pairs run
        at least 50 model time units, see :func:`~icndm_mpc.contraction.certify`.
    seed
        Seed of the samples.

    Returns
    -------
    Certificate
        On the stored domain with the inputs widened to the motor's rated range (from the
        dataset's metadata), pairs drawn over that whole domain.

    Raises
    ------
    ModelFileError
        When the folder is not a checkpoint or lacks a domain, ``ts`` or a readable bank.
    ConfigError
        When ``beta`` is omitted and no training ``beta`` is recorded.
    """
    model, info = load_checkpoint(path)
    cfg = info.get("train_config") or {}
    if info.get("domain") is None or info.get("ts") is None:
        raise ModelFileError(f"{path}: expected a domain and ts in model.json, found none")
    if beta is None:
        if "beta" not in cfg:
            raise ConfigError(f"{path}: no training beta recorded; pass beta explicitly")
        beta = float(cfg["beta"])
    meta = info.get("dataset_meta") or {}
    # the stored domain is the training data's box; inputs are certified over the rated range
    domain = rated_domain(Domain.from_json(info["domain"]), meta,
                          float(cfg.get("input_margin", 0.0)))
    if horizon is None:
        horizon = int(cfg.get("cert_horizon", 200))
    return certify(model, domain, beta, float(info["ts"]), n_samples=n_samples, n_pairs=n_pairs,
                   horizon=horizon, meta=meta, substeps=int(cfg.get("substeps", 1)), seed=seed)



def _units(info: dict[str, Any]) -> dict[str, str]:
    """Variable name -> unit of a ``model.json`` record (where its dataset recorded them)."""
    meta = info.get("dataset_meta") or {}
    out = {}
    for names, units in (("state_names", "state_units"), ("input_names", "input_units")):
        out.update(zip(meta.get(names) or [], meta.get(units) or [], strict=False))
    return out


def certificate_coverage(path: str | Path, cert: Certificate) -> dict[str, Any]:
    """The data region of checkpoint ``path`` beside the domain ``cert`` certified
    (:func:`icndm_mpc.data.coverage.compare_regions`; ``data_region`` added: the data's
    box per variable); ``{"unavailable": reason}`` where the record does not name them (the
    certificate stands without it)."""
    from icndm_mpc.data.coverage import compare_regions, data_region, region_from_box

    info = load_checkpoint(path)[1]
    try:
        data = data_region(info)
        names = list(data)
        n = int(info.get("n_states", len(cert.domain["x_low"])))
        certified = region_from_box(cert.domain, names[:n], names[n:])
    except ConfigError as exc:
        return {"unavailable": str(exc)}
    return {**compare_regions(certified, data, _units(info)),
            "data_region": {k: list(v) for k, v in data.items()}}


def data_coverage(info: dict[str, Any], ds: Dataset) -> dict[str, Any]:
    """The samples of ``ds`` (every state and input sample) outside the data region of the
    model whose ``model.json`` record is ``info``
    (:func:`icndm_mpc.data.coverage.outside_region`)."""
    from icndm_mpc.data.coverage import data_region, outside_region

    region = data_region(info)
    names = list(region)
    n = ds.n_states
    if len(names) != n + ds.n_inputs:
        raise ShapeError(f"data coverage: expected {len(names) - n} inputs (the model's), got "
                         f"{ds.n_inputs}")
    # a state sample and the input held from it are one sample: the last state has no input
    values = {name: ds.x[:, :-1, k] for k, name in enumerate(names[:n])}
    values.update({name: ds.u[..., k] for k, name in enumerate(names[n:])})
    return outside_region(values, region)
