"""Motor files: one TOML file describes a drive (motor, saturation, sample time, delay).

``motors/default.toml`` is the shipped motor; a user's motor is a copy with its own numbers.
Tables:

- ``[motor]``: the :class:`~icndm_mpc.plants.pmsm.PMSMParams` fields by their names (``p``,
  ``l_d``, ``l_q``, ``r_s``, ``psi_p``, ``i_max``, ``u_dc``, ``n_max``, ``i_nom``, ``n_nom``),
  and optionally the nameplate's rated torque ``t_nom`` (N m, at ``i_nom``: the torque that
  reference tables, the torque scenario and its reports state their errors against);
- ``[saturation]`` (optional): ``l_d_inf``, ``i_sat_d``, ``l_q_inf``, ``i_sat_q``, ``l_cross``,
  ``i_cross``. Left out, the truth model has no saturation (constant inductances): a motor file
  never inherits another motor's saturation;
- ``[drive]``: ``ts`` (s) and ``delay_steps`` (samples of computation delay);
- ``[mechanics]`` (optional): ``j`` (kg m^2, the inertia on the shaft: the rotor alone is the
  smallest a drive can have, so the largest speed rate), ``t_peak`` (N m, the largest
  electromagnetic torque; default the bound ``3/2 p i_max (psi_p + |l_d - l_q| i_max / 2)``
  of the constant-inductance torque over the current circle) and ``t_load_max`` (N m, the
  largest load torque; default ``t_peak``, a load as strong as the motor). They bound how fast
  the speed can change: ``|d omega_e| <= p (t_peak + t_load_max) / j * ts`` per sample
  (:meth:`Motor.speed_rate`, the default rate bound of the controllers' speed screen);
- ``[inverter]`` (optional): ``enabled`` (true/false), ``dead_time`` (s), ``v_device`` (V),
  ``i_zero`` (A), ``rotation`` (true/false): the truth plant's dead time, device drop and PWM
  rotation (:class:`~icndm_mpc.plants.pmsm.inverter.Inverter`, whose module says where typical
  values come from). A missing key, or the whole table left out, takes the typical value;
  ``enabled = false`` turns the inverter's non-idealities off;
- ``[sensors]`` (optional): the current sensor's ``current_gain_tol`` (its gain within ``1 +-
  tol``, a fraction) and ``current_offset_tol`` (its offset within ``+- tol`` in A), the speed
  sensor's resolution, ``encoder_lines`` (an incremental encoder, counted on all four edges)
  or ``resolver_bits`` (a resolver's converter), one of them, and ``speed_filter`` (s, the
  window the speed is differenced over). The controllers' tube adds ``current_gain_tol i_max
  + current_offset_tol`` to the current limit's margin
  (:func:`~icndm_mpc.control.plausibility.for_drive`); :meth:`Sensors.speed_quantum` is the
  speed's step, which the speed screen's rate bound allows twice a sample (a healthy quantised
  speed is no glitch), and :meth:`Sensors.measure_speed` the speed such a sensor reports. Left
  out: exact sensors, and no declared speed resolution.

Unknown tables or keys are a :class:`~icndm_mpc._core.errors.ConfigError` naming them, and so is
every
value :class:`PMSMParams` rejects (non-positive inductances, nominal above the limits, ...).
"""

from __future__ import annotations

import math
import os
import tomllib
from dataclasses import dataclass
from typing import Any

import numpy as np

from icndm_mpc._core.errors import ConfigError
from icndm_mpc._core.resources import RESOURCES, resolve
from icndm_mpc._core.validate import positive
from icndm_mpc.plants.pmsm.inverter import INVERTER_KEYS, Inverter

__all__ = ["Mechanics", "Motor", "Sensors", "load_motor", "motor_meta", "DEFAULT_MOTOR",
           "MOTOR_KEYS", "NAMEPLATE_KEYS", "MECHANICS_KEYS", "SATURATION_KEYS", "INVERTER_KEYS",
           "SENSOR_KEYS", "RANGES"]

#: The shipped motor file (``motors/default.toml``; package data through ``icndm_mpc/resources``).
DEFAULT_MOTOR = RESOURCES / "motors" / "default.toml"
MOTOR_KEYS = ("p", "l_d", "l_q", "r_s", "psi_p", "i_max", "u_dc", "n_max", "i_nom", "n_nom")
#: Optional keys of ``[motor]`` that are the nameplate's, not the motor model's.
NAMEPLATE_KEYS = ("t_nom",)
SATURATION_KEYS = ("l_d_inf", "i_sat_d", "l_q_inf", "i_sat_q", "l_cross", "i_cross")
_DRIVE_KEYS = ("ts", "delay_steps")
MECHANICS_KEYS = ("j", "t_peak", "t_load_max")
SENSOR_KEYS = ("current_gain_tol", "current_offset_tol", "encoder_lines", "resolver_bits",
               "speed_filter")

#: The range a motor file's number may take, per ``[table] key`` (unit): wide enough for any
#: drive from a servo to a traction motor, narrow enough that nothing derived from them (the
#: voltage circle, the speed's rate bound, the numbers written into generated C) overflows.
RANGES: dict[str, tuple[float, float, str]] = {
    "p": (1, 100, ""), "l_d": (1e-9, 10.0, "H"), "l_q": (1e-9, 10.0, "H"),
    "r_s": (1e-6, 1e3, "Ohm"), "psi_p": (1e-6, 100.0, "V s"), "i_max": (1e-3, 1e5, "A"),
    "u_dc": (0.1, 1e5, "V"), "n_max": (1.0, 1e6, "rpm"), "i_nom": (1e-3, 1e5, "A"),
    "n_nom": (1.0, 1e6, "rpm"), "l_d_inf": (1e-9, 10.0, "H"), "i_sat_d": (1e-3, 1e6, "A"),
    "l_q_inf": (1e-9, 10.0, "H"), "i_sat_q": (1e-3, 1e6, "A"), "l_cross": (0.0, 10.0, "H"),
    "i_cross": (1e-3, 1e6, "A"), "ts": (1e-7, 1.0, "s"), "delay_steps": (0, 100, "samples"),
    "j": (1e-8, 1e5, "kg m^2"), "t_peak": (1e-6, 1e6, "N m"), "t_load_max": (0.0, 1e6, "N m"),
    "current_gain_tol": (0.0, 0.5, ""), "current_offset_tol": (0.0, 1e4, "A"),
    "encoder_lines": (1, 1e7, "lines"), "resolver_bits": (1, 32, "bits"),
    "speed_filter": (1e-7, 1.0, "s"),
}


def _check_ranges(table: str, values: dict[str, Any], where: str) -> None:
    """Every number of ``[table]`` in :data:`RANGES` (a ConfigError naming the file's key)."""
    from icndm_mpc._core.validate import in_range

    for key, value in values.items():
        if key in RANGES:
            low, high, unit = RANGES[key]
            in_range(value, f"{where}: [{table}] {key}", low, high, unit)


@dataclass(frozen=True)
class Mechanics:
    """The shaft of a drive (module docstring, ``[mechanics]``).

    Attributes
    ----------
    j
        Inertia in kg m^2.
    t_peak
        Largest electromagnetic torque in N m.
    t_load_max
        Largest load torque in N m.
    """

    j: float
    t_peak: float
    t_load_max: float

    def __post_init__(self) -> None:
        positive(self.j, "mechanics j")
        positive(self.t_peak, "mechanics t_peak")
        positive(self.t_load_max, "mechanics t_load_max", allow_zero=True)

    def to_dict(self) -> dict[str, float]:
        """The table's values."""
        return {"j": self.j, "t_peak": self.t_peak, "t_load_max": self.t_load_max}


@dataclass(frozen=True)
class Sensors:
    """The drive's sensors (module docstring, ``[sensors]``).

    Attributes
    ----------
    current_gain_tol
        The current sensor's gain lies within ``1 +- current_gain_tol``.
    current_offset_tol
        Its offset lies within ``+- current_offset_tol`` (A).
    encoder_lines, resolver_bits
        The speed sensor: an encoder's lines or a resolver's bits (one of them, or neither).
    speed_filter
        The window the speed is differenced over (s; ``None`` without a speed sensor).
    """

    current_gain_tol: float = 0.0
    current_offset_tol: float = 0.0
    encoder_lines: int | None = None
    resolver_bits: int | None = None
    speed_filter: float | None = None

    def __post_init__(self) -> None:
        if self.encoder_lines is not None and self.resolver_bits is not None:
            raise ConfigError("[sensors]: expected encoder_lines or resolver_bits, got both")
        for key in ("encoder_lines", "resolver_bits"):
            v = getattr(self, key)
            if v is not None and (isinstance(v, bool) or not isinstance(v, int)):
                raise ConfigError(f"[sensors] {key}: expected an integer, got {v!r}")
        speed_sensor = self.encoder_lines is not None or self.resolver_bits is not None
        if speed_sensor != (self.speed_filter is not None):
            raise ConfigError("[sensors]: expected speed_filter with encoder_lines or "
                              f"resolver_bits (both or neither), got speed_filter = "
                              f"{self.speed_filter!r}, encoder_lines = {self.encoder_lines!r}, "
                              f"resolver_bits = {self.resolver_bits!r}")

    def counts_per_rev(self) -> int | None:
        """Position counts per mechanical revolution (``None``: no speed sensor)."""
        if self.encoder_lines is not None:
            return 4 * self.encoder_lines
        if self.resolver_bits is not None:
            return 2 ** self.resolver_bits
        return None

    def speed_quantum(self, pole_pairs: int, ts: float | None = None) -> float | None:
        """The measured electrical speed's step, ``2 pi p / (counts window)`` (rad/s): one
        count more or less in the filter's window, ``speed_filter`` or, sampled every ``ts``,
        the :meth:`window` it takes (``None``: no speed sensor)."""
        counts = self.counts_per_rev()
        if counts is None or self.speed_filter is None:
            return None
        window = self.speed_filter if ts is None else self.window(ts) * ts
        return 2.0 * math.pi * pole_pairs / (counts * window)

    def window(self, ts: float) -> int:
        """Samples of ``ts`` the speed is differenced over: ``round(speed_filter / ts)``, at
        least one (1 without a speed sensor)."""
        if self.speed_filter is None:
            return 1
        return max(1, int(round(self.speed_filter / ts)))

    def measure_speed(self, omega_e: Any, ts: float, pole_pairs: int,
                      theta0: float = 0.0) -> np.ndarray:
        """The electrical speed this sensor reports for the true speed ``omega_e`` (rad/s, one
        per sample of ``ts``): the mechanical angle at each sample instant (from ``theta0``
        rad, the speed constant before the first sample), counted in :meth:`counts_per_rev`
        steps and differenced over the :meth:`window` of ``speed_filter``. Without a declared
        speed sensor, ``omega_e`` itself.

        Raises
        ------
        ConfigError
            If ``omega_e`` is not a finite 1-D array or ``ts`` not > 0.
        """
        w = np.asarray(omega_e, dtype=float)
        if w.ndim != 1 or w.size == 0 or not np.all(np.isfinite(w)):
            raise ConfigError(f"measure_speed: expected a finite 1-D speed profile, got shape "
                              f"{w.shape}")
        if not (isinstance(ts, int | float) and math.isfinite(ts) and ts > 0):
            raise ConfigError(f"measure_speed: expected ts > 0, got {ts!r}")
        counts = self.counts_per_rev()
        if counts is None or self.speed_filter is None:
            return w.copy()
        n = self.window(ts)
        # the angle at the instants k = -n .. T-1: turning at w[0] before the first sample,
        # then sample k's angle is that reached by the end of sample k - 1 (no look-ahead)
        before = float(theta0) - w[0] * ts / pole_pairs * np.arange(n, 0, -1)
        after = float(theta0) + np.concatenate([[0.0], np.cumsum(w[:-1])]) * ts / pole_pairs
        c = np.floor(np.concatenate([before, after]) * counts / (2 * math.pi))
        return (c[n:] - c[:-n]) * (2 * math.pi / counts) * pole_pairs / (n * ts)

    def current_margin(self, i_max: float) -> float:
        """The current error the tolerances allow at the limit, ``gain_tol i_max +
        offset_tol`` (A)."""
        return self.current_gain_tol * i_max + self.current_offset_tol

    def to_dict(self) -> dict[str, Any]:
        """The table's values (those given)."""
        return {k: getattr(self, k) for k in SENSOR_KEYS if getattr(self, k) is not None}


def _sensors(table: dict[str, Any]) -> Sensors:
    """``[sensors]`` with its defaults (exact current sensor, no speed sensor)."""
    for key, v in table.items():
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise ConfigError(f"[sensors] {key}: expected a number, got {v!r}")
    floats = {k: float(table[k]) for k in ("current_gain_tol", "current_offset_tol",
                                           "speed_filter") if k in table}
    ints = {k: table[k] for k in ("encoder_lines", "resolver_bits") if k in table}
    return Sensors(**floats, **ints)


def _mechanics(table: dict[str, Any] | None, params: Any) -> Mechanics | None:
    """``[mechanics]`` with its defaults (module docstring), ``None`` without the table."""
    if table is None:
        return None
    if "j" not in table:
        raise ConfigError("[mechanics]: missing key ['j'] (the inertia, kg m^2; leave the "
                          "table out for a motor without mechanics)")
    t_peak = table.get("t_peak", 1.5 * params.p * params.i_max
                       * (params.psi_p + abs(params.l_d - params.l_q) * params.i_max / 2))
    values = (table["j"], t_peak, table.get("t_load_max", t_peak))
    if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in values):
        raise ConfigError(f"[mechanics]: expected numbers, got {table}")
    return Mechanics(*(float(v) for v in values))  # (load_motor names the file)


@dataclass(frozen=True)
class Motor:
    """A drive as a motor file describes it.

    Attributes
    ----------
    params
        The motor (``PMSMParams``).
    ts
        Sample period of the current loop in s.
    delay_steps
        Computation delay in samples (the plant applies a command this many samples late).
    name
        The file's stem (``default`` for ``motors/default.toml``).
    saturated
        Whether the file gave saturation data.
    mechanics
        The shaft (:class:`Mechanics`), or ``None`` where the file has no ``[mechanics]``.
    inverter
        The truth plant's inverter (:class:`~icndm_mpc.plants.pmsm.inverter.Inverter`;
        ``None``: the typical one).
    t_nom
        The nameplate's rated torque in N m, or ``None`` where the file gives none.
    sensors
        The current and speed sensors (:class:`Sensors`; exact ones without ``[sensors]``).
    """

    params: Any
    ts: float
    delay_steps: int
    name: str = "motor"
    saturated: bool = True
    mechanics: Mechanics | None = None
    inverter: Any = None
    t_nom: float | None = None
    sensors: Sensors = Sensors()

    def __post_init__(self) -> None:
        if not isinstance(self.sensors, Sensors):
            raise ConfigError(f"motor sensors: expected Sensors, got "
                              f"{type(self.sensors).__name__}")
        if self.inverter is None:
            object.__setattr__(self, "inverter", Inverter())
        elif not isinstance(self.inverter, Inverter):
            raise ConfigError(f"motor inverter: expected an Inverter, got "
                              f"{type(self.inverter).__name__}")
        positive(self.ts, "motor ts")
        if self.t_nom is not None:
            positive(self.t_nom, "motor t_nom")
        # a current loop sampled slower than the currents settle is no current loop (and the
        # plant's Newton step in flux coordinates stops converging far beyond it)
        p = self.params
        inductances = [getattr(p, k) for k in ("l_d", "l_q", "l_d_inf", "l_q_inf")
                       if isinstance(getattr(p, k, None), float | int)]
        if inductances and isinstance(getattr(p, "r_s", None), float | int) and p.r_s > 0:
            tau = min(inductances) / p.r_s
            if self.ts >= tau:
                raise ConfigError(f"motor ts: expected a current-loop sample time below the "
                                  f"motor's electrical time constant min(L) / r_s = "
                                  f"{tau * 1e3:.3g} ms (typically 50-200 us), got "
                                  f"{self.ts:g} s")
        d = self.delay_steps
        if isinstance(d, bool) or not isinstance(d, int) or d < 0:
            raise ConfigError(f"motor delay_steps: expected an integer >= 0, got {d!r}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable summary (stored in datasets, cards and reports)."""
        out = {"name": self.name, "params": self.params.to_dict(), "ts": self.ts,
               "delay_steps": self.delay_steps, "saturated": self.saturated}
        if self.mechanics is not None:
            out["mechanics"] = self.mechanics.to_dict()
        out["inverter"] = self.inverter.to_dict()
        if self.t_nom is not None:
            out["t_nom"] = self.t_nom
        if self.sensors != Sensors():
            out["sensors"] = self.sensors.to_dict()
        return out

    def speed_rate(self) -> float | None:
        """The largest change of the electrical speed in one sample the mechanics allow,
        ``p (t_peak + t_load_max) / j * ts`` in rad/s (``None`` without ``[mechanics]``)."""
        m = self.mechanics
        if m is None:
            return None
        return float(self.params.p * (m.t_peak + m.t_load_max) / m.j * self.ts)


def _table(doc: dict[str, Any], name: str, keys: tuple[str, ...], where: str,
           required: bool) -> dict[str, Any]:
    table = doc.get(name)
    if table is None:
        if required:
            raise ConfigError(f"{where}: expected a [{name}] table with {list(keys)}, got none")
        return {}
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: [{name}]: expected a table, got {type(table).__name__}")
    unknown = sorted(set(table) - set(keys))
    if unknown:
        raise ConfigError(f"{where}: [{name}]: unknown keys {unknown}; expected {list(keys)}")
    return dict(table)


def load_motor(path: str | os.PathLike | None = None) -> Motor:
    """Read and validate a motor file (``None``: the shipped ``motors/default.toml``).

    Raises
    ------
    ConfigError
        On a missing file, a TOML syntax error, unknown tables or keys, missing keys or values
        the motor model rejects.
    """
    from icndm_mpc.plants.pmsm.params import PMSMParams, no_saturation

    path = resolve(DEFAULT_MOTOR if path is None else path)
    where = f"motor file {path}"
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{where}: expected a TOML file, got no such file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{where}: expected TOML, got a syntax error: {exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{where}: expected UTF-8 TOML, got the byte "
                          f"0x{exc.object[exc.start]:02x}, which is not UTF-8") from None
    except IsADirectoryError:
        raise ConfigError(f"{where}: expected a TOML file, got a folder") from None
    unknown = sorted(set(doc) - {"motor", "saturation", "drive", "mechanics", "inverter",
                                 "sensors"})
    if unknown:
        raise ConfigError(f"{where}: unknown tables {unknown}; expected [motor], [saturation], "
                          f"[drive], [mechanics], [inverter], [sensors]")
    motor = _table(doc, "motor", MOTOR_KEYS + NAMEPLATE_KEYS, where, required=True)
    t_nom = motor.pop("t_nom", None)
    missing = [k for k in MOTOR_KEYS if k not in motor]
    if missing:
        raise ConfigError(f"{where}: [motor]: missing keys {missing}")
    sat = _table(doc, "saturation", SATURATION_KEYS, where, required=False)
    saturated = bool(sat)
    if saturated:
        missing = [k for k in SATURATION_KEYS if k not in sat]
        if missing:
            raise ConfigError(f"{where}: [saturation]: missing keys {missing} (give all six, "
                              f"or leave the table out for a motor without saturation)")
    else:  # constant inductances: the log-cosh and cross terms vanish
        sat = no_saturation(motor["l_d"], motor["l_q"], motor["i_max"])
    drive = _table(doc, "drive", _DRIVE_KEYS, where, required=True)
    missing = [k for k in _DRIVE_KEYS if k not in drive]
    if missing:
        raise ConfigError(f"{where}: [drive]: missing keys {missing}")
    # an empty [mechanics] table is one without its required j, not a motor without mechanics
    mech = (_table(doc, "mechanics", MECHANICS_KEYS, where, required=False)
            if "mechanics" in doc else None)
    inverter = _table(doc, "inverter", INVERTER_KEYS, where, required=False)
    sensor_table = _table(doc, "sensors", SENSOR_KEYS, where, required=False)
    _check_ranges("drive", drive, where)
    if isinstance(drive["delay_steps"], float):
        raise ConfigError(f"{where}: [drive] delay_steps: expected an integer, got "
                          f"{drive['delay_steps']!r}")
    try:
        params = PMSMParams(**motor, **sat)  # its problems first, all of them together
        mechanics = _mechanics(mech, params)
        drive_inverter = Inverter(**inverter)
        sensors = _sensors(sensor_table)
    except (ConfigError, TypeError) as exc:
        raise ConfigError(f"{where}: {exc}") from None
    # then the ranges beyond which nothing derived stays finite (the file's key named)
    for name, table in (("motor", motor), ("saturation", sat if saturated else {}),
                        ("mechanics", mech or {}), ("sensors", sensor_table)):
        _check_ranges(name, table, where)
    try:
        return Motor(params, float(drive["ts"]), drive["delay_steps"], path.stem, saturated,
                     mechanics, drive_inverter, None if t_nom is None else float(t_nom),
                     sensors)
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from None


def motor_meta(motor: Motor) -> dict[str, Any]:
    """Dataset metadata that makes a dataset a PMSM of ``motor``: ``system`` (``"pmsm"``, so
    that the certificate's rated domain uses the motor's limits), ``params`` and ``motor``."""
    return {"system": "pmsm", "params": motor.params.to_dict(), "motor": motor.to_dict()}
