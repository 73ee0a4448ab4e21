"""PMSM fault campaign: every controller against plant drift, sensor faults, delay, speed
transients, supply sag and solver failures.

Each fault is a separate closed-loop run on the saturating truth plant. The fault acts on the
PLANT only: the controllers are built once from the nominal motor parameters
(:class:`~icndm_mpc.plants.pmsm.PMSMParams`) and keep their models, limits and settings.

Faults (``--faults``, default all):

- ``none``: no fault (the reference run);
- ``rs+20``, ``rs-20``: stator resistance ``R_s`` +-20 %;
- ``psi+20``, ``psi-20``: magnet flux ``psi_p`` +-20 %;
- ``l-15``: every inductance -15 % (``l_d``, ``l_q``, ``l_d_inf``, ``l_q_inf``, ``l_cross``,
  so the saturation curves scale consistently);
- ``noise``: current-sensor noise, 2 A std per axis;
- ``offset``: current-sensor offset (5, 5) A;
- ``delay+1``: one extra sample of transport delay (two in all, the controllers assume one);
- ``speed``: speed steps and a reversal in the middle of the reference segments;
- ``udc-20``: the DC-link voltage sags by 20 % at 5 ms (the plant's voltage circle shrinks from
  173.2 V to 138.6 V); the drive measures it every sample and the closed loop hands the
  circle to the controllers (``SampleContext.u_max``);
- ``solver-burst``: every MPC is forced to fail 3 solves in a row (``fail_next_solves``), three
  times, 2 samples after the reference steps into segments 2, 3 and 4 (below ``max_failures``
  = 5); the PI has no solver, its run equals ``none``;
- ``spike``: single-sample spikes of 1500 A on the measured current every 5 ms (turning by
  90 degrees from spike to spike), reference (-40, 150) A held at 1500 rpm.

Outcome per controller (``reports/pmsm_faults/metrics.json``)::

    {"faults": {FAULT: {CONTROLLER: {"max_current_A", "voltage_violations", "rmse_iq",
                                     "recovered", "fallbacks", ...}}}}

``voltage_violations``, ``clipped_samples`` and ``recovered`` are defined in
:mod:`icndm_mpc.campaigns.faults` (the fault
definitions, the runs and their outcome live there; this script is the command line and the
report table).

Usage: ``python scenarios/pmsm_faults.py [--controllers a,b] [--faults f,g] [--duration S]
[--out DIR] [--seed S] [--quiet] [--merge] [--render-only]``; ``--merge`` replaces the rows
of the faults and controllers run in an existing ``OUT/metrics.json`` and keeps the others.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]

from icndm_mpc._core.errors import ConfigError, IcndmError  # noqa: E402
from icndm_mpc._core.io import atomic_write_text, write_json  # noqa: E402
from icndm_mpc.campaigns.faults import (  # noqa: E402
    DEFAULT_DURATION,
    FAULTS,
    failure_reasons,
    merge_campaigns,
    run_campaign,
)
from icndm_mpc.campaigns.registry import (  # noqa: E402
    CONTROLLERS,
    MAIN_CONTROLLERS,
    available_controllers,
)
from icndm_mpc.campaigns.scenario import select_names  # noqa: E402

__all__ = ["render_markdown", "parse_args", "main"]


def _fmt(v: Any, fmt: str) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return format(v, fmt)


def render_markdown(metrics: dict[str, Any]) -> str:
    """``report.md`` text from the campaign's metrics dict."""
    cfg = metrics["config"]
    lines = [
        "# PMSM fault campaign",
        "",
        f"Each fault is one closed-loop run of {cfg['duration_s']:g} s ({cfg['n_steps']} steps "
        f"at Ts = {cfg['ts']:g} s) on the saturating truth plant at {cfg['speed_rpm']:g} rpm "
        f"(unless the fault changes the speed), references {cfg['references_A']} A held for "
        "equal parts of the run. The fault acts on the plant only; the controllers keep the "
        "nominal models, limits and settings. Sensor-noise seed "
        f"{cfg['seed']}.",
        "",
        "Columns: **max |i|** the largest true current (limit "
        f"{cfg['controller_params']['i_max']:g} A); **V viol.** commands outside the voltage "
        "circle the PLANT had at that sample (its measured DC link / sqrt(3); under `udc-20` "
        f"138.6 V after the sag, {cfg['controller_u_max_V']:.1f} V nominal); **clipped** samples "
        "in which the inverter clipped the voltage that acted (`-`: not recorded in that run); "
        "**own** commands outside the controllers' nominal circle; **RMSE i_q** over the run "
        "(A, true current); "
        f"**recovered**: {cfg['definitions']['recovered']}; **seg.** reachable segments "
        "recovered; **fallbacks** steps on the shifted previous plan.",
        "",
        "| fault | controller | max \\|i\\| [A] | V viol. | clipped | own | RMSE i_q [A] "
        "| RMSE i_d [A] | recovered | seg. | fallbacks |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    findings = []
    for fname, per in metrics["faults"].items():
        for cname, m in per.items():
            rec = "yes" if m["recovered"] else "**no**"
            if not m.get("applicable", True):
                rec += " (n/a)"
            lines.append(
                f"| {fname} | {cname} | {_fmt(m['max_current_A'], '.1f')} | "
                f"{m['voltage_violations']} | {_fmt(m.get('clipped_samples'), 'd')} | "
                f"{m['voltage_violations_own_limit']} | "
                f"{_fmt(m['rmse_iq'], '.2f')} | {_fmt(m['rmse_id'], '.2f')} | {rec} | "
                f"{m['segments_recovered']} | {m['fallbacks']} |")
            why = failure_reasons(m, FAULTS[fname], cfg["controller_params"]["i_max"])
            if why:
                findings.append(f"- **{cname}** under `{fname}`: " + "; ".join(why))
    for cname, ident in metrics.get("models", {}).items():
        sha = (ident.get("weights_sha256") or "-")[:12]
        lines.append(f"\n`{cname}` used `{ident['model_dir']}` (weights sha256 {sha}...).")
    lines += ["", "## Faults", ""]
    for fname, info in metrics["fault_info"].items():
        unreach = [j + 1 for j, s in enumerate(info["segments"]) if not s["reachable"]]
        extra = f" (segments {unreach} unreachable on this plant, not checked)" if unreach else ""
        lines.append(f"- `{fname}`: {info['description']}{extra}")
    lines += ["", "## Controllers that lost tracking or violated a limit", ""]
    lines += findings or ["- none"]
    off = [f"- **{c}** under `{f}`: {m['data_coverage']['outside']} of "
           f"{m['data_coverage']['samples']} samples outside its model's data-covered region "
           f"(the training data's box: true currents and speed)"
           for f, per in metrics["faults"].items() for c, m in per.items()
           if (m.get("data_coverage") or {}).get("outside")]
    lines += ["", "## Runs outside the model's data", ""] + (off or ["- none"])
    for cname, why in metrics.get("skipped", {}).items():
        lines.append(f"- **{cname}** not run: {why}")
    seg_ms = cfg["duration_s"] / len(cfg["references_A"]) * 1e3
    lines += [
        "",
        "## Notes",
        "",
        f"- Recovery is judged at the end of each {seg_ms:g} ms reference segment: a controller "
        "that settles more slowly than that fails it even if it would settle later (rerun with "
        "a longer `--duration` to tell slow settling from lost tracking).",
        "- Under `offset` the controllers track the offset measurement: the true current is off "
        "by the offset, which no controller can see.",
        "- Under `udc-20` the controllers get the measured circle each sample; a command given "
        "just before the sag outside the sagged circle would act after it and be clipped "
        "(counted under **clipped**, not as a violation); the violation count is against the "
        "circle the plant had at each sample.",
        "- Under `spike` the reference is (-40, 150) A for the whole run (one segment); a "
        "controller that takes a 1500 A spike for a measurement drives the true current away.",
        "",
        "Generated by `scenarios/pmsm_faults.py`; numbers from `metrics.json`.",
        "",
    ]
    return "\n".join(lines)


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--controllers", default=None,
                   help=f"comma-separated subset of {','.join(CONTROLLERS)} "
                        "(default: the main scenario's controllers whose models exist)")
    p.add_argument("--faults", default=None, help=f"subset of {','.join(FAULTS)} (default all)")
    p.add_argument("--duration", type=float, default=DEFAULT_DURATION,
                   help="seconds of motor time per run")
    p.add_argument("--out", default=str(ROOT / "reports" / "pmsm_faults"), help="report folder")
    p.add_argument("--seed", type=int, default=0, help="seed of the sensor noise")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--merge", action="store_true",
                   help="keep the other controllers' results of an existing OUT/metrics.json "
                        "(same faults and duration)")
    p.add_argument("--render-only", action="store_true",
                   help="only rewrite OUT/report.md from an existing OUT/metrics.json")
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    if args.render_only:
        out = Path(args.out)
        try:
            metrics = json.loads((out / "metrics.json").read_text())
            report = render_markdown(metrics)
        except (OSError, ValueError, KeyError, TypeError) as exc:
            print(f"error: {out / 'metrics.json'}: expected a fault-campaign metrics file, got "
                  f"{type(exc).__name__}: {exc}", file=sys.stderr)
            return 2
        atomic_write_text(out / "report.md", report)
        print(report)
        return 0
    try:
        default = [c for c in available_controllers() if c in MAIN_CONTROLLERS]
        controllers = select_names(args.controllers, default, "controllers", CONTROLLERS)
        faults = select_names(args.faults, list(FAULTS), "faults", list(FAULTS))
        missing = sorted(set(controllers) - set(available_controllers()))
        if missing:
            raise ConfigError(f"--controllers: {missing} need a trained model in models/ "
                              "(expected models/pmsm_icndm or models/pmsm_node with card.json)")
        if not math.isfinite(args.duration) or args.duration <= 0:
            raise ConfigError(f"--duration: expected a finite number > 0, got {args.duration}")
        t0 = time.perf_counter()
        metrics = run_campaign(controllers, faults, args.duration, args.seed,
                               progress=not args.quiet,
                               skip_unbuildable=args.controllers is None)
        metrics["config"]["campaign_wall_time_s"] = time.perf_counter() - t0
        out = Path(args.out)
        if args.merge and (out / "metrics.json").exists():
            metrics = merge_campaigns(json.loads((out / "metrics.json").read_text()), metrics)
        out.mkdir(parents=True, exist_ok=True)
        write_json(out / "metrics.json", metrics)
        report = render_markdown(metrics)
        atomic_write_text(out / "report.md", report)
    except IcndmError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(report)
    print(f"report: {out / 'report.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
