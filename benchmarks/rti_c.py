"""Step time of the compiled RTI (icndm_mpc.control.compiled) against the Python RTI (issue #14).

Three measurements, each printed with the load average before and after:

1. **Closed loop** (``Action.compute_time_s``): the saturating truth plant at nominal speed with
   the one-step delay and 0.5 A sensor noise, tracking the current steps of
   ``benchmarks/controller_step.py``; rows ``rti`` (the Python RTI: QP data through ctypes,
   OSQP through its Python binding), ``rti-c`` (the compiled step, sparse QP, OSQP: the
   Python RTI's iterates), ``rti-c-condensed`` (``qp_form = "condensed"``, OSQP) and
   ``rti-c-daqp`` (condensed, ``qp_solver = "daqp"``: the compiled default of
   ``controllers/rti.toml``). Rounds alternate the controllers so that load bursts spread
   over all.
2. **Recorded QPs**: the measurements, references and speeds of one Python-RTI closed loop are
   replayed into the three compiled variants (the same sequence for each); per step the C
   timers give the QP data (linearisation, assembly) and the QP solver (OSQP: update,
   factorisation, solve; DAQP: factorisation, transformation, solve) apart; the solver times
   grouped by its iterations (ADMM, or DAQP's active-set changes), with a least-squares line
   (fixed part and cost per iteration).
3. **C harness**: the standalone library (``icndm_mpc.control.compiled.standalone``) built with
   ``build.sh`` (``CFLAGS`` = ``NATIVE_CFLAGS``, the Python path's optimisation) and run for
   ``--harness-steps`` steps; its own last line is printed.

Usage: ``python benchmarks/rti_c.py [--model models/pmsm_icndm] [--steps 3000] [--rounds 3]
[--harness-steps 100000] [--json FILE]``. Timings depend on the machine and its load.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from icndm_mpc._core.resources import RESOURCES  # noqa: E402
from icndm_mpc.closedloop.sim import SimSettings, closed_loop
from icndm_mpc.control.base import load_settings
from icndm_mpc.control.compiled import CompiledRTIController
from icndm_mpc.control.compiled.standalone import (
    NATIVE_CFLAGS,
    REFERENCE_STEPS,
    motor_params,
    write_library,
)
from icndm_mpc.control.rti import RTIController
from icndm_mpc.control.settings import RTISettings
from icndm_mpc.export import to_casadi
from icndm_mpc.plants.pmsm import PMSMNominal, PMSMTruth

__all__ = ["main", "stats"]

ROOT = Path(__file__).resolve().parents[1]


#: Solver-iteration groups of the recorded samples (ADMM's are multiples of
#: ``check_termination = 5``; DAQP's active-set changes are mostly a few).
ITERATION_BINS = ((0, 2), (3, 5), (6, 10), (11, 20), (21, 35), (36, 10**6))


def stats(times_s: Any) -> dict[str, float]:
    """Median, p90, p99 and max in microseconds."""
    t = np.asarray(times_s, dtype=float) * 1e6
    return {"median_us": float(np.median(t)), "p90_us": float(np.percentile(t, 90)),
            "p99_us": float(np.percentile(t, 99)), "max_us": float(t.max())}


def _load() -> str:
    a, b, c = os.getloadavg()
    return f"load average {a:.2f} {b:.2f} {c:.2f} ({os.cpu_count()} CPUs)"


def _row(name: str, s: dict[str, float], extra: str = "") -> str:
    return (f"| {name} | {s['median_us']:.1f} | {s['p90_us']:.1f} | {s['p99_us']:.1f} | "
            f"{s['max_us']:.1f} |{extra}")


def _profile(steps: int, omega: float) -> tuple[np.ndarray, np.ndarray]:
    refs = np.array(REFERENCE_STEPS)[(np.arange(steps) // 200) % len(REFERENCE_STEPS)]
    return refs, np.full(steps, omega)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the benchmark, print its tables, return the numbers."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", default=str(RESOURCES / "models" / "pmsm_icndm"))
    ap.add_argument("--controller", default=str(RESOURCES / "controllers" / "rti.toml"))
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--harness-steps", type=int, default=100_000)
    ap.add_argument("--json", default="")
    args = ap.parse_args(argv)
    from icndm_mpc.training import load_model

    model = to_casadi(load_model(args.model).double())
    params = motor_params(args.model)
    motor = PMSMNominal(params=params)
    cache = tempfile.mkdtemp(prefix="rti_c_bench_")
    base = load_settings(RTISettings, args.controller)
    settings = RTISettings(**{**base.__dict__, "codegen_dir": cache})
    osqp_s = RTISettings(**{**settings.__dict__, "qp_solver": "osqp"})
    daqp_s = RTISettings(**{**settings.__dict__, "qp_solver": "daqp", "qp_form": "condensed"})
    ctrls = {
        "rti": RTIController(model, settings, motor.u_max, motor.i_max),
        "rti-c": CompiledRTIController(model, osqp_s, motor.u_max, motor.i_max, "sparse"),
        "rti-c-condensed": CompiledRTIController(model, osqp_s, motor.u_max, motor.i_max,
                                                 "condensed"),
        "rti-c-daqp": CompiledRTIController(model, daqp_s, motor.u_max, motor.i_max),
    }
    refs, speed = _profile(args.steps, params.omega_e_nom)
    sim = SimSettings(noise_std=0.5, seed=0, progress=False)
    out: dict[str, Any] = {"load_before": os.getloadavg(), "steps": args.steps,
                           "rounds": args.rounds}
    times: dict[str, list[float]] = {k: [] for k in ctrls}
    rmse: dict[str, float] = {}
    record = None
    print(f"closed loop, {args.rounds} x {args.steps} steps, N = {settings.horizon}; {_load()}")
    for _ in range(args.rounds):
        for name, ctrl in ctrls.items():
            res = closed_loop(PMSMTruth(params=params), ctrl, refs, speed, sim)
            times[name] += list(res.compute_time_s[50:])  # after the first transient
            e = res.i_true[: len(res.i_ref)] - res.i_ref
            rmse.setdefault(name, float(np.sqrt(np.mean(np.sum(e**2, axis=1)))))
            if name == "rti" and record is None:
                record = res
    print("| controller | median us | p90 us | p99 us | max us | RMSE of the current error A |\n"
          "| --- | --- | --- | --- | --- | --- |")
    out["closed_loop"] = {}
    for name, t in times.items():
        out["closed_loop"][name] = {**stats(t), "rmse_A": rmse[name]}
        print(_row(name, out["closed_loop"][name], f" {rmse[name]:.3f} |"))
    ratio = out["closed_loop"]["rti"]["median_us"] / out["closed_loop"]["rti-c"]["median_us"]
    out["speedup_median"] = ratio
    print(f"rti / rti-c at the median: {ratio:.2f}x; {_load()}\n")

    # Recorded QPs: one measured sequence replayed into each compiled variant.
    y, r, w = record.i_meas[:-1], record.i_ref, record.omega_e
    parts: dict[str, dict[str, list[float]]] = {}
    for _ in range(args.rounds):
        for name in ("rti-c", "rti-c-condensed", "rti-c-daqp"):
            ctrl = ctrls[name]
            ctrl.reset()
            p = parts.setdefault(name, {"qp_data": [], "solver": [], "qp": [], "iters": []})
            info = ctrl._info
            for k in range(len(r)):
                a = ctrl.step(y[k], r[k], np.array([w[k]]))
                p["qp_data"].append(info.t_qp_data)
                p["solver"].append(info.t_qp)
                p["qp"].append(info.t_qp_data + info.t_qp)
                p["iters"].append(a.iterations)
    print(f"recorded QPs ({len(r)} samples of the rti closed loop x {args.rounds}); {_load()}")
    print("| variant | part | median us | p90 us | p99 us | max us | mean iterations |\n"
          "| --- | --- | --- | --- | --- | --- | --- |")
    out["recorded"] = {}
    for name, p in parts.items():
        out["recorded"][name] = {}
        for part in ("qp_data", "solver", "qp"):
            s = stats(p[part])
            out["recorded"][name][part] = s
            print(_row(f"{name} | {part}", s, f" {np.mean(p['iters']):.1f} |"))
    # What the solver's time is made of: the same recorded samples grouped by its iterations
    # (the fixed part, update and (re)factorisation, is the intercept; the slope, one
    # iteration: ADMM's, or one active-set change of DAQP's)
    print("QP solver time by its iterations (recorded QPs)\n"
          "| variant | iterations | samples | median solver us | p99 solver us |\n"
          "| --- | --- | --- | --- | --- |")
    out["solver_by_iterations"] = {}
    for name, p in parts.items():
        it, t = np.asarray(p["iters"]), np.asarray(p["solver"]) * 1e6
        bins = []
        for lo, hi in ITERATION_BINS:
            m = (it >= lo) & (it <= hi)
            if m.any():
                bins.append({"iterations": [lo, hi], "samples": int(m.sum()),
                             "median_us": float(np.median(t[m])),
                             "p99_us": float(np.percentile(t[m], 99))})
                print(f"| {name} | {lo}-{hi} | {m.sum()} | {bins[-1]['median_us']:.1f} | "
                      f"{bins[-1]['p99_us']:.1f} |")
        slope, icept = np.polyfit(it, t, 1) if len(set(it.tolist())) > 1 else (np.nan, np.nan)
        fit = {"us_per_iteration": float(slope), "fixed_us": float(icept)}
        out["solver_by_iterations"][name] = {"bins": bins, **fit,
                                           "iterations_p99": float(np.percentile(it, 99))}
        print(f"{name}: solver ~ {icept:.1f} us + {slope:.2f} us per iteration (least "
              f"squares); iterations median {np.median(it):.0f}, p99 "
              f"{np.percentile(it, 99):.0f}")
    print(_load() + "\n")

    # The standalone C harness (the file's settings).
    lib = write_library(model, settings, Path(cache) / "standalone", params=params)
    t0 = time.perf_counter()
    subprocess.run(["sh", str(lib / "build.sh")], check=True, capture_output=True,
                   env={**os.environ, "CFLAGS": NATIVE_CFLAGS})  # as the Python path's
    build_s = time.perf_counter() - t0
    proc = subprocess.run([str(lib / "closed_loop"), str(args.harness_steps)], check=True,
                          capture_output=True, text=True)
    last = proc.stdout.strip().splitlines()[-1]
    out["harness"] = {"line": last, "build_s": build_s, "steps": args.harness_steps}
    print(f"C harness ({args.harness_steps} steps, build {build_s:.1f} s): {last}")
    out["load_after"] = os.getloadavg()
    print(_load())
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()
