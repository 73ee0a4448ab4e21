"""Torque from a prediction model alone: its flux linkages read off its steady-state voltage map.

Any PMSM prediction model ``di/dt = f(i, [v_d, v_q, omega_e])`` (the learned ICNDM, the
datasheet :class:`~icndm_mpc.plants.pmsm.PMSMNominal`, the truth) holds the currents ``i``
constant with one voltage ``v_ss(i, omega_e)`` (``f = 0``, solved by Newton on ``v``). For a
machine in the rotor frame ``v_ss = R i + omega_e J psi(i)``, so

- the zero-speed map ``v_ss(i, 0)`` is the ``R i`` part (resistance, and whatever the model
  learned at standstill),
- the flux linkages are the slope in speed: ``psi_d = (v_q - v_q0) / omega_e``,
  ``psi_q = -(v_d - v_d0) / omega_e``, fitted by least squares over several speeds, each used
  only where the model's own ``|v_ss|`` is within the voltage limit (where a model trained on
  the drive's data has seen such operating points; outside it a neural model extrapolates),
- the torque is the power balance ``3/2 p (psi_d i_q - psi_q i_d)`` (the air-gap power over the
  mechanical speed).

:func:`model_flux_map` tabulates this over the current plane (a :class:`ModelFluxMap`, cubic
splines between the points); :func:`torque_accuracy` states it against the truth plant's
co-energy torque.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from icndm_mpc._core.errors import DataFileError, ShapeError, SolverError
from icndm_mpc._core.io import atomic_write_npz
from icndm_mpc._core.validate import as_array, check_int
from icndm_mpc.plants.pmsm import PMSMParams, electromagnetic_torque, flux_linkage
from icndm_mpc.plants.pmsm.flux import FluxMap

__all__ = ["ModelFluxMap", "model_flux_map", "analytic_flux_map", "steady_state_inputs",
           "rated_torque",
           "max_torque_on_circle", "torque_accuracy", "ACCURACY_BANDS"]

#: Current bands of :func:`torque_accuracy`: ``|i| <= band * i_max``.
ACCURACY_BANDS = (0.25, 0.5, 0.75, 1.0)


def _check_pmsm_model(model: Any) -> None:
    n, m, e = model.n_states, model.n_inputs, model.n_exogenous
    if (n, m, e) != (2, 3, 1):
        raise ShapeError(f"model: expected a PMSM model with x = [i_d, i_q], u = [v_d, v_q, "
                         f"omega_e] (2 states, 3 inputs, 1 exogenous), got {n}, {m}, {e}")


def steady_state_inputs(model: Any, currents: Any, omega_e: Any, iterations: int = 50,
                        tol: float = 1e-9, strict: bool = True
                        ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
    """The voltages ``v (N, 2)`` with ``model.f(i, [v, omega_e]) = 0`` (damped Newton on ``v``).

    Each Newton step is halved (up to 10 times) until it lowers ``|f|`` at that point: far
    outside its data a neural model's voltage map can bend enough for a full step to overshoot.

    Parameters
    ----------
    model
        A PMSM :class:`~icndm_mpc.export.PredictionModel`.
    currents
        ``(N, 2)`` currents ``(i_d, i_q)`` in A.
    omega_e
        ``(N,)`` (or a scalar) electrical speeds in rad/s.
    iterations, tol
        Newton iterations at most; converged when a step is below ``tol (1 + |v|)`` V.
    strict
        Raise on a point that has not converged; else return ``(v, converged (N,))``.

    Raises
    ------
    SolverError
        When ``strict`` and Newton has not converged at some point.
    """
    _check_pmsm_model(model)
    i = as_array(currents, "currents", (None, 2))
    w = np.broadcast_to(as_array(omega_e, "omega_e"), (len(i),)).astype(float)
    x, v, om = ca.MX.sym("x", 2), ca.MX.sym("v", 2), ca.MX.sym("w")
    f = model.f(x, ca.vertcat(v, om))
    step = _scalar(ca.Function("newton", [x, v, om], [ca.solve(ca.jacobian(f, v), f), f]))
    resid = _scalar(ca.Function("resid", [x, v, om], [f]))
    step, resid = step.map(len(i)), resid.map(len(i))
    volts = np.zeros((len(i), 2))
    done = np.zeros(len(i), bool)
    iterations = check_int(iterations, "iterations", 1)
    with np.errstate(invalid="ignore", over="ignore"):  # a point without a root may diverge
        volts, done = _newton(step, resid, i, w, volts, done, iterations, tol)
    if strict and not done.all():
        raise SolverError(f"steady_state_inputs: expected Newton to converge in {iterations} "
                          f"iterations, got {int((~done).sum())} of {len(i)} points "
                          f"unconverged")
    return volts if strict else (volts, done)


def _scalar(f: ca.Function) -> ca.Function:
    """``f`` expanded to scalar (SX) code where it can be: a neural model's MX graph costs
    several times as much per evaluation, and Newton evaluates it over thousands of points."""
    try:
        return f.expand()
    except RuntimeError:
        return f


def _newton(step: Any, resid: Any, i: np.ndarray, w: np.ndarray, volts: np.ndarray,
            done: np.ndarray, iterations: int, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """The damped Newton iterations of :func:`steady_state_inputs`."""
    norm0 = None
    for _ in range(iterations):
        dv, fv = (np.array(a).T for a in step(i.T, volts.T, w))
        dv[done] = 0.0  # keep converged points where they are
        norm, scale = np.hypot(*fv.T), np.ones(len(i))
        for _halving in range(10):
            trial = volts - scale[:, None] * dv
            worse = np.hypot(*np.array(resid(i.T, trial.T, w))) > norm
            worse &= ~done
            if not worse.any():
                break
            scale[worse] *= 0.5
        volts = trial
        if norm0 is None:
            norm0 = norm
        # converged: a small full Newton step at a residual near zero (where no root exists,
        # damped steps shrink too, and a flat map gives small steps far from a root)
        done |= (np.all(np.abs(dv) <= tol * (1.0 + np.abs(volts)), axis=1)
                 & (norm <= 1e-7 * norm0 + 1e-9))
        if done.all():
            break
    return volts, done


@dataclass(frozen=True, eq=False)
class ModelFluxMap:
    """A model's flux linkages and zero-speed voltage tabulated over the current plane.

    Attributes
    ----------
    i_d, i_q
        Grid axes in A (increasing).
    psi_d, psi_q
        Flux linkages in Wb, shape ``(len(i_d), len(i_q))``.
    v0_d, v0_q
        Zero-speed steady-state voltage (the ``R i`` part) in V.
    covered
        Where at least one fitted speed was within the voltage limit (elsewhere the flux is the
        slope at the lowest speed that solved, an extrapolation of the model, or, where the
        model holds the current at no voltage, the nearest solved point's).
    pole_pairs
        Pole pairs of the motor (the torque's ``p``).
    source
        What the map came from (the model's repr).
    """

    i_d: np.ndarray
    i_q: np.ndarray
    psi_d: np.ndarray
    psi_q: np.ndarray
    v0_d: np.ndarray
    v0_q: np.ndarray
    covered: np.ndarray
    pole_pairs: int
    source: str = ""
    _splines: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        from scipy.interpolate import RectBivariateSpline

        shape = (len(self.i_d), len(self.i_q))
        for name in ("psi_d", "psi_q", "v0_d", "v0_q", "covered"):
            if np.shape(getattr(self, name)) != shape:
                raise ShapeError(f"ModelFluxMap.{name}: expected shape {shape}, got "
                                 f"{np.shape(getattr(self, name))}")
        for name in ("psi_d", "psi_q", "v0_d", "v0_q"):
            self._splines[name] = RectBivariateSpline(self.i_d, self.i_q, getattr(self, name))

    def _ev(self, name: str, i_d: Any, i_q: Any, dx: int = 0, dy: int = 0) -> np.ndarray:
        a, b = np.broadcast_arrays(np.asarray(i_d, float), np.asarray(i_q, float))
        return self._splines[name].ev(a, b, dx=dx, dy=dy)

    def flux(self, i_d: Any, i_q: Any) -> tuple[np.ndarray, np.ndarray]:
        """``(psi_d, psi_q)`` in Wb at the currents (arrays broadcast together)."""
        return self._ev("psi_d", i_d, i_q), self._ev("psi_q", i_d, i_q)

    def torque(self, i_d: Any, i_q: Any) -> np.ndarray:
        """Electromagnetic torque ``3/2 p (psi_d i_q - psi_q i_d)`` in N m."""
        psi_d, psi_q = self.flux(i_d, i_q)
        return 1.5 * self.pole_pairs * (psi_d * np.asarray(i_q) - psi_q * np.asarray(i_d))

    def torque_gradient(self, i_d: Any, i_q: Any) -> tuple[np.ndarray, np.ndarray]:
        """``(dT/di_d, dT/di_q)`` in N m/A at the currents: the torque's derivative on the same
        splines as :meth:`torque`."""
        i_d, i_q = np.broadcast_arrays(np.asarray(i_d, float), np.asarray(i_q, float))
        psi_d, psi_q = self.flux(i_d, i_q)
        dd_d, dq_d = self._ev("psi_d", i_d, i_q, dx=1), self._ev("psi_q", i_d, i_q, dx=1)
        dd_q, dq_q = self._ev("psi_d", i_d, i_q, dy=1), self._ev("psi_q", i_d, i_q, dy=1)
        k = 1.5 * self.pole_pairs
        return (k * (dd_d * i_q - dq_d * i_d - psi_q), k * (dd_q * i_q + psi_d - dq_q * i_d))

    def steady_state_voltage(self, i_d: Any, i_q: Any, omega_e: Any
                             ) -> tuple[np.ndarray, np.ndarray]:
        """``v_ss = v0(i) + omega_e J psi(i)`` in V: the model's voltage holding ``i``."""
        psi_d, psi_q = self.flux(i_d, i_q)
        return (self._ev("v0_d", i_d, i_q) - omega_e * psi_q,
                self._ev("v0_q", i_d, i_q) + omega_e * psi_d)

    def save(self, path: str | Path) -> None:
        """Write the map as one ``.npz`` (atomically)."""
        arrays = {k: getattr(self, k) for k in ("i_d", "i_q", "psi_d", "psi_q", "v0_d", "v0_q",
                                                "covered")}
        meta = json.dumps({"pole_pairs": int(self.pole_pairs), "source": self.source})

        atomic_write_npz(path, meta=np.array(meta), **arrays)

    @classmethod
    def load(cls, path: str | Path) -> ModelFluxMap:
        """Read a map written by :meth:`save`.

        Raises
        ------
        DataFileError
            When the file lacks an array of the map.
        """
        with np.load(path) as z:
            names = ("i_d", "i_q", "psi_d", "psi_q", "v0_d", "v0_q", "covered", "meta")
            missing = [k for k in names if k not in z]
            if missing:
                raise DataFileError(f"{path}: expected a flux map with {list(names)}, "
                                    f"missing {missing}")
            meta = json.loads(str(z["meta"]))
            return cls(*(z[k] for k in names[:-1]), pole_pairs=meta["pole_pairs"],
                       source=meta["source"])


def model_flux_map(model: Any, params: PMSMParams, points: int = 61, speeds: int = 10,
                   extent: float = 1.05) -> ModelFluxMap:
    """Tabulate a model's flux linkages over ``[-extent i_max, extent i_max]^2``.

    Parameters
    ----------
    model
        A PMSM :class:`~icndm_mpc.export.PredictionModel` (``x = [i_d, i_q]``,
        ``u = [v_d, v_q, omega_e]``).
    params
        The motor's limits: ``p`` (torque), ``i_max`` (the grid), ``u_max`` (which speeds a point
        is fitted on) and ``n_max`` (the speeds: ``speeds`` equally spaced in
        ``(0, omega_e_max]``). The model's physics are not read from it.
    points
        Grid points per axis.
    speeds
        Number of speeds of the least-squares fit.
    extent
        Grid half-width in units of ``i_max`` (a margin for the splines at the current limit).
    """
    _check_pmsm_model(model)
    points, speeds = check_int(points, "points", 5), check_int(speeds, "speeds", 1)
    axis = np.linspace(-extent * params.i_max, extent * params.i_max, points)
    gd, gq = np.meshgrid(axis, axis, indexing="ij")
    cur = np.c_[gd.ravel(), gq.ravel()]
    terminal = _terminal(model, cur, params.u_dc)
    v0, ok0 = steady_state_inputs(model, cur, 0.0, strict=False)
    v0 = np.where(ok0[:, None], terminal(v0, 0.0), 0.0)  # no steady state: no number
    num_d, num_q, den = np.zeros(len(cur)), np.zeros(len(cur)), np.zeros(len(cur))
    first = np.full((len(cur), 2), np.nan)  # slope at the lowest speed that solved
    for w in np.linspace(params.omega_e_max / speeds, params.omega_e_max, speeds):
        v, ok = steady_state_inputs(model, cur, w, strict=False)
        ok &= ok0
        use = ok & (np.hypot(*v.T) <= params.u_max)  # the command within the limit
        v = np.where(ok[:, None], terminal(v, w), 0.0)  # unsolved points are not used below
        dv = np.where(ok[:, None], v - v0, 0.0)
        new = ok & np.isnan(first[:, 0])
        first[new] = np.c_[dv[new, 1] / w, -dv[new, 0] / w]
        num_d += use * w * dv[:, 1]
        num_q -= use * w * dv[:, 0]
        den += use * w * w
    covered = den > 0
    safe = np.where(covered, den, 1.0)
    psi = np.c_[np.where(covered, num_d / safe, first[:, 0]),
                np.where(covered, num_q / safe, first[:, 1])]
    shape = gd.shape
    fields = _fill_unsolved(np.c_[psi, v0], ~np.isnan(psi[:, 0]), shape, repr(model))
    return ModelFluxMap(axis, axis.copy(), *fields, covered.reshape(shape), int(params.p),
                        repr(model))


def _terminal(model: Any, cur: np.ndarray, u_dc: float) -> Any:
    """``f(v, w)``: a model's steady-state commands ``v`` (N, 2) at currents ``cur`` and speed
    ``w`` as the terminal voltage they give, where the model's data acted through an inverter
    (its card's ``data_inverter_record``): the PWM's rotation undone and the angle-mean dead
    time added (:func:`~icndm_mpc.plants.pmsm.inverter.terminal_voltage` without the sixth
    harmonic). The flux is the terminal voltage's; the commands also hold the inverter."""
    from icndm_mpc.plants.pmsm.inverter import (
        INVERTER_KEYS,
        Inverter,
        mean_dead_time_error,
        pwm_rotation,
    )

    rec = (getattr(model, "card", None) or {}).get("data_inverter_record")
    if not isinstance(rec, dict) or not rec.get("enabled", False):
        return lambda v, w: v
    inv = Inverter(**{k: rec[k] for k in INVERTER_KEYS})
    ts = float(rec["ts"])
    md, mq = mean_dead_time_error(cur[:, 0], cur[:, 1], inv.phase_voltage(u_dc, ts), inv.i_zero)

    def f(v: np.ndarray, w: float) -> np.ndarray:
        vd, vq = pwm_rotation(v[:, 0], v[:, 1], w, ts) if inv.rotation else (v[:, 0], v[:, 1])
        return np.c_[vd + md, vq + mq]
    return f


def _fill_unsolved(values: np.ndarray, solved: np.ndarray, shape: tuple[int, int],
                   what: str) -> list[np.ndarray]:
    """``values (N, k)`` as ``k`` grids, the points without a steady state (a model that holds
    no voltage for those currents, typically far outside its data) taken from the nearest
    solved grid point, so that the splines stay defined; they are not ``covered``."""
    from scipy.ndimage import distance_transform_edt

    if not solved.any():
        raise SolverError(f"model_flux_map: expected a steady-state voltage at some current "
                          f"of the grid, got none for {what}")
    idx = distance_transform_edt(~solved.reshape(shape), return_distances=False,
                                 return_indices=True)
    return [values[:, j].reshape(shape)[idx[0], idx[1]] for j in range(values.shape[1])]


def analytic_flux_map(params: PMSMParams, flux: FluxMap = flux_linkage, points: int = 61,
                      extent: float = 1.05) -> ModelFluxMap:
    """The map of a flux function of the plants (the truth :func:`flux_linkage`, or the
    datasheet ``nominal_flux_linkage``) on the grid of :func:`model_flux_map`, with
    ``v0 = R_s i``: what :func:`model_flux_map` gives on that plant's exported model, without
    the Newton solves."""
    points = check_int(points, "points", 5)
    axis = np.linspace(-extent * params.i_max, extent * params.i_max, points)
    gd, gq = np.meshgrid(axis, axis, indexing="ij")
    psi_d, psi_q = flux(gd, gq, params)
    return ModelFluxMap(axis, axis.copy(), np.asarray(psi_d, float), np.asarray(psi_q, float),
                        params.r_s * gd, params.r_s * gq, np.ones(gd.shape, bool),
                        int(params.p), getattr(flux, "__name__", "flux"))


def max_torque_on_circle(torque: Any, radius: float, points: int = 3601
                         ) -> tuple[float, float, float]:
    """The largest torque of ``torque(i_d, i_q)`` on the circle ``|i| = radius`` (upper half
    plane, ``points`` angles): ``(torque, i_d, i_q)``."""
    theta = np.linspace(0.0, np.pi, check_int(points, "points", 3))
    i_d, i_q = radius * np.cos(theta), radius * np.sin(theta)
    t = np.asarray(torque(i_d, i_q))
    k = int(np.argmax(t))
    return float(t[k]), float(i_d[k]), float(i_q[k])


def rated_torque(params: PMSMParams, flux: FluxMap = flux_linkage) -> float:
    """Rated torque in N m: the largest torque of the flux map ``flux`` (default: the truth) at
    the nominal current ``i_nom`` (its MTPA point)."""
    return max_torque_on_circle(lambda a, b: electromagnetic_torque(a, b, params, flux),
                                params.i_nom)[0]


def torque_accuracy(fmap: ModelFluxMap, params: PMSMParams, flux: FluxMap = flux_linkage,
                    points: int = 41, bands: tuple[float, ...] = ACCURACY_BANDS,
                    rated: float | None = None) -> list[dict[str, float]]:
    """The map's torque against the torque of ``flux`` (default: the truth's co-energy torque).

    The points are a ``points x points`` grid over the current disc ``|i| <= band i_max`` (both
    half planes, motoring and braking); one row per band with the largest and RMS error in N m
    and the largest in % of ``rated`` (default :func:`rated_torque` of ``flux``; a motor's
    nameplate torque where it has one).
    """
    axis = np.linspace(-params.i_max, params.i_max, check_int(points, "points", 3))
    gd, gq = (g.ravel() for g in np.meshgrid(axis, axis, indexing="ij"))
    err = fmap.torque(gd, gq) - electromagnetic_torque(gd, gq, params, flux)
    radius = np.hypot(gd, gq)
    rated = rated_torque(params, flux) if rated is None else float(rated)
    rows = []
    for band in bands:
        mask = radius <= band * params.i_max * (1.0 + 1e-12)
        e = err[mask]
        rows.append({"band_i_max": float(band), "points": int(mask.sum()),
                     "max_abs_error_Nm": float(np.abs(e).max()),
                     "rms_error_Nm": float(np.sqrt(np.mean(e**2))),
                     "max_abs_error_pct_rated": float(100.0 * np.abs(e).max() / rated)})
    return rows
