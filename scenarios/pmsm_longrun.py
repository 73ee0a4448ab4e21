"""PMSM long run: 10^5 closed-loop steps (10 s of motor time) per controller, checking that
neither memory nor step time grows.

Each controller runs the main scenario's reference profile (``scenarios/pmsm_tracking.py``:
low speed, field weakening, speed ramp, torque steps, an unreachable reference), scaled to
``--period`` seconds and repeated to fill ``--steps`` samples, on the saturating truth plant
with the one-step computation delay. Every ``--window`` steps the run records the process'
resident set size (``VmRSS`` from ``/proc/self/status``; ``ru_maxrss`` elsewhere), the
controller's compute time per step (median, p99) and the wall time of the window (controller
+ plant + runner). Growth is stated as the ratio last window / first window and as the slope of
a least-squares line through the windows (MiB and us per 10^4 steps).

Writes ``reports/pmsm_longrun/metrics.json`` and ``report.md``.

Usage: ``python scenarios/pmsm_longrun.py [--controllers a,b] [--steps N] [--window W]
[--period S] [--out DIR]``.
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import resource
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

from icndm_mpc._core.errors import ConfigError, DataFileError, IcndmError  # noqa: E402
from icndm_mpc._core.io import atomic_write_text, write_json  # noqa: E402
from icndm_mpc.campaigns.registry import (  # noqa: E402
    CONTROLLERS,
    MAIN_CONTROLLERS,
    available_controllers,
    build_controller,
    model_identity,
)
from icndm_mpc.campaigns.scenario import reference_profile, select_names  # noqa: E402
from icndm_mpc.closedloop.sim import SimSettings, closed_loop  # noqa: E402
from icndm_mpc.control.base import Action, Controller, ControllerWrapper, SampleContext  # noqa: E402
from icndm_mpc.plants.pmsm import PMSMParams, PMSMTruth  # noqa: E402

__all__ = ["rss_mib", "WindowProbe", "growth", "run_long", "render_markdown", "main"]

DEFAULT_STEPS = 100_000
DEFAULT_WINDOW = 10_000
DEFAULT_PERIOD = 0.1


def rss_mib() -> float:
    """Current resident set size of this process in MiB (peak RSS where /proc is missing)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class WindowProbe(ControllerWrapper):
    """Wraps a controller and samples RSS and wall time every ``window`` steps."""

    def __init__(self, inner: Controller, window: int, total: int, label: str) -> None:
        super().__init__(inner)
        self.window, self.total, self.label = int(window), int(total), label
        self.samples: list[dict[str, float]] = []
        self._k = 0
        self._t0 = 0.0

    def reset(self) -> None:
        super().reset()
        self._k = 0
        self.samples = []
        self._t0 = time.perf_counter()

    def _sample(self) -> None:
        now = time.perf_counter()
        self.samples.append({"step": self._k, "rss_mib": rss_mib(), "wall_s": now - self._t0})
        self._t0 = now

    def step(self, measurement: np.ndarray, reference: np.ndarray,
             exogenous: np.ndarray, context: SampleContext | None = None) -> Action:
        action = super().step(measurement, reference, exogenous, context)
        self._k += 1
        if self._k % self.window == 0:  # sample inside the loop, after the window's last step
            self._sample()
            print(f"[{self.label}] {self._k}/{self.total} steps, RSS "
                  f"{self.samples[-1]['rss_mib']:.1f} MiB, window "
                  f"{self.samples[-1]['wall_s']:.1f} s", flush=True)
        return action


def growth(values: Sequence[float]) -> dict[str, float | None]:
    """Ratio last / first, last - first and least-squares slope per window of ``values``."""
    v = np.asarray(values, dtype=np.float64)
    if v.size < 2 or not np.all(np.isfinite(v)):
        return {"ratio_last_first": None, "delta_last_first": None, "slope_per_window": None}
    slope = float(np.polyfit(np.arange(v.size, dtype=np.float64), v, 1)[0])
    return {"ratio_last_first": float(v[-1] / v[0]) if v[0] else None,
            "delta_last_first": float(v[-1] - v[0]), "slope_per_window": slope}


def run_long(name: str, steps: int, window: int, period: float,
             progress: bool = False) -> dict[str, Any]:
    """One long run of controller ``name``; returns its windows and growth figures."""
    params = PMSMParams()
    sim = SimSettings(ts=1e-4, delay_steps=1, stop_on_error=False, progress=progress)
    refs, speed, _ = reference_profile(period, sim.ts, params)
    reps = math.ceil(steps / len(refs))
    refs, speed = np.tile(refs, (reps, 1))[:steps], np.tile(speed, reps)[:steps]
    t0 = time.perf_counter()
    model = model_identity(name)
    ctrl = build_controller(name, params)
    build_s = time.perf_counter() - t0
    probe = WindowProbe(ctrl, window, steps, name)
    gc.collect()
    rss0 = rss_mib()
    t0 = time.perf_counter()
    res = closed_loop(PMSMTruth(params), probe, refs, speed, sim)
    wall = time.perf_counter() - t0
    n = res.n_steps
    # Per-step diagnostics the controller keeps by design (RTI: timings, qp_status), reset by
    # reset(): they grow with the run; estimated at 32 B per entry (float object + pointer).
    diag = 0
    if hasattr(ctrl, "timings"):
        diag = sum(len(v) for v in ctrl.timings.values()) + len(getattr(ctrl, "qp_status", []))
    windows = []
    ct = res.compute_time_s
    for j, s in enumerate(probe.samples):
        lo, hi = j * window, min((j + 1) * window, n)
        if hi <= lo:
            break
        w = ct[lo:hi]
        windows.append({
            "steps": [lo, hi], "rss_mib": s["rss_mib"], "wall_s": s["wall_s"],
            "step_median_us": float(np.median(w) * 1e6),
            "step_p99_us": float(np.percentile(w, 99) * 1e6),
            "loop_us_per_step": s["wall_s"] / (hi - lo) * 1e6,
            "fallbacks": int(np.count_nonzero(res.status[lo:hi] == "fallback")),
        })
    full = len(windows) >= 2
    return {
        "model": model, "n_steps": n, "steps_requested": steps, "window": window,
        "period_s": period,
        "completed": res.completed, "error": res.error,
        "controller_diagnostic_entries": diag,
        "controller_diagnostic_mib_estimate": diag * 32 / 2**20,
        # closed_loop's own record touches 24 B per step as it runs (status list pointer,
        # compute time and iteration count written into np.zeros pages)
        "runner_record_mib_estimate": n * 24 / 2**20,
        "build_s": build_s, "wall_s": wall, "rss_before_run_mib": rss0,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
        "step_median_us": float(np.median(ct) * 1e6) if n else None,
        "step_p99_us": float(np.percentile(ct, 99) * 1e6) if n else None,
        "fallbacks": int(np.count_nonzero(res.status == "fallback")),
        "windows": windows,
        "rss_growth_mib": growth([w["rss_mib"] for w in windows]) if full else None,
        "step_median_growth_us": growth([w["step_median_us"] for w in windows]) if full
        else None,
        "step_p99_growth_us": growth([w["step_p99_us"] for w in windows]) if full else None,
        "loop_growth_us": growth([w["loop_us_per_step"] for w in windows]) if full else None,
    }


def _f(v: Any, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def render_markdown(metrics: dict[str, Any]) -> str:
    """``report.md`` from the long-run metrics."""
    cfg = metrics["config"]
    lines = [
        "# PMSM long run",
        "",
        "Closed-loop runs of the steps listed per controller (10^5 steps = 10 s of motor time "
        f"at Ts = {cfg['ts']:g} s); the main scenario's reference profile scaled to "
        f"{cfg['period_s']:g} s and repeated; windows as listed (10^4 steps for 10^5). Each "
        "controller ran in its own process unless noted. RSS: `VmRSS` of the process at the end "
        "of each window; step time: "
        "the controller's compute time; loop: wall time per step of the whole loop (controller, "
        "plant, runner). Ratios are last window / first window; slopes are least-squares per "
        "window. Machine: shared 2-core host, other jobs running (absolute times are inflated "
        "and noisy; the p99 especially).",
        "",
        "| controller | steps | window | done | RSS first→last [MiB] | RSS slope [MiB/window] | "
        "median first→last [us] | median ratio | p99 first→last [us] | p99 ratio | "
        "loop ratio | wall [s] |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    notes = []
    for name, m in metrics["controllers"].items():
        if "build_error" in m:
            notes.append(f"- **{name}**: not run ({m['build_error']})")
            continue
        w = m["windows"]
        if len(w) < 2:
            lines.append(f"| {name} | {m['n_steps']} | {m['window']} | "
                         f"{'yes' if m['completed'] else 'no'} | "
                         "- | - | - | - | - | - | - | " f"{m['wall_s']:.0f} |")
        else:
            rg, mg, pg, lg = (m["rss_growth_mib"], m["step_median_growth_us"],
                              m["step_p99_growth_us"], m["loop_growth_us"])
            lines.append(
                f"| {name} | {m['n_steps']} | {m['window']} | "
                f"{'yes' if m['completed'] else '**no**'} | "
                f"{w[0]['rss_mib']:.1f}→{w[-1]['rss_mib']:.1f} | "
                f"{_f(rg['slope_per_window'], '+.3f')} | "
                f"{w[0]['step_median_us']:.0f}→{w[-1]['step_median_us']:.0f} | "
                f"{_f(mg['ratio_last_first'], '.3f')} | "
                f"{w[0]['step_p99_us']:.0f}→{w[-1]['step_p99_us']:.0f} | "
                f"{_f(pg['ratio_last_first'], '.3f')} | {_f(lg['ratio_last_first'], '.3f')} | "
                f"{m['wall_s']:.0f} |")
        if m.get("controller_diagnostic_entries"):
            notes.append(f"- **{name}** keeps {m['controller_diagnostic_entries']} per-step "
                         f"diagnostic entries (RTI `timings`, `qp_status`; ~"
                         f"{m['controller_diagnostic_mib_estimate']:.1f} MiB) that grow with the "
                         "run by design until `reset()`")
        if not m["completed"]:
            notes.append(f"- **{name}** ended early at step {m['n_steps']}: {m['error']}")
    lines += ["", "## Windows", ""]
    for name, m in metrics["controllers"].items():
        if "windows" not in m:
            continue
        ws = m["windows"]
        lines += [
            f"- **{name}**: RSS [MiB] " + ", ".join(f"{w['rss_mib']:.1f}" for w in ws),
            "  median step [us] " + ", ".join(f"{w['step_median_us']:.0f}" for w in ws),
            "  p99 step [us] " + ", ".join(f"{w['step_p99_us']:.0f}" for w in ws),
        ]
    lines.append("")
    notes.append("- the runner's own record (`closed_loop` status list, compute times and "
                 "iteration counts written into lazily mapped pages) touches 24 B per step, "
                 "0.23 MiB per 10^4 steps, by design")
    lines += ["## Notes", ""] + notes + [
        "", "Generated by `scenarios/pmsm_longrun.py`; numbers from `metrics.json`.", ""]
    return "\n".join(lines)


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--controllers", default=None,
                   help=f"subset of {','.join(CONTROLLERS)} (default: the main scenario's "
                        "controllers whose models exist)")
    p.add_argument("--steps", type=int, default=DEFAULT_STEPS, help="steps per controller")
    p.add_argument("--window", type=int, default=DEFAULT_WINDOW, help="steps per window")
    p.add_argument("--period", type=float, default=DEFAULT_PERIOD,
                   help="seconds of the repeated reference profile")
    p.add_argument("--out", default=str(ROOT / "reports" / "pmsm_longrun"), help="report folder")
    p.add_argument("--progress", action="store_true", help="tqdm bars")
    p.add_argument("--merge", action="store_true",
                   help="keep the other controllers' entries of an existing OUT/metrics.json")
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        import torch

        torch.set_num_threads(1)
        default = [c for c in available_controllers() if c in MAIN_CONTROLLERS]
        names = select_names(args.controllers, default, "controllers", CONTROLLERS)
        for key in ("steps", "window"):
            if getattr(args, key) < 1:
                raise ConfigError(f"--{key}: expected an integer >= 1, got {getattr(args, key)}")
        if args.window > args.steps:
            raise ConfigError(f"--window: expected <= --steps = {args.steps}, got {args.window}")
        if not math.isfinite(args.period) or args.period <= 0:
            raise ConfigError(f"--period: expected a finite number > 0, got {args.period}")
        out = Path(args.out)
        metrics: dict[str, Any] = {"config": {
            "steps": args.steps, "window": args.window, "period_s": args.period, "ts": 1e-4},
            "controllers": {}}
        old = out / "metrics.json"
        if args.merge and old.exists():
            try:
                metrics["controllers"] = json.loads(old.read_text())["controllers"]
            except (ValueError, KeyError, TypeError) as exc:
                raise DataFileError(f"{old}: expected a long-run metrics.json to merge into, "
                                    f"got: {exc}") from exc
        for name in names:
            print(f"[{name}] {args.steps} steps", flush=True)
            try:
                metrics["controllers"][name] = run_long(name, args.steps, args.window,
                                                        args.period, args.progress)
            except IcndmError as exc:
                if args.controllers is not None:
                    raise
                metrics["controllers"][name] = {"build_error": str(exc)}
            # Written after every controller, so a partial campaign leaves a valid file.
            out.mkdir(parents=True, exist_ok=True)
            write_json(out / "metrics.json", metrics)
            atomic_write_text(out / "report.md", render_markdown(metrics))
    except IcndmError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(render_markdown(metrics))
    return 0


if __name__ == "__main__":
    sys.exit(main())
