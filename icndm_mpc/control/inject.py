"""Failure injection for tests and the fault campaign, kept out of the production controllers.

:func:`fail_next_solves` makes the next ``n`` optimisations of an NMPC or RTI controller fail
without calling the solver, so the controller's real fallback path runs (shifted previous
plan, ``"fallback"`` status, :class:`~icndm_mpc._core.errors.SolverError` on the
``max_failures``-th failure in a row). It wraps that one instance's ``_solve``; the class
and every other instance are untouched. A compiled controller
(:class:`~icndm_mpc.control.compiled.CompiledRTIController`) has the same failure path in C, armed
through its own ``fail_next``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from icndm_mpc._core.errors import ConfigError
from icndm_mpc._core.validate import check_int
from icndm_mpc.control.base import ControllerWrapper
from icndm_mpc.control.mpc_base import MPCBase

__all__ = ["fail_next_solves", "can_inject"]

MESSAGE = "injected failure (fail_next_solves)"


class _FailingSolve:
    """Stands in for a controller's ``_solve``: fails ``remaining`` times, then delegates."""

    def __init__(self, solve: Any) -> None:
        self.solve = solve
        self.remaining = 0

    def __call__(self, *args: np.ndarray) -> tuple[np.ndarray | None, int, dict[str, Any]]:
        if self.remaining > 0:
            self.remaining -= 1
            return None, 0, {"message": MESSAGE}
        return self.solve(*args)


def _solver_owner(controller: Any) -> Any:
    """The controller that solves: ``controller`` itself, or the one inside its wrappers
    (:class:`~icndm_mpc.control.base.ControllerWrapper`, e.g. the dead-time feed-forward)."""
    while isinstance(controller, ControllerWrapper):
        controller = controller.inner
    return controller


def can_inject(controller: Any) -> bool:
    """Whether :func:`fail_next_solves` applies to ``controller`` (NMPC, RTI, compiled RTI,
    also inside a wrapper: yes; PI: no)."""
    controller = _solver_owner(controller)
    return isinstance(controller, MPCBase) or callable(getattr(controller, "fail_next", None))


def fail_next_solves(controller: Any, n: int) -> None:
    """Treat the next ``n`` solves of ``controller`` as failed (the solver is not called).

    The count survives ``controller.reset()``, so it can be armed before a ``closed_loop``
    run. A new call replaces the remaining count (``n = 0`` disarms).

    Parameters
    ----------
    controller
        An NMPC or RTI controller (:func:`can_inject` is true).
    n
        Number of solves to fail, an int ``>= 0``.

    Raises
    ------
    ConfigError
        If ``n`` is not an int ``>= 0`` or the controller has no solver to fail.
    """
    n = check_int(n, "n", 0)
    if not can_inject(controller):
        raise ConfigError(
            f"controller: expected an NMPC or RTI controller, got {type(controller).__name__}"
        )
    controller = _solver_owner(controller)
    if not isinstance(controller, MPCBase):
        controller.fail_next(n)  # the compiled step's own hook (same semantics, in C)
        return
    hook = controller.__dict__.get("_solve")
    if not isinstance(hook, _FailingSolve):
        hook = _FailingSolve(controller._solve)
        controller._solve = hook  # instance attribute: shadows the class's method
    hook.remaining = n
