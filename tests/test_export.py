"""Parity of the CasADi exports with torch autograd and the numpy plants (float64)."""

from __future__ import annotations

import json
import subprocess
import sys

import casadi as ca
import numpy as np
import pytest
import torch
from conftest import ROOT
from torch import nn

from icndm_mpc._core.errors import ConfigError, ExportError, ModelFileError, ShapeError
from icndm_mpc._core.resources import RESOURCES
from icndm_mpc.export import (
    EXPORTERS,
    PredictionModel,
    load_prediction_model,
    mlp_to_casadi,
    register_exporter,
    to_casadi,
)
from icndm_mpc.nn import DNN, ICNDM, ICODE, ControlSynthNODE, NeuralCDE, NeuralODE
from icndm_mpc.nn.base import DynamicsModel
from icndm_mpc.nn.mlp import mlp
from icndm_mpc.plants.base import rk4_zoh
from icndm_mpc.plants.pmsm import PMSMNominal, PMSMTruth, current_derivative, excite

TOL = 1e-12
TS = 1e-4


def rel(got, ref) -> float:
    """Max-norm relative error ``max|got - ref| / max|ref|``."""
    got, ref = np.asarray(got, dtype=float), np.asarray(ref, dtype=float)
    return float(np.max(np.abs(got - ref.reshape(got.shape))) / np.max(np.abs(ref)))


def torch_rk4(fun, x, u, ts, substeps):
    h = ts / substeps
    for _ in range(substeps):
        k1 = fun(x, u)
        k2 = fun(x + 0.5 * h * k1, u)
        k3 = fun(x + 0.5 * h * k2, u)
        k4 = fun(x + h * k3, u)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


def torch_reference(fun, x, u, ts, substeps):
    """``f``, ``x_next``, ``A``, ``B`` per sample by torch autograd (fun is batched)."""
    out = []
    for xi, ui in zip(torch.tensor(x), torch.tensor(u), strict=True):

        def step(a, b):
            return torch_rk4(fun, a[None], b[None], ts, substeps)[0]

        a_jac, b_jac = torch.func.jacrev(step, argnums=(0, 1))(xi, ui)
        with torch.no_grad():
            out.append(
                (
                    fun(xi[None], ui[None])[0].numpy(),
                    step(xi, ui).numpy(),
                    a_jac.detach().numpy(),
                    b_jac.detach().numpy(),
                )
            )
    return out


def assert_parity(pm: PredictionModel, fun, x, u, ts, substeps):
    FJ = pm.jacobians(ts, substeps)
    F = pm.discrete(ts, substeps=substeps)
    fJ = pm.continuous_jacobians()
    for (f_ref, xn_ref, a_ref, b_ref), xi, ui in zip(
        torch_reference(fun, x, u, ts, substeps), x, u, strict=True
    ):
        xn, a, b = FJ(xi, ui)
        assert rel(pm.f(xi, ui), f_ref) <= TOL
        assert rel(fJ(xi, ui)[0], f_ref) <= TOL
        assert rel(F(xi, ui), xn_ref) <= TOL
        assert rel(xn, xn_ref) <= TOL
        assert rel(a, a_ref) <= TOL
        assert rel(b, b_ref) <= TOL


# ------------------------------------------------------------------ data and models


@pytest.fixture(scope="module")
def pmsm_data():
    """Data-like PMSM states and inputs from the closed-loop excitation."""
    x, u = excite(2, 120, seed=3)
    idx = np.random.default_rng(0).choice(x.shape[1] - 1, 4, replace=False)
    return x[:, idx].reshape(-1, 2), u[:, idx].reshape(-1, 3), x, u


def pmsm_norm(x, u):
    dx = np.diff(x, axis=1) / TS
    return {
        "x_mean": x.reshape(-1, 2).mean(0),
        "x_std": x.reshape(-1, 2).std(0),
        "u_mean": u.reshape(-1, 3).mean(0),
        "u_std": u.reshape(-1, 3).std(0),
        "dx_scale": dx.reshape(-1, 2).std(0),
    }


MODELS = {
    "icndm": lambda n, m, norm: ICNDM(n, m, norm, hidden=(32, 32)),
    "icndm-softplus": lambda n, m, norm: ICNDM(n, m, norm, hidden=(8,), activation="softplus"),
    "icndm-silu": lambda n, m, norm: ICNDM(n, m, norm, hidden=(8,), activation="silu"),
    "icndm-relu": lambda n, m, norm: ICNDM(n, m, norm, hidden=(8,), activation="relu"),
    "icndm-sigmoid": lambda n, m, norm: ICNDM(n, m, norm, hidden=(8,), activation="sigmoid"),
    "icndm-bilinear": lambda n, m, norm: ICNDM(n, m, norm, hidden=(8,), bilinear=True),
    "icndm-bilinear-features": lambda n, m, norm: ICNDM(
        n, m, norm, hidden=(8,), bilinear=True, bilinear_features=4
    ),
    "icndm-flux": lambda n, m, norm: ICNDM(n, m, norm, flux_units=4),
    "icndm-flux-diss": lambda n, m, norm: ICNDM(n, m, norm, flux_units=4, dissipation_units=3),
    "node": lambda n, m, norm: NeuralODE(n, m, norm, hidden=(16, 16)),
    "icode": lambda n, m, norm: ICODE(n, m, norm, hidden=(16,)),
    "csode": lambda n, m, norm: ControlSynthNODE(n, m, norm, width=8),
    "dnn": lambda n, m, norm: DNN(n, m, norm, width=8, input_width=4),
}


def random_model(name: str, n: int, m: int, norm=None, seed: int = 0) -> DynamicsModel:
    torch.manual_seed(seed)
    model = MODELS[name](n, m, norm).double().eval()
    with torch.no_grad():  # move away from the structured initialisation (zero skew etc.)
        for p in model.parameters():
            p.add_(0.3 * torch.randn_like(p))
    return model


# ------------------------------------------------------------------ physics


@pytest.mark.parametrize("plant_cls", [PMSMNominal, PMSMTruth])
def test_physics_export_matches_numpy_plant(plant_cls, pmsm_data):
    plant = plant_cls()
    pm = to_casadi(plant)
    assert pm.state_names == ("i_d", "i_q") and pm.input_names == ("v_d", "v_q", "omega_e")
    assert pm.input_units == ("V", "V", "rad/s") and pm.n_exogenous == 1
    assert pm.metric is None
    rng = np.random.default_rng(1)
    x_rand = rng.uniform(-400, 400, (6, 2))
    u_rand = np.c_[rng.uniform(-170, 170, (6, 2)), rng.uniform(-1250, 1250, 6)]
    x_data, u_data, _, _ = pmsm_data
    for x, u in ((x_rand, u_rand), (x_data, u_data)):
        got = np.array(pm.f.map(len(x))(x.T, u.T)).T
        assert rel(got, plant.f(x, u)) <= TOL
        for k in (1, 10):
            ref = rk4_zoh(plant.f, x, u[:, None, :], TS, k)[:, 1]
            got = np.array(pm.discrete(TS, substeps=k).map(len(x))(x.T, u.T)).T
            assert rel(got, ref) <= TOL


def test_pmsm_truth_jacobians_match_torch_autograd(pmsm_data):
    plant = PMSMTruth()

    def fun(x, u):  # the same physics in torch, batched
        did, diq = current_derivative(
            x[:, 0], x[:, 1], u[:, 0], u[:, 1], u[:, 2], plant.motor_params, xp=torch
        )
        return torch.stack([did, diq], dim=1)

    x, u, _, _ = pmsm_data
    assert_parity(to_casadi(plant), fun, x[:3], u[:3], TS, 2)


def test_pmsm_nominal_continuous_jacobian_is_analytic():
    p = PMSMNominal().motor_params
    x, u = np.array([-120.0, 200.0]), np.array([10.0, 40.0, 900.0])
    _, a, b = to_casadi(PMSMNominal()).continuous_jacobians()(x, u)
    w = u[2]
    a_ref = [[-p.r_s / p.l_d, w * p.l_q / p.l_d], [-w * p.l_d / p.l_q, -p.r_s / p.l_q]]
    b_ref = [
        [1 / p.l_d, 0.0, p.l_q * x[1] / p.l_d],
        [0.0, 1 / p.l_q, -(p.l_d * x[0] + p.psi_p) / p.l_q],
    ]
    assert rel(a, a_ref) <= TOL
    assert rel(b, b_ref) <= TOL


# ------------------------------------------------------------------ neural models


@pytest.mark.parametrize("name", sorted(MODELS))
def test_neural_parity_random_states(name):
    rng = np.random.default_rng(5)
    n, m = 2, 3
    norm = {
        "x_mean": rng.normal(size=n),
        "x_std": rng.uniform(0.5, 2.0, n),
        "u_mean": rng.normal(size=m),
        "u_std": rng.uniform(0.5, 2.0, m),
        "dx_scale": rng.uniform(0.5, 2.0, n),
    }
    model = random_model(name, n, m, norm)
    pm = to_casadi(model)
    assert_parity(pm, model, rng.normal(size=(3, n)), rng.normal(size=(3, m)), 0.05, 3)


@pytest.mark.parametrize(
    "name",
    ["icndm", "icndm-bilinear", "icndm-bilinear-features", "icndm-flux", "icndm-flux-diss",
     "node", "icode", "csode", "dnn"],
)
@pytest.mark.parametrize("symbolic", ["SX", "MX"])
def test_neural_parity_pmsm_data(name, symbolic, pmsm_data):
    x, u, x_all, u_all = pmsm_data
    model = random_model(name, 2, 3, pmsm_norm(x_all, u_all), seed=2)
    pm = to_casadi(model, symbolic=symbolic)
    assert pm.symbolic == symbolic
    assert_parity(pm, model, x[:3], u[:3], TS, 1)


def test_icndm_metric_matches_torch():
    model = random_model("icndm", 3, 2, seed=4)
    pm = to_casadi(model)
    x = np.random.default_rng(2).normal(size=(5, 3))
    ref = model.metric(torch.tensor(x)).detach().numpy()
    for xi, mi in zip(x, ref, strict=True):
        got = np.array(pm.metric(xi))
        assert rel(got, mi) <= TOL
        assert np.all(np.linalg.eigvalsh(got) >= model.metric_eps * (1 - 1e-12))


def test_icndm_flux_metric_matches_torch():
    model = random_model("icndm-flux", 2, 3, seed=4)
    pm = to_casadi(model, symbolic="MX")
    x = np.random.default_rng(2).normal(size=(5, 2))
    ref = model.metric(torch.tensor(x)).detach().numpy()
    for xi, mi in zip(x, ref, strict=True):
        assert rel(np.array(pm.metric(xi)), mi) <= TOL
    # the MX graph (symbolicqr solve) expands to SX with the same values
    f = pm.discrete(TS)
    xi, ui = x[0], np.array([0.1, -0.2, 0.3])
    assert rel(np.array(f.expand()(xi, ui)), np.array(f(xi, ui))) <= TOL


def test_models_without_metric_have_none():
    assert to_casadi(random_model("node", 2, 1)).metric is None


def test_names_and_card():
    model = random_model("icndm", 2, 3)
    pm = to_casadi(
        model,
        state_names=["i_d", "i_q"],
        input_names=["v_d", "v_q", "omega_e"],
        state_units=["A", "A"],
        input_units=["V", "V", "rad/s"],
        n_exogenous=1,
    )
    card = pm.card
    assert card["model_type"] == "icndm" and card["n_exogenous"] == 1
    assert card["hparams"] == model.hparams() and card["has_metric"]
    json.dumps(card)
    with pytest.raises(ShapeError, match="expected 2 entries"):
        to_casadi(model, state_names=["a"])
    with pytest.raises(ConfigError, match=r"n_exogenous: expected an integer in \[0, 3\]"):
        to_casadi(model, n_exogenous=4)


def test_register_exporter_for_a_new_model_type():
    class Residual(DynamicsModel):
        model_type = "test_residual_node"

        def __init__(self):
            super().__init__(2, 1)
            self.net = mlp(3, 2, (6,), "tanh")

        def f_normalized(self, xn, un):
            return -xn + self.net(torch.cat([xn, un], dim=-1))

    with pytest.raises(ExportError, match="test_residual_node"):
        to_casadi(Residual())

    @register_exporter("test_residual_node")
    def _residual(model, xn, un):
        return -xn + mlp_to_casadi(model.net, ca.vertcat(xn, un))

    try:
        torch.manual_seed(0)
        model = Residual().double()
        rng = np.random.default_rng(0)
        assert_parity(to_casadi(model), model, rng.normal(size=(2, 2)), rng.normal(size=(2, 1)),
                      0.1, 2)
    finally:
        EXPORTERS.pop("test_residual_node")


# ------------------------------------------------------------------ mlp_to_casadi and errors


def test_softplus_beta_threshold_semantics():
    seq = nn.Sequential(nn.Linear(1, 1), nn.Softplus(beta=2.0, threshold=3.0)).double()
    with torch.no_grad():
        seq[0].weight.fill_(1.0)
        seq[0].bias.zero_()
    z = ca.SX.sym("z")
    fun = ca.Function("g", [z], [mlp_to_casadi(seq, z)])
    for v in (-30.0, -1.0, 0.3, 1.49, 1.51, 40.0):  # both sides of beta * x = threshold
        ref = seq(torch.tensor([[v]], dtype=torch.float64)).item()
        assert abs(float(fun(v)) - ref) <= TOL * max(1.0, abs(ref))


@pytest.mark.parametrize("layer", [nn.LayerNorm(4), nn.Dropout(0.1), nn.GELU()])
def test_unsupported_layer_raises_naming_it(layer):
    seq = nn.Sequential(nn.Linear(2, 4), layer, nn.Linear(4, 1))
    with pytest.raises(ExportError, match=rf"net\.1: layer {type(layer).__name__}"):
        mlp_to_casadi(seq, ca.SX.sym("z", 2), "net")


def test_layer_width_mismatch_is_a_shape_error():
    with pytest.raises(ShapeError, match=r"expected input \(3, 1\)"):
        mlp_to_casadi(mlp(3, 1, (4,)), ca.MX.sym("z", 2))


def test_non_exportable_objects():
    with pytest.raises(ExportError, match="expected a DynamicsModel"):
        to_casadi("not a model")
    with pytest.raises(ExportError, match="expected a DynamicsModel"):
        to_casadi(nn.Linear(2, 2))
    with pytest.raises(ExportError, match="controlled differential equation"):
        to_casadi(NeuralCDE(2, 3))
    with pytest.raises(ConfigError, match="symbolic"):
        to_casadi(PMSMNominal(), symbolic="DM")


def test_step_settings_are_validated_and_cached():
    pm = to_casadi(PMSMNominal())
    assert pm.discrete(TS, substeps=2) is pm.discrete(TS, "rk4", 2)
    assert pm.jacobians(TS, 2) is pm.jacobians(TS, 2)
    assert pm.discrete(TS) is not pm.discrete(2 * TS)
    with pytest.raises(ConfigError, match="ts: expected a finite number > 0"):
        pm.discrete(0.0)
    with pytest.raises(ConfigError, match=r"substeps: expected an integer in \[1, "):
        pm.discrete(TS, substeps=0)
    with pytest.raises(ConfigError, match="method: expected one of"):
        pm.discrete(TS, method="rk45")
    F = pm.discrete(TS)
    assert F.name_in() == ["x", "u"] and F.name() == "F"
    assert pm.jacobians(TS).name_out() == ["x_next", "A", "B"]


def test_euler_step_is_one_forward_euler_step():
    pm = to_casadi(PMSMNominal())
    x, u = np.array([10.0, -50.0]), np.array([5.0, 20.0, 600.0])
    ref = x + 3 * TS * PMSMNominal().f(x[None], u[None])[0]
    assert rel(pm.discrete(3 * TS, method="euler")(x, u), ref) <= TOL


# ------------------------------------------------------------------ files


def test_save_load_roundtrip_and_fresh_process(tmp_path):
    model = random_model("icndm", 2, 3, seed=7)
    pm = to_casadi(model, state_names=["i_d", "i_q"], n_exogenous=1)
    path = pm.save(tmp_path / "m.casadi", ts=TS, substeps=2)
    card = json.loads((tmp_path / "m.json").read_text())
    assert card["ts"] == TS and card["substeps"] == 2 and card["main"] == "F"
    x, u = np.array([0.3, -1.2]), np.array([0.5, 2.0, -0.7])
    ref = pm.jacobians(TS, 2)(x, u)

    back = load_prediction_model(path)
    assert back.state_names == ("i_d", "i_q") and back.n_exogenous == 1
    assert back.hash == pm.hash
    assert np.array_equal(np.array(back.f(x, u)), np.array(pm.f(x, u)))
    for got, want in zip(back.jacobians(TS, 2)(x, u), ref, strict=True):
        assert np.array_equal(np.array(got), np.array(want))
    assert np.array_equal(np.array(back.metric(x)), np.array(pm.metric(x)))

    script = (
        "import sys, json, casadi\n"
        f"F = casadi.Function.load({str(path)!r})\n"
        f"y = F({x.tolist()!r}, {u.tolist()!r})\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'icndm_mpc'))\n"
        "print(json.dumps({'y': y.full().ravel().tolist(), 'names': F.name_in(), 'bad': bad}))\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=120, check=True
    )
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["names"] == ["x", "u"] and out["bad"] == []
    assert out["y"] == np.array(ref[0]).ravel().tolist()


def test_save_continuous_and_load(tmp_path):
    pm = to_casadi(PMSMTruth())
    back = PredictionModel.load(pm.save(tmp_path / "truth.casadi"))
    x, u = np.array([-100.0, 150.0]), np.array([20.0, 60.0, 1000.0])
    assert np.array_equal(np.array(back.f(x, u)), np.array(pm.f(x, u)))
    assert back.card["source"] == "plant:PMSMTruth" and back.metric is None


def test_foreign_and_corrupt_files_raise_model_file_error(tmp_path):
    with pytest.raises(ModelFileError, match="found none"):
        PredictionModel.load(tmp_path / "missing.casadi")
    (tmp_path / "empty.casadi").write_bytes(b"")
    with pytest.raises(ModelFileError, match="empty file"):
        PredictionModel.load(tmp_path / "empty.casadi")
    (tmp_path / "junk.casadi").write_bytes(b"not a casadi file at all " * 10)
    with pytest.raises(ModelFileError, match="could not read it"):
        PredictionModel.load(tmp_path / "junk.casadi")
    x = ca.SX.sym("x")
    ca.Function("g", [x], [2 * x]).save(str(tmp_path / "foreign.casadi"))
    with pytest.raises(ModelFileError):
        PredictionModel.load(tmp_path / "foreign.casadi")
    good = to_casadi(PMSMNominal()).save(tmp_path / "good.casadi", ts=TS)
    data = good.read_bytes()
    (tmp_path / "cut.casadi").write_bytes(data[: len(data) // 2])
    with pytest.raises(ModelFileError):
        PredictionModel.load(tmp_path / "cut.casadi")


# ------------------------------------------------------------------ C code


def _assert_c_matches(pm, code, x, u, substeps):
    F, FJ = pm.discrete(TS, substeps=substeps), pm.jacobians(TS, substeps)
    for xi, ui in zip(x, u, strict=True):
        assert rel(code.F(xi, ui), F(xi, ui)) <= TOL
        for got, want in zip(code.FJ(xi, ui), FJ(xi, ui), strict=True):
            assert rel(got, want) <= TOL


def test_generated_c_matches_and_is_cached(tmp_path, pmsm_data):
    x, u, x_all, u_all = pmsm_data
    model = random_model("icndm", 2, 3, pmsm_norm(x_all, u_all), seed=1)
    pm = to_casadi(model)
    code = pm.generate_c(tmp_path, TS, 2)
    assert code.compiled and code.library.exists() and code.source.suffix == ".c"
    _assert_c_matches(pm, code, x[:4], u[:4], 2)
    again = pm.generate_c(tmp_path, TS, 2)
    assert not again.compiled and again.library == code.library
    # a fresh PredictionModel of the same network finds the library on disk
    other = to_casadi(model).generate_c(tmp_path, TS, 2)
    assert not other.compiled and other.library == code.library
    assert pm.generate_c(tmp_path, TS, 3).library != code.library


@pytest.mark.slow
def test_generated_c_expanded_and_physics(tmp_path, pmsm_data):
    x, u, x_all, u_all = pmsm_data
    small = to_casadi(random_model("icndm-silu", 2, 3, pmsm_norm(x_all, u_all), seed=3))
    code = small.generate_c(tmp_path, TS, 1, expand=True)
    assert code.library != small.generate_c(tmp_path, TS, 1).library
    _assert_c_matches(small, code, x[:3], u[:3], 1)
    truth = to_casadi(PMSMTruth())
    _assert_c_matches(truth, truth.generate_c(tmp_path, TS, 4), x[:3], u[:3], 4)


# ------------------------------------------------------------------ CLI


def test_cli_export_checkpoint(tmp_path, capsys):
    from icndm_mpc.cli import main
    from icndm_mpc.training import save_checkpoint

    torch.manual_seed(0)
    model = random_model("icndm", 2, 3, seed=9)
    meta = {
        "system": "pmsm",
        "state_names": ["i_d", "i_q"],
        "input_names": ["v_d", "v_q", "omega_e"],
        "state_units": ["A", "A"],
        "input_units": ["V", "V", "rad/s"],
        "exogenous_inputs": ["omega_e"],
    }
    save_checkpoint(model.float(), tmp_path / "model", dataset_meta=meta, ts=TS)
    out = tmp_path / "out" / "icndm.casadi"
    rc = main(["export", str(tmp_path / "model"), "--ts", "1e-4", "--substeps", "2",
               "--out", str(out), "--c-code", str(tmp_path / "c")])
    assert rc == 0 and "wrote" in capsys.readouterr().out
    card = json.loads(out.with_suffix(".json").read_text())
    assert card["input_names"] == meta["input_names"] and card["n_exogenous"] == 1
    assert list((tmp_path / "c").glob("*.so"))
    # the reference: the checkpoint's float32 weights, evaluated in float64 by torch
    ref_model = model.double()
    x, u = np.array([30.0, -60.0]), np.array([4.0, -9.0, 700.0])
    with torch.no_grad():
        ref = torch_rk4(ref_model, torch.tensor(x)[None], torch.tensor(u)[None], TS, 2)[0]
    script = (
        "import sys, json, casadi\n"
        f"F = casadi.Function.load({str(out)!r})\n"
        f"y = F({x.tolist()!r}, {u.tolist()!r}).full().ravel().tolist()\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'icndm_mpc'))\n"
        "print(json.dumps({'y': y, 'bad': bad}))\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=120, check=True
    )
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    assert got["bad"] == []
    assert rel(got["y"], ref.numpy()) <= TOL
    assert main(["export", str(tmp_path / "nope"), "--ts", "1e-4", "--out", str(out)]) == 2
    assert main(["export", str(tmp_path / "model"), "--ts", "-1", "--out", str(out)]) == 2


# ------------------------------------------------------------------ examples


def _example(name: str):
    import importlib.util

    path = ROOT / "examples" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"example_{name}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def exported_icndm(pmsm_data):
    _, _, x_all, u_all = pmsm_data
    model = random_model("icndm", 2, 3, pmsm_norm(x_all, u_all), seed=11)
    return model, to_casadi(model, n_exogenous=1)


def _torch_rollout(model, x0, v, omega_e, substeps):
    x = torch.tensor(x0, dtype=torch.float64)[None]
    out = [x[0].numpy()]
    with torch.no_grad():
        for vk in v:
            u = torch.tensor([[vk[0], vk[1], omega_e]], dtype=torch.float64)
            x = torch_rk4(model, x, u, TS, substeps)
            out.append(x[0].numpy())
    return np.array(out)


def test_example_opti_with_physics_and_icndm(exported_icndm):
    ex = _example("opti_tracking")
    u_max = 300.0 / np.sqrt(3.0)
    plant = PMSMNominal()
    F = to_casadi(plant).discrete(TS, substeps=2)
    ref = np.array([-50.0, 150.0])
    res = ex.solve_tracking(F, np.zeros(2), ref, 600.0, n_horizon=8)
    assert res["status"] == "Solve_Succeeded"
    assert np.all(np.hypot(*res["u"]) <= u_max * (1 + 1e-6))
    # the prediction is the plant's own rollout under the optimal voltages
    u_full = np.c_[res["u"].T, np.full(8, 600.0)]
    sim = rk4_zoh(plant.f, np.zeros((1, 2)), u_full[None], TS, 2)[0]
    assert rel(res["x"].T, sim) <= 1e-8
    assert np.linalg.norm(sim[-1] - ref) < 0.7 * np.linalg.norm(ref)

    model, pm = exported_icndm
    res = ex.solve_tracking(pm.discrete(TS), np.array([20.0, -30.0]), ref, 600.0, n_horizon=5)
    assert res["status"] == "Solve_Succeeded"
    assert np.all(np.hypot(*res["u"]) <= u_max * (1 + 1e-6))
    rollout = _torch_rollout(model, [20.0, -30.0], res["u"].T, 600.0, 1)
    assert rel(res["x"].T, rollout) <= 1e-8  # equality constraints solved to IPOPT's tolerance


@pytest.mark.slow
def test_example_do_mpc_with_exported_icndm(exported_icndm):
    pytest.importorskip("do_mpc")
    ex = _example("do_mpc_tracking")
    u_max = 300.0 / np.sqrt(3.0)
    model, pm = exported_icndm
    x0, ref = np.array([20.0, -30.0]), np.array([-50.0, 150.0])
    res = ex.closed_loop(pm.discrete(TS), TS, x0, ref, 600.0, steps=3, n_horizon=5)
    assert np.all(np.hypot(*res["u"].T) <= u_max * (1 + 1e-6))
    # do-mpc's simulator steps the exported model: exactly the torch ICNDM's RK4 step
    assert rel(res["x"], _torch_rollout(model, x0, res["u"], 600.0, 1)) <= TOL

    plant = PMSMNominal()
    res = ex.closed_loop(to_casadi(plant).discrete(TS, substeps=2), TS, np.zeros(2), ref, 600.0,
                         steps=6, n_horizon=8)
    u_full = np.c_[res["u"], np.full(6, 600.0)]
    assert rel(res["x"], rk4_zoh(plant.f, np.zeros((1, 2)), u_full[None], TS, 2)[0]) <= TOL
    assert np.linalg.norm(res["x"][-1] - ref) < 0.8 * np.linalg.norm(ref)


# ------------------------------------------------------- one RK4, shipped models, lazy import


@pytest.mark.parametrize("name", ["icndm", "icndm-flux", "icndm-flux-diss", "node", "dnn"])
def test_exported_step_is_the_torch_rollout(name, pmsm_data):
    """The exported discrete step (CasADi) is the map the torch rollout trains on (float64)."""
    _, _, x_all, u_all = pmsm_data
    model = random_model(name, 2, 3, pmsm_norm(x_all, u_all), seed=5)
    F = to_casadi(model).discrete(TS, substeps=3)
    x0, u = x_all[0, 0], u_all[0, :6]
    with torch.no_grad():
        ref = model.rollout(torch.tensor(x0[None]), torch.tensor(u[None]), TS, substeps=3)[0]
    x = [x0]
    for uk in u:
        x.append(np.array(F(x[-1], uk)).ravel())
    assert rel(np.array(x), ref.numpy()) <= TOL


@pytest.mark.parametrize("shipped", ["pmsm_icndm", "pmsm_node", "gem_icndm"])
def test_shipped_checkpoints_export_and_reload(shipped, tmp_path):

    from icndm_mpc.export import export_checkpoint

    src = RESOURCES / "models" / shipped
    pm, path, _ = export_checkpoint(src, tmp_path / "m.casadi", TS, 2)
    back = load_prediction_model(path)
    x, u = np.array([-20.0, 40.0]), np.array([10.0, 30.0, 800.0])
    assert np.array_equal(np.array(back.discrete(TS, substeps=2)(x, u)),
                          np.array(pm.discrete(TS, substeps=2)(x, u)))
    assert (back.metric is not None) == shipped.endswith("icndm")


def test_shipped_gem_export_file_matches_a_fresh_export():
    """models/gem_icndm/export.casadi (an older file) loads and equals a fresh export."""

    from icndm_mpc.training import load_checkpoint

    src = RESOURCES / "models" / "gem_icndm"
    shipped = load_prediction_model(src / "export.casadi")
    card = json.loads((src / "export.json").read_text())
    ts, substeps = card["ts"], card["substeps"]
    model, _ = load_checkpoint(src)
    fresh = to_casadi(model.double(), n_exogenous=1)
    rng = np.random.default_rng(0)
    for _ in range(3):
        x, u = rng.normal(0, 3, 2), np.r_[rng.normal(0, 20, 2), 300.0]
        assert rel(shipped.discrete(ts, substeps=substeps)(x, u),
                   fresh.discrete(ts, substeps=substeps)(x, u)) <= TOL
        assert rel(shipped.metric(x), fresh.metric(x)) <= TOL


def test_export_imports_no_torch(tmp_path):
    """Loading and evaluating an exported model needs CasADi only: no torch, osqp, matplotlib."""

    from icndm_mpc.export import export_checkpoint

    models = RESOURCES / "models"
    path = export_checkpoint(models / "pmsm_icndm", tmp_path / "pmsm.casadi", TS, 2)[1]
    script = (
        "import sys, json\n"
        "import icndm_mpc.export as ex\n"
        f"pm = ex.PredictionModel.load({str(path)!r})\n"
        f"gem = ex.load_prediction_model({str(models / 'gem_icndm' / 'export.casadi')!r})\n"
        "x, u = [-20.0, 40.0], [10.0, 30.0, 800.0]\n"
        "y = pm.discrete(1e-4, substeps=2)(x, u).full().ravel().tolist()\n"
        "a = pm.jacobians(1e-4, 2)(x, u)[1].full().ravel().tolist()\n"
        "g = gem.f(x, u).full().ravel().tolist()\n"
        "heavy = sorted({'torch', 'osqp', 'matplotlib', 'control'} & set(sys.modules))\n"
        "print(json.dumps({'y': y, 'a': a, 'g': g, 'heavy': heavy}))\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=120, check=True
    )
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["heavy"] == []
    assert np.all(np.isfinite(out["y"] + out["a"] + out["g"]))
    ref = load_prediction_model(path).discrete(TS, substeps=2)([-20.0, 40.0], [10.0, 30.0, 800.0])
    assert out["y"] == np.array(ref).ravel().tolist()
