"""icndm-mpc: contracting neural ODE models (ICNDM) exported to CasADi for MPC of a PMSM.

The public API, stage by stage (plant -> dataset -> train -> certify -> export -> controller ->
closed loop -> report). Everything else is reached through its module.

The names are imported lazily (PEP 562): ``import icndm_mpc`` or ``import icndm_mpc.export``
loads no torch, osqp or matplotlib until a name that needs them is used.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # the eager imports, for type checkers and IDEs
    from icndm_mpc._core.errors import (
        ConfigError,
        DataFileError,
        ExportError,
        IcndmError,
        ModelFileError,
        NonFiniteError,
        ShapeError,
        SolverError,
        TrainingError,
    )
    from icndm_mpc.campaigns.facade import make_controller
    from icndm_mpc.closedloop.report import render_report
    from icndm_mpc.closedloop.sim import ClosedLoopResult, SimSettings, closed_loop
    from icndm_mpc.contraction import Certificate, Domain, certify
    from icndm_mpc.control.base import Action, Controller, load_settings
    from icndm_mpc.control.compiled.backends import make_rti
    from icndm_mpc.control.mpc import NMPC
    from icndm_mpc.control.pi import PIController, design_pi
    from icndm_mpc.control.rti import RTIController
    from icndm_mpc.control.settings import NMPCSettings, PISettings, RTISettings
    from icndm_mpc.data import (
        Dataset,
        Normalization,
        load_dataset,
        save_dataset,
        simulate_dataset,
        split,
    )
    from icndm_mpc.export import PredictionModel, load_prediction_model, to_casadi
    from icndm_mpc.nn import ICNDM, MODEL_TYPES, DynamicsModel
    from icndm_mpc.plants import SYSTEM_NAMES, System, get_system
    from icndm_mpc.plants.motor import Motor, load_motor
    from icndm_mpc.plants.pmsm import PMSMNominal, PMSMParams, PMSMPlant, PMSMTruth
    from icndm_mpc.training import TrainConfig, TrainResult, evaluate, fit, load_model

__version__ = "0.1.0"

#: public name -> the module that defines it
_SOURCES: dict[str, str] = {
    **dict.fromkeys(("Certificate", "Domain", "certify"), "contraction"),
    **dict.fromkeys(("Action", "Controller", "load_settings"), "control.base"),
    **dict.fromkeys(("NMPC",), "control.mpc"),
    **dict.fromkeys(("PIController", "design_pi"), "control.pi"),
    **dict.fromkeys(("RTIController",), "control.rti"),
    **dict.fromkeys(("RTISettings", "NMPCSettings", "PISettings"), "control.settings"),
    "make_rti": "control.compiled.backends",
    **dict.fromkeys(
        ("Dataset", "Normalization", "load_dataset", "save_dataset", "simulate_dataset", "split"),
        "data",
    ),
    **dict.fromkeys(
        ("ConfigError", "DataFileError", "ExportError", "IcndmError", "ModelFileError",
         "NonFiniteError", "ShapeError", "SolverError", "TrainingError"),
        "_core.errors",
    ),
    **dict.fromkeys(("PredictionModel", "load_prediction_model", "to_casadi"), "export"),
    **dict.fromkeys(("ICNDM", "MODEL_TYPES", "DynamicsModel"), "nn"),
    "render_report": "closedloop.report",
    **dict.fromkeys(("ClosedLoopResult", "SimSettings", "closed_loop"), "closedloop.sim"),
    **dict.fromkeys(("SYSTEM_NAMES", "System", "get_system"), "plants"),
    **dict.fromkeys(("PMSMNominal", "PMSMParams", "PMSMPlant", "PMSMTruth"), "plants.pmsm"),
    **dict.fromkeys(("TrainConfig", "TrainResult", "evaluate", "fit", "load_model"), "training"),
    **dict.fromkeys(("Motor", "load_motor"), "plants.motor"),
    "make_controller": "campaigns.facade",
}

__all__ = [
    "Action",
    "Certificate",
    "ClosedLoopResult",
    "ConfigError",
    "Controller",
    "DataFileError",
    "Dataset",
    "Domain",
    "DynamicsModel",
    "ExportError",
    "ICNDM",
    "IcndmError",
    "MODEL_TYPES",
    "ModelFileError",
    "Motor",
    "NMPC",
    "NMPCSettings",
    "NonFiniteError",
    "Normalization",
    "PIController",
    "PISettings",
    "PMSMNominal",
    "PMSMParams",
    "PMSMPlant",
    "PMSMTruth",
    "PredictionModel",
    "RTIController",
    "RTISettings",
    "SYSTEM_NAMES",
    "ShapeError",
    "SimSettings",
    "SolverError",
    "System",
    "TrainConfig",
    "TrainResult",
    "TrainingError",
    "certify",
    "closed_loop",
    "design_pi",
    "evaluate",
    "fit",
    "get_system",
    "load_dataset",
    "load_model",
    "load_motor",
    "load_prediction_model",
    "load_settings",
    "make_controller",
    "make_rti",
    "render_report",
    "save_dataset",
    "simulate_dataset",
    "split",
    "to_casadi",
]


def __getattr__(name: str) -> Any:
    """Import the module of a public name on first use (PEP 562)."""
    source = _SOURCES.get(name)
    if source is None:
        raise AttributeError(f"module 'icndm_mpc' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"icndm_mpc.{source}"), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
