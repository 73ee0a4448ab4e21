"""ICNDM module: forward pass, metric, normalisation, held-input rollout."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import torch

from icndm_mpc._core.errors import ConfigError, ShapeError
from icndm_mpc.nn import ICNDM, MODEL_TYPES

torch.set_num_threads(1)

NORM = {
    "x_mean": np.array([1.0, -2.0]),
    "x_std": np.array([2.0, 0.5]),
    "u_mean": np.array([0.5]),
    "u_std": np.array([3.0]),
    "dx_scale": np.array([4.0, 0.25]),
}


def test_the_registry_builds_an_icndm_with_the_training_splits_normalisation():
    from icndm_mpc.data import simulate_dataset
    from icndm_mpc.training import build_model

    ds = simulate_dataset("vanderpol", 2, 40, seed=0)
    m = build_model("icndm", ds, seed=0)
    assert isinstance(m, MODEL_TYPES["icndm"]) and isinstance(m, ICNDM)
    x = ds.x.reshape(-1, ds.x.shape[-1])
    np.testing.assert_allclose(m.x_mean.numpy(), x.mean(0), rtol=1e-6)
    np.testing.assert_allclose(m.x_std.numpy(), x.std(0), rtol=1e-5)
    # the same seed gives the same weights, another seed others
    same, other = build_model("icndm", ds, seed=0), build_model("icndm", ds, seed=1)
    w = [p.detach() for p in m.parameters()]
    assert all(torch.equal(a, b.detach()) for a, b in zip(w, same.parameters(), strict=True))
    assert not all(torch.equal(a, b.detach()) for a, b in zip(w, other.parameters(),
                                                             strict=True))


def test_forward_is_scaled_field_of_normalised_inputs():
    torch.manual_seed(0)
    m = ICNDM(2, 1, NORM).double()
    x = torch.randn(7, 2, dtype=torch.float64)
    u = torch.randn(7, 1, dtype=torch.float64)
    xn = (x - torch.tensor(NORM["x_mean"])) / torch.tensor(NORM["x_std"])
    un = (u - torch.tensor(NORM["u_mean"])) / torch.tensor(NORM["u_std"])
    want = torch.tensor(NORM["dx_scale"]) * m.field(torch.cat([xn, m.encoder(un)], -1))
    torch.testing.assert_close(m(x, u), want, rtol=0, atol=0)


def test_metric_positive_definite_for_random_weights():
    for seed in range(5):
        torch.manual_seed(seed)
        m = ICNDM(3, 2, metric_eps=0.05).double()
        with torch.no_grad():
            for p in m.metric_net.parameters():
                p.normal_(0.0, 3.0)  # far from the L = I initialisation
        z = 4.0 * torch.randn(500, 3, dtype=torch.float64)
        with torch.no_grad():
            mm = m.metric_normalized(z)
        torch.testing.assert_close(mm, mm.transpose(-1, -2), rtol=0, atol=0)
        ev = torch.linalg.eigvalsh(mm)
        assert float(ev.min()) >= 0.05 * (1 - 1e-9)


def test_metric_formula_row_major_lower_triangle():
    torch.manual_seed(1)
    m = ICNDM(3, 1, metric_eps=0.2).double()
    z = torch.randn(4, 3, dtype=torch.float64)
    vec = m.metric_net(z)
    low = torch.zeros(4, 3, 3, dtype=torch.float64)
    k = 0
    for i in range(3):
        for j in range(i + 1):
            low[:, i, j] = vec[:, k]
            k += 1
    want = low @ low.transpose(-1, -2) + 0.2 * torch.eye(3, dtype=torch.float64)
    torch.testing.assert_close(m.metric_normalized(z), want)
    # metric(x) is the same formula on normalised states.
    m2 = ICNDM(2, 1, NORM).double()
    x = torch.randn(3, 2, dtype=torch.float64)
    zx = (x - torch.tensor(NORM["x_mean"])) / torch.tensor(NORM["x_std"])
    torch.testing.assert_close(m2.metric(x), m2.metric_normalized(zx))


def test_initial_metric_is_near_identity():
    m = ICNDM(2, 1, metric_eps=0.1)
    with torch.no_grad():
        for layer in m.metric_net:
            if isinstance(layer, torch.nn.Linear):
                layer.weight.zero_()
    torch.testing.assert_close(m.metric_normalized(torch.zeros(1, 2)), 1.1 * torch.eye(2)[None])


def test_bad_shapes_and_settings_are_rejected():
    m = ICNDM(2, 1)
    with pytest.raises(ShapeError, match=r"expected shape \(B, 2\)"):
        m(torch.zeros(3, 3), torch.zeros(3, 1))
    with pytest.raises(ShapeError, match=r"u: expected shape \(3, 1\)"):
        m(torch.zeros(3, 2), torch.zeros(2, 1))
    with pytest.raises(ConfigError, match="metric_eps"):
        ICNDM(2, 1, metric_eps=0.0)
    with pytest.raises(ConfigError, match="activation"):
        ICNDM(2, 1, activation="gelu")
    with pytest.raises(ConfigError, match="hidden"):
        ICNDM(2, 1, hidden=(0,))
    with pytest.raises(ShapeError, match="x_std"):
        ICNDM(2, 1, {"x_std": np.ones(3)})


def _linear_icndm(a: np.ndarray, b: np.ndarray) -> ICNDM:
    """An ICNDM whose field is exactly xdot = a x + b u (affine nets, identity normalisation)."""
    n, m = b.shape
    model = ICNDM(n, m, latent=m, hidden=(), encoder_hidden=(), metric_hidden=()).double()
    with torch.no_grad():
        model.encoder[0].weight.copy_(torch.eye(m))
        model.encoder[0].bias.zero_()
        model.field[0].weight.copy_(torch.as_tensor(np.hstack([a, b])))
        model.field[0].bias.zero_()
    return model


def test_rollout_holds_inputs_and_matches_exact_zoh():
    a = np.array([[-1.0, 2.0], [-3.0, -0.5]])
    b = np.array([[0.0], [1.5]])
    model = _linear_icndm(a, b)
    ts, steps = 0.05, 40
    rng = np.random.default_rng(0)
    x0 = rng.normal(size=(3, 2))
    u = rng.uniform(-1, 1, (3, steps, 1))
    # Exact zero-order-hold discretisation.
    big = np.zeros((3, 3))
    big[:2, :2], big[:2, 2:] = a, b
    e = scipy.linalg.expm(big * ts)
    ad, bd = e[:2, :2], e[:2, 2:]
    want = np.empty((3, steps + 1, 2))
    want[:, 0] = x0
    for k in range(steps):
        want[:, k + 1] = want[:, k] @ ad.T + u[:, k] @ bd.T
    err = {}
    for sub in (1, 2, 4):
        with torch.no_grad():
            got = model.rollout(torch.as_tensor(x0), torch.as_tensor(u), ts, substeps=sub).numpy()
        err[sub] = np.abs(got - want).max()
    # Fourth order with held inputs: halving h divides the error by ~16 (a stage that saw the
    # next sample's input would leave an O(h) error that does not shrink like this).
    assert err[1] / err[2] > 12 and err[2] / err[4] > 12
    assert err[4] < 2e-8
    with pytest.raises(ShapeError, match="u: expected shape"):
        model.rollout(torch.zeros(3, 2), torch.zeros(2, 5, 1), ts)


def test_bilinear_field_represents_input_modulated_rotation_exactly():
    # xdot = -r x + w J x (the PMSM's speed-driven rotation): with bilinear = true the
    # field is exact with affine nets; A0 and W start at zero (the plain model).
    r = 0.7
    rot = np.array([[0.0, 3.0], [-1.5, 0.0]])
    m = ICNDM(2, 2, latent=1, hidden=(1,), encoder_hidden=(), metric_hidden=(), bilinear=True)
    assert m.hparams()["bilinear"] is True
    assert not m.lin.detach().any() and not m.bil.detach().any()
    m = m.double()
    with torch.no_grad():
        for p in m.field.parameters():
            p.zero_()
        m.skip.weight.copy_(torch.eye(2))
        m.skip.bias.zero_()
        m.lin.copy_(torch.as_tensor(-r * np.eye(2)))
        m.bil.zero_()
        m.bil[1].copy_(torch.as_tensor(rot))  # e_1 = speed
    torch.manual_seed(3)
    x = torch.randn(6, 2, dtype=torch.float64)
    u = torch.randn(6, 2, dtype=torch.float64)
    want = -r * x + u[:, 1:2] * (x @ torch.as_tensor(rot).T)
    torch.testing.assert_close(m(x, u), want, rtol=1e-12, atol=1e-12)
    # the encoding is [skip(u), encoder(u)]: width m + latent
    assert m.encode(u).shape == (6, 3)
    with pytest.raises(ConfigError, match="bilinear"):
        ICNDM(2, 1, bilinear="yes")


def test_bilinear_checkpoint_hparams_round_trip():
    torch.manual_seed(1)
    m = ICNDM(2, 3, bilinear=True, bilinear_features=3)
    assert m.bil.shape == (3 + 8, 2, 2 + 3)  # (m + latent, n, n + features)
    with torch.no_grad():
        m.bil.normal_()
        m.lin.normal_()
    m2 = ICNDM(2, 3, **m.hparams())
    m2.load_state_dict(m.state_dict())
    x, u = torch.randn(4, 2), torch.randn(4, 3)
    torch.testing.assert_close(m2(x, u), m(x, u), rtol=0, atol=0)
    assert ICNDM(2, 3).hparams()["bilinear"] is False
    with pytest.raises(ConfigError, match="bilinear_features"):
        ICNDM(2, 3, bilinear_features=4)  # features only with bilinear = true


# ------------------------------------------------------------------ flux form

FLUX_NORM = {"x_mean": [10.0, -5.0], "x_std": [100.0, 150.0], "u_mean": [0.0, 0.0, 0.0],
             "u_std": [100.0, 100.0, 700.0], "dx_scale": [1e5, 1.2e5]}


def _flux_model(seed: int, scale: float = 0.5, diss: int = 0) -> ICNDM:
    torch.manual_seed(seed)
    m = ICNDM(2, 3, FLUX_NORM, flux_units=6, dissipation_units=diss).double()
    with torch.no_grad():
        for p in m.parameters():
            p.add_(scale * torch.randn_like(p))
        m.flux_rot.mul_(20.0)  # a rotation far faster than the dissipation, as in a PMSM
        if diss:  # steep, heavy ridges: a dead time's voltage around the zero crossing
            m.diss_a.mul_(10.0)
            m.diss_c.add_(6.0)
    return m


def _pmsm_like_samples(n: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    x = (torch.rand(n, 2, generator=g, dtype=torch.float64) * 2 - 1) * 400
    u = (torch.rand(n, 3, generator=g, dtype=torch.float64) * 2 - 1) \
        * torch.tensor([173.0, 173.0, 1200.0], dtype=torch.float64)
    return x, u


@pytest.mark.parametrize("diss", [0, 4])
def test_flux_form_jacobians_match_finite_differences(diss):
    # guards the Cholesky solve: torch 2.13's vmap(jacfwd(linalg.solve)) is wrong
    from icndm_mpc.contraction import jacobians, time_unit

    m = _flux_model(3, diss=diss)
    x, u = _pmsm_like_samples(5)
    z, v = (x - m.x_mean) / m.x_std, (u - m.u_mean) / m.u_std

    def g(z, v):
        return time_unit(m) * m(m.x_mean + m.x_std * z, m.u_mean + m.u_std * v) / m.x_std

    h = 1e-6
    with torch.no_grad():
        a_fd = torch.stack([(g(z + h * e, v) - g(z - h * e, v)) / (2 * h)
                            for e in torch.eye(2, dtype=torch.float64)], -1)
        _, a, _ = jacobians(m, x, u)
    torch.testing.assert_close(a, a_fd, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("diss", [0, 4])
def test_flux_form_contracts_for_random_weights_at_its_structural_rate(diss):
    # the dissipation potential's Hessian only adds to the contraction (module docstring)
    from icndm_mpc.contraction import psi, time_unit

    for seed in range(3):
        m = _flux_model(seed, diss=diss)
        x, u = _pmsm_like_samples(2000, seed)
        with torch.no_grad():
            p, mm, _ = psi(m, x, u)
            jac = m.flux_jacobian((x - m.x_mean) / m.x_std)[2]
            rho = torch.nn.functional.softplus(m.flux_rho)
        # generalised eigenvalues of (Psi, M): <= -2 rho / lambda_max(J) (time unit t_unit)
        low = torch.linalg.cholesky(mm)
        w = torch.linalg.solve_triangular(low, p, upper=False)
        w = torch.linalg.solve_triangular(low, w.transpose(-1, -2), upper=False)
        worst = torch.linalg.eigvalsh(0.5 * (w + w.transpose(-1, -2)))[:, -1]
        bound = -2 * rho / torch.linalg.eigvalsh(jac)[:, -1]
        assert torch.all(worst <= bound * (1 - 1e-9)), float((worst - bound).max())
        assert float(p.abs().max()) > 1.0 and time_unit(m) > 0


@pytest.mark.slow
def test_flux_form_certificate_passes_and_fails_with_the_rate():
    from icndm_mpc.contraction import Domain, certify

    m = _flux_model(0)
    d = Domain((-300.0, -300.0), (300.0, 300.0), (-173.0, -173.0, -1200.0),
               (173.0, 173.0, 1200.0))
    ok = certify(m, d, beta=1.0, ts=1e-4, n_samples=2000, n_pairs=4, horizon=50)
    assert ok.passed and ok.violation_fraction == 0.0
    # the same model asked for a rate above its structural one fails
    bad = certify(m, d, beta=10 * ok.max_rate, ts=1e-4, n_samples=2000, n_pairs=4,
                  horizon=50)
    assert not bad.passed and bad.violation_fraction > 0


def test_flux_form_settings_and_round_trip():
    with pytest.raises(ConfigError, match="flux_units"):
        ICNDM(2, 3, bilinear=True, flux_units=4)
    with pytest.raises(ConfigError, match="flux_units"):
        ICNDM(2, 3, flux_units=-1)
    with pytest.raises(ConfigError, match="dissipation_units.*flux_units = 0"):
        ICNDM(2, 3, dissipation_units=4)
    with pytest.raises(ConfigError, match="dissipation_units"):
        ICNDM(2, 3, flux_units=4, dissipation_units=-2)
    m = _flux_model(1, diss=3)
    m2 = ICNDM(2, 3, FLUX_NORM, **m.hparams()).double()
    m2.load_state_dict(m.state_dict())
    x, u = _pmsm_like_samples(4)
    torch.testing.assert_close(m2(x, u), m(x, u), rtol=0, atol=0)
    assert m.hparams()["flux_units"] == 6 and not hasattr(m, "metric_net")
    assert m.hparams()["dissipation_units"] == 3


def test_identity_encoder_is_no_encoder_in_torch_and_in_the_export():
    # the ablation's model without an encoder (issue #16): E_phi(un) = un, exported alike
    import casadi as ca

    from icndm_mpc.nn.icndm import ENCODERS

    assert ENCODERS == ("mlp", "identity")
    torch.manual_seed(0)
    m = ICNDM(2, 1, latent=8, hidden=(8,), encoder="identity").double()
    assert m.latent == 1 and m.hparams()["encoder"] == "identity"
    assert not list(m.encoder.parameters())
    un = torch.randn(5, 1, dtype=torch.float64)
    assert torch.equal(m.encode(un), un)
    # the field's first layer sees [xn, un]: 2 + 1 inputs
    assert m.field[0].in_features == 3
    xs, us = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    f = ca.Function("f", [xs, us], [m.casadi_normalized(xs, us)])
    xn = torch.randn(5, 2, dtype=torch.float64)
    want = m.f_normalized(xn, un).detach().numpy()
    got = np.hstack([np.asarray(f(xn[i].numpy(), un[i].numpy())) for i in range(5)]).T
    assert np.abs(got - want).max() < 1e-12
    # rebuilt from its hyper-parameters (as a checkpoint is): the same structure
    m2 = ICNDM(2, 1, **m.hparams())
    assert m2.encoder_kind == "identity" and m2.latent == 1
    with pytest.raises(ConfigError, match="encoder: expected one of"):
        ICNDM(2, 1, encoder="none")
