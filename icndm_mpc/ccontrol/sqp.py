"""A converged SQP at RTI speed: the compiled RTI iterating to a tolerance (``sqp-c``).

:class:`CompiledSQPController` is :class:`~icndm_mpc.ccontrol.CompiledRTIController` with
three changes that make its fixed point the NMPC's solution (:class:`~icndm_mpc.control.mpc
.NMPC`, the reference):

* the voltage circle is linearised at the iterate, ``2 ub.u <= rho^2 + |ub|^2`` per step
  (``circle = "linearized"`` of :mod:`~icndm_mpc.ccontrol.qp`); the circumscribed polygon
  stays as a bound, so a QP never plans far outside the circle. A converged iterate meets the
  exact circle, not the inscribed polygon, which loses ``1 - cos(pi / sides)`` of the radius;
* after the RTI's QP (linearised along the shifted previous solution) the model, the current
  limit and the circle are relinearised at the new iterate and the QP is solved again, up to
  ``sqp_iterations`` more times, until no input moves by more than ``sqp_tol`` (a fraction of
  ``u_max``) from one iterate to the next;
* globalisation by a step limit: an SQP step (after the first QP) that moves an input by more
  than ``sqp_step_limit * u_max`` is scaled back to that length (primal, dual and the predicted
  states alike). The Gauss-Newton Hessian (the exact cost Hessian) is positive definite, and the
  model contracts, so short steps from the shifted solution converge; the limit only tames the
  torque reversals, where the first relinearisation moves the trajectory furthest.

Each SQP iteration is one evaluation of the compiled QP data and one warm-started OSQP solve,
all inside the one C call per sample. Without convergence after ``sqp_iterations`` the last
iterate is used and ``Action.info["converged"]`` is false (``info["qps"]``: QPs solved,
``info["sqp_step"]``: the last step).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from icndm_mpc._validate import check_int, positive
from icndm_mpc.ccontrol.controller import DEFAULT_FORM, CompiledRTIController
from icndm_mpc.control.rti import RTISettings
from icndm_mpc.errors import ConfigError

__all__ = ["SQPSettings", "CompiledSQPController", "SQP_KEYS", "sqp_settings"]


@dataclass(frozen=True)
class SQPSettings(RTISettings):
    """Settings of :class:`CompiledSQPController`: the RTI's keys plus the SQP's.

    Attributes
    ----------
    sqp_iterations
        The most SQP iterations after the first QP (``>= 1``).
    sqp_tol
        Converged when no input moves by more than this fraction of ``u_max`` between two
        iterates (``> 0``; ``2e-3`` = 0.35 V on the default motor).
    sqp_step_limit
        Longest SQP step, as a fraction of ``u_max`` per input (``0``: full steps).
    osqp_eps_abs, osqp_eps_rel
        Tighter than the RTI's (each QP must be solved well enough for the SQP to converge).
    osqp_max_iter
        ADMM iterations per QP (bounds the step time with ``sqp_iterations``).
    osqp_rho_interval
        OSQP's ``adaptive_rho_interval`` (ADMM iterations between step-size updates, each a
        refactorisation); the RTI's is 25.
    linearization_points
        ``0`` (or ``horizon``): the model is linearised at every step. Fewer points change the
        problem whose fixed point the SQP finds (the model between points is the linearisation
        of the last point), so they are refused.
    """

    sqp_iterations: int = 4
    sqp_tol: float = 2e-3
    sqp_step_limit: float = 0.25
    osqp_eps_abs: float = 1e-5
    osqp_eps_rel: float = 1e-5
    osqp_max_iter: int = 100
    osqp_rho_interval: int = 25

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.sqp_iterations < 1:
            raise ConfigError(f"sqp_iterations: expected >= 1 for an SQP, got "
                              f"{self.sqp_iterations}")
        positive(self.sqp_tol, "sqp_tol")
        positive(self.sqp_step_limit, "sqp_step_limit", allow_zero=True)
        check_int(self.osqp_rho_interval, "osqp_rho_interval", 1)
        if self.linearization_points not in (0, self.horizon):
            raise ConfigError(
                "linearization_points: expected 0 (every step) for an SQP, whose fixed point "
                f"must be that of the model's own dynamics, got {self.linearization_points}")


#: The keys whose SQP defaults differ in meaning or value from the RTI's (``rti.toml``).
SQP_KEYS = ("sqp_iterations", "sqp_tol", "sqp_step_limit", "osqp_eps_abs", "osqp_eps_rel",
            "osqp_max_iter", "osqp_rho_interval", "linearization_points")


def sqp_settings(rti: RTISettings, **overrides: Any) -> SQPSettings:
    """SQP settings from RTI settings: the problem's keys of ``rti``, the SQP's defaults for
    :data:`SQP_KEYS`, then ``overrides``."""
    base = {f.name: getattr(rti, f.name) for f in dataclasses.fields(rti)}
    defaults = SQPSettings()
    base.update({k: getattr(defaults, k) for k in SQP_KEYS}, **overrides)
    return SQPSettings(**base)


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
        QP form (:data:`~icndm_mpc.ccontrol.QP_FORMS`; default condensed).
    """

    name = "sqp-c"

    def __init__(self, model: Any, settings: Any, u_max: float, i_max: float,
                 form: str = DEFAULT_FORM) -> None:
        if not isinstance(settings, SQPSettings):
            raise ConfigError(f"settings: expected SQPSettings, got {type(settings).__name__}")
        super().__init__(model, settings, u_max, i_max, form=form, circle="linearized")
