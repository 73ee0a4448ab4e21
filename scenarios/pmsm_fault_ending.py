"""Faults that end cleanly: speed faults during a ramp along the current limit, and a fuzz.

The runs and their verdicts are :mod:`icndm_mpc.campaigns.fault_ending`'s; this script is the
command line. Writes ``OUT/fault_ending.json`` and ``OUT/fault_ending.md``.

Usage: ``python scenarios/pmsm_fault_ending.py [--controllers a,b] [--fuzz-steps N]
[--out DIR] [--seed S] [--quiet]``
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

from icndm_mpc.campaigns.fault_ending import FAULT_CONTROLLERS, write_report  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controllers", default=",".join(FAULT_CONTROLLERS))
    ap.add_argument("--fuzz-steps", type=int, default=20000)
    ap.add_argument("--out", default=str(ROOT / "reports" / "pmsm_fault_ending"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    names = [c for c in args.controllers.split(",") if c]
    path = write_report(args.out, names, args.fuzz_steps, args.seed, progress=not args.quiet)
    print(path.read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
