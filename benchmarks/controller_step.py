"""Per-step compute time of the PMSM current controllers, and how it grows (issue #14, 4/5).

One run measures, on this machine and at its load (printed and saved with every table):

1. **Controllers** (shipped ICNDM, ``N = 10``; the PI without a model): one closed loop each on
   the saturating truth plant with the one-step delay and 0.5 A sensor noise, over the main
   scenario's reference profile (:func:`icndm_mpc.campaigns.scenario.reference_profile`,
   ``--duration``
   seconds: low speed, field weakening, speed ramp, torque reversals, the unreachable
   reference). Rows ``rti`` (the Python RTI, ``backend = "python"``), ``rti-c`` (the compiled
   RTI, :class:`~icndm_mpc.control.compiled.CompiledRTIController`: ``controllers/rti.toml`` as
   shipped, the RTI's default backend: the condensed QP solved by DAQP, the model linearised
   at 2 points of the horizon), ``rti-c-osqp`` (the same QP solved by OSQP's generated C),
   ``rti-c-all`` (the file's with ``linearization_points = 0``: a Jacobian at every one of the
   N steps) and ``rti-c-lin1`` (1 point), what that setting buys in time and costs in
   tracking, ``sqp-c`` (the compiled SQP iterated to a tolerance,
   :class:`~icndm_mpc.control.compiled.sqp.CompiledSQPController`, DAQP) and ``sqp-c-osqp`` (OSQP),
   ``nmpc-ipopt`` (the
   reference solution) and ``pi``: median, p90, p99 and max of ``Action.compute_time_s`` (wall
   clock, what a drive would see) and of the thread's CPU time per step (what the step costs
   without the preemption that the machine's other jobs cause). Rounds alternate the fast
   controllers, so that load bursts spread over all; ipopt runs once. Before each round and
   after the last, ``--jitter-s`` seconds of the machine's own interruptions are recorded
   (:mod:`icndm_mpc.campaigns.jitter`); each row's ``floor p99`` is the p99 that constant work of
   the
   row's median would have had in them: the part of a tail that is the machine's.
2. **Agreement of sqp-c with ipopt** on the same measurements: the ipopt closed loop's
   ``(x0, u_prev, w, ref, d)`` of every sample are replayed into ``sqp-c``'s open-loop solve
   (:meth:`~icndm_mpc.control.compiled.CompiledRTIController.solve_from`, warm-started from its
   previous
   solve as in closed loop); the first input (projected on the circle) is compared with the
   voltage ipopt applied. Also for ``sqp-c-osqp`` and ``rti-c`` (one QP per sample: what the
   iterations buy).
3. **C harness**: the standalone libraries of ``rti-c``, ``rti-c-osqp`` and ``sqp-c``
   (``icndm-mpc codegen``) built with ``build.sh`` and run for ``--harness-steps`` steps;
   their own last lines.
4. **Scaling**: ``rti-c`` (condensed, DAQP), ``rti-c-osqp`` (condensed, OSQP),
   ``rti-c-sparse`` (OSQP) and ``sqp-c`` for ``N`` in ``--horizons`` and the ICNDM, the NODE
   (``models/pmsm_node``) and the nominal model (``to_casadi(PMSMNominal())``), median and
   p99, with the QP data and QP solver medians apart (C timers).

``--no-nmpc`` skips the ipopt rows and the agreement (sqp-c stays). ``--out DIR`` writes
``report.md`` and ``results.json`` (with the load averages).

Usage: ``python benchmarks/controller_step.py [--duration 0.15] [--rounds 2]
[--horizons 5 10 20 40] [--long-horizon-models icndm node nominal] [--scaling-steps 600]
[--harness-steps 100000] [--jitter-s 0.5] [--no-nmpc] [--cache DIR]
[--out reports/controller_step]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import subprocess
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from icndm_mpc._core.io import atomic_write_text, markdown_table, write_json
from icndm_mpc._core.resources import RESOURCES
from icndm_mpc.campaigns.jitter import (
    constant_work_times,
    merge_traces,
    record_gaps,
)
from icndm_mpc.closedloop.sim import SimSettings, closed_loop
from icndm_mpc.control.base import ControllerWrapper, load_settings
from icndm_mpc.control.compiled import CompiledRTIController
from icndm_mpc.control.compiled.sqp import CompiledSQPController
from icndm_mpc.control.compiled.standalone import NATIVE_CFLAGS
from icndm_mpc.control.rti import RTIController
from icndm_mpc.control.settings import (
    SQP_KEYS,
    RTISettings,
    SQPSettings,
    sqp_settings,
)
from icndm_mpc.plants.pmsm import PMSMNominal, PMSMParams, PMSMTruth

ROOT = Path(__file__).resolve().parents[1]

__all__ = ["main", "stats"]

TS = 1e-4
MODELS = ("icndm", "node", "nominal")
#: The controllers whose open-loop solves part 2 compares with ipopt's.
AGREEMENT = ("sqp-c", "sqp-c-osqp", "rti-c")


def stats(times_s: Any) -> dict[str, float]:
    """Median, p90, p99 and max in microseconds."""
    t = np.asarray(times_s, dtype=float) * 1e6
    return {"median_us": float(np.median(t)), "p90_us": float(np.percentile(t, 90)),
            "p99_us": float(np.percentile(t, 99)), "max_us": float(t.max())}


def load() -> list[float]:
    """The 1, 5 and 15 minute load averages."""
    return [round(v, 2) for v in os.getloadavg()]


def _load_model(name: str) -> Any:
    from icndm_mpc.campaigns.registry import MODEL_DIRS, shipped_model
    from icndm_mpc.export import to_casadi

    return to_casadi(PMSMNominal()) if name == "nominal" else shipped_model(MODEL_DIRS[name])


class Timed(ControllerWrapper):
    """A controller whose steps also record the thread's CPU time and the C timers."""

    def __init__(self, ctrl: Any) -> None:
        super().__init__(ctrl)
        self.cpu: list[float] = []
        self.qp_data: list[float] = []
        self.solver: list[float] = []
        self.qps: list[int] = []

    def step(self, *args: Any, **kw: Any) -> Any:
        t = time.thread_time()
        a = self.inner.step(*args, **kw)
        self.cpu.append(time.thread_time() - t)
        info = getattr(self.inner, "_info", None)
        if info is not None:
            self.qp_data.append(info.t_qp_data)
            self.solver.append(info.t_qp)
            self.qps.append(info.qps)
        return a


def _profile(duration: float) -> tuple[np.ndarray, np.ndarray, list[dict]]:
    from icndm_mpc.campaigns.scenario import reference_profile

    return reference_profile(duration, TS, PMSMParams())


def _loop(ctrl: Any, refs: np.ndarray, speed: np.ndarray, record: bool = False) -> Any:
    sim = SimSettings(ts=TS, delay_steps=1, noise_std=0.5, seed=0, progress=False,
                      stop_on_error=False)
    if record:
        return _recorded_loop(ctrl, refs, speed, sim)
    return closed_loop(PMSMTruth(), ctrl, refs, speed, sim), None


def _recorded_loop(ctrl: Any, refs: np.ndarray, speed: np.ndarray, sim: Any) -> Any:
    """A closed loop that also keeps each sample's ``(x0, u_prev, d, u)`` of an MPC."""
    rec: dict[str, list] = {"x0": [], "d": [], "u": []}
    inner = ctrl.step

    def step(*args: Any, **kw: Any) -> Any:
        a = inner(*args, **kw)
        rec["x0"].append(a.info["x0"])
        rec["d"].append(a.info["disturbance"])
        rec["u"].append(a.u)
        return a

    ctrl.step = step
    try:
        res = closed_loop(PMSMTruth(), ctrl, refs, speed, sim)
    finally:
        del ctrl.step
    return res, {k: np.array(v) for k, v in rec.items()}


def _row(name: str, n: int | None, res: Any, timed: Timed | None, wall: float,
         times: Any = None) -> dict:
    err = res.i_true[1:] - res.i_ref
    t = res.compute_time_s if times is None else times
    row = {"controller": name, "N": n, **stats(t),
           "iterations_mean": float(np.mean(res.iterations)),
           "fallbacks": int(np.sum(res.status == "fallback")),
           "rmse_A": float(np.sqrt(np.mean(np.sum(err**2, axis=1)))), "steps": int(res.n_steps),
           "error": res.error, "run_s": wall}
    if timed is not None:
        row["cpu"] = stats(timed.cpu)
        if timed.qp_data:
            row["qp_data_median_us"] = float(np.median(timed.qp_data) * 1e6)
            row["solver_median_us"] = float(np.median(timed.solver) * 1e6)
            row["qps_mean"] = float(np.mean(timed.qps))
            row["qps_max"] = int(np.max(timed.qps))
    return row


def _builders(model: Any, n: int, cache: str, rti_base: Any) -> dict[str, Any]:
    motor = PMSMTruth()
    rs = dataclasses.replace(rti_base, horizon=n, codegen_dir=cache)
    ss = sqp_settings(rs)
    lin1 = dataclasses.replace(rs, linearization_points=1)
    every = dataclasses.replace(rs, linearization_points=0)
    # the file's QP solver (DAQP) against OSQP, the other compiled solver, on the same form;
    # the sparse form is OSQP's alone
    osqp_rs = dataclasses.replace(rs, qp_solver="osqp")
    return {
        "rti": lambda: RTIController(model, rs, motor.u_max, motor.i_max),
        "rti-c": lambda: CompiledRTIController(model, rs, motor.u_max, motor.i_max, rs.qp_form),
        "rti-c-osqp": lambda: CompiledRTIController(model, osqp_rs, motor.u_max, motor.i_max,
                                                    rs.qp_form),
        "rti-c-lin1": lambda: CompiledRTIController(model, lin1, motor.u_max, motor.i_max,
                                                    rs.qp_form),
        "rti-c-all": lambda: CompiledRTIController(model, every, motor.u_max, motor.i_max,
                                                   rs.qp_form),
        "rti-c-sparse": lambda: CompiledRTIController(model, osqp_rs, motor.u_max, motor.i_max,
                                                      "sparse"),
        "sqp-c": lambda: CompiledSQPController(model, ss, motor.u_max, motor.i_max),
        "sqp-c-osqp": lambda: CompiledSQPController(model, sqp_settings(osqp_rs), motor.u_max,
                                                    motor.i_max),
    }


def _sqp_keys() -> dict[str, Any]:
    """The SQP's own defaults (SQPSettings) that replace the RTI file's keys."""
    d = SQPSettings()
    return {k: getattr(d, k) for k in SQP_KEYS}


def controllers(args: argparse.Namespace, cache: str, rti_base: Any) -> dict[str, Any]:
    """Part 1: the controller rows at N = 10 on the reference profile (and the ipopt record)."""
    refs, speed, _ = _profile(args.duration)
    model = _load_model("icndm")
    build = _builders(model, 10, cache, rti_base)
    fast = {name: Timed(build[name]()) for name in ("rti", "rti-c", "rti-c-osqp", "rti-c-all",
                                                    "rti-c-lin1", "sqp-c", "sqp-c-osqp")}
    from icndm_mpc.control.pi import PIController
    from icndm_mpc.control.settings import PISettings

    fast["pi"] = Timed(PIController(PMSMParams(), load_settings(
        PISettings, RESOURCES / "controllers" / "pi.toml")))
    times: dict[str, list] = {k: [] for k in fast}
    first: dict[str, Any] = {}
    traces = []
    print(f"part 1: {len(refs)} samples x {args.rounds} rounds; load {load()}", flush=True)
    for _ in range(args.rounds):
        traces.append(record_gaps(args.jitter_s))
        for name, t in fast.items():
            t0 = time.perf_counter()
            res, _ = _loop(t, refs, speed)
            first.setdefault(name, (res, time.perf_counter() - t0))
            times[name].append(res.compute_time_s)
    traces.append(record_gaps(args.jitter_s))
    gaps = merge_traces(traces)
    rows = []
    for name, t in fast.items():
        res, wall = first[name]
        rows.append(_row(name, None if name == "pi" else 10, res, t, wall,
                         np.concatenate(times[name])))
        rows[-1]["floor_p99_us"] = floor_p99(gaps, rows[-1]["median_us"])
    record = None
    if not args.no_nmpc:
        from icndm_mpc.control.mpc import NMPC
        from icndm_mpc.control.settings import NMPCSettings

        s = load_settings(NMPCSettings, RESOURCES / "controllers" / "nmpc.toml")
        ctrl = Timed(NMPC(model, s, PMSMTruth().u_max, PMSMTruth().i_max))
        t0 = time.perf_counter()
        res, record = _loop(ctrl, refs, speed, record=True)
        rows.append(_row("nmpc-ipopt", 10, res, ctrl, time.perf_counter() - t0))
    for r in rows:
        floor = r.get("floor_p99_us")
        print(f"  {r['controller']:11s} median {r['median_us']:9.1f} p99 {r['p99_us']:9.1f} us"
              + ("" if floor is None else f" (floor p99 {floor:.1f} us)"), flush=True)
    jit = {"recorded_s": gaps.span_s, "threshold_us": gaps.threshold_s * 1e6,
           "per_second": gaps.per_second, "lost_share": gaps.lost_share,
           **({f"gap_{k}": v for k, v in stats(gaps.lengths_s).items()}
              if len(gaps.lengths_s) else {})}
    print(f"  machine: {jit['per_second']:.0f} interruptions > {jit['threshold_us']:.0f} us "
          f"per s, {100 * jit['lost_share']:.2f} % of the time", flush=True)
    return {"rows": rows, "record": record, "refs": refs, "speed": speed, "model": model,
            "build": build, "jitter": jit}


def floor_p99(gaps: Any, median_us: float) -> float:
    """p99 (us) of constant work of ``median_us`` in the recorded interruptions."""
    return float(np.percentile(constant_work_times(gaps, median_us * 1e-6, 100_000), 99) * 1e6)


def agreement(part1: dict[str, Any]) -> dict[str, Any]:
    """Part 2: sqp-c, sqp-c-osqp and rti-c open-loop solves from ipopt's recorded samples."""
    rec, refs, speed = part1["record"], part1["refs"], part1["speed"]
    u_max = PMSMTruth().u_max
    u_ip = rec["u"]
    u_prev = np.vstack([np.zeros((1, u_ip.shape[1])), u_ip[:-1]])
    out: dict[str, Any] = {"samples": len(u_ip), "u_max_V": u_max}
    for name in AGREEMENT:
        ctrl = part1["build"][name]()
        dv, conv = np.zeros(len(u_ip)), []
        for k in range(len(u_ip)):
            plan = ctrl.solve_from(rec["x0"][k], u_prev[k], speed[k : k + 1], refs[k],
                                   rec["d"][k])
            u = plan[0] if plan is not None else np.full(2, np.nan)
            u = u * min(1.0, u_max / float(np.hypot(*u)))
            dv[k] = float(np.abs(u - u_ip[k]).max())
            conv.append(bool(ctrl._info.converged))
        p99 = float(np.percentile(dv, 99))
        out[name] = {"max_V": float(dv.max()), "p99_V": p99, "median_V": float(np.median(dv)),
                     "max_pct_u_max": 100 * float(dv.max()) / u_max,
                     "p99_pct_u_max": 100 * p99 / u_max,
                     "worst_sample": int(np.argmax(dv)), "converged_share": float(np.mean(conv))}
        print(f"  {name} vs ipopt: max {dv.max():.3f} V, p99 {np.percentile(dv, 99):.3f} V",
              flush=True)
    return out


def harness(args: argparse.Namespace, cache: str, rti_base: Any) -> dict[str, Any]:
    """Part 3: the standalone C libraries' own closed loops."""
    from icndm_mpc.control.compiled.standalone import motor_params, write_library

    model, out = _load_model("icndm"), {}
    params = motor_params(RESOURCES / "models" / "pmsm_icndm")
    ss = sqp_settings(rti_base)
    osqp_rs = dataclasses.replace(rti_base, qp_solver="osqp")
    for name, settings, circle in (("rti-c", rti_base, "polygon"),
                                   ("rti-c-osqp", osqp_rs, "polygon"),
                                   ("sqp-c", ss, "linearized")):
        lib = write_library(model, settings, Path(cache) / f"standalone_{name}", params=params,
                            circle=circle)
        t0 = time.perf_counter()
        subprocess.run(["sh", str(lib / "build.sh")], check=True, capture_output=True,
                       env={**os.environ, "CFLAGS": NATIVE_CFLAGS})
        build_s = time.perf_counter() - t0
        proc = subprocess.run([str(lib / "closed_loop"), str(args.harness_steps)], check=True,
                              capture_output=True, text=True)
        lines = proc.stdout.strip().splitlines()
        vals = dict(kv.split("=") for kv in (*lines[-2].split(), *lines[-1].split()))
        out[name] = {"line": lines[-1], "first": lines[0], "build_s": build_s,
                     "steps": args.harness_steps, **{k: float(v) for k, v in vals.items()},
                     "load": load()}
        print(f"  harness {name}: {lines[-1]}", flush=True)
    return out


def scaling(args: argparse.Namespace, cache: str, rti_base: Any) -> list[dict[str, Any]]:
    """Part 4: rti-c and sqp-c over horizons and models (side by side per cell)."""
    refs, speed, _ = _profile(args.duration)
    refs, speed = refs[: args.scaling_steps], speed[: args.scaling_steps]
    rows = []
    for mname in args.models:
        model = _load_model(mname)
        for n in args.horizons:
            if n >= 40 and mname not in args.long_horizon_models:
                continue
            build = _builders(model, n, cache, rti_base)
            for name in ("rti-c", "rti-c-osqp", "rti-c-sparse", "sqp-c"):
                t0 = time.perf_counter()
                ctrl = Timed(build[name]())
                built = time.perf_counter() - t0
                res, _ = _loop(ctrl, refs, speed)
                row = _row(name, n, res, ctrl, time.perf_counter() - t0)
                row.update(model=mname, build_s=built,
                           points=ctrl.inner.settings.linearization_points or n)
                rows.append(row)
                print(f"  {mname:8s} N={n:<3d} {name:6s} median {row['median_us']:8.1f} "
                      f"p99 {row['p99_us']:8.1f} us (build {built:.0f} s)", flush=True)
    return rows


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the benchmark, print the tables, write the report; return the figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=0.15, help="reference profile (s)")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--horizons", type=int, nargs="+", default=[5, 10, 20, 40])
    ap.add_argument("--models", nargs="+", choices=MODELS, default=list(MODELS))
    ap.add_argument("--long-horizon-models", nargs="*", choices=MODELS, default=list(MODELS),
                    help="models timed at N >= 40 (a condensed build there takes minutes)")
    ap.add_argument("--scaling-steps", type=int, default=600)
    ap.add_argument("--harness-steps", type=int, default=100_000)
    ap.add_argument("--jitter-s", type=float, default=0.5,
                    help="interruption recording before each round and after the last (s)")
    ap.add_argument("--no-nmpc", action="store_true", help="skip the ipopt rows (not sqp-c)")
    ap.add_argument("--cache", default="", help="compiled-code cache (default: a temp dir)")
    ap.add_argument("--out", default="", help="write report.md and results.json here")
    args = ap.parse_args(argv)
    warnings.simplefilter("ignore", RuntimeWarning)  # plant: |v| = 0 on the first sample
    cache = args.cache or tempfile.mkdtemp(prefix="controller_step_")
    rti_base = load_settings(RTISettings, RESOURCES / "controllers" / "rti.toml")
    t0 = time.perf_counter()
    out: dict[str, Any] = {"load_before": load(), "cpus": os.cpu_count(), "ts": TS,
                           "duration_s": args.duration, "rounds": args.rounds,
                           "sqp_settings": _sqp_keys()}
    p1 = controllers(args, cache, rti_base)
    out["controllers"] = p1["rows"]
    out["jitter"] = p1["jitter"]
    out["load_after_controllers"] = load()
    if p1["record"] is not None:
        out["agreement"] = agreement(p1)
    out["harness"] = harness(args, cache, rti_base)
    out["scaling"] = scaling(args, cache, rti_base)
    out["load_after"] = load()
    out["run_s"] = time.perf_counter() - t0
    print(f"done in {out['run_s']:.0f} s; load {out['load_after']}")
    if args.out:
        write_report(out, args.out)
    return out


def _f(v: Any, nd: int = 1) -> str:
    return "-" if v is None else f"{v:.{nd}f}"


def _controller_table(rows: list[dict]) -> str:
    head = ["controller", "N", "median us", "p90 us", "p99 us", "floor p99 us", "max us",
            "CPU median us", "CPU p99 us", "QPs/step", "fallbacks", "RMSE A"]
    body = [[r["controller"], r["N"] or "-", _f(r["median_us"]), _f(r["p90_us"]),
             _f(r["p99_us"]), _f(r.get("floor_p99_us")), _f(r["max_us"]),
             _f(r["cpu"]["median_us"]),
             _f(r["cpu"]["p99_us"]), _f(r.get("qps_mean"), 2), r["fallbacks"],
             _f(r["rmse_A"], 2)] for r in rows]
    return markdown_table(head, body)


def _scaling_table(rows: list[dict]) -> str:
    head = ["model", "N", "controller", "median us", "p99 us", "CPU p99 us", "QP data us",
            "solver us", "QPs/step", "build s"]
    body = [[r["model"], r["N"], r["controller"], _f(r["median_us"]), _f(r["p99_us"]),
             _f(r["cpu"]["p99_us"]), _f(r.get("qp_data_median_us")),
             _f(r.get("solver_median_us")), _f(r.get("qps_mean"), 2), _f(r["build_s"], 0)]
            for r in rows]
    return markdown_table(head, body)


def _growth(rows: list[dict]) -> str:
    """Per model and controller: the medians over N and the fitted exponent of N."""
    lines = []
    for key in sorted({(r["model"], r["controller"]) for r in rows}):
        cells = sorted((r["N"], r["median_us"], r.get("qp_data_median_us"),
                        r.get("solver_median_us")) for r in rows
                       if (r["model"], r["controller"]) == key)
        if len(cells) < 2:
            continue
        n, t = np.array([c[0] for c in cells], float), np.array([c[1] for c in cells])
        k = float(np.polyfit(np.log(n), np.log(t), 1)[0])
        parts = ", ".join(f"N={c[0]}: {c[1]:.0f} us (QP data {_f(c[2], 0)}, solver "
                          f"{_f(c[3], 0)})" for c in cells)
        lines.append(f"- {key[0]} {key[1]}: {parts}; median ~ N^{k:.2f}")
    # the nominal model's Jacobian is a few dozen operations: its QP data is the condensed
    # assembly alone, so the difference per linearisation is the neural model's own cost
    base = {r["N"]: r.get("qp_data_median_us") for r in rows
            if r["model"] == "nominal" and r["controller"] == "rti-c"}
    for m in sorted({r["model"] for r in rows} - {"nominal"}):
        per = [f"N={r['N']} ({r['points']} points): "
               f"{(r['qp_data_median_us'] - base[r['N']]) / r['points']:.1f}"
               for r in sorted(rows, key=lambda r: r["N"]) if r["model"] == m
               and r["controller"] == "rti-c" and base.get(r["N"]) is not None]
        if per:
            lines.append(f"- {m}: (QP data - nominal's QP data) / N, us per linearisation: "
                         + ", ".join(per))
    return "\n".join(lines)


def _targets(out: dict[str, Any]) -> list[list[Any]]:
    """Each target of issue #14 with the measured figure and met / not met."""
    rows = {r["controller"]: r for r in out["controllers"]}
    rti, rc, sq = rows["rti"], rows["rti-c"], rows["sqp-c"]
    h = out["harness"]["rti-c"]
    t = [("rti-c median <= 30 us (Python)", rc["median_us"], rc["median_us"] <= 30),
         ("rti-c p99 <= 60 us (Python)", rc["p99_us"], rc["p99_us"] <= 60),
         ("  the same, CPU time", rc["cpu"]["p99_us"], rc["cpu"]["p99_us"] <= 60),
         ("  floor p99: constant work of its median", rc.get("floor_p99_us"), None),
         ("rti-c >= 3x faster than rti (median)", rti["median_us"] / rc["median_us"],
          rti["median_us"] / rc["median_us"] >= 3),
         ("C harness (rti-c) p99 <= 50 us", h["p99_us"], h["p99_us"] <= 50),
         ("  the same, CPU time", h["cpu_p99_us"], h["cpu_p99_us"] <= 50),
         ("sqp-c p99 <= 300 us", sq["p99_us"], sq["p99_us"] <= 300),
         ("  the same, CPU time", sq["cpu"]["p99_us"], sq["cpu"]["p99_us"] <= 300),
         ("  floor p99: constant work of its median", sq.get("floor_p99_us"), None)]
    if "nmpc-ipopt" in rows:
        ratio = rows["nmpc-ipopt"]["median_us"] / sq["median_us"]
        t.append(("sqp-c >= 50x faster than nmpc-ipopt (median)", ratio, ratio >= 50))
    return [[name, _f(v, 2), "-" if ok is None else "met" if ok else "not met"]
            for name, v, ok in t]


def _jitter_text(j: dict[str, Any] | None) -> str:
    if not j:
        return ""
    gaps = (f"; their lengths median {j['gap_median_us']:.1f} us, p99 {j['gap_p99_us']:.1f} "
            f"us, max {j['gap_max_us']:.1f} us" if "gap_median_us" in j else "")
    return (f"\n``floor p99``: the machine's own share of the tail. A clock loop before each "
            f"round and after the last ({j['recorded_s']:.1f} s in all) saw "
            f"{j['per_second']:.0f} interruptions longer than {j['threshold_us']:.0f} us per "
            f"second, {100 * j['lost_share']:.2f} % of the time{gaps}. The floor is the p99 "
            "that constant work of the row's median would have had in them "
            "(``icndm_mpc.campaigns.jitter``); a p99 above it is the step's own variation, or "
            "interruptions that came while the clock loop was not recording.\n")


def write_report(out: dict[str, Any], folder: str | os.PathLike) -> None:
    """``report.md`` and ``results.json`` of a run into ``folder``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    write_json(folder / "results.json", out)
    parts = [
        "# Controller step time (benchmarks/controller_step.py)\n",
        f"Machine: {out['cpus']} CPUs shared with other jobs; load average (1, 5, 15 min) "
        f"{out['load_before']} before, {out['load_after_controllers']} after the controller "
        f"rows, {out['load_after']} at the end. Run: {out['run_s']:.0f} s. Wall-clock "
        "percentiles include preemption by the other jobs; the CPU columns are the thread's "
        "CPU time per step.\n",
        "## Targets (issue #14)\n", markdown_table(["target", "measured", "verdict"],
                                                    _targets(out)),
        f"\n## Controllers (shipped ICNDM, main scenario profile, {out['duration_s']} s, "
        f"{out['rounds']} rounds of the fast ones)\n", _controller_table(out["controllers"]),
        _jitter_text(out.get("jitter")),
    ]
    ag = out.get("agreement")
    if ag:
        rows = [[k, _f(ag[k]["median_V"], 3), _f(ag[k]["p99_V"], 3), _f(ag[k]["max_V"], 3),
                 _f(ag[k]["max_pct_u_max"], 2), ag[k]["worst_sample"],
                 _f(ag[k]["converged_share"], 3)] for k in AGREEMENT]
        parts += ["\n## Agreement with ipopt (open-loop solves from ipopt's recorded samples, "
                  f"{ag['samples']} samples, u_max = {ag['u_max_V']:.1f} V)\n",
                  markdown_table(["controller", "median V", "p99 V", "max V", "max % u_max",
                                  "worst sample", "converged share"], rows)]
    hs = out["harness"]
    parts += ["\n## C harness (standalone library, nominal-motor plant in C)\n",
              markdown_table(["library", "steps", "median us", "p99 us", "max us",
                              "CPU median us", "CPU p99 us", "RMSE A", "load"],
                             [[k, v["steps"], _f(v["median_us"], 2), _f(v["p99_us"], 2),
                               _f(v["max_us"], 2), _f(v["cpu_median_us"], 2),
                               _f(v["cpu_p99_us"], 2), _f(v["rmse_A"], 2), v["load"]]
                              for k, v in hs.items()]),
              "\n## Scaling with the horizon and the model\n", _scaling_table(out["scaling"]),
              "\n``build s``: generating and compiling the library in this run (0: it came "
              "from the compiled-code cache, ``--cache``).\n",
              "\nMedians over N (C timers for the parts; exponent: least squares of "
              "log median on log N):\n", _growth(out["scaling"]), "\n" + SCALING_NOTE]
    atomic_write_text(folder / "report.md", "\n".join(parts) + "\n")


#: Why the step grows as it does (the measured table above is the evidence).
SCALING_NOTE = """How it grows, and why. The QP data (``icr_qp``, C timer) has two parts: the ``K``
linearisations of the model (one ``FJ`` each; ``K = linearization_points``, 2 in the shipped
``rti.toml`` whatever ``N``, ``N`` for the SQP, which needs every step; the model's cost per
evaluation is the factor: the nominal model's Jacobian is a few dozen operations, the ICNDM's about
7500) and the condensed assembly, ``G = dX/dU`` and the dense Hessian ``P_UU + G' P_XX G``
(``O(N^2)`` entries of ``O(N)`` terms: ``O(N^3)``). The nominal model's column is the assembly
alone; the per-linearisation differences above are the neural models' own cost, about constant in
``N``, and the assembly's cubic part is what makes N = 40 several times the doubling of N = 20. Both
QP solvers see the same QP for every model at a given ``N`` (their columns are nearly
model-independent). OSQP (``rti-c-osqp``, ``rti-c-sparse``, ``sqp-c-osqp``): per ADMM iteration a
solve with the factorised KKT matrix, whose Hessian block is dense in ``U`` (``(2N)^2 / 2`` entries)
and refactorised at every new ``P`` (each QP) and ``rho`` update: ``O(N^3)`` once ``N`` is large,
with more ADMM iterations as ``N`` grows; its tail is the tail of the iteration count. DAQP
(``rti-c``, ``sqp-c``): a dense Cholesky factor of the condensed Hessian (``3N`` variables,
``O(N^3)``), the general constraint rows transformed by it (``O(N)`` rows of ``O(N^2)``), then
active-set changes, each an ``O(N^2)`` update of the working set's factor; warm-started from the
last sample's working set, most QPs need few changes (``benchmarks/rti_c.py`` prints their
distribution), so its time is mostly the fixed part and its p99 stays near its median. sqp-c pays
the whole per-QP cost once per QP (1 + SQP iterations per step: up to 5 QPs at reference steps and
torque reversals, which is why its p99 is several times its median). ``rti-c-sparse`` keeps the
states as variables (the Python RTI's QP): no condensing, a sparse KKT matrix whose factorisation
grows about linearly in ``N``, so it is the slower form at small ``N`` and the faster one once the
condensed assembly's cubic part dominates (compare the two rows at each ``N``); its generated C also
compiles in seconds where the condensed form's takes minutes at N = 40."""


if __name__ == "__main__":
    main()
