"""Export of dynamics models to CasADi: the prediction-model provider of every controller."""

from icndm_mpc.export.prediction import (
    DEFAULT_SYMBOLIC,
    EXPORTERS,
    FORMAT_VERSION,
    METHODS,
    METRIC_EXPORTERS,
    SYSTEM_EXPORTERS,
    GeneratedCode,
    PredictionModel,
    export_checkpoint,
    load_prediction_model,
    mlp_to_casadi,
    register_exporter,
    register_metric_exporter,
    register_system_exporter,
    to_casadi,
)

__all__ = [
    "PredictionModel",
    "GeneratedCode",
    "to_casadi",
    "mlp_to_casadi",
    "load_prediction_model",
    "export_checkpoint",
    "register_exporter",
    "register_metric_exporter",
    "register_system_exporter",
    "EXPORTERS",
    "METRIC_EXPORTERS",
    "SYSTEM_EXPORTERS",
    "DEFAULT_SYMBOLIC",
    "METHODS",
    "FORMAT_VERSION",
]
