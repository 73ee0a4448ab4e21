"""PMSM current tracking in closed loop: the learned ICNDM in MPC against the alternatives.

Runs, on the saturating truth plant (flux-linkage model with self- and cross-saturation, inverter
voltage circle, one-step computation delay), a reference profile that covers low speed, nominal
speed with field weakening, a speed ramp, torque steps and a reference that the voltage limit
makes unreachable, for the controllers

- ``icndm-nmpc``: NMPC on the exported ICNDM (``models/pmsm_icndm``),
- ``icndm-rti``: SQP/OSQP real-time iteration on the same model,
- ``nominal-nmpc``: NMPC on the constant-inductance physics model,
- ``node-nmpc``: NMPC on the unconstrained Neural ODE (``models/pmsm_node``),
- ``pi``: PI with decoupling and anti-windup, tuned with python-control,
- ``oracle-nmpc``: NMPC on the truth plant's own model (what a perfect model gives),

each MPC with the offset-free disturbance estimator (the default) and, as ``NAME-noest``,
without it, so that model quality is not hidden by the estimator. Writes ``report.md``,
figures and ``metrics.json`` to ``reports/pmsm_tracking/`` (or ``--out``) and prints the table.

Usage: ``python scenarios/pmsm_tracking.py [--controllers a,b] [--duration S] [--out DIR]
[--noise STD] [--seed S] [--retrain] [--noest fast|all|none]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from icndm_mpc.control.base import Controller, load_settings  # noqa: E402
from icndm_mpc.control.mpc import NMPC, NMPCSettings  # noqa: E402
from icndm_mpc.control.pi import PIController, PISettings  # noqa: E402
from icndm_mpc.control.rti import RTIController, RTISettings  # noqa: E402
from icndm_mpc.errors import ConfigError, IcndmError  # noqa: E402
from icndm_mpc.export import to_casadi  # noqa: E402
from icndm_mpc.report import main_table, render_report, write_results  # noqa: E402
from icndm_mpc.sim import SimSettings, closed_loop  # noqa: E402
from icndm_mpc.systems.pmsm import PMSMNominal, PMSMParams, PMSMTruth, flux_linkage  # noqa: E402

CONTROLLERS = ("icndm-nmpc", "icndm-rti", "nominal-nmpc", "node-nmpc", "pi", "oracle-nmpc")
MODELS = {"icndm": ROOT / "models" / "pmsm_icndm", "node": ROOT / "models" / "pmsm_node"}
CONTROLLER_FILES = ROOT / "controllers"
DEFAULT_DURATION = 0.1
#: MPCs also run without the disturbance estimator by default: the fast ones (the NMPC on a
#: neural model costs ~15-40 ms per step); ``--noest all`` adds the neural NMPCs.
FAST_NOEST = ("icndm-rti", "nominal-nmpc", "oracle-nmpc")

# Reference profile: (segment, share of the duration, speed at start and end in rpm,
# current references (i_d*, i_q*) in A held for equal parts of the segment).
PROFILE = (
    ("low speed", 0.2, 500, 500, ((0, 120), (-40, 250), (0, 60))),
    ("nominal speed, field weakening", 0.2, 3000, 3000, ((-100, 100), (-120, 150), (-60, 80))),
    ("speed ramp", 0.2, 1000, 3000, ((-60, 120),)),
    ("torque steps", 0.2, 2000, 2000, ((-40, 150), (-40, -150), (-40, 180))),
    ("unreachable (voltage limit)", 0.2, 3000, 3000, ((-80, 110), (0, 250))),
)


def reference_profile(
    duration: float, ts: float, params: PMSMParams
) -> tuple[np.ndarray, np.ndarray, list[dict]]:
    """The reference currents (T, 2), electrical speed (T,) and segment table for ``duration``.

    Each segment records whether its references are reachable in steady state on the truth
    plant (``|v_ss| <= U_dc / sqrt(3)`` with ``v_ss = R i + omega J psi(i)``).
    """
    n_total = int(round(duration / ts))
    if n_total < 10 * sum(len(seg[4]) for seg in PROFILE):
        raise ConfigError(
            f"duration: expected at least {10 * sum(len(s[4]) for s in PROFILE) * ts:g} s "
            f"(10 samples per reference), got {duration:g} s"
        )
    refs, speed, segments = [], [], []
    k0 = 0
    for i, (name, share, n0, n1, currents) in enumerate(PROFILE):
        n = n_total - k0 if i == len(PROFILE) - 1 else int(round(share * n_total))
        w = params.rpm_to_omega_e(np.linspace(n0, n1, n))
        parts = np.array_split(np.arange(n), len(currents))
        r = np.empty((n, 2))
        for idx, ref in zip(parts, currents, strict=True):
            r[idx] = ref
        psi_d, psi_q = flux_linkage(r[:, 0], r[:, 1], params)
        v_ss = np.hypot(params.r_s * r[:, 0] - w * psi_q, params.r_s * r[:, 1] + w * psi_d)
        segments.append(
            {
                "name": name,
                "t0": k0 * ts,
                "t1": (k0 + n) * ts,
                "speed_rpm": [n0, n1],
                "references_A": [list(c) for c in currents],
                "max_steady_state_voltage_V": float(v_ss.max()),
                "reachable": bool(v_ss.max() <= params.u_max),
            }
        )
        refs.append(r)
        speed.append(w)
        k0 += n
    return np.concatenate(refs), np.concatenate(speed), segments


def _model(kind: str):
    from icndm_mpc.training import load_model

    return to_casadi(load_model(MODELS[kind]).double())


def build_controller(name: str, params: PMSMParams, estimator: bool = True) -> Controller:
    """A controller of :data:`CONTROLLERS` with the settings in ``controllers/*.toml``."""
    if name == "pi":
        return PIController(params, load_settings(PISettings, CONTROLLER_FILES / "pi.toml"))
    if name not in CONTROLLERS:
        raise ConfigError(f"controller: expected one of {CONTROLLERS}, got {name!r}")
    prefix, kind = name.split("-")
    model = {
        "icndm": lambda: _model("icndm"),
        "node": lambda: _model("node"),
        "nominal": lambda: to_casadi(PMSMNominal(params)),
        "oracle": lambda: to_casadi(PMSMTruth(params)),
    }[prefix]()
    if kind == "rti":
        settings = load_settings(RTISettings, CONTROLLER_FILES / "rti.toml")
        cls = RTIController
    else:
        settings = load_settings(NMPCSettings, CONTROLLER_FILES / "nmpc.toml")
        cls = NMPC
    settings = dataclasses.replace(settings, disturbance_estimator=estimator)
    return cls(model, settings, params.u_max, params.i_max)


#: The commands that regenerate the shipped models (also recorded in their cards/configs).
RETRAIN_COMMANDS = (
    "simulate pmsm --trajectories 24 --steps 4000 --seed 0 --out out/pmsm.npz",
    "train out/pmsm.npz --model icndm --out models/pmsm_icndm --config models/pmsm_icndm.toml",
    "train out/pmsm.npz --model node --out models/pmsm_node --config models/pmsm_node.toml",
)


def retrain() -> None:
    """Regenerate ``models/pmsm_icndm`` and ``models/pmsm_node`` (``icndm-mpc`` commands)."""
    import shlex
    import subprocess

    for cmd in RETRAIN_COMMANDS:
        print("+ icndm-mpc", cmd, flush=True)
        subprocess.run([sys.executable, "-m", "icndm_mpc.cli", *shlex.split(cmd)], cwd=ROOT,
                       check=True)


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--controllers", default=",".join(CONTROLLERS),
                   help=f"comma-separated subset of {','.join(CONTROLLERS)}")
    p.add_argument("--duration", type=float, default=DEFAULT_DURATION,
                   help="seconds of motor time; the reference profile is scaled to it")
    p.add_argument("--out", default=str(ROOT / "reports" / "pmsm_tracking"), help="report folder")
    p.add_argument("--noise", type=float, default=0.0, help="current-sensor noise std in A")
    p.add_argument("--seed", type=int, default=0, help="seed of the sensor noise")
    p.add_argument("--retrain", action="store_true", help="retrain the shipped models first")
    p.add_argument("--noest", choices=("fast", "all", "none"), default="fast",
                   help="which MPCs also run without the disturbance estimator "
                        f"(fast: {','.join(FAST_NOEST)})")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    names = [c.strip() for c in args.controllers.split(",") if c.strip()]
    unknown = sorted(set(names) - set(CONTROLLERS))
    if unknown or not names:
        print(f"error: --controllers: expected a subset of {','.join(CONTROLLERS)}, got {unknown}",
              file=sys.stderr)
        return 2
    try:
        if args.retrain:
            retrain()
        params = PMSMParams()
        sim = SimSettings(ts=1e-4, delay_steps=1, noise_std=args.noise, seed=args.seed,
                          progress=not args.quiet)
        refs, speed, segments = reference_profile(args.duration, sim.ts, params)
        runs = [(n, True) for n in names]
        if args.noest != "none":
            runs += [(n, False) for n in names
                     if n != "pi" and (args.noest == "all" or n in FAST_NOEST)]
        results = {}
        for name, estimator in runs:
            label = name if estimator else f"{name}-noest"
            t0 = time.perf_counter()
            ctrl = build_controller(name, params, estimator)
            sim_run = dataclasses.replace(sim, stop_on_error=False)
            print(f"[{label}] running {len(refs)} steps", flush=True)
            results[label] = closed_loop(PMSMTruth(params), ctrl, refs, speed, sim_run)
            print(f"[{label}] done in {time.perf_counter() - t0:.1f} s", flush=True)
        config = {
            "title": "PMSM current tracking on the saturating truth plant",
            "description": (
                f"{args.duration:g} s of motor time at Ts = {sim.ts:g} s "
                f"({len(refs)} steps), one-step computation delay, sensor noise std "
                f"{args.noise:g} A, seed {args.seed}. `NAME-noest`: the same MPC without the "
                "offset-free disturbance estimator."
            ),
            "duration_s": args.duration,
            "sim": sim.to_dict(),
            "motor": params.to_dict(),
            "segments": segments,
            "notes": [
                f"segment '{s['name']}': max steady-state |v| of its references "
                f"{s['max_steady_state_voltage_V']:.0f} V vs limit {params.u_max:.0f} V "
                f"({'reachable' if s['reachable'] else 'unreachable'})"
                for s in segments
            ],
        }
        out = write_results(args.out, results, config)
        report = render_report(out)
    except IcndmError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    metrics = json.loads((out / "metrics.json").read_text())
    print(main_table(metrics))
    print(f"report: {report}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
