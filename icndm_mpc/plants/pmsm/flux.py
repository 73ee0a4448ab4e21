"""Flux maps of the PMSM, saturating truth and nominal, and the current derivatives they give.

Model (motor convention, rotor frame, electrical speed ``omega_e`` held by a load machine)::

    dpsi_d/dt = v_d - R_s i_d + omega_e psi_q
    dpsi_q/dt = v_q - R_s i_q - omega_e psi_d

The true flux linkages come from one magnetic co-energy function ``W'(i_d, i_q)``::

    W' = psi_p i_d
       + L_d,inf i_d^2 / 2 + (L_d - L_d,inf) I_sd^2 log cosh(i_d / I_sd)      (d self-saturation)
       + L_q,inf i_q^2 / 2 + (L_q - L_q,inf) I_sq^2 log cosh(i_q / I_sq)      (q self-saturation)
       - L_c I_c i_d log cosh(i_q / I_c)                                     (cross-saturation)

so that ``psi = grad W'`` and the differential inductance matrix ``L_diff = Hessian(W')`` is
symmetric by construction (energy reciprocity). At the origin ``psi = (psi_p, 0)`` and
``L_diff = diag(L_d, L_q)``: at small currents the truth is the nominal constant-inductance model.
The cross term lowers the magnet flux under q-load and the q-axis inductance for ``i_d > 0``
(raises it in field weakening, ``i_d < 0``).

Units: currents A, voltages V, flux linkage Wb (V s), inductance H, resistance Ohm, electrical
speed rad/s, mechanical speed rpm.

Every function here uses only arithmetic and ``tanh``, ``log``, ``cosh`` of the array module
``xp``, so that it works on numpy arrays, floats (``xp=math``), torch tensors and CasADi
``SX``/``MX`` symbols.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from icndm_mpc.plants.pmsm.params import PMSMParams

__all__ = [
    "flux_linkage",
    "differential_inductance",
    "current_derivative",
    "flux_and_inductance",
    "nominal_flux_linkage",
    "nominal_current_derivative",
    "steady_state_voltage",
    "electromagnetic_torque",
    "FluxMap",
]

#: A flux map ``(i_d, i_q, params) -> (psi_d, psi_q)``: :func:`flux_linkage` (the saturating
#: truth) or :func:`nominal_flux_linkage`.
FluxMap = Callable[[Any, Any, PMSMParams], tuple[Any, Any]]


def flux_linkage(i_d: Any, i_q: Any, params: PMSMParams, xp: Any = np) -> tuple[Any, Any]:
    """True flux linkages ``psi = grad W'(i_d, i_q)`` in Wb.

    Parameters
    ----------
    i_d, i_q
        Currents in A (arrays of one shape, or CasADi symbols).
    params
        Motor parameters.
    xp
        Array module providing ``tanh``, ``log``, ``cosh`` (``numpy``, ``casadi``, ``torch``).

    Returns
    -------
    tuple
        ``(psi_d, psi_q)``.
    """
    p = params
    xc = i_q / p.i_cross
    psi_d = (p.psi_p + p.l_d_inf * i_d + (p.l_d - p.l_d_inf) * p.i_sat_d * xp.tanh(i_d / p.i_sat_d)
             - p.l_cross * p.i_cross * xp.log(xp.cosh(xc)))
    psi_q = (p.l_q_inf * i_q + (p.l_q - p.l_q_inf) * p.i_sat_q * xp.tanh(i_q / p.i_sat_q)
             - p.l_cross * i_d * xp.tanh(xc))
    return psi_d, psi_q


def differential_inductance(
    i_d: Any, i_q: Any, params: PMSMParams, xp: Any = np
) -> tuple[Any, Any, Any]:
    """Analytic differential inductances ``Hessian W'`` = ``d psi / d i`` in H.

    Returns
    -------
    tuple
        ``(L_dd, L_dq, L_qq)``; ``L_qd = L_dq`` by construction.
    """
    p = params
    xc = i_q / p.i_cross
    sech2_c = 1.0 / xp.cosh(xc) ** 2
    l_dd = p.l_d_inf + (p.l_d - p.l_d_inf) / xp.cosh(i_d / p.i_sat_d) ** 2
    l_dq = -p.l_cross * xp.tanh(xc)
    l_qq = (p.l_q_inf + (p.l_q - p.l_q_inf) / xp.cosh(i_q / p.i_sat_q) ** 2
            - p.l_cross / p.i_cross * i_d * sech2_c)
    return l_dd, l_dq, l_qq


def current_derivative(
    i_d: Any, i_q: Any, v_d: Any, v_q: Any, omega_e: Any, params: PMSMParams, xp: Any = np
) -> tuple[Any, Any]:
    """Current derivative ``di/dt = L_diff^{-1} dpsi/dt`` of the saturating truth in A/s.

    The 2x2 system is solved in closed form (no linear-algebra calls), so that ``xp=casadi``
    gives a plain expression graph.
    """
    psi_d, psi_q = flux_linkage(i_d, i_q, params, xp)
    l_dd, l_dq, l_qq = differential_inductance(i_d, i_q, params, xp)
    a = v_d - params.r_s * i_d + omega_e * psi_q
    b = v_q - params.r_s * i_q - omega_e * psi_d
    det = l_dd * l_qq - l_dq * l_dq
    return (l_qq * a - l_dq * b) / det, (l_dd * b - l_dq * a) / det


def flux_and_inductance(i_d: Any, i_q: Any, p: PMSMParams, xp: Any = np) -> tuple[Any, ...]:
    """:func:`flux_linkage` and :func:`differential_inductance` sharing the transcendental
    evaluations (the inner loop of the flux-coordinate simulation; ``xp=math`` for scalars).

    Returns
    -------
    tuple
        ``(psi_d, psi_q, L_dd, L_dq, L_qq)``.
    """
    t_d = xp.tanh(i_d / p.i_sat_d)
    t_q = xp.tanh(i_q / p.i_sat_q)
    xc = i_q / p.i_cross
    t_c = xp.tanh(xc)
    psi_d = (p.psi_p + p.l_d_inf * i_d + (p.l_d - p.l_d_inf) * p.i_sat_d * t_d
             - p.l_cross * p.i_cross * xp.log(xp.cosh(xc)))
    psi_q = p.l_q_inf * i_q + (p.l_q - p.l_q_inf) * p.i_sat_q * t_q - p.l_cross * i_d * t_c
    l_dd = p.l_d_inf + (p.l_d - p.l_d_inf) * (1.0 - t_d * t_d)
    l_dq = -p.l_cross * t_c
    l_qq = (p.l_q_inf + (p.l_q - p.l_q_inf) * (1.0 - t_q * t_q)
            - p.l_cross / p.i_cross * i_d * (1.0 - t_c * t_c))
    return psi_d, psi_q, l_dd, l_dq, l_qq


def nominal_flux_linkage(i_d: Any, i_q: Any, params: PMSMParams) -> tuple[Any, Any]:
    """Flux linkages of the nominal model: ``(L_d i_d + psi_p, L_q i_q)`` in Wb."""
    return params.l_d * i_d + params.psi_p, params.l_q * i_q


def nominal_current_derivative(
    i_d: Any, i_q: Any, v_d: Any, v_q: Any, omega_e: Any, params: PMSMParams
) -> tuple[Any, Any]:
    """Nominal (constant-inductance) current derivative in A/s (works on any array type)."""
    p = params
    di_d = (v_d - p.r_s * i_d + omega_e * p.l_q * i_q) / p.l_d
    di_q = (v_q - p.r_s * i_q - omega_e * p.l_d * i_d - omega_e * p.psi_p) / p.l_q
    return di_d, di_q


def steady_state_voltage(
    i_d: Any, i_q: Any, omega_e: Any, params: PMSMParams, flux: FluxMap = flux_linkage
) -> tuple[Any, Any]:
    """The dq voltage that holds the currents ``(i_d, i_q)`` constant at speed ``omega_e``.

    Signature: ``steady_state_voltage(i_d, i_q, omega_e, params, flux=flux_linkage)
    -> (v_d, v_q)``. In steady state ``dpsi/dt = 0``, so ``v = R i + omega_e J psi(i)``::

        v_d = R_s i_d - omega_e psi_q(i),    v_q = R_s i_q + omega_e psi_d(i)

    Parameters
    ----------
    i_d, i_q
        Currents in A (arrays of one shape, floats, or CasADi symbols).
    omega_e
        Electrical speed in rad/s (broadcast against the currents).
    params
        Motor parameters.
    flux
        The motor's flux map: :func:`flux_linkage` (saturating truth, default) or
        :func:`nominal_flux_linkage` (the constant-inductance nominal model, also GEM's).

    Returns
    -------
    tuple
        ``(v_d, v_q)`` in V; ``hypot(v_d, v_q) <= params.u_max`` is the reachability of the
        currents at that speed.
    """
    psi_d, psi_q = flux(i_d, i_q, params)
    return params.r_s * i_d - omega_e * psi_q, params.r_s * i_q + omega_e * psi_d


def electromagnetic_torque(
    i_d: Any, i_q: Any, params: PMSMParams, flux: FluxMap = flux_linkage
) -> Any:
    """Electromagnetic torque ``3/2 p (psi_d i_q - psi_q i_d)`` in N m of the flux map ``flux``.

    For the truth (:func:`flux_linkage`) this is the co-energy torque ``dW'/dtheta_m``: the
    co-energy has no rotor-angle dependence in the rotor frame besides the dq rotation, which
    gives exactly the cross product of flux and current.
    """
    psi_d, psi_q = flux(i_d, i_q, params)
    return 1.5 * params.p * (psi_d * i_q - psi_q * i_d)
