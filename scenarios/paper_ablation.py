"""Where the ICNDM loses on the paper's own systems: the ablation on Duffing and Van der Pol
(issue #16).

At the paper grid's budget (``reports/paper_benchmarks/``), three seeds: the full ICNDM, without
the contraction barrier (``lambda_c = 0``), without the input-Jacobian penalty (``lambda_u =
0``), without the encoder (the identity, and an affine map), ``beta`` in {0.01, 0.1, 1}, and the
NODE; then the budget study (the ICNDM and the NODE at 3x and 10x the steps). Cells run through
the grid runner (:func:`icndm_mpc.campaigns.bench.grid.run_grid`: cached in ``OUT/cells``, resumed,
on a
local pool or a Dask cluster) and reuse the paper grid's cells where a cell is identical (same
key). Stages run in the order given (``--stages``, default the issue's priority: 1x all
variants, then 3x, then 10x); ``--render`` writes the report from the cache without
computing. Writes ``report.md``, ``results.json`` and ``budget.png`` to
``reports/paper_ablation/`` (or ``--out``); ``OUT/notes.md``, where present, is the report's
closing interpretation.

Usage: ``python scenarios/paper_ablation.py [--stages "1:0,1,2;3:0,1,2;10:0,1,2"] [--render]
[--scheduler tcp://HOST:PORT] [--workers N] [--out DIR]``.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

from icndm_mpc._core.errors import ConfigError, IcndmError  # noqa: E402
from icndm_mpc.campaigns.bench.ablation import ablation_plan, run_ablation  # noqa: E402
from icndm_mpc.campaigns.bench.ablation_report import write_ablation_report  # noqa: E402
from icndm_mpc.campaigns.bench.grid import cached_records  # noqa: E402
from icndm_mpc.campaigns.bench.paper import paper_config  # noqa: E402
from icndm_mpc.campaigns.bench.spec import cells_of  # noqa: E402

DEFAULT_STAGES = "1:0,1,2;3:0,1,2;10:0,1,2"
PAPER_DIR = ROOT / "reports" / "paper_benchmarks"


def parse_stages(text: str) -> list[tuple[int, tuple[int, ...]]]:
    """``"1:0,1,2;3:0"`` -> ``[(1, (0, 1, 2)), (3, (0,))]``."""
    out = []
    try:
        for part in (p for p in text.split(";") if p.strip()):
            budget, _, seeds = part.partition(":")
            out.append((int(budget), tuple(int(s) for s in seeds.split(",") if s.strip())))
    except ValueError as exc:
        raise ConfigError(f"--stages: expected 'BUDGET:SEED,SEED;...', got {text!r}") from exc
    if not out or any(not seeds or b < 1 for b, seeds in out):
        raise ConfigError(f"--stages: expected 'BUDGET:SEED,SEED;...', got {text!r}")
    return out


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--stages", default=DEFAULT_STAGES, help="BUDGET:SEEDS;... in run order")
    p.add_argument("--render", action="store_true", help="report from the cache only")
    p.add_argument("--scheduler", default=None, help="Dask scheduler tcp://HOST:PORT")
    p.add_argument("--workers", type=int, default=1, help="local worker processes")
    p.add_argument("--out", default=str(ROOT / "reports" / "paper_ablation"))
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        stages = parse_stages(args.stages)
        plan = ablation_plan(stages)
        if args.render:
            records = [{**r, "variant": name, "budget": budget}
                       for name, budget, config in plan
                       for r in cached_records(cells_of(config), args.out, [PAPER_DIR])]
        else:
            records = run_ablation(args.out, plan, reuse_from=[PAPER_DIR],
                                   scheduler=args.scheduler, n_workers=args.workers)
        notes_file = Path(args.out) / "notes.md"
        notes = notes_file.read_text().strip() if notes_file.exists() else ""
        report = write_ablation_report(
            records, args.out, budgets=sorted({b for b, _ in stages}),
            train_1x=paper_config(False).train, notes=notes)
    except IcndmError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"report: {report}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
