"""The report of a grid: ``report.md`` (budget, tables, per-system notes), ``results.json`` and
the figures (:func:`write_report`).

Note on the contraction prior: a model that is contracting for every constant input has a unique,
globally attracting trajectory for each input, so it cannot represent a limit cycle (Van der Pol
at constant input) or chaos (the chaotic Duffing, the switching Lorenz). The report states this
next to the numbers of those systems; the benchmark measures what the prior costs there.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from icndm_mpc._core.io import markdown_table, write_json
from icndm_mpc.campaigns.bench.figures import figures
from icndm_mpc.campaigns.bench.spec import BenchConfig, train_budget
from icndm_mpc.campaigns.bench.summary import (
    format_stat,
    metric_names,
    summarize,
    write_report_files,
)

__all__ = ["HIDDEN_TIME_DEPENDENCE", "NON_CONTRACTING_SYSTEMS", "PAPER_TABLE1", "write_report"]

#: The seed paper's Table 1 (200-step rollout MSE), quoted for comparison in reports.
PAPER_TABLE1: dict[str, dict[str, float]] = {
    "duffing": {"icndm": 1.02e-3, "node": 1.89e-1},
    "vanderpol": {"icndm": 1.89e-3, "node": 3.45e-1},
}

#: Plants whose vector field depends on something that is not in ``(x, u)``: no ``f(x, u)``
#: model sees it, so long rollouts of every model lose track of it.
HIDDEN_TIME_DEPENDENCE: dict[str, str] = {
    "duffing_chaotic": "the forcing gamma cos(omega t) is a function of absolute time, not an "
    "input",
    "lorenz": "the parameter regime switches on a random schedule that is not an input",
}

#: Systems whose behaviour at constant input is not a single attracting trajectory.
NON_CONTRACTING_SYSTEMS: dict[str, str] = {
    "vanderpol": "a stable limit cycle",
    "duffing_chaotic": "chaos (forced double well)",
    "lorenz": "chaos (switching Lorenz attractor)",
}


def _method(config: BenchConfig) -> list[str]:
    """The opening paragraph: what is measured, on what, over which seeds."""
    return [
        "Open-loop prediction error on the **test** split (trajectories never seen in training "
        "or validation), on states normalised by the training split's mean and std "
        "(`icndm_mpc.training.evaluate`). `mse_H`: mean squared error over every predicted "
        "sample of H-step rollouts started from the measured state, over consecutive "
        "non-overlapping windows, with the recorded (zero-order-held) inputs; `mse_1step`: the "
        "same for one step. Mean +- sample std over seeds "
        f"{list(config.seeds)}; the seed drives the data, the split, the initialisation, the "
        "training windows and the input noise. The kept checkpoint is the epoch with the lowest "
        "validation rollout error; nothing was tuned on the test split.",
    ]


def _budget_lines(
    config: BenchConfig,
    budget: Mapping[str, Any],
    records: Sequence[Mapping[str, Any]],
    runs: Sequence[Mapping[str, Any]],
) -> list[str]:
    """The budget section: training settings, data, architectures, cost, run history."""
    steps = budget.get("epochs", 0) * budget.get("steps_per_epoch", 0)
    lines = [
        "## Budget (identical for every model)",
        "",
        f"- training per cell: {budget.get('epochs')} epochs x {budget.get('steps_per_epoch')} "
        f"AdamW steps = {steps} steps of {budget.get('batch_size')} windows x "
        f"{budget.get('window')} samples, lr {budget.get('lr')} cosine to "
        f"{budget.get('lr_min')}; the same `TrainConfig` for all models, the ICNDM alone adds "
        "its contraction and input-Jacobian losses (the baselines have none)",
        f"- full `TrainConfig`: `{json.dumps(budget, sort_keys=True)}`",
    ]
    for s in config.systems:
        d = config.data_for(s)
        lines.append(
            f"- data `{s}`: {d.n_trajectories} trajectories x {d.n_steps} steps, split "
            f"{d.fractions} (train/val/test) by trajectory"
        )
    lines.append(
        f"- architectures: `{json.dumps(config.model_hparams, sort_keys=True)}` "
        "(each class's defaults otherwise; parameter counts in the table)"
    )
    cpu = [r["cpu_s"] for r in records if r.get("cpu_s") is not None]
    if cpu:
        lines.append(
            f"- cost: {sum(cpu):.0f} CPU core-s over {len(cpu)} cells (mean {np.mean(cpu):.1f} s, "
            f"max {max(cpu):.1f} s per cell, one thread each), i.e. about "
            f"{sum(cpu) / 120:.1f} min on 2 free cores"
        )
    for i, run in enumerate(runs, 1):
        lines.append(
            f"- run {i}: wall {run.get('wall_s', 0):.0f} s, {run.get('computed')} cells computed, "
            f"{run.get('reused')} reused from the cache ({run.get('where', '?')})"
        )
    return lines


def _results_table(summary: Sequence[Mapping[str, Any]], metrics: Sequence[str]) -> str:
    """One row per (system, model): parameters, metrics, training and CPU time, failures."""
    rows = []
    for row in summary:
        train = f"{row['train_s']:.1f}" if row["train_s"] is not None else "-"
        cpu = f"{row['cpu_s']:.1f}" if row["cpu_s"] is not None else "-"
        rows.append([row["system"], row["model"], row["n_params"] or "-",
                     *[format_stat(row.get(m)) for m in metrics],
                     train, cpu, f"{row['n_failed']}/{row['n_seeds']}"])
    header = ["system", "model", "params", *metrics, "train s", "cpu s/cell", "failed"]
    return markdown_table(header, rows)


def _noise_section(summary: Sequence[Mapping[str, Any]], config: BenchConfig) -> list[str]:
    """The input-noise sweep: mean rollout MSE per noise level (empty without levels)."""
    sigmas = [repr(float(s)) for s in config.noise_sigmas]
    if not sigmas:
        return []
    rows = []
    for row in summary:
        vals = []
        for s in sigmas:
            st = row["noise"].get(s)
            vals.append(
                "-" if not st else "diverged" if st["mean"] is None else f"{st['mean']:.3g}"
            )
        rows.append([row["system"], row["model"], *vals])
    header = ["system", "model", *[f"sigma_u={s}" for s in sigmas]]
    return [
        "",
        f"## Input-noise sweep ({config.noise_horizon}-step rollout MSE, mean over seeds)",
        "",
        "Zero-mean Gaussian noise of std `sigma_u` x (training input std, per channel) is "
        "added to the model's inputs; the truth is the recorded trajectory (clean inputs).",
        "",
        markdown_table(header, rows),
    ]


def _ranking(rows: Mapping[str, Mapping[str, Any]], metric: str) -> tuple[list[str], list[str]]:
    """Models ordered by mean ``metric``, and those not ranked (failed or diverged seeds)."""
    ranked, unranked = [], []
    for m, row in rows.items():
        stat = row.get(metric)
        bad = not stat or stat["mean"] is None or stat["n_diverged"] or row["n_failed"]
        (unranked if bad else ranked).append(m)
    ranked.sort(key=lambda m: rows[m][metric]["mean"])
    return ranked, unranked


def _system_lines(system: str, rows: Mapping[str, Mapping[str, Any]], main: str) -> list[str]:
    """The ranking of one system, whether the ICNDM wins, and the notes that apply to it."""
    ranked, unranked = _ranking(rows, main)
    text = f"- **{system}**: "
    if ranked:
        text += "ranking " + " < ".join(f"`{m}`" for m in ranked) + "."
    if unranked:
        text += " Diverged or failed in some seed (not ranked): " + ", ".join(
            f"`{m}`" for m in unranked
        ) + "."
    lines = [text]
    if "icndm" in ranked:
        beaten = ranked[ranked.index("icndm") + 1 :] + unranked
        lines.append(
            f"  ICNDM {'wins' if ranked[0] == 'icndm' else 'does not win'}"
            + (f" (best: `{ranked[0]}`)" if ranked[0] != "icndm" else "")
            + "; it beats "
            + (", ".join(f"`{m}`" for m in beaten) or "none")
            + "."
        )
    if system in NON_CONTRACTING_SYSTEMS:
        lines.append(
            f"  Note: at constant input this system has {NON_CONTRACTING_SYSTEMS[system]}. A "
            "model that is contracting for every constant input has one globally attracting "
            "trajectory per input, so it *cannot* represent this behaviour: part of the "
            "ICNDM's error here is the price of its prior (compare it with the unconstrained "
            "baselines)."
        )
    if system in HIDDEN_TIME_DEPENDENCE:
        lines.append(
            f"  Note: {HIDDEN_TIME_DEPENDENCE[system]}; every model here is `f(x, u)`, so none "
            "can follow it over a long rollout."
        )
    if system in PAPER_TABLE1:
        ref = ", ".join(f"{m} {v:.3g}" for m, v in PAPER_TABLE1[system].items())
        ours = ", ".join(
            f"{m} {format_stat(rows[m].get('mse_200'))}" for m in PAPER_TABLE1[system] if m in rows
        )
        lines.append(f"  Seed paper, Table 1 (200-step MSE): {ref}; here: {ours or '-'}.")
    return lines


def _closing(records: Sequence[Mapping[str, Any]], figs: Sequence[Path], notes: str) -> list[str]:
    """Failed cells, figures and the caller's notes (each only when there is one)."""
    lines: list[str] = []
    failed = [r for r in records if r.get("status") != "ok"]
    if failed:
        lines += ["", "## Failed cells", ""]
        lines += [
            f"- {r['system']} / {r['model']} / seed {r['seed']}: `{r.get('error')}`" for r in failed
        ]
    if figs:
        lines += ["", "## Figures", ""]
        lines += [f"![{f.stem}]({f.name})" for f in figs]
    if notes:
        lines += ["", notes.strip()]
    return lines


def write_report(
    records: Sequence[Mapping[str, Any]],
    config: BenchConfig,
    out_dir: str | os.PathLike,
    *,
    runs: Sequence[Mapping[str, Any]] = (),
    notes: str = "",
) -> Path:
    """Write ``report.md``, ``results.json`` and the figures of a grid; return ``report.md``.

    Parameters
    ----------
    records
        The cell records of :func:`~icndm_mpc.campaigns.bench.run_grid`.
    config
        The grid that made them (stored in ``results.json``).
    out_dir
        Report folder.
    runs
        One entry per invocation that built the grid (``wall_s``, ``computed``, ``reused``,
        ``where``), so that a resumed grid still states what its cells cost.
    notes
        Markdown appended to the report (setup, machine).

    Returns
    -------
    pathlib.Path
        ``report.md``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    summary = summarize(records)
    budget = train_budget(config.train)
    lean = [{k: v for k, v in r.items() if k != "traceback"} for r in records]
    results = {"config": config.to_json(), "train_config": budget, "cells": lean,
               "summary": summary, "runs": list(runs)}
    write_json(out / "results.json", results, indent=1, sort_keys=True)
    figs = figures(records, summary, config, out)
    ok = [r for r in records if r.get("status") == "ok"]
    metrics = metric_names(ok) or ["mse_1step", *[f"mse_{h}" for h in config.horizons]]
    main = f"mse_{config.horizons[0]}"
    lines = [f"# Benchmark: {config.name}", "", *_method(config), ""]
    lines += _budget_lines(config, budget, records, runs)
    lines += ["", "## Results", "", _results_table(summary, metrics)]
    lines += _noise_section(summary, config)
    lines += ["", f"## Per system ({main})", ""]
    for s in config.systems:
        rows = {r["model"]: r for r in summary if r["system"] == s}
        lines += _system_lines(s, rows, main)
    lines += _closing(records, figs, notes)
    return write_report_files(out, lines)
