"""The PMSM behind its inverter (voltage circle), computation delay and current sensors."""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import numpy as np

from icndm_mpc._validate import as_array, positive
from icndm_mpc.errors import ConfigError, SolverError
from icndm_mpc.systems.pmsm.flux import flux_linkage
from icndm_mpc.systems.pmsm.integration import rk4_flux_dq, rk4_nominal_dq
from icndm_mpc.systems.pmsm.models import PMSMNominal, PMSMTruth

__all__ = ["PMSMPlant", "project_to_circle"]


def project_to_circle(v: np.ndarray, u_max: float) -> np.ndarray:
    """Scale voltages ``v (..., 2)`` onto the circle ``|v| <= u_max``, preserving their angle."""
    norm = np.hypot(v[..., 0], v[..., 1])
    return v * (u_max / np.maximum(norm, u_max))[..., None]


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
        Computation delay in samples, an integer ``N >= 0``: the voltage commanded at sample
        ``k`` acts during ``[t_{k+N}, t_{k+N+1})`` (0: at once; 1: the one-step delay of a
        digital controller).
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
        if isinstance(delay_steps, bool) or not isinstance(delay_steps, int | np.integer) \
                or delay_steps < 0:
            raise ConfigError(f"delay_steps: expected an integer >= 0, got {delay_steps!r}")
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
        v0 = project_to_circle(as_array(v0, "v0", (2,)), self.u_max)
        # the commands issued but not yet applied, oldest first
        self._pending: deque[np.ndarray] = deque(v0.copy() for _ in range(self.delay_steps))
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
            self._pending.append(v)
            v = self._pending.popleft()
        v_d, v_q = float(v[0]), float(v[1])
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
        self.k += 1
        return self._measure()
