"""The report of the ICNDM ablation (:mod:`icndm_mpc.campaigns.bench.ablation`): ``report.md``,
``results.json`` and ``budget.png`` (:func:`write_ablation_report`).

Every number is computed from the cell records; cells that did not run are listed as such.
Because a cell's seed drives its data, split and initialisation, two variants with the same
seed saw the same trajectories: differences are shown per seed (paired) next to the means.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from icndm_mpc._core.io import markdown_table
from icndm_mpc.campaigns.bench.ablation import ABLATION_SYSTEMS, VARIANTS
from icndm_mpc.campaigns.bench.summary import format_stat, summarize, write_report_files

__all__ = ["write_ablation_report"]

METRIC = "mse_200"


def _group(records: Sequence[Mapping[str, Any]]) -> dict[tuple[str, int], list[Mapping]]:
    out: dict[tuple[str, int], list[Mapping]] = {}
    for r in records:
        out.setdefault((r["variant"], int(r["budget"])), []).append(r)
    return out


def _per_seed(rs: Sequence[Mapping[str, Any]], system: str) -> dict[int, float | None]:
    return {int(r["seed"]): r.get(METRIC) for r in rs
            if r["system"] == system and r.get("status") == "ok"}


def _stat(rs: Sequence[Mapping[str, Any]], system: str) -> dict[str, Any] | None:
    ok = [{**r, "model": "x"} for r in rs if r["system"] == system and r.get("status") == "ok"]
    if not ok:
        return None
    return summarize(ok)[0].get(METRIC)


def _seeds_cell(per: Mapping[int, float | None]) -> str:
    return " / ".join(f"s{s} " + ("div." if v is None else f"{v:.3g}")
                      for s, v in sorted(per.items())) or "not run"


def _gap_share(var: Mapping[int, float | None], full: Mapping[int, float | None],
               node: Mapping[int, float | None]) -> tuple[float, int] | None:
    """Share of the ICNDM-NODE gap a variant closes over the seeds all three ran (paired):
    ``sum(full - variant) / sum(full - node)``: 1 as the NODE, 0 as the ICNDM, < 0 worse.
    A ratio of sums, not a mean of per-seed ratios, which a seed with a tiny gap would
    dominate. ``None`` without a paired seed or a gap."""
    seeds = [s for s in var if s in full and s in node
             and None not in (var[s], full[s], node[s])]
    gap = sum(full[s] - node[s] for s in seeds)
    if not seeds or abs(gap) < 1e-12:
        return None
    return sum(full[s] - var[s] for s in seeds) / gap, len(seeds)


def _gap_closed(var: Mapping[int, float | None], full: Mapping[int, float | None],
                node: Mapping[int, float | None]) -> str:
    """:func:`_gap_share` as a table cell."""
    share = _gap_share(var, full, node)
    return "-" if share is None else f"{share[0]:+.2f} ({share[1]} seeds)"


def _ablation_table(groups: Mapping[tuple[str, int], Sequence[Mapping]], system: str) -> str:
    full = _per_seed(groups.get(("full", 1), []), system)
    node = _per_seed(groups.get(("node", 1), []), system)
    rows = []
    for v in VARIANTS:
        rs = groups.get((v.name, 1), [])
        per = _per_seed(rs, system)
        train = [r.get("train_s") for r in rs if r["system"] == system and r.get("train_s")]
        rows.append([v.name, v.what, format_stat(_stat(rs, system)), _seeds_cell(per),
                     _gap_closed(per, full, node) if v.name not in ("full", "node") else "",
                     f"{np.mean(train):.0f}" if train else "-"])
    return markdown_table(["variant", "what changes", "200-step MSE", "per seed",
                           "share of the ICNDM-NODE gap closed", "train s"], rows)


def _budget_table(groups: Mapping[tuple[str, int], Sequence[Mapping]],
                  budgets: Sequence[int]) -> str:
    rows = []
    for system in ABLATION_SYSTEMS:
        for name in ("full", "node"):
            row = [system, name]
            for b in budgets:
                rs = groups.get((name, b), [])
                per = _per_seed(rs, system)
                row.append(f"{format_stat(_stat(rs, system))} [{_seeds_cell(per)}]"
                           if per else "not run")
            rows.append(row)
    return markdown_table(["system", "model", *[f"{b}x" for b in budgets]], rows)


def _budget_figure(groups: Mapping[tuple[str, int], Sequence[Mapping]],
                   budgets: Sequence[int], steps_1x: int, out: Path) -> Path | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(ABLATION_SYSTEMS), figsize=(9, 3.6))
    drawn = False
    for ax, system in zip(np.atleast_1d(axes), ABLATION_SYSTEMS, strict=True):
        for name, color in (("full", "C0"), ("node", "C1")):
            xs, means = [], []
            for b in budgets:
                per = {s: v for s, v in _per_seed(groups.get((name, b), []), system).items()
                       if v is not None}
                if not per:
                    continue
                drawn = True
                ax.scatter([b * steps_1x] * len(per), list(per.values()), color=color,
                           alpha=0.45, s=14)
                xs.append(b * steps_1x)
                means.append(float(np.mean(list(per.values()))))
            if xs:
                ax.plot(xs, means, "-o", color=color,
                        label="ICNDM" if name == "full" else "NODE")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_title(system)
        ax.set_xlabel("optimiser steps")
        ax.grid(alpha=0.3, which="both")
    np.atleast_1d(axes)[0].set_ylabel("200-step MSE (test, normalised)")
    np.atleast_1d(axes)[0].legend()
    fig.suptitle("200-step rollout MSE against the training budget (dots: seeds, line: mean)")
    fig.tight_layout()
    path = out / "budget.png"
    if drawn:
        fig.savefig(path, dpi=110)
    plt.close(fig)
    return path if drawn else None


def _coverage(records: Sequence[Mapping[str, Any]]) -> list[str]:
    ran = [r for r in records if r.get("status") == "ok"]
    reused = [r for r in ran if r.get("reused_from")]
    missing = [f"{r['variant']} {r['budget']}x {r['system']} s{r['seed']}"
               for r in records if r.get("status") != "ok"]
    lines = [f"Cells in this report: {len(ran)} of {len(records)} planned "
             f"({len(reused)} reused unchanged from `reports/paper_benchmarks` where the cell "
             "is identical: same cache key)."]
    if missing:
        lines.append("Not run (time) or failed: " + ", ".join(missing) + ".")
    return lines


def _mean(per: Mapping[int, float | None]) -> float | None:
    vals = [v for v in per.values() if v is not None]
    return float(np.mean(vals)) if vals else None


def _budget_phrase(groups: Mapping[tuple[str, int], Sequence[Mapping]], system: str, b: int,
                   at_1x: Mapping[str, Mapping[int, float | None]]) -> str:
    """``; at 3x: ICNDM a (1x on the same seeds: b), ...``: each model against its own 1x
    cells on the seeds that ran at ``b`` (partial budgets compare like with like)."""
    parts = []
    for name, label in (("full", "ICNDM"), ("node", "NODE")):
        per = {k: v for k, v in _per_seed(groups.get((name, b), []), system).items()
               if v is not None and at_1x[name].get(k) is not None}
        if per:
            parts.append(f"{label} {_mean(per):.3g} (1x on the same seeds "
                         f"{sorted(per)}: {_mean({k: at_1x[name][k] for k in per}):.3g})")
    return f"; at {b}x: " + ", ".join(parts) if parts else ""


def _reading(groups: Mapping[tuple[str, int], Sequence[Mapping]],
             budgets: Sequence[int]) -> list[str]:
    """Per system, computed from the cells: the gap, the variant that closes most of it (paired
    seeds) and the effect of the budget."""
    lines = []
    for system in ABLATION_SYSTEMS:
        full = _per_seed(groups.get(("full", 1), []), system)
        node = _per_seed(groups.get(("node", 1), []), system)
        f, n = _mean(full), _mean(node)
        if f is None or n is None:
            lines.append(f"- {system}: the full ICNDM or the NODE did not run at 1x.")
            continue
        shares = {}
        for v in VARIANTS:
            if v.name in ("full", "node"):
                continue
            per = _per_seed(groups.get((v.name, 1), []), system)
            share = _gap_share(per, full, node)
            if share is not None:
                shares[v.name] = (share[0], _mean(per), share[1])
        text = f"- {system}: ICNDM {f:.3g} against NODE {n:.3g} at 1x (mean 200-step MSE)"
        if shares:
            best = max(shares, key=lambda k: shares[k][0])
            s, m, k = shares[best]
            text += (f"; the variant that closes most of the gap is **{best}** ({m:.3g}, "
                     f"{s:+.2f} of the gap on {k} paired seeds)")
            others = [f"{name} {v[0]:+.2f}" for name, v in shares.items() if name != best]
            if others:
                text += "; the others: " + ", ".join(others)
        for b in budgets:
            if b != 1:
                text += _budget_phrase(groups, system, b, {"full": full, "node": node})
        lines.append(text + ".")
    return lines


def write_ablation_report(
    records: Sequence[Mapping[str, Any]], out_dir: str | os.PathLike, *,
    budgets: Sequence[int], train_1x: Mapping[str, Any], notes: str = "",
) -> Path:
    """Write ``report.md``, ``results.json`` and ``budget.png`` of the ablation.

    Parameters
    ----------
    records
        Cell records with ``variant`` and ``budget`` (:func:`~icndm_mpc.campaigns.bench.ablation.\
run_ablation`, or ``missing`` ones from :func:`~icndm_mpc.campaigns.bench.grid.cached_records`).
    out_dir
        Report folder.
    budgets
        The budgets of the plan (multiples of the 1x epochs).
    train_1x
        The 1x training settings (the paper grid's).
    notes
        A closing paragraph (the interpretation), written after the computed reading.

    Returns
    -------
    pathlib.Path
        ``report.md``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    groups = _group(records)
    steps_1x = int(train_1x["epochs"]) * int(train_1x["steps_per_epoch"])
    fig = _budget_figure(groups, budgets, steps_1x, out)
    lines = [
        "# ICNDM ablation on Duffing and Van der Pol", "",
        "Which part of the ICNDM costs its accuracy against the plain Neural ODE at the paper "
        "grid's budget (`reports/paper_benchmarks/`). Every variant differs from the paper "
        "grid's ICNDM in one setting; data (20 trajectories x 400 samples per seed, split "
        "60/20/20 by trajectory), architecture and budget are the paper grid's "
        f"({train_1x['epochs']} epochs x {train_1x['steps_per_epoch']} steps = {steps_1x} "
        f"optimiser steps, batch {train_1x['batch_size']}, window {train_1x['window']}, lr "
        f"{train_1x['lr']} cosine to {train_1x['lr_min']}). Metric: 200-step open-loop "
        "rollout MSE on the **test** split, states normalised by the training split; mean +- "
        "sample std over seeds and each seed's value (the seed drives data, split and "
        "initialisation, so the same seed is a paired comparison). `share of the gap closed`: "
        "over the seeds that the variant, the ICNDM and the NODE all ran, sum(ICNDM - variant) "
        "/ sum(ICNDM - NODE): 1 is as good as the NODE, 0 no change, negative worse. With three "
        "seeds and a seed spread as large as the differences, only shares near 1 or far below "
        "0 are clear. `train s`: wall-clock on a shared machine whose load varied, not a cost "
        "comparison. Nothing was tuned on the test split.", "",
        *_coverage(records), "",
    ]
    for system in ABLATION_SYSTEMS:
        lines += [f"## {system}: ablation at 1x", "", _ablation_table(groups, system), ""]
    lines += ["## Budget: the ICNDM and the NODE at 1x, 3x and 10x the steps", "",
              "The epochs are multiplied (the cosine schedule stretches with them); cells that "
              "did not run in the time available are marked.", "",
              _budget_table(groups, budgets), ""]
    if fig:
        lines += [f"![200-step MSE against budget]({fig.name})", ""]
    lines += ["## Reading (computed from the cells)", "", *_reading(groups, budgets), ""]
    if notes:
        lines += ["## Where the loss comes from", "", notes, ""]
    lines += ["Regenerate: `python scenarios/paper_ablation.py` (cells cached in `cells/`, a "
              "rerun resumes; `--render` writes the report from the cache; `--scheduler "
              "tcp://HOST:PORT` runs the cells on a Dask cluster).", ""]
    return write_report_files(out, lines, {"budgets": list(budgets), "train_1x": dict(train_1x),
                                           "cells": [dict(r) for r in records]})
