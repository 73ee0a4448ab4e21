"""Dead-time compensation: the feed-forward a drive engineer adds to a physics-model controller.

A datasheet model does not hold the inverter's dead time, device drop and PWM rotation
(:mod:`icndm_mpc.plants.pmsm.inverter`). The classic fix feeds forward, from the measured
current's sign, the voltage the inverter will lose: here its mean over the electrical angle,
``-mean_dead_time_error(i)`` (the current vector's direction in dq, with the smooth zero
crossing; the sixth harmonic stays, as it does with a sign-based compensation in dq), and turns
the command by ``+omega_e ts / 2`` against the PWM's rotation: ``u = R(omega_e ts / 2) u_inner
+ ff``, whose mean through the inverter is ``u_inner``. :class:`DeadTimeCompensated`
wraps any controller: the inner one plans in the voltage the motor gets, with the circle
shortened by the feed-forward's length, and sees the applied voltage mapped back the same way.
The compensation knows the inverter as the motor file states it (a drive measures it once).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from icndm_mpc._core.errors import ConfigError
from icndm_mpc._core.validate import check_bool, positive
from icndm_mpc.control.base import Action, Controller, ControllerWrapper, SampleContext
from icndm_mpc.plants.pmsm.inverter import Inverter, mean_dead_time_error

__all__ = ["DeadTimeSettings", "DeadTimeCompensated", "feed_forward"]


@dataclass(frozen=True)
class DeadTimeSettings:
    """Settings of the compensation (``controllers/deadtime.toml``).

    Attributes
    ----------
    enabled
        Whether the physics-model controllers (the datasheet model's MPCs, the oracle, the PI)
        get it.
    scale
        Share of the stated inverter's dead-time voltage fed forward (1: all of it).
    rotation
        Whether the command is turned by ``+omega_e ts / 2`` against the PWM's rotation.
    """

    enabled: bool = True
    scale: float = 1.0
    rotation: bool = True

    def __post_init__(self) -> None:
        check_bool(self.enabled, "deadtime enabled")
        check_bool(self.rotation, "deadtime rotation")
        object.__setattr__(self, "scale", positive(self.scale, "deadtime scale",
                                                   allow_zero=True))


def feed_forward(i: np.ndarray, inverter: Inverter, u_dc: float, ts: float,
                 scale: float = 1.0) -> np.ndarray:
    """The dq voltage (2,) in V that cancels the inverter's mean dead-time error at current
    ``i`` (2,) in A: ``-scale * mean_dead_time_error(i)``."""
    d, q = mean_dead_time_error(i[0], i[1], inverter.phase_voltage(u_dc, ts), inverter.i_zero)
    return -scale * np.array([float(d), float(q)])


class DeadTimeCompensated(ControllerWrapper):
    """``inner`` with the dead-time feed-forward and the rotation's advance (module
    docstring).

    Parameters
    ----------
    inner
        The controller (a datasheet-model MPC or the PI).
    inverter
        The inverter as the drive knows it (the motor file's ``[inverter]``).
    u_dc
        The nominal DC link in V (the context's measured one replaces it each sample).
    settings
        :class:`DeadTimeSettings`.
    """

    def __init__(self, inner: Controller, inverter: Inverter, u_dc: float,
                 settings: DeadTimeSettings = DeadTimeSettings()) -> None:
        super().__init__(inner)
        if not isinstance(inverter, Inverter):
            raise ConfigError(f"inverter: expected an Inverter, got {type(inverter).__name__}")
        self.inverter = inverter
        self.u_dc = positive(u_dc, "u_dc")
        self.compensation = settings
        self._speed: float | None = None  # the last speed the inner controller accepted

    def reset(self) -> None:
        self._speed = None
        super().reset()

    def _turn(self, v: np.ndarray, angle: float) -> np.ndarray:
        c, s = math.cos(angle), math.sin(angle)
        return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1]])

    def step(self, measurement: np.ndarray, reference: np.ndarray, exogenous: np.ndarray,
             context: SampleContext | None = None) -> Action:
        ctx = context if context is not None else SampleContext()
        u_dc = self.u_dc if ctx.u_max is None else ctx.u_max * math.sqrt(3.0)
        ff = feed_forward(np.asarray(measurement, dtype=float), self.inverter, u_dc,
                          self.ts, self.compensation.scale)
        told = float(np.asarray(exogenous).reshape(-1)[0])
        rotate = 0.5 * self.ts if self.compensation.rotation else 0.0
        u_lim = u_dc / math.sqrt(3.0)
        # the voltage applied during the last sample turned at that sample's accepted speed
        last = 0.0 if self._speed is None else self._speed  # as it was turned
        inner_ctx = SampleContext(
            u_max=max(u_lim - float(np.hypot(*ff)), 0.5 * u_lim),
            applied=None if ctx.applied is None else self._turn(
                np.asarray(ctx.applied, dtype=float) - ff, -rotate * last))
        action = self.inner.step(measurement, reference, exogenous, inner_ctx)
        # the advance follows the speed the inner controller's screen accepted: a speed it
        # flags implausible (a glitch) turns nothing, the last accepted one holds; a speed it
        # re-anchors on is accepted
        info_in = action.info or {}
        accepted = (not info_in.get("exogenous_implausible", False)
                    or info_in.get("exogenous_reanchored", False))
        if accepted and math.isfinite(told):
            self._speed = told
        speed = self._speed if self._speed is not None else 0.0
        # the inverter turns both the command and its error (taken at the sample's middle
        # angle) by -omega_e ts / 2: the advance first, then the feed-forward
        u = self._turn(np.asarray(action.u, dtype=float), rotate * speed) + ff
        info = {**(action.info or {}), "deadtime_feed_forward": ff}
        return Action(u, action.status, action.iterations, action.compute_time_s, info)

    def __getattr__(self, name: str) -> Any:
        # the inner controller's attributes (u_max, settings, ...) for reports and probes
        if name == "inner":
            raise AttributeError(name)
        return getattr(self.inner, name)
