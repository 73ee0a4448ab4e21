"""The plant interface of the closed loop, and the one check of sample time and delay.

:func:`icndm_mpc.closedloop.sim.closed_loop` steps any object that has the members of :class:`Plant`
(``docs/plants.md`` has a 20-line example). The plant is the one place that declares the sample
time ``ts`` and the computation delay ``delay_steps`` (the motor file's ``[drive]`` table when the
plant is built from a motor); every controller states the ``ts`` and ``delay_steps`` it assumes,
and :func:`check_timing` compares them before the first sample.

Per sample ``k`` the closed loop reads the plant's measured DC-link voltage ``u_dc_measured``
and hands ``SampleContext(u_max=u_dc_measured / sqrt(3), applied=last_applied_voltage)`` to the
controller; after :meth:`Plant.step` it records ``clipped`` (whether the inverter cut the voltage
that acted during the sample).

Implementations: :class:`icndm_mpc.plants.pmsm.PMSMPlant` (the simulated PMSM) and
:class:`icndm_mpc.plants.gem.GEMPlant` (gym-electric-motor's PMSM).
"""

from __future__ import annotations

import inspect
import math
from typing import Any, Protocol, runtime_checkable

import numpy as np

from icndm_mpc._core.errors import ConfigError

__all__ = ["Plant", "PLANT_MEMBERS", "check_plant_protocol", "check_timing", "accepts_context",
           "default_drive"]

#: The members :func:`check_plant_protocol` requires (those of :class:`Plant`).
PLANT_MEMBERS = ("ts", "delay_steps", "u_max", "i_max", "i_true", "last_applied_voltage",
                 "u_dc_measured", "clipped", "reset", "step")
#: Relative tolerance of the sample-time comparison.
TS_RTOL = 1e-9


@runtime_checkable
class Plant(Protocol):
    """What :func:`~icndm_mpc.closedloop.sim.closed_loop` needs of a plant (current loop of a PMSM).

    Attributes
    ----------
    ts
        Sample time in s: the plant holds each applied voltage for ``ts``.
    delay_steps
        Computation delay in samples (integer >= 0): the command given at sample ``k`` acts
        during ``[t_{k+N}, t_{k+N+1})``.
    u_max
        Nominal voltage-circle radius in V (``u_dc / sqrt(3)`` at the nominal DC link).
    i_max
        Current limit in A (references beyond it are rejected).
    i_true
        True currents ``(2,)`` in A at the current sample instant (for the record).
    last_applied_voltage
        The voltage ``(2,)`` in V that acted during the last sample (after the inverter and the
        delay); zeros before the first step.
    u_dc_measured
        The DC-link voltage in V that the drive measures at the current sample instant; the
        voltage circle available to the command computed now is ``u_dc_measured / sqrt(3)``.
    clipped
        Whether the inverter cut the voltage that acted during the last sample (it lay outside
        the circle the plant had then).
    """

    ts: float
    delay_steps: int

    @property
    def u_max(self) -> float: ...

    @property
    def i_max(self) -> float: ...

    @property
    def i_true(self) -> np.ndarray: ...

    @property
    def last_applied_voltage(self) -> np.ndarray: ...

    @property
    def u_dc_measured(self) -> float: ...

    @property
    def clipped(self) -> bool: ...

    def reset(self, i0: Any = (0.0, 0.0), seed: int | None = None) -> np.ndarray:
        """Set the true current to ``i0`` (A), re-seed the sensors, return the measurement."""

    def step(self, v_cmd: Any, omega_e: float) -> np.ndarray:
        """Apply ``v_cmd`` (2,) V at electrical speed ``omega_e`` (rad/s) for one sample; return
        the measured current (2,) A at the next sample instant."""


def check_plant_protocol(plant: Any) -> Any:
    """Return ``plant`` if it has every member of :class:`Plant`.

    Raises
    ------
    ConfigError
        Naming the missing members.
    """
    missing = [m for m in PLANT_MEMBERS if not hasattr(plant, m)]
    if missing:
        raise ConfigError(
            f"closed_loop plant: expected the members of icndm_mpc.plants.protocol.Plant "
            f"{list(PLANT_MEMBERS)} (see docs/plants.md), {type(plant).__name__} lacks {missing}")
    return plant


def default_drive() -> tuple[float, int]:
    """``(ts, delay_steps)`` of the shipped motor file's ``[drive]`` table."""
    from icndm_mpc.plants.motor import load_motor

    m = load_motor()
    return float(m.ts), int(m.delay_steps)


def _stated(controller: Any, name: str) -> Any:
    """The controller's stated ``ts`` / ``delay_steps``, ``None`` when it states none."""
    try:
        return getattr(controller, name)
    except AttributeError:
        return None


def check_timing(plant: Any, controller: Any, allow_mismatch: bool = False) -> dict[str, Any]:
    """Compare the controller's ``ts`` and ``delay_steps`` with the plant's.

    Parameters
    ----------
    plant
        A :class:`Plant`.
    controller
        A :class:`~icndm_mpc.control.base.Controller`.
    allow_mismatch
        Run a deliberate mismatch (the fault campaign's extra delay): no error, the mismatch is
        recorded in the returned dict.

    Returns
    -------
    dict
        ``plant_ts``, ``plant_delay_steps``, ``controller_ts``, ``controller_delay_steps``
        (``None`` where the controller states nothing), ``mismatch`` (list of the names that
        differ), ``allowed`` (``allow_mismatch``).

    Raises
    ------
    ConfigError
        On a mismatch without ``allow_mismatch``, naming both values.
    """
    name = getattr(controller, "name", type(controller).__name__)
    p_ts, p_delay = float(plant.ts), int(plant.delay_steps)
    c_ts, c_delay = _stated(controller, "ts"), _stated(controller, "delay_steps")
    mismatch, why = [], []
    if c_ts is not None and not math.isclose(float(c_ts), p_ts, rel_tol=TS_RTOL, abs_tol=0.0):
        mismatch.append("ts")
        why.append(f"controller {name} assumes ts = {float(c_ts):g} s, the plant samples at "
                   f"ts = {p_ts:g} s")
    if c_delay is not None and int(c_delay) != p_delay:
        mismatch.append("delay_steps")
        why.append(f"controller {name} assumes delay_steps = {int(c_delay)}, the plant delays "
                   f"by delay_steps = {p_delay}")
    if why and not allow_mismatch:
        raise ConfigError(
            "closed_loop: " + "; ".join(why) + ". Expected them equal: set the controller's "
            "settings (controllers/*.toml: ts, delay_steps or delay_compensation) from the "
            "plant's (motor file [drive]), or pass SimSettings(allow_timing_mismatch=True) to "
            "run the mismatch on purpose")
    return {"plant_ts": p_ts, "plant_delay_steps": p_delay,
            "controller_ts": None if c_ts is None else float(c_ts),
            "controller_delay_steps": None if c_delay is None else int(c_delay),
            "mismatch": mismatch, "allowed": bool(allow_mismatch)}


def accepts_context(controller: Any) -> bool:
    """Whether ``controller.step`` takes the ``context`` argument (a :class:`SampleContext`)."""
    try:
        params = inspect.signature(controller.step).parameters
    except (TypeError, ValueError):
        return False
    return "context" in params or any(p.kind is p.VAR_KEYWORD for p in params.values())
