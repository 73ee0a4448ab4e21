"""The stress campaign's verdicts and report (:mod:`~icndm_mpc.campaigns.stress` runs it).

:func:`compare` decides a run against another by the first criterion that differs,
:func:`verdicts` applies it to the :data:`COMPARISONS`, and :func:`render` writes
``report.md`` and one figure per case from a campaign's ``metrics.json`` and ``results/``.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from icndm_mpc._core.io import atomic_write_text, markdown_table
from icndm_mpc.closedloop.report import (
    coverage_metrics,
    coverage_section,
    currents_figure,
    format_value,
)
from icndm_mpc.closedloop.result import ClosedLoopResult

__all__ = ["COMPARISONS", "TIE_A", "TIE_SHARE", "case_section", "compare", "render", "verdicts"]


#: RMSE differences within max(TIE_A, TIE_SHARE * the other's RMSE) count as a tie.
TIE_A, TIE_SHARE = 0.5, 0.02
#: The comparisons of the verdicts: (label, against, what the pair isolates).
COMPARISONS = (
    ("icndm-nmpc", "node-nmpc", "same NMPC, contracting vs unconstrained learned model"),
    ("icndm-nmpc", "nominal-nmpc", "same NMPC, learned vs constant-inductance model"),
    ("icndm-rti", "node-nmpc", "ICNDM in the RTI vs NODE in the NMPC"),
    ("icndm-nmpc-tight", "icndm-nmpc", "ICNDM NMPC with vs without the current tightening"),
    ("icndm-rti-tight", "icndm-rti", "ICNDM RTI with vs without the current tightening"),
    ("icndm-nmpc-noest", "node-nmpc-noest", "the same without the disturbance estimator"),
)


def compare(a: Mapping[str, Any], b: Mapping[str, Any]) -> tuple[str, str]:
    """``("win" | "tie" | "loss", reason)`` of run ``a`` against run ``b``, decided by the first
    criterion that differs: fewer solver errors, fewer current-limit violations (a limit before
    tracking, as in the MPC's own priorities), recovery, then the RMSE outside the tie band
    (:data:`TIE_A`, :data:`TIE_SHARE`). The reason lists every criterion that differs."""
    verdict, why = "tie", []
    for key, fewer in (("solver_errors", True), ("current_limit_violations", True),
                       ("recovered", False)):
        va, vb = int(a[key]), int(b[key])
        if va != vb:
            why.append(f"{key} {a[key]} vs {b[key]}")
            if verdict == "tie":
                verdict = "win" if (va < vb) == fewer else "loss"
    ra, rb = a["rmse_A"], b["rmse_A"]
    if ra is not None and rb is not None:
        band = max(TIE_A, TIE_SHARE * rb)
        why.append(f"RMSE {ra:.2f} vs {rb:.2f} A (tie band {band:.2f} A)")
        if verdict == "tie" and abs(ra - rb) > band:
            verdict = "win" if ra < rb else "loss"
    return verdict, "; ".join(why) or "no RMSE"


def verdicts(outcomes: Mapping[str, Mapping[str, Any]]) -> list[dict[str, str]]:
    """The :data:`COMPARISONS` whose two runs exist in ``outcomes``."""
    out = []
    for a, b, what in COMPARISONS:
        if a in outcomes and b in outcomes:
            v, why = compare(outcomes[a], outcomes[b])
            out.append({"run": a, "against": b, "isolates": what, "verdict": v, "reason": why})
    return out


_COLUMNS = (("max |i| [A]", "max_current_A", ".1f"), ("I viol.", "current_limit_violations", "d"),
            ("RMSE [A]", "rmse_A", ".2f"), ("excess over oracle [A]",
                                            "rmse_excess_over_oracle_A", ".2f"),
            ("recovered", "recovered", "s"), ("final error per segment [A]", "final_error_A",
                                                "list"),
            ("fallbacks", "fallbacks", "d"), ("solver errors", "solver_errors", "d"))


def _cell(value: Any, fmt: str) -> str:
    if fmt == "list":
        return " / ".join(format_value(v, 1.0, ".1f") for v in value or ())
    if fmt == "s" or isinstance(value, bool):
        return "-" if value is None else ("yes" if value is True else "no" if value is False
                                          else str(value))
    return format_value(value, 1.0, fmt)


def case_section(name: str, metrics: Mapping[str, Any]) -> list[str]:
    """The report lines of one case: description, table, verdicts, figure."""
    info, runs = metrics["case_info"][name], metrics["cases"][name]
    segs = "; ".join(f"{s['speed_rpm']:.0f} rpm ({s['speed_over_training']:.2f} x training), "
                     f"i* = ({s['references_A'][0]:.0f}, {s['references_A'][1]:.0f}) A"
                     + ("" if s["reachable"] else " unreachable") for s in info["segments"])
    lines = [f"## {name}", "", f"{info['description']}. Segments: {segs}.", ""]
    rows = [[label] + [_cell(o.get(key), fmt) for _, key, fmt in _COLUMNS]
            for label, o in runs.items()]
    lines += [markdown_table(["controller", *[c[0] for c in _COLUMNS]], rows), ""]
    if info.get("pending"):
        lines += [f"Pending: {', '.join(info['pending'])} (the controllers have no "
                  "`current_tightening` setting yet).", ""]
    main = next((v for v in metrics["verdicts"][name] if v["run"] == "icndm-nmpc"
                 and v["against"] == "node-nmpc"), None)
    if main is not None:
        lines += ["What the contracting model buys over the unconstrained one in the same "
                  "NMPC (icndm-nmpc vs node-nmpc): " + {"win": "a win", "tie": "nothing "
                  "measurable (a tie)", "loss": "a loss"}[main["verdict"]] + ", "
                  + main["reason"] + ".", ""]
    for v in metrics["verdicts"][name]:
        lines.append(f"- `{v['run']}` vs `{v['against']}` ({v['isolates']}): **{v['verdict']}**"
                     f", {v['reason']}")
    errors = [f"- `{label}`: {o['error']}" for label, o in runs.items() if o.get("error")]
    return lines + [""] + errors + ([""] if errors else []) + [f"![{name}](case_{name}.png)", ""]


def _coverage(name: str, results: Mapping[str, ClosedLoopResult]) -> list[str]:
    """A case's data-coverage lines (:func:`~icndm_mpc.closedloop.report.coverage_section`
    on its stored runs), under a heading of the case."""
    lines = coverage_section({label: {"data_coverage": coverage_metrics(res)}
                              for label, res in results.items()})
    return [f"### Data coverage: {name}", *lines[1:]] if lines else []


def render(out_dir: str | Path) -> Path:
    """``report.md`` and one figure per case from ``metrics.json`` and ``results/``."""
    out = Path(out_dir)
    metrics = json.loads((out / "metrics.json").read_text())
    cfg, cases = metrics["config"], metrics["cases"]
    labels = list(dict.fromkeys(lbl for runs in cases.values() for lbl in runs))
    summary = [[c] + [_cell(cases[c].get(lbl, {}).get("rmse_excess_over_oracle_A"), ".2f")
                      for lbl in labels] for c in cases]
    tally = {v: sum(x["verdict"] == v for c in cases for x in metrics["verdicts"][c]
                    if x["against"] == "node-nmpc" and x["run"] == "icndm-nmpc")
             for v in ("win", "tie", "loss")}
    lines = [f"# {cfg['title']}", "", cfg["description"], "",
             f"Command: `{cfg['command']}`. Wall time {cfg['wall_time_s']:.0f} s.", "",
             "## RMSE excess over the oracle NMPC per case [A]", "",
             markdown_table(["case", *labels], summary), "",
             f"ICNDM-NMPC against NODE-NMPC over the cases: {tally['win']} wins, "
             f"{tally['tie']} ties, {tally['loss']} losses (verdict: the first criterion that "
             f"differs of fewer solver errors, fewer current-limit violations, recovery, then "
             f"the RMSE outside a tie band of max({TIE_A:g} A, {TIE_SHARE:.0%})).", ""]
    for name in cases:
        results = {lbl: ClosedLoopResult.load(out / "results" / name / lbl) for lbl in
                   cases[name]}
        marks = [int(k) for k in metrics["case_info"][name]["glitch_samples"]]
        currents_figure(out / f"case_{name}.png", results, name, marks)
        lines += case_section(name, metrics)
        lines += _coverage(name, results)
    # stress_tubes, stress_transients, stress_sensors, speed_glitch, when they ran
    for table in ("tubes.md", "limit_transients.md", "sensors.md", "speed_glitch.md"):
        if (out / table).is_file():
            lines += [(out / table).read_text()]
    path = out / "report.md"
    atomic_write_text(path, "\n".join(lines))
    return path
