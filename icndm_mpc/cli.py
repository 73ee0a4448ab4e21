"""The ``icndm-mpc`` command line.

Each sub-command is a pair ``_add_NAME(subparsers)`` / ``_run_NAME(args) -> int`` registered in
:data:`COMMANDS`. Errors of the toolkit (:class:`~icndm_mpc.errors.IcndmError`) and bad arguments
end with exit code 2 and a one-line message, never a traceback.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence

from icndm_mpc.errors import IcndmError

__all__ = ["main", "build_parser"]


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2, as for toolkit errors
        self.exit(2, f"{self.prog}: error: {message}\n")


def _add_simulate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("simulate", help="simulate a true plant and write a dataset (.npz + .json)")
    p.add_argument("system", help="plant name (see `icndm-mpc simulate --list`)", nargs="?")
    p.add_argument("--trajectories", type=int, default=8, help="number of trajectories")
    p.add_argument("--steps", type=int, default=1000, help="samples per trajectory")
    p.add_argument("--seed", type=int, default=0, help="random seed")
    p.add_argument("--ts", type=float, default=None, help="sample time in s (plant default)")
    p.add_argument("--out", help="output file (.npz; metadata goes to the .json beside it)")
    p.add_argument("--list", action="store_true", help="list the plants and exit")


def _run_simulate(args: argparse.Namespace) -> int:
    from icndm_mpc.data import save_dataset, simulate_dataset
    from icndm_mpc.systems import SYSTEM_NAMES

    if args.list:
        print("\n".join(SYSTEM_NAMES))
        return 0
    if args.system is None or args.out is None:
        raise _UsageError("simulate needs SYSTEM and --out FILE.npz")
    ds = simulate_dataset(args.system, args.trajectories, args.steps, seed=args.seed, ts=args.ts)
    path = save_dataset(ds, args.out)
    print(
        f"wrote {path}: {ds.n_trajectories} trajectories x {ds.n_steps} steps, "
        f"states {ds.meta['state_names']}, inputs {ds.meta['input_names']}, ts={ds.ts:g} s"
    )
    return 0


def _add_bench(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="run a benchmark grid (system x model x seed) and report")
    p.add_argument("suite", choices=["paper"], help="the grid: `paper` (the seed paper's)")
    p.add_argument("--quick", action="store_true", help="the 10-minute configuration")
    p.add_argument("--scheduler", default=None, help="Dask scheduler tcp://HOST:PORT (default: "
                   "a local process pool)")
    p.add_argument("--workers", type=int, default=2, help="local worker processes")
    p.add_argument("--out", required=True, help="report folder (cells cached in OUT/cells)")


def _run_bench(args: argparse.Namespace) -> int:
    from icndm_mpc.bench import run_paper

    path = run_paper(args.out, quick=args.quick, scheduler=args.scheduler, n_workers=args.workers)
    print(f"wrote {path}")
    return 0


def _add_report(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("report", help="render a closed-loop report again from saved results")
    p.add_argument("result_dir", help="folder with config.json and results/ (a scenario's --out)")


def _run_report(args: argparse.Namespace) -> int:
    from icndm_mpc.report import render_report

    path = render_report(args.result_dir)
    print(f"wrote {path}")
    return 0


class _UsageError(IcndmError, ValueError):
    """A missing or contradictory command-line argument."""


#: name -> (add parser, run). Order is the order in ``--help``.
COMMANDS: dict[str, tuple[Callable, Callable[[argparse.Namespace], int]]] = {
    "simulate": (_add_simulate, _run_simulate),
    "bench": (_add_bench, _run_bench),
    "report": (_add_report, _run_report),
}


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every registered sub-command."""
    parser = _Parser(prog="icndm-mpc", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for add, _ in COMMANDS.values():
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``icndm-mpc`` console script; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    try:
        return COMMANDS[args.command][1](args)
    except IcndmError as exc:
        print(f"icndm-mpc {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except (FileNotFoundError, IsADirectoryError, PermissionError) as exc:
        print(f"icndm-mpc {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
