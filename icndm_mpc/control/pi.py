"""Per-axis PI current controller for the PMSM, designed and verified with python-control.

Design (:func:`design_pi`): internal-model / pole-zero-cancellation design on the current loop
``1/(L s + R)``. The plant is discretised with ``control.c2d`` (zero-order hold) and the
computation delay ``z^-delay_steps`` is included, so the gains are those of the *discrete* loop
that actually runs:

* the PI ``C(z) = Kp + Ki Ts z/(z - 1)`` (backward-Euler integral) has its zero placed on the
  ZOH plant pole ``a = exp(-R Ts / L)``, which leaves the loop ``k / (z^d (z - 1))``;
* ``k`` puts a real closed-loop pole at ``p = exp(-w_b Ts)``, i.e. ``k = p^d (1 - p)``, so that
  the closed loop is dominated by a first-order lag of bandwidth ``w_b``.

For ``Ts -> 0`` this gives the textbook continuous IMC gains ``Kp = L w_b``, ``Ki = R w_b``
(kept in :class:`PIDesign` as ``kp_continuous`` / ``ki_continuous``). The textbook gains used
directly at 10 kHz with one step of delay give a closed loop about 1.5x faster than asked for at
``w_b = 2000 rad/s``; the discrete design reproduces ``w_b``. The design is then checked with the
package: ``control.stability_margins`` for the phase margin (settings below the threshold are
rejected), ``control.step_response`` / ``control.step_info`` for the closed-loop rise time, from
which the measured bandwidth ``ln(9) / t_rise`` is reported.

Controller (:class:`PIController`): the d and q PIs act on ``[i_d* - i_d, i_q* - i_q]``, the
decoupling feed-forward ``v_d += -omega L_q i_q``, ``v_q += omega (L_d i_d + psi_p)`` uses the
measured currents and speed, the voltage is limited to the inverter circle ``|v| <= u_max`` and
the integrators are protected against wind-up. ``u_max`` is the circle the drive measures this
sample (``SampleContext.u_max``, from the DC link) when the closed loop passes one, else the
nominal limit of the motor parameters.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass
from typing import Any

import control
import numpy as np

from icndm_mpc._core.errors import ConfigError
from icndm_mpc._core.validate import as_array, positive
from icndm_mpc.control.base import Action, Controller, SampleContext
from icndm_mpc.control.settings import PISettings

__all__ = ["PIDesign", "PIController", "design_pi", "limit_voltage"]

@dataclass(frozen=True)
class PIDesign:
    """Gains of one current axis and their verification by python-control.

    Attributes
    ----------
    L, R, ts, delay_steps, bandwidth_rad_s
        Design inputs (H, Ohm, s, samples, rad/s).
    kp, ki
        Gains of ``v = kp e + ki * integral(e)`` (V/A, V/(A s)); the integral is accumulated as
        ``ki ts e_k`` per sample (backward Euler).
    kp_continuous, ki_continuous
        The continuous-time IMC gains ``L w_b`` and ``R w_b`` the discrete ones tend to.
    phase_margin_deg, gain_margin, crossover_rad_s
        From ``control.stability_margins`` of the discrete loop with the delay
        (``gain_margin`` as a ratio, ``inf`` if none).
    rise_time_s
        10-90 % rise time of ``control.step_response`` of the closed loop, linearly
        interpolated between samples.
    rise_time_step_info_s
        The same from ``control.step_info`` (sample-quantised).
    measured_bandwidth_rad_s
        ``ln(9) / rise_time_s``, the bandwidth of the first-order lag with that rise time.
    overshoot_pct, settling_time_s
        From ``control.step_info`` (2 % band).
    closed_loop_poles
        Poles of the minimal closed loop (after the cancellation).
    """

    L: float
    R: float
    ts: float
    delay_steps: int
    bandwidth_rad_s: float
    kp: float
    ki: float
    kp_continuous: float
    ki_continuous: float
    phase_margin_deg: float
    gain_margin: float
    crossover_rad_s: float
    rise_time_s: float
    rise_time_step_info_s: float
    measured_bandwidth_rad_s: float
    overshoot_pct: float
    settling_time_s: float
    closed_loop_poles: tuple[complex, ...]

    def as_dict(self) -> dict[str, Any]:
        """JSON-friendly dict (poles as ``[re, im]`` pairs)."""
        out = {k: getattr(self, k) for k in self.__dataclass_fields__}
        out["closed_loop_poles"] = [[float(p.real), float(p.imag)] for p in self.closed_loop_poles]
        return out


def _loop(L: float, R: float, ts: float, delay_steps: int, kp: float, ki: float):
    """Discrete open loop ``C(z) z^-d G_zoh(z)`` as python-control transfer functions."""
    plant = control.c2d(control.tf([1.0], [L, R]), ts, method="zoh")
    pi = control.tf([kp + ki * ts, -kp], [1.0, -1.0], ts)
    delay = control.tf([1.0], [1.0] + [0.0] * delay_steps, ts)
    return pi * delay * plant


def _interp_crossing(t: np.ndarray, y: np.ndarray, level: float) -> float:
    """First time ``y`` reaches ``level`` (rising), linearly interpolated between samples."""
    idx = np.nonzero(y >= level)[0]
    if idx.size == 0:
        return math.nan
    i = int(idx[0])
    if i == 0:
        return float(t[0])
    return float(t[i - 1] + (level - y[i - 1]) / (y[i] - y[i - 1]) * (t[i] - t[i - 1]))


def design_pi(
    L: float,
    R: float,
    bandwidth: float,
    ts: float,
    delay_steps: int = 1,
    *,
    min_phase_margin_deg: float = 0.0,
) -> PIDesign:
    """Design the PI of one current axis ``1/(L s + R)`` for a closed-loop bandwidth.

    Parameters
    ----------
    L, R
        Inductance (H) and resistance (Ohm) of the axis.
    bandwidth
        Closed-loop bandwidth ``w_b`` in rad/s.
    ts
        Sample time in s.
    delay_steps
        Computation delay in samples included in the loop.
    min_phase_margin_deg
        Reject designs with a smaller phase margin.

    Returns
    -------
    PIDesign
        Gains and their verification by python-control.

    Raises
    ------
    ConfigError
        If an argument is out of range, if ``w_b`` is too high for ``ts`` and the delay (the
        placed pole would not dominate, or the loop is unstable), or if the phase margin is below
        ``min_phase_margin_deg``.
    """
    L = positive(L, "design_pi L")
    R = positive(R, "design_pi R")
    wb = positive(bandwidth, "design_pi bandwidth")
    ts = positive(ts, "design_pi ts")
    if isinstance(delay_steps, bool) or not isinstance(delay_steps, int) or delay_steps < 0:
        raise ConfigError(f"design_pi delay_steps: expected an integer >= 0, got {delay_steps!r}")
    d = delay_steps
    a = math.exp(-R * ts / L)  # ZOH plant pole, cancelled by the PI zero
    p = math.exp(-wb * ts)  # wanted dominant closed-loop pole
    if not 0.0 < p < 1.0:  # exp under/overflowed to 0 or 1: no loop to design
        raise ConfigError(
            f"PI design: expected the placed pole exp(-bandwidth ts) strictly inside (0, 1), got "
            f"{p:g} (bandwidth {wb:g} rad/s, ts {ts:g} s)"
        )
    k = p**d * (1.0 - p)  # loop gain of k / (z^d (z - 1)) with a root at z = p
    kc = k * R / (1.0 - a)  # (kp + ki ts), since the ZOH plant gain is (1 - a) / R
    kp, ki = kc * a, kc * (1.0 - a) / ts

    loop = _loop(L, R, ts, d, kp, ki)
    closed = control.minreal(control.feedback(loop, 1), tol=1e-9, verbose=False)
    poles = tuple(complex(z) for z in np.atleast_1d(closed.poles()))
    radius = max(abs(z) for z in poles)
    if radius >= 1.0:
        raise ConfigError(
            f"PI design: expected a stable closed loop, got a pole of magnitude {radius:.4f} "
            f"(bandwidth {wb:g} rad/s, ts {ts:g} s, delay {d})"
        )
    # The placed pole must dominate with a time-scale separation of at least 2 (the other poles
    # inside |z| <= p^2), else the closed loop is not the first-order lag the bandwidth names.
    i_placed = int(np.argmin([abs(z - p) for z in poles]))
    others = max((abs(z) for j, z in enumerate(poles) if j != i_placed), default=0.0)
    if abs(poles[i_placed] - p) > 1e-6 or others > p * p:
        raise ConfigError(
            f"PI design: bandwidth {wb:g} rad/s is too high for ts {ts:g} s and a delay of {d} "
            f"step(s): expected the other closed-loop poles within |z| <= {p * p:.4f} (twice as "
            f"fast as the placed pole {p:.4f}), got a pole of magnitude {others:.4f}"
        )
    with warnings.catch_warnings():
        # The margin search evaluates the discrete loop up to (and past) Nyquist by design.
        warnings.filterwarnings("ignore", message=".*above Nyquist frequency")
        gm, pm, _, _, wgc, _ = control.stability_margins(loop)
    pm = float(pm)
    if not pm >= min_phase_margin_deg:
        raise ConfigError(
            f"PI design: expected a phase margin >= {min_phase_margin_deg:g} deg, got "
            f"{pm:.2f} deg (bandwidth {wb:g} rad/s, ts {ts:g} s, delay {d})"
        )
    # Ten closed-loop time constants cover the step response.
    t = np.arange(0.0, (int(10.0 / (wb * ts)) + 10 * (d + 2)) * ts, ts)
    resp = control.step_response(closed, T=t)
    y = np.asarray(resp.outputs, dtype=np.float64).reshape(-1)
    yf = float(control.dcgain(closed))
    tr = _interp_crossing(resp.time, y, 0.9 * yf) - _interp_crossing(resp.time, y, 0.1 * yf)
    info = control.step_info(closed, T=t, SettlingTimeThreshold=0.02)
    return PIDesign(
        L=L,
        R=R,
        ts=ts,
        delay_steps=d,
        bandwidth_rad_s=wb,
        kp=float(kp),
        ki=float(ki),
        kp_continuous=L * wb,
        ki_continuous=R * wb,
        phase_margin_deg=pm,
        gain_margin=float(gm),
        crossover_rad_s=float(wgc),
        rise_time_s=float(tr),
        rise_time_step_info_s=float(info["RiseTime"]),
        measured_bandwidth_rad_s=float(math.log(9.0) / tr),
        overshoot_pct=float(info["Overshoot"]),
        settling_time_s=float(info["SettlingTime"]),
        closed_loop_poles=poles,
    )


def limit_voltage(v: np.ndarray, u_max: float, mode: str = "d_priority") -> np.ndarray:
    """Limit ``[v_d, v_q]`` to the circle ``|v| <= u_max``.

    ``"d_priority"`` clips ``v_d`` to ``[-u_max, u_max]`` and ``v_q`` to what is left of the
    circle; ``"scale"`` scales the vector back onto the circle. Vectors inside are unchanged.
    """
    vd, vq = float(v[0]), float(v[1])
    if vd * vd + vq * vq <= u_max * u_max:
        return np.array([vd, vq])
    if mode == "scale":
        s = u_max / math.hypot(vd, vq)
        return np.array([vd * s, vq * s])
    vd = min(max(vd, -u_max), u_max)
    vq_max = math.sqrt(max(u_max * u_max - vd * vd, 0.0))
    return np.array([vd, min(max(vq, -vq_max), vq_max)])


def _field(params: Any, name: str) -> Any:
    """``params.name``, also accepting the capitalised spelling (``L_d`` for ``l_d``)."""
    for key in (name, name[0].upper() + name[1:]):
        if hasattr(params, key):
            return getattr(params, key)
    raise ConfigError(f"PIController params: expected an attribute {name!r}, got {type(params)}")


class PIController(Controller):
    """Per-axis PI current controller with decoupling and anti-windup.

    Parameters
    ----------
    params
        Motor parameters (``l_d``, ``l_q``, ``r_s``, ``psi_p``, ``u_max``), e.g.
        :class:`icndm_mpc.plants.pmsm.PMSMParams`; the gains use the nominal inductances.
    settings
        :class:`PISettings`.

    Raises
    ------
    ConfigError
        If the design of either axis is rejected (see :func:`design_pi`).
    """

    name = "pi"

    def __init__(self, params: Any, settings: PISettings | None = None) -> None:
        self.params = params
        self.settings = settings = settings if settings is not None else PISettings()
        if not isinstance(settings, PISettings):
            raise ConfigError(f"PIController settings: expected PISettings, got {type(settings)}")
        self.L_d = positive(_field(params, "l_d"), "PMSMParams.l_d")
        self.L_q = positive(_field(params, "l_q"), "PMSMParams.l_q")
        self.R_s = positive(_field(params, "r_s"), "PMSMParams.r_s")
        self.psi_p = positive(_field(params, "psi_p"), "PMSMParams.psi_p", allow_zero=True)
        self.u_max = positive(_field(params, "u_max"), "PMSMParams.u_max")
        kw = dict(
            bandwidth=settings.bandwidth_rad_s,
            ts=settings.ts,
            delay_steps=settings.delay_steps,
            min_phase_margin_deg=settings.min_phase_margin_deg,
        )
        self.design_d = design_pi(self.L_d, self.R_s, **kw)
        self.design_q = design_pi(self.L_q, self.R_s, **kw)
        self.kp = np.array([self.design_d.kp, self.design_q.kp])
        self.ki_ts = np.array([self.design_d.ki, self.design_q.ki]) * settings.ts
        self.reset()

    @property
    def ts(self) -> float:
        """Sample time in s that the design assumes (``settings.ts``)."""
        return float(self.settings.ts)

    @property
    def delay_steps(self) -> int:
        """Computation delay in samples that the design assumes (``settings.delay_steps``)."""
        return int(self.settings.delay_steps)

    @property
    def integral(self) -> np.ndarray:
        """Integrator states ``[d, q]`` in V (a copy)."""
        return self._integral.copy()

    def reset(self) -> None:
        """Zero the integrators."""
        self._integral = np.zeros(2)

    def step(
        self, measurement: np.ndarray, reference: np.ndarray, exogenous: np.ndarray,
        context: SampleContext | None = None,
    ) -> Action:
        """One sample: measured ``[i_d, i_q]`` (A), reference (A), ``[omega_e]`` (rad/s).

        ``context.u_max`` (V), when given, is the voltage circle of this sample (from the
        measured DC link); the limiter and the anti-windup use it instead of the nominal
        ``u_max``. ``context.applied`` is not used (the PI has no model to feed).

        Returns
        -------
        Action
            ``u = [v_d, v_q]`` inside the voltage circle, status ``"ok"``, 0 iterations; ``info``
            holds ``saturated`` (bool) and ``u_max`` (the limit used, V).

        Raises
        ------
        ShapeError, NonFiniteError
            On a wrongly shaped or non-finite measurement, reference or speed.
        ConfigError
            On a ``context.u_max`` that is not a number > 0.
        """
        t0 = time.perf_counter()
        i = as_array(measurement, "PIController measurement", (2,))
        r = as_array(reference, "PIController reference", (2,))
        w = float(as_array(exogenous, "PIController exogenous (omega_e)", (1,))[0])
        u_max = self.u_max
        if context is not None and context.u_max is not None:
            u_max = positive(context.u_max, "PIController context.u_max")
        s = self.settings
        e = r - i
        integral = self._integral + self.ki_ts * e
        v = self.kp * e + integral
        if s.decoupling:
            v = v + np.array([-w * self.L_q * i[1], w * (self.L_d * i[0] + self.psi_p)])
        v_lim = limit_voltage(v, u_max, s.voltage_limit)
        excess = v_lim - v
        saturated = bool(np.any(excess != 0.0))
        if saturated and s.anti_windup == "back_calculation":
            integral = integral + s.anti_windup_gain * excess
        elif saturated and s.anti_windup == "clamping":
            # Hold an axis' integrator while the limit cuts it and the error pushes it further.
            hold = (excess != 0.0) & (e * excess < 0.0)
            integral = np.where(hold, self._integral, integral)
        self._integral = integral
        return Action(
            u=v_lim,
            status="ok",
            iterations=0,
            compute_time_s=time.perf_counter() - t0,
            info={"saturated": saturated, "u_max": u_max},
        )
