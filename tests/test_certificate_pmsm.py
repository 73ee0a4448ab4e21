"""Certificate on the saturating PMSM truth plant: passes where it contracts, ISS bound sound."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from icndm_mpc.contraction import Domain, certify, rated_domain
from icndm_mpc.nn.base import DynamicsModel
from icndm_mpc.plants.pmsm import PMSMParams, PMSMTruth, current_derivative, flux_linkage

torch.set_num_threads(1)

P = PMSMParams()
META = {"system": "pmsm", "params": P.to_dict(), "input_names": ["v_d", "v_q", "omega_e"],
        "exogenous_inputs": ["omega_e"], "state_units": ["A", "A"],
        "input_units": ["V", "V", "rad/s"]}
NORM = {"x_mean": np.zeros(2), "x_std": np.array([150.0, 150.0]), "u_mean": np.zeros(3),
        "u_std": np.array([100.0, 100.0, 700.0]), "dx_scale": np.array([4e4, 3e4])}
DOMAIN = rated_domain(Domain((-400.0, -400.0), (400.0, 400.0), (0.0, 0.0, 0.0),
                             (0.0, 0.0, 0.0)), META)


class _Truth(DynamicsModel):
    """The truth plant's ``di/dt`` in torch, with its flux metric ``M = L_diff^2``
    (``|dpsi|^2``: the Euclidean metric of flux coordinates), ``r_s`` overridable."""

    model_type = "test-truth"
    has_metric = True

    def __init__(self, r_s: float = P.r_s) -> None:
        super().__init__(2, 3, NORM)
        self.params = PMSMParams(**{**P.to_dict(), "r_s": abs(r_s)})
        self.r_s = r_s

    def f_normalized(self, xn, un):
        x = xn * self.x_std + self.x_mean
        u = un * self.u_std + self.u_mean
        # r_s < 0 (a plant that pumps energy in): v + 2 |r| i - |r| i = v + |r| i
        pump = 2 * abs(self.r_s) * x if self.r_s < 0 else torch.zeros_like(x)
        did, diq = current_derivative(x[:, 0], x[:, 1], u[:, 0] + pump[:, 0],
                                      u[:, 1] + pump[:, 1], u[:, 2], self.params, xp=torch)
        return torch.stack([did, diq], -1) / self.dx_scale

    def metric_normalized(self, z):
        i = z * self.x_std + self.x_mean

        def flux(v):
            return torch.stack(flux_linkage(v[0], v[1], self.params, xp=torch))

        jac = torch.func.vmap(torch.func.jacfwd(flux))(i)  # L_diff (B, 2, 2), symmetric
        lz = jac * self.x_std  # d psi / d z
        return (lz.transpose(-1, -2) @ lz) / 1e-3


def test_torch_truth_is_the_numpy_plant():
    rng = np.random.default_rng(0)
    x = rng.uniform(-400, 400, (20, 2))
    u = np.concatenate([rng.uniform(-173, 173, (20, 2)), rng.uniform(-1257, 1257, (20, 1))], -1)
    with torch.no_grad():
        got = _Truth().double()(torch.as_tensor(x), torch.as_tensor(u)).numpy()
    np.testing.assert_allclose(got, PMSMTruth().f(x, u), rtol=1e-12)


@pytest.fixture(scope="module")
def truth_cert():
    return certify(_Truth().double(), DOMAIN, beta=20.0, ts=1e-4, n_samples=1500, n_pairs=8,
                   duration=0.1, meta=META, seed=1)


def test_truth_plant_passes_at_its_flux_rate(truth_cert):
    cert = truth_cert
    # independent: the flux-coordinate rate 2 r_s / lambda_max(L_diff) on the same sample
    xs, _ = DOMAIN.sample(1500, 1)
    rate = np.min(2 * P.r_s / np.linalg.eigvalsh(PMSMTruth().inductance(xs))[:, -1])
    assert cert.max_rate == pytest.approx(rate, rel=1e-6)
    assert cert.eigenvalue_passed and cert.pair_test.passed and cert.passed
    pt = cert.pair_test
    assert pt.rate_checked == cert.max_rate and pt.ratio <= 1.0 and pt.coverage >= 0.5
    w_max = P.omega_e_max
    (lo, hi), = pt.exogenous_ranges
    assert lo == pytest.approx(-w_max) and hi == pytest.approx(w_max)  # every speed band


def test_truth_iss_gain_is_sound_and_within_30x_of_the_simulated_gain(truth_cert):
    g_v = truth_cert.iss_gains()["iss_gain_A_per_V"]
    assert truth_cert.iss.passed and truth_cert.iss.groups[0].observed_gain <= g_v
    # Independent simulation with the numpy plant: equal start, voltages apart by dv, at zero
    # and other speeds; the worst |di| / dv (zero speed: about 1 / r_s).
    truth, rng = PMSMTruth(), np.random.default_rng(3)
    n, steps = 12, 2500
    i0 = rng.uniform(-150, 150, (n, 2))
    w = np.concatenate([np.zeros(4), rng.uniform(-1257, 1257, n - 4)])
    v0 = np.stack([P.r_s * i0[:, 0], P.r_s * i0[:, 1] + w * P.psi_p], -1)
    dv = rng.normal(size=(n, 2))
    dv *= 1.0 / np.linalg.norm(dv, axis=-1, keepdims=True)
    u1 = np.repeat(np.concatenate([v0, w[:, None]], -1)[:, None], steps, 1)
    u2 = u1.copy()
    u2[..., :2] += dv[:, None]
    x = truth.simulate(np.concatenate([i0, i0]), np.concatenate([u1, u2]), 1e-4, 2)
    gain = np.linalg.norm(x[:n] - x[n:], axis=-1).max()
    assert gain == pytest.approx(1 / P.r_s, rel=0.1)  # the zero-speed steady gain
    assert gain <= g_v <= 30 * gain


def test_energy_pumping_plant_fails_the_pair_test_itself():
    cert = certify(_Truth(r_s=-P.r_s).double(), DOMAIN, beta=20.0, ts=1e-4, n_samples=500,
                   n_pairs=8, duration=0.1, meta=META, seed=1)
    pt = cert.pair_test
    assert not cert.eigenvalue_passed and not pt.passed and not cert.passed
    assert pt.ratio > 1.0 or pt.coverage < pt.min_coverage
    assert pt.pairs_apart > 0 and pt.max_growth > 1.0
    assert cert.to_json()["pair_test"]["passed"] is False
