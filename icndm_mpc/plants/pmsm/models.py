"""The PMSM as registered plants: the saturating truth (flux-coordinate simulation) and the
nominal constant-inductance model, with their CasADi forms and dataset excitation."""

from __future__ import annotations

from typing import Any

import numpy as np

from icndm_mpc._core.errors import ConfigError, ShapeError
from icndm_mpc._core.validate import as_array, positive
from icndm_mpc.plants.base import System
from icndm_mpc.plants.pmsm.flux import (
    FluxMap,
    current_derivative,
    differential_inductance,
    flux_linkage,
    nominal_current_derivative,
    nominal_flux_linkage,
)
from icndm_mpc.plants.pmsm.integration import newton_dq, rk4_flux_dq, rk4_nominal_dq
from icndm_mpc.plants.pmsm.params import PMSMParams, resolve_params

__all__ = ["REACHES", "PMSMBase", "PMSMTruth", "PMSMNominal", "motor_state"]

#: The excitation's reach (:func:`~icndm_mpc.plants.pmsm.excitation.excite`'s ``rated``):
#: ``"rated"`` references up to ``i_max`` and speeds at ``n_max`` (the default), ``"earlier"``
#: the reach the shipped models' data were simulated with.
REACHES = ("rated", "earlier")


class PMSMBase(System):
    """Names, units, limits and parameters shared by the PMSM plants (truth, nominal, GEM).

    ``flux_map`` is the motor's flux map in components (``None``: the plant has none).
    """

    state_names = ("i_d", "i_q")
    state_units = ("A", "A")
    input_names = ("v_d", "v_q", "omega_e")
    input_units = ("V", "V", "rad/s")
    default_ts = 1e-4
    # 10 RK4 substeps keep the local error ~(omega_e ts / 10)^5 / 120 < 3e-12 up to 4000 rpm.
    default_substeps = 10
    n_exogenous = 1

    flux_map: FluxMap | None = None

    def __init__(self, params: PMSMParams | None = None, **overrides: Any) -> None:
        from icndm_mpc.plants.pmsm.inverter import Inverter

        inverter = overrides.pop("inverter", Inverter() if isinstance(self, PMSMTruth) else None)
        if inverter is not None and not isinstance(inverter, Inverter):
            raise ConfigError(f"inverter: expected None or an Inverter, got "
                              f"{type(inverter).__name__}")
        reach = overrides.pop("reach", REACHES[0])
        if reach not in REACHES:
            raise ConfigError(f"reach: expected one of {REACHES}, got {reach!r}")
        #: The inverter of the excitation's data (:func:`~icndm_mpc.plants.pmsm.excite`):
        #: by default the typical one for the truth, none for the nominal model.
        self.inverter = inverter
        #: The excitation's reach (:data:`REACHES`; ``excite``'s ``rated``).
        self.reach = reach
        self.motor_params = resolve_params(params, overrides)

    def _casadi_currents(self, x: Any, u: Any) -> tuple[Any, Any]:
        raise NotImplementedError

    def casadi_f(self, x: Any, u: Any) -> tuple[Any, dict[str, Any]]:
        """di/dt as a CasADi expression (current coordinates), the same algebra as :meth:`f`."""
        import casadi as ca

        did, diq = self._casadi_currents(x, u)
        return ca.vertcat(did, diq), {"coordinates": "currents"}

    @property
    def u_max(self) -> float:
        return self.motor_params.u_max

    @property
    def i_max(self) -> float:
        return self.motor_params.i_max

    def params(self) -> dict:
        return self.motor_params.to_dict()

    def flux(self, i: np.ndarray) -> np.ndarray:
        """Flux linkages (B, 2) in Wb of currents ``i`` (B, 2) in A."""
        if self.flux_map is None:
            raise NotImplementedError(f"{type(self).__name__}: has no flux map")
        i = as_array(i, "i", (None, 2))
        return np.stack(self.flux_map(i[:, 0], i[:, 1], self.motor_params), axis=1)

    def excite(self, n_trajectories: int, n_steps: int, seed: int,
               ts: float) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
        """The closed-loop PI excitation :func:`~icndm_mpc.plants.pmsm.excitation.excite`
        (``truth`` for :class:`PMSMTruth`), see :meth:`System.excite`."""
        from icndm_mpc.plants.pmsm.excitation import excite

        truth = isinstance(self, PMSMTruth)
        inv = self.inverter
        x, u = excite(n_trajectories, n_steps, seed, ts=ts, params=self.motor_params,
                      truth=truth, inverter=inv, rated=self.reach == "rated")
        meta = {"kind": "closed-loop PI excitation (icndm_mpc.plants.pmsm.excite)",
                "truth": truth}
        if inv is not None and inv.enabled:  # the commands were recorded, not the terminals'
            meta["inverter"] = inv.to_dict()
        # recorded where it is the rated one: a dataset of the earlier reach (all the shipped
        # models' data) keeps the metadata, and so the hash, it was simulated with (rated-reach
        # data simulated before this record existed carry none, and read as the earlier reach)
        if self.reach == "rated":
            meta["reach"] = "rated"
        return x, u, meta

    def _check(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x = as_array(x, "x", (None, 2))
        u = as_array(u, "u", (x.shape[0], 3))
        return x, u


class PMSMTruth(PMSMBase):
    """Saturating PMSM (the *true* plant): flux-linkage state, measured as currents.

    Parameters
    ----------
    params
        Motor parameters (default :class:`PMSMParams`); keyword overrides of its fields are
        accepted too (``PMSMTruth(r_s=0.02)``).

    Notes
    -----
    States ``(i_d, i_q)`` in A, inputs ``(v_d, v_q, omega_e)`` in (V, V, rad/s). :meth:`f` is
    ``di/dt`` in current coordinates; :meth:`simulate` integrates in flux coordinates (RK4 with
    substeps, zero-order hold) and returns currents.
    """

    name = "pmsm"

    def _casadi_currents(self, x: Any, u: Any) -> tuple[Any, Any]:
        import casadi as ca

        # di/dt = L_diff(i)^-1 dpsi/dt, the same expression f uses
        return current_derivative(x[0], x[1], u[0], u[1], u[2], self.motor_params, xp=ca)

    def f(self, x: np.ndarray, u: np.ndarray, t: float = 0.0) -> np.ndarray:
        x, u = self._check(x, u)
        did, diq = current_derivative(x[:, 0], x[:, 1], u[:, 0], u[:, 1], u[:, 2],
                                      self.motor_params)
        return np.stack([did, diq], axis=1)

    flux_map = staticmethod(flux_linkage)

    def inductance(self, i: np.ndarray) -> np.ndarray:
        """Differential inductance matrices (B, 2, 2) in H at currents ``i`` (B, 2)."""
        i = as_array(i, "i", (None, 2))
        l_dd, l_dq, l_qq = differential_inductance(i[:, 0], i[:, 1], self.motor_params)
        return np.stack([np.stack([l_dd, l_dq], -1), np.stack([l_dq, l_qq], -1)], -2)

    def f_flux(self, psi: np.ndarray, u: np.ndarray, i0: np.ndarray | None = None) -> np.ndarray:
        """Flux derivative ``dpsi/dt`` (B, 2) in V at flux ``psi`` (B, 2) and inputs ``u``.

        ``i0`` (B, 2) is an optional initial guess for the current (Newton warm start).
        """
        psi, u = self._check(psi, u)
        i = self.current_from_flux(psi, i0)
        return self._dpsi(psi, i, u)

    def _dpsi(self, psi: np.ndarray, i: np.ndarray, u: np.ndarray) -> np.ndarray:
        r, w = self.motor_params.r_s, u[:, 2]
        return np.stack([u[:, 0] - r * i[:, 0] + w * psi[:, 1],
                         u[:, 1] - r * i[:, 1] - w * psi[:, 0]], axis=1)

    def current_from_flux(
        self, psi: np.ndarray, i0: np.ndarray | None = None, tol: float = 1e-8,
        max_iter: int = 50,
    ) -> np.ndarray:
        """Currents (B, 2) in A with ``flux_linkage(i) = psi``: vectorised Newton iteration.

        The flux map is the gradient of a strictly convex co-energy on the operating range, so
        Newton from the nominal inverse (or a warm start ``i0``) converges quadratically.
        Iterates until every step is below ``tol * max(|i|, 1 A)``; the error left after such
        a step is of order ``tol^2`` relative (the flux residual is ~1e-15 relative).

        Raises
        ------
        SolverError
            If Newton does not converge in ``max_iter`` iterations.
        """
        psi = as_array(psi, "psi", (None, 2))
        return self._newton(psi, None if i0 is None else as_array(i0, "i0", psi.shape),
                            tol, max_iter)

    def _newton(self, psi: np.ndarray, i0: np.ndarray | None, tol: float = 1e-8,
                max_iter: int = 50) -> np.ndarray:
        p = self.motor_params
        if i0 is None:  # the nominal inverse
            i_d, i_q = (psi[:, 0] - p.psi_p) / p.l_d, psi[:, 1] / p.l_q
        else:
            i_d, i_q = i0[:, 0], i0[:, 1]
        i_d, i_q, _ = newton_dq(psi[:, 0], psi[:, 1], i_d, i_q, p, np, tol, max_iter)
        return np.stack([i_d, i_q], axis=1)

    def advance(self, psi: np.ndarray, i: np.ndarray, uk: np.ndarray, ts: float,
                 substeps: int) -> tuple[np.ndarray, np.ndarray]:
        """One sample of RK4 in flux coordinates from flux ``psi`` and current ``i`` (B, 2)
        under ``uk`` (B, 3); returns ``(psi, i)`` at the end of the sample."""
        pd, pq, i_d, i_q = rk4_flux_dq(psi[:, 0], psi[:, 1], i[:, 0], i[:, 1], uk[:, 0],
                                        uk[:, 1], uk[:, 2], ts, substeps, self.motor_params)
        return np.stack([pd, pq], axis=1), np.stack([i_d, i_q], axis=1)

    def simulate(
        self,
        x0: np.ndarray,
        u: np.ndarray,
        ts: float | None = None,
        substeps: int | None = None,
        t0: float = 0.0,
    ) -> np.ndarray:
        """Simulate in flux coordinates with zero-order-hold inputs; returns currents.

        Parameters and returns as :meth:`System.simulate`: ``x0`` (B, 2) or (2,) currents in A,
        ``u`` (B, T, 3) or (T, 3); result (B, T + 1, 2) or (T + 1, 2).
        """
        ts = positive(self.default_ts if ts is None else ts, "ts")
        substeps = self.default_substeps if substeps is None else substeps
        if isinstance(substeps, bool) or not isinstance(substeps, int | np.integer) \
                or substeps < 1:
            raise ShapeError(f"substeps: expected an integer >= 1, got {substeps!r}")
        substeps = int(substeps)
        single = np.ndim(x0) == 1
        x0 = as_array(np.atleast_2d(x0), "x0", (None, 2))
        u = as_array(u, "u")
        u = as_array(u[None] if single and u.ndim == 2 else u, "u", (None, None, 3))
        if u.shape[0] != x0.shape[0]:
            raise ShapeError(f"u: expected batch {x0.shape[0]} (as x0), got {u.shape[0]}")
        out = np.empty((x0.shape[0], u.shape[1] + 1, 2))
        out[:, 0] = i = x0
        psi = self.flux(x0)
        for k in range(u.shape[1]):
            psi, i = self.advance(psi, i, u[:, k], ts, substeps)
            out[:, k + 1] = i
        return out[0] if single else out


class PMSMNominal(PMSMBase):
    """Nominal constant-inductance PMSM (the physics model an engineer starts from).

    ``L_d di_d/dt = v_d - R i_d + omega_e L_q i_q``,
    ``L_q di_q/dt = v_q - R i_q - omega_e L_d i_d - omega_e psi_p``; same names and units as
    :class:`PMSMTruth`.
    """

    name = "pmsm_nominal"

    def _casadi_currents(self, x: Any, u: Any) -> tuple[Any, Any]:
        return nominal_current_derivative(x[0], x[1], u[0], u[1], u[2], self.motor_params)

    def f(self, x: np.ndarray, u: np.ndarray, t: float = 0.0) -> np.ndarray:
        x, u = self._check(x, u)
        did, diq = nominal_current_derivative(x[:, 0], x[:, 1], u[:, 0], u[:, 1], u[:, 2],
                                              self.motor_params)
        return np.stack([did, diq], axis=1)

    flux_map = staticmethod(nominal_flux_linkage)

    def inductance(self, i: np.ndarray) -> np.ndarray:
        """Inductance matrices (B, 2, 2) in H (constant ``diag(L_d, L_q)``)."""
        i = as_array(i, "i", (None, 2))
        out = np.zeros((i.shape[0], 2, 2))
        out[:, 0, 0], out[:, 1, 1] = self.motor_params.l_d, self.motor_params.l_q
        return out

    def advance(self, psi: np.ndarray | None, i: np.ndarray, uk: np.ndarray, ts: float,
                 substeps: int) -> tuple[None, np.ndarray]:
        """One sample of RK4 from current ``i`` (B, 2) under ``uk`` (B, 3); returns
        ``(None, i)`` at the end of the sample (the nominal model has no flux state)."""
        i_d, i_q = rk4_nominal_dq(i[:, 0], i[:, 1], uk[:, 0], uk[:, 1], uk[:, 2], ts, substeps,
                                   self.motor_params)
        return None, np.stack([i_d, i_q], axis=1)


def motor_state(motor: PMSMBase, i: np.ndarray) -> np.ndarray | None:
    """The integration state of ``motor`` at currents ``i`` (B, 2): the flux for the truth
    (integrated in flux coordinates), ``None`` for the nominal model (integrated in currents)."""
    return motor.flux(i) if isinstance(motor, PMSMTruth) else None
