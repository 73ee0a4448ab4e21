"""Training settings: :class:`TrainConfig` and :func:`load_train_config` (TOML or JSON)."""

from __future__ import annotations

import json
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from icndm_mpc._core.errors import ConfigError
from icndm_mpc._core.validate import from_mapping, positive

__all__ = ["ROLLOUT_METHODS", "TrainConfig", "load_train_config"]

#: torchdiffeq fixed-grid methods accepted for the training rollouts.
ROLLOUT_METHODS = ("rk4", "midpoint", "euler", "explicit_adams")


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
        if self.method not in ROLLOUT_METHODS:
            raise ConfigError(
                f"TrainConfig.method: expected one of {ROLLOUT_METHODS}, got {self.method!r}"
            )



def load_train_config(path: str | Path) -> tuple[TrainConfig, dict[str, Any]]:
    """Read a TOML or JSON training configuration.

    Top-level keys are :class:`TrainConfig` fields; an optional ``model`` table holds the model's
    hyper-parameters (constructor keywords). Unknown keys are rejected. A path names a file
    first, then a shipped one (``models/gem_icndm/train.toml`` from any folder).

    Returns
    -------
    config, model_kwargs
    """
    from icndm_mpc._core.resources import resolve

    path = resolve(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read the training config ({exc})") from exc
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: expected a UTF-8 training config, got the byte "
                          f"0x{exc.object[exc.start]:02x}, which is not UTF-8") from None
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

