"""The seed paper's benchmark grid: 5 systems x 6 models x seeds (:func:`paper_config`) and its
run-and-report entry point (:func:`run_paper`, ``icndm-mpc bench paper``)."""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from icndm_mpc._core.io import jsonable
from icndm_mpc.campaigns.bench.grid import make_executor, run_grid
from icndm_mpc.campaigns.bench.report import write_report
from icndm_mpc.campaigns.bench.spec import BenchConfig, DataSpec

__all__ = ["PAPER_MODELS", "PAPER_SYSTEMS", "paper_config", "run_paper"]

PAPER_SYSTEMS = ("duffing", "duffing_chaotic", "vanderpol", "lorenz", "pmsm")
PAPER_MODELS = ("icndm", "node", "ncde", "icode", "csode", "dnn")

#: The closing section of the full grid's report: what the grid shows and where the questions
#: it raises are answered (issue #16). No numbers here: they are in the tables above and in the
#: two reports it points to.
FULL_GRID_NOTES = """## What this grid shows

Every model gets one budget, sized for this machine rather than the paper's: the ranking is a
statement about this budget and these data. It raises two questions, answered elsewhere:

- On the PMSM, ICODE is the most accurate model of this grid, but the shipped PMSM model is the
  flux-form ICNDM, trained on another data set with another budget.
  [`reports/pmsm_model_choice/`](../pmsm_model_choice/report.md) compares the shipped
  architecture with ICODE, the NODE and the paper-form ICNDM on one data set (the size of the
  shipped one, behind an ideal inverter) and the shipped budget: rollout error in amperes,
  training time, certificate, cost of the exported step and the closed loop of the main
  scenario (NMPC and RTI on each model).
- On Duffing and Van der Pol the ICNDM loses to the plain NODE here, the opposite of the seed
  paper's Table 1. [`reports/paper_ablation/`](../paper_ablation/report.md) removes one ingredient
  at a time (contraction barrier, input-Jacobian penalty, encoder, contraction rate) on the
  same cells and trains both models longer, to say where the loss comes from."""


def paper_config(quick: bool = False) -> BenchConfig:
    """The seed paper's benchmark: 5 systems x 6 models, quick (10 min) or full (90 min).

    Sized for 2 free CPU cores (two cells at a time, one torch thread each) from the measured
    CPU time per optimiser step (about 0.05 s for the baselines, 0.13 s for the ICNDM with its
    contraction loss, batch 64 x 20 samples). The quick grid (one seed, 200 steps per cell) is a
    smoke-scale run: its numbers show the pipeline and coarse trends, not converged models. The
    full grid: three seeds, 900 steps of 30-sample windows per cell.
    """
    common = {
        "batch_size": 64,
        "lr": 5e-3,
        "lr_min": 1e-5,
        "val_horizon": 100,
        "val_windows": 16,
        "monitor_samples": 512,
        "n_contraction": 128,
        "cert_samples": 0,  # certification is not part of the benchmark (see `certify`)
    }
    if quick:
        train = {**common, "epochs": 10, "steps_per_epoch": 20, "window": 20}
        data = {s: DataSpec(10, 260) for s in PAPER_SYSTEMS}
        data["pmsm"] = DataSpec(10, 560)
        seeds: tuple[int, ...] = (0,)
    else:
        train = {**common, "epochs": 30, "steps_per_epoch": 30, "window": 30}
        data = {s: DataSpec(20, 400) for s in PAPER_SYSTEMS}
        data["pmsm"] = DataSpec(20, 600)
        seeds = (0, 1, 2)
    hparams: dict[str, dict[str, Any]] = {}
    return BenchConfig(
        name="paper benchmarks (quick)" if quick else "paper benchmarks",
        systems=PAPER_SYSTEMS,
        models=PAPER_MODELS,
        seeds=seeds,
        data=data,
        train=train,
        model_hparams=hparams,
        horizons=(200,),
        extra_horizons={"pmsm": (500,)},
        noise_sigmas=(0.0, 0.05, 0.1, 0.2, 0.5),
        noise_horizon=200,
        trace={"pmsm": ("i_q", 500)},
    )


def run_paper(
    out_dir: str | os.PathLike,
    *,
    quick: bool = False,
    scheduler: str | None = None,
    n_workers: int = 2,
    log: Callable[[str], None] | None = print,
) -> Path:
    """Run (or resume) the paper's grid and write its report; return ``report.md``."""
    config = paper_config(quick)
    t0 = time.perf_counter()
    with make_executor(scheduler, n_workers) as ex:
        records = run_grid(config, out_dir, ex, log=log)
    where = (
        f"Dask scheduler {scheduler}" if scheduler else f"local process pool, {n_workers} workers"
    )
    run = {
        "wall_s": time.perf_counter() - t0,
        "computed": sum(not r.get("cached") for r in records),
        "reused": sum(bool(r.get("cached")) for r in records),
        "where": f"{where}, {os.cpu_count()} CPU cores visible",
    }
    notes = (
        "**Quick configuration**: one seed, 200 optimiser steps per cell and a test split of two "
        "trajectories. It checks the pipeline end to end; its numbers are not converged models "
        "and carry no seed spread, so they must not be quoted as the benchmark result (that is "
        "the full configuration, `icndm-mpc bench paper --out DIR`)."
        if quick
        else FULL_GRID_NOTES
    )
    runs = [*_previous_runs(out_dir, config), run]
    return write_report(records, config, out_dir, runs=runs, notes=notes)


def _previous_runs(out_dir: str | os.PathLike, config: BenchConfig) -> list[dict[str, Any]]:
    """The run history of an earlier report of the same grid in ``out_dir`` (else empty)."""
    try:
        old = json.loads((Path(out_dir) / "results.json").read_text())
    except (OSError, ValueError):
        return []
    if old.get("config") != jsonable(config.to_json()):  # as stored: tuples are lists
        return []
    if "runs" in old:
        return list(old["runs"])
    if old.get("wall_s") is not None:  # reports written before run histories existed
        cells = old.get("cells", [])
        return [
            {
                "wall_s": old["wall_s"],
                "computed": sum(not c.get("cached") for c in cells),
                "reused": sum(bool(c.get("cached")) for c in cells),
                "where": "local process pool, 2 workers",
            }
        ]
    return []
