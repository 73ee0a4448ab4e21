"""Closed-loop metrics: tracking errors, reference steps, limit violations, steady state, timing.

The rollout error of a model on a dataset is training's
(:func:`~icndm_mpc.training.evaluation.normalized_mse`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from icndm_mpc._core.errors import ConfigError, ShapeError
from icndm_mpc._core.validate import as_array, positive

__all__ = [
    "StepMetrics",
    "tracking_rmse",
    "detect_steps",
    "step_metrics",
    "limit_violations",
    "current_violations",
    "timing_stats",
    "summarize",
    "monitor_summary",
    "reference_holds",
    "steady_state",
    "excess_over",
    "hold_windows",
    "torque_errors",
    "sixth_harmonic",
    "solver_label",
]


# --- closed-loop tracking ----------------------------------------------------------------------


@dataclass(frozen=True)
class StepMetrics:
    """Response of one axis to one reference step.

    Attributes
    ----------
    index
        Sample at which the new reference value first applies.
    time_s
        ``index * ts``.
    size
        Step size (new minus old reference; for a step at sample 0, minus the initial output).
    overshoot_pct
        ``max(0, max_k sign(size) (y_k - r_k)) / |size| * 100`` over the step's segment.
    settling_time_s
        Time from the step until ``|y - r|`` stays within ``band |size|`` for the rest of the
        segment (to the next step or the end); ``nan`` if it never does.
    segment_end
        First sample after the segment.
    """

    index: int
    time_s: float
    size: float
    overshoot_pct: float
    settling_time_s: float
    segment_end: int


def _tracking_arrays(
    data: Any, output: np.ndarray | None, ts: float | None, use: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(reference (T, n), output (T, n), times (T,) or None) from a result or two arrays."""
    if hasattr(data, "i_ref") and hasattr(data, "i_true"):
        if output is not None:
            raise ConfigError("tracking metrics: pass a ClosedLoopResult or two arrays, not both")
        if use not in ("true", "meas"):
            raise ConfigError(f"tracking metrics use: expected 'true' or 'meas', got {use!r}")
        ref = as_array(data.i_ref, "result.i_ref", (None, None))
        y = data.i_true if use == "true" else data.i_meas
        y = as_array(y, f"result.i_{use}", (ref.shape[0] + 1, ref.shape[1]))[:-1]
        return ref, y, as_array(data.t, "result.t", (ref.shape[0] + 1,))[:-1]
    ref = as_array(data, "reference")
    if ref.ndim == 1:
        ref = ref[:, None]
    if output is None:
        raise ConfigError("tracking metrics: expected an output array next to the reference")
    y = as_array(output, "output")
    if y.ndim == 1:
        y = y[:, None]
    if y.shape != ref.shape:
        raise ShapeError(f"output: expected shape {ref.shape} (as the reference), got {y.shape}")
    t = None if ts is None else np.arange(ref.shape[0]) * positive(ts, "ts")
    return ref, y, t


def _window_mask(t: np.ndarray | None, n: int, window: tuple[float, float] | None) -> np.ndarray:
    if window is None:
        return np.ones(n, dtype=bool)
    if t is None:
        raise ConfigError("tracking metrics: a time window needs ts (or a ClosedLoopResult)")
    w = as_array(window, "window", (2,))
    if not w[1] > w[0]:
        raise ConfigError(f"window: expected (start, stop) with stop > start, got {tuple(w)}")
    mask = (t >= w[0]) & (t < w[1])
    if not mask.any():
        raise ConfigError(f"window {tuple(w)} s: expected at least one sample, got none")
    return mask


def tracking_rmse(
    data: Any,
    output: np.ndarray | None = None,
    *,
    window: tuple[float, float] | None = None,
    ts: float | None = None,
    use: str = "true",
) -> np.ndarray:
    """Root-mean-square tracking error per axis.

    Parameters
    ----------
    data
        A :class:`~icndm_mpc.closedloop.sim.ClosedLoopResult` (reference ``i_ref[k]`` against the
        current
        at the same instant, ``i_true[k]``; ``use="meas"`` for the measured one), or a reference
        array (T,) or (T, n) with ``output`` of the same shape.
    output
        The output array when ``data`` is a reference array.
    window
        ``(start, stop)`` in s: only samples with ``start <= t < stop`` count.
    ts
        Sample time of plain arrays (needed only with ``window``).
    use
        ``"true"`` or ``"meas"`` (results only).

    Returns
    -------
    numpy.ndarray
        RMSE per axis (n,), in the units of the signals.
    """
    ref, y, t = _tracking_arrays(data, output, ts, use)
    if ref.shape[0] == 0:
        raise ShapeError(f"reference: expected at least one sample, got shape {ref.shape}")
    mask = _window_mask(t, ref.shape[0], window)
    err = (y - ref)[mask]
    return np.sqrt(np.mean(err**2, axis=0))


def detect_steps(
    reference: np.ndarray, threshold: float | None = None, initial: float | None = None
) -> np.ndarray:
    """Samples where a 1-D reference jumps.

    Parameters
    ----------
    reference
        Reference (T,).
    threshold
        A jump is ``|r[k] - r[k-1]| > threshold``; default 5 % of the reference's range (plus
        ``|initial - r[0]|`` ranges), so that ramps and noise do not count as steps.
    initial
        Value before sample 0 (e.g. the initial output); a jump from it makes sample 0 a step.

    Returns
    -------
    numpy.ndarray
        Sorted step indices (int).
    """
    r = as_array(reference, "reference", (None,))
    if r.size == 0:
        return np.zeros(0, dtype=np.int64)
    prev = np.concatenate([[r[0] if initial is None else float(initial)], r[:-1]])
    jumps = np.abs(r - prev)
    if threshold is None:
        span = max(float(np.ptp(r)), abs(float(prev[0]) - float(r[0])))
        threshold = 0.05 * span
    threshold = positive(threshold, "threshold", allow_zero=True)
    if threshold == 0.0:
        threshold = np.finfo(float).eps * max(1.0, float(np.max(np.abs(r))))
    return np.nonzero(jumps > threshold)[0].astype(np.int64)


def step_metrics(
    reference: np.ndarray,
    output: np.ndarray,
    ts: float,
    *,
    band: float = 0.02,
    threshold: float | None = None,
    initial: float | None = None,
) -> list[StepMetrics]:
    """Overshoot and settling time of a 1-D output on each detected reference step.

    Parameters
    ----------
    reference, output
        Signals (T,) sampled at the same instants.
    ts
        Sample time in s.
    band
        Settling band as a fraction of the step size (0.02: 2 %).
    threshold, initial
        See :func:`detect_steps`; ``initial`` defaults to ``output[0]``, so that a reference
        that starts away from the initial output is a step at sample 0.

    Returns
    -------
    list of StepMetrics
        One entry per step, in time order.
    """
    r = as_array(reference, "reference", (None,))
    y = as_array(output, "output", r.shape)
    ts = positive(ts, "ts")
    band = positive(band, "band")
    if r.size == 0:
        return []
    initial = float(y[0]) if initial is None else float(initial)
    idx = detect_steps(r, threshold, initial)
    ends = np.append(idx[1:], r.size) if idx.size else idx
    out = []
    for k0, k1 in zip(idx.tolist(), ends.tolist(), strict=True):
        before = initial if k0 == 0 else float(r[k0 - 1])
        size = float(r[k0]) - before
        err = y[k0:k1] - r[k0:k1]
        peak = float(np.max(np.sign(size) * err))
        overshoot = max(0.0, peak) / abs(size) * 100.0
        outside = np.nonzero(np.abs(err) > band * abs(size))[0]
        settled = 0 if outside.size == 0 else int(outside[-1]) + 1
        settling = settled * ts if settled < k1 - k0 else math.nan
        out.append(StepMetrics(int(k0), k0 * ts, size, overshoot, settling, int(k1)))
    return out


def limit_violations(v: np.ndarray, limit: float, tol: float = 1e-6) -> int:
    """Number of rows of ``v`` (T, 2) whose Euclidean norm exceeds ``limit + tol``.

    Used for the voltage circle ``|v| <= u_max`` (V) and, through :func:`current_violations`,
    the current limit ``|i| <= i_max`` (A).
    """
    v = as_array(v, "v", (None, None))
    limit = positive(limit, "limit")
    tol = positive(tol, "tol", allow_zero=True)
    return int(np.count_nonzero(np.linalg.norm(v, axis=1) > limit + tol))


def current_violations(i: np.ndarray, i_max: float, tol: float = 1e-6) -> int:
    """Number of samples of the currents ``i`` (T, 2) with ``|i| > i_max + tol``."""
    return limit_violations(i, i_max, tol)


def timing_stats(times: np.ndarray) -> dict[str, float]:
    """Median, 90th and 99th percentile, maximum and mean of compute times (s).

    Raises
    ------
    ShapeError
        If ``times`` is empty.
    """
    t = as_array(times, "times").reshape(-1)
    if t.size == 0:
        raise ShapeError("times: expected at least one compute time, got none")
    p50, p90, p99 = np.percentile(t, [50.0, 90.0, 99.0])
    return {
        "median": float(p50),
        "p90": float(p90),
        "p99": float(p99),
        "max": float(np.max(t)),
        "mean": float(np.mean(t)),
    }


def _none_if_nan(x: float) -> float | None:
    return None if not math.isfinite(x) else float(x)


def _step_summary(result: Any, n: int, ts: float, band: float) -> dict[str, Any]:
    """Overshoot, settling time and step counts per axis of the first ``n`` steps."""
    out: dict[str, Any] = {}
    for axis, name in enumerate(("id", "iq")):
        steps = step_metrics(result.i_ref[:, axis], result.i_true[:n, axis], ts, band=band,
                             initial=float(result.i_true[0, axis])) if n else []
        settled = [s.settling_time_s for s in steps if math.isfinite(s.settling_time_s)]
        out[f"overshoot_{name}_pct"] = max((s.overshoot_pct for s in steps), default=None)
        out[f"settling_time_{name}_s"] = max(settled, default=None)
        out[f"steps_{name}"] = len(steps)
        out[f"unsettled_{name}"] = len(steps) - len(settled)
    return out


def summarize(
    result: Any,
    u_max: float | None = None,
    i_max: float | None = None,
    *,
    band: float = 0.02,
    window: tuple[float, float] | None = None,
    tol: float = 1e-6,
) -> dict[str, Any]:
    """The per-controller numbers of a closed-loop report (``metrics.json``).

    Parameters
    ----------
    result
        A :class:`~icndm_mpc.closedloop.sim.ClosedLoopResult`.
    u_max, i_max
        Voltage (V) and current (A) limits; default: the result's own.
    band
        Settling band (fraction of the step size).
    window
        Time window (s) of the RMSE (default: the whole run).
    tol
        Tolerance of the limit checks (V, A).

    Returns
    -------
    dict
        ``rmse_id``, ``rmse_iq`` (A, true currents against references), ``rmse_i`` (A, the RMS
        of the current-error magnitude ``sqrt(mean(|i - i_ref|^2))``), ``overshoot_id_pct``,
        ``overshoot_iq_pct`` (largest over the detected steps), ``settling_time_id_s``,
        ``settling_time_iq_s`` (longest over the steps that settle, 2 % band), ``steps_id``,
        ``steps_iq``, ``unsettled_id``, ``unsettled_iq`` (counts), ``voltage_violations``
        (commanded voltages outside the circle: ``u_max`` when given, else the circle the plant
        had at each sample, ``result.u_limit``), ``clipped_samples`` (samples in which the
        plant's inverter clipped the voltage that acted), ``current_violations`` (true currents
        above
        ``i_max``), ``max_voltage_v``, ``max_current_a``, ``step_time_median_s``,
        ``step_time_p90_s``, ``step_time_p99_s``, ``step_time_max_s``, ``fallbacks``,
        ``failed_steps``, ``iterations_mean``, ``n_steps``, ``duration_s``, ``error``,
        ``model_monitor`` (:func:`monitor_summary`), ``monitor_flags`` (its flagged samples)
        and ``speed_screen_flags`` (samples whose measured speed the screen held; ``None``
        without a monitor or screen).
        Undefined values (no steps, none settled) are ``None``, so the dict is valid JSON.
    """
    missing = [a for a in ("u_max", "i_max", "n_steps", "settings", "i_ref", "i_true", "v_cmd",
                           "status", "compute_time_s") if not hasattr(result, a)]
    if missing:
        raise ConfigError(
            f"summarize: expected a ClosedLoopResult, got {type(result).__name__} "
            f"(missing {missing})"
        )
    # the circle the plant had at each sample (its measured DC link), unless u_max is given
    u_limit = getattr(result, "u_limit", None)
    per_sample = u_max is None and u_limit is not None
    u_max = float(result.u_max if u_max is None else u_max)
    i_max = float(result.i_max if i_max is None else i_max)
    n = int(result.n_steps)
    ts = float(result.settings.ts)
    out: dict[str, Any] = {}
    if n:
        rmse = tracking_rmse(result, window=window)
        out["rmse_id"], out["rmse_iq"] = float(rmse[0]), float(rmse[1])
        # RMS of the error vector's magnitude, sqrt(mean |i - i*|^2): one number per run.
        out["rmse_i"] = float(math.hypot(rmse[0], rmse[1]))
    else:
        out["rmse_id"] = out["rmse_iq"] = out["rmse_i"] = None
    out.update(_step_summary(result, n, ts, band))
    if per_sample and n:
        out["voltage_violations"] = int(np.count_nonzero(
            np.linalg.norm(result.v_cmd, axis=1) > np.asarray(u_limit)[:n] + tol))
    else:
        out["voltage_violations"] = limit_violations(result.v_cmd, u_max, tol) if n else 0
    clipped = getattr(result, "clipped", None)
    out["clipped_samples"] = int(np.count_nonzero(clipped)) if clipped is not None else None
    out["current_violations"] = current_violations(result.i_true, i_max, tol)
    out["max_voltage_v"] = float(np.max(np.linalg.norm(result.v_cmd, axis=1))) if n else None
    out["max_current_a"] = float(np.max(np.linalg.norm(result.i_true, axis=1)))
    if n:
        stats = timing_stats(result.compute_time_s)
        for key in ("median", "p90", "p99", "max"):
            out[f"step_time_{key}_s"] = stats[key]
    else:
        for key in ("median", "p90", "p99", "max"):
            out[f"step_time_{key}_s"] = None
    status = np.asarray(result.status)
    out["fallbacks"] = int(np.count_nonzero(status == "fallback"))
    out["failed_steps"] = int(np.count_nonzero(status == "failed"))
    out["iterations_mean"] = float(np.mean(result.iterations)) if n else None
    out["n_steps"] = n
    out["duration_s"] = n * ts
    out["error"] = result.error
    out["model_monitor"] = monitor_summary(result)
    out["monitor_flags"] = (None if out["model_monitor"] is None
                            else out["model_monitor"]["samples_flagged"])
    speed = getattr(result, "speed_flagged", None)
    out["speed_screen_flags"] = None if speed is None else int(np.count_nonzero(speed))
    return {k: (_none_if_nan(v) if isinstance(v, float) else v) for k, v in out.items()}


def monitor_summary(result: Any) -> dict[str, Any] | None:
    """The runtime model monitor's verdict of a run (``None`` when the controller reports no
    monitor): ``verdict`` ("model outside its calibrated envelope" when any sample was
    flagged, else "inside its calibrated envelope"), ``first_flag_s`` (time of the first
    flagged sample, ``None`` if none), ``samples_flagged``, ``samples_outside_data`` (state or
    speed outside the card's data-covered box), ``first_outside_data_s`` and its reaction:
    ``samples_derated`` (the current limit lowered), ``derate_max_A`` (the largest derating,
    ``None`` without one) and ``samples_safe_stop`` (the safe stop held)."""
    from icndm_mpc.control.monitor import OUTSIDE

    flags = getattr(result, "model_outside", None)
    if flags is None:
        return None
    off = getattr(result, "outside_data", None)
    off = np.zeros_like(flags) if off is None else np.asarray(off)
    ts = float(result.settings.ts)
    first = np.flatnonzero(flags)
    first_off = np.flatnonzero(off)
    return {"verdict": OUTSIDE if first.size else "inside its calibrated envelope",
            "first_flag_s": float(first[0] * ts) if first.size else None,
            "samples_flagged": int(first.size),
            "samples_outside_data": int(first_off.size),
            "first_outside_data_s": float(first_off[0] * ts) if first_off.size else None,
            **_reaction_summary(result)}


def _reaction_summary(result: Any) -> dict[str, Any]:
    """The monitor's reaction of a run (:func:`monitor_summary`'s last three entries)."""
    derate = getattr(result, "monitor_derate", None)
    stop = getattr(result, "safe_stop", None)
    derated = np.zeros(0) if derate is None else np.asarray(derate)[np.asarray(derate) > 0]
    return {"samples_derated": int(derated.size),
            "derate_max_A": float(derated.max()) if derated.size else None,
            "samples_safe_stop": 0 if stop is None else int(np.count_nonzero(stop))}


# --- steady state and comparison with a reference controller (issue #13) --------------------


def reference_holds(reference: np.ndarray) -> list[tuple[int, int]]:
    """``(start, stop)`` sample ranges over which a reference (T, n) is constant.

    A hold ends where any axis changes (exact comparison: the references of the scenarios are
    piecewise constant; a ramp gives holds of one sample).
    """
    r = as_array(reference, "reference", (None, None))
    if r.shape[0] == 0:
        return []
    change = np.nonzero(np.any(r[1:] != r[:-1], axis=1))[0] + 1
    bounds = [0, *change.tolist(), r.shape[0]]
    return list(zip(bounds[:-1], bounds[1:], strict=True))


def steady_state(
    result: Any,
    *,
    window: tuple[float, float] | None = None,
    tail: float = 0.5,
    min_samples: int = 5,
) -> dict[str, Any]:
    """Error after settling: peak-to-peak and mean of ``i_true - i_ref`` at the end of each hold.

    For every hold of constant reference inside ``window`` (:func:`reference_holds`), the last
    ``tail`` share of its samples (at least ``min_samples`` of them, else the hold is skipped)
    is its steady state. A limit cycle shows as a large peak-to-peak, an offset as a large
    mean error; the RMSE mixes both with the step transients.

    Parameters
    ----------
    result
        A :class:`~icndm_mpc.closedloop.sim.ClosedLoopResult` (true currents against references).
    window
        ``(start, stop)`` in s: only samples with ``start <= t < stop`` (default: the run).
    tail
        Share of each hold counted as settled, in (0, 1].
    min_samples
        Least samples of a hold's steady state.

    Returns
    -------
    dict
        ``ss_p2p_a``: the largest peak-to-peak over the holds and both axes (A);
        ``ss_offset_a``: the largest ``|mean(i_true - i_ref)|`` (vector norm, A) over the holds;
        ``ss_holds``: holds counted. Both values are ``None`` when no hold counts.
    """
    tail = positive(tail, "tail")
    if tail > 1.0:
        raise ConfigError(f"tail: expected a share in (0, 1], got {tail!r}")
    ref, y, t = _tracking_arrays(result, None, None, "true")
    mask = _window_mask(t, ref.shape[0], window)
    idx = np.nonzero(mask)[0]
    p2p: list[float] = []
    offset: list[float] = []
    if idx.size:  # a time window is one contiguous run of samples
        err = y[mask] - ref[mask]
        for a, b in reference_holds(ref[mask]):
            start = b - int(math.floor(tail * (b - a)))
            if b - start < max(1, int(min_samples)):
                continue
            e = err[start:b]
            p2p.append(float(np.max(np.ptp(e, axis=0))))
            offset.append(float(np.linalg.norm(np.mean(e, axis=0))))
    return {"ss_p2p_a": max(p2p, default=None), "ss_offset_a": max(offset, default=None),
            "ss_holds": len(p2p)}


def excess_over(
    values: dict[str, Any], reference: str, key: str
) -> dict[str, float | None]:
    """``values[name][key] - values[reference][key]`` for every name (``None`` where either is
    missing or ``None``), e.g. the RMSE excess of each controller over the oracle's.

    Parameters
    ----------
    values
        Per-name metrics dicts.
    reference
        The name to subtract (``None`` for all when it is absent).
    key
        The metric.
    """
    ref = values.get(reference, {}).get(key)
    out: dict[str, float | None] = {}
    for name, m in values.items():
        v = m.get(key)
        out[name] = None if v is None or ref is None else float(v) - float(ref)
    return out


# --- what a drive engineer reads: torque, low-speed distortion, the solver ----------------


def hold_windows(segment: Mapping[str, Any], ts: float, tail: float = 0.5
                 ) -> list[tuple[int, int]]:
    """The settled sample ranges of a segment's commands: the last ``tail`` of each of the
    equal parts its ``references_A`` are held for (``k0``, ``k1`` of the segment table)."""
    k0, k1 = int(segment["k0"]), int(segment["k1"])
    parts = np.array_split(np.arange(k0, k1), len(segment["references_A"]))
    return [(int(p[0] + len(p) - max(1, int(round(tail * len(p))))), int(p[-1]) + 1)
            for p in parts if len(p)]


def torque_errors(result: Any, segments: Sequence[Mapping[str, Any]], params: Any,
                  rated: float, flux: Any = None) -> list[dict[str, Any]]:
    """Torque produced against torque requested, per command of the segments that have
    torques: the plant's torque (flux map ``flux``, default the saturating truth's co-energy
    torque) at the mean true current of the settled part of each hold, its error in % of
    ``rated``. Holds past the end of a truncated run are left out."""
    from icndm_mpc.plants.pmsm import electromagnetic_torque, flux_linkage

    flux = flux_linkage if flux is None else flux
    i = np.asarray(result.i_true)[1:]
    out = []
    for seg in segments:
        torques = seg.get("torque_Nm")
        if not torques:
            continue
        for (a, b), t in zip(hold_windows(seg, float(result.settings.ts)), torques,
                             strict=True):
            if b > len(i):
                continue
            mean = i[a:b].mean(axis=0)
            tau = float(electromagnetic_torque(mean[0], mean[1], params, flux))
            out.append({"segment": seg["name"], "requested_Nm": float(t), "produced_Nm": tau,
                        "error_pct_rated": 100.0 * (tau - float(t)) / rated,
                        "reachable": bool(seg.get("reachable", True))})
    return out


def sixth_harmonic(result: Any, window: tuple[int, int], harmonic: int = 6) -> float | None:
    """Amplitude (A) of the ``harmonic``-th harmonic of the electrical angle in the dq
    current error over the samples ``window``: a least-squares fit of ``a + b k + c cos(h
    theta) + d sin(h theta)`` per axis (the angle integrated from the speed), the dq vector's
    ``sqrt(c_d^2 + d_d^2 + c_q^2 + d_q^2)``. ``None`` over fewer than 10 samples or less than
    a quarter period."""
    a, b = window
    ts = float(result.settings.ts)
    w = np.asarray(result.omega_e, dtype=float)
    theta = np.concatenate([[0.0], np.cumsum(w * ts)])[:-1]
    if b - a < 10 or abs(theta[b - 1] - theta[a]) * harmonic < 0.5 * np.pi:
        return None
    err = np.asarray(result.i_true)[1:][a:b] - np.asarray(result.i_ref)[a:b]
    th = harmonic * theta[a:b]
    k = np.arange(b - a, dtype=float)
    basis = np.stack([np.ones_like(k), k, np.cos(th), np.sin(th)], axis=1)
    coef, *_ = np.linalg.lstsq(basis, err, rcond=None)
    return float(np.sqrt(np.sum(coef[2:] ** 2)))


def solver_label(meta: Mapping[str, Any]) -> str:
    """The solver a run's controller used, from its recorded settings: the RTI's QP solver
    (``DAQP``/``OSQP``: the compiled sample's ``qp_solver``, the Python reference's OSQP), the
    NMPC's NLP solver, ``-`` for a controller without one (the PI)."""
    s = meta.get("controller_settings") or {}
    if "qp_solver" in s:
        qp = "osqp" if s.get("backend") == "python" else str(s["qp_solver"])
        return {"osqp": "OSQP", "daqp": "DAQP"}.get(qp, qp)
    if "solver" in s:
        return f"{s['solver']} (NLP)"
    return "-"
