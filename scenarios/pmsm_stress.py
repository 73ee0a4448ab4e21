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
against its glitch-free run; its own profile, so ``--duration`` does not apply) runs by default
and with ``--cases``; ``--quick`` leaves it out unless ``--cases`` names it.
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

GLITCH = "speed-glitch"

DEFAULT_DURATION = 0.04
QUICK_DURATION = 0.016


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cases", default=None,
                   help=f"comma-separated subset of {','.join([*CASES, GLITCH])}")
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
        names = [*CASES, GLITCH]
        default = list(CASES) if args.quick else names
        cases = select_names(args.cases, default, "cases", names)
        glitch = Path(args.out) / "speed_glitch.md"
        glitch.unlink(missing_ok=True)  # a report never shows an earlier run's table
        if GLITCH in cases:
            Path(args.out).mkdir(parents=True, exist_ok=True)
            write_glitch_report(args.out, seed=args.seed, progress=not args.quiet)
        stress = [c for c in cases if c != GLITCH]
        if not stress:  # the other cases' stored runs, re-rendered with the new table
            report = render(args.out) if (Path(args.out) / "metrics.json").is_file() else glitch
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
