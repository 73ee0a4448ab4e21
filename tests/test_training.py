"""Training loop, configuration, checkpoints and evaluation."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from conftest import duffing_data

from icndm_mpc._core.errors import ConfigError, ModelFileError, ShapeError, TrainingError
from icndm_mpc.nn import MODEL_TYPES
from icndm_mpc.nn.base import DynamicsModel
from icndm_mpc.training import (
    TrainConfig,
    build_model,
    evaluate,
    fit,
    load_checkpoint,
    load_model,
    load_train_config,
    loop,
    save_checkpoint,
)

torch.set_num_threads(1)


SMALL = dict(epochs=2, steps_per_epoch=3, batch_size=4, window=5, n_contraction=16,
             val_horizon=20, val_windows=4, monitor_samples=64, cert_samples=64, cert_pairs=2,
             cert_horizon=20, threads=1)
HP = dict(hidden=(8,), encoder_hidden=(), latent=2, metric_hidden=(4,))


@pytest.fixture(scope="module")
def data():
    return duffing_data(6, 100, 0), duffing_data(2, 100, 1)


def test_config_validation_and_files(tmp_path):
    with pytest.raises(ConfigError, match="epochs"):
        TrainConfig(epochs=0)
    with pytest.raises(ConfigError, match="lr"):
        TrainConfig(lr=-1.0)
    with pytest.raises(ConfigError, match="barrier"):
        TrainConfig(barrier="fancy")
    with pytest.raises(ConfigError, match="train_beta_factor"):
        TrainConfig(train_beta_factor=0.5)
    cfg = tmp_path / "c.toml"
    cfg.write_text('epochs = 3\nbeta = 0.5\n[model]\nhidden = [4, 4]\n')
    c, kw = load_train_config(cfg)
    assert c.epochs == 3 and c.beta == 0.5 and kw == {"hidden": [4, 4]}
    cfg.write_text("epochz = 3\n")
    with pytest.raises(ConfigError, match=r"unknown key\(s\) \['epochz'\]"):
        load_train_config(cfg)
    js = tmp_path / "c.json"
    js.write_text(json.dumps({"window": 7}))
    assert load_train_config(js)[0].window == 7
    with pytest.raises(ConfigError, match="model"):
        build_model("nope", duffing_data(1, 20, 0))
    with pytest.raises(ConfigError, match="hyper-parameters"):
        build_model("icndm", duffing_data(1, 20, 0), widht=3)


@pytest.mark.slow
def test_short_duffing_training_lowers_error_and_removes_violations(data):
    train, val = data
    model = build_model("icndm", train, seed=0, hidden=(16, 16), encoder_hidden=(), latent=2,
                        metric_hidden=(8,))
    cfg = TrainConfig(epochs=10, steps_per_epoch=15, batch_size=16, window=10, lr=1e-2,
                      beta=0.1, lambda_c=20.0, n_contraction=512, val_horizon=50,
                      val_windows=8, monitor_samples=1024, cert_samples=2000, cert_pairs=8,
                      cert_horizon=100, seed=0, threads=1)
    res = fit(model, train, val, cfg, progress=False)
    assert res.best_val_mse < 0.2 * res.initial_val_mse
    best = next(h for h in res.history if h["epoch"] == res.best_epoch)
    assert best["violation_fraction"] == 0.0
    cert = res.certificate
    assert cert.violation_fraction == 0.0 and cert.max_eig < 0 and cert.passed
    ev = evaluate(res.model, val, horizon=50)
    assert ev["mse_h"] == pytest.approx(res.best_val_mse, rel=1e-3)  # same windows, float64
    assert ev["mse_1step"] < ev["mse_h"]


def test_checkpoint_round_trip_and_card(data, tmp_path):
    train, val = data
    model = build_model("icndm", train, seed=3, **HP)
    res = fit(model, train, val, TrainConfig(**SMALL), out_dir=tmp_path / "m",
              command="icndm-mpc train x.npz", progress=False)
    loaded, info = load_checkpoint(tmp_path / "m")
    assert info["model_type"] == "icndm" and info["ts"] == train.ts
    assert info["dataset_meta"]["system"] == "duffing-test"
    x = torch.randn(9, 2, dtype=torch.float64)
    u = torch.randn(9, 1, dtype=torch.float64)
    a = res.model.double()(x, u)
    b = loaded.double()(x, u)
    assert torch.equal(a, b)
    card = json.loads((tmp_path / "m" / "card.json").read_text())
    assert card["command"] == "icndm-mpc train x.npz"
    assert card["certificate"]["beta"] == SMALL.get("beta", 0.1)
    assert card["best_epoch"] == res.best_epoch and len(card["history"]) == 2


def test_corrupt_and_foreign_checkpoints_are_rejected(data, tmp_path):
    train, _ = data
    good = tmp_path / "good"
    save_checkpoint(build_model("icndm", train, **HP), good, ts=train.ts)
    assert isinstance(load_model(good), MODEL_TYPES["icndm"])
    with pytest.raises(ModelFileError, match="no folder"):
        load_model(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ModelFileError, match="expected model.json"):
        load_model(tmp_path / "empty")
    info = json.loads((good / "model.json").read_text())

    def variant(name, **changes):
        d = tmp_path / name
        d.mkdir()
        (d / "weights.pt").write_bytes((good / "weights.pt").read_bytes())
        (d / "model.json").write_text(json.dumps({**info, **changes}))
        return d

    with pytest.raises(ModelFileError, match="expected format 'icndm-mpc-model', got 'other'"):
        load_model(variant("foreign", format="other"))
    with pytest.raises(ModelFileError, match="expected format_version 1, got 99"):
        load_model(variant("version", format_version=99))
    with pytest.raises(ModelFileError, match="model_type"):
        load_model(variant("type", model_type="lstm"))
    with pytest.raises(ModelFileError, match="model_class 'NeuralODE'"):
        load_model(variant("cls", model_class="NeuralODE"))
    with pytest.raises(ModelFileError, match="does not fit ICNDM"):
        load_model(variant("shape", hparams={**info["hparams"], "hidden": [9]}))
    bad = variant("json")
    (bad / "model.json").write_text("{not json")
    with pytest.raises(ModelFileError, match="corrupt"):
        load_model(bad)
    bad = variant("weights")
    (bad / "weights.pt").write_bytes(b"\x00garbage")
    with pytest.raises(ModelFileError, match="weights.pt: corrupt"):
        load_model(bad)


class _Exploding(DynamicsModel):
    """A generic (metric-free) model whose field turns NaN after a number of calls."""

    model_type = "test-exploding"

    def __init__(self, n_states, n_inputs, norm=None, after=10**9):
        super().__init__(n_states, n_inputs, norm)
        self.lin = torch.nn.Linear(n_states + n_inputs, n_states)
        self.after, self.calls = int(after), 0

    def hparams(self):
        return {"after": self.after}

    def f_normalized(self, xn, un):
        self.calls += 1
        out = self.lin(torch.cat([xn, un], -1))
        return out * math.nan if self.calls > self.after else out


def test_non_finite_loss_stops_with_last_good_checkpoint(data, tmp_path, monkeypatch):
    train, val = data
    monkeypatch.setitem(MODEL_TYPES, "test-exploding", _Exploding)
    # Field calls: validation = 20 steps x 4 RK4 stages (windows batched), an epoch's training =
    # 3 steps x 5 samples x 4 stages. NaN from the 11th call of epoch 1's training.
    val_calls, epoch_calls = 20 * 4, 3 * 5 * 4
    model = _Exploding(2, 1, after=val_calls + epoch_calls + val_calls + 10)
    with pytest.raises(TrainingError, match=r"non-finite loss at epoch 1 step 0: .*last good"):
        fit(model, train, val, TrainConfig(**{**SMALL, "epochs": 3}), out_dir=tmp_path / "x",
            progress=False)
    kept = load_model(tmp_path / "x")
    assert isinstance(kept, _Exploding)
    assert all(torch.isfinite(p).all() for p in kept.parameters())


def test_resume_reproduces_an_uninterrupted_run(data, tmp_path, monkeypatch):
    train, val = data
    cfg = TrainConfig(**{**SMALL, "epochs": 3, "cert_samples": 0})
    ref = fit(build_model("icndm", train, seed=1, **HP), train, val, cfg, out_dir=tmp_path / "a",
              progress=False)
    real = loop.val_mse
    calls = {"n": 0}

    def crash(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:  # initial + epoch 0, then die during epoch 1's validation
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(loop, "val_mse", crash)
    with pytest.raises(KeyboardInterrupt):
        fit(build_model("icndm", train, seed=1, **HP), train, val, cfg, out_dir=tmp_path / "b",
            progress=False)
    monkeypatch.setattr(loop, "val_mse", real)
    res = fit(build_model("icndm", train, seed=99, **HP), train, val, cfg,
              out_dir=tmp_path / "b", resume=True, progress=False)
    assert len(res.history) == 3
    def timeless(history):
        return [{k: v for k, v in h.items() if k != "seconds"} for h in history]

    assert timeless(res.history) == timeless(ref.history)  # last.json keeps the record exact
    assert all(isinstance(h["epoch"], int) for h in res.history)
    for k, v in ref.model.state_dict().items():
        assert torch.equal(v, res.model.state_dict()[k]), k
    with pytest.raises(TrainingError, match="resume"):
        fit(build_model("icndm", train, **HP), train, val, cfg, out_dir=tmp_path / "c",
            resume=True, progress=False)


def test_evaluate_is_zero_for_the_true_model_and_checks_shapes(data):
    train, val = data

    class _True(DynamicsModel):
        model_type = "test-true"

        def f_normalized(self, xn, un):
            x = xn * self.x_std + self.x_mean
            v = x[:, 1]
            a = -1.0 * v - x[:, 0] - 0.3 * x[:, 0] ** 3 + (un * self.u_std + self.u_mean)[:, 0]
            return torch.stack([v, a], -1) / self.dx_scale

    from icndm_mpc.data import Normalization

    m = _True(2, 1, Normalization.from_dataset(train).as_dict())
    ev = evaluate(m, val, horizon=25, substeps=10)
    assert ev["mse_h"] < 1e-12 and ev["mse_1step"] < 1e-14 and ev["n_windows"] == 8
    with pytest.raises(ShapeError, match=">= 500 steps"):
        evaluate(m, val, horizon=500)


@pytest.mark.slow
def test_cli_train_certify_evaluate(tmp_path, capsys):
    from icndm_mpc.cli import main
    from icndm_mpc.data import save_dataset

    ds = duffing_data(6, 60, 2)
    data = save_dataset(ds, tmp_path / "d.npz")
    cfg = tmp_path / "c.toml"
    small = {**SMALL, "cert_horizon": 30, "val_horizon": 30}
    cfg.write_text("\n".join(f"{k} = {v}" for k, v in small.items())
                   + "\n[model]\nhidden = [8]\nmetric_hidden = [4]\n")
    out = tmp_path / "m"
    rc = main(["train", str(data), "--model", "icndm", "--out", str(out), "--config", str(cfg),
               "--epochs", "1", "--quiet"])
    assert rc == 0 and "best epoch" in capsys.readouterr().out
    card = json.loads((out / "card.json").read_text())
    assert "--epochs 1" in card["command"] and len(card["history"]) == 1
    rc = main(["certify", str(out), "--json", "--samples", "64", "--pairs", "2"])
    cert = json.loads(capsys.readouterr().out)
    assert rc == (0 if cert["passed"] else 1) and cert["n_samples"] == 64
    assert cert["pair_test"]["steps"] >= 30
    # A clearly unreachable rate must fail with exit code 1.
    assert main(["certify", str(out), "--beta", "1000", "--samples", "64", "--pairs", "2"]) == 1
    assert "FAILED" in capsys.readouterr().out
    assert main(["evaluate", str(out), str(data), "--horizon", "20", "--split", "test",
                 "--json"]) == 0
    ev = json.loads(capsys.readouterr().out)
    assert ev["horizon"] == 20 and ev["n_windows"] == 3  # 1 test trajectory x 60 // 20
    assert main(["evaluate", str(tmp_path), str(data), "--horizon", "5"]) == 2
    assert "expected model.json" in capsys.readouterr().err


def test_metric_warmup_trains_only_the_metric(data, tmp_path):
    train, val = data
    model = build_model("icndm", train, seed=4, **HP)
    before = {k: v.clone() for k, v in model.state_dict().items()}
    cfg = TrainConfig(**{**SMALL, "metric_warmup": 2, "cert_samples": 0, "lambda_c": 10.0})
    fit(model, train, val, cfg, out_dir=tmp_path / "w", progress=False)
    last = torch.load(tmp_path / "w" / "last.pt", weights_only=True)["model"]
    for k, v in before.items():
        if k.startswith("metric_net"):
            continue
        assert torch.equal(last[k], v), k
    assert any(not torch.equal(last[k], v) for k, v in before.items() if k.startswith("metric_net"))


def test_flux_form_trains_round_trips_and_rejects_a_metric_warmup(data, tmp_path):
    train, val = data
    model = build_model("icndm", train, seed=2, flux_units=4, latent=2, encoder_hidden=())
    with pytest.raises(ConfigError, match="metric_warmup"):
        fit(model, train, val, TrainConfig(**{**SMALL, "metric_warmup": 1}), progress=False)
    res = fit(model, train, val, TrainConfig(**SMALL), out_dir=tmp_path / "f", progress=False)
    assert res.best_val_mse < res.initial_val_mse
    loaded, info = load_checkpoint(tmp_path / "f")
    assert info["hparams"]["flux_units"] == 4
    x, u = torch.randn(5, 2, dtype=torch.float64), torch.randn(5, 1, dtype=torch.float64)
    assert torch.equal(res.model.double()(x, u), loaded.double()(x, u))


def test_the_test_evaluation_enters_the_card_before_the_swap_under_the_lock(data, tmp_path,
                                                                             monkeypatch):
    # issue #24: `train --test` added the test evaluation after the swap, outside the lock
    from icndm_mpc.data import Dataset

    train, val = data
    test = duffing_data(2, 100, 7)
    train = Dataset(train.x, train.u, train.ts, {**train.meta, "test_data": "t.npz"})
    seen = {}
    promote = loop.promote

    def spy(stage, out):
        seen["card"] = json.loads((stage / "card.json").read_text())
        seen["locked"] = out.with_name(f".{out.name}.lock").is_file()
        promote(stage, out)

    monkeypatch.setattr(loop, "promote", spy)
    out = tmp_path / "m"
    model = build_model("icndm", train, seed=1, **HP)
    res = fit(model, train, val, TrainConfig(**{**SMALL, "cert_samples": 0}), out,
              progress=False, test=test)
    assert seen["locked"] and "evaluation_test" in seen["card"]
    card = json.loads((out / "card.json").read_text())
    assert card["evaluation_test"] == seen["card"]["evaluation_test"]
    assert card["test_data"] == "t.npz"
    assert card["evaluation_test"] == evaluate(load_checkpoint(out)[0], test, 20)
    assert res.out_dir == out.resolve()
    with pytest.raises(ShapeError, match="test: expected 2 states and 1 inputs"):
        fit(model, train, val, TrainConfig(**SMALL), tmp_path / "n", progress=False,
            test=Dataset(test.x, np.concatenate([test.u, test.u], -1), test.ts, test.meta))
    assert not (tmp_path / "n").exists()
