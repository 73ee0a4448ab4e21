"""PMSM stress cases: where a model's behaviour outside its data reaches the controller.

Runs the cases of :mod:`icndm_mpc.campaigns.stress` (sensor glitches, a stuck sensor, speed beyond
the
training data, models trained on scarce data, a long horizon, references on the current limit)
for ``icndm-nmpc``, ``icndm-rti``, ``node-nmpc``, ``nominal-nmpc``, ``oracle-nmpc`` (and ``pi``
where it applies), and writes ``report.md``, one figure per case and ``metrics.json``
(``{"cases": {CASE: {CONTROLLER: {...}}}}``) to ``reports/pmsm_stress/`` (or ``--out``).

Usage: ``python scenarios/pmsm_stress.py [--quick] [--cases a,b] [--duration S] [--out DIR]
[--seed S] [--quiet]``. ``--quick``: 0.016 s per case (the test's variant, under 3 minutes).
``speed-glitch`` (:mod:`icndm_mpc.campaigns.speed_glitch`: the four glitches of the measured
speed for ``icndm-rti``, ``icndm-rti-py``, ``icndm-nmpc`` and the standalone C library, each
against its glitch-free run; its own profile, so ``--duration`` does not apply) and
``current-limit-tubes`` (:mod:`icndm_mpc.campaigns.stress_tubes`: the current limit under 2 A
noise and a -10 % / -20 % drift of r_s and psi_p, with the fixed, calibrated and adaptive tubes
side by side, ``tubes.md``) and ``sensor-faults`` (:mod:`icndm_mpc.campaigns.stress_sensors`:
a current sensor 1 % low with the tolerance undeclared and declared, 5 % low with the
monitor's reaction ``none`` and ``derate``, an 8 A offset undeclared and declared, and a healthy
encoder over a speed sweep, declared and not, ``sensors.md``) and ``limit-transients``
(:mod:`icndm_mpc.campaigns.stress_transients`: 90 degree steps and a torque reversal along the
current limit, nominal and with r_s and psi_p 20 % low and high, without a tube and with the
calibrated one, ``limit_transients.md``) run by default and with
``--cases``; ``--quick`` leaves them out
unless ``--cases`` names them. Their tables join the report; run alone, they replace only
their own table (the other cases' stored runs are re-rendered), and a rerun of the other
cases without them drops their earlier tables.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

from icndm_mpc._core.errors import IcndmError  # noqa: E402
from icndm_mpc.campaigns.scenario import select_names  # noqa: E402
from icndm_mpc.campaigns.speed_glitch import write_glitch_report  # noqa: E402
from icndm_mpc.campaigns.stress import CASES, run_stress  # noqa: E402
from icndm_mpc.campaigns.stress_report import render  # noqa: E402
from icndm_mpc.campaigns.stress_sensors import write_sensor_report  # noqa: E402
from icndm_mpc.campaigns.stress_transients import write_transient_report  # noqa: E402
from icndm_mpc.campaigns.stress_tubes import write_tube_report  # noqa: E402

GLITCH = "speed-glitch"
TUBES = "current-limit-tubes"
SENSORS = "sensor-faults"
TRANSIENTS = "limit-transients"
#: The separately run cases and their tables.
TABLES = ((GLITCH, "speed_glitch.md"), (TUBES, "tubes.md"), (SENSORS, "sensors.md"),
          (TRANSIENTS, "limit_transients.md"))

DEFAULT_DURATION = 0.04
QUICK_DURATION = 0.016


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", default=None,
                   help="comma-separated subset of "
                        f"{','.join([*CASES, *(name for name, _ in TABLES)])}")
    p.add_argument("--duration", type=float, default=None,
                   help=f"seconds of motor time per case (default {DEFAULT_DURATION:g}, "
                        f"--quick {QUICK_DURATION:g})")
    p.add_argument("--quick", action="store_true", help="short cases (the test's variant)")
    p.add_argument("--out", default=str(ROOT / "reports" / "pmsm_stress"), help="report folder")
    p.add_argument("--seed", type=int, default=0, help="seed (rotor angle of the glitches)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    duration = args.duration or (QUICK_DURATION if args.quick else DEFAULT_DURATION)
    command = "python scenarios/pmsm_stress.py " + " ".join(sys.argv[1:] if argv is None
                                                            else argv)
    try:
        separate = [name for name, _ in TABLES]
        names = [*CASES, *separate]
        default = list(CASES) if args.quick else names
        cases = select_names(args.cases, default, "cases", names)
        stress = [c for c in cases if c not in separate]
        out = Path(args.out)
        for name, table in TABLES:
            if name in cases or stress:  # a report never shows an earlier run's table
                (out / table).unlink(missing_ok=True)
        out.mkdir(parents=True, exist_ok=True)
        if GLITCH in cases:
            write_glitch_report(args.out, seed=args.seed, progress=not args.quiet)
        if TUBES in cases:
            write_tube_report(args.out, duration, seed=args.seed, progress=not args.quiet)
        if SENSORS in cases:
            write_sensor_report(args.out, duration, seed=args.seed, progress=not args.quiet)
        if TRANSIENTS in cases:
            write_transient_report(args.out, duration, seed=args.seed, progress=not args.quiet)
        if not stress:  # the other cases' stored runs, re-rendered with the new tables
            last = next(table for name, table in reversed(TABLES) if name in cases)
            report = render(args.out) if (out / "metrics.json").is_file() else out / last
            print(f"report: {report}")
            return 0
        run_stress(stress, duration, args.out, seed=args.seed, progress=not args.quiet,
                   command=command.strip())
        report = render(args.out)
    except IcndmError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"report: {report}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
