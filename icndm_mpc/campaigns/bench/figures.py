"""Figures of a grid report: the input-noise sweep and the traced rollouts."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from icndm_mpc.campaigns.bench.spec import BenchConfig

__all__ = ["figures"]


def figures(
    records: Sequence[Mapping[str, Any]],
    summary: Sequence[Mapping[str, Any]],
    config: BenchConfig,
    out: Path,
) -> list[Path]:
    """Write the noise-sweep and trace figures into ``out``; return their paths.

    Parameters
    ----------
    records
        The cell records (traces are taken from the first seed's cells).
    summary
        :func:`~icndm_mpc.campaigns.bench.summary.summarize` of ``records``.
    config
        The grid.
    out
        Report folder.

    Returns
    -------
    list of pathlib.Path
    """
    import matplotlib

    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt

    paths = []
    systems = [s for s in config.systems if any(r["system"] == s and r["noise"] for r in summary)]
    if systems and len(config.noise_sigmas) > 1:
        paths.append(_noise_figure(plt, summary, systems, config, out / "noise_sweep.png"))
    for s in config.trace:
        traced = [
            r
            for r in records
            if r["system"] == s
            and r.get("status") == "ok"
            and r.get("trace")
            and r["seed"] == config.seeds[0]
        ]
        if traced:
            paths.append(_trace_figure(plt, s, traced, config, out))
    return paths


def _noise_figure(plt: Any, summary: Sequence[Mapping[str, Any]], systems: Sequence[str],
                  config: BenchConfig, path: Path) -> Path:
    """Mean rollout MSE against the input-noise level, one panel per system."""
    fig, axes = plt.subplots(1, len(systems), figsize=(3.6 * len(systems), 3.2), squeeze=False)
    for ax, s in zip(axes[0], systems, strict=True):
        for row in (r for r in summary if r["system"] == s):
            sig = sorted(float(k) for k in row["noise"])
            val = [row["noise"][repr(k)]["mean"] for k in sig]
            val = [np.nan if v is None else v for v in val]  # diverged: a gap
            ax.plot(sig, val, marker="o", label=row["model"])
        ax.set_yscale("log")
        ax.set_title(s)
        ax.set_xlabel("input noise sigma_u (x train std)")
    axes[0][0].set_ylabel(f"{config.noise_horizon}-step rollout MSE")
    axes[0][-1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _trace_figure(plt: Any, system: str, traced: Sequence[Mapping[str, Any]],
                  config: BenchConfig, out: Path) -> Path:
    """The traced state's rollout of every model against the truth (first seed)."""
    tr0 = traced[0]["trace"]
    fig, ax = plt.subplots(figsize=(8, 3.6))
    t_ms = np.asarray(tr0["t"]) * 1e3
    true = np.asarray(tr0["true"])
    ax.plot(t_ms, true, "k", lw=2.2, label="truth")
    for r in traced:
        pred = np.asarray([np.nan if v is None else v for v in r["trace"]["pred"]])
        ax.plot(t_ms, pred, lw=1.1, label=r["model"])
    span = true.max() - true.min()
    ax.set_ylim(true.min() - 0.5 * span, true.max() + 0.5 * span)  # a divergent model
    ax.set_xlabel("t [ms]")  # must not hide truth
    ax.set_ylabel(f"{tr0['state']} [{tr0['unit']}]" if tr0.get("unit") else tr0["state"])
    ax.set_title(
        f"{system}: {len(t_ms) - 1}-step open-loop rollout, test trajectory 0, "
        f"seed {config.seeds[0]}"
    )
    ax.legend(fontsize=7, ncol=4)
    fig.tight_layout()
    path = out / f"{system}_{tr0['state']}_rollout.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
