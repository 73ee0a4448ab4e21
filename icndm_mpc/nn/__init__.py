"""Torch dynamics models and the registry that checkpoints and the CLI use to find them."""

from __future__ import annotations

from icndm_mpc.nn.base import DynamicsModel
from icndm_mpc.nn.baselines import DNN, ICODE, ControlSynthNODE, NeuralCDE, NeuralODE
from icndm_mpc.nn.icndm import ICNDM

__all__ = [
    "DynamicsModel",
    "ICNDM",
    "NeuralODE",
    "NeuralCDE",
    "ICODE",
    "ControlSynthNODE",
    "DNN",
    "MODEL_TYPES",
]

#: ``model_type`` (the ``--model`` name, stored in checkpoints) -> model class.
MODEL_TYPES: dict[str, type[DynamicsModel]] = {
    ICNDM.model_type: ICNDM,
    **{cls.model_type: cls for cls in (NeuralODE, NeuralCDE, ICODE, ControlSynthNODE, DNN)},
}
