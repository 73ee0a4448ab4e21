"""Baseline models: structure, export parity, fitting a linear plant, checkpoint round trip."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from icndm_mpc._core.errors import ConfigError, ExportError
from icndm_mpc.data import Dataset, Normalization
from icndm_mpc.nn import MODEL_TYPES
from icndm_mpc.nn.baselines import BASELINES, DNN, ControlSynthNODE, NeuralCDE
from icndm_mpc.plants.base import System

torch.set_num_threads(1)

ODE_BASELINES = ["node", "icode", "csode", "dnn"]
ALL = ["node", "ncde", "icode", "csode", "dnn"]

# Small architectures: the tests check the classes, not capacity.
SMALL = {
    "node": {"hidden": [16, 16]},
    "ncde": {"latent": 16, "hidden": [32]},
    "icode": {"hidden": [16]},
    "csode": {"width": 16, "input_hidden": [8]},
    "dnn": {"width": 16, "input_width": 4},
}


def _norm(n: int, m: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(3)
    return {
        "x_mean": rng.normal(size=n),
        "x_std": rng.uniform(0.5, 2.0, n),
        "u_mean": rng.normal(size=m),
        "u_std": rng.uniform(0.5, 2.0, m),
        "dx_scale": rng.uniform(0.5, 2.0, n),
    }


def _model(kind: str, n: int = 3, m: int = 2, seed: int = 0) -> torch.nn.Module:
    torch.manual_seed(seed)
    return MODEL_TYPES[kind](n, m, norm=_norm(n, m), **SMALL[kind]).double()


def test_registry_holds_every_baseline() -> None:
    for kind, cls in BASELINES.items():
        assert MODEL_TYPES[kind] is cls
        assert cls.model_type == kind
    assert sorted(BASELINES) == sorted(ALL)


@pytest.mark.parametrize("kind", ALL)
def test_hparams_rebuild_the_same_architecture(kind: str) -> None:
    model = _model(kind)
    clone = type(model)(3, 2, norm=_norm(3, 2), **model.hparams())
    assert [p.shape for p in clone.parameters()] == [p.shape for p in model.parameters()]


@pytest.mark.parametrize(
    ("kind", "bad"),
    [
        ("node", {"hidden": [0]}),
        ("node", {"activation": "gelu"}),
        ("icode", {"hidden": [4.5]}),
        ("csode", {"activations": []}),
        ("csode", {"width": 0}),
        ("dnn", {"eps": -1.0}),
        ("ncde", {"latent": 0}),
    ],
)
def test_bad_hparams_raise_config_error(kind: str, bad: dict) -> None:
    with pytest.raises(ConfigError):
        MODEL_TYPES[kind](2, 1, **bad)


def test_icode_is_exactly_affine_in_u() -> None:
    model = _model("icode")
    x = torch.randn(6, 3, dtype=torch.float64)
    u1, u2 = torch.randn(6, 2, dtype=torch.float64), torch.randn(6, 2, dtype=torch.float64)
    z = torch.zeros(6, 2, dtype=torch.float64)
    # affine: f(x, u1 + u2) + f(x, 0) == f(x, u1) + f(x, u2)
    lhs = model(x, u1 + u2) + model(x, z)
    rhs = model(x, u1) + model(x, u2)
    torch.testing.assert_close(lhs, rhs, rtol=0, atol=1e-12)
    assert (model(x, u1) - model(x, u2)).abs().max() > 1e-3  # the input does act


def test_csode_input_term_does_not_depend_on_x() -> None:
    model = _model("csode")
    assert isinstance(model, ControlSynthNODE)
    x1, x2 = torch.randn(5, 3, dtype=torch.float64), torch.randn(5, 3, dtype=torch.float64)
    u1, u2 = torch.randn(5, 2, dtype=torch.float64), torch.randn(5, 2, dtype=torch.float64)
    torch.testing.assert_close(
        model(x1, u1) - model(x1, u2), model(x2, u1) - model(x2, u2), rtol=0, atol=1e-12
    )


def test_dnn_linear_part_is_hurwitz_for_any_parameters() -> None:
    model = _model("dnn", n=4)
    assert isinstance(model, DNN)
    norm = _norm(4, 2)
    for seed in range(20):
        g = torch.Generator().manual_seed(seed)
        with torch.no_grad():
            model.a_sym.copy_(3.0 * torch.randn(4, 4, generator=g, dtype=torch.float64))
            model.a_skew.copy_(3.0 * torch.randn(4, 4, generator=g, dtype=torch.float64))
        a = model.hurwitz_matrix().detach().numpy()
        sym = np.linalg.eigvalsh(a + a.T)
        assert sym.max() <= -2 * 0.01 + 1e-9  # A + A^T <= -2 eps I by construction
        # in physical units the linear part is diag(dx_scale) A diag(1 / x_std): still Hurwitz
        phys = np.diag(norm["dx_scale"]) @ a @ np.diag(1.0 / norm["x_std"])
        assert np.linalg.eigvals(phys).real.max() < 0


def test_ncde_is_causal_and_has_no_vector_field() -> None:
    model = _model("ncde")
    assert isinstance(model, NeuralCDE)
    x0 = torch.randn(3, 3, dtype=torch.float64)
    u = torch.randn(3, 9, 2, dtype=torch.float64)
    base = model.rollout(x0, u, 0.1)
    assert base.shape == (3, 10, 3)
    torch.testing.assert_close(base[:, 0], x0, rtol=0, atol=0)
    for k in (0, 4, 8):
        v = u.clone()
        v[:, k] += 1.0
        moved = model.rollout(x0, v, 0.1)
        # x_0 .. x_k cannot see u_k (it acts on [t_k, t_{k+1})); x_{k+1} must
        torch.testing.assert_close(moved[:, : k + 1], base[:, : k + 1], rtol=0, atol=0)
        assert (moved[:, k + 1] - base[:, k + 1]).abs().max() > 1e-6
    with pytest.raises(NotImplementedError, match="rollout"):
        model(x0, u[:, 0])


@pytest.mark.parametrize("kind", ODE_BASELINES)
def test_export_matches_torch(kind: str) -> None:
    from icndm_mpc.export import to_casadi

    model = _model(kind)
    pm = to_casadi(model)
    rng = np.random.default_rng(1)
    for _ in range(5):
        x, u = rng.normal(size=3) * 2, rng.normal(size=2) * 2
        want = model(torch.tensor(x[None]), torch.tensor(u[None])).detach().numpy()[0]
        np.testing.assert_allclose(np.asarray(pm.f(x, u)).ravel(), want, rtol=1e-12, atol=1e-12)


def test_ncde_export_is_refused() -> None:
    from icndm_mpc.export import to_casadi

    with pytest.raises(ExportError, match="ncde"):
        to_casadi(_model("ncde"))


# ------------------------------------------------------------------ fitting a linear plant


class _Linear(System):
    """``xdot = A x + B u``: a lightly damped oscillator with one input (exact, linear)."""

    name = "linear_test"
    state_names = ("p", "v")
    state_units = ("1", "1/s")
    input_names = ("u",)
    input_units = ("1",)
    default_ts = 0.1
    default_substeps = 4
    A = np.array([[0.0, 1.0], [-1.0, -0.4]])
    B = np.array([[0.0], [1.0]])

    def f(self, x: np.ndarray, u: np.ndarray, t: float = 0.0) -> np.ndarray:
        return x @ self.A.T + u @ self.B.T


def _linear_data(n_traj: int, n_steps: int, seed: int) -> Dataset:
    rng = np.random.default_rng(seed)
    # piecewise-constant inputs held 5 samples, random initial states
    levels = rng.uniform(-1, 1, size=(n_traj, n_steps // 5 + 1, 1))
    u = np.repeat(levels, 5, axis=1)[:, :n_steps]
    x0 = rng.uniform(-1, 1, size=(n_traj, 2))
    plant = _Linear()
    x = plant.simulate(x0, u)
    meta = {
        "system": plant.name,
        "state_names": list(plant.state_names),
        "input_names": list(plant.input_names),
        "exogenous_inputs": [],
    }
    return Dataset(x, u, plant.default_ts, meta)


@pytest.fixture(scope="module")
def fitted() -> dict:
    """Each baseline trained on the linear plant with one small, common budget."""
    from icndm_mpc.training import TrainConfig, evaluate, fit

    train, val, test = (_linear_data(n, 60, s) for n, s in ((12, 0), (3, 1), (3, 2)))
    norm = Normalization.from_dataset(train)
    out = {}
    for kind in ALL:
        torch.manual_seed(0)
        model = MODEL_TYPES[kind](2, 1, norm=norm.as_dict(), **SMALL[kind])
        before = evaluate(model, test, HORIZON)["mse_h"]
        result = fit(model, train, val, TrainConfig(**LINEAR_BUDGET), progress=False)
        model = result.model
        out[kind] = {
            "model": model,
            "result": result,
            "before": before,
            "after": evaluate(model, test, HORIZON)["mse_h"],
            "test": test,
            "l_pred": [h["l_pred"] for h in result.history],
        }
    return out


# One budget for every model; windows as long as the evaluated horizon.
HORIZON = 10
LINEAR_BUDGET = {
    "epochs": 20,
    "steps_per_epoch": 10,
    "window": HORIZON,
    "batch_size": 128,
    "lr": 2e-2,
    "val_horizon": HORIZON,
    "val_windows": 16,
    "cert_samples": 0,
    "seed": 0,
}


@pytest.mark.slow
@pytest.mark.parametrize("kind", ALL)
def test_baseline_fits_linear_plant(fitted: dict, kind: str) -> None:
    rec = fitted[kind]
    # 10-step (1 s) rollout error on unseen trajectories: far below the untrained model, and small
    # against the unit variance of the normalised states
    msg = f"{kind}: before {rec['before']:.3g}, after {rec['after']:.3g}, L_pred {rec['l_pred']}"
    assert rec["l_pred"][-1] < 0.05 * rec["l_pred"][0], msg  # the training loss drops a lot
    assert rec["after"] < 0.01 * rec["before"], msg
    assert rec["after"] < 5e-3, msg


@pytest.mark.parametrize("kind", ALL)
def test_checkpoint_round_trip(fitted: dict, kind: str, tmp_path) -> None:
    from icndm_mpc.training import load_model, save_checkpoint

    model = fitted[kind]["model"]
    test = fitted[kind]["test"]
    loaded = load_model(save_checkpoint(model, tmp_path / kind))
    assert type(loaded) is type(model)
    assert loaded.hparams() == model.hparams()
    x0 = torch.as_tensor(test.x[:, 0], dtype=torch.float32)
    u = torch.as_tensor(test.u[:, :15], dtype=torch.float32)
    with torch.no_grad():
        a = model.float().rollout(x0, u, test.ts)
        b = loaded.float().rollout(x0, u, test.ts)
    torch.testing.assert_close(a, b, rtol=0, atol=0)
