"""icndm-mpc: contracting neural ODE models (ICNDM) exported to CasADi for MPC of a PMSM.

The public API, stage by stage (plant -> dataset -> train -> certify -> export -> controller ->
closed loop -> report). Everything else is reached through its module.
"""

from icndm_mpc.contraction import Certificate, Domain, certify
from icndm_mpc.control.base import Action, Controller, load_settings
from icndm_mpc.control.mpc import NMPC, NMPCSettings
from icndm_mpc.control.pi import PIController, PISettings, design_pi
from icndm_mpc.control.rti import RTIController, RTISettings
from icndm_mpc.data import (
    Dataset,
    Normalization,
    load_dataset,
    save_dataset,
    simulate_dataset,
    split,
)
from icndm_mpc.errors import (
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
from icndm_mpc.export import PredictionModel, load_prediction_model, to_casadi
from icndm_mpc.nn import ICNDM, MODEL_TYPES, DynamicsModel
from icndm_mpc.report import render_report
from icndm_mpc.sim import ClosedLoopResult, SimSettings, closed_loop
from icndm_mpc.systems import SYSTEM_NAMES, System, get_system
from icndm_mpc.systems.pmsm import PMSMNominal, PMSMParams, PMSMPlant, PMSMTruth
from icndm_mpc.training import TrainConfig, TrainResult, evaluate, fit, load_model

__version__ = "0.1.0"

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
    "load_prediction_model",
    "load_settings",
    "render_report",
    "save_dataset",
    "simulate_dataset",
    "split",
    "to_casadi",
]
