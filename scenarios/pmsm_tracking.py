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
``--model`` replaces the shipped ICNDM (trained on the shipped motor) of ``icndm-*``;
``--plant truth|gem|module:NAME`` the plant. The logic is
:mod:`icndm_mpc.campaigns.track`, also ``icndm-mpc track`` of an installed package; this
script adds ``--retrain`` and the checkout's report folder.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

from icndm_mpc._core.errors import run_reporting  # noqa: E402
from icndm_mpc.campaigns import track  # noqa: E402
from icndm_mpc.campaigns.registry import CONTROLLERS  # noqa: E402

__all__ = ["CONTROLLERS", "RETRAIN_COMMANDS", "main", "parse_args", "retrain"]

#: The commands that regenerate the shipped models (also recorded in their cards/configs).
RETRAIN_COMMANDS = (
    # the data the shipped models were trained on: behind an ideal inverter, the earlier reach
    "simulate pmsm --trajectories 24 --steps 4000 --seed 0 --inverter ideal --reach earlier "
    "--out out/pmsm.npz",
    "train out/pmsm.npz --model icndm --out models/pmsm_icndm --config models/pmsm_icndm.toml",
    "train out/pmsm.npz --model node --out models/pmsm_node --config models/pmsm_node.toml",
    # the ICNDM's tube and monitor: its m-step bounds on data it was not trained on (seed 1)
    "simulate pmsm --trajectories 96 --steps 4000 --seed 1 --inverter ideal --reach earlier "
    "--out out/pmsm_cal.npz",
    "calibrate models/pmsm_icndm out/pmsm_cal.npz --eps 0.001 --delta 0.01 --stride 10 "
    "--steps 11 --write --data-command 'icndm-mpc simulate pmsm --trajectories 96 --steps 4000 "
    "--seed 1 --inverter ideal --reach earlier --out out/pmsm_cal.npz'",
)


def retrain() -> None:
    """Regenerate ``models/pmsm_icndm`` (trained, certified, calibrated) and ``models/pmsm_node``
    (``icndm-mpc`` commands)."""
    import shlex
    import subprocess

    for cmd in RETRAIN_COMMANDS:
        print("+ icndm-mpc", cmd, flush=True)
        subprocess.run([sys.executable, "-m", "icndm_mpc.cli", *shlex.split(cmd)], cwd=ROOT,
                       check=True)


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    track.add_arguments(p, ROOT / "reports" / "pmsm_tracking", "retrain the shipped models first")
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    """The scenario; a refusal or an OS error is one line on stderr, exit 2."""
    return run_reporting(f"{Path(__file__).name}", _main, argv)


def _main(argv: Sequence[str] | None) -> int:
    args = parse_args(argv)
    return track.run(args, before=retrain if args.retrain else None)


if __name__ == "__main__":
    sys.exit(main())
