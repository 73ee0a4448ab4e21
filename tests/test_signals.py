"""Input signal families: seeded, shaped, bounded, with the documented structure."""

from __future__ import annotations

import numpy as np
import pytest

from icndm_mpc._core.errors import ConfigError
from icndm_mpc.plants import signals as sig


def _rng(seed: int = 0) -> np.random.Generator:
    return np.random.default_rng(seed)


CASES = {
    "multisine": lambda r: sig.multisine(500, 0.01, 3, r, amplitude=2.0, f_min=0.1, f_max=5.0),
    "aprbs": lambda r: sig.aprbs(500, 3, r, -1.5, 0.5, 5, 40),
    "steps": lambda r: sig.steps(500, 3, r, -1.5, 0.5, n_changes=4),
    "ramps": lambda r: sig.ramps(500, 3, r, -1.5, 0.5, n_segments=5),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_deterministic_per_seed_and_shaped(name):
    make = CASES[name]
    a, b, c = make(_rng(1)), make(_rng(1)), make(_rng(2))
    assert a.shape == (500, 3) and a.dtype == np.float64
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    # channels are drawn independently
    assert not np.array_equal(a[:, 0], a[:, 1])


@pytest.mark.parametrize("name", ["aprbs", "steps", "ramps"])
def test_level_signals_within_bounds(name):
    for seed in range(5):
        s = CASES[name](_rng(seed))
        assert s.min() >= -1.5 and s.max() <= 0.5


def test_multisine_peak_and_spectrum():
    s = sig.multisine(1000, 0.01, 2, _rng(3), amplitude=[1.0, 3.0], f_min=1.0, f_max=8.0, n_freq=8)
    np.testing.assert_allclose(np.abs(s).max(axis=0), [1.0, 3.0], rtol=1e-14)
    # 10 s record: the grid 1, 2, ..., 8 Hz falls on FFT bins 10, 20, ..., 80, nothing else
    spec = np.abs(np.fft.rfft(s[:, 0]))
    lines = np.arange(10, 81, 10)
    assert spec[lines].min() > 1e3 * np.delete(spec, lines).max()
    np.testing.assert_allclose(spec[lines], spec[lines].mean(), rtol=1e-9)  # equal amplitudes


def test_multisine_single_sine_has_random_phase():
    t = np.arange(200) * 0.01
    basis = np.column_stack([np.sin(2 * np.pi * 2.0 * t), np.cos(2 * np.pi * 2.0 * t)])
    phases = []
    for seed in (4, 5):
        s = sig.multisine(200, 0.01, 1, _rng(seed), amplitude=1.0, f_min=2.0, f_max=2.0, n_freq=1)
        coef, *_ = np.linalg.lstsq(basis, s[:, 0], rcond=None)
        assert np.abs(basis @ coef - s[:, 0]).max() < 1e-12  # a pure 2 Hz sine
        phases.append(np.arctan2(coef[1], coef[0]))
    assert abs(phases[0] - phases[1]) > 1e-3


def test_multisine_defaults_and_validation():
    s = sig.multisine(100, 0.05, 1, _rng(0))
    assert s.shape == (100, 1) and np.abs(s).max() == pytest.approx(1.0)
    with pytest.raises(ConfigError, match="Nyquist"):
        sig.multisine(100, 0.01, 1, _rng(0), f_max=60.0)
    with pytest.raises(ConfigError, match="f_min"):
        sig.multisine(100, 0.01, 1, _rng(0), f_min=5.0, f_max=2.0)
    with pytest.raises(ConfigError, match="rng"):
        sig.multisine(100, 0.01, 1, 0)
    with pytest.raises(ConfigError, match="n_steps"):
        sig.multisine(0, 0.01, 1, _rng(0))
    with pytest.raises(ConfigError, match="ts"):
        sig.multisine(10, -0.01, 1, _rng(0))


def test_aprbs_hold_lengths():
    s = sig.aprbs(2000, 1, _rng(6), -1.0, 1.0, min_hold=7, max_hold=19)[:, 0]
    change = np.flatnonzero(np.diff(s) != 0) + 1
    holds = np.diff(np.concatenate([[0], change]))
    assert holds.min() >= 7 and holds.max() <= 19
    assert 2000 - change[-1] <= 19  # the last hold is cut by the record
    assert len(np.unique(s)) == len(change) + 1  # a new level at every change
    with pytest.raises(ConfigError, match="max_hold"):
        sig.aprbs(10, 1, _rng(0), -1.0, 1.0, 5, 4)
    with pytest.raises(ConfigError, match="low <= high"):
        sig.aprbs(10, 1, _rng(0), 1.0, -1.0, 1, 4)
    with pytest.raises(ConfigError, match="min_hold"):
        sig.aprbs(10, 1, _rng(0), -1.0, 1.0, 0, 4)


def test_steps_and_ramps_structure():
    s = sig.steps(300, 1, _rng(7), 0.0, 1.0, n_changes=3)[:, 0]
    assert np.count_nonzero(np.diff(s)) == 3
    r = sig.ramps(300, 1, _rng(8), 0.0, 1.0, n_segments=3)[:, 0]
    # piecewise linear: the second difference vanishes except at the two interior knots
    kinks = np.flatnonzero(np.abs(np.diff(r, 2)) > 1e-12)
    assert len(kinks) == 2
    assert np.all(np.abs(np.diff(r)) < 1.0)  # continuous: no jumps
    # short records: fewer changes than asked, no error
    assert sig.steps(2, 2, _rng(0), n_changes=5).shape == (2, 2)
    assert sig.ramps(1, 1, _rng(0)).shape == (1, 1)


@pytest.mark.parametrize("kind", ["constant", "ramps", "steps", "mixed"])
def test_speed_profile(kind):
    for seed in range(4):
        w = sig.speed_profile(400, 1e-4, _rng(seed), 900.0, -300.0, kind=kind)
        assert w.shape == (400,)
        assert w.min() >= -300.0 and w.max() <= 900.0
        np.testing.assert_array_equal(
            w, sig.speed_profile(400, 1e-4, _rng(seed), 900.0, -300.0, kind=kind)
        )
    w = sig.speed_profile(400, 1e-4, _rng(0), 900.0, kind=kind)
    assert w.min() >= 0.0  # default: one direction of rotation
    if kind == "constant":
        assert np.all(w == w[0])


def test_speed_profile_mixed_draws_all_kinds_and_validates():
    seen = set()
    for seed in range(30):
        w = sig.speed_profile(200, 1e-4, _rng(seed), 500.0, kind="mixed")
        d = np.diff(w)
        if np.all(d == 0):
            seen.add("constant")
        elif np.count_nonzero(d) <= 2:
            seen.add("steps")
        else:
            seen.add("ramps")
    assert seen == {"constant", "steps", "ramps"}
    with pytest.raises(ConfigError, match="kind"):
        sig.speed_profile(10, 1e-4, _rng(0), 500.0, kind="sine")
    with pytest.raises(ConfigError, match="omega_max"):
        sig.speed_profile(10, 1e-4, _rng(0), -5.0)
