"""The inverter between a drive's voltage command and the motor's terminals.

A voltage-source inverter does not apply the voltage it is commanded:

* **Dead time and device drop.** Each phase leg waits ``dead_time`` between switching one
  device off and the other on; during it the phase current's free-wheeling diode decides the
  output, so each PWM period loses ``dead_time / T_pwm * U_dc`` against the current's sign,
  and the conducting device (transistor or diode) drops ``v_device`` more. Per phase:
  ``dv_x = -(dead_time / ts * U_dc + v_device) tanh(i_x / i_zero)``, where the tanh is the
  smooth zero crossing that the devices' output capacitance gives (at currents below about
  ``i_zero`` the capacitance, not the diode, sets the output during the dead time). The PWM
  period is the sample period (one update per period). In dq the three phases' errors are a
  vector against the current of mean length ``4 / pi`` times the per-phase voltage, with a
  sixth harmonic of the electrical angle (the hexagon of the sign pattern).
* **The PWM's half-sample rotation.** The modulator holds the stationary-frame voltage of the
  command over the period while the rotor turns by ``omega_e ts``: in the rotor frame the mean
  voltage that acts is the command rotated by ``-omega_e ts / 2``.

Typical values (:class:`Inverter`'s defaults, the shipped motor's ``[inverter]`` table): a
300 V IGBT inverter switched at 10 kHz has 1-3 us of dead time (the interlock time its gate
driver's datasheet recommends for the module) and 1-2 V of device drop (the module datasheet's
``V_CE,sat`` and diode ``V_F`` at rated current); here 1.5 us and 1.2 V, 5.7 V per phase in
all, more than the resistive drop ``r_s i_nom = 4.3 V``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from icndm_mpc._core.errors import ConfigError

__all__ = ["Inverter", "TYPICAL", "INVERTER_KEYS", "phase_currents", "dq_of_phases",
           "dead_time_error", "terminal_voltage", "mean_dead_time_error", "data_inverter",
           "recorded_inverter", "describe", "pwm_rotation", "EXCITATION_KIND"]

#: The ``generator.kind`` of the datasets the toolkit's PMSM excitation simulates
#: (:func:`icndm_mpc.plants.pmsm.excite`); before the inverter they recorded none.
EXCITATION_KIND = "closed-loop PI excitation"

#: The keys of a motor file's ``[inverter]`` table.
INVERTER_KEYS = ("enabled", "dead_time", "v_device", "i_zero", "rotation")
_SHIFT = 2.0 * math.pi / 3.0


@dataclass(frozen=True)
class Inverter:
    """The inverter's non-idealities (module docstring).

    Attributes
    ----------
    enabled
        Whether the plant applies them (``False``: the command acts as commanded).
    dead_time
        Dead time in s per switching (``>= 0``).
    v_device
        Forward drop of the conducting device in V (``>= 0``).
    i_zero
        Current in A over which the error crosses zero (``> 0``).
    rotation
        Whether the PWM's half-sample rotation acts.
    """

    enabled: bool = True
    dead_time: float = 1.5e-6
    v_device: float = 1.2
    i_zero: float = 5.0
    rotation: bool = True

    def __post_init__(self) -> None:
        for name in ("enabled", "rotation"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"inverter {name}: expected true or false, got "
                                  f"{getattr(self, name)!r}")
        for name, low, strict in (("dead_time", 0.0, False), ("v_device", 0.0, False),
                                  ("i_zero", 0.0, True)):
            v = getattr(self, name)
            ok = isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) \
                and (v > low if strict else v >= low)
            if not ok:
                raise ConfigError(f"inverter {name}: expected a finite number "
                                  f"{'>' if strict else '>='} {low:g}, got {v!r}")
            object.__setattr__(self, name, float(v))

    def phase_voltage(self, u_dc: float, ts: float) -> float:
        """The per-phase error voltage ``dead_time / ts * u_dc + v_device`` in V."""
        return self.dead_time / ts * u_dc + self.v_device

    def to_dict(self) -> dict[str, Any]:
        """The table's values."""
        return {k: getattr(self, k) for k in INVERTER_KEYS}


#: The typical inverter of the module docstring (the shipped motor's; the plants' default).
TYPICAL = Inverter()


def phase_currents(i_d: Any, i_q: Any, theta: Any) -> tuple[Any, Any, Any]:
    """Phase currents ``(i_a, i_b, i_c)`` of ``(i_d, i_q)`` at electrical angle ``theta``
    (amplitude-invariant inverse Park)."""
    out = []
    for shift in (0.0, -_SHIFT, _SHIFT):
        th = np.asarray(theta) + shift
        out.append(i_d * np.cos(th) - i_q * np.sin(th))
    return out[0], out[1], out[2]


def dq_of_phases(v_a: Any, v_b: Any, v_c: Any, theta: Any) -> tuple[Any, Any]:
    """``(v_d, v_q)`` of phase quantities at electrical angle ``theta`` (amplitude-invariant
    Park, the inverse of :func:`phase_currents`)."""
    th = np.asarray(theta)
    d = (v_a * np.cos(th) + v_b * np.cos(th - _SHIFT) + v_c * np.cos(th + _SHIFT)) * (2 / 3)
    q = -(v_a * np.sin(th) + v_b * np.sin(th - _SHIFT) + v_c * np.sin(th + _SHIFT)) * (2 / 3)
    return d, q


def dead_time_error(i_d: Any, i_q: Any, theta_i: Any, theta_v: Any, v_phase: float,
                    i_zero: float) -> tuple[Any, Any]:
    """The dq voltage error ``(dv_d, dv_q)`` of dead time and device drop: each phase loses
    ``v_phase tanh(i_x / i_zero)``, its current ``i_x`` taken at angle ``theta_i`` and its
    error turned into dq at ``theta_v``."""
    e = [-v_phase * np.tanh(i / i_zero) for i in phase_currents(i_d, i_q, theta_i)]
    return dq_of_phases(*e, theta_v)


def pwm_rotation(v_d: Any, v_q: Any, omega_e: Any, ts: float) -> tuple[Any, Any]:
    """The mean rotor-frame voltage of a command held in the stationary frame over one sample:
    the command rotated by ``-omega_e ts / 2`` (module docstring)."""
    half = 0.5 * omega_e * ts
    c, s = np.cos(half), np.sin(half)
    return c * v_d + s * v_q, c * v_q - s * v_d


def terminal_voltage(v_d: Any, v_q: Any, i_d: Any, i_q: Any, theta: Any, omega_e: Any,
                     u_dc: Any, ts: float, inverter: Inverter) -> tuple[Any, Any]:
    """The mean dq voltage at the motor's terminals over one sample.

    ``(v_d, v_q)``: the command in V (inside the modulator's circle), ``(i_d, i_q)`` the
    currents at the sample's start, ``theta`` the electrical angle there (rad), ``omega_e``
    the electrical speed (rad/s), ``u_dc`` the DC link (V). The rotation acts on the command
    (``-omega_e ts / 2``); the dead-time error is taken from the phase currents at ``theta``
    and turned into dq at the sample's middle angle. Floats or arrays of one shape.
    """
    if not inverter.enabled:
        return v_d, v_q
    half = 0.5 * omega_e * ts
    if inverter.rotation:
        v_d, v_q = pwm_rotation(v_d, v_q, omega_e, ts)
    dv_d, dv_q = dead_time_error(i_d, i_q, theta, theta + half,
                                 inverter.phase_voltage(u_dc, ts), inverter.i_zero)
    return v_d + dv_d, v_q + dv_q


def mean_dead_time_error(i_d: Any, i_q: Any, v_phase: float, i_zero: float,
                         angles: int = 240) -> tuple[Any, Any]:
    """The dead-time error of :func:`dead_time_error` averaged over the electrical angle (the
    current fixed in dq): what a compensation from the current's sign can cancel in dq
    without the angle's sixth harmonic. ``angles`` samples of one sixth-harmonic period
    suffice, by its symmetry (the mean of a period-``pi / 3`` function); 240 resolve the
    typical zero crossing (``i_zero`` 5 A) to 0.2 % at 150 A."""
    th = np.arange(angles) * (math.pi / 3.0 / angles)
    i_d = np.asarray(i_d, dtype=float)[..., None]
    i_q = np.asarray(i_q, dtype=float)[..., None]
    d, q = dead_time_error(i_d, i_q, th, th, v_phase, i_zero)
    return d.mean(axis=-1), q.mean(axis=-1)


def data_inverter(meta: Any) -> bool | None:
    """Whether a dataset's commands acted through an inverter's dead time, from its metadata
    (``meta["generator"]``): ``True`` or ``False`` where the simulation recorded its inverter
    (``enabled``), ``False`` for the toolkit's PMSM excitation that recorded none (simulated
    before the truth plant had an inverter: the command acted as commanded), ``None`` where
    nothing says (measured data: a real drive's inverter is in them)."""
    gen = meta.get("generator") if isinstance(meta, dict) else None
    if not isinstance(gen, dict):
        return None
    inv = gen.get("inverter")
    if isinstance(inv, dict):
        return bool(inv.get("enabled", True))
    if str(gen.get("kind", "")).startswith(EXCITATION_KIND) and gen.get("truth"):
        return False
    return None


def describe(inverter: Inverter | None) -> str:
    """A report's words for the inverter a plant runs behind."""
    if inverter is None or not inverter.enabled:
        return "an ideal inverter (the command acts)"
    return (f"an inverter of {inverter.dead_time * 1e6:g} us dead time and "
            f"{inverter.v_device:g} V device drop")


def recorded_inverter(meta: Any, default: Inverter | None = None) -> Inverter | None:
    """The inverter a dataset's commands acted through, from its metadata: an
    :class:`Inverter` with the generator record's parameters where it recorded one enabled,
    ``None`` (the command acts) where the data acted as commanded (:func:`data_inverter`
    false), ``default`` where nothing says (measured data).

    This is the plant a model trained on the data was calibrated against: a closed-loop
    calibration or a check of the model's tube runs its truth plant behind it.

    Raises
    ------
    ConfigError
        On a recorded inverter with a key or value :class:`Inverter` does not take.
    """
    known = data_inverter(meta)
    if known is None:
        return default
    if not known:
        return None
    rec = meta["generator"]["inverter"]
    extra = sorted(set(rec) - set(INVERTER_KEYS))
    if extra:
        raise ConfigError(f"the data's inverter record: expected keys of {list(INVERTER_KEYS)}, "
                          f"got {extra}")
    return Inverter(**rec)
