"""Summaries of a grid's cell records: mean and spread over seeds per (system, model)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from icndm_mpc._core.io import atomic_write_text, write_json

__all__ = ["format_stat", "metric_names", "summarize", "write_report_files"]


def metric_names(records: Sequence[Mapping[str, Any]]) -> list[str]:
    """``mse_1step`` and the ``mse_<H>`` of every horizon in ``records``, by horizon."""
    hs = sorted(
        {int(k[4:]) for r in records for k in r if k.startswith("mse_") and k[4:].isdigit()}
    )
    return ["mse_1step", *[f"mse_{h}" for h in hs]]


def summarize(records: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Mean and sample std over seeds per (system, model) and metric.

    A metric is summarised over the seeds where it is finite; ``n_diverged`` counts the others,
    and ``n_failed`` the seeds whose cell failed. Both are shown in the table, never dropped.
    """
    groups: dict[tuple[str, str], list[Mapping[str, Any]]] = {}
    for r in records:
        groups.setdefault((r["system"], r["model"]), []).append(r)
    out = []
    for (system, model), rs in groups.items():
        ok = [r for r in rs if r.get("status") == "ok"]
        row: dict[str, Any] = {
            "system": system,
            "model": model,
            "n_seeds": len(rs),
            "n_failed": len(rs) - len(ok),
        }
        for name in metric_names(ok):
            vals = [r.get(name) for r in ok if name in r]
            finite = [float(v) for v in vals if v is not None]
            std = float(np.std(finite, ddof=1)) if len(finite) > 1 else 0.0
            row[name] = {
                "mean": float(np.mean(finite)) if finite else None,
                "std": std if finite else None,
                "n": len(finite),
                "n_diverged": len(vals) - len(finite),
            }
        sigmas = sorted({float(s) for r in ok for s in r.get("noise", {})})
        row["noise"] = {}
        for s in sigmas:
            vals = [r.get("noise", {}).get(repr(s)) for r in ok]
            finite = [v for v in vals if v is not None]
            row["noise"][repr(s)] = {
                "mean": float(np.mean(finite)) if finite else None,
                "n_diverged": len(vals) - len(finite),
            }
        for key in ("train_s", "cpu_s", "wall_s"):
            vals = [r[key] for r in ok if key in r]
            row[key] = float(np.mean(vals)) if vals else None
        row["n_params"] = ok[0].get("n_params") if ok else None
        out.append(row)
    return out


def format_stat(stat: Mapping[str, Any] | None) -> str:
    """A summary statistic as a table cell: ``mean +- std``, with diverged seeds counted."""
    if not stat or stat["mean"] is None:
        return "diverged" if stat and stat["n_diverged"] else "-"
    n = stat["n"]
    s = f"{stat['mean']:.3g}" + (f" +- {stat['std']:.2g}" if n > 1 else " (1 seed)")
    if stat["n_diverged"]:
        s += f" ({stat['n_diverged']}/{stat['n'] + stat['n_diverged']} diverged)"
    return s


def write_report_files(out: Path, lines: Sequence[str],
                       results: Mapping[str, Any] | None = None) -> Path:
    """The end of every grid report: ``report.md`` from ``lines`` and, when given, the data it
    was written from as ``results.json``, both atomically, in ``out``; returns ``report.md``."""
    path = Path(out) / "report.md"
    atomic_write_text(path, "\n".join(lines) + "\n")
    if results is not None:
        write_json(Path(out) / "results.json", results)
    return path
