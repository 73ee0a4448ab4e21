"""A converged SQP at RTI speed: the compiled RTI iterating to a tolerance (``sqp-c``).

:class:`CompiledSQPController` is :class:`~icndm_mpc.control.compiled.CompiledRTIController` with
four changes that make its fixed point the NMPC's solution (:class:`~icndm_mpc.control.mpc
.NMPC`, the reference):

* the voltage circle is linearised at the iterate, ``2 ub.u <= rho^2 + |ub|^2`` per step
  (``circle = "linearized"`` of :mod:`~icndm_mpc.control.qp`); the circumscribed polygon
  stays as a bound, so a QP never plans far outside the circle. A converged iterate meets the
  exact circle, not the inscribed polygon, which loses ``1 - cos(pi / sides)`` of the radius;
* after the RTI's QP (linearised along the shifted previous solution) the model, the current
  limit and the circle are relinearised at the new iterate and the QP is solved again, up to
  ``sqp_iterations`` more times, until no input moves by more than ``sqp_tol`` (a fraction of
  ``u_max``) from one iterate to the next;
* the RTI's early stop on the first stage's prediction (``sqp_prediction_tol``) is off:
  :func:`~icndm_mpc.control.settings.sqp_settings` takes the SQP's 0, not the RTI file's;
* globalisation by a step limit: an SQP step (after the first QP) that moves an input by more
  than ``sqp_step_limit * u_max`` is scaled back to that length (primal, dual and the predicted
  states alike). The Gauss-Newton Hessian (the exact cost Hessian) is positive definite, and the
  model contracts, so short steps from the shifted solution converge; the limit only tames the
  torque reversals, where the first relinearisation moves the trajectory furthest.

Each SQP iteration is one evaluation of the compiled QP data and one warm-started QP solve
(DAQP from the last working set, or OSQP from its last iterate),
all inside the one C call per sample. Without convergence after ``sqp_iterations`` the last
iterate is used and ``Action.info["converged"]`` is false (``info["qps"]``: QPs solved,
``info["sqp_step"]``: the last step).
"""

from __future__ import annotations

from typing import Any

from icndm_mpc._core.errors import ConfigError
from icndm_mpc.control.compiled.controller import DEFAULT_FORM, CompiledRTIController
from icndm_mpc.control.settings import SQPSettings

__all__ = ["CompiledSQPController"]


class CompiledSQPController(CompiledRTIController):
    """SQP iterated to a tolerance in one generated C call per sample (module docstring).

    Parameters
    ----------
    model
        :class:`~icndm_mpc.export.PredictionModel` (2 manipulated inputs).
    settings
        :class:`SQPSettings`.
    u_max, i_max
        Voltage circle radius (V) and current limit (A), soft.
    form
        QP form (:data:`~icndm_mpc.control.compiled.QP_FORMS`; default condensed).
    """

    name = "sqp-c"

    def __init__(self, model: Any, settings: Any, u_max: float, i_max: float,
                 form: str = DEFAULT_FORM) -> None:
        if not isinstance(settings, SQPSettings):
            raise ConfigError(f"settings: expected SQPSettings, got {type(settings).__name__}")
        super().__init__(model, settings, u_max, i_max, form=form, circle="linearized")
