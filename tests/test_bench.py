"""Benchmark grids: records, failures, cache/resume, report, and Dask parity with the local run."""

from __future__ import annotations

import concurrent.futures as cf
import json
from pathlib import Path

import pytest

from icndm_mpc._core.errors import ConfigError
from icndm_mpc.campaigns.bench import (
    BenchConfig,
    DataSpec,
    cells_of,
    make_executor,
    paper_config,
    run_grid,
    write_report,
)

TINY_TRAIN = {
    "epochs": 2,
    "steps_per_epoch": 3,
    "window": 5,
    "batch_size": 8,
    "val_horizon": 20,
    "val_windows": 4,
    "monitor_samples": 16,
    "n_contraction": 8,
    "cert_samples": 0,
}


def _tiny(**over) -> BenchConfig:
    kw = dict(
        name="tiny",
        systems=("duffing",),
        models=("node", "dnn"),
        seeds=(0, 1),
        data={"duffing": DataSpec(4, 40)},
        train=TINY_TRAIN,
        model_hparams={"node": {"hidden": [8]}, "dnn": {"width": 8, "input_width": 2}},
        horizons=(20,),
        noise_sigmas=(0.0, 0.1),
        noise_horizon=20,
    )
    kw.update(over)
    return BenchConfig(**kw)


def _numbers(records: list[dict]) -> list[tuple]:
    return [
        (
            r["system"],
            r["model"],
            r["seed"],
            r["status"],
            r.get("mse_1step"),
            r.get("mse_20"),
            tuple(sorted(r.get("noise", {}).items())),
        )
        for r in records
    ]


class _Counting(cf.ThreadPoolExecutor):
    """One in-process worker that counts submissions (cheap, and shows what a rerun computes)."""

    def __init__(self) -> None:
        super().__init__(max_workers=1)
        self.submitted = 0

    def submit(self, fn, /, *args, **kwargs):
        self.submitted += 1
        return super().submit(fn, *args, **kwargs)


@pytest.fixture(scope="module")
def local_run(tmp_path_factory) -> tuple[list[dict], Path]:
    out = tmp_path_factory.mktemp("local")
    with _Counting() as ex:
        records = run_grid(_tiny(), out, ex, log=None)
    return records, out


def test_grid_records_every_cell(local_run) -> None:
    records, _ = local_run
    assert [(r["model"], r["seed"]) for r in records] == [
        ("node", 0),
        ("node", 1),
        ("dnn", 0),
        ("dnn", 1),
    ]
    for r in records:
        assert r["status"] == "ok", r.get("error")
        for key in ("mse_1step", "mse_20"):
            assert isinstance(r[key], float) and r[key] >= 0.0
        assert set(r["noise"]) == {"0.0", "0.1"}
    # different seeds mean different data and weights: the numbers must differ
    assert records[0]["mse_20"] != records[1]["mse_20"]
    # noise-free sweep point is the plain rollout error of the same horizon
    for r in records:
        assert r["noise"]["0.0"] == r["mse_20"]


def test_same_seed_is_reproducible_in_process(local_run, tmp_path) -> None:
    records, _ = local_run
    with _Counting() as ex:
        again = run_grid(_tiny(), tmp_path, ex, log=None)
    assert _numbers(again) == _numbers(records)


def test_resume_uses_the_cache(local_run) -> None:
    records, out = local_run
    cells = sorted((out / "cells").glob("*.json"))
    assert len(cells) == 4
    with _Counting() as ex:
        again = run_grid(_tiny(), out, ex, log=None)
    assert ex.submitted == 0
    assert all(r["cached"] for r in again)
    assert _numbers(again) == _numbers(records)
    # an interrupted grid: one cell missing, only that one is computed
    cells[0].unlink()
    with _Counting() as ex:
        again = run_grid(_tiny(), out, ex, log=None)
    assert ex.submitted == 1
    assert sum(not r["cached"] for r in again) == 1
    assert _numbers(again) == _numbers(records)
    # a changed budget is a different cell: nothing is reused
    with _Counting() as ex:
        run_grid(_tiny(train={**TINY_TRAIN, "epochs": 1}), out, ex, log=None)
    assert ex.submitted == 4


def test_failing_cell_is_reported_and_the_rest_completes(tmp_path) -> None:
    bad = _tiny(model_hparams={"node": {"hidden": [8]}, "dnn": {"activation": "bogus"}})
    with _Counting() as ex:
        records = run_grid(bad, tmp_path, ex, log=None)
    by_model = {}
    for r in records:
        by_model.setdefault(r["model"], []).append(r)
    assert [r["status"] for r in by_model["node"]] == ["ok", "ok"]
    assert [r["status"] for r in by_model["dnn"]] == ["failed", "failed"]
    for r in by_model["dnn"]:
        assert "ConfigError" in r["error"] and "bogus" in r["error"]
        assert r.get("mse_20") is None
    path = write_report(records, bad, tmp_path / "report")
    text = path.read_text()
    assert "| duffing | dnn |" in text and "2/2 |" in text  # in the table, not dropped
    assert "## Failed cells" in text and "bogus" in text
    saved = json.loads((tmp_path / "report" / "results.json").read_text())
    assert [c["status"] for c in saved["cells"]] == ["ok", "ok", "failed", "failed"]
    assert saved["config"]["models"] == ["node", "dnn"]
    # a failed cell is retried on resume (it may have been transient)
    with _Counting() as ex:
        run_grid(bad, tmp_path, ex, log=None)
    assert ex.submitted == 2


def test_report_states_table_and_budget(local_run, tmp_path) -> None:
    records, _ = local_run
    path = write_report(records, _tiny(), tmp_path)
    text = path.read_text()
    assert "mse_1step" in text and "mse_20" in text and "+-" in text
    assert "2 epochs x 3 AdamW steps = 6 steps of 8 windows x 5 samples" in text
    assert (tmp_path / "noise_sweep.png").stat().st_size > 1000
    saved = json.loads((tmp_path / "results.json").read_text())
    # the stated budget is the one the cells ran (defaults filled in, seed per cell)
    assert TINY_TRAIN.items() <= saved["train_config"].items()
    assert "seed" not in saved["train_config"]
    for cell in saved["cells"]:
        assert cell["spec"]["train"] == TINY_TRAIN
    for cell in saved["cells"]:
        assert {"system", "model", "seed", "status", "mse_1step", "mse_20"} <= set(cell)


@pytest.mark.slow
def test_default_process_pool_matches_in_process_run(local_run, tmp_path) -> None:
    records, _ = local_run
    # executor=None: the default local pool of spawned processes
    pooled = run_grid(_tiny(seeds=(1,)), tmp_path, None, n_workers=2, log=None)
    assert _numbers(pooled) == [n for n in _numbers(records) if n[2] == 1]


@pytest.mark.slow
def test_dask_local_cluster_matches_local_run(local_run, tmp_path) -> None:
    distributed = pytest.importorskip("distributed")
    records, _ = local_run
    with (
        distributed.LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
        ) as cluster,
        make_executor(cluster.scheduler_address) as ex,  # what --scheduler ADDR does
    ):
        dask_records = run_grid(_tiny(), tmp_path, ex, log=None)
    assert all(r["status"] == "ok" for r in dask_records)
    assert _numbers(dask_records) == _numbers(records)


def test_config_validation() -> None:
    with pytest.raises(ConfigError, match="n_steps"):
        _tiny(data={"duffing": DataSpec(4, 10)})  # shorter than the 20-step horizon
    with pytest.raises(ConfigError, match="model_hparams"):
        _tiny(model_hparams={"icode": {}})
    with pytest.raises(ConfigError, match="fractions"):
        DataSpec(4, 40, (0.5, 0.5, 0.5))
    with pytest.raises(ConfigError, match="seeds"):
        _tiny(seeds=())


def test_paper_configs_cover_the_paper_grid() -> None:
    for quick in (True, False):
        cfg = paper_config(quick)
        assert cfg.systems == ("duffing", "duffing_chaotic", "vanderpol", "lorenz", "pmsm")
        assert set(cfg.models) == {"icndm", "node", "ncde", "icode", "csode", "dnn"}
        cells = cells_of(cfg)
        assert len(cells) == 5 * 6 * len(cfg.seeds)
        pmsm = [c for c in cells if c.system == "pmsm"]
        assert all(500 in c.horizons and 200 in c.horizons for c in pmsm)
        # one budget for every model of a grid
        assert len({json.dumps(c.train, sort_keys=True) for c in cells}) == 1


def test_cli_bench_runs_the_paper_grid_it_was_asked_for(monkeypatch, tmp_path, capsys) -> None:
    # what `icndm-mpc bench` runs: the paper grid with the options given (the grid itself is
    # the other tests'), its report path printed; without --out nothing runs and it exits 2
    import icndm_mpc.campaigns.bench as bench
    from icndm_mpc.cli import main

    calls = []

    def fake_run_paper(out, quick, scheduler, n_workers):
        calls.append((out, quick, scheduler, n_workers))
        return tmp_path / "report.md"

    monkeypatch.setattr(bench, "run_paper", fake_run_paper)
    assert main(["bench", "paper", "--quick", "--scheduler", "tcp://h:8786", "--out",
                 str(tmp_path)]) == 0
    assert calls == [(str(tmp_path), True, "tcp://h:8786", calls[0][3])]
    assert capsys.readouterr().out.strip() == f"wrote {tmp_path / 'report.md'}"
    with pytest.raises(SystemExit) as exc:
        main(["bench", "paper"])
    assert exc.value.code == 2 and "--out" in capsys.readouterr().err
    assert len(calls) == 1


def test_identical_cells_are_reused_from_another_grid(local_run, tmp_path) -> None:
    from icndm_mpc.campaigns.bench.grid import cached_records, run_cells

    records, out = local_run
    with _Counting() as ex:
        again = run_grid(_tiny(), tmp_path, ex, log=None, reuse_from=[out])
    assert ex.submitted == 0
    assert _numbers(again) == _numbers(records)
    copied = sorted((tmp_path / "cells").glob("*.json"))
    assert len(copied) == 4
    assert all(json.loads(p.read_text())["reused_from"] == str(out) for p in copied)
    # a different budget is not identical: nothing is reused
    other = _tiny(train={**TINY_TRAIN, "epochs": 1, "window": 4}, models=("node",),
                  seeds=(0,), model_hparams={"node": {"hidden": [8]}})
    with _Counting() as ex:
        run_cells(cells_of(other), tmp_path / "b", ex, log=None, reuse_from=[out])
    assert ex.submitted == 1
    # a report from the cache only: what is not cached anywhere is "missing"
    missing = cached_records(cells_of(_tiny(seeds=(5,))), out)
    assert [r["status"] for r in missing] == ["missing", "missing"]
    found = cached_records(cells_of(_tiny()), tmp_path / "nowhere", [out])
    assert _numbers(found) == _numbers(records)


def test_a_systems_data_version_keys_its_simulated_cells_only(monkeypatch) -> None:
    # a bumped DATA_VERSIONS entry changes the key of that system's cells (a rerun recomputes
    # them on the new data), not another system's, nor a cell that names its data by digest
    from icndm_mpc.campaigns.bench import spec as bench_spec

    cells = {c.system: c for c in cells_of(paper_config(quick=True))}
    pmsm, duffing = cells["pmsm"], cells["duffing"]
    digest = bench_spec.CellSpec.from_json({**pmsm.to_json(),
                                           "data": {**pmsm.data, "sha256": "0" * 16}})
    keys = (pmsm.key, duffing.key, digest.key)
    monkeypatch.setitem(bench_spec.DATA_VERSIONS, "pmsm", bench_spec.DATA_VERSIONS["pmsm"] + 1)
    assert pmsm.key != keys[0]
    assert (duffing.key, digest.key) == keys[1:]
