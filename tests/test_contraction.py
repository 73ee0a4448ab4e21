"""Contraction analysis: Psi and Mdot against finite differences, barrier, certificate."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from icndm_mpc._core.errors import ConfigError, ShapeError
from icndm_mpc.contraction import (
    Domain,
    certify,
    contraction_loss,
    domain_from_data,
    jacobians,
    metric_derivative,
    psi,
    rated_domain,
    rated_input_box,
    spectral_barrier,
    time_unit,
)
from icndm_mpc.nn import ICNDM
from icndm_mpc.nn.base import DynamicsModel

torch.set_num_threads(1)

NORM = {
    "x_mean": np.array([0.3, -1.0]),
    "x_std": np.array([2.0, 0.5]),
    "u_mean": np.array([0.5]),
    "u_std": np.array([3.0]),
    "dx_scale": np.array([4.0, 0.25]),
}


def _random_model(seed: int = 0) -> ICNDM:
    torch.manual_seed(seed)
    m = ICNDM(2, 1, NORM, hidden=(8, 8), metric_hidden=(6,)).double()
    with torch.no_grad():
        for p in m.metric_net.parameters():
            p.normal_(0.0, 1.0)  # a genuinely state-dependent metric
    return m


def _g(model, z, v):
    """dz/dtau by hand, batched: the definition the module documents."""
    x = model.x_mean + model.x_std * z
    u = model.u_mean + model.u_std * v
    return time_unit(model) * model(x, u) / model.x_std


def test_time_unit_is_inverse_of_fastest_normalised_rate():
    m = _random_model()
    assert time_unit(m) == pytest.approx(1.0 / max(4.0 / 2.0, 0.25 / 0.5))


def test_psi_and_mdot_match_finite_differences():
    m = _random_model(1)
    rng = np.random.default_rng(0)
    x = torch.as_tensor(rng.normal(NORM["x_mean"], 2 * NORM["x_std"], (6, 2)))
    u = torch.as_tensor(rng.normal(NORM["u_mean"], NORM["u_std"], (6, 1)))
    z = (x - m.x_mean) / m.x_std
    v = (u - m.u_mean) / m.u_std
    h = 1e-6
    with torch.no_grad():
        g = _g(m, z, v)
        a_fd = torch.stack(
            [(_g(m, z + h * e, v) - _g(m, z - h * e, v)) / (2 * h) for e in torch.eye(2)], -1
        )
        b_fd = ((_g(m, z, v + h) - _g(m, z, v - h)) / (2 * h))[..., None]
        mdot_fd = (m.metric_normalized(z + h * g) - m.metric_normalized(z - h * g)) / (2 * h)
        mm = m.metric_normalized(z)
        psi_fd = a_fd.transpose(-1, -2) @ mm + mm @ a_fd + mdot_fd
        g2, a, b = jacobians(m, x, u)
        _, mdot = metric_derivative(m, z, g)
        p, m_out, b2 = psi(m, x, u)
    torch.testing.assert_close(g2, g, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(a, a_fd, rtol=1e-6, atol=1e-8)
    torch.testing.assert_close(b, b_fd, rtol=1e-6, atol=1e-8)
    torch.testing.assert_close(mdot, mdot_fd, rtol=1e-6, atol=1e-8)
    torch.testing.assert_close(p, psi_fd, rtol=1e-6, atol=1e-8)
    torch.testing.assert_close(m_out, mm)
    assert float(mdot.abs().max()) > 1e-3  # the metric really varies along f


def test_losses_are_differentiable_and_match_autograd_check():
    m = _random_model(2)
    x = torch.as_tensor(np.random.default_rng(1).normal(0, 2, (5, 2)))
    u = torch.ones(5, 1, dtype=torch.float64)
    weight = m.field[0].weight

    def loss_of(w):
        with torch.no_grad():
            weight.copy_(w)
        lc, lu = contraction_loss(m, x, u, beta=0.5)
        return lc + lu

    lc, lu = contraction_loss(m, x, u, beta=0.5)
    assert lc.detach().item() > 0  # a random model violates somewhere: the gradient is informative
    (lc + lu).backward()
    grad = weight.grad.clone()
    w0 = weight.detach().clone()
    h = 1e-6
    for idx in [(0, 0), (3, 1), (5, 2)]:
        e = torch.zeros_like(w0)
        e[idx] = h
        fd = (loss_of(w0 + e) - loss_of(w0 - e)) / (2 * h)
        assert float(fd) == pytest.approx(float(grad[idx]), rel=1e-5, abs=1e-9)
    loss_of(w0)


def test_normalized_barrier_has_the_same_sign_and_ignores_metric_scale():
    m = _random_model(3)
    x = torch.as_tensor(np.random.default_rng(2).normal(0, 2, (200, 2)))
    u = torch.zeros(200, 1, dtype=torch.float64)
    with torch.no_grad():
        p, mm, _ = psi(m, x, u)
        lam = spectral_barrier(p, mm, 0.3)
        lam_n = spectral_barrier(p, mm, 0.3, normalized=True)
        lam_n2 = spectral_barrier(5.0 * p, 5.0 * mm, 0.3, normalized=True)
    assert torch.equal(lam > 0, lam_n > 0)
    assert bool((lam > 0).any()) and bool((lam <= 0).any())
    torch.testing.assert_close(lam_n, lam_n2)


def _linear(a: np.ndarray, dx_scale: float = 1.0, eps: float = 0.1) -> ICNDM:
    """xdot = dx_scale * (a x + u) with a constant metric M = (1 + eps) I."""
    n = a.shape[0]
    norm = {"dx_scale": np.full(n, dx_scale)}
    m = ICNDM(n, 1, norm, latent=1, hidden=(), encoder_hidden=(), metric_hidden=(),
              metric_eps=eps).double()
    with torch.no_grad():
        m.encoder[0].weight.fill_(1.0)
        m.encoder[0].bias.zero_()
        m.field[0].weight.copy_(torch.as_tensor(np.hstack([a, np.ones((n, 1))])))
        m.field[0].bias.zero_()
        m.metric_net[0].weight.zero_()  # L = I everywhere (bias from the initialisation)
    return m


A_STABLE = np.array([[-1.0, 2.0], [-2.0, -3.0]])  # symmetric part diag(-1, -3): rate 2
DOMAIN = Domain((-1.0, -1.0), (1.0, 1.0), (-0.2,), (0.2,))


@pytest.mark.parametrize("dx_scale", [1.0, 4.0])
def test_linear_model_certificate_gives_the_known_rate(dx_scale):
    m = _linear(A_STABLE, dx_scale)
    rate = 2.0 * dx_scale  # 2 * -lambda_max(sym A) in 1/s
    ok = certify(m, DOMAIN, beta=0.75 * rate, ts=0.01 / dx_scale, n_samples=512, n_pairs=8,
                 horizon=100, seed=0)
    assert ok.max_rate == pytest.approx(rate, rel=1e-9)
    assert ok.max_eig == pytest.approx(1.1 * (0.75 * rate - rate), rel=1e-9)
    assert ok.alpha1 == pytest.approx(1.1) and ok.alpha2 == pytest.approx(1.1)
    assert ok.input_lipschitz == pytest.approx(np.sqrt(2.0) * dx_scale, rel=1e-9)
    assert ok.violation_fraction == 0.0 and ok.eigenvalue_passed
    assert ok.pair_test.passed and 0.0 < ok.pair_test.ratio <= 1.0
    assert ok.pair_test.rate_checked == ok.max_rate  # checked at the certified rate, not beta
    assert ok.pair_test.ratio_at_beta <= ok.pair_test.ratio
    assert ok.iss.passed and 0.0 < ok.iss.groups[0].ratio <= 1.0
    assert ok.passed
    bad = certify(m, DOMAIN, beta=1.25 * rate, ts=0.01 / dx_scale, n_samples=512, n_pairs=8,
                  horizon=100, seed=0)
    assert bad.max_eig == pytest.approx(1.1 * 0.25 * rate, rel=1e-9)
    assert bad.violation_fraction == 1.0 and not bad.passed and not bad.eigenvalue_passed
    assert bad.pair_test.rate_checked == bad.beta


def test_linear_model_iss_gain_is_the_metric_bound_and_not_below_simulation():
    """xdot = a x + b u, b = (1, 1), in M = 1.1 I: G = 2 ||M^1/2 b|| / (rate sqrt(a1)) =
    2 sqrt(2) / 2."""
    m = _linear(A_STABLE)
    cert = certify(m, DOMAIN, beta=1.0, ts=0.01, n_samples=256, n_pairs=8, duration=5.0)
    (grp,) = cert.iss.groups
    assert grp.gain == pytest.approx(np.sqrt(2.0), rel=1e-9)
    # the steady-state gain |a^-1 b| is the worst a simulation can find
    steady = np.linalg.norm(np.linalg.solve(A_STABLE, np.ones(2)))
    assert grp.observed_gain <= grp.gain and grp.observed_gain == pytest.approx(steady, rel=0.05)
    assert cert.iss.passed and cert.iss.condition == pytest.approx(1.0)


def test_unstable_model_fails_the_certificate_and_the_pair_test_itself():
    m = _linear(np.array([[0.5, 1.0], [0.0, -1.0]]))
    cert = certify(m, DOMAIN, beta=0.1, ts=0.01, n_samples=512, n_pairs=16, duration=5.0)
    assert not cert.passed
    assert cert.max_eig > 0 and cert.violation_fraction > 0.99 and cert.max_rate < 0
    pt = cert.pair_test
    assert not pt.passed and pt.ratio > 1.0 and pt.max_growth > 1.0 and pt.pairs_apart > 0
    assert not cert.iss.passed  # no positive rate: no gain
    assert "FAILED" in cert.summary()
    js = cert.to_json()
    assert js["pair_test"]["passed"] is False and js["eigenvalue_test"]["passed"] is False


class _Linear(DynamicsModel):
    """A model without a metric (analysed in the identity metric)."""

    model_type = "test-linear"

    def __init__(self, a):
        super().__init__(2, 1)
        self.a = torch.nn.Parameter(torch.as_tensor(a))

    def f_normalized(self, xn, un):
        return xn @ self.a.T + un


def test_model_without_metric_uses_identity_metric():
    cert = certify(_Linear(A_STABLE).double(), DOMAIN, beta=1.0, ts=0.01, n_samples=256,
                   n_pairs=4, horizon=50)
    assert cert.pair_test.condition == 1.0 and cert.pair_test.steps >= 50
    assert cert.metric == "identity"
    assert cert.alpha1 == pytest.approx(1.0) and cert.alpha2 == pytest.approx(1.0)
    assert cert.max_rate == pytest.approx(2.0) and cert.passed


def test_domain_validation_and_sampling():
    with pytest.raises(ConfigError, match="x_low < x_high"):
        Domain((0.0, 1.0), (1.0, 1.0), (0.0,), (1.0,))
    with pytest.raises(ShapeError, match="length 2"):
        Domain((0.0, 0.0), (1.0,), (0.0,), (1.0,))
    d = Domain.from_data(np.array([[0.0, 0.0], [1.0, 2.0]]), np.array([[-1.0], [1.0]]), 0.5)
    assert d.x_low == (-0.5, -1.0) and d.x_high == (1.5, 3.0) and d.u_high == (1.0,)
    x, u = d.sample(1000, seed=3)
    assert d.contains(x).all() and x.shape == (1000, 2) and u.shape == (1000, 1)
    assert Domain.from_json(d.to_json()) == d
    # corners, faces and interior: every corner of the joint box is a sample
    x, u = d.sample(256, seed=0)
    pts = np.concatenate([x, u], -1)
    lo, hi = np.array(d.x_low + d.u_low), np.array(d.x_high + d.u_high)
    corners = np.all((pts == lo) | (pts == hi), axis=-1)
    assert corners.sum() == 8
    on_face = np.any((pts == lo) | (pts == hi), axis=-1) & ~corners
    assert on_face.sum() >= 2 * 3 * ((256 // 10) // 6) and (~on_face & ~corners).sum() > 150
    x, u = d.sample(256, seed=0, faces=False)
    assert not np.any((np.concatenate([x, u], -1) == lo) | (np.concatenate([x, u], -1) == hi))
    with pytest.raises(ShapeError, match="expected 2 states"):
        certify(_linear(A_STABLE), Domain((0.0,), (1.0,), (0.0,), (1.0,)), 1.0, 0.01)
    with pytest.raises(ConfigError, match="beta"):
        certify(_linear(A_STABLE), DOMAIN, 0.0, 0.01)


PMSM_META = {"system": "pmsm", "params": {"p": 3, "n_max": 4000.0, "u_dc": 300.0},
             "input_names": ["v_d", "v_q", "omega_e"], "exogenous_inputs": ["omega_e"],
             "state_units": ["A", "A"], "input_units": ["V", "V", "rad/s"]}


def test_rated_domain_covers_the_motor_speed_range_and_voltage_limit():
    data = Domain((-400.0, -400.0), (400.0, 400.0), (-150.0, -173.3, -1204.0),
                  (160.0, 170.0, 1015.0))
    w_max = 4000.0 * 2 * np.pi / 60 * 3  # electrical rad/s at n_max
    d = rated_domain(data, PMSM_META)
    assert d.u_low[2] == pytest.approx(-w_max) and d.u_high[2] == pytest.approx(w_max)
    assert d.u_high[0] == pytest.approx(300 / np.sqrt(3)) and d.u_low[1] == -173.3  # union
    assert d.x_low == data.x_low and d.x_high == data.x_high
    wide = rated_domain(data, PMSM_META, margin=0.1)
    assert wide.u_high[2] == pytest.approx(1.1 * w_max) and wide.u_low[2] == pytest.approx(
        -1.1 * w_max)
    assert rated_domain(data, {"system": "duffing"}) == data
    x = np.stack([np.zeros(15), np.linspace(0.0, 1.0, 15)], -1).reshape(3, 5, 2)
    u = np.zeros((3, 4, 3))
    dd = domain_from_data(x, u, PMSM_META, margin=0.1, input_margin=0.0)
    assert dd.u_high[2] == pytest.approx(w_max) and dd.x_high[1] == pytest.approx(1.1)
    with pytest.raises(ConfigError, match="PMSMParams"):
        rated_input_box({"system": "pmsm", "params": {"no_such": 1.0}})


def test_certificate_json_says_which_check_passed():
    m = _linear(A_STABLE)
    meta = {"exogenous_inputs": [], "input_names": ["v"], "state_units": ["A", "A"],
            "input_units": ["V"]}
    cert = certify(m, DOMAIN, beta=1.0, ts=0.01, n_samples=256, n_pairs=4, duration=2.0,
                   meta=meta)
    js = cert.to_json()
    assert js["eigenvalue_test"]["passed"] is True and js["pair_test"]["passed"] is True
    assert js["iss"]["passed"] is True and "box-local" in js["iss"]["holds_on"]
    assert js["iss_gain_A_per_V"] == pytest.approx(cert.iss.groups[0].gain)
    assert len(js["pair_test"]["exit_steps"]) == 4 and js["passed"] is True
    assert "pair test passed" in cert.summary() and "A/V" in cert.summary()
    with pytest.warns(DeprecationWarning, match="ignored"):
        certify(m, DOMAIN, 1.0, 0.01, n_samples=64, n_pairs=2, duration=0.1,
                inputs=np.zeros((1, 10, 1)))
