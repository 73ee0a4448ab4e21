"""The PMSM behind its inverter (voltage circle, dead time, device drop, the PWM's rotation),
computation delay and current sensors.

:class:`PMSMPlant` implements :class:`icndm_mpc.plants.protocol.Plant`: besides the currents it
reports the
measured DC-link voltage of each sample (the motor's ``u_dc``, or a schedule such as the fault
campaign's supply sag) and whether the inverter clipped the voltage that acted.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from icndm_mpc._core.errors import ConfigError, SolverError
from icndm_mpc._core.validate import as_array, positive
from icndm_mpc.plants.drive import CurrentSensor, DelayLine, SensedPlant
from icndm_mpc.plants.pmsm.flux import flux_linkage
from icndm_mpc.plants.pmsm.integration import rk4_flux_dq, rk4_nominal_dq
from icndm_mpc.plants.pmsm.inverter import TYPICAL, Inverter, terminal_voltage
from icndm_mpc.plants.pmsm.models import PMSMNominal, PMSMTruth

__all__ = ["PMSMPlant", "project_to_circle", "CLIP_RTOL"]

#: A voltage counts as clipped when the inverter cuts more than this fraction of the circle's
#: radius (commands the controllers put on the circle differ from it by rounding only).
CLIP_RTOL = 1e-9

#: A DC-link schedule: sample index ``k`` -> DC-link voltage in V during ``[t_k, t_{k+1})``.
UdcSchedule = Callable[[int], float]
#: A sensor fault: ``(k, measurement (2,))`` -> the faulted measurement (2,) reported at ``t_k``.
SensorFault = Callable[[int, np.ndarray], np.ndarray]


def project_to_circle(v: np.ndarray, u_max: float) -> np.ndarray:
    """Scale voltages ``v (..., 2)`` onto the circle ``|v| <= u_max``, preserving their angle."""
    norm = np.hypot(v[..., 0], v[..., 1])
    return v * (u_max / np.maximum(norm, u_max))[..., None]


class PMSMPlant(SensedPlant):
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
        Computation delay in samples, an integer ``N >= 0``: the voltage commanded at sample
        ``k`` acts during ``[t_{k+N}, t_{k+N+1})`` (0: at once; 1: the one-step delay of a
        digital controller).
    noise_std
        Standard deviation of the zero-mean Gaussian current-sensor noise in A (per axis).
    offset
        Current-sensor offset ``(d, q)`` in A.
    seed
        Seed of the noise generator (re-seeded by every :meth:`reset`).
    u_dc
        DC-link voltage: ``None`` (the motor's ``u_dc``, constant), a number in V, or a
        schedule ``k -> V`` (the voltage during sample ``k``; see :meth:`set_u_dc`).
    sensor_fault
        Optional ``(k, measurement) -> measurement`` applied to every measured current (the
        fault campaign's spikes), after the noise and offset.
    inverter
        The inverter's dead time, device drop and PWM rotation
        (:class:`~icndm_mpc.plants.pmsm.inverter.Inverter`; default its typical values, the
        shipped motor file's ``[inverter]``); ``None`` or one with ``enabled = False``: the
        command acts as commanded (the plant before the inverter, bit for bit).

    Notes
    -----
    The inverter projects the voltage that acts during sample ``k`` onto the linear-modulation
    circle ``|v| <= u_dc(k) / sqrt(3)`` (scaled onto the circle, angle preserved), after the
    delay: a command is clipped against the DC link of the sample in which it acts. The drive
    measures the DC link without error: :attr:`u_dc_measured` is ``u_dc(k)`` at sample ``k``.
    The inverter's non-idealities then act on the clipped command
    (:func:`~icndm_mpc.plants.pmsm.inverter.terminal_voltage`, from the currents and the
    electrical angle at the sample's start; the angle starts at 0 on every reset and turns with
    the speed). :attr:`last_applied_voltage` is the command after the circle (what the drive
    knows), :attr:`last_terminal_voltage` what reached the motor.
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
        u_dc: float | UdcSchedule | None = None,
        sensor_fault: SensorFault | None = None,
        inverter: Inverter | None = TYPICAL,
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
        self._line = DelayLine(delay_steps)
        self.delay_steps = self._line.steps
        self.sensor = CurrentSensor(noise_std, offset, seed)
        self.set_u_dc(u_dc)
        if sensor_fault is not None and not callable(sensor_fault):
            raise ConfigError(f"sensor_fault: expected None or a callable (k, y) -> y, got "
                              f"{type(sensor_fault).__name__}")
        self.sensor_fault = sensor_fault
        if inverter is not None and not isinstance(inverter, Inverter):
            raise ConfigError(f"inverter: expected None or an Inverter, got "
                              f"{type(inverter).__name__}")
        self.inverter = inverter if inverter is not None and inverter.enabled else None
        self.reset()

    def set_u_dc(self, u_dc: float | UdcSchedule | None) -> None:
        """Set the DC-link voltage: ``None`` (the motor's), a constant in V or a schedule
        ``k -> V`` (called once per sample; it must return a finite voltage > 0).

        Raises
        ------
        ConfigError
            On a non-positive constant or something that is neither a number nor callable.
        """
        if u_dc is None:
            u_dc = float(self.motor.motor_params.u_dc)
        if callable(u_dc):
            self._u_dc_schedule: UdcSchedule | None = u_dc
            self._u_dc_const = math.nan
        elif isinstance(u_dc, bool) or not isinstance(u_dc, int | float | np.floating):
            raise ConfigError(f"u_dc: expected None, a voltage in V or a schedule k -> V, got "
                              f"{u_dc!r}")
        else:
            self._u_dc_schedule = None
            self._u_dc_const = positive(u_dc, "u_dc")

    def u_dc_at(self, k: int) -> float:
        """DC-link voltage in V during sample ``k``.

        Raises
        ------
        ConfigError
            If the schedule returns something that is not a finite voltage > 0.
        """
        if self._u_dc_schedule is None:
            return self._u_dc_const
        value = self._u_dc_schedule(int(k))
        if isinstance(value, bool) or not isinstance(value, int | float | np.floating) \
                or not math.isfinite(value) or value <= 0:
            raise ConfigError(f"PMSMPlant u_dc schedule: expected a finite voltage > 0 at sample "
                              f"{k}, got {value!r}")
        return float(value)

    @property
    def u_max(self) -> float:
        """Nominal voltage limit in V (the motor's ``u_dc / sqrt(3)``)."""
        return self.motor.u_max

    @property
    def u_dc_measured(self) -> float:
        """DC-link voltage in V measured at the current sample instant (for the next command)."""
        return self.u_dc_at(self.k)

    @property
    def clipped(self) -> bool:
        """Whether the inverter clipped the voltage that acted during the last sample (cut it
        by more than :data:`CLIP_RTOL` of the radius)."""
        return self._clipped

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
        """Voltage (2,) in V commanded to the modulator for the last sample (after the circle
        and delay): what the drive knows of the voltage that acted."""
        return self._v_applied.copy()

    @property
    def last_terminal_voltage(self) -> np.ndarray:
        """Mean voltage (2,) in V at the motor's terminals during the last sample (the applied
        voltage through the inverter's dead time, device drop and rotation)."""
        return self._v_terminal.copy()

    def reset(self, i0: Any = (0.0, 0.0), v0: Any = (0.0, 0.0),
              seed: int | None = None) -> np.ndarray:
        """Set the true current to ``i0`` and return its measurement (2,) in A.

        ``v0`` is the voltage that fills the delay line (acts during the first
        ``delay_steps`` samples); ``seed`` replaces the constructor's noise seed for this run.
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
        v0 = as_array(v0, "v0", (2,))
        # the commands issued but not yet applied (clipped when they act)
        self._line.fill(v0.copy())
        self._v_applied = np.zeros(2)
        self._v_terminal = np.zeros(2)
        self._theta = 0.0
        self._clipped = False
        self.sensor.reseed(seed)
        self.k = 0
        return self._measure()

    def _measure(self) -> np.ndarray:
        y = self.sensor.measure(self._state[-2:])
        if self.sensor_fault is not None:
            y = as_array(self.sensor_fault(self.k, y), f"sensor_fault at sample {self.k}", (2,))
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
        v = as_array(v_cmd, "v_cmd", (2,))
        w = float(as_array(omega_e, "omega_e", ()))
        v = self._line.push(v)
        u_now = self.u_dc_at(self.k) / math.sqrt(3.0)
        norm = math.hypot(float(v[0]), float(v[1]))
        clipped = norm > u_now * (1.0 + CLIP_RTOL)
        if norm > u_now:
            v = project_to_circle(v, u_now)
        v_d, v_q = float(v[0]), float(v[1])
        if self.inverter is not None:
            i_d, i_q = self._state[-2:]
            v_d, v_q = (float(c) for c in terminal_voltage(
                v_d, v_q, i_d, i_q, self._theta, w, u_now * math.sqrt(3.0), self.ts,
                self.inverter))
            self._theta = math.remainder(self._theta + w * self.ts, 2.0 * math.pi)
        p = self.motor.motor_params
        try:
            if isinstance(self.motor, PMSMTruth):
                state = rk4_flux_dq(*self._state, v_d, v_q, w, self.ts, self.substeps, p, math)
            else:
                state = rk4_nominal_dq(*self._state, v_d, v_q, w, self.ts, self.substeps, p)
        except (OverflowError, ZeroDivisionError) as exc:
            raise SolverError(f"PMSMPlant.step: the motor state diverged at sample {self.k} "
                              f"({exc})") from exc
        if not all(math.isfinite(c) for c in state):
            raise SolverError(f"PMSMPlant.step: expected finite currents, got {state[-2:]} at "
                              f"sample {self.k}")
        self._state = state
        self._v_applied = v.copy()
        self._v_terminal = np.array([v_d, v_q])
        self._clipped = clipped
        self.k += 1
        return self._measure()
