"""The torque scenario (``scenarios/pmsm_torque.py``): torque commands through each model's
references, tracked in closed loop on the saturating truth plant, judged in N m.

Each *pairing* is a reference model and a controller: the learned ICNDM's references with
the ICNDM RTI, the datasheet (constant-inductance) model's references with the nominal RTI and
with the PI, and the truth's references with the RTI on the truth model (the oracle). Every
operating point (a torque in % of rated at a speed) is held for ``hold_s``; its steady state is
the mean true current over the last 40 % of the hold, and its torque the truth's co-energy
torque there.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from icndm_mpc.campaigns.profile import Segment, build_profile
from icndm_mpc.control.references import ReferenceGenerator
from icndm_mpc.control.torque import ModelFluxMap
from icndm_mpc.plants.pmsm import PMSMParams, electromagnetic_torque, flux_linkage
from icndm_mpc.plants.pmsm.flux import FluxMap

__all__ = ["PAIRINGS", "OPERATING_TORQUES", "OPERATING_SPEEDS", "operating_points",
           "profile_of", "static_rows", "steady_state_rows", "worst_error"]

#: name -> (reference model, controller of the registry).
PAIRINGS = {
    "learned refs + icndm-rti": ("icndm", "icndm-rti"),
    "datasheet refs + nominal-rti": ("nominal", "nominal-rti"),
    "datasheet refs + pi": ("nominal", "pi"),
    "truth refs + oracle-rti": ("truth", "oracle-rti"),
}
#: Torques in % of rated torque and speeds as ``(fraction, "n_nom" | "n_max")``: standstill-like
#: low speed, nominal speed and the speed limit (field weakening for the larger torques).
OPERATING_TORQUES = (10.0, 25.0, 50.0, 75.0, 100.0)
OPERATING_SPEEDS = ((1 / 6, "n_nom"), (1.0, "n_nom"), (1.0, "n_max"))


def operating_points(params: PMSMParams, torques: Sequence[float] = OPERATING_TORQUES,
                     speeds: Sequence[tuple[float, str]] = OPERATING_SPEEDS
                     ) -> list[tuple[float, float]]:
    """``(torque in % of rated, speed in rpm)`` per operating point, speed by speed."""
    return [(t, s * getattr(params, base)) for s, base in speeds for t in torques]


def profile_of(gen: ReferenceGenerator, params: PMSMParams, points: Sequence[tuple[float, float]],
               rated: float, steps: int, ts: float = 1e-4
               ) -> tuple[np.ndarray, np.ndarray, list[Any]]:
    """Reference currents ``(len(points) * steps, 2)``, speeds and the references per point
    (each point held ``steps`` samples of ``ts``)."""
    chosen = [gen.reference(pct / 100.0 * rated, params.rpm_to_omega_e(rpm))
              for pct, rpm in points]
    segments = [Segment(f"{pct:g} % at {rpm:g} rpm", steps * ts, (rpm, rpm),
                        currents=((r.i_d, r.i_q),))
                for (pct, rpm), r in zip(points, chosen, strict=True)]
    refs, speed, _ = build_profile(segments, ts, params)
    return refs, speed, chosen


def steady_state_rows(result: Any, points: Sequence[tuple[float, float]], chosen: Sequence[Any],
                      params: PMSMParams, rated: float, steps: int, flux: FluxMap = flux_linkage
                      ) -> list[dict[str, Any]]:
    """One row per operating point: steady-state torque error (% of rated) of the plant whose
    flux map is ``flux`` (default the saturating truth), current per N m, voltage margin (share
    of ``u_max`` left by the mean applied voltage)."""
    rows = []
    tail = max(1, int(0.4 * steps))
    for k, ((pct, rpm), ref) in enumerate(zip(points, chosen, strict=True)):
        sl = slice(k * steps + steps - tail, (k + 1) * steps)
        i = result.i_true[1:][sl].mean(axis=0)
        v = result.v_applied[sl].mean(axis=0)
        tau = float(electromagnetic_torque(i[0], i[1], params, flux))
        target = pct / 100.0 * rated
        rows.append({
            "torque_pct": pct, "speed_rpm": float(rpm), "command_Nm": target,
            "reference_A": [ref.i_d, ref.i_q], "reference_mode": ref.mode,
            "reference_reached": ref.reached, "current_A": i.tolist(),
            "torque_Nm": tau, "torque_error_pct": 100.0 * (tau - target) / rated,
            "current_per_Nm": float(np.hypot(*i) / abs(tau)) if tau else None,
            "voltage_margin_pct": 100.0 * (1.0 - float(np.hypot(*v)) / params.u_max),
        })
    return rows


def worst_error(rows: Sequence[dict[str, Any]], include: Callable[[dict], bool] | None = None
                ) -> float:
    """The largest ``|torque_error_pct|`` of the rows (those ``include`` keeps)."""
    vals = [abs(r["torque_error_pct"]) for r in rows if include is None or include(r)]
    return float(max(vals)) if vals else float("nan")


def static_rows(fmaps: dict[str, ModelFluxMap], gens: dict[str, ReferenceGenerator],
                params: PMSMParams, points: Sequence[tuple[float, float]], rated: float
                ) -> list[dict[str, Any]]:
    """References alone (no loop): the truth's torque at each model's reference, in % of
    rated, per operating point (what a perfect current loop would give)."""
    rows = []
    for pct, rpm in points:
        row: dict[str, Any] = {"torque_pct": pct, "speed_rpm": float(rpm)}
        for name, gen in gens.items():
            r = gen.reference(pct / 100.0 * rated, params.rpm_to_omega_e(rpm))
            tau = float(electromagnetic_torque(r.i_d, r.i_q, params))
            row[name] = 100.0 * (tau - pct / 100.0 * rated) / rated
            row[f"{name} mode"] = r.mode
        rows.append(row)
    return rows
