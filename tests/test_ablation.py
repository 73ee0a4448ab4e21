"""The ICNDM ablation (issue #16): variants differ from the paper grid in one setting, identical
cells share the paper grid's keys, the report's numbers are computed from the cells."""

from __future__ import annotations

import subprocess
import sys

import pytest

from icndm_mpc._core.errors import ConfigError
from icndm_mpc.campaigns.bench import cells_of, paper_config
from icndm_mpc.campaigns.bench.ablation import VARIANTS, ablation_plan, variant_config
from icndm_mpc.campaigns.bench.ablation_report import write_ablation_report
from icndm_mpc.campaigns.bench.spec import train_budget


def _keys(config) -> set[str]:
    return {c.key for c in cells_of(config)}


@pytest.mark.slow
def test_full_and_node_at_1x_are_the_paper_grid_cells() -> None:
    paper = {c.key for c in cells_of(paper_config(False)) if c.system in ("duffing", "vanderpol")}
    by_name = {v.name: v for v in VARIANTS}
    assert _keys(variant_config(by_name["full"])) <= paper
    assert _keys(variant_config(by_name["node"])) <= paper
    for name in ("no-Lc", "no-Lu", "no-enc", "affine-enc", "beta=0.01", "beta=1"):
        assert not _keys(variant_config(by_name[name])) & paper, name
    assert not _keys(variant_config(by_name["full"], budget=3)) & paper


def test_each_variant_changes_one_setting() -> None:
    base = variant_config(VARIANTS[0]).to_json()
    full = train_budget(base["train"])
    for v in VARIANTS[1:]:
        cfg = variant_config(v).to_json()
        budget = train_budget(cfg["train"])
        diff = {k for k in full if full[k] != budget[k]}
        assert diff == set(v.train), (v.name, diff)
        assert (cfg["model_hparams"] != base["model_hparams"]) == bool(v.hparams)
    ten = variant_config(VARIANTS[0], budget=10).to_json()["train"]
    assert ten["epochs"] == 10 * base["train"]["epochs"]
    assert ten["steps_per_epoch"] == base["train"]["steps_per_epoch"]


def test_plan_order_and_bad_budget() -> None:
    plan = ablation_plan(((1, (0,)), (3, (0, 1))))
    assert [(n, b) for n, b, _ in plan] == [(v.name, 1) for v in VARIANTS] + [
        ("full", 3), ("node", 3)]
    assert plan[-1][2].seeds == (0, 1)
    with pytest.raises(ConfigError):
        variant_config(VARIANTS[0], budget=0)


def _rec(variant, budget, system, seed, mse) -> dict:
    return {"variant": variant, "budget": budget, "system": system, "model": "icndm",
            "seed": seed, "status": "ok", "mse_200": mse, "mse_1step": mse / 10, "train_s": 1.0}


@pytest.mark.slow
def test_report_gap_share_is_computed_from_paired_seeds(tmp_path) -> None:
    recs = []
    for system in ("duffing", "vanderpol"):
        for seed, (full, node, var) in enumerate([(0.3, 0.1, 0.2), (0.5, 0.1, 0.1)]):
            recs += [_rec("full", 1, system, seed, full), _rec("node", 1, system, seed, node),
                     _rec("no-Lc", 1, system, seed, var)]
        recs.append({**_rec("full", 3, system, 0, 0.05)})
        recs.append({"variant": "node", "budget": 3, "system": system, "model": "node",
                     "seed": 0, "status": "missing"})
    path = write_ablation_report(recs, tmp_path, budgets=[1, 3],
                                 train_1x=paper_config(False).train, notes="N.")
    text = path.read_text()
    # ((0.3 - 0.2) + (0.5 - 0.1)) / ((0.3 - 0.1) + (0.5 - 0.1)) = 0.5 / 0.6
    assert "+0.83 (2 seeds)" in text
    assert "**no-Lc**" in text and "## Where the loss comes from" in text
    assert "node 3x duffing s0" in text  # the cell that did not run is named
    assert (tmp_path / "results.json").exists() and (tmp_path / "budget.png").exists()


@pytest.mark.slow
def test_cli_renders_from_an_empty_cache_and_rejects_bad_stages(tmp_path, root) -> None:
    script = str(root / "scenarios" / "paper_ablation.py")
    ok = subprocess.run([sys.executable, script, "--render", "--stages", "1:0",
                         "--out", str(tmp_path)], capture_output=True, text=True, cwd=root)
    assert ok.returncode == 0, ok.stderr
    assert "Cells in this report" in (tmp_path / "report.md").read_text()
    bad = subprocess.run([sys.executable, script, "--render", "--stages", "x:0",
                          "--out", str(tmp_path)], capture_output=True, text=True, cwd=root)
    assert bad.returncode == 2 and "--stages" in bad.stderr


@pytest.mark.slow
def test_tiny_ablation_runs_end_to_end(tmp_path) -> None:
    # the tiny version: one seed, a few steps, the full ICNDM, no encoder and the NODE
    # through the grid runner into a report
    import dataclasses
    import math

    from icndm_mpc.campaigns.bench.ablation import run_ablation
    from icndm_mpc.campaigns.bench.spec import DataSpec

    plan = []
    for name, budget, cfg in ablation_plan(((1, (0,)),), variants=("full", "no-enc", "node")):
        tiny = dataclasses.replace(
            cfg, systems=("duffing",), data={"duffing": DataSpec(n_trajectories=4, n_steps=60)},
            train={**cfg.train, "epochs": 1, "steps_per_epoch": 2, "window": 10,
                   "val_horizon": 10, "val_windows": 2, "monitor_samples": 16,
                   "n_contraction": 8},
            horizons=(10,), noise_sigmas=(), noise_horizon=10)
        plan.append((name, budget, tiny))
    recs = run_ablation(tmp_path, plan, log=None)
    assert sorted(r["variant"] for r in recs) == ["full", "no-enc", "node"]
    assert all(r["status"] == "ok" and math.isfinite(r["mse_1step"]) for r in recs), recs
    again = run_ablation(tmp_path, plan, log=None)  # resumed from the cache, not retrained
    assert [r["mse_1step"] for r in again] == [r["mse_1step"] for r in recs]
    path = write_ablation_report(recs, tmp_path, budgets=[1],
                                 train_1x=paper_config(False).train, notes="")
    assert "no-enc" in path.read_text()
