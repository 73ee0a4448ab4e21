"""The report of the PMSM model choice (:mod:`icndm_mpc.campaigns.bench.choice`): ``report.md``,
``results.json`` and ``rollout.png`` (:func:`write_choice_report`)."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from icndm_mpc._core.io import markdown_table
from icndm_mpc.campaigns.bench.summary import write_report_files

__all__ = ["choice_summary", "write_choice_report"]

_LOOPS = ("nmpc", "rti", "nmpc-noest", "rti-noest")


def _mean_std(vals: Sequence[float | None]) -> tuple[float | None, float | None, int]:
    v = [float(x) for x in vals if x is not None]
    if not v:
        return None, None, 0
    return float(np.mean(v)), float(np.std(v, ddof=1)) if len(v) > 1 else None, len(v)


def _fmt(vals: Sequence[float | None], fmt: str = ".3g", scale: float = 1.0) -> str:
    mean, std, n = _mean_std([None if v is None else v * scale for v in vals])
    if mean is None:
        return "-"
    return f"{mean:{fmt}}" + (f" +- {std:.2g}" if std is not None else "")


def choice_summary(records: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per candidate: the seeds that ran and the mean (std) of every number of the tables."""
    out: dict[str, dict[str, Any]] = {}
    for cand in dict.fromkeys(r["candidate"] for r in records):
        rs = [r for r in records if r["candidate"] == cand]
        ok = [r for r in rs if r.get("status") == "ok"]
        row: dict[str, Any] = {"seeds_ok": [r["seed"] for r in ok],
                               "seeds_failed": [r["seed"] for r in rs
                                                if r.get("status") == "failed"],
                               "seeds_missing": [r["seed"] for r in rs
                                                 if r.get("status") == "missing"]}
        for h in sorted({h for r in ok for h in r["rollout"]}, key=int):
            row[f"mse_{h}"] = _mean_std([r["rollout"][h]["mse"] for r in ok])[:2]
            for j in range(2):
                row[f"rmse_{h}_A_{j}"] = _mean_std([r["rollout"][h]["rmse_A"][j] for r in ok])[:2]
                row[f"rmse_{h}_pct_{j}"] = _mean_std(
                    [r["rollout"][h]["rmse_pct_range"][j] for r in ok])[:2]
        row["train_s"] = _mean_std([r.get("train_s") for r in ok])[:2]
        certs = [r.get("certificate") for r in ok if r.get("certificate")]
        row["cert_passed"] = [bool(c.get("passed")) for c in certs]
        for name in ("F_us", "FJ_us"):
            row[name] = _mean_std([r["export"][name] for r in ok])[:2]
        for loop in _LOOPS:
            runs = [r["closed_loop"].get(loop) for r in ok if loop in r.get("closed_loop", {})]
            row[f"cl_{loop}_rmse_i"] = _mean_std([c.get("rmse_i") for c in runs])[:2]
            row[f"cl_{loop}_step_ms"] = _mean_std(
                [None if c.get("step_time_median_s") is None else 1e3 * c["step_time_median_s"]
                 for c in runs])[:2]
            row[f"cl_{loop}_fallbacks"] = sum(int(c.get("fallbacks") or 0) for c in runs)
        out[cand] = row
    return out


def _by_cand(records: Sequence[Mapping[str, Any]], cand: str) -> list[Mapping[str, Any]]:
    return [r for r in records if r["candidate"] == cand and r.get("status") == "ok"]


def _prediction_table(records: Sequence[Mapping[str, Any]], cands: Sequence[str],
                      h: str) -> str:
    short = min((k for r in records if r.get("status") == "ok" for k in r["rollout"]),
                key=int, default=h)
    rows = []
    for c in cands:
        ok = _by_cand(records, c)
        if not ok:
            rows.append([c, "0", *["-"] * 8])
            continue
        certs = [r["certificate"] for r in ok if r.get("certificate")]
        verdict = (f"{sum(bool(x['passed']) for x in certs)}/{len(certs)} pass (eigenvalue "
                   f"test {sum(bool(x.get('eigenvalue_passed')) for x in certs)}/{len(certs)}, "
                   f"violating {_fmt([x.get('violation_fraction') for x in certs], '.2g')}; "
                   f"pair test {sum(bool(x.get('pair_passed')) for x in certs)}/{len(certs)})"
                   if certs else "-")
        rows.append([
            c, str(len(ok)),
            f"{_fmt([r['rollout'][h]['rmse_A'][0] for r in ok])} "
            f"({_fmt([r['rollout'][h]['rmse_pct_range'][0] for r in ok], '.2f')} %)",
            f"{_fmt([r['rollout'][h]['rmse_A'][1] for r in ok])} "
            f"({_fmt([r['rollout'][h]['rmse_pct_range'][1] for r in ok], '.2f')} %)",
            _fmt([r["rollout"][h]["mse"] for r in ok]),
            _fmt([r["rollout"][short]["mse"] for r in ok if short in r["rollout"]]),
            _fmt([r.get("train_s") for r in ok], ".0f"),
            verdict,
            _fmt([r["export"]["F_us"] for r in ok], ".0f"),
            _fmt([r["export"]["FJ_us"] for r in ok], ".0f"),
        ])
    other = f"{short}-step MSE (norm.)"
    return markdown_table(
        ["model", "seeds", f"{h}-step RMSE i_d A (% range)", f"{h}-step RMSE i_q A (% range)",
         f"{h}-step MSE (norm.)", other, "train s", "certificate", "F us", "FJ us"], rows)


def _loop_table(records: Sequence[Mapping[str, Any]], cands: Sequence[str]) -> str:
    rows = []
    for c in cands:
        ok = _by_cand(records, c)
        row = [c]
        for loop in _LOOPS:
            runs = [r["closed_loop"][loop] for r in ok if loop in r.get("closed_loop", {})]
            fb = sum(int(x.get("fallbacks") or 0) for x in runs)
            err = sum(bool(x.get("error")) for x in runs)
            cell = _fmt([x.get("rmse_i") for x in runs], ".2f")
            if fb or err:
                cell += f" ({fb} fallbacks{', ' + str(err) + ' errors' if err else ''})"
            row.append(cell)
        for loop in ("nmpc", "rti"):
            runs = [r["closed_loop"][loop] for r in ok if loop in r.get("closed_loop", {})]
            row.append(_fmt([x.get("step_time_median_s") for x in runs], ".3g", 1e3))
        rows.append(row)
    return markdown_table(["model", "NMPC RMSE |i - i*| A", "RTI", "NMPC, no estimator",
                           "RTI, no estimator", "NMPC median step ms", "RTI median step ms"],
                          rows)


def _segment_table(records: Sequence[Mapping[str, Any]], cands: Sequence[str]) -> str | None:
    segs = next((list(r["closed_loop"]["nmpc-noest"]["segments_rmse_i"]) for r in records
                 if r.get("status") == "ok" and "nmpc-noest" in r.get("closed_loop", {})), None)
    if not segs:
        return None
    rows = []
    for c in cands:
        runs = [r["closed_loop"]["nmpc-noest"] for r in _by_cand(records, c)
                if "nmpc-noest" in r.get("closed_loop", {})]
        rows.append([c, *[_fmt([x["segments_rmse_i"].get(s) for x in runs], ".2f")
                          for s in segs]])
    return markdown_table(["model (NMPC, no estimator)", *segs], rows)


def _figure(records: Sequence[Mapping[str, Any]], cands: Sequence[str], out: Path) -> Path | None:
    traced = [r for c in cands for r in _by_cand(records, c)[:1] if r.get("trace")]
    if not traced:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tr0 = traced[0]["trace"]
    fig, axes = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
    t = 1e3 * np.asarray(tr0["t"])
    true = np.asarray(tr0["true"], dtype=float)
    for j, ax in enumerate(axes):
        ax.plot(t, true[:, j], "k", lw=2.0, label="truth plant")
        for r in traced:
            pred = np.asarray([[np.nan if v is None else v for v in row]
                               for row in r["trace"]["pred"]])
            ax.plot(t, pred[:, j], lw=1.0, label=f"{r['candidate']} (seed {r['seed']})")
        ax.set_ylabel(f"{tr0['states'][j]} [A]")
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, ncol=3)
    axes[-1].set_xlabel("t [ms]")
    fig.suptitle("open-loop rollout from the measured state, test trajectory 0")
    fig.tight_layout()
    path = out / "rollout.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _reference_lines(reference: Mapping[str, Any], h: str) -> list[str]:
    """The shipped checkpoints on the same test split (evaluated, not trained here)."""
    rows = []
    for name, rec in reference.items():
        e = rec.get(h) if isinstance(rec, Mapping) else None
        if not e:
            rows.append([name, str(rec.get("error", "-")), "-", "-"])
            continue
        rows.append([name, *[f"{a:.3g} ({p:.2f} %)" for a, p in zip(e["rmse_A"],
                                                                     e["rmse_pct_range"],
                                                                     strict=True)],
                     f"{e['mse']:.3g}"])
    if not rows:
        return []
    return ["The shipped checkpoints (`models/`, trained with their own configs on this data "
            "set) on the same test split, for reference (the `icndm-flux` seed-0 cell repeats "
            "the shipped ICNDM's training):", "",
            markdown_table(["shipped model", f"{h}-step RMSE i_d A (% range)",
                            f"{h}-step RMSE i_q A (% range)", f"{h}-step MSE (norm.)"], rows),
            ""]


def _reading(summary: Mapping[str, Mapping[str, Any]], h: str,
             records: Sequence[Mapping[str, Any]] = (),
             reference: Mapping[str, Any] | None = None) -> list[str]:
    """What the numbers say, computed from them (no figure is written by hand)."""
    have = {c: s[f"mse_{h}"][0] for c, s in summary.items() if s.get(f"mse_{h}", (None,))[0]
            is not None}
    if len(have) < 2:
        return ["Too few candidates ran to compare."]
    best = min(have, key=have.get)
    lines = [f"Most accurate at {h} steps (test split, mean over the seeds that ran): "
             f"**{best}** (normalised MSE {have[best]:.3g}); "
             + ", ".join(f"{c} {v:.3g} ({v / have[best]:.1f}x)" for c, v in have.items()
                         if c != best) + "."]
    shipped = (reference or {}).get("models/pmsm_icndm", {}).get(h)
    again = next((r for r in records if r.get("candidate") == "icndm-flux"
                  and r.get("seed") == 0 and r.get("status") == "ok"), None)
    if shipped and again:
        lines.append(f"- The `icndm-flux` seed-0 cell repeats the shipped ICNDM's training: its "
                     f"{h}-step MSE {again['rollout'][h]['mse']:.5g} against the shipped "
                     f"checkpoint's {shipped['mse']:.5g}.")
    for c, s in summary.items():
        if s["cert_passed"]:
            lines.append(f"- {c}: certificate passed in {sum(s['cert_passed'])} of "
                         f"{len(s['cert_passed'])} seeds.")
    for loop in _LOOPS:
        vals = {c: s[f"cl_{loop}_rmse_i"][0] for c, s in summary.items()
                if s.get(f"cl_{loop}_rmse_i", (None,))[0] is not None}
        if len(vals) > 1:
            lo, hi = min(vals.values()), max(vals.values())
            lines.append(f"- closed loop, {loop}: RMSE of |i - i*| from {lo:.2f} A to {hi:.2f} A "
                         f"over the candidates ({100 * (hi - lo) / lo:.1f} % apart).")
    return lines


def _intro(data: Mapping[str, Any], budget: str, ran: Mapping[str, list],
           quick: bool) -> list[str]:
    """The report's title and its paragraphs on data, split, budget and models."""
    n, steps, seed = data["size"]
    return [
        "# PMSM model choice: one data set, one budget", "",
        *(["**Quick configuration**: tiny data and budget; it checks the pipeline and its "
           "numbers are not results.", ""] if quick else []),
        f"Data: `icndm-mpc simulate pmsm --trajectories {n} --steps {steps} --seed {seed} "
        "--inverter ideal --reach earlier` "
        f"(`{data['file']}`, file checksum `{data.get('file_sha256', '-')}`), split by "
        "trajectory with split "
        "seed 0 as `icndm-mpc train` splits it (70/15/15 %); every number below is on the "
        "**test** split. Budget: the shipped ICNDM's training settings "
        f"(`{budget}`: epochs, steps per epoch, batch, window, learning-rate schedule) for "
        "every model; the training seed drives the initialisation and the windows. The kept "
        "checkpoint is the epoch with the lowest validation rollout error. Seeds that ran: "
        + "; ".join(f"{c} {v or 'none'}" for c, v in ran.items()) + ".", "",
        "Models: `icndm-flux` (the shipped architecture, flux form), `icode` "
        "(`xdot = f0(x) + G(x) u`, the baseline's defaults), `node` (the shipped NODE's "
        "architecture), `icndm-paper` (the ICNDM without the flux form, the paper's MLP "
        "field).", "",
    ]


def write_choice_report(
    records: Sequence[Mapping[str, Any]], out_dir: str | os.PathLike, *,
    data: Mapping[str, Any], budget: str, quick: bool = False,
    reference: Mapping[str, Any] | None = None, notes: str = "",
) -> Path:
    """Write ``report.md``, ``results.json`` and ``rollout.png`` of a model choice.

    Parameters
    ----------
    records
        Cell records (:func:`~icndm_mpc.campaigns.bench.choice.run_choice_cell`, or ``missing``).
    out_dir
        Report folder.
    data
        ``file``, ``sha256``, ``size`` (trajectories, steps, seed) of the data set.
    budget
        The training-budget file (relative to the repository).
    quick
        A smoke run: the report says its numbers are not results.
    reference
        :func:`~icndm_mpc.campaigns.bench.choice.shipped_reference` of the shipped checkpoints.
    notes
        A closing paragraph (the interpretation), after the computed reading.

    Returns
    -------
    pathlib.Path
        ``report.md``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cands = list(dict.fromkeys(r["candidate"] for r in records))
    ok = [r for r in records if r.get("status") == "ok"]
    horizons = sorted({h for r in ok for h in r["rollout"]}, key=int)
    h = horizons[-1] if horizons else "500"
    summary = choice_summary(records)
    fig = _figure(records, cands, out)
    loop = next((r["spec"]["loop"] for r in ok), {})
    ran = {c: summary[c]["seeds_ok"] for c in cands}
    lines = [
        *_intro(data, budget, ran, quick),
        "## Prediction", "",
        f"RMSE in amperes over every predicted sample of consecutive non-overlapping {h}-step "
        "rollouts from the measured state (and in % of the test split's range); normalised "
        "MSE as in the paper grid. `certificate`: `icndm-mpc certify` with the budget's "
        "settings for every model (passed seeds, mean violating fraction of the domain "
        "samples). `F us`, `FJ us`: median time of one call of the exported RK4 step and of the "
        "step with its Jacobians (CasADi virtual machine, float64, one thread, this loaded "
        "machine).", "",
        _prediction_table(records, cands, h), "",
        *_reference_lines(reference or {}, h),
        *( [f"![rollouts]({fig.name})", ""] if fig else []),
        "## Closed loop", "",
        f"The main scenario's reference profile (`scenarios/pmsm_tracking.py`) for "
        f"{loop.get('duration_s', '-')} s of motor time at Ts = {loop.get('ts', '-')} s, "
        f"{loop.get('delay_steps', '-')}-step delay, on the saturating truth plant, with the "
        "controller settings of `controllers/nmpc.toml` and `controllers/rti.toml`; the model "
        "is each candidate's export. RMSE of the current-error magnitude, mean over seeds.", "",
        _loop_table(records, cands), "",
    ]
    seg = _segment_table(records, cands)
    if seg:
        lines += ["Per segment (RMSE of |i - i*| in A, NMPC without the estimator, where model "
                  "error is not hidden):", "", seg, ""]
    lines += ["## Reading", "", *_reading(summary, h, records, reference), ""]
    if notes:
        lines += ["## Which model", "", notes, ""]
    missing = [f"{r['candidate']} s{r['seed']}" for r in records if r.get("status") != "ok"]
    if missing:
        lines += ["Cells not in this report (not run in the time available, or failed): "
                  + ", ".join(missing) + ".", ""]
    lines += ["Regenerate: `python scenarios/pmsm_model_choice.py` (cells cached in "
              "`cells/`, a rerun resumes; `--render` writes the report from the cache).", ""]
    return write_report_files(out, lines, {
        "data": dict(data), "budget": budget, "quick": quick, "summary": summary,
        "shipped": dict(reference or {}),
        "cells": [{k: v for k, v in r.items() if k != "trace"} for r in records]})
