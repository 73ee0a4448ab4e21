"""PMSM current tracking in closed loop: the learned ICNDM in MPC against the alternatives.

Runs, on the saturating truth plant (flux-linkage model with self- and cross-saturation, inverter
voltage circle, one-step computation delay), a reference profile that covers low speed, nominal
speed with field weakening, a speed ramp, torque steps and a reference that the voltage limit
makes unreachable, for the controllers

- ``icndm-nmpc``: NMPC on the exported ICNDM (``models/pmsm_icndm``),
- ``icndm-rti``: SQP/OSQP real-time iteration on the same model (the whole sample as compiled
  C, ``controllers/rti.toml``'s ``backend``; ``icndm-rti-py`` is the Python reference),
- ``nominal-nmpc``: NMPC on the constant-inductance physics model,
- ``node-nmpc``: NMPC on the unconstrained Neural ODE (``models/pmsm_node``),
- ``pi``: PI with decoupling and anti-windup, tuned with python-control,
- ``oracle-nmpc``: NMPC on the truth plant's own model (what a perfect model gives),

each MPC with the offset-free disturbance estimator (the default) and, as ``NAME-noest``,
without it, so that model quality is not hidden by the estimator. Writes ``report.md``,
figures and ``metrics.json`` to ``reports/pmsm_tracking/`` (or ``--out``) and prints the table.

Usage: ``python scenarios/pmsm_tracking.py [--controllers a,b] [--duration S] [--out DIR]
[--noise STD] [--seed S] [--retrain] [--noest fast|all|none] [--motor FILE] [--model PATH]``.
``--motor`` (a motor file, ``motors/*.toml``) gives the truth plant, the limits, the nominal
model, the PI, the sample time and the delay, and scales the reference profile to the motor;
``--model`` replaces the shipped ICNDM (trained on the shipped motor) of ``icndm-*``.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

from icndm_mpc._core.errors import IcndmError, one_line, run_reporting  # noqa: E402
from icndm_mpc.campaigns.registry import (  # noqa: E402
    CONTROLLERS as KNOWN_CONTROLLERS,
)
from icndm_mpc.campaigns.registry import (  # noqa: E402
    MAIN_CONTROLLERS,
    build_controller,
    standard_model_sources,
)
from icndm_mpc.campaigns.scenario import (  # noqa: E402
    add_tracking_arguments,
    finish,
    motor_sim_settings,
    planned_runs,
    reference_profile,
    run_controllers,
    scenario_motor,
    segment_notes,
    select_controllers,
    truth_plant,
)

#: The controllers this scenario can run (built by
#: :func:`icndm_mpc.campaigns.registry.build_controller`
#: with the settings in ``controllers/*.toml`` and the shipped models in ``models/``); the default
#: run is :data:`~icndm_mpc.campaigns.registry.MAIN_CONTROLLERS`; the Python reference
#: ``icndm-rti-py``,
#: the converged ``icndm-sqp`` (``nominal-sqp``) and ``nominal-rti`` are opt-in.
CONTROLLERS = KNOWN_CONTROLLERS
DEFAULT_DURATION = 0.1
#: MPCs also run without the disturbance estimator by default: the fast ones (the NMPC on a
#: neural model costs ~15-40 ms per step); ``--noest all`` adds the neural NMPCs.
FAST_NOEST = ("icndm-rti", "nominal-nmpc", "oracle-nmpc")
#: Controllers whose model was trained on the shipped motor (another motor needs ``--model``
#: for ``icndm-*``; ``node-nmpc`` has no replacement).
SHIPPED_MODELS = ("icndm-nmpc", "icndm-rti", "node-nmpc")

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


def _delay_words(n: int) -> str:
    """``one-step computation delay`` for 1 (the report's wording), else the count."""
    return "one-step computation delay" if n == 1 else f"{n}-step computation delay"


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_tracking_arguments(p, CONTROLLERS, FAST_NOEST, DEFAULT_DURATION,
                           ROOT / "reports" / "pmsm_tracking", "retrain the shipped models first")
    p.set_defaults(controllers=",".join(MAIN_CONTROLLERS))
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    """The scenario; a refusal or an OS error is one line on stderr, exit 2."""
    return run_reporting(f"{Path(__file__).name}", _main, argv)


def _main(argv: Sequence[str] | None) -> int:
    args = parse_args(argv)
    try:
        names = select_controllers(args.controllers, CONTROLLERS)
        motor = scenario_motor(args, SHIPPED_MODELS, names)
        if args.retrain:
            retrain()
        params = motor.params
        sim = motor_sim_settings(motor, args)
        refs, speed, segments = reference_profile(args.duration, sim.ts, params)
        models = standard_model_sources(args.model)
        results = run_controllers(
            planned_runs(names, args.noest, FAST_NOEST),
            lambda name, estimator: build_controller(name, motor, estimator, known=CONTROLLERS,
                                                     models=models),
            lambda: truth_plant(motor, sim),
            refs, speed, sim,
        )
        config = {
            "title": "PMSM current tracking on the saturating truth plant",
            "description": (
                f"{args.duration:g} s of motor time at Ts = {sim.ts:g} s "
                f"({len(refs)} steps), {_delay_words(sim.delay_steps)}, sensor noise std "
                f"{args.noise:g} A, seed {args.seed}. `NAME-noest`: the same MPC without the "
                "offset-free disturbance estimator."
            ),
            "duration_s": args.duration,
            "sim": sim.to_dict(),
            "motor": params.to_dict(),
            **({} if motor.name == "default" else {"motor_file": motor.to_dict()}),
            **({} if args.model is None else {"icndm_model": str(args.model)}),
            "segments": segments,
            "notes": segment_notes(segments, params.u_max),
        }
    except (IcndmError, OSError) as exc:
        print(f"error: {one_line(exc)}", file=sys.stderr)
        return 2
    return finish(args.out, results, config)


if __name__ == "__main__":
    sys.exit(main())
