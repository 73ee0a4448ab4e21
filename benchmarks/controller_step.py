"""Per-step compute time of the PMSM current controllers on one closed-loop run (design.md 10).

Every controller runs the same closed loop: the saturating truth plant (``PMSMTruth``) at
nominal speed (3000 rpm) with the one-step computation delay and 0.5 A sensor noise, tracking
five current steps of 200 samples each (field-weakening points included). For each controller
(NMPC with ipopt, NMPC with sqpmethod, the SQP/OSQP RTI, and the PI) and each horizon N, the
script prints the wall-clock time per ``step`` (``Action.compute_time_s``): median, p90, p99,
max, and the median's ratio to the 100 us sample period; for the RTI also where the time goes:
the QP data (one batched ``FJ.map(N)`` + QP assembly, generated C), OSQP (update + solve) and
the rest (Python: checks, delay prediction, disturbance estimate, warm-start shift).

The prediction model defaults to the nominal physics model; ``--model PATH`` takes a trained
ICNDM (checkpoint folder, or a file written by ``PredictionModel.save``), ``--random-icndm`` a
random-weight ICNDM of the PMSM size (2x32 tanh field) to time an MLP-sized model.

Usage: ``python benchmarks/controller_step.py [--horizons 5 10 20] [--steps 1000]
[--model PATH | --random-icndm] [--linearization-points 0 1 2] [--no-nmpc] [--json FILE]``.
Times depend on the machine and on its load: the script prints the load average with the table.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from icndm_mpc.control.base import load_settings
from icndm_mpc.control.mpc import NMPC, NMPCSettings
from icndm_mpc.control.rti import RTIController, RTISettings
from icndm_mpc.export import to_casadi
from icndm_mpc.sim import SimSettings, closed_loop
from icndm_mpc.systems.pmsm import PMSMNominal, PMSMParams, PMSMTruth

__all__ = ["main", "reference_profile"]

ROOT = Path(__file__).resolve().parents[1]
TS = 1e-4
#: current steps (A): feasible points and field-weakening points at 3000 rpm
STEPS = [(-50.0, 100.0), (-100.0, 200.0), (0.0, -150.0), (-150.0, 100.0), (-30.0, 50.0)]


def reference_profile(steps: int) -> tuple[np.ndarray, np.ndarray]:
    """References (T, 2) cycling through :data:`STEPS` every 200 samples; speed (T,)."""
    k = (np.arange(steps) // 200) % len(STEPS)
    refs = np.array(STEPS)[k]
    return refs, np.full(steps, PMSMParams().omega_e_nom)


def _model(args: argparse.Namespace) -> tuple[Any, str]:
    if args.model:
        path = Path(args.model)
        if path.is_file():
            from icndm_mpc.export import load_prediction_model

            return load_prediction_model(path), f"exported model {path}"
        from icndm_mpc.training import load_model

        return to_casadi(load_model(path).double()), f"ICNDM checkpoint {path}"
    if args.random_icndm:
        import torch

        from icndm_mpc.nn import ICNDM

        torch.manual_seed(0)
        norm = {"x_mean": np.zeros(2), "x_std": np.array([120.0, 150.0]),
                "u_mean": np.zeros(3), "u_std": np.array([60.0, 60.0, 600.0]),
                "dx_scale": np.array([2.0e5, 1.0e5])}
        net = ICNDM(2, 3, norm, hidden=(32, 32)).double().eval()
        return to_casadi(net, n_exogenous=1), "random-weight ICNDM (2x32 tanh field)"
    return to_casadi(PMSMNominal()), "nominal physics model (PMSMNominal)"


def _stats(times_s: np.ndarray) -> dict[str, float]:
    us = np.asarray(times_s) * 1e6
    return {
        "median_us": float(np.median(us)),
        "p90_us": float(np.percentile(us, 90)),
        "p99_us": float(np.percentile(us, 99)),
        "max_us": float(np.max(us)),
        "ratio_to_ts": float(np.median(us) * 1e-6 / TS),
    }


def _run(ctrl: Any, steps: int) -> tuple[Any, float]:
    refs, speed = reference_profile(steps)
    sim = SimSettings(ts=TS, delay_steps=1, noise_std=0.5, seed=0, substeps=2, progress=False,
                      stop_on_error=False)
    t0 = time.perf_counter()
    res = closed_loop(PMSMTruth(), ctrl, refs, speed, sim)
    return res, time.perf_counter() - t0


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the benchmark, print the tables, return the figures."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--horizons", type=int, nargs="+", default=[5, 10, 20])
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--model", default="", help="ICNDM checkpoint folder or exported file")
    ap.add_argument("--random-icndm", action="store_true")
    ap.add_argument("--no-nmpc", action="store_true", help="skip the (slow) NMPC rows")
    ap.add_argument("--linearization-points", type=int, nargs="+", default=[0],
                    help="RTI rows for these linearization_points (0 = all N)")
    ap.add_argument("--json", default="", help="also write the figures to this file")
    args = ap.parse_args(argv)
    warnings.simplefilter("ignore", RuntimeWarning)  # plant: |v| = 0 on the first sample

    model, what = _model(args)
    motor = PMSMTruth()
    u_max, i_max = motor.u_max, motor.i_max
    nmpc_base = load_settings(NMPCSettings, ROOT / "controllers" / "nmpc.toml")
    rti_base = load_settings(RTISettings, ROOT / "controllers" / "rti.toml")
    codegen = tempfile.mkdtemp(prefix="icndm_rti_")
    rows: list[dict[str, Any]] = []

    def record(name: str, n: int | None, res: Any, wall: float, extra: dict | None = None):
        err = res.i_true[1:] - res.i_ref
        row = {"controller": name, "N": n, **_stats(res.compute_time_s),
               "iterations_mean": float(np.mean(res.iterations)),
               "fallbacks": int(np.sum(res.status == "fallback")),
               "rmse_A": float(np.sqrt(np.mean(err**2))), "steps": int(res.n_steps),
               "error": res.error, "run_s": wall, **(extra or {})}
        rows.append(row)
        print(f"  done {name:16s} N={'-' if n is None else n:<4} "
              f"median {row['median_us']:9.1f} us", flush=True)

    print(f"model: {what}; {args.steps} samples; load average {os.getloadavg()}")
    for n in args.horizons:
        if not args.no_nmpc:
            for solver in ("ipopt", "sqpmethod"):
                s = NMPCSettings(**{**_fields(nmpc_base), "horizon": n, "solver": solver})
                ctrl = NMPC(model, s, u_max, i_max)
                res, wall = _run(ctrl, args.steps)
                record(f"nmpc-{solver}", n, res, wall)
        for k in args.linearization_points:
            if k > n:
                continue
            s = RTISettings(**{**_fields(rti_base), "horizon": n, "codegen_dir": codegen,
                               "linearization_points": k})
            ctrl = RTIController(model, s, u_max, i_max)
            res, wall = _run(ctrl, args.steps)
            m = res.n_steps
            lin = np.array(list(ctrl.timings["linearize"])[:m])
            qp = np.array(list(ctrl.timings["qp"])[:m])
            rest = res.compute_time_s - lin - qp
            record("rti" if k == 0 else f"rti-K{k}", n, res, wall, {
                "qp_data_median_us": float(np.median(lin) * 1e6),
                "osqp_median_us": float(np.median(qp) * 1e6),
                "python_rest_median_us": float(np.median(rest) * 1e6),
                "qp_max_iter": int(np.sum(np.array(list(ctrl.qp_status)[:m]) == 7)),
            })
    try:
        from icndm_mpc.control.pi import PIController, PISettings

        pi = PIController(PMSMParams(), PISettings.from_toml(ROOT / "controllers" / "pi.toml"))
        res, wall = _run(pi, args.steps)
        record("pi", None, res, wall)
    except ImportError as exc:  # pragma: no cover - the PI ships with the package
        print(f"PI skipped: {exc}")

    print(f"\nper-step compute time, {what}; sample period {TS * 1e6:.0f} us; "
          f"load average {tuple(round(v, 2) for v in os.getloadavg())}")
    head = (f"{'controller':16s} {'N':>3s} {'median':>9s} {'p90':>9s} {'p99':>9s} {'max':>9s}"
            f" {'med/Ts':>7s} {'iters':>7s} {'fallb':>6s} {'RMSE A':>7s}")
    print(head)
    print("-" * len(head))
    for r in rows:
        n = "-" if r["N"] is None else str(r["N"])
        print(f"{r['controller']:16s} {n:>3s} {r['median_us']:9.1f} {r['p90_us']:9.1f} "
              f"{r['p99_us']:9.1f} {r['max_us']:9.1f} {r['ratio_to_ts']:7.2f} "
              f"{r['iterations_mean']:7.1f} {r['fallbacks']:6d} {r['rmse_A']:7.2f}"
              + ("" if r["error"] is None else f"  stopped: {r['error']}"))
    print("\nRTI: where the median step goes (us)")
    print(f"{'controller':10s} {'N':>3s} {'QP data (C: FJ.map + assembly)':>31s} "
          f"{'OSQP update+solve':>18s} "
          f"{'Python rest':>12s} {'step':>8s} {'QPs at max_iter':>16s}")
    for r in rows:
        if r["controller"].startswith("rti"):
            print(f"{r['controller']:10s} {r['N']:3d} {r['qp_data_median_us']:31.1f} "
                  f"{r['osqp_median_us']:18.1f} "
                  f"{r['python_rest_median_us']:12.1f} {r['median_us']:8.1f} "
                  f"{r['qp_max_iter']:16d}")
    out = {"model": what, "steps": args.steps, "ts": TS, "rows": rows,
           "load_average": os.getloadavg()}
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n")
    return out


def _fields(settings: Any) -> dict[str, Any]:
    import dataclasses

    return {f.name: getattr(settings, f.name) for f in dataclasses.fields(settings)}


if __name__ == "__main__":
    main()
