"""Reference profiles: segments of prescribed speed and torque (or current) commands.

Every campaign's piecewise reference (the tracking scenarios, the stress, fault, speed-glitch
and torque campaigns) is a sequence of :class:`Segment` turned into arrays by the one builder,
:func:`build_profile`. The speed is prescribed (a dynamometer holds it) and moves linearly from
a segment's start to its end speed; the torque commands (or current references) are held for
equal parts of the segment.

Profile files (``profiles/*.toml``, read by :func:`load_profile`) hold one ``[[segment]]``
table per segment:

- ``name`` (text) and ``duration`` (s);
- the speed, mechanical, start and end: ``speed_rpm = [n0, n1]`` in rpm or
  ``speed_pct = [s0, s1]`` in % of the motor's nominal speed ``n_nom``;
- the commands, held for equal parts of the segment (exactly one of): ``torque_Nm = [...]``,
  ``torque_pct = [...]`` in % of the motor's rated torque (the datasheet model's MTPA torque at
  ``i_nom``, :func:`~icndm_mpc.control.torque.rated_torque`), or ``currents_A = [[i_d, i_q],
  ...]``;
- ``how`` (optional): ``"generator"`` (default) or ``"no field weakening"``
  (:data:`HOWS`).

Unknown keys are refused; percentages are resolved with the motor the profile is loaded for,
so that one file scales to any motor.
"""

from __future__ import annotations

import math
import os
import tomllib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from icndm_mpc._core.errors import ConfigError
from icndm_mpc._core.resources import RESOURCES, resolve
from icndm_mpc.plants.pmsm import PMSMParams, flux_linkage, steady_state_voltage

__all__ = ["Segment", "HOWS", "MAIN_PROFILE", "SEGMENT_KEYS", "load_profile", "build_profile",
           "profile_references", "scaled", "total_duration", "speed_steps"]

#: How torque commands become currents. ``"generator"``: the reference generator's currents
#: (MTPA, field weakening within 90 % of the voltage circle, MTPV) at the segment's highest
#: speed, reachable on any motor; ``"no field weakening"``: its zero-speed (MTPA) currents, what
#: a table without the voltage limit would give, which need more voltage than the inverter has
#: at a high speed (a segment meant to be unreachable).
HOWS = ("generator", "no field weakening")
#: The main scenario's profile (``profiles/main.toml``, package data).
MAIN_PROFILE = RESOURCES / "profiles" / "main.toml"
#: The keys a ``[[segment]]`` table may have.
SEGMENT_KEYS = ("name", "duration", "speed_rpm", "speed_pct", "torque_Nm", "torque_pct",
                "currents_A", "how")


def _numbers(value: Any, field: str, length: int | None = None) -> tuple[float, ...]:
    """``value`` as a tuple of finite floats (``length`` of them when given)."""
    ok = isinstance(value, list | tuple) and all(
        isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
        for v in value)
    if not ok or (length is not None and len(value) != length) or not value:
        want = f"{length} finite numbers" if length else "a non-empty list of finite numbers"
        raise ConfigError(f"segment {field}: expected {want}, got {value!r}")
    return tuple(float(v) for v in value)


@dataclass(frozen=True)
class Segment:
    """One segment of a reference profile.

    Attributes
    ----------
    name
        What the segment shows (the report's segment table names it).
    duration
        Length in s.
    speed_rpm
        Mechanical speed at the start and the end in rpm (linear in between).
    torque
        Torque commands in N m, each held for an equal part of the segment; or ``None``.
    currents
        Current references ``(i_d, i_q)`` in A, each held for an equal part; or ``None``.
        Exactly one of ``torque`` and ``currents`` is given.
    how
        How torque commands become currents (:data:`HOWS`).

    Raises
    ------
    ConfigError
        Naming the field, what it expects and what it got.
    """

    name: str
    duration: float
    speed_rpm: tuple[float, float]
    torque: tuple[float, ...] | None = None
    currents: tuple[tuple[float, float], ...] | None = None
    how: str = "generator"

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name.strip():
            raise ConfigError(f"segment name: expected a non-empty text, got {self.name!r}")
        d = self.duration
        if isinstance(d, bool) or not isinstance(d, int | float) or not (
                math.isfinite(d) and d > 0):
            raise ConfigError(f"segment {self.name!r} duration: expected a finite number of "
                              f"seconds > 0, got {d!r}")
        object.__setattr__(self, "duration", float(d))
        object.__setattr__(self, "speed_rpm",
                           _numbers(self.speed_rpm, f"{self.name!r} speed_rpm", 2))
        if (self.torque is None) == (self.currents is None):
            raise ConfigError(f"segment {self.name!r}: expected exactly one of torque and "
                              f"currents, got {'both' if self.torque is not None else 'neither'}")
        if self.torque is not None:
            object.__setattr__(self, "torque", _numbers(self.torque, f"{self.name!r} torque"))
        else:
            cur = self.currents
            if not isinstance(cur, list | tuple) or not cur:
                raise ConfigError(f"segment {self.name!r} currents: expected a non-empty list "
                                  f"of (i_d, i_q) pairs in A, got {cur!r}")
            object.__setattr__(self, "currents", tuple(
                _numbers(c, f"{self.name!r} currents", 2) for c in cur))
        if self.how not in HOWS:
            raise ConfigError(f"segment {self.name!r} how: expected one of {list(HOWS)}, "
                              f"got {self.how!r}")
        if self.currents is not None and self.how != "generator":
            raise ConfigError(f"segment {self.name!r} how: expected 'generator' (the default) "
                              f"with given currents, got {self.how!r}")

    @property
    def commands(self) -> int:
        """How many commands the segment holds."""
        return len(self.torque if self.torque is not None else self.currents)


def _pick(table: dict[str, Any], keys: tuple[str, str], where: str) -> tuple[str, Any]:
    given = [k for k in keys if k in table]
    if len(given) != 1:
        raise ConfigError(f"{where}: expected exactly one of {list(keys)}, got {given}")
    return given[0], table[given[0]]


def load_profile(path: str | os.PathLike | None = None,
                 params: PMSMParams | None = None) -> tuple[Segment, ...]:
    """The segments of a profile file (module docstring; ``None``: :data:`MAIN_PROFILE`).

    ``params`` (default: the shipped motor's) resolves ``speed_pct`` and ``torque_pct``.

    Raises
    ------
    ConfigError
        On a missing file, TOML errors, unknown tables or keys, or an invalid segment.
    """
    path = resolve(MAIN_PROFILE if path is None else path)
    where = f"profile {path}"
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except (FileNotFoundError, IsADirectoryError):
        raise ConfigError(f"{where}: expected a TOML file, got none") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{where}: expected UTF-8 TOML, got: {exc}") from None
    unknown = sorted(set(doc) - {"segment"})
    tables = doc.get("segment")
    if unknown or not isinstance(tables, list) or not tables:
        raise ConfigError(f"{where}: expected [[segment]] tables only, got "
                          f"{unknown or 'no [[segment]]'}")
    if params is None:
        from icndm_mpc.plants.motor import load_motor

        params = load_motor().params
    rated = None
    out = []
    for i, table in enumerate(tables):
        at = f"{where}: segment {i + 1}"
        bad = sorted(set(table) - set(SEGMENT_KEYS))
        if bad:
            raise ConfigError(f"{at}: unknown keys {bad}; expected {list(SEGMENT_KEYS)}")
        if "name" not in table or "duration" not in table:
            raise ConfigError(f"{at}: expected 'name' and 'duration', got {sorted(table)}")
        skey, speed = _pick(table, ("speed_rpm", "speed_pct"), at)
        if skey == "speed_pct":
            speed = [v * params.n_nom / 100.0 for v in _numbers(speed, f"{i + 1} speed_pct", 2)]
        given = [k for k in ("torque_Nm", "torque_pct", "currents_A") if k in table]
        if len(given) != 1:
            raise ConfigError(f"{at}: expected exactly one of torque_Nm, torque_pct, "
                              f"currents_A, got {given}")
        torque = currents = None
        if given[0] == "currents_A":
            currents = table["currents_A"]
        elif given[0] == "torque_Nm":
            torque = table["torque_Nm"]
        else:
            if rated is None:
                from icndm_mpc.control.torque import rated_torque
                from icndm_mpc.plants.pmsm import nominal_flux_linkage

                rated = rated_torque(params, nominal_flux_linkage)
            torque = [t * rated / 100.0 for t in _numbers(table["torque_pct"],
                                                          f"{i + 1} torque_pct")]
        try:
            out.append(Segment(table["name"], table["duration"], speed, torque, currents,
                               table.get("how", "generator")))
        except ConfigError as exc:
            raise ConfigError(f"{where}: {exc}") from None
    return tuple(out)


def profile_references(params: PMSMParams) -> Any:
    """The default reference generator of :func:`build_profile`: the datasheet (constant-
    inductance) model of ``params`` with the default margins and a coarser search grid."""
    from icndm_mpc.control.references import ReferenceGenerator
    from icndm_mpc.control.settings import ReferenceSettings
    from icndm_mpc.control.torque import analytic_flux_map
    from icndm_mpc.plants.pmsm import nominal_flux_linkage

    fmap = analytic_flux_map(params, nominal_flux_linkage, points=41)
    return ReferenceGenerator(fmap, params, ReferenceSettings(angles=721, radii=201))


def total_duration(segments: Sequence[Segment] | str | os.PathLike) -> float:
    """The profile's length in s: of its segments, or of a profile file (its durations read
    alone, without a motor)."""
    if isinstance(segments, str | os.PathLike):
        path = resolve(segments)
        try:
            tables = tomllib.loads(path.read_text(encoding="utf-8")).get("segment", [])
            return float(sum(t["duration"] for t in tables))
        except (OSError, tomllib.TOMLDecodeError, KeyError, TypeError) as exc:
            raise ConfigError(f"profile {path}: expected [[segment]] tables with a duration, "
                              f"got: {exc}") from None
    return float(sum(s.duration for s in segments))


def scaled(segments: Sequence[Segment], duration: float) -> tuple[Segment, ...]:
    """The segments with their durations scaled to ``duration`` s in all (shares kept).

    A shorter profile changes the speed faster: the physical rate holds only at the
    profile's own length."""
    from dataclasses import replace

    if not (math.isfinite(duration) and duration > 0):
        raise ConfigError(f"duration: expected a finite number of seconds > 0, got {duration!r}")
    k = duration / total_duration(segments)
    return tuple(replace(s, duration=s.duration * k) for s in segments)


def speed_steps(omega_e: np.ndarray) -> float:
    """The largest change of the electrical speed between two samples, in rad/s."""
    w = np.asarray(omega_e, dtype=float)
    return float(np.abs(np.diff(w)).max()) if w.size > 1 else 0.0


def build_profile(
    segments: Sequence[Segment],
    ts: float,
    params: PMSMParams,
    generator: Any = None,
    flux: Callable[[np.ndarray, np.ndarray, PMSMParams], tuple[Any, Any]] = flux_linkage,
) -> tuple[np.ndarray, np.ndarray, list[dict]]:
    """Reference currents (T, 2) in A, electrical speed (T,) in rad/s and the segment table.

    Segment ``i`` covers the samples ``round(t_i / ts) .. round(t_{i+1} / ts)`` of its
    cumulative start and end times, so that the total is ``round(total / ts)`` samples. Torque
    commands become currents through ``generator`` (default :func:`profile_references`, the
    motor's datasheet model; built only when a segment has torques) as :data:`HOWS` says.

    Returns
    -------
    tuple
        ``refs``, ``omega_e`` and one dict per segment: ``name``, ``k0``, ``k1``, ``t0``,
        ``t1``, ``speed_rpm`` ``[start, end]``, ``torque_Nm`` (``None`` for given currents),
        ``references_A``, ``reference_modes`` (``"given"`` for given currents),
        ``max_steady_state_voltage_V`` (of the references at the segment's speeds on the plant
        whose flux map is ``flux``, default the saturating truth: ``|R i + omega J psi(i)|``)
        and ``reachable`` (that voltage within ``params.u_max``).

    Raises
    ------
    ConfigError
        On an empty profile, a bad ``ts``, or a segment with fewer samples than commands.
    """
    if not segments:
        raise ConfigError("segments: expected at least one segment, got none")
    if not all(isinstance(s, Segment) for s in segments):
        raise ConfigError(f"segments: expected Segment objects, got "
                          f"{sorted({type(s).__name__ for s in segments})}")
    if isinstance(ts, bool) or not isinstance(ts, int | float) or not (
            math.isfinite(ts) and ts > 0):
        raise ConfigError(f"ts: expected a sample time in s > 0, got {ts!r}")
    gen = generator
    if gen is None and any(s.torque is not None for s in segments):
        gen = profile_references(params)
    bounds = np.rint(np.concatenate([[0.0], np.cumsum([s.duration for s in segments])])
                     / ts).astype(int)
    refs, speed, table = [], [], []
    for seg, k0, k1 in zip(segments, bounds[:-1], bounds[1:], strict=True):
        n = int(k1 - k0)
        if n < seg.commands:
            raise ConfigError(f"segment {seg.name!r} duration: expected at least "
                              f"{seg.commands} samples (one per command), got {n} "
                              f"({seg.duration:g} s at ts {ts:g} s)")
        n0, n1 = seg.speed_rpm
        if seg.torque is not None:
            top = n0 if abs(n0) >= abs(n1) else n1
            w_ref = 0.0 if seg.how == "no field weakening" else params.rpm_to_omega_e(top)
            chosen = [gen.reference(t, w_ref) for t in seg.torque]
            currents = [(c.i_d, c.i_q) for c in chosen]
            modes = [c.mode for c in chosen]
        else:
            currents, modes = list(seg.currents), ["given"] * seg.commands
        w = params.rpm_to_omega_e(np.linspace(n0, n1, n))
        r = np.empty((n, 2))
        for idx, ref in zip(np.array_split(np.arange(n), len(currents)), currents,
                            strict=True):
            r[idx] = ref
        v_ss = np.hypot(*steady_state_voltage(r[:, 0], r[:, 1], w, params, flux=flux))
        table.append({
            "name": seg.name, "k0": int(k0), "k1": int(k1), "t0": k0 * ts, "t1": k1 * ts,
            "speed_rpm": [n0, n1],
            "torque_Nm": None if seg.torque is None else list(seg.torque),
            "references_A": [[float(a), float(b)] for a, b in currents],
            "reference_modes": modes,
            "max_steady_state_voltage_V": float(v_ss.max()),
            "reachable": bool(v_ss.max() <= params.u_max),
        })
        refs.append(r)
        speed.append(w)
    return np.concatenate(refs), np.concatenate(speed), table
