"""The data-covered region beside the certified domain (issue #24 item 4): certify reports
where they differ, evaluate and the closed-loop reports warn when samples run outside it."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from conftest import duffing_data

from icndm_mpc._core.errors import ConfigError
from icndm_mpc._core.resources import resolve
from icndm_mpc.contraction import Domain
from icndm_mpc.control.base import Action, Controller
from icndm_mpc.data import Dataset
from icndm_mpc.data.coverage import (
    compare_regions,
    data_region,
    outside_lines,
    outside_region,
    render_comparison,
)

torch.set_num_threads(1)


def test_data_region_undoes_the_training_margin():
    rng = np.random.default_rng(3)
    x, u = rng.normal(size=(4, 50, 2)) * [3.0, 0.5], rng.uniform(-2, 5, (4, 50, 1))
    info = {"domain": Domain.from_data(x, u, 0.1, 0.05).to_json(), "n_states": 2, "n_inputs": 1,
            "train_config": {"margin": 0.1, "input_margin": 0.05},
            "dataset_meta": {"state_names": ["a", "b"], "input_names": ["c"]}}
    reg = data_region(info)
    assert list(reg) == ["a", "b", "c"]
    np.testing.assert_allclose([reg["a"], reg["b"]], np.c_[x.reshape(-1, 2).min(0),
                                                           x.reshape(-1, 2).max(0)], rtol=1e-12)
    np.testing.assert_allclose(reg["c"], [u.min(), u.max()], rtol=1e-12)
    with pytest.raises(ConfigError, match="'domain'"):
        data_region({"n_states": 2})


def test_compare_regions_names_both_kinds_of_difference():
    cmp = compare_regions({"w": (-10.0, 10.0), "i": (0.0, 5.0), "v": (-1.0, 1.0)},
                          {"w": (2.0, 7.0), "i": (-1.0, 6.0), "v": (-1.0, 1.0 - 1e-6)},
                          {"w": "rad/s"})
    rows = {r["name"]: r for r in cmp["variables"]}
    assert cmp["differs"]
    assert rows["w"]["certified_not_seen"] == [[-10.0, 2.0], [7.0, 10.0]]
    assert rows["w"]["seen_not_certified"] == []
    assert rows["i"]["seen_not_certified"] == [[-1.0, 0.0], [5.0, 6.0]]
    assert rows["v"]["certified_not_seen"] == [] == rows["v"]["seen_not_certified"]  # rounding
    text = "\n".join(render_comparison(cmp))
    assert "w: certified [-10, 10] rad/s, data [2, 7] rad/s; certified but never seen in data " \
           "[-10, 2] and [7, 10]" in text
    assert "i: certified [0, 5], data [-1, 6]; seen but not certified [-1, 0] and [5, 6]" in text
    assert "v: certified [-1, 1], data [-1, 1]; the same" in text
    assert render_comparison({"unavailable": "why"}) == ["data coverage: not available (why)"]
    same = compare_regions({"w": (0.0, 1.0)}, {"w": (0.0, 1.0)})
    assert not same["differs"] and "accurate only where" not in "\n".join(render_comparison(same))


def test_outside_region_counts_per_variable_and_together():
    a = np.array([0.0, 1.0, 2.0, 3.0, 4.0])
    b = np.array([5.0, -1.0, 0.0, 0.0, 9.0])
    res = outside_region({"a": a, "b": b, "other": a}, {"a": (0.5, 3.5), "b": (0.0, 6.0)})
    assert res["samples"] == 5 and res["outside"] == 3 and res["share"] == pytest.approx(0.6)
    assert res["variables"]["a"] | {} == {"outside": 2, "share": 0.4, "below": 1, "above": 1,
                                          "min": 0.0, "max": 4.0, "region": [0.5, 3.5]}
    assert res["variables"]["b"]["below"] == 1 and res["variables"]["b"]["above"] == 1
    assert "other" not in res["variables"]
    lines = outside_lines(res, "run x")
    assert lines[0] == ("warning: run x: 3 of 5 samples (60 %) outside the model's data-covered "
                        "region")
    assert any("a: 2 samples (40 %)" in line for line in lines)
    inside = outside_region({"a": a[1:4]}, {"a": (0.5, 3.5)})
    assert inside["outside"] == 0 and outside_lines(inside, "x") == []


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    """An (untrained) ICNDM checkpoint on a Duffing dataset, its data and folder."""
    from icndm_mpc.training import TrainConfig, build_model, save_checkpoint

    train = duffing_data(4, 60, 0)
    cfg = TrainConfig(margin=0.1, cert_horizon=20)
    model = build_model("icndm", train, seed=0, hidden=(8,), encoder_hidden=(), latent=2,
                        metric_hidden=(4,))
    folder = tmp_path_factory.mktemp("cov") / "m"
    save_checkpoint(model, folder, config=cfg, dataset_meta=train.meta, ts=train.ts,
                    domain=Domain.from_data(train.x, train.u, cfg.margin), card={})
    return folder, train


def test_certify_reports_the_data_beside_the_certified_domain(tiny_model, capsys):
    from icndm_mpc.cli import main

    folder, train = tiny_model
    args = ["certify", str(folder), "--samples", "64", "--pairs", "2", "--horizon", "10"]
    rc = main([*args, "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc in (0, 1)
    cov = out["data_coverage"]
    x = train.x.reshape(-1, 2)
    np.testing.assert_allclose(cov["data_region"]["x"], [x[:, 0].min(), x[:, 0].max()],
                               rtol=1e-9)
    rows = {r["name"]: r for r in cov["variables"]}
    # the certified state box is the data's widened by 10 % of the range on each side
    r = x[:, 1].max() - x[:, 1].min()
    np.testing.assert_allclose(rows["v"]["certified_not_seen"],
                               [[x[:, 1].min() - 0.1 * r, x[:, 1].min()],
                                [x[:, 1].max(), x[:, 1].max() + 0.1 * r]], rtol=1e-9)
    assert rows["u"]["certified_not_seen"] == [] and cov["differs"]
    main(args)
    text = capsys.readouterr().out
    assert "data coverage (the training data's box) against the certified domain" in text
    assert "x: certified" in text and "certified but never seen in data" in text


@pytest.mark.slow
def test_certify_of_the_shipped_model_covers_the_rated_speeds_and_names_the_rest(capsys):
    # its data reach n_max (both signs): the speed certified is the speed seen; the states'
    # certified box is the data's widened by the training margin, named as never seen
    from icndm_mpc.cli import main
    from icndm_mpc.plants.pmsm import PMSMParams

    folder = resolve("models/pmsm_icndm")
    main(["certify", str(folder), "--samples", "64", "--pairs", "1", "--horizon", "10",
          "--json"])
    cov = json.loads(capsys.readouterr().out)["data_coverage"]
    by = {r["name"]: r for r in cov["variables"]}
    p = PMSMParams(**json.loads((folder / "model.json").read_text())["dataset_meta"]["params"])
    w = by["omega_e"]
    assert w["certified"] == pytest.approx([-p.omega_e_max, p.omega_e_max])  # the rated range
    assert w["data"] == pytest.approx(w["certified"]) and not w["certified_not_seen"]
    for name in ("i_d", "i_q"):
        lo, hi = by[name]["data"]
        assert lo < -0.95 * p.i_max and hi > 0.95 * p.i_max  # to the current limit
        assert by[name]["certified_not_seen"]


def test_evaluate_warns_on_data_outside_the_covered_region(tiny_model, tmp_path, capsys):
    from icndm_mpc.cli import main
    from icndm_mpc.data import save_dataset

    folder, train = tiny_model
    def base(path):
        return ["evaluate", str(folder), str(path), "--horizon", "5", "--json"]

    assert main(base(save_dataset(train, tmp_path / "same.npz"))) == 0
    cap = capsys.readouterr()
    assert json.loads(cap.out)["data_coverage"]["outside"] == 0 and "warning" not in cap.err
    wide = Dataset(train.x * [1.5, 1.0], train.u, train.ts, train.meta)
    assert main(base(save_dataset(wide, tmp_path / "wide.npz"))) == 0
    cap = capsys.readouterr()
    x = train.x[:, :-1, 0].reshape(-1)
    lo, hi = train.x[..., 0].min(), train.x[..., 0].max()
    expected = int(np.sum((1.5 * x < lo) | (1.5 * x > hi)))
    assert expected > 0
    res = json.loads(cap.out)["data_coverage"]
    assert res["outside"] == expected == res["variables"]["x"]["outside"]
    assert res["variables"]["v"]["outside"] == 0
    assert f"warning: evaluate {tmp_path / 'wide.npz'}: {expected} of {x.size} samples" in cap.err
    assert "x: " in cap.err and "v: " not in cap.err


class _ModelController(Controller):
    """A constant-voltage controller whose model card carries a data region."""

    name, ts, delay_steps = "scripted", 1e-4, 1

    def __init__(self, region):
        from types import SimpleNamespace

        card = {} if region is None else {"data_region": region}
        self.model = SimpleNamespace(card=card, state_names=["i_d", "i_q"], n_inputs=3,
                                     input_names=["v_d", "v_q", "omega_e"], n_exogenous=1)

    def reset(self) -> None:
        pass

    def step(self, measurement, reference, exogenous):
        return Action(u=np.array([5.0, 20.0]), status="ok", iterations=1, compute_time_s=1e-6)


def test_the_closed_loop_report_warns_when_a_controller_ran_outside_its_data(tmp_path):
    from icndm_mpc.closedloop.report import render_report, write_results
    from icndm_mpc.closedloop.sim import SimSettings, closed_loop
    from icndm_mpc.plants.pmsm import PMSMNominal, PMSMParams

    p = PMSMParams()
    n = 80
    ref, w = np.zeros((n, 2)), np.linspace(200.0, 400.0, n)
    box = {"x_low": [-500.0, -500.0], "x_high": [500.0, 500.0],
           "u_low": [-200.0, -200.0, -10.0], "u_high": [200.0, 200.0, 300.0]}
    runs = {name: closed_loop(PMSMNominal(p), _ModelController(region), ref, w,
                              SimSettings(progress=False))
            for name, region in (("off", box), ("none", None))}
    assert runs["off"].meta["data_region"] == {"i_d": [-500.0, 500.0], "i_q": [-500.0, 500.0],
                                               "omega_e": [-10.0, 300.0]}
    assert "data_region" not in runs["none"].meta
    expected = int(np.sum(w > 300.0))
    assert 0 < expected < n
    out = write_results(tmp_path / "r", runs, {"title": "t"})
    text = render_report(out).read_text()
    assert "## Data coverage" in text
    assert (f"**warning** `off` ran outside its model's data-covered region: {expected} of {n} "
            f"samples ({100 * expected / n:.3g} %); omega_e {expected}") in text
    assert "`none`" not in text.split("## Data coverage")[1].split("##")[0]
    metrics = json.loads((out / "metrics.json").read_text())["controllers"]
    assert metrics["off"]["data_coverage"]["variables"]["i_d"]["outside"] == 0
    assert metrics["none"]["data_coverage"] is None
    # inside everywhere: said so, no warning
    wide = {**box, "u_high": [200.0, 200.0, 1000.0]}
    res = closed_loop(PMSMNominal(p), _ModelController(wide), ref, w, SimSettings(progress=False))
    text = render_report(write_results(tmp_path / "in", {"in": res}, {})).read_text()
    assert f"- `in`: all {n} samples inside" in text and "**warning**" not in text


def test_the_monitor_and_the_reports_check_the_same_region_as_certify():
    from icndm_mpc.campaigns.registry import shipped_model

    folder = resolve("models/pmsm_icndm")
    info = json.loads((folder / "model.json").read_text())
    card = shipped_model(folder).card["data_region"]
    reg = data_region(info)
    assert card["x_low"] == [reg["i_d"][0], reg["i_q"][0]]
    assert card["u_high"] == [reg["v_d"][1], reg["v_q"][1], reg["omega_e"][1]]
    # strictly inside the stored (widened) state box, equal to it on the inputs (no margin)
    assert all(a > b for a, b in zip(card["x_low"], info["domain"]["x_low"], strict=True))
    np.testing.assert_allclose(card["u_low"], info["domain"]["u_low"], rtol=1e-12)
