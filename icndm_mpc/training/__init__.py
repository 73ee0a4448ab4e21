"""Training of dynamics models (the ICNDM loss, docs/design.md 4), checkpoints, evaluation.

One concept per module:

- :mod:`~icndm_mpc.training.config`: :class:`TrainConfig`, :func:`load_train_config`
- :mod:`~icndm_mpc.training.build`: :func:`build_model` (a fresh model with the training
  split's normalisation)
- :mod:`~icndm_mpc.training.checkpoint`: the checkpoint folder (:func:`save_checkpoint`,
  :func:`load_checkpoint`, :func:`load_model`; layout in that module's docstring)
- :mod:`~icndm_mpc.training.sampling`: random training windows and contraction samples
- :mod:`~icndm_mpc.training.loop`: :func:`fit` and :class:`TrainResult`
- :mod:`~icndm_mpc.training.output`: where a run writes (``OUT.unfinished``, the lock, the swap)
- :mod:`~icndm_mpc.training.evaluation`: :func:`rollout`, :func:`evaluate`,
  :func:`certify_checkpoint`
"""

from __future__ import annotations

from icndm_mpc.training.build import build_model
from icndm_mpc.training.checkpoint import (
    CHECKPOINT_FORMAT,
    FORMAT_VERSION,
    load_checkpoint,
    load_model,
    save_checkpoint,
)
from icndm_mpc.training.config import TrainConfig, load_train_config
from icndm_mpc.training.evaluation import certify_checkpoint, evaluate, rollout
from icndm_mpc.training.loop import TrainResult, fit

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
