"""Torch dynamics models and the registry that checkpoints and the CLI use to find them.

The names are imported lazily (PEP 562): importing :mod:`icndm_mpc.nn.casadi_layers` (the
CasADi side of the models, which :mod:`icndm_mpc.export` uses) imports no torch.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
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

_SOURCES = {"DynamicsModel": "base", "ICNDM": "icndm",
            **dict.fromkeys(("NeuralODE", "NeuralCDE", "ICODE", "ControlSynthNODE", "DNN"),
                            "baselines")}


def _model_types() -> dict[str, type]:
    """``model_type`` (the ``--model`` name, stored in checkpoints) -> model class."""
    from icndm_mpc.nn.baselines import DNN, ICODE, ControlSynthNODE, NeuralCDE, NeuralODE
    from icndm_mpc.nn.icndm import ICNDM

    return {ICNDM.model_type: ICNDM,
            **{c.model_type: c for c in (NeuralODE, NeuralCDE, ICODE, ControlSynthNODE, DNN)}}


def __getattr__(name: str) -> Any:
    """Import a name's module on first use (``MODEL_TYPES``: the registry, built once)."""
    if name == "MODEL_TYPES":
        value: Any = _model_types()
    elif name in _SOURCES:
        value = getattr(importlib.import_module(f"icndm_mpc.nn.{_SOURCES[name]}"), name)
    else:
        raise AttributeError(f"module 'icndm_mpc.nn' has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
