"""Current references for a torque command from a model's flux map: MTPA, field weakening, MTPV.

For a torque ``T*`` at electrical speed ``omega_e`` the reference is the smallest current
``|i|`` with ``tau(i) = T*`` whose steady-state voltage stays within
``voltage_margin * u_max`` and whose magnitude within ``current_margin * i_max``:

- when the voltage limit is not active this is MTPA (maximum torque per ampere);
- when it is, the smallest current on the torque contour inside the voltage limit lies on the
  voltage ellipse: field weakening;
- when no current meets ``T*`` under both limits, the reference is the largest torque the
  limits allow (MTPV where the voltage limit binds inside the current circle, else the
  current limit), flagged as not reached.

The torque ``tau`` and the steady-state voltage come from a
:class:`~icndm_mpc.control.torque.ModelFluxMap`, so any prediction model gives references:
the learned one, the datasheet one, the truth as the yardstick. The search runs along current
angles: on each angle the torque is met to round-off by bisection in ``|i|`` (bracketed on a
polar grid), so the torque is exact on the model and the angle grid only sets how close to the
optimal angle the reference is.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from icndm_mpc._core.errors import ConfigError, DataFileError, ShapeError
from icndm_mpc._core.io import atomic_write_npz
from icndm_mpc._core.validate import as_array
from icndm_mpc.control.settings import ReferenceSettings
from icndm_mpc.control.torque import ModelFluxMap
from icndm_mpc.plants.pmsm import PMSMParams

__all__ = ["CurrentReference", "LOOKUP_OUTSIDE", "LUTPoint", "ReferenceGenerator", "ReferenceLUT",
           "reference_lut", "MODES"]

#: Operating modes of a reference (``ReferenceLUT.mode`` holds their indices).
MODES = ("mtpa", "field weakening", "mtpv", "current limit")
_BISECTIONS = 48
_CACHE = 256  # contours kept (they do not depend on the speed)


@dataclass(frozen=True)
class CurrentReference:
    """One current reference.

    Attributes
    ----------
    i_d, i_q
        Currents in A.
    torque
        The model's torque at the reference in N m (the command when ``reached``).
    requested
        The torque command in N m.
    mode
        One of :data:`MODES`.
    voltage
        The model's steady-state ``|v|`` at the reference in V.
    reached
        Whether ``torque`` meets ``requested`` within the limits.
    """

    i_d: float
    i_q: float
    torque: float
    requested: float
    mode: str
    voltage: float
    reached: bool


class ReferenceGenerator:
    """Current references of one motor's limits on one flux map (module docstring).

    Parameters
    ----------
    fmap
        The model's flux map (:func:`~icndm_mpc.control.torque.model_flux_map`).
    params
        The motor's limits: ``u_max`` and ``i_max`` (its flux map is not read).
    settings
        Margins and search resolution (default :class:`ReferenceSettings`).
    """

    def __init__(self, fmap: ModelFluxMap, params: PMSMParams,
                 settings: ReferenceSettings | None = None) -> None:
        self.fmap, self.params = fmap, params
        self.settings = settings if settings is not None else ReferenceSettings()
        s = self.settings
        self.u_lim = s.voltage_margin * params.u_max
        self.i_lim = s.current_margin * params.i_max
        self.theta = np.linspace(0.0, np.pi, s.angles)
        self.radii = np.linspace(0.0, self.i_lim, s.radii)
        self._polar = {}
        for sign in (1.0, -1.0):  # upper (motoring, i_q > 0 for most machines) and lower plane
            i_d = self.radii[:, None] * np.cos(self.theta)[None, :]
            i_q = sign * self.radii[:, None] * np.sin(self.theta)[None, :]
            psi_d, psi_q = fmap.flux(i_d, i_q)
            v0 = fmap.steady_state_voltage(i_d, i_q, 0.0)
            tau = 1.5 * fmap.pole_pairs * (psi_d * i_q - psi_q * i_d)
            self._polar[sign] = (i_d, i_q, tau, psi_d, psi_q, v0)
        self._contours: dict[float, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def _voltage(self, sign: float, omega_e: float) -> np.ndarray:
        _, _, _, psi_d, psi_q, (v0d, v0q) = self._polar[sign]
        return np.hypot(v0d - omega_e * psi_q, v0q + omega_e * psi_d)

    def _contour(self, torque: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(i_d, i_q, ok)`` per angle: the smallest current on the angle with the model's
        torque ``torque`` (``ok``: the angle reaches it within ``i_lim``)."""
        if torque in self._contours:
            return self._contours[torque]
        sign = 1.0 if torque >= 0 else -1.0
        tau = sign * self._polar[sign][2]
        target = abs(torque)
        hit = tau[1:] >= target
        ok = hit.any(axis=0)
        k = np.where(ok, np.argmax(hit, axis=0) + 1, 1)
        lo, hi = self.radii[k - 1], self.radii[k]
        c, s = np.cos(self.theta), sign * np.sin(self.theta)
        if target > 0:
            for _ in range(_BISECTIONS):
                mid = 0.5 * (lo + hi)
                above = sign * self.fmap.torque(mid * c, mid * s) >= target
                hi, lo = np.where(above, mid, hi), np.where(above, lo, mid)
        else:
            hi = np.zeros_like(hi)
        out = (hi * c, hi * s, ok)
        if len(self._contours) >= _CACHE:  # a table's torques are few; a stream is not
            self._contours.clear()
        self._contours[torque] = out
        return out

    def max_torque(self, omega_e: float, sign: float = 1.0) -> tuple[float, float, float]:
        """The largest ``sign * torque`` the limits allow at ``omega_e``: ``(torque, i_d, i_q)``
        (on the polar grid; ``torque`` carries its sign)."""
        sign = 1.0 if sign >= 0 else -1.0
        i_d, i_q, tau, *_ = self._polar[sign]
        score = np.where(self._voltage(sign, omega_e) <= self.u_lim, sign * tau, -np.inf)
        k = np.unravel_index(int(np.argmax(score)), score.shape)
        return float(tau[k]), float(i_d[k]), float(i_q[k])

    def reference(self, torque: float, omega_e: float) -> CurrentReference:
        """The current reference for ``torque`` (N m) at ``omega_e`` (rad/s electrical)."""
        torque, omega_e = float(torque), float(omega_e)
        if not (np.isfinite(torque) and np.isfinite(omega_e)):
            raise ShapeError(f"reference: expected finite torque and speed, got {torque}, "
                             f"{omega_e}")
        i_d, i_q, ok = self._contour(torque)
        v = np.hypot(*self.fmap.steady_state_voltage(i_d, i_q, omega_e))
        feasible = ok & (v <= self.u_lim)
        if feasible.any():
            mag = np.hypot(i_d, i_q)
            j = int(np.argmin(np.where(feasible, mag, np.inf)))
            mtpa = mag[j] <= np.min(np.where(ok, mag, np.inf)) * (1 + 1e-9) + 1e-12
            return CurrentReference(float(i_d[j]), float(i_q[j]),
                                    float(self.fmap.torque(i_d[j], i_q[j])), torque,
                                    "mtpa" if mtpa else "field weakening", float(v[j]), True)
        return self._limited(torque, omega_e)

    def _limited(self, torque: float, omega_e: float) -> CurrentReference:
        """No contour point within the limits: the grid point nearest in torque (the largest
        torque for a command beyond the envelope; the smallest current among equals)."""
        sign = 1.0 if torque >= 0 else -1.0
        i_d, i_q, tau, *_ = self._polar[sign]
        v = self._voltage(sign, omega_e)
        gap = np.where(v <= self.u_lim, np.abs(tau - torque), np.inf)
        if not np.isfinite(gap).any():  # not even zero torque: the least voltage there is
            gap = v
        best = gap <= gap.min() + 1e-9 * max(1.0, abs(torque))
        mag = np.where(best, self.radii[:, None] * np.ones_like(tau), np.inf)
        k = np.unravel_index(int(np.argmin(mag)), mag.shape)
        reached = bool(v[k] <= self.u_lim and abs(tau[k] - torque) <= 1e-3 * max(1.0, abs(torque)))
        at_limit = self.radii[k[0]] >= 0.99 * self.i_lim  # within 1 % of the current limit
        mode = "field weakening" if reached else ("current limit" if at_limit else "mtpv")
        return CurrentReference(float(i_d[k]), float(i_q[k]), float(tau[k]), torque, mode,
                                float(v[k]), reached)


#: What :meth:`ReferenceLUT.lookup` does with a point beyond the table's axes.
LOOKUP_OUTSIDE = ("flag", "raise")
_NEWTON = 4  # torque corrections per lookup: the error falls quadratically, 2 are usually enough
_FLUX_ARRAYS = ("i_d", "i_q", "psi_d", "psi_q", "v0_d", "v0_q", "covered")


@dataclass(frozen=True)
class LUTPoint:
    """What :meth:`ReferenceLUT.lookup` reached.

    Attributes
    ----------
    i_d, i_q
        The current references (A).
    torque_Nm
        The model's torque at them (from the table's flux map; interpolated where the table
        has none): below the command where the table's own reference is at the limits, or
        where the command lay beyond the torque axis.
    torque_read_Nm, speed_read_rpm
        The command, clipped to the axes (a corrected read is taken at the torque coordinate
        the correction solved for, not at this one); a non-finite command reads NaN.
    outside
        Per point: the command lay beyond the table's axes (read at the edge instead).
    corrected
        Per point: the interpolated currents were moved along the table's torque direction
        until the model's torque met the command (:meth:`ReferenceLUT.lookup`).
    """

    i_d: np.ndarray
    i_q: np.ndarray
    torque_Nm: np.ndarray
    torque_read_Nm: np.ndarray
    speed_read_rpm: np.ndarray
    outside: np.ndarray
    corrected: np.ndarray


@dataclass(frozen=True, eq=False)
class ReferenceLUT:
    """Current references tabulated over torque and speed.

    Attributes
    ----------
    torque_Nm, speed_rpm
        Axes (increasing).
    i_d, i_q, torque_model_Nm, voltage_V
        ``(len(torque_Nm), len(speed_rpm))``: references, the model's torque and steady-state
        ``|v|`` at them.
    mode
        Index into :data:`MODES` per entry.
    max_torque_Nm
        The torque-speed envelope: largest torque within the limits per speed.
    meta
        Where it came from (model, motor, margins).
    fmap
        The model's flux map the references were found on (``None`` in a table saved without
        one): the lookup's torque correction reads it.
    """

    torque_Nm: np.ndarray
    speed_rpm: np.ndarray
    i_d: np.ndarray
    i_q: np.ndarray
    torque_model_Nm: np.ndarray
    voltage_V: np.ndarray
    mode: np.ndarray
    max_torque_Nm: np.ndarray
    meta: dict
    fmap: ModelFluxMap | None = None

    _ARRAYS = ("torque_Nm", "speed_rpm", "i_d", "i_q", "torque_model_Nm", "voltage_V", "mode",
               "max_torque_Nm")

    def _read(self, tau: np.ndarray, n: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, dict[str, tuple[np.ndarray, np.ndarray]]]:
        """Bilinear reads at torque coordinates ``tau`` and speeds ``n`` (both on the axes):
        the cells ``(a, b)`` and, per array, its value and its slope along the torque axis."""
        T, N = self.torque_Nm, self.speed_rpm
        a = np.clip(np.searchsorted(T, tau, side="right") - 1, 0, len(T) - 2)
        b = np.clip(np.searchsorted(N, n, side="right") - 1, 0, len(N) - 2)
        width = T[a + 1] - T[a]
        wt, wn = (tau - T[a]) / width, (n - N[b]) / (N[b + 1] - N[b])
        out = {}
        for name in ("i_d", "i_q", "torque_model_Nm"):
            z = getattr(self, name)
            lo = z[a, b] + wn * (z[a, b + 1] - z[a, b])
            hi = z[a + 1, b] + wn * (z[a + 1, b + 1] - z[a + 1, b])
            out[name] = (lo + wt * (hi - lo), (hi - lo) / width)
        return a, b, out

    def _corrected(self, t: np.ndarray, n: np.ndarray, skip: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(i_d, i_q, corrected)``: where the read's cell has four reached corners, the
        torque coordinate ``tau`` at which the model's torque along the table's bilinear
        currents equals the command ``t`` (Newton on ``tau``; each step moves the currents
        along the table's own torque direction, so a reference on the MTPA or the field
        weakening path stays between its neighbours), else the plain read."""
        _, _, read = self._read(t, n)
        i_d, i_q = read["i_d"][0], read["i_q"][0]
        if self.fmap is None:
            return i_d, i_q, np.zeros(t.shape, bool)
        ok = np.isin(self.mode, [MODES.index("mtpa"), MODES.index("field weakening")])
        inner = ok[:-1, :-1] & ok[1:, :-1] & ok[:-1, 1:] & ok[1:, 1:]
        tol = 1e-9 * np.maximum(1.0, np.abs(t))
        err0 = t - self.fmap.torque(i_d, i_q)
        tau, live = t.copy(), ~skip & (np.abs(err0) > tol)
        for _ in range(_NEWTON):
            if not live.any():
                break
            a, b, read = self._read(tau, n)
            (jd, sd), (jq, sq) = read["i_d"], read["i_q"]
            err = t - self.fmap.torque(jd, jq)
            gd, gq = self.fmap.torque_gradient(jd, jq)
            slope = gd * sd + gq * sq
            live &= inner[a, b] & (slope > 0) & (np.abs(err) > tol)
            step = np.where(live, err / np.where(live, slope, 1.0), 0.0)
            tau = np.clip(tau + step, self.torque_Nm[0], self.torque_Nm[-1])
        a, b, read = self._read(tau, n)
        jd, jq = read["i_d"][0], read["i_q"][0]
        better = np.abs(t - self.fmap.torque(jd, jq)) < np.abs(err0)
        done = ~skip & inner[a, b] & better
        return np.where(done, jd, i_d), np.where(done, jq, i_q), done

    def lookup(self, torque: Any, speed_rpm: Any, *, outside: str = "flag",
               correct: bool = True) -> LUTPoint:
        """References for torque commands (N m) at speeds (rpm).

        Bilinear interpolation alone misses the command between the axes' points (the
        references bend along the torque axis, most near zero torque where MTPA turns from
        the i_q axis, and along the speed axis where field weakening begins); so, where the
        table holds its model's flux map and the point's cell has four reached corners, the
        torque coordinate is solved for the model's torque instead (``correct``,
        :meth:`_corrected`). Elsewhere, and with ``correct=False``, the read is bilinear.

        Parameters
        ----------
        torque, speed_rpm
            Broadcast against each other.
        outside
            A point beyond the table's axes: ``"flag"`` reads the table at its edge (the point
            it reached) and flags it in :attr:`LUTPoint.outside`; ``"raise"`` refuses it.
        correct
            Correct the bilinear read along the model's torque (above).

        Raises
        ------
        ConfigError
            With ``outside="raise"``, naming the first point outside and the axes' ranges; or
            on another ``outside``.
        """
        if outside not in LOOKUP_OUTSIDE:
            raise ConfigError(f"outside: expected one of {LOOKUP_OUTSIDE}, got {outside!r}")
        t0, n0 = np.broadcast_arrays(np.asarray(torque, float), np.asarray(speed_rpm, float))
        t = np.clip(t0, self.torque_Nm[0], self.torque_Nm[-1])
        n = np.clip(n0, self.speed_rpm[0], self.speed_rpm[-1])
        out = (t != t0) | (n != n0) | ~np.isfinite(t0) | ~np.isfinite(n0)
        if outside == "raise" and out.any():
            k = int(np.flatnonzero(out.ravel())[0])
            raise ConfigError(
                f"lookup: expected torque in [{self.torque_Nm[0]:g}, {self.torque_Nm[-1]:g}] "
                f"N m and speed in [{self.speed_rpm[0]:g}, {self.speed_rpm[-1]:g}] rpm (the "
                f"table's axes), got {t0.ravel()[k]:g} N m at {n0.ravel()[k]:g} rpm "
                f"({int(out.sum())} of {out.size} points outside)")
        bad = ~(np.isfinite(t) & np.isfinite(n)).ravel()
        tf, nf = np.where(bad, self.torque_Nm[0], t.ravel()), np.where(bad, 0.0, n.ravel())
        skip = out.ravel() | (not correct)
        i_d, i_q, done = self._corrected(tf, nf, skip)
        if self.fmap is not None:
            torque_at = self.fmap.torque(i_d, i_q)
        else:
            torque_at = self._read(tf, nf)[2]["torque_model_Nm"][0]
        # a non-finite command has no reference: NaN, not a point of the table
        i_d, i_q, torque_at = (np.where(bad, np.nan, a) for a in (i_d, i_q, torque_at))
        shape = t.shape
        return LUTPoint(i_d.reshape(shape), i_q.reshape(shape), torque_at.reshape(shape), t, n,
                        out, done.reshape(shape))

    def save(self, path: str | Path) -> None:
        """Write the table as one ``.npz`` (atomically; ``meta`` as JSON; the flux map as
        ``fmap_*`` arrays)."""
        fmap = {}
        if self.fmap is not None:
            fmap = {f"fmap_{k}": getattr(self.fmap, k) for k in _FLUX_ARRAYS}
            fmap["fmap_meta"] = np.array(json.dumps({"pole_pairs": int(self.fmap.pole_pairs),
                                                     "source": self.fmap.source}))
        atomic_write_npz(path, meta=np.array(json.dumps(self.meta)),
                         modes=np.array(json.dumps(MODES)),
                         **{k: getattr(self, k) for k in self._ARRAYS}, **fmap)

    @classmethod
    def load(cls, path: str | Path) -> ReferenceLUT:
        """Read a table written by :meth:`save` (one without a flux map reads bilinearly).

        Raises
        ------
        DataFileError
            When an array is missing.
        """
        with np.load(path) as z:
            missing = [k for k in (*cls._ARRAYS, "meta") if k not in z]
            if "fmap_meta" in z:
                missing += [f"fmap_{k}" for k in _FLUX_ARRAYS if f"fmap_{k}" not in z]
            if missing:
                raise DataFileError(f"{path}: expected a reference table with "
                                    f"{[*cls._ARRAYS, 'meta']} (and a flux map's "
                                    f"fmap_{{{', '.join(_FLUX_ARRAYS)}}}), missing {missing}")
            fmap = None
            if "fmap_meta" in z:
                fm = json.loads(str(z["fmap_meta"]))
                fmap = ModelFluxMap(*(z[f"fmap_{k}"] for k in _FLUX_ARRAYS),
                                    pole_pairs=fm["pole_pairs"], source=fm["source"])
            return cls(*(z[k] for k in cls._ARRAYS), meta=json.loads(str(z["meta"])),
                       fmap=fmap)


def reference_lut(gen: ReferenceGenerator, torque_Nm: Any, speed_rpm: Any,
                  meta: dict | None = None) -> ReferenceLUT:
    """Tabulate ``gen``'s references over the torque and speed axes (each increasing)."""
    t = as_array(torque_Nm, "torque_Nm", (None,))
    n = as_array(speed_rpm, "speed_rpm", (None,))
    for name, a in (("torque_Nm", t), ("speed_rpm", n)):
        if len(a) < 2 or np.any(np.diff(a) <= 0):
            raise ShapeError(f"{name}: expected at least 2 increasing values, got {a.tolist()}")
    shape = (len(t), len(n))
    out = {k: np.zeros(shape) for k in ("i_d", "i_q", "torque_model_Nm", "voltage_V")}
    mode = np.zeros(shape, dtype=np.int64)
    omegas = gen.params.rpm_to_omega_e(n)
    for a, tq in enumerate(t):
        for b, w in enumerate(omegas):
            r = gen.reference(tq, w)
            out["i_d"][a, b], out["i_q"][a, b] = r.i_d, r.i_q
            out["torque_model_Nm"][a, b], out["voltage_V"][a, b] = r.torque, r.voltage
            mode[a, b] = MODES.index(r.mode)
    envelope = np.array([gen.max_torque(w)[0] for w in omegas])
    info = {"voltage_margin": gen.settings.voltage_margin,
            "current_margin": gen.settings.current_margin, "u_max": gen.params.u_max,
            "i_max": gen.params.i_max, "source": gen.fmap.source, **(meta or {})}
    return ReferenceLUT(t, n, out["i_d"], out["i_q"], out["torque_model_Nm"], out["voltage_V"],
                        mode, envelope, info, gen.fmap)
