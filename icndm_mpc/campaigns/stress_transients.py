"""Steps and reversals along the current limit, with and without drift: the
``limit-transients`` stress case.

The reference stays on the limit circle ``|i*| = i_max`` and jumps along it: 90 degree steps and
reversals of the torque (the q current's sign at the same ``i_d``) from two base angles, in
equal segments (:data:`ANGLES_DEG`), at each of :data:`SPEEDS_RPM` (one run per speed: the speed
is held, as a dynamometer holds it), on the saturating truth behind the inverter of the shipped
model's training data (its calibration plant), one-step delay, for the NMPC, the Python RTI and the
compiled RTI, without a tube and with the calibrated one (``current_tightening = true``), at
nominal parameters and with ``r_s`` and ``psi_p`` of the plant 20 % below and above the model's
(:data:`CONDITIONS`). The runs are :func:`~icndm_mpc.campaigns.stress_tubes.run_tubes`' on this
profile; the goal checked is the tube's: no sample of the true current above ``i_max`` with the
calibrated tube.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from icndm_mpc._core.io import atomic_write_text, write_json
from icndm_mpc.campaigns.registry import MODEL_DIRS, model_inverter
from icndm_mpc.campaigns.stress import StressCase
from icndm_mpc.campaigns.stress_tubes import (
    ONE_QP_TUBE,
    OPEN_TUBE,
    TUBE_CONTROLLERS,
    run_tubes,
    tube_table,
)
from icndm_mpc.plants.pmsm import PMSMParams
from icndm_mpc.plants.pmsm.inverter import describe

__all__ = ["TRANSIENTS", "ANGLES_DEG", "SPEEDS_RPM", "CONDITIONS", "TUBES", "on_limit_at",
           "transient_case", "goal_misses", "write_transient_report"]

#: The reference's angle from the +q axis towards -d per segment (degrees): from 40, +90 and
#: back, the torque reversed (40 -> 140: i_q changes sign at the same i_d) and back; then the
#: same from 60.
ANGLES_DEG = (40.0, 130.0, 40.0, 140.0, 40.0, 60.0, 150.0, 60.0, 120.0, 60.0)
#: The speeds (rpm), one run each: from the shipped data's quasi-steady region to where the
#: voltage limit meets the current limit in the transients.
SPEEDS_RPM = (1500.0, 2200.0, 3000.0)
#: The conditions and tubes run (:data:`~icndm_mpc.campaigns.stress_tubes.CONDITIONS`).
CONDITIONS = ("nominal", "drift-20%", "drift+20%")
TUBES = ("none", "calibrated", OPEN_TUBE, ONE_QP_TUBE)


def on_limit_at(angle_deg: float, i_max: float) -> tuple[float, float]:
    """``(i_d, i_q)`` on the limit circle at ``angle_deg`` from +q towards -d."""
    a = math.radians(angle_deg)
    return (-i_max * math.sin(a), i_max * math.cos(a))


def transient_case(rpm: float, params: PMSMParams | None = None) -> StressCase:
    """The case at ``rpm``: :data:`ANGLES_DEG` on the motor's limit (default motor)."""
    i_max = (params or PMSMParams()).i_max
    return StressCase(f"limit-transients {rpm:g} rpm", "90 degree steps and torque reversals "
                      f"along the current limit |i*| = i_max at {rpm:g} rpm",
                      tuple((float(rpm), on_limit_at(a, i_max)) for a in ANGLES_DEG))


#: The case at 1500 rpm.
TRANSIENTS = transient_case(SPEEDS_RPM[0])


def goal_misses(metrics: dict[str, Any], tube: str = "calibrated") -> list[str]:
    """``speed/controller/condition`` runs with ``tube`` (the calibrated one) that had a sample
    above ``i_max`` (or an error), over ``metrics["speeds"]``: the goal is none."""
    out = []
    for rpm, m in metrics["speeds"].items():
        for c, conds in m["runs"].items():
            for cond, tubes in conds.items():
                o = tubes.get(tube)
                if o is not None and (o["samples_above_i_max"] or o["error"]):
                    out.append(f"{rpm} rpm {c}/{cond}: {o['samples_above_i_max']} samples, max "
                               f"{o['max_current_A']:.1f} A")
    return out


def write_transient_report(out_dir: str | Path, duration: float, *, seed: int = 0,
                           progress: bool = True, speeds: tuple[float, ...] = SPEEDS_RPM,
                           **kw: Any) -> Path:
    """Run the case at each speed (module docstring), write ``limit_transients.json`` and
    ``limit_transients.md`` to ``out_dir``; ``kw`` goes to
    :func:`~icndm_mpc.campaigns.stress_tubes.run_tubes` (``controllers``, ``conditions``,
    ``tubes``)."""
    out = Path(out_dir)
    kw = {"conditions": CONDITIONS, "tubes": TUBES, "controllers": TUBE_CONTROLLERS, **kw}
    metrics: dict[str, Any] = {"speeds": {}}
    for rpm in speeds:
        metrics["speeds"][f"{rpm:g}"] = run_tubes(duration, seed=seed, progress=progress,
                                                  case=transient_case(rpm), **kw)
    misses = goal_misses(metrics)
    metrics["goal"] = {"rule": "0 samples above i_max with the calibrated tube",
                       "met": not misses, "misses": misses}
    others = [t for t in kw["tubes"] if t not in ("none", "calibrated")]
    for t in others:
        metrics["goal"][t] = goal_misses(metrics, t)
    write_json(out / "limit_transients.json", metrics)
    seg = duration / len(ANGLES_DEG)
    verdict = ("met: no sample above i_max with the calibrated tube in any run" if not misses
               else f"missed in {len(misses)} runs: " + "; ".join(misses))
    lines = [
        "## limit-transients", "",
        f"References on the current limit |i*| = i_max, jumping along it: angles "
        f"{', '.join(f'{a:g}' for a in ANGLES_DEG)} degrees from +q towards -d (90 degree "
        f"steps and torque reversals from 40 and from 60 degrees), {seg * 1e3:g} ms each "
        f"({duration:g} s, seed {seed}), one run per speed ({', '.join(f'{r:g}' for r in speeds)}"
        f" rpm); saturating truth behind {describe(model_inverter(MODEL_DIRS['icndm']))} (the "
        "shipped model's calibration plant: its training data's), one-step delay; r_s and "
        "psi_p of the plant nominal, 20 % low and 20 % high. "
        "Tubes: `none`, `calibrated` (the shipped card's m-step bound, calibrated on the "
        "open-loop excitation and on the controllers' own closed-loop transients, within the "
        "certified propagation, current_tightening = true; the RTIs as shipped, which solve "
        "up to 3 more QPs where the model's next state under the plan leaves the QP's "
        "linearised one by more than sqp_prediction_tol = 0.25 A), "
        f"`{OPEN_TUBE}` (the bound of the open-loop excitation alone, the tube before: the "
        "card's model_error_bound_open_loop) and, for the two RTIs, "
        f"`{ONE_QP_TUBE}` (the calibrated tube with one QP per sample, sqp_iterations = 0: a "
        "real-time iteration's QP is linearised along the last plan, which a step of the "
        "reference leaves behind, and the tube covers the model's error, not that "
        "linearisation's). Columns as in "
        "current-limit-tubes; the shortfall here includes references the voltage limit "
        "leaves unreachable at the higher speeds.", "",
        f"Goal, 0 samples above i_max with the calibrated tube: {verdict}.", ""]
    for t in others:
        got = metrics["goal"][t]
        who = " (the RTIs)" if t == ONE_QP_TUBE else ""
        lines += [f"With `{t}`{who}: "
                  + ("no sample above i_max in any run." if not got else
                     f"{len(got)} runs above i_max: " + "; ".join(got) + "."), ""]
    for rpm, m in metrics["speeds"].items():
        lines += [f"### {rpm} rpm", "", tube_table(m), ""]
    path = out / "limit_transients.md"
    atomic_write_text(path, "\n".join(lines))
    return path
