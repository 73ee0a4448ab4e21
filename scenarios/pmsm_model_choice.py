"""Which model for the PMSM: the flux-form ICNDM, ICODE, the Neural ODE and the paper-form ICNDM
on one data set and one training budget (issue #16).

The data set is the shipped one (``icndm-mpc simulate pmsm --trajectories 24 --steps 4000 --seed
0 --inverter ideal --reach earlier``, written to ``out/model_choice/pmsm.npz`` when missing),
split as ``icndm-mpc train`` splits it (split seed 0); the budget is the shipped ICNDM's
(``models/pmsm_icndm.toml``: epochs, steps, batch, window, learning-rate schedule, certificate
settings). Per candidate and seed (:mod:`icndm_mpc.campaigns.bench.choice`): rollout errors on
the test split, training time, the certificate, the exported step's cost and the main scenario's
closed loop (NMPC and RTI on the model). Cells are cached in ``OUT/cells`` and a rerun resumes;
``--render`` writes the report from the cache without computing. Writes ``report.md``,
``results.json`` and ``rollout.png`` to ``reports/pmsm_model_choice/`` (or ``--out``);
``OUT/notes.md``, where present, is the report's closing interpretation.

Usage: ``python scenarios/pmsm_model_choice.py [--seeds 0,1,2] [--models a,b]
[--duration S] [--out DIR] [--render] [--quick]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

from icndm_mpc._core.errors import IcndmError  # noqa: E402
from icndm_mpc._core.resources import RESOURCES  # noqa: E402
from icndm_mpc.campaigns.bench.choice import (  # noqa: E402
    CHOICE_MODELS,
    choice_cells,
    dataset_digest,
    run_choice_cell,
    shipped_reference,
)
from icndm_mpc.campaigns.bench.choice_report import write_choice_report  # noqa: E402
from icndm_mpc.campaigns.bench.grid import cached_records, run_cells  # noqa: E402
from icndm_mpc.campaigns.scenario import select_names  # noqa: E402

BUDGET = RESOURCES / "models" / "pmsm_icndm.toml"
DATA = "out/model_choice/pmsm.npz"
#: The data set: (trajectories, steps, seed) of the shipped models' regenerating command.
SHIPPED_DATA = (24, 4000, 0)
#: ``--quick``: a smoke run (tiny data and budget) that checks the pipeline, not a result.
QUICK = {"data": (6, 600, 0), "train": {"epochs": 1, "steps_per_epoch": 2, "val_windows": 2,
                                        "monitor_samples": 64, "cert_samples": 200,
                                        "cert_pairs": 2, "cert_horizon": 20},
         "duration": 0.012, "horizons": (20, 50)}


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", default="0,1,2", help="training seeds (comma-separated)")
    p.add_argument("--models", default=None,
                   help=f"candidates, a subset of {','.join(CHOICE_MODELS)} (default: all)")
    p.add_argument("--duration", type=float, default=0.1, help="closed loop, s of motor time")
    p.add_argument("--out", default=str(ROOT / "reports" / "pmsm_model_choice"))
    p.add_argument("--data", default=DATA, help="data set (.npz; simulated when missing)")
    p.add_argument("--render", action="store_true", help="report from the cache only")
    p.add_argument("--quick", action="store_true", help="tiny smoke configuration")
    return p.parse_args(argv)


def ensure_data(path: str, size: tuple[int, int, int]) -> str:
    """The data set at ``path`` (simulated with ``size`` when missing); its digest."""
    from icndm_mpc.data import load_dataset, save_dataset, simulate_dataset

    if not Path(path).exists():
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        n, steps, seed = size
        print(f"simulating pmsm: {n} trajectories x {steps} steps, seed {seed} -> {path}",
              flush=True)
        # the shipped models' data: behind an ideal inverter, the excitation's earlier reach
        save_dataset(simulate_dataset("pmsm", n, steps, seed=seed, inverter=None,
                                      reach="earlier"), path)
    return dataset_digest(load_dataset(path))


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        from icndm_mpc.training import load_train_config

        seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
        models = select_names(args.models, tuple(CHOICE_MODELS), "models", tuple(CHOICE_MODELS))
        train = dataclasses.asdict(load_train_config(BUDGET)[0])
        size, horizons, duration = SHIPPED_DATA, (200, 500), args.duration
        if args.quick:
            train.update(QUICK["train"])
            size, horizons, duration = QUICK["data"], QUICK["horizons"], QUICK["duration"]
        data = os.path.relpath(args.data) if Path(args.data).is_absolute() else args.data
        digest = ensure_data(data, size)
        specs = choice_cells(data, digest, train, seeds, models, duration=duration,
                             horizons=horizons)
        if args.render:
            records = cached_records(specs, args.out)
        else:
            records = run_cells(specs, args.out, name="pmsm model choice", n_workers=1,
                                cell_fn=run_choice_cell)
        reference = {} if args.quick else shipped_reference(
            data, {"models/pmsm_icndm": RESOURCES / "models" / "pmsm_icndm",
                   "models/pmsm_node": RESOURCES / "models" / "pmsm_node"}, horizons)
        meta = json.loads(Path(data).with_suffix(".json").read_text())
        info = {"file": data, "sha256": digest, "size": list(size),
                "file_sha256": meta.get("arrays", {}).get("sha256")}
        notes_file = Path(args.out) / "notes.md"
        notes = notes_file.read_text().strip() if notes_file.exists() else ""
        report = write_choice_report(records, args.out, data=info, notes=notes,
                                     budget=str(BUDGET.relative_to(ROOT)), quick=args.quick,
                                     reference=reference)
    except IcndmError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"report: {report}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
