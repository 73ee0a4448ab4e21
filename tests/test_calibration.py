"""The calibrated model-error bound (icndm_mpc.control.calibration) and the measurement noise
in the tube (issue #24 item 2)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from conftest import MODELS
from scipy.stats import binom

from icndm_mpc._core.errors import ConfigError
from icndm_mpc.control.calibration import calibrate_model_error, conformal_rank
from icndm_mpc.control.tube import current_tube


def test_the_rank_is_the_largest_the_binomial_allows():
    for n, eps, delta in ((9600, 1e-3, 1e-2), (1000, 1e-2, 5e-2), (500, 0.05, 0.1)):
        k = conformal_rank(n, eps, delta)
        assert binom.cdf(k - 1, n, eps) <= delta < binom.cdf(k, n, eps)
    assert conformal_rank(9600, 1e-3, 1e-2) == 3
    with pytest.raises(ConfigError, match="at least 4603 samples"):
        conformal_rank(4000, 1e-3, 1e-2)
    with pytest.raises(ConfigError, match="eps"):
        conformal_rank(100, 1.5, 0.1)


def test_the_rule_holds_on_draws_of_a_known_distribution():
    # exponential errors: the (1 - eps)-quantile is -ln(eps); the k-th largest of n falls
    # below it in at most about delta of the calibration sets (and not far less: k is the
    # largest rank allowed)
    rng = np.random.default_rng(0)
    n, eps, delta, reps = 1000, 0.01, 0.05, 4000
    k = conformal_rank(n, eps, delta)
    bound = -np.sort(-rng.exponential(size=(reps, n)), axis=1)[:, k - 1]
    miss = float(np.mean(bound < -math.log(eps)))
    assert miss <= delta + 3 * math.sqrt(delta * (1 - delta) / reps)
    assert miss > binom.cdf(k - 2, n, eps) - 3 * math.sqrt(delta / reps)


@pytest.mark.slow
def test_calibration_refuses_the_training_data(tmp_path):
    from icndm_mpc.data import save_dataset
    from icndm_mpc.data.simulate import simulate_dataset

    ds = simulate_dataset("pmsm", 1, 20, seed=0)  # the shipped ICNDM's training seed
    save_dataset(ds, tmp_path / "train_like.npz")
    with pytest.raises(ConfigError, match="not trained on.*seed 0"):
        calibrate_model_error(MODELS / "pmsm_icndm", tmp_path / "train_like.npz")


@pytest.mark.slow
def test_a_calibrated_bound_is_bound_to_the_weights_and_data(tmp_path):
    from icndm_mpc.data import save_dataset
    from icndm_mpc.data.files import dataset_sha256
    from icndm_mpc.data.simulate import simulate_dataset

    ds = simulate_dataset("pmsm", 4, 600, seed=7)
    save_dataset(ds, tmp_path / "cal.npz")
    # a short set (33 % of the region's i_q): this test is about the hashes, not coverage
    rec = calibrate_model_error(MODELS / "pmsm_icndm", tmp_path / "cal.npz", eps=0.01,
                                delta=0.2, stride=5, steps=4, coverage=0.3)
    card = json.loads((MODELS / "pmsm_icndm" / "card.json").read_text())
    assert rec["weights_sha256"] == card["certificate"]["weights_sha256"]
    assert rec["data_with_meta_sha256"] == dataset_sha256(tmp_path / "cal.npz")
    # starts 0, 5, .., 595 (596 + 4 <= 600): 120 per trajectory; the 8 bounds share delta
    n = 4 * 120
    assert rec["n_samples"] == n and rec["rank"] == conformal_rank(n, 0.01, 0.2 / 8)
    assert 0 < rec["value"] <= rec["max"] and rec["statistic"] == "calibrated"
    assert rec["value"] == rec["m_step"][0] and len(rec["m_step"]) == len(rec["sensitivity"]) == 4
    # the errors of an open-loop prediction grow with its length, a gain is near 1 at m = 1
    assert np.all(np.diff(rec["m_step"]) > 0) and 0.5 < rec["sensitivity"][0] < 2.0


def test_the_m_step_rollout_and_its_gains():
    # against a linear model x+ = A x + B u, whose F^m and dF^m/dx are known exactly
    from types import SimpleNamespace

    import casadi as ca

    from icndm_mpc.control.calibration import _rollout_errors

    rng = np.random.default_rng(3)
    A, B = np.array([[0.9, 0.2], [-0.1, 0.8]]), rng.normal(size=(2, 1))
    x, u = ca.MX.sym("x", 2), ca.MX.sym("u", 1)
    F = ca.Function("F", [x, u], [A @ x + B @ u])
    FJ = ca.Function("FJ", [x, u], [A @ x + B @ u, ca.DM(A), ca.DM(B)])
    us = rng.normal(size=(2, 12, 1))
    xs = np.zeros((2, 13, 2))
    xs[:, 0] = rng.normal(size=(2, 2))
    for k in range(12):
        xs[:, k + 1] = xs[:, k] @ A.T + us[:, k] @ B.T + 0.01 * (k + 1)  # a known error
    ds = SimpleNamespace(x=xs, u=us, n_states=2, n_inputs=1)
    err, gain = _rollout_errors(F, FJ, ds, 3, 4)
    assert err.shape == gain.shape == (3, 2 * 3)  # starts 0, 4, 8
    for m in (1, 2, 3):
        np.testing.assert_allclose(gain[m - 1], np.linalg.norm(np.linalg.matrix_power(A, m),
                                                                2), rtol=1e-12)
    s, m = 4, 2  # start 4, two steps by hand
    pred = (xs[0, s] @ A.T + us[0, s] @ B.T) @ A.T + us[0, s + 1] @ B.T
    np.testing.assert_allclose(err[m - 1, 1], np.linalg.norm(xs[0, s + m] - pred), rtol=1e-9)


def test_measurement_noise_enters_the_tube():
    card = json.loads((MODELS / "pmsm_icndm" / "card.json").read_text())
    base = current_tube(card, 10, 1e-4, 400.0, True)
    noisy = current_tube(card, 10, 1e-4, 400.0, True, noise=3.0)
    rho = math.exp(-0.5 * base.rate * 1e-4)
    m = np.arange(1, 11) + 1
    gain = np.minimum(base.condition * rho**m,
                      np.asarray(card["model_error_bound"]["sensitivity"])[m - 1])
    np.testing.assert_allclose(noisy.margins - base.margins, 3.0 * gain, rtol=1e-12)
    assert np.all(gain < base.condition * rho**m)  # the calibrated gain is the sharper
    # without a calibrated gain: the certified one, kappa rho^m
    bound = {k: v for k, v in card["model_error_bound"].items() if k != "sensitivity"}
    plain = current_tube({**card, "model_error_bound": bound}, 10, 1e-4, 400.0, True,
                         noise=3.0)
    np.testing.assert_allclose(plain.margins - base.margins, base.condition * 3.0 * rho**m,
                               rtol=1e-12)
    wide = current_tube(card, 10, 1e-4, 400.0, True, w_scale=2.0)
    np.testing.assert_allclose(wide.margins, 2 * base.margins, rtol=1e-12)
    with pytest.raises(ConfigError, match="noise >= 0"):
        current_tube(card, 10, 1e-4, 400.0, True, noise=-1.0)


@pytest.mark.slow
def test_a_small_calibration_set_takes_a_smaller_stride_or_fails_in_one_line(tmp_path, capsys):
    from icndm_mpc.control.calibration import main
    from icndm_mpc.data import save_dataset
    from icndm_mpc.data.simulate import simulate_dataset

    # 5 x 150 samples (seed 7: they span the model's data region as calibration data must):
    # stride 10 gives 5 x 15 starts, fewer than the rule needs at eps = 0.05, delta = 0.1
    # shared by 2 x 4 bounds (86); the largest stride that gives enough is taken
    n, steps = 5, 150
    save_dataset(simulate_dataset("pmsm", n, steps, seed=7), tmp_path / "small.npz")
    args = [str(MODELS / "pmsm_icndm"), str(tmp_path / "small.npz"), "--eps", "0.05",
            "--delta", "0.1", "--steps", "4"]
    assert main(args) == 0
    rec = json.loads(capsys.readouterr().out)
    need = math.ceil(math.log(0.1 / 8) / math.log1p(-0.05))
    starts = range(0, steps - 3, 1)
    enough = [k for k in range(10, 0, -1) if n * len(starts[::k]) >= need]
    assert n * len(starts[::10]) < need and rec["stride"] == enough[0]
    assert rec["n_samples"] == n * len(starts[::rec["stride"]])
    assert main([*args[:3], "0.001"]) == 2  # even every sample is too few at eps = 1e-3
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "from every sample" in err
