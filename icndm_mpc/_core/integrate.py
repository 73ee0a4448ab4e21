"""The one Runge-Kutta tableau of the toolkit, written over plain arithmetic.

Plants (numpy), the torch rollout used in training and the CasADi export all step with
:func:`rk4_step`, so the map a model is trained on is the map it is exported as. The step
uses only ``+`` and ``*`` on its operands, so it works unchanged on numpy arrays, torch
tensors and CasADi ``SX``/``MX`` expressions.

``"rk4"`` means the classical tableau (Kutta 1901) everywhere in this package:

====  ====  ====  ====  ====
c     a
====  ====  ====  ====  ====
0
1/2   1/2
1/2   0     1/2
1     0     0     1
\\     1/6   1/3   1/3   1/6
====  ====  ====  ====  ====

(torchdiffeq's ``rk4`` is the 3/8 rule; it is not used for fixed-step rollouts here.)
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar

__all__ = ["METHODS", "euler_step", "rk4_step", "step", "integrate"]

T = TypeVar("T")

#: Fixed-step methods by name.
METHODS = ("rk4", "euler")


def rk4_step(f: Callable[[T, float], T], x: T, h: float, t: float = 0.0) -> T:
    """One classical RK4 step of ``xdot = f(x, t)`` of length ``h`` from time ``t``."""
    k1 = f(x, t)
    k2 = f(x + (0.5 * h) * k1, t + 0.5 * h)
    k3 = f(x + (0.5 * h) * k2, t + 0.5 * h)
    k4 = f(x + h * k3, t + h)
    return x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def euler_step(f: Callable[[T, float], T], x: T, h: float, t: float = 0.0) -> T:
    """One explicit Euler step of ``xdot = f(x, t)``."""
    return x + h * f(x, t)


_STEPS = {"rk4": rk4_step, "euler": euler_step}


def step(method: str) -> Callable[..., Any]:
    """The step function of a fixed-step method name (one of :data:`METHODS`)."""
    try:
        return _STEPS[method]
    except KeyError:
        from icndm_mpc._core.errors import ConfigError

        raise ConfigError(f"method: expected one of {METHODS}, got {method!r}") from None


def integrate(
    f: Callable[[T, float], T], x: T, ts: float, substeps: int = 1, t0: float = 0.0,
    method: str = "rk4",
) -> T:
    """Integrate ``xdot = f(x, t)`` over one sample ``ts`` with ``substeps`` equal steps."""
    stepper = step(method)
    h = ts / substeps
    for j in range(substeps):
        x = stepper(f, x, h, t0 + j * h)
    return x
