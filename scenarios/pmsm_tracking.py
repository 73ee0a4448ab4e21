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

#: The loop data of the ICNDM's closed-loop calibration: (controller, runs, seed, file stem),
#: and the held-out runs beside them.
_LOOPS = (("icndm-rti-py", 400, 100, "rti_py"), ("icndm-rti", 300, 200, "rti"),
          ("icndm-nmpc", 20, 300, "nmpc"))
_HELD = (("icndm-rti-py", 30, 7, "rti_py"), ("icndm-rti", 30, 8, "rti"),
         ("icndm-nmpc", 10, 9, "nmpc"))
_DATA = "icndm-mpc simulate pmsm --trajectories 24 --steps 4000 --seed 0 --out out/pmsm.npz"
_CAL = "icndm-mpc simulate pmsm --trajectories 96 --steps 4000 --seed 1 --out out/pmsm_cal.npz"
_SMALL = "icndm-mpc simulate pmsm --trajectories 5 --steps 4000 --seed 0 --out out/pmsm_small.npz"
_OPEN = ("icndm-mpc calibrate models/pmsm_icndm out/pmsm_cal.npz --eps 0.001 --delta 0.01 "
         f"--stride 10 --steps 11 --write --data-command '{_CAL}'")


def _loop(stem: str, controller: str, runs: int, seed: int) -> str:
    return (f"python -m icndm_mpc.campaigns.loop_data --model models/pmsm_icndm --controller "
            f"{controller} --runs {runs} --steps 400 --seed {seed} --out out/pmsm_{stem}.npz")


#: The commands that regenerate the shipped PMSM models (also recorded in their cards and
#: configs), in order: the data behind the motor's inverter reaching i_max and n_max; the
#: training; the ICNDM's open-loop bound (kept under its own key, and the tube the loop data
#: run with); its controllers' closed-loop transients and held-out runs; the calibration on both;
#: the test split's maximum (the stress campaign's ``fixed`` tube); the scarce-data twins.
RETRAIN_COMMANDS = (
    _DATA,
    "icndm-mpc train out/pmsm.npz --model icndm --out models/pmsm_icndm "
    "--config models/pmsm_icndm.toml",
    "icndm-mpc train out/pmsm.npz --model node --out models/pmsm_node "
    "--config models/pmsm_node.toml",
    _CAL,
    f"{_OPEN} --key model_error_bound_open_loop",
    _OPEN,
    *(_loop(f"loop_{stem}", c, r, s) for c, r, s, stem in _LOOPS),
    *(_loop(f"loop_held_{stem}", c, r, s) for c, r, s, stem in _HELD),
    f"{_OPEN} --closed-loop "
    + ",".join(f"out/pmsm_loop_{stem}.npz" for *_, stem in _LOOPS) + " --loop-stride 5 "
    "--held-out " + ",".join(f"out/pmsm_loop_held_{stem}.npz" for *_, stem in _HELD),
    "python -m icndm_mpc.control.tube models/pmsm_icndm out/pmsm.npz --split test --write "
    f"--data-command '{_DATA}' --key model_error_bound_test_max",
    _SMALL,
    "icndm-mpc train out/pmsm_small.npz --model icndm --out models/pmsm_icndm_small "
    "--config models/pmsm_icndm_small.toml",
    "icndm-mpc train out/pmsm_small.npz --model node --out models/pmsm_node_small "
    "--config models/pmsm_node_small.toml",
    "python -m icndm_mpc.control.tube models/pmsm_icndm_small out/pmsm_small.npz --split test "
    f"--write --data-command '{_SMALL}'",
)


def _argv(command: str) -> list[str]:
    """A command line of :data:`RETRAIN_COMMANDS` as this interpreter's argv."""
    import shlex

    argv = shlex.split(command)
    if argv[0] == "icndm-mpc":
        return [sys.executable, "-m", "icndm_mpc.cli", *argv[1:]]
    if argv[:2] == ["python", "-m"]:
        return [sys.executable, *argv[1:]]
    raise ValueError(f"expected an icndm-mpc or python -m command, got {command!r}")


def retrain() -> None:
    """Regenerate the shipped PMSM models (:data:`RETRAIN_COMMANDS`: trained, calibrated in
    open and closed loop, the scarce-data twins)."""
    import subprocess

    for cmd in RETRAIN_COMMANDS:
        print("+", cmd, flush=True)
        subprocess.run(_argv(cmd), cwd=ROOT, check=True)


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
