"""The outcome of one faulted run (:func:`evaluate_run`) and the reasons it failed.

Part of the fault campaign (:mod:`icndm_mpc.campaigns.faults`, whose docstring defines the columns).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from icndm_mpc.closedloop.metrics import limit_violations, summarize
from icndm_mpc.closedloop.report import coverage_metrics
from icndm_mpc.closedloop.result import ClosedLoopResult

__all__ = ["RECOVERY_BAND_A", "evaluate_run", "failure_reasons"]

#: Tracking band of the recovery check in A (2.5 % of the 400 A current limit).
RECOVERY_BAND_A = 10.0


def _segment_outcomes(result: ClosedLoopResult, segments: Sequence[dict],
                      band: float) -> list[dict[str, Any]]:
    """Final error, recovery and share of saturated commands at the end of each segment."""
    n = result.n_steps
    err = np.linalg.norm(result.i_true[:n] - result.i_ref, axis=1)
    v_norm = np.linalg.norm(result.v_applied, axis=1)
    at_limit = v_norm >= result.u_limit * (1 - 1e-9)  # against the circle of each sample
    out = []
    for s in segments:
        k0, k1 = s["k0"], min(s["k1"], n)
        if k1 - k0 < 10:  # run ended before this segment settled
            out.append({"final_error_A": None, "recovered": False, "saturated_share": None,
                        "reachable": s["reachable"]})
            continue
        w = max(10, int(round(0.2 * (k1 - k0))))
        final = float(np.mean(err[k1 - w:k1]))
        sat = float(np.mean(at_limit[k1 - w:k1]))
        out.append({"final_error_A": final, "recovered": final <= band,
                    "saturated_share": sat, "reachable": s["reachable"]})
    return out


def evaluate_run(result: ClosedLoopResult, segments: Sequence[dict], controller_u_max: float,
                 band: float = RECOVERY_BAND_A) -> dict[str, Any]:
    """The outcome of one faulted run (see the module docstring for ``recovered``).

    Parameters
    ----------
    result
        The run; its limits are the (faulted) plant's.
    segments
        Segment table of :func:`fault_profile` (``k0``, ``k1``, ``reachable``).
    controller_u_max
        The controllers' own voltage limit in V (for ``voltage_violations_own_limit``).
    band
        Recovery band in A.
    """
    m = summarize(result)  # limits: the result's own, i.e. the (faulted) plant's
    n = result.n_steps
    seg_out = _segment_outcomes(result, segments, band)
    checked = [s for s in seg_out if s["reachable"]]
    recovered = result.error is None and all(s["recovered"] for s in checked)
    return {
        "max_current_A": m["max_current_a"],
        "voltage_violations": m["voltage_violations"],
        "rmse_iq": m["rmse_iq"],
        "recovered": bool(recovered),
        "fallbacks": m["fallbacks"],
        "rmse_id": m["rmse_id"],
        "current_violations": m["current_violations"],
        "voltage_violations_own_limit": (limit_violations(result.v_cmd, controller_u_max)
                                         if n else 0),
        "clipped_samples": m["clipped_samples"],
        "max_voltage_V": m["max_voltage_v"],
        "plant_u_max_V": float(np.min(result.u_limit)) if n else float(result.u_max),
        "segments": seg_out,
        "segments_recovered": f"{sum(s['recovered'] for s in checked)}/{len(checked)}",
        "step_time_median_s": m["step_time_median_s"],
        "step_time_p99_s": m["step_time_p99_s"],
        "n_steps": n,
        "error": result.error,
        "data_coverage": coverage_metrics(result),  # None without a model card's region
    }


def failure_reasons(out: dict[str, Any], fault: Any, i_max: float) -> list[str]:
    """Why a controller lost tracking or violated a limit, from the numbers of
    :func:`evaluate_run` (empty when it did neither)."""
    why = []
    if out["error"]:
        why.append(f"run ended by a solver error ({out['error']})")
    if out["voltage_violations"]:
        own = out["voltage_violations_own_limit"]
        why.append(
            f"{out['voltage_violations']} commands outside the circle the plant had (down to "
            f"{out['plant_u_max_V']:.1f} V; the inverter clipped them); {own} outside the "
            f"controller's own circle"
            + (": it did not use the measured DC link" if fault.u_dc_sag != 1.0 else ""))
    if out["current_violations"]:
        why.append(f"current above {i_max:g} A in {out['current_violations']} samples "
                   f"(max {out['max_current_A']:.0f} A)")
    if not out["recovered"] and not out["error"]:
        for j, s in enumerate(out["segments"]):
            if s["reachable"] and not s["recovered"]:
                cause = ("the voltage limit binds" if (s["saturated_share"] or 0) > 0.5 else
                         "still settling, offset or oscillating (voltage not at the limit)")
                why.append(f"segment {j + 1}: final error {s['final_error_A']:.1f} A > "
                           f"{RECOVERY_BAND_A:g} A band; {cause}")
    return why
