"""The ICNDM ablation on the paper's Duffing and Van der Pol (issue #16): which part of the ICNDM
costs its accuracy against the plain Neural ODE at the paper grid's budget.

Every variant is one :class:`~icndm_mpc.campaigns.bench.spec.BenchConfig` that differs from the
paper
grid (:func:`~icndm_mpc.campaigns.bench.paper.paper_config`) in one setting only, so its cells at 1x
are
the paper grid's cells where nothing differs (same cache key: the full ICNDM and the NODE are
reused from ``reports/paper_benchmarks``):

- ``full``: the ICNDM as in the paper grid (``lambda_c = 1``, ``lambda_u = 1e-3``,
  ``beta = 0.1``, an MLP encoder);
- ``no-Lc``: ``lambda_c = 0`` (no contraction barrier; the metric is then untrained);
- ``no-Lu``: ``lambda_u = 0`` (no input-Jacobian penalty);
- ``no-enc``: no encoder, ``E_phi(u) = u`` (``encoder = "identity"``: the field sees the
  normalised input itself);
- ``affine-enc``: the encoder an affine map to ``m`` features (``encoder_hidden = []``,
  ``latent = m``): the model without an encoder up to a reparametrisation of the field's first
  (affine) layer, so it should match ``no-enc`` (a check of the two runs against each other);
- ``beta=0.01``, ``beta=1``: the contraction rate (``beta = 0.1`` is ``full``);
- ``node``: the Neural ODE.

The budget study multiplies the grid's number of epochs (30 x 30 optimiser steps at 1x) for
``full`` and ``node``; the cosine learning-rate schedule stretches with it.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from icndm_mpc._core.errors import ConfigError
from icndm_mpc.campaigns.bench.grid import make_executor, run_grid
from icndm_mpc.campaigns.bench.paper import paper_config
from icndm_mpc.campaigns.bench.spec import BenchConfig

__all__ = [
    "ABLATION_SYSTEMS",
    "BUDGET_VARIANTS",
    "VARIANTS",
    "Variant",
    "ablation_plan",
    "run_ablation",
]

ABLATION_SYSTEMS = ("duffing", "vanderpol")


@dataclass(frozen=True)
class Variant:
    """One ablation variant: a model type, training overrides and constructor overrides.

    Attributes
    ----------
    name
        Label in the report.
    model
        Key of :data:`icndm_mpc.nn.MODEL_TYPES`.
    train
        ``TrainConfig`` fields that differ from the paper grid's budget.
    hparams
        Constructor keyword arguments (architecture).
    what
        One line for the report.
    """

    name: str
    model: str
    train: Mapping[str, Any] = field(default_factory=dict)
    hparams: Mapping[str, Any] = field(default_factory=dict)
    what: str = ""


VARIANTS: tuple[Variant, ...] = (
    Variant("full", "icndm", what="the paper grid's ICNDM (lambda_c 1, lambda_u 1e-3, beta 0.1)"),
    Variant("no-Lc", "icndm", {"lambda_c": 0.0}, what="no contraction barrier (lambda_c = 0)"),
    Variant("no-Lu", "icndm", {"lambda_u": 0.0}, what="no input-Jacobian penalty (lambda_u = 0)"),
    Variant("no-enc", "icndm", {}, {"encoder": "identity"},
            what="no encoder: E_phi(u) = u (encoder = identity)"),
    Variant("affine-enc", "icndm", {}, {"encoder_hidden": [], "latent": 1},
            what="no encoder: an affine map to m = 1 feature"),
    Variant("beta=0.01", "icndm", {"beta": 0.01}, what="contraction rate beta = 0.01"),
    Variant("beta=1", "icndm", {"beta": 1.0}, what="contraction rate beta = 1"),
    Variant("node", "node", what="the Neural ODE of the paper grid"),
)

#: The variants of the budget study.
BUDGET_VARIANTS = ("full", "node")


def _variant(name: str) -> Variant:
    for v in VARIANTS:
        if v.name == name:
            return v
    raise ConfigError(f"variant: expected one of {[v.name for v in VARIANTS]}, got {name!r}")


def variant_config(variant: Variant, budget: int = 1,
                   seeds: Sequence[int] = (0, 1, 2)) -> BenchConfig:
    """The grid of one variant at ``budget`` times the paper grid's epochs.

    Parameters
    ----------
    variant
        The variant.
    budget
        Multiple of the paper grid's number of epochs (an integer >= 1).
    seeds
        The cells' seeds.

    Returns
    -------
    BenchConfig
        Duffing and Van der Pol, the paper grid's data, horizons and noise sweep.
    """
    if isinstance(budget, bool) or int(budget) != budget or int(budget) < 1:
        raise ConfigError(f"budget: expected an integer >= 1, got {budget!r}")
    paper = paper_config(False)
    train = {**paper.train, **dict(variant.train)}
    train["epochs"] = int(paper.train["epochs"]) * int(budget)
    return BenchConfig(
        name=f"ablation {variant.name} {budget}x",
        systems=ABLATION_SYSTEMS,
        models=(variant.model,),
        seeds=tuple(seeds),
        data={s: paper.data_for(s) for s in ABLATION_SYSTEMS},
        train=train,
        model_hparams={variant.model: dict(variant.hparams)} if variant.hparams else {},
        horizons=paper.horizons,
        noise_sigmas=paper.noise_sigmas,
        noise_horizon=paper.noise_horizon,
    )


def ablation_plan(stages: Sequence[tuple[int, Sequence[int]]] = ((1, (0, 1, 2)),),
                  variants: Sequence[str] | None = None) -> list[tuple[str, int, BenchConfig]]:
    """``(variant, budget, config)`` in run order.

    Parameters
    ----------
    stages
        ``(budget, seeds)`` pairs in priority order; budget 1 runs every variant, larger
        budgets only :data:`BUDGET_VARIANTS`.
    variants
        Restrict to these variant names (``None``: all that the budget runs).
    """
    plan = []
    for budget, seeds in stages:
        names = [v.name for v in VARIANTS] if budget == 1 else list(BUDGET_VARIANTS)
        for name in names:
            if variants is None or name in variants:
                v = _variant(name)
                plan.append((name, int(budget), variant_config(v, budget, seeds)))
    return plan


def run_ablation(
    out_dir: str | os.PathLike,
    plan: Sequence[tuple[str, int, BenchConfig]],
    *,
    reuse_from: Sequence[str | os.PathLike] = (),
    scheduler: str | None = None,
    n_workers: int = 1,
    log: Callable[[str], None] | None = print,
) -> list[dict[str, Any]]:
    """Run (or resume) every grid of ``plan`` into one cache; records tagged with the variant.

    Parameters
    ----------
    out_dir
        Folder; cells are cached in ``out_dir/cells``.
    plan
        From :func:`ablation_plan`.
    reuse_from
        Grid folders whose identical cells are reused (``reports/paper_benchmarks``).
    scheduler, n_workers
        As :func:`~icndm_mpc.campaigns.bench.grid.make_executor`.
    log
        Progress messages.

    Returns
    -------
    list of dict
        Cell records with ``variant`` and ``budget`` added.
    """
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    out = []
    with make_executor(scheduler, n_workers) as ex:
        for name, budget, config in plan:
            recs = run_grid(config, out_dir, ex, log=log, reuse_from=reuse_from)
            out += [{**r, "variant": name, "budget": budget} for r in recs]
    return out
