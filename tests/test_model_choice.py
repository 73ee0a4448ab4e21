"""PMSM model choice (issue #16): cells keyed by data, budget and loop; the report from records;
one tiny end-to-end cell (slow)."""

from __future__ import annotations

import numpy as np
import pytest

from icndm_mpc._core.errors import ConfigError
from icndm_mpc.campaigns.bench.choice import (
    CHOICE_MODELS,
    ChoiceSpec,
    choice_cells,
    dataset_digest,
    run_choice_cell,
)
from icndm_mpc.campaigns.bench.choice_report import choice_summary, write_choice_report

TINY = {"epochs": 1, "steps_per_epoch": 2, "batch_size": 8, "window": 5, "val_horizon": 20,
        "val_windows": 2, "monitor_samples": 16, "n_contraction": 8, "cert_samples": 0}


@pytest.mark.slow
def test_cells_order_keys_and_round_trip() -> None:
    cells = choice_cells("d.npz", "abc", {**TINY, "seed": 7}, [0, 1])
    assert [(c.candidate, c.seed) for c in cells] == [(m, s) for s in (0, 1)
                                                      for m in CHOICE_MODELS]
    assert all("seed" not in c.train for c in cells)
    c = cells[0]
    assert c.label == "pmsm-icndm-flux-s0"
    back = ChoiceSpec.from_json(c.to_json())
    assert back == c and back.key == c.key
    # the data set, the loop and the candidate are all part of the key
    assert choice_cells("d.npz", "abd", TINY, [0])[0].key != c.key
    assert choice_cells("d.npz", "abc", TINY, [0], duration=0.05)[0].key != c.key
    assert len({x.key for x in cells}) == len(cells)
    with pytest.raises(ConfigError):
        choice_cells("d.npz", "abc", TINY, [0], ["nope"])


def test_digest_sees_the_data() -> None:
    class D:
        x, u, ts = np.zeros((2, 3, 2)), np.zeros((2, 2, 3)), 1e-4

    d = D()
    a = dataset_digest(d)
    d.x = d.x + 1e-12
    assert dataset_digest(d) != a


def _rec(cand: str, seed: int, mse: float, passed: bool) -> dict:
    loop = {k: {"rmse_i": 10 * mse, "step_time_median_s": 1e-3, "fallbacks": 0, "error": None,
                "segments_rmse_i": {"low speed": mse}}
            for k in ("nmpc", "rti", "nmpc-noest", "rti-noest")}
    return {"candidate": cand, "seed": seed, "status": "ok", "train_s": 5.0,
            "spec": {"loop": {"duration_s": 0.1, "ts": 1e-4, "delay_steps": 1}},
            "rollout": {"200": {"mse": mse / 2, "rmse_A": [1.0, 2.0],
                                "rmse_pct_range": [0.1, 0.2]},
                        "500": {"mse": mse, "rmse_A": [mse, 2 * mse],
                                "rmse_pct_range": [0.5, 1.0]}},
            "certificate": {"passed": passed, "violation_fraction": 0.0},
            "export": {"F_us": 10.0, "FJ_us": 20.0}, "closed_loop": loop}


def test_report_numbers_come_from_the_records(tmp_path) -> None:
    recs = [_rec("icndm-flux", 0, 0.2, True), _rec("icndm-flux", 1, 0.4, True),
            _rec("icode", 0, 0.05, False),
            {"candidate": "node", "seed": 0, "status": "missing"}]
    s = choice_summary(recs)
    assert s["icndm-flux"]["mse_500"][0] == pytest.approx(0.3)
    assert s["icndm-flux"]["cert_passed"] == [True, True]
    assert s["node"]["seeds_missing"] == [0]
    path = write_choice_report(recs, tmp_path, data={"file": "d.npz", "sha256": "abc",
                                                     "size": [24, 4000, 0]}, budget="b.toml")
    text = path.read_text()
    assert "**icode**" in text and "(6.0x)" in text  # 0.3 / 0.05
    assert "node s0" in text  # named as not run
    assert "0.3 +- 0.14" in text  # mean +- sample std of 0.2 and 0.4


@pytest.mark.slow
def test_tiny_cell_end_to_end(tmp_path) -> None:
    from icndm_mpc.data import save_dataset, simulate_dataset

    ds = simulate_dataset("pmsm", 4, 150, seed=0)
    path = save_dataset(ds, tmp_path / "d.npz")
    spec = choice_cells(str(path), dataset_digest(ds), TINY, [0], ["node"], duration=0.013,
                        horizons=(10, 20))[0]
    spec = ChoiceSpec.from_json({**spec.to_json(), "loop": {**spec.loop,
                                                            "runs": [["rti", False]]}})
    rec = run_choice_cell(spec)
    assert rec["status"] == "ok", rec.get("traceback")
    assert set(rec["rollout"]) == {"10", "20"}
    assert len(rec["rollout"]["20"]["rmse_A"]) == 2
    assert rec["export"]["F_us"] > 0 and rec["export"]["FJ_us"] > 0
    assert set(rec["closed_loop"]) == {"rti-noest"}
    assert rec["certificate"] is None  # cert_samples = 0
    wrong = ChoiceSpec.from_json({**spec.to_json(), "data": {**spec.data, "sha256": "x"}})
    assert run_choice_cell(wrong)["status"] == "failed"
