"""Export of dynamics models to CasADi: the prediction-model provider of every controller.

:func:`to_casadi` turns a torch :class:`~icndm_mpc.nn.base.DynamicsModel` (MLP weights become
float64 constant matrices) or a physics plant (:class:`~icndm_mpc.plants.base.System`) into a
:class:`PredictionModel`: the continuous ``f(x, u)``, the discrete RK4 step ``F(x, u)``, its
Jacobians, the ICNDM metric, all in physical units with the normalisation folded in. No torch is
needed at run time: :meth:`PredictionModel.save` writes a file that ``casadi.Function.load`` reads,
and importing this package imports no torch.

Modules: :mod:`~icndm_mpc.export.prediction` (the model), :mod:`~icndm_mpc.export.files` (its
file), :mod:`~icndm_mpc.export.codegen` (C code, compiled and cached),
:mod:`~icndm_mpc.nn.casadi_layers` (torch layers to CasADi), :mod:`~icndm_mpc.export.convert`
(``to_casadi``, ``export_checkpoint``).
"""

from icndm_mpc.export.codegen import CompiledFunction, CompiledLibrary, compile_library
from icndm_mpc.export.convert import (
    DEFAULT_SYMBOLIC,
    EXPORTERS,
    METRIC_EXPORTERS,
    export_checkpoint,
    register_exporter,
    register_metric_exporter,
    to_casadi,
)
from icndm_mpc.export.files import FORMAT_VERSION
from icndm_mpc.export.prediction import (
    METHODS,
    GeneratedCode,
    PredictionModel,
    load_prediction_model,
)
from icndm_mpc.nn.casadi_layers import mlp_to_casadi

__all__ = [
    "PredictionModel",
    "GeneratedCode",
    "to_casadi",
    "mlp_to_casadi",
    "load_prediction_model",
    "export_checkpoint",
    "register_exporter",
    "register_metric_exporter",
    "EXPORTERS",
    "METRIC_EXPORTERS",
    "DEFAULT_SYMBOLIC",
    "METHODS",
    "FORMAT_VERSION",
    "CompiledFunction",
    "CompiledLibrary",
    "compile_library",
]
