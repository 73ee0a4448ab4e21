"""Fresh models: :func:`build_model` (the one place a model gets its training normalisation)."""

from __future__ import annotations

from typing import Any

import torch

from icndm_mpc._core.errors import ConfigError
from icndm_mpc.data import Dataset, Normalization
from icndm_mpc.nn.base import DynamicsModel

__all__ = ["build_model"]


def build_model(
    model_type: str, train: Dataset, seed: int = 0, **hparams: Any
) -> DynamicsModel:
    """A fresh model of ``model_type`` with the normalisation of the training split.

    Parameters
    ----------
    model_type
        A key of :data:`icndm_mpc.nn.MODEL_TYPES`.
    train
        The training split; its statistics are folded into the model
        (:class:`~icndm_mpc.data.Normalization`).
    seed
        The weights are initialised after ``torch.manual_seed(seed)``.
    **hparams
        Constructor keywords of the model class (architecture).

    Returns
    -------
    DynamicsModel
        The model, float32, in training mode.

    Raises
    ------
    ConfigError
        On an unknown model type or hyper-parameter.
    """
    from icndm_mpc.nn import MODEL_TYPES  # the registry, looked up at call time

    if model_type not in MODEL_TYPES:
        raise ConfigError(f"model: expected one of {sorted(MODEL_TYPES)}, got {model_type!r}")
    norm = Normalization.from_dataset(train).as_dict()
    torch.manual_seed(int(seed))
    try:
        return MODEL_TYPES[model_type](train.n_states, train.n_inputs, norm, **hparams)
    except TypeError as exc:
        raise ConfigError(f"model {model_type!r}: bad hyper-parameters {hparams}: {exc}") from exc
