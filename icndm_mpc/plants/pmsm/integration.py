"""Integration of the PMSM over one sample: Newton's inverse of the flux map and classical RK4
(:func:`icndm_mpc._core.integrate.rk4_step`) in flux coordinates, or in currents for the nominal
model.

The functions work on components (``psi_d, psi_q, i_d, i_q``), each a numpy array (a batch) or
a float (``xp=math``: the one-motor plant, ~20x faster than numpy on size-1 arrays).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from icndm_mpc._core.errors import SolverError
from icndm_mpc._core.integrate import rk4_step
from icndm_mpc.plants.pmsm.flux import flux_and_inductance, nominal_current_derivative
from icndm_mpc.plants.pmsm.params import PMSMParams

__all__ = ["DQ", "newton_dq", "rk4_flux_dq", "rk4_nominal_dq"]


class DQ:
    """A dq pair ``(d, q)`` with the vector arithmetic :func:`~icndm_mpc._core.integrate.rk4_step`
    uses (``+`` of pairs, ``*`` by a scalar); components are floats or arrays of one shape.

    Componentwise, so each component sees exactly the operations of a hand-written step.
    """

    __slots__ = ("d", "q")

    def __init__(self, d: Any, q: Any) -> None:
        self.d, self.q = d, q

    def __add__(self, other: DQ) -> DQ:
        return DQ(self.d + other.d, self.q + other.q)

    def __rmul__(self, c: float) -> DQ:
        return DQ(c * self.d, c * self.q)

    __mul__ = __rmul__


def _all(cond: Any) -> bool:
    """``cond`` (a bool, or an array of them) holds everywhere."""
    return cond if isinstance(cond, bool) else bool(np.all(cond))


def newton_dq(psi_d: Any, psi_q: Any, i_d: Any, i_q: Any, p: PMSMParams, xp: Any = np,
               tol: float = 1e-8, max_iter: int = 50, last: tuple | None = None) -> tuple:
    """Newton on ``flux_linkage(i) = psi`` from ``(i_d, i_q)``, on arrays or (``xp=math``)
    floats. Stops when every step is below ``tol max(|i|, 1 A)``: with quadratic convergence
    the error left is then of order ``tol^2`` relative.

    ``last`` is the evaluation returned by a previous call (``(i_d, i_q, psi_d, psi_q, L_dd,
    L_dq, L_qq)`` at its last iterate): the first step towards the new flux then reuses it
    instead of evaluating the flux map again. Returns ``(i_d, i_q, last)``.

    Raises
    ------
    SolverError
        If Newton does not converge in ``max_iter`` iterations.
    """
    if last is not None:
        i_d, i_q, f_d, f_q, l_dd, l_dq, l_qq = last
    else:
        f_d, f_q, l_dd, l_dq, l_qq = flux_and_inductance(i_d, i_q, p, xp)
    s_d = s_q = 0.0
    for _ in range(max_iter):
        r_d, r_q = f_d - psi_d, f_q - psi_q
        det = l_dd * l_qq - l_dq * l_dq
        s_d = (l_qq * r_d - l_dq * r_q) / det
        s_q = (l_dd * r_q - l_dq * r_d) / det
        last = (i_d, i_q, f_d, f_q, l_dd, l_dq, l_qq)
        i_d = i_d - s_d
        i_q = i_q - s_q
        if _all(s_d * s_d + s_q * s_q <= tol * tol * (i_d * i_d + i_q * i_q + 1.0)):
            return i_d, i_q, last
        f_d, f_q, l_dd, l_dq, l_qq = flux_and_inductance(i_d, i_q, p, xp)
    raise SolverError(
        f"current_from_flux: Newton did not converge in {max_iter} iterations "
        f"(largest step {float(np.max(np.hypot(s_d, s_q))):.3g} A)"
    )


def rk4_flux_dq(psi_d: Any, psi_q: Any, i_d: Any, i_q: Any, v_d: Any, v_q: Any, w: Any,
                ts: float, substeps: int, p: PMSMParams, xp: Any = np) -> tuple[Any, ...]:
    """One sample of classical RK4 in flux coordinates (ZOH input), on components.

    Returns ``(psi_d, psi_q, i_d, i_q)`` at the end of the sample. The first stage's current is
    the known one; each later stage's comes from Newton continued from the previous solve (its
    last evaluation is reused), and so does the current at the end of each substep.
    """
    r = p.r_s
    last = None
    known = True  # the first stage of a substep is at the current already solved for

    def rate(psi: DQ, _t: float) -> DQ:
        nonlocal i_d, i_q, last, known
        if known:
            known = False
        else:
            i_d, i_q, last = newton_dq(psi.d, psi.q, i_d, i_q, p, xp, last=last)
        return DQ(v_d - r * i_d + w * psi.q, v_q - r * i_q - w * psi.d)

    psi, h = DQ(psi_d, psi_q), ts / substeps
    for _ in range(substeps):
        known = True
        psi = rk4_step(rate, psi, h)
        i_d, i_q, last = newton_dq(psi.d, psi.q, i_d, i_q, p, xp, last=last)
    return psi.d, psi.q, i_d, i_q


def rk4_nominal_dq(i_d: Any, i_q: Any, v_d: Any, v_q: Any, w: Any, ts: float, substeps: int,
                   p: PMSMParams) -> tuple[Any, Any]:
    """One sample of classical RK4 of the nominal model (ZOH input), on components."""

    def rate(i: DQ, _t: float) -> DQ:
        return DQ(*nominal_current_derivative(i.d, i.q, v_d, v_q, w, p))

    i, h = DQ(i_d, i_q), ts / substeps
    for _ in range(substeps):
        i = rk4_step(rate, i, h)
    return i.d, i.q
