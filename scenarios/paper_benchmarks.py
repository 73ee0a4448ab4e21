"""Reproduce the seed paper's benchmark: 5 systems x 6 models x seeds, one training budget.

Usage::

    python scenarios/paper_benchmarks.py --quick            # ~10 min on 2 cores, 1 seed
    python scenarios/paper_benchmarks.py                    # full grid, sized for 90 min
    python scenarios/paper_benchmarks.py --scheduler tcp://HOST:8786   # on a Dask cluster

The same as ``icndm-mpc bench paper``. Systems: Duffing (hardening spring), Duffing (chaotic
double well), Van der Pol, switching Lorenz, PMSM; models: ICNDM and the five baselines of
``icndm_mpc.nn.baselines``. Finished cells are cached under ``OUT/cells``; rerunning resumes.

A contracting model cannot represent a limit cycle (Van der Pol) or chaos (chaotic Duffing,
Lorenz) at constant input: all its trajectories for one input converge to one. The report says so
next to those systems and shows what the ICNDM's prior costs there.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from icndm_mpc.campaigns.bench import run_paper

__all__ = ["main"]

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    """Parse the arguments, run (or resume) the grid, print the report's path."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="the 10-minute configuration (1 seed)")
    p.add_argument("--scheduler", default=None, help="Dask scheduler address tcp://HOST:PORT")
    p.add_argument("--workers", type=int, default=2, help="local worker processes (default 2)")
    p.add_argument(
        "--out", default=None, help="report folder (default reports/paper_benchmarks[_quick])"
    )
    args = p.parse_args(argv)
    out = args.out or ROOT / "reports" / (
        "paper_benchmarks_quick" if args.quick else "paper_benchmarks"
    )
    path = run_paper(out, quick=args.quick, scheduler=args.scheduler, n_workers=args.workers)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
