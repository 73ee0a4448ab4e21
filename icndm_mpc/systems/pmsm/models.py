"""Permanent-magnet synchronous motor in the rotor (dq) frame: saturating truth, nominal model,
inverter plant and closed-loop excitation for training data.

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
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from icndm_mpc._validate import as_array, positive
from icndm_mpc.errors import ConfigError, ShapeError, SolverError
from icndm_mpc.systems.base import System
from icndm_mpc.systems.pmsm.flux import (
    current_derivative,
    differential_inductance,
    flux_and_inductance,
    flux_linkage,
    nominal_current_derivative,
    nominal_flux_linkage,
)
from icndm_mpc.systems.pmsm.params import PMSMParams, resolve_params

__all__ = [
    "PMSMParams",
    "PMSMTruth",
    "PMSMNominal",
    "PMSMPlant",
    "flux_linkage",
    "differential_inductance",
    "current_derivative",
    "nominal_flux_linkage",
    "nominal_current_derivative",
    "project_to_circle",
    "excite",
]


def _all(cond: Any) -> bool:
    return cond if isinstance(cond, bool) else bool(np.all(cond))


def _newton_dq(psi_d: Any, psi_q: Any, i_d: Any, i_q: Any, p: PMSMParams, xp: Any = np,
               tol: float = 1e-8, max_iter: int = 50, last: tuple | None = None) -> tuple:
    """Newton on ``flux_linkage(i) = psi`` from ``(i_d, i_q)``, on arrays or (``xp=math``)
    floats. Stops when every step is below ``tol max(|i|, 1 A)``: with quadratic convergence
    the error left is then of order ``tol^2`` relative.

    ``last`` is the evaluation returned by a previous call (``(i_d, i_q, psi_d, psi_q, L_dd,
    L_dq, L_qq)`` at its last iterate): the first step towards the new flux then reuses it
    instead of evaluating the flux map again. Returns ``(i_d, i_q, last)``.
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


def _rk4_flux_dq(psi_d: Any, psi_q: Any, i_d: Any, i_q: Any, v_d: Any, v_q: Any, w: Any,
                 ts: float, substeps: int, p: PMSMParams, xp: Any = np) -> tuple[Any, ...]:
    """One sample of classical RK4 in flux coordinates (ZOH input), on components.

    Returns ``(psi_d, psi_q, i_d, i_q)`` at the end of the sample. Each stage's current comes
    from Newton continued from the previous solve (its last evaluation is reused).
    """
    h, r = ts / substeps, p.r_s
    last = None
    for _ in range(substeps):
        a1, b1 = v_d - r * i_d + w * psi_q, v_q - r * i_q - w * psi_d
        pd, pq = psi_d + 0.5 * h * a1, psi_q + 0.5 * h * b1
        j_d, j_q, last = _newton_dq(pd, pq, i_d, i_q, p, xp, last=last)
        a2, b2 = v_d - r * j_d + w * pq, v_q - r * j_q - w * pd
        pd, pq = psi_d + 0.5 * h * a2, psi_q + 0.5 * h * b2
        j_d, j_q, last = _newton_dq(pd, pq, j_d, j_q, p, xp, last=last)
        a3, b3 = v_d - r * j_d + w * pq, v_q - r * j_q - w * pd
        pd, pq = psi_d + h * a3, psi_q + h * b3
        j_d, j_q, last = _newton_dq(pd, pq, j_d, j_q, p, xp, last=last)
        a4, b4 = v_d - r * j_d + w * pq, v_q - r * j_q - w * pd
        psi_d = psi_d + (h / 6.0) * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
        psi_q = psi_q + (h / 6.0) * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
        i_d, i_q, last = _newton_dq(psi_d, psi_q, j_d, j_q, p, xp, last=last)
    return psi_d, psi_q, i_d, i_q


def _rk4_nominal_dq(i_d: Any, i_q: Any, v_d: Any, v_q: Any, w: Any, ts: float, substeps: int,
                    p: PMSMParams) -> tuple[Any, Any]:
    """One sample of classical RK4 of the nominal model (ZOH input), on components."""
    h = ts / substeps
    for _ in range(substeps):
        a1, b1 = nominal_current_derivative(i_d, i_q, v_d, v_q, w, p)
        a2, b2 = nominal_current_derivative(i_d + 0.5 * h * a1, i_q + 0.5 * h * b1, v_d, v_q, w, p)
        a3, b3 = nominal_current_derivative(i_d + 0.5 * h * a2, i_q + 0.5 * h * b2, v_d, v_q, w, p)
        a4, b4 = nominal_current_derivative(i_d + h * a3, i_q + h * b3, v_d, v_q, w, p)
        i_d = i_d + (h / 6.0) * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
        i_q = i_q + (h / 6.0) * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
    return i_d, i_q


def project_to_circle(v: np.ndarray, u_max: float) -> np.ndarray:
    """Scale voltages ``v (..., 2)`` onto the circle ``|v| <= u_max``, preserving their angle."""
    norm = np.hypot(v[..., 0], v[..., 1])
    return v * (u_max / np.maximum(norm, u_max))[..., None]


class _PMSMBase(System):
    state_names = ("i_d", "i_q")
    state_units = ("A", "A")
    input_names = ("v_d", "v_q", "omega_e")
    input_units = ("V", "V", "rad/s")
    default_ts = 1e-4
    # 10 RK4 substeps keep the local error ~(omega_e ts / 10)^5 / 120 < 3e-12 up to 4000 rpm.
    default_substeps = 10
    n_exogenous = 1

    def __init__(self, params: PMSMParams | None = None, **overrides: Any) -> None:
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
        raise NotImplementedError

    def _check(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x = as_array(x, "x", (None, 2))
        u = as_array(u, "u", (x.shape[0], 3))
        return x, u


class PMSMTruth(_PMSMBase):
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

    def flux(self, i: np.ndarray) -> np.ndarray:
        i = as_array(i, "i", (None, 2))
        return np.stack(flux_linkage(i[:, 0], i[:, 1], self.motor_params), axis=1)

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
        i_d, i_q, _ = _newton_dq(psi[:, 0], psi[:, 1], i_d, i_q, p, np, tol, max_iter)
        return np.stack([i_d, i_q], axis=1)

    def _advance(self, psi: np.ndarray, i: np.ndarray, uk: np.ndarray, ts: float,
                 substeps: int) -> tuple[np.ndarray, np.ndarray]:
        """One sample of RK4 in flux coordinates; returns (psi, i) at the end of the sample."""
        pd, pq, i_d, i_q = _rk4_flux_dq(psi[:, 0], psi[:, 1], i[:, 0], i[:, 1], uk[:, 0],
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
            psi, i = self._advance(psi, i, u[:, k], ts, substeps)
            out[:, k + 1] = i
        return out[0] if single else out


class PMSMNominal(_PMSMBase):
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

    def flux(self, i: np.ndarray) -> np.ndarray:
        i = as_array(i, "i", (None, 2))
        return np.stack(nominal_flux_linkage(i[:, 0], i[:, 1], self.motor_params), axis=1)

    def inductance(self, i: np.ndarray) -> np.ndarray:
        """Inductance matrices (B, 2, 2) in H (constant ``diag(L_d, L_q)``)."""
        i = as_array(i, "i", (None, 2))
        out = np.zeros((i.shape[0], 2, 2))
        out[:, 0, 0], out[:, 1, 1] = self.motor_params.l_d, self.motor_params.l_q
        return out

    def _advance(self, psi: np.ndarray | None, i: np.ndarray, uk: np.ndarray, ts: float,
                 substeps: int) -> tuple[None, np.ndarray]:
        i_d, i_q = _rk4_nominal_dq(i[:, 0], i[:, 1], uk[:, 0], uk[:, 1], uk[:, 2], ts, substeps,
                                   self.motor_params)
        return None, np.stack([i_d, i_q], axis=1)


def _motor_state(motor: _PMSMBase, i: np.ndarray) -> np.ndarray | None:
    return motor.flux(i) if isinstance(motor, PMSMTruth) else None


class PMSMPlant:
    """The PMSM behind its inverter and current sensors, stepped one sample at a time.

    Parameters
    ----------
    motor
        :class:`PMSMTruth` (default) or :class:`PMSMNominal`.
    ts
        Sample time in s (zero-order hold of the applied voltage).
    substeps
        RK4 substeps per sample (default: the motor's ``default_substeps``).
    delay_steps
        0, or 1 for a one-step computation delay: the voltage commanded at sample ``k`` acts
        during ``[t_{k+1}, t_{k+2})``.
    noise_std
        Standard deviation of the zero-mean Gaussian current-sensor noise in A (per axis).
    offset
        Current-sensor offset ``(d, q)`` in A.
    seed
        Seed of the noise generator (re-seeded by every :meth:`reset`).

    Notes
    -----
    The inverter projects each command onto the linear-modulation circle ``|v| <= u_max``
    (scaled onto the circle, angle preserved) before the delay.
    """

    def __init__(
        self,
        motor: PMSMTruth | PMSMNominal | None = None,
        ts: float = 1e-4,
        substeps: int | None = None,
        delay_steps: int = 0,
        noise_std: float = 0.0,
        offset: tuple[float, float] = (0.0, 0.0),
        seed: int = 0,
    ) -> None:
        motor = PMSMTruth() if motor is None else motor
        if not isinstance(motor, PMSMTruth | PMSMNominal):
            raise ConfigError(f"motor: expected PMSMTruth or PMSMNominal, got "
                              f"{type(motor).__name__}")
        self.motor = motor
        self.ts = positive(ts, "ts")
        substeps = motor.default_substeps if substeps is None else substeps
        if isinstance(substeps, bool) or not isinstance(substeps, int | np.integer) \
                or substeps < 1:
            raise ConfigError(f"substeps: expected an integer >= 1, got {substeps!r}")
        self.substeps = int(substeps)
        if delay_steps not in (0, 1) or isinstance(delay_steps, bool):
            raise ConfigError(f"delay_steps: expected 0 or 1, got {delay_steps!r}")
        self.delay_steps = int(delay_steps)
        self.noise_std = positive(noise_std, "noise_std", allow_zero=True)
        self.offset = as_array(offset, "offset", (2,))
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
            raise ConfigError(f"seed: expected an integer, got {seed!r}")
        self.seed = int(seed)
        self.reset()

    @property
    def u_max(self) -> float:
        """Voltage limit in V (``u_dc / sqrt(3)``)."""
        return self.motor.u_max

    @property
    def i_max(self) -> float:
        """Current limit in A."""
        return self.motor.i_max

    @property
    def i_true(self) -> np.ndarray:
        """True (noise-free) currents (2,) in A."""
        return np.array(self._state[-2:])

    @property
    def last_applied_voltage(self) -> np.ndarray:
        """Voltage (2,) in V that acted during the last sample (after the circle and delay)."""
        return self._v_applied.copy()

    def reset(self, i0: Any = (0.0, 0.0), v0: Any = (0.0, 0.0),
              seed: int | None = None) -> np.ndarray:
        """Set the true current to ``i0`` and return its measurement (2,) in A.

        ``v0`` is the voltage pending in the delay line (acts during the first sample when
        ``delay_steps = 1``); ``seed`` replaces the constructor's noise seed for this run.
        """
        i_d, i_q = (float(c) for c in as_array(i0, "i0", (2,)))
        p = self.motor.motor_params
        # The plant steps one motor: plain floats and the math module are ~20x faster than
        # numpy on size-1 arrays, with the same (array-generic) model functions.
        if isinstance(self.motor, PMSMTruth):
            psi_d, psi_q = flux_linkage(i_d, i_q, p, math)
            self._state: tuple[float, ...] = (psi_d, psi_q, i_d, i_q)
        else:
            self._state = (i_d, i_q)
        self._pending = project_to_circle(as_array(v0, "v0", (2,)), self.u_max)
        self._v_applied = np.zeros(2)
        self._rng = np.random.default_rng(self.seed if seed is None else seed)
        self.k = 0
        return self._measure()

    def _measure(self) -> np.ndarray:
        y = np.array(self._state[-2:]) + self.offset
        if self.noise_std > 0:
            y = y + self.noise_std * self._rng.standard_normal(2)
        return y

    def step(self, v_cmd: Any, omega_e: float) -> np.ndarray:
        """Apply the command ``v_cmd`` (2,) in V at electrical speed ``omega_e`` (rad/s) for one
        sample and return the measured current (2,) in A at the next sample instant.

        Raises
        ------
        ShapeError, NonFiniteError
            For a command that is not two finite numbers or a speed that is not one.
        SolverError
            If the motor state diverges (non-finite currents).
        """
        v = project_to_circle(as_array(v_cmd, "v_cmd", (2,)), self.u_max)
        w = float(as_array(omega_e, "omega_e", ()))
        if self.delay_steps:
            v, self._pending = self._pending, v
        v_d, v_q = float(v[0]), float(v[1])
        p = self.motor.motor_params
        try:
            if isinstance(self.motor, PMSMTruth):
                state = _rk4_flux_dq(*self._state, v_d, v_q, w, self.ts, self.substeps, p, math)
            else:
                state = _rk4_nominal_dq(*self._state, v_d, v_q, w, self.ts, self.substeps, p)
        except (OverflowError, ZeroDivisionError) as exc:
            raise SolverError(f"PMSMPlant.step: the motor state diverged at sample {self.k} "
                              f"({exc})") from exc
        if not all(math.isfinite(c) for c in state):
            raise SolverError(f"PMSMPlant.step: expected finite currents, got {state[-2:]} at "
                              f"sample {self.k}")
        self._state = state
        self._v_applied = v.copy()
        self.k += 1
        return self._measure()


# --- closed-loop excitation ---------------------------------------------------------------------


def _holds(rng: np.random.Generator, n_steps: int, min_hold: int, max_hold: int) -> list[int]:
    """Start indices of random hold segments covering ``[0, n_steps)``."""
    starts, k = [], 0
    while k < n_steps:
        starts.append(k)
        k += int(rng.integers(min_hold, max_hold + 1))
    return starts


def _speed_profile(rng: np.random.Generator, n_steps: int, p: PMSMParams) -> np.ndarray:
    """One electrical-speed profile (T,) in rad/s: constant, ramp, steps or near-nominal."""

    def draw() -> float:
        if rng.random() < 0.4:  # much of the time near nominal speed
            n = p.n_nom * rng.uniform(0.85, 1.12)
        else:
            n = p.n_max * rng.uniform(0.0, 1.0)
        n = min(n, p.n_max)
        return -n if rng.random() < 0.2 else n

    kind = rng.choice(4, p=[0.3, 0.3, 0.25, 0.15])
    if kind == 0:  # constant
        n = np.full(n_steps, draw())
    elif kind == 1:  # ramp between two speeds over a random window
        a, b = draw(), draw()
        k0, k1 = np.sort(rng.integers(0, n_steps + 1, size=2))
        t = np.arange(n_steps)
        n = a + (b - a) * np.clip((t - k0) / max(k1 - k0, 1), 0.0, 1.0)
    elif kind == 2:  # steps
        n = np.empty(n_steps)
        bounds = np.sort(rng.integers(1, max(n_steps, 2), size=int(rng.integers(1, 4))))
        for lo, hi in zip(np.r_[0, bounds], np.r_[bounds, n_steps], strict=True):
            n[lo:hi] = draw()
    else:  # nominal speed with a slow ripple
        n = p.n_nom * (1.0 + 0.05 * np.sin(2 * np.pi * np.arange(n_steps) / max(n_steps, 1)
                                           * rng.uniform(0.5, 3.0) + rng.uniform(0, 2 * np.pi)))
    return p.rpm_to_omega_e(n)


def _reference(rng: np.random.Generator, motor: _PMSMBase, omega_e: float,
               n_cand: int = 48) -> np.ndarray:
    """A current reference (2,) in the disk ``|i| <= 0.95 i_max`` whose steady-state voltage
    at speed ``omega_e`` fits in 95 % of the circle (the one needing the least voltage if
    none of ``n_cand`` candidates does). At high speed this is field weakening: the feasible
    set shrinks around ``i_d = -psi_p / L_d``."""
    p = motor.motor_params
    r = 0.95 * p.i_max * np.sqrt(rng.uniform(0.0, 1.0, n_cand))
    phi = rng.uniform(0.0, 2 * np.pi, n_cand)
    cand = np.stack([r * np.cos(phi), r * np.sin(phi)], axis=1)
    # bias towards the motor's operating half-plane i_d <= 0
    flip = rng.random(n_cand) < 0.6
    cand[flip, 0] = -np.abs(cand[flip, 0])
    psi = motor.flux(cand)
    v_d = p.r_s * cand[:, 0] - omega_e * psi[:, 1]
    v_q = p.r_s * cand[:, 1] + omega_e * psi[:, 0]
    vol = np.hypot(v_d, v_q) / p.u_max
    ok = np.flatnonzero(vol <= 0.95)
    return cand[ok[0]] if ok.size else cand[int(np.argmin(vol))]


def _limit_priority(
    v_ff: np.ndarray, v_pi: np.ndarray, u_max: float
) -> tuple[np.ndarray, np.ndarray]:
    """``(v_ff + a v_pi, a)`` with the largest ``a`` in [0, 1] that fits in the circle.

    Keeping the back-EMF feed-forward and shortening only the PI part keeps the direction of
    the flux correction; an angle-preserving clip of the sum loses control at high speed (and
    lets ``i_d`` run far past ``i_max``). Feed-forwards outside the circle are projected onto it.
    """
    ff = project_to_circle(v_ff, u_max)
    fd = np.sum(ff * v_pi, axis=1)
    dd = np.sum(v_pi * v_pi, axis=1)
    c = np.sum(ff * ff, axis=1) - u_max**2  # <= 0
    with np.errstate(invalid="ignore", divide="ignore"):
        a = (-fd + np.sqrt(np.maximum(fd * fd - dd * c, 0.0))) / dd
    a = np.where(dd > 0, np.clip(a, 0.0, 1.0), 1.0)
    # the recorded voltage must satisfy the inverter's limit exactly (rounding)
    return project_to_circle(ff + a[:, None] * v_pi, u_max), a


def excitation_draws(
    rng: np.random.Generator, motor: _PMSMBase, n: int, t_len: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The random parts of :func:`excite`, drawn in a fixed order from ``rng``.

    Returns speed profiles (n, T) in rad/s, current references (n, T, 2) in A (each feasible
    until the next one has been reached), voltage dither (n, T, 2) in V and the PI bandwidths
    (n,) in rad/s. Shared with other data sources (gym-electric-motor) so that the same seed
    gives the same excitation.
    """
    p = motor.motor_params
    omega = np.empty((n, t_len))
    ref = np.empty((n, t_len, 2))
    dither = np.empty((n, t_len, 2))
    wc = np.empty(n)
    for j in range(n):
        omega[j] = _speed_profile(rng, t_len, p)
        starts = _holds(rng, t_len, 30, 300)
        for lo, hi in zip(starts, [*starts[1:], t_len], strict=True):
            if rng.random() < 0.05:
                ref[j, lo:hi] = 0.0
            else:
                # feasible until the next reference has been reached (speed steps)
                window = omega[j, lo:min(hi + 300, t_len)]
                w_top = float(window[np.argmax(np.abs(window))])
                ref[j, lo:hi] = _reference(rng, motor, w_top)
        amp = rng.uniform(0.0, 8.0)
        starts = _holds(rng, t_len, 1, 10)
        for lo, hi in zip(starts, [*starts[1:], t_len], strict=True):
            dither[j, lo:hi] = rng.uniform(-amp, amp, 2)
        wc[j] = 2 * np.pi * rng.uniform(100.0, 500.0)
    return omega, ref, dither, wc


def excite(
    n_trajectories: int,
    n_steps: int,
    seed: int,
    ts: float = 1e-4,
    params: PMSMParams | None = None,
    truth: bool = True,
    substeps: int | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Training data: the PMSM in closed loop with a PI tracking random current references.

    An open-loop voltage step of a few volts would drive hundreds of amperes (R_s = 18 mOhm),
    so the motor is excited in closed loop (DESIGN.md section 7):

    - speed (exogenous, held by a load machine), one profile per trajectory: constant, a ramp,
      steps, or nominal speed with a slow 5 % ripple; speeds up to ``n_max``, 40 % of the draws
      at 0.85-1.12 ``n_nom``, 20 % negative;
    - references: piecewise constant, held 30-300 samples, uniform in ``|i| <= 0.95 i_max``
      (``i_d`` folded to ``<= 0`` with probability 0.6, 5 % zero), each one feasible (steady-state
      voltage within 95 % of the circle) at the segment's top speed incl. the next 300 samples,
      so that at high speed they are field-weakening points with negative ``i_d``;
    - the PI: discrete, on the flux error ``psi(i_ref) - psi(i)`` with the motor's own flux map,
      i.e. a current PI with gains ``L_diff omega_c`` (bandwidth ``omega_c`` drawn per trajectory
      in 2 pi [100, 500] rad/s, integral corner a decade lower), decoupling feed-forward
      ``R i + omega_e J psi``, conditional-integration anti-windup;
    - the voltage limit: the PI part is shortened (feed-forward kept) until the command fits
      in the inverter's circle, so that saturated transients keep the direction of the
      correction (an angle-preserving clip of the sum loses the flux at high speed);
    - voltage dither: piecewise constant, held 1-10 samples, amplitude drawn per trajectory in
      [0, 8] V, added to the PI output.

    The *applied* voltages (inside the circle) and the speed are recorded as ``u``; the
    currents stay within about 1.03 ``i_max`` (the dither's excursions).

    Parameters
    ----------
    n_trajectories, n_steps
        Batch size N and samples per trajectory T.
    seed
        Seed of all random draws (the result is a deterministic function of the arguments).
    ts
        Sample time in s.
    params
        Motor parameters (default :class:`PMSMParams`).
    truth
        Simulate the saturating :class:`PMSMTruth` (default) or the :class:`PMSMNominal`.
    substeps
        RK4 substeps per sample (default: the motor's ``default_substeps``).

    Returns
    -------
    tuple
        ``x`` (N, T + 1, 2) true currents in A and ``u`` (N, T, 3) applied ``(v_d, v_q)`` in V
        and ``omega_e`` in rad/s.
    """
    for name, v in (("n_trajectories", n_trajectories), ("n_steps", n_steps)):
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
            raise ConfigError(f"{name}: expected an integer >= 1, got {v!r}")
    ts = positive(ts, "ts")
    motor: _PMSMBase = PMSMTruth(params) if truth else PMSMNominal(params)
    p = motor.motor_params
    substeps = motor.default_substeps if substeps is None else int(substeps)
    if substeps < 1:
        raise ConfigError(f"substeps: expected an integer >= 1, got {substeps}")
    rng = np.random.default_rng(seed)
    n, t_len = int(n_trajectories), int(n_steps)

    omega, ref, dither, wc = excitation_draws(rng, motor, n, t_len)
    wi = wc / 10.0  # integral corner a decade below the bandwidth

    x = np.empty((n, t_len + 1, 2))
    u = np.empty((n, t_len, 3))
    i = ref[:, 0].copy()  # start in steady state at the first reference
    z = np.zeros((n, 2))
    psi_ref = motor.flux(ref.reshape(-1, 2)).reshape(n, t_len, 2)
    state = _motor_state(motor, i)
    x[:, 0] = i
    for k in range(t_len):
        w = omega[:, k]
        psi = state if state is not None else motor.flux(i)
        e = psi_ref[:, k] - psi
        ff = np.stack([p.r_s * i[:, 0] - w * psi[:, 1], p.r_s * i[:, 1] + w * psi[:, 0]], axis=1)
        v_pi = wc[:, None] * e + z + dither[:, k]
        v, a = _limit_priority(ff, v_pi, p.u_max)
        # conditional integration (anti-windup): integrate only while the PI part is unclipped
        z = z + np.where(a[:, None] >= 1.0, ts * wi[:, None] * wc[:, None] * e, 0.0)
        uk = np.concatenate([v, w[:, None]], axis=1)
        state, i = motor._advance(state, i, uk, ts, substeps)
        x[:, k + 1] = i
        u[:, k] = uk
    return x, u
