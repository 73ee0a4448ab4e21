"""Training of dynamics models (the ICNDM loss of DESIGN.md section 4), checkpoints, evaluation.

``fit`` is generic over :class:`~icndm_mpc.nn.base.DynamicsModel`: the contraction terms
``L_c`` and ``L_u`` are added only for models that have a metric (``metric_normalized``).

Checkpoint folder (:func:`save_checkpoint`, :func:`load_model`)::

    MODEL_DIR/
      model.json    format, format_version, model_type, class, dimensions, hyper-parameters,
                    normalisation, domain, sample time, train config, dataset metadata
      weights.pt    the state dict (``torch.save``; loaded with ``weights_only=True``)
      card.json     training metrics, certificate, the command that regenerates the folder
      cert_data.npz recorded states and inputs (validation split) that start and drive the
                    certificate's trajectory pairs, so that ``icndm-mpc certify`` stays in the
                    operating range
      last.pt       (while/after training) optimiser, scheduler, RNG and history, for resume
"""

from __future__ import annotations

import copy
import json
import math
import time
import tomllib
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from icndm_mpc._validate import from_mapping, positive
from icndm_mpc.contraction import Certificate, Domain, certify, contraction_loss
from icndm_mpc.data import Dataset, Normalization
from icndm_mpc.errors import ConfigError, ModelFileError, ShapeError, TrainingError
from icndm_mpc.metrics import normalized_mse
from icndm_mpc.nn.base import DynamicsModel

__all__ = [
    "CHECKPOINT_FORMAT",
    "FORMAT_VERSION",
    "TrainConfig",
    "TrainResult",
    "build_model",
    "certify_checkpoint",
    "evaluate",
    "fit",
    "load_checkpoint",
    "load_model",
    "load_train_config",
    "rollout",
    "save_checkpoint",
]

#: Identifies a checkpoint folder written by this module.
CHECKPOINT_FORMAT = "icndm-mpc-model"
#: Version of the checkpoint layout; loading refuses any other.
FORMAT_VERSION = 1

_METHODS = ("rk4", "midpoint", "euler", "explicit_adams")


@dataclass(frozen=True)
class TrainConfig:
    """Settings of :func:`fit` (validated on construction; all rates in 1/s).

    Attributes
    ----------
    epochs, steps_per_epoch
        Optimiser steps = ``epochs * steps_per_epoch``; validation and checkpoint every epoch.
    batch_size, window
        Trajectory windows per step and their length in samples (``L_pred``).
    lr, lr_min, weight_decay
        AdamW learning rate, cosine-annealed to ``lr_min`` over all steps; weight decay.
    lambda_c, lambda_u
        Weights of ``L_c`` (spectral barrier) and ``L_u`` (input Jacobian).
    contraction_warmup
        Epochs at the start with ``L_pred`` only (the contraction terms off), so that the
        field is fitted before the metric has to agree with it.
    metric_warmup
        Epochs after ``contraction_warmup`` in which only the metric network is trained
        (the barrier's gradient would otherwise first deform the fitted field).
    beta
        Contraction rate of the final certificate and of the per-epoch monitor, 1/s.
    train_beta_factor
        The barrier is trained at ``train_beta_factor * beta`` (>= 1): ``relu(.)^2`` has no
        gradient once a sample reaches the boundary, so training at the certified rate leaves
        samples hovering at ``lambda_max = 0``; the margin pushes them strictly inside.
    barrier
        ``"paper"``: ``relu(lambda_max(Psi + beta M))^2``; ``"normalized"``: the same with the
        scale-invariant ``lambda_max(M^-1/2 Psi M^-1/2) + beta`` (see
        :func:`~icndm_mpc.contraction.spectral_barrier`).
    n_contraction
        Contraction samples per step: half data states jittered by ``margin``, half uniform in
        the domain (data box widened by ``margin``); inputs uniform in the input box.
    margin, input_margin
        Widening of the state and input boxes (the certified domain), as a fraction of the
        data range.
    sample_widening
        The uniform half of the contraction samples (states and inputs) comes from the domain
        widened by this further fraction of the data range, so that the domain's faces are
        interior points of the trained region (violations concentrate at unvisited faces).
    substeps, method
        Solver steps per sample and the torchdiffeq fixed-grid method of the rollouts.
    grad_clip
        Max gradient norm (0 disables clipping).
    val_horizon, val_windows
        Validation: rollout MSE on normalised states over ``val_windows`` windows of
        ``val_horizon`` samples (evenly spread, deterministic).
    monitor_samples
        Domain samples on which each epoch's violation fraction is measured. The best
        checkpoint is the one with the lowest validation error among the epochs without a
        violation, or the lowest validation error when every epoch violates.
    cert_samples, cert_pairs, cert_horizon
        Certificate written to ``card.json`` at the end (0 samples skips it).
    seed
        Seed of initialisation-independent randomness (windows, samples, certificate).
    threads
        ``torch.set_num_threads`` during training (0 leaves it alone).
    """

    epochs: int = 30
    steps_per_epoch: int = 20
    batch_size: int = 32
    window: int = 20
    lr: float = 3e-3
    lr_min: float = 1e-5
    weight_decay: float = 1e-4
    lambda_c: float = 1.0
    lambda_u: float = 1e-3
    contraction_warmup: int = 0
    metric_warmup: int = 0
    beta: float = 0.1
    train_beta_factor: float = 2.0
    barrier: str = "normalized"
    n_contraction: int = 256
    margin: float = 0.1
    input_margin: float = 0.0
    sample_widening: float = 0.1
    substeps: int = 1
    method: str = "rk4"
    grad_clip: float = 10.0
    val_horizon: int = 100
    val_windows: int = 32
    monitor_samples: int = 2048
    cert_samples: int = 20000
    cert_pairs: int = 32
    cert_horizon: int = 200
    seed: int = 0
    threads: int = 0

    def __post_init__(self) -> None:
        ints = {
            "epochs": 1, "steps_per_epoch": 1, "batch_size": 1, "window": 1,
            "contraction_warmup": 0, "metric_warmup": 0,
            "n_contraction": 2, "substeps": 1, "val_horizon": 1, "val_windows": 1,
            "monitor_samples": 1, "cert_samples": 0, "cert_pairs": 1, "cert_horizon": 1,
            "seed": 0, "threads": 0,
        }
        for name, low in ints.items():
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < low:
                raise ConfigError(f"TrainConfig.{name}: expected an integer >= {low}, got {v!r}")
            object.__setattr__(self, name, int(v))
        for name in ("lr", "beta"):
            object.__setattr__(self, name, positive(getattr(self, name), f"TrainConfig.{name}"))
        for name in ("lr_min", "weight_decay", "lambda_c", "lambda_u", "margin",
                     "input_margin", "sample_widening", "grad_clip"):
            v = positive(getattr(self, name), f"TrainConfig.{name}", allow_zero=True)
            object.__setattr__(self, name, v)
        factor = positive(self.train_beta_factor, "TrainConfig.train_beta_factor")
        if factor < 1.0:
            raise ConfigError(f"TrainConfig.train_beta_factor: expected >= 1, got {factor}")
        object.__setattr__(self, "train_beta_factor", factor)
        if self.lr_min > self.lr:
            raise ConfigError(f"TrainConfig.lr_min: expected <= lr = {self.lr}, got {self.lr_min}")
        if self.barrier not in ("paper", "normalized"):
            raise ConfigError(
                f"TrainConfig.barrier: expected 'paper' or 'normalized', got {self.barrier!r}"
            )
        if self.method not in _METHODS:
            raise ConfigError(
                f"TrainConfig.method: expected one of {_METHODS}, got {self.method!r}"
            )


@dataclass(frozen=True)
class TrainResult:
    """Outcome of :func:`fit`.

    Attributes
    ----------
    model
        The model with the best checkpoint's weights loaded (eval mode).
    history
        One dict per epoch: ``epoch``, ``loss``, ``l_pred``, ``l_c``, ``l_u``, ``val_mse``,
        ``violation_fraction``, ``seconds``.
    best_epoch, best_val_mse
        The kept checkpoint (epoch -1: the initial weights).
    initial_val_mse
        Validation error of the model before training (of the resumed run's start, for resume).
    certificate
        Certificate of the best model; ``None`` when ``cert_samples`` is 0 or the model has no
        metric (call :func:`~icndm_mpc.contraction.certify` on a baseline explicitly).
    out_dir
        Checkpoint folder, or ``None``.
    seconds
        Wall-clock training time (this call).
    """

    model: DynamicsModel
    history: tuple[dict[str, float], ...]
    best_epoch: int
    best_val_mse: float
    initial_val_mse: float
    certificate: Certificate | None
    out_dir: Path | None
    seconds: float


def load_train_config(path: str | Path) -> tuple[TrainConfig, dict[str, Any]]:
    """Read a TOML or JSON training configuration.

    Top-level keys are :class:`TrainConfig` fields; an optional ``model`` table holds the model's
    hyper-parameters (constructor keywords). Unknown keys are rejected.

    Returns
    -------
    config, model_kwargs
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the training config ({exc})") from exc
    try:
        data = json.loads(text) if path.suffix == ".json" else tomllib.loads(text)
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"{path}: not valid {'JSON' if path.suffix == '.json' else 'TOML'}: "
                          f"{exc}") from exc
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a table of settings, got {type(data).__name__}")
    data = dict(data)
    model_kwargs = data.pop("model", {})
    if not isinstance(model_kwargs, dict):
        raise ConfigError(f"{path}: [model]: expected a table, got {type(model_kwargs).__name__}")
    return from_mapping(TrainConfig, data, str(path)), dict(model_kwargs)


def build_model(
    model_type: str, train: Dataset, seed: int = 0, **hparams: Any
) -> DynamicsModel:
    """A fresh model of ``model_type`` with the normalisation of the training split.

    The weights are initialised after ``torch.manual_seed(seed)``.

    Raises
    ------
    ConfigError
        On an unknown model type or hyper-parameter.
    """
    from icndm_mpc.nn import MODEL_TYPES

    if model_type not in MODEL_TYPES:
        raise ConfigError(f"model: expected one of {sorted(MODEL_TYPES)}, got {model_type!r}")
    norm = Normalization.from_dataset(train).as_dict()
    torch.manual_seed(int(seed))
    try:
        return MODEL_TYPES[model_type](train.n_states, train.n_inputs, norm, **hparams)
    except TypeError as exc:
        raise ConfigError(f"model {model_type!r}: bad hyper-parameters {hparams}: {exc}") from exc


def rollout(
    model: DynamicsModel, x0: np.ndarray, u: np.ndarray, ts: float, substeps: int = 1
) -> np.ndarray:
    """Open-loop float64 rollout in numpy: ``x0`` (B, n), ``u`` (B, T, m) -> (B, T + 1, n)."""
    m64 = copy.deepcopy(model).double().eval()
    with torch.no_grad():
        out = m64.rollout(
            torch.as_tensor(np.asarray(x0, dtype=np.float64)),
            torch.as_tensor(np.asarray(u, dtype=np.float64)),
            float(ts), substeps=substeps,
        )
    return out.numpy()


def _check_data(model: DynamicsModel, ds: Dataset, name: str) -> None:
    if ds.n_states != model.n_states or ds.n_inputs != model.n_inputs:
        raise ShapeError(
            f"{name}: expected {model.n_states} states and {model.n_inputs} inputs (the model's), "
            f"got {ds.n_states} and {ds.n_inputs}"
        )


def _windows(ds: Dataset, horizon: int, count: int | None) -> tuple[np.ndarray, np.ndarray]:
    """Non-overlapping windows (x0, u, x) of ``horizon`` steps; ``count`` evenly picked."""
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
    """1-step and H-step open-loop rollout errors (DESIGN.md section 6).

    States are normalised by the model's folded-in (training) statistics. The H-step error
    averages over consecutive non-overlapping windows of ``horizon`` samples started from the
    measured state, over every predicted sample 1..H.

    Returns
    -------
    dict
        ``mse_1step``, ``mse_h``, ``horizon``, ``n_windows``, ``rmse_h`` (per state, physical
        units), ``range`` (per state, max - min of the dataset) and ``rmse_h_rel_range``.
    """
    _check_data(model, dataset, "dataset")
    if int(horizon) < 1:
        raise ConfigError(f"horizon: expected an integer >= 1, got {horizon!r}")
    horizon = int(horizon)
    norm = model.normalization()
    n, m = dataset.n_states, dataset.n_inputs
    x1 = dataset.x[:, :-1].reshape(-1, n)
    u1 = dataset.u.reshape(-1, 1, m)
    pred1 = rollout(model, x1, u1, dataset.ts, substeps)[:, 1]
    mse1 = normalized_mse(pred1, dataset.x[:, 1:].reshape(-1, n), norm["x_mean"], norm["x_std"])
    xw, uw = _windows(dataset, horizon, None)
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


# -- checkpoints -------------------------------------------------------------------------------


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def _write_json(path: Path, data: dict[str, Any]) -> None:
    text = json.dumps(_jsonable(data), indent=2) + "\n"
    _replace_via_tmp(path, lambda tmp: tmp.write_text(text))


def _replace_via_tmp(path: Path, write: Any) -> None:
    """``write(tmp)`` then rename ``tmp`` over ``path``; a failed write leaves no ``tmp``."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    try:
        write(tmp)
        tmp.replace(path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def save_checkpoint(
    model: DynamicsModel,
    path: str | Path,
    *,
    config: TrainConfig | None = None,
    dataset_meta: dict[str, Any] | None = None,
    ts: float | None = None,
    domain: Domain | None = None,
    card: dict[str, Any] | None = None,
    cert_data: Dataset | None = None,
) -> Path:
    """Write ``model`` into the checkpoint folder ``path`` (created; files replaced atomically).

    Parameters
    ----------
    model
        The model (its hyper-parameters and normalisation are recorded).
    path
        Folder.
    config
        Training settings.
    dataset_meta
        Metadata of the training dataset.
    ts
        Sample time of the data, s.
    domain
        Operating domain (state and input boxes) for :func:`~icndm_mpc.contraction.certify`.
    card
        Model card (training metrics, certificate, command); ``card.json`` is left as it is
        when omitted.
    cert_data
        Trajectories whose states and inputs start and drive the certificate's trajectory
        pairs (``cert_data.npz``).

    Returns
    -------
    pathlib.Path
        The folder.
    """
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    info = {
        "format": CHECKPOINT_FORMAT,
        "format_version": FORMAT_VERSION,
        "model_type": model.model_type,
        "model_class": type(model).__name__,
        "n_states": model.n_states,
        "n_inputs": model.n_inputs,
        "hparams": model.hparams(),
        "normalization": model.normalization(),
        "ts": ts,
        "domain": domain.to_json() if domain is not None else None,
        "train_config": asdict(config) if config is not None else None,
        "dataset_meta": dataset_meta or {},
    }
    state = {k: v.detach().cpu().float() for k, v in model.state_dict().items()}
    _replace_via_tmp(path / "weights.pt", lambda tmp: torch.save(state, tmp))
    _write_json(path / "model.json", info)
    if card is not None:
        _write_json(path / "card.json", card)
    if cert_data is not None:
        def write_cert(tmp: Path) -> None:
            with open(tmp, "wb") as fh:
                np.savez(fh, x=cert_data.x, u=cert_data.u)

        _replace_via_tmp(path / "cert_data.npz", write_cert)
    return path


def load_checkpoint(path: str | Path) -> tuple[DynamicsModel, dict[str, Any]]:
    """Load a checkpoint folder: the model (float32, eval mode) and its ``model.json`` record.

    Raises
    ------
    ModelFileError
        When the folder is missing, not a checkpoint, of another format version, of an unknown
        or mismatched model class, or its weights are corrupt or do not fit the model.
    """
    from icndm_mpc.nn import MODEL_TYPES

    path = Path(path)
    if not path.is_dir():
        raise ModelFileError(f"{path}: expected a model folder (with model.json), got no folder")
    info_path = path / "model.json"
    if not info_path.is_file():
        raise ModelFileError(f"{path}: not a model folder: expected model.json, found none")
    try:
        info = json.loads(info_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ModelFileError(f"{info_path}: corrupt: not readable JSON ({exc})") from exc
    if not isinstance(info, dict) or info.get("format") != CHECKPOINT_FORMAT:
        got = info.get("format") if isinstance(info, dict) else type(info).__name__
        raise ModelFileError(f"{info_path}: expected format {CHECKPOINT_FORMAT!r}, got {got!r}")
    if info.get("format_version") != FORMAT_VERSION:
        raise ModelFileError(
            f"{info_path}: expected format_version {FORMAT_VERSION}, "
            f"got {info.get('format_version')!r}"
        )
    mtype = info.get("model_type")
    if mtype not in MODEL_TYPES:
        raise ModelFileError(
            f"{info_path}: expected model_type in {sorted(MODEL_TYPES)}, got {mtype!r}"
        )
    cls = MODEL_TYPES[mtype]
    if info.get("model_class") != cls.__name__:
        raise ModelFileError(
            f"{info_path}: model_type {mtype!r} is class {cls.__name__!r}, "
            f"got model_class {info.get('model_class')!r}"
        )
    try:
        model = cls(
            int(info["n_states"]), int(info["n_inputs"]), info["normalization"], **info["hparams"]
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise ModelFileError(f"{info_path}: cannot rebuild the model: {exc!r}") from exc
    weights = path / "weights.pt"
    if not weights.is_file():
        raise ModelFileError(f"{path}: expected weights.pt, found none")
    try:
        state = torch.load(weights, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types on a damaged file
        raise ModelFileError(f"{weights}: corrupt: cannot be loaded ({exc})") from exc
    if not isinstance(state, dict):
        raise ModelFileError(f"{weights}: expected a state dict, got {type(state).__name__}")
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        first = str(exc).splitlines()[0]
        raise ModelFileError(f"{weights}: does not fit {cls.__name__}: {first} ...") from exc
    return model.eval(), info


def certify_checkpoint(
    path: str | Path,
    beta: float | None = None,
    n_samples: int = 20000,
    n_pairs: int = 32,
    horizon: int | None = None,
    seed: int = 0,
) -> Certificate:
    """Certificate of a checkpoint on its stored domain (training data box plus margin).

    ``beta`` defaults to the training config's; the pairs are started and driven by
    ``cert_data.npz`` when present (random states and inputs in the box otherwise);
    ``horizon`` defaults to the config's ``cert_horizon``, capped by the stored length.
    """
    model, info = load_checkpoint(path)
    cfg = info.get("train_config") or {}
    if info.get("domain") is None or info.get("ts") is None:
        raise ModelFileError(f"{path}: expected a domain and ts in model.json, found none")
    if beta is None:
        if "beta" not in cfg:
            raise ConfigError(f"{path}: no training beta recorded; pass beta explicitly")
        beta = float(cfg["beta"])
    inputs = states = None
    bank = Path(path) / "cert_data.npz"
    if bank.is_file():
        try:
            with np.load(bank, allow_pickle=False) as z:
                inputs, states = z["u"], z["x"]
        except (OSError, ValueError, KeyError) as exc:
            raise ModelFileError(f"{bank}: corrupt: {exc}") from exc
    if horizon is None:
        horizon = int(cfg.get("cert_horizon", 200))
        if inputs is not None:
            horizon = min(horizon, inputs.shape[1])
    return certify(model, Domain.from_json(info["domain"]), beta, float(info["ts"]),
                   n_samples=n_samples, n_pairs=n_pairs, horizon=horizon, inputs=inputs,
                   states=states, substeps=int(cfg.get("substeps", 1)), seed=seed)


def load_model(path: str | Path) -> DynamicsModel:
    """The torch model of checkpoint folder ``path`` (float32, eval mode; ``.double()`` it).

    ``model(x, u)`` returns ``xdot`` in physical units for ``x`` (B, n) and ``u`` (B, m).
    The dataset metadata (state/input names, units, exogenous inputs) is attached as
    ``model.meta`` so that :func:`icndm_mpc.export.to_casadi` carries it into the export.
    """
    model, info = load_checkpoint(path)
    model.meta = dict(info.get("dataset_meta") or {})
    return model


# -- fit ---------------------------------------------------------------------------------------


class _Sampler:
    """Random training windows and contraction samples (one numpy Generator, seeded)."""

    def __init__(self, train: Dataset, cfg: TrainConfig, domain: Domain) -> None:
        self.train, self.cfg, self.domain = train, cfg, domain
        self.states = train.x.reshape(-1, train.n_states)
        wide = Domain.from_data(train.x, train.u, cfg.margin + cfg.sample_widening,
                                cfg.input_margin + cfg.sample_widening)
        self.x_lo, self.x_hi = np.array(wide.x_low), np.array(wide.x_high)
        self.u_lo, self.u_hi = np.array(wide.u_low), np.array(wide.u_high)
        xr = np.array(domain.x_high) - np.array(domain.x_low)
        self.jitter = cfg.margin * xr / (1.0 + 2.0 * cfg.margin)  # margin * data range

    def windows(self, rng: np.random.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        ds, w = self.train, self.cfg.window
        i = rng.integers(0, ds.n_trajectories, self.cfg.batch_size)
        s = rng.integers(0, ds.n_steps - w + 1, self.cfg.batch_size)
        steps = s[:, None] + np.arange(w + 1)[None]
        x = ds.x[i[:, None], steps]
        u = ds.u[i[:, None], steps[:, :-1]]
        return (torch.as_tensor(x[:, 0], dtype=torch.float32),
                torch.as_tensor(u, dtype=torch.float32),
                torch.as_tensor(x, dtype=torch.float32))

    def contraction(self, rng: np.random.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        n = self.cfg.n_contraction
        half = n // 2
        lo, hi = np.array(self.domain.x_low), np.array(self.domain.x_high)
        xd = self.states[rng.integers(0, self.states.shape[0], half)]
        xd = np.clip(xd + rng.uniform(-1.0, 1.0, xd.shape) * self.jitter, lo, hi)
        xb = rng.uniform(self.x_lo, self.x_hi, (n - half, lo.size))
        ud = rng.uniform(np.array(self.domain.u_low), np.array(self.domain.u_high),
                         (half, self.domain.n_inputs))
        ub = rng.uniform(self.u_lo, self.u_hi, (n - half, self.domain.n_inputs))
        u = np.concatenate([ud, ub])
        return (torch.as_tensor(np.concatenate([xd, xb]), dtype=torch.float32),
                torch.as_tensor(u, dtype=torch.float32))


def _val_mse(model: DynamicsModel, xw: np.ndarray, uw: np.ndarray, ts: float,
             cfg: TrainConfig) -> float:
    with torch.no_grad():
        pred = model.rollout(torch.as_tensor(xw[:, 0], dtype=torch.float32),
                             torch.as_tensor(uw, dtype=torch.float32), ts,
                             cfg.substeps, cfg.method)
    norm = model.normalization()
    return normalized_mse(pred[:, 1:].double().numpy(), xw[:, 1:], norm["x_mean"], norm["x_std"])


def _violation(model: DynamicsModel, xm: torch.Tensor, um: torch.Tensor, beta: float) -> float:
    from icndm_mpc.contraction import psi, spectral_barrier, time_unit

    with torch.no_grad():
        p, m, _ = psi(model, xm, um)
        lam = spectral_barrier(p, m, beta * time_unit(model))
    return float((lam > 0).float().mean())


def fit(
    model: DynamicsModel,
    train: Dataset,
    val: Dataset,
    config: TrainConfig | None = None,
    out_dir: str | Path | None = None,
    *,
    resume: bool = False,
    command: str | None = None,
    progress: bool = True,
) -> TrainResult:
    """Train ``model`` on ``train`` with ``L_pred + lambda_c L_c + lambda_u L_u``.

    Parameters
    ----------
    model
        A :class:`~icndm_mpc.nn.base.DynamicsModel` whose normalisation comes from ``train``
        (see :func:`build_model`); trained in float32, in place.
    train, val
        Training and validation trajectories (split by trajectory).
    config
        Settings (defaults when omitted).
    out_dir
        Checkpoint folder: the best checkpoint (``weights.pt``, ``model.json``, ``card.json``) and
        ``last.pt`` (for ``resume``). ``None`` trains in memory.
    resume
        Continue from ``out_dir/last.pt`` (same config) up to ``config.epochs``.
    command
        The command line that regenerates the folder, recorded in ``card.json``.
    progress
        Show a tqdm bar with the three loss terms.

    Returns
    -------
    TrainResult

    Raises
    ------
    TrainingError
        On a non-finite loss (the last good checkpoint stays on disk and in the model), or when
        ``resume`` finds nothing to resume.
    ShapeError
        When the datasets do not match the model or are shorter than the windows.
    """
    from tqdm.auto import tqdm

    cfg = config or TrainConfig()
    _check_data(model, train, "train")
    _check_data(model, val, "val")
    if train.n_steps < cfg.window:
        raise ShapeError(f"train: expected >= {cfg.window} steps (window), got {train.n_steps}")
    val_h = min(cfg.val_horizon, val.n_steps)
    out = Path(out_dir) if out_dir is not None else None
    old_threads = torch.get_num_threads()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    t_start = time.perf_counter()
    try:
        domain = Domain.from_data(train.x, train.u, cfg.margin, cfg.input_margin)
        contracting = getattr(model, "metric_normalized", None) is not None
        if contracting and cfg.metric_warmup and not hasattr(model, "metric_net"):
            raise ConfigError(
                "metric_warmup: expected 0 for a model whose metric has no network of its own "
                f"(e.g. the ICNDM's flux form), got {cfg.metric_warmup}"
            )
        torch.manual_seed(cfg.seed)
        rng = np.random.default_rng(cfg.seed)
        sampler = _Sampler(train, cfg, domain)
        xv, uv = _windows(val, val_h, cfg.val_windows)
        xm, um = domain.sample(cfg.monitor_samples, cfg.seed + 1)
        xm = torch.as_tensor(xm, dtype=torch.float32)
        um = torch.as_tensor(um, dtype=torch.float32)
        model.float().train()
        opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(
            opt, T_max=cfg.epochs * cfg.steps_per_epoch, eta_min=cfg.lr_min
        )
        history: list[dict[str, float]] = []
        start_epoch = 0
        v_init = math.nan
        best = {"key": (math.inf, math.inf), "epoch": -1, "val": math.inf,
                "state": copy.deepcopy(model.state_dict())}

        def save_best(epoch_record: dict[str, float] | None) -> None:
            if out is None:
                return
            card = {
                "model_type": model.model_type,
                "best_epoch": best["epoch"],
                "metrics": epoch_record or {},
                "certificate": None,
                "command": command,
            }
            save_checkpoint(model, out, config=cfg, dataset_meta=train.meta, ts=train.ts,
                            domain=domain, card=card)

        if resume:
            if out is None or not (out / "last.pt").is_file():
                raise TrainingError(
                    f"resume: expected {out}/last.pt from an earlier run, found none"
                )
            st = torch.load(out / "last.pt", map_location="cpu", weights_only=False)
            if st.get("config") != asdict(cfg):
                raise TrainingError("resume: the config differs from the run in last.pt; "
                                    f"expected {st.get('config')}, got {asdict(cfg)}")
            model.load_state_dict(st["model"])
            opt.load_state_dict(st["optimizer"])
            sched.load_state_dict(st["scheduler"])
            rng.bit_generator.state = st["rng"]
            torch.set_rng_state(st["torch_rng"])
            history = list(st["history"])
            start_epoch = int(st["epoch"]) + 1
            v_init = float(st.get("initial_val", math.nan))
            best.update(key=tuple(st["best_key"]), epoch=st["best_epoch"], val=st["best_val"],
                        state=st["best_state"])
        else:
            # Epoch -1: the initial model is the first "last good checkpoint".
            v0 = v_init = _val_mse(model, xv, uv, train.ts, cfg)
            viol0 = _violation(model, xm, um, cfg.beta) if contracting else 0.0
            best.update(key=(float(viol0 > 0), v0), epoch=-1, val=v0)
            save_best({"epoch": -1, "val_mse": v0, "violation_fraction": viol0})

        total = cfg.epochs * cfg.steps_per_epoch
        bar = tqdm(total=total, initial=start_epoch * cfg.steps_per_epoch, disable=not progress,
                   desc="train", dynamic_ncols=True, leave=False)
        for epoch in range(start_epoch, cfg.epochs):
            t_ep = time.perf_counter()
            model.train()
            sums = np.zeros(4)
            for step in range(cfg.steps_per_epoch):
                x0, u, xt = sampler.windows(rng)
                pred = model.rollout(x0, u, train.ts, cfg.substeps, cfg.method)
                l_pred = ((pred[:, 1:] - xt[:, 1:]) / model.x_std).square().mean()
                warm = epoch < cfg.contraction_warmup
                if contracting and not warm and (cfg.lambda_c > 0 or cfg.lambda_u > 0):
                    xc, uc = sampler.contraction(rng)
                    l_c, l_u = contraction_loss(model, xc, uc, cfg.beta * cfg.train_beta_factor,
                                               cfg.barrier == "normalized")
                else:
                    l_c = l_u = torch.zeros((), dtype=l_pred.dtype)
                loss = l_pred + cfg.lambda_c * l_c + cfg.lambda_u * l_u
                terms = [t.detach().item() for t in (loss, l_pred, l_c, l_u)]
                if not all(math.isfinite(v) for v in terms):
                    model.load_state_dict(best["state"])
                    where = (f"the last good checkpoint (epoch {best['epoch']}) is in {out}"
                             if out is not None else "the model holds the last good weights "
                             f"(epoch {best['epoch']})")
                    raise TrainingError(
                        f"non-finite loss at epoch {epoch} step {step}: L = {terms[0]}, "
                        f"L_pred = {terms[1]}, L_c = {terms[2]}, L_u = {terms[3]}; {where}"
                    )
                opt.zero_grad(set_to_none=True)
                loss.backward()
                if contracting and not warm and epoch < cfg.contraction_warmup + cfg.metric_warmup:
                    metric_ids = {id(q) for q in model.metric_net.parameters()}
                    for q in model.parameters():
                        if id(q) not in metric_ids:
                            q.grad = None  # AdamW skips parameters without a gradient
                if cfg.grad_clip > 0:
                    torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
                opt.step()
                sched.step()
                sums += terms
                bar.update(1)
                bar.set_postfix(L_pred=f"{terms[1]:.3g}", L_c=f"{terms[2]:.3g}",
                                L_u=f"{terms[3]:.3g}")
            model.eval()
            v = _val_mse(model, xv, uv, train.ts, cfg)
            viol = _violation(model, xm, um, cfg.beta) if contracting else 0.0
            mean = sums / cfg.steps_per_epoch
            rec = {"epoch": epoch, "loss": mean[0], "l_pred": mean[1], "l_c": mean[2],
                   "l_u": mean[3], "val_mse": v, "violation_fraction": viol,
                   "lr": sched.get_last_lr()[0], "seconds": time.perf_counter() - t_ep}
            history.append(rec)
            key = (float(viol > 0), v)
            if math.isfinite(v) and key < best["key"]:
                best.update(key=key, epoch=epoch, val=v, state=copy.deepcopy(model.state_dict()))
                save_best(rec)
            if out is not None:
                torch.save({"model": model.state_dict(), "optimizer": opt.state_dict(),
                            "scheduler": sched.state_dict(), "rng": rng.bit_generator.state,
                            "torch_rng": torch.get_rng_state(), "history": history,
                            "epoch": epoch, "config": asdict(cfg), "best_key": list(best["key"]),
                            "best_epoch": best["epoch"], "best_val": best["val"],
                            "best_state": best["state"], "initial_val": v_init},
                           out / "last.pt.tmp")
                (out / "last.pt.tmp").replace(out / "last.pt")
            if progress:
                bar.write(f"epoch {epoch}: L_pred {mean[1]:.4g}  L_c {mean[2]:.3g}  "
                          f"L_u {mean[3]:.3g}  val_mse {v:.4g}  violations {100 * viol:.3g} %")
        bar.close()
        model.load_state_dict(best["state"])
        model.eval()
        cert = None
        if cfg.cert_samples > 0 and contracting:
            horizon = min(cfg.cert_horizon, val.n_steps)
            cert = certify(model, domain, cfg.beta, train.ts, n_samples=cfg.cert_samples,
                           n_pairs=cfg.cert_pairs, horizon=horizon, inputs=val.u, states=val.x,
                           substeps=cfg.substeps, seed=cfg.seed)
        seconds = time.perf_counter() - t_start
        if out is not None:
            # A small bank (<= 8 trajectories, 2 pair horizons) keeps the folder light.
            keep = min(val.n_steps, 2 * cfg.cert_horizon)
            cert_bank = Dataset(val.x[:8, : keep + 1], val.u[:8, :keep], val.ts)
            best_rec = next((h for h in history if h["epoch"] == best["epoch"]), {})
            card = {
                "model_type": model.model_type,
                "best_epoch": best["epoch"],
                "metrics": best_rec,
                "train_seconds": seconds,
                "torch_threads": torch.get_num_threads(),
                "certificate": cert.to_json() if cert is not None else None,
                "command": command,
                "history": history,
            }
            save_checkpoint(model, out, config=cfg, dataset_meta=train.meta, ts=train.ts,
                            domain=domain, card=card, cert_data=cert_bank)
        return TrainResult(model=model, history=tuple(history), best_epoch=int(best["epoch"]),
                           best_val_mse=float(best["val"]),
                           initial_val_mse=float(v_init), certificate=cert, out_dir=out,
                           seconds=seconds)
    finally:
        torch.set_num_threads(old_threads)

