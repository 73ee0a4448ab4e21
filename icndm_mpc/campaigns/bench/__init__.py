"""Benchmark grids (system x model x seed) on any ``concurrent.futures.Executor``.

A grid is a list of independent *cells*. Each cell generates its data from its seed, splits it by
trajectory, trains one model with the grid's common budget, and evaluates it on the test split:
1-step and H-step open-loop rollout MSE on states normalised by the training split, and the
rollout MSE with zero-mean Gaussian noise added to the model's inputs (the input-noise sweep).

Cells run on a local process pool by default, or on a Dask cluster through
``distributed.Client(address).get_executor()``. A cell that raises is recorded with
``status: "failed"`` and its error; the rest of the grid completes. Every finished cell is written
to ``<out>/cells/<name>.json`` keyed by a hash of its full configuration, so a rerun of an
interrupted grid only computes the missing cells.

One concept per module:

- :mod:`~icndm_mpc.campaigns.bench.spec`: :class:`BenchConfig`, :class:`DataSpec`,
:class:`CellSpec`,
  :func:`cells_of` (and the cache key)
- :mod:`~icndm_mpc.campaigns.bench.cell`: :func:`run_cell` (data, training, evaluation of one cell)
- :mod:`~icndm_mpc.campaigns.bench.grid`: :func:`run_grid`, :func:`make_executor` (cache and resume)
- :mod:`~icndm_mpc.campaigns.bench.summary`: :func:`summarize` (mean and spread over seeds)
- :mod:`~icndm_mpc.campaigns.bench.report`: :func:`write_report` (with
  :mod:`~icndm_mpc.campaigns.bench.figures`)
- :mod:`~icndm_mpc.campaigns.bench.paper`: :func:`paper_config`, :func:`run_paper` (the paper's
grid)
- :mod:`~icndm_mpc.campaigns.bench.ablation`, :mod:`~icndm_mpc.campaigns.bench.ablation_report`: the
ICNDM ablation
  on Duffing and Van der Pol (variants of the paper grid, budget study; issue #16)
- :mod:`~icndm_mpc.campaigns.bench.choice`, :mod:`~icndm_mpc.campaigns.bench.choice_report`: the
PMSM model choice
  (one data set, the shipped ICNDM's budget, rollout, certificate, export cost, closed loop)

:func:`~icndm_mpc.campaigns.bench.grid.run_cells` runs any list of cells (the model choice's
:class:`~icndm_mpc.campaigns.bench.choice.ChoiceSpec`) with the same cache; ``reuse_from`` reuses
another
grid's identical cells (same key).
"""

from __future__ import annotations

from icndm_mpc.campaigns.bench.cell import run_cell
from icndm_mpc.campaigns.bench.grid import make_executor, run_grid
from icndm_mpc.campaigns.bench.paper import PAPER_MODELS, PAPER_SYSTEMS, paper_config, run_paper
from icndm_mpc.campaigns.bench.report import (
    HIDDEN_TIME_DEPENDENCE,
    NON_CONTRACTING_SYSTEMS,
    PAPER_TABLE1,
    write_report,
)
from icndm_mpc.campaigns.bench.spec import CODE_VERSION, BenchConfig, CellSpec, DataSpec, cells_of
from icndm_mpc.campaigns.bench.summary import summarize

__all__ = [
    "CODE_VERSION",
    "DataSpec",
    "BenchConfig",
    "CellSpec",
    "cells_of",
    "run_cell",
    "run_grid",
    "make_executor",
    "summarize",
    "write_report",
    "paper_config",
    "run_paper",
    "PAPER_TABLE1",
    "PAPER_MODELS",
    "PAPER_SYSTEMS",
    "HIDDEN_TIME_DEPENDENCE",
    "NON_CONTRACTING_SYSTEMS",
]
