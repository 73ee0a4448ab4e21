"""Benchmark plants against closed-form solutions, scipy references and the RK4 order."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from icndm_mpc._core.errors import ConfigError, NonFiniteError, ShapeError
from icndm_mpc.plants import SYSTEM_NAMES, System, get_system, rk4_zoh
from icndm_mpc.plants.duffing import DUFFING_REGIMES, Duffing, DuffingParams
from icndm_mpc.plants.lorenz import SwitchingLorenz
from icndm_mpc.plants.vanderpol import VanDerPol

TOL = 1e-8


def _zoh_lti(a: np.ndarray, b: np.ndarray, x0: np.ndarray, u: np.ndarray, ts: float):
    """Exact ZOH discretisation of ``x' = A x + B u`` through the augmented exponential."""
    n, m = b.shape
    aug = np.zeros((n + m, n + m))
    aug[:n, :n], aug[:n, n:] = a, b
    e = expm(aug * ts)
    ad, bd = e[:n, :n], e[:n, n:]
    out = [x0]
    for uk in u:
        out.append(ad @ out[-1] + bd @ uk)
    return np.array(out)


def test_registry_names_and_unknown():
    assert SYSTEM_NAMES == (
        "duffing",
        "duffing_chaotic",
        "vanderpol",
        "lorenz",
        "pmsm",
        "pmsm_nominal",
        "gem",
    )
    with pytest.raises(ConfigError, match="expected one of .*duffing.*lorenz"):
        get_system("dufing")
    with pytest.raises(ConfigError, match="unknown key.*gama"):
        get_system("duffing", gama=1.0)
    with pytest.raises(ConfigError, match="fixed by the name"):
        get_system("duffing_chaotic", regime="hardening")


@pytest.mark.parametrize("name", ["duffing", "duffing_chaotic", "vanderpol", "lorenz"])
def test_plants_describe_themselves(name):
    plant = get_system(name)
    assert isinstance(plant, System)
    assert plant.name == name
    n, m = plant.n_states, plant.n_inputs
    assert len(plant.state_units) == n and len(plant.input_units) == m
    assert plant.default_ts > 0
    # params() is the constructor's vocabulary: rebuilding gives the same plant
    again = get_system(name, **plant.params())
    x = np.random.default_rng(0).normal(size=(5, n))
    u = np.random.default_rng(1).normal(size=(5, m))
    np.testing.assert_array_equal(plant.f(x, u, 0.7), again.f(x, u, 0.7))
    assert plant.f(x, u, 0.7).shape == (5, n)


def test_duffing_regimes_and_vector_field():
    hard = get_system("duffing")
    assert hard.params() == {"delta": 0.5, "alpha": 1.0, "beta": 1.0, "gamma": 0.0, "omega": 1.0}
    chaos = get_system("duffing_chaotic")
    assert chaos.params() == {"delta": 0.3, "alpha": -1.0, "beta": 1.0, "gamma": 0.5, "omega": 1.2}
    x = np.array([[0.7, -0.3]])
    u = np.array([[0.25]])
    t = 2.0
    want = -0.3 * -0.3 + 0.7 - 0.7**3 + 0.25 + 0.5 * np.cos(1.2 * t)
    np.testing.assert_allclose(chaos.f(x, u, t), [[-0.3, want]], rtol=0, atol=1e-15)
    # the forcing depends on time only: same (x, u), different t, different rate
    assert chaos.f(x, u, 0.0)[0, 1] != chaos.f(x, u, 1.0)[0, 1]
    np.testing.assert_array_equal(hard.f(x, u, 0.0), hard.f(x, u, 5.0))
    with pytest.raises(ConfigError, match="regime"):
        Duffing(regime="soft")
    with pytest.raises(ConfigError, match="omega"):
        DuffingParams(omega=0.0)
    assert DUFFING_REGIMES["chaotic"].gamma == 0.5


def test_duffing_linear_constant_input_closed_form():
    """beta = 0: damped linear oscillator, closed-form step response."""
    delta, alpha, u0 = 0.5, 1.0, 0.8
    plant = get_system("duffing", beta=0.0)
    x0, v0 = 1.3, -0.4
    n_steps, ts = 400, plant.default_ts
    x = plant.simulate(np.array([x0, v0]), np.full((n_steps, 1), u0))
    t = np.arange(n_steps + 1) * ts
    wd = np.sqrt(alpha - delta**2 / 4)
    c1 = x0 - u0 / alpha
    c2 = (v0 + 0.5 * delta * c1) / wd
    env = np.exp(-0.5 * delta * t)
    pos = u0 / alpha + env * (c1 * np.cos(wd * t) + c2 * np.sin(wd * t))
    vel = env * (
        (-0.5 * delta * c1 + wd * c2) * np.cos(wd * t)
        + (-0.5 * delta * c2 - wd * c1) * np.sin(wd * t)
    )
    np.testing.assert_allclose(x[:, 0], pos, rtol=0, atol=TOL)
    np.testing.assert_allclose(x[:, 1], vel, rtol=0, atol=TOL)


def test_duffing_linear_zoh_input_matches_exact_discretisation():
    plant = get_system("duffing", beta=0.0, delta=0.2, alpha=2.0)
    rng = np.random.default_rng(4)
    u = rng.uniform(-1, 1, size=(3, 300, 1))
    x0 = rng.uniform(-2, 2, size=(3, 2))
    x = plant.simulate(x0, u)
    a = np.array([[0.0, 1.0], [-2.0, -0.2]])
    b = np.array([[0.0], [1.0]])
    for i in range(3):
        ref = _zoh_lti(a, b, x0[i], u[i], plant.default_ts)
        np.testing.assert_allclose(x[i], ref, rtol=0, atol=TOL)


def test_vanderpol_mu0_is_harmonic_oscillator():
    plant = VanDerPol(mu=0.0)
    assert get_system("vanderpol").params() == {"mu": 1.0}
    rng = np.random.default_rng(5)
    u = rng.uniform(-1, 1, size=(2, 400, 1))
    x0 = rng.uniform(-2, 2, size=(2, 2))
    x = plant.simulate(x0, u)
    ts = plant.default_ts
    c, s = np.cos(ts), np.sin(ts)
    for i in range(2):
        ref = [x0[i]]
        for uk in u[i, :, 0]:
            p, v = ref[-1]
            # x = uk + (p - uk) cos t + v sin t
            ref.append([uk + (p - uk) * c + v * s, -(p - uk) * s + v * c])
        np.testing.assert_allclose(x[i], np.array(ref), rtol=0, atol=TOL)


def test_vanderpol_limit_cycle_amplitude():
    """mu = 1, u = 0: the limit cycle's amplitude is 2.0086 (classical value)."""
    plant = get_system("vanderpol")
    x = plant.simulate(np.array([0.1, 0.0]), np.zeros((1200, 1)))  # 60 s
    assert abs(np.abs(x[600:, 0]).max() - 2.0086) < 2e-3


def _lorenz_reference(plant, x0, u, ts):
    """solve_ivp (DOP853, rtol 1e-13) piecewise over samples and switch instants."""
    out, xc = [x0], x0.copy()
    for k, uk in enumerate(u):
        a, b = k * ts, (k + 1) * ts
        cuts = [a, *[s for s in plant.switch_times if a < s < b], b]
        for c0, c1 in zip(cuts[:-1], cuts[1:], strict=True):
            sigma, rho, beta = plant.p.regimes[int(plant.regime_index(0.5 * (c0 + c1)))]

            def rhs(t, y, sigma=sigma, rho=rho, beta=beta, uk=uk):
                return [
                    sigma * (y[1] - y[0]) + uk[0],
                    y[0] * (rho - y[2]) - y[1] + uk[1],
                    y[0] * y[1] - beta * y[2] + uk[2],
                ]

            sol = solve_ivp(rhs, (c0, c1), xc, method="DOP853", rtol=1e-13, atol=1e-12)
            xc = sol.y[:, -1]
        out.append(xc)
    return np.array(out)


def test_switching_lorenz_matches_solve_ivp_across_switches():
    plant = SwitchingLorenz(min_dwell=0.137, max_dwell=0.4, horizon=10.0, schedule_seed=3)
    ts, n_steps = plant.default_ts, 200
    switches = plant.switch_times[(plant.switch_times > 0) & (plant.switch_times < n_steps * ts)]
    assert len(switches) >= 4
    # the switches fall inside sample periods, not on sample instants
    assert np.all(np.abs(switches / ts - np.round(switches / ts)) > 1e-6)
    rng = np.random.default_rng(0)
    u = rng.uniform(-5, 5, size=(n_steps, 3))
    x0 = np.array([1.0, 2.0, 20.0])
    ref = _lorenz_reference(plant, x0, u, ts)
    x = plant.simulate(x0, u)
    np.testing.assert_allclose(x, ref, rtol=0, atol=TOL)
    # RK4 straight across the discontinuities (the base simulator) is far less accurate
    naive = System.simulate(plant, x0, u)
    assert np.abs(naive - ref).max() > 1e3 * TOL


def test_switching_lorenz_schedule():
    a = SwitchingLorenz(schedule_seed=7)
    b = SwitchingLorenz(schedule_seed=7)
    c = SwitchingLorenz(schedule_seed=8)
    np.testing.assert_array_equal(a.switch_times, b.switch_times)
    np.testing.assert_array_equal(a.regime_sequence, b.regime_sequence)
    assert not np.array_equal(a.switch_times[:5], c.switch_times[:5])
    dwell = np.diff(a.switch_times)
    assert a.switch_times[0] == 0.0 and a.switch_times[-1] < a.p.horizon
    assert dwell.min() >= a.p.min_dwell and dwell.max() <= a.p.max_dwell
    assert np.all(np.diff(a.regime_sequence) != 0)  # every switch changes the regime
    assert set(a.regime_sequence.tolist()) == {0, 1, 2}
    assert [r[1] for r in a.p.regimes] == [28.0, 15.0, 35.0]
    # f uses the regime active at t (right-continuous at the switch instants)
    x = np.array([[1.0, 2.0, 3.0]])
    u = np.zeros((1, 3))
    for k in range(1, 4):
        t = a.switch_times[k]
        rho_new = a.p.regimes[a.regime_sequence[k]][1]
        rho_old = a.p.regimes[a.regime_sequence[k - 1]][1]
        assert a.f(x, u, t)[0, 1] == pytest.approx(1.0 * (rho_new - 3.0) - 2.0, abs=1e-14)
        assert a.f(x, u, np.nextafter(t, 0))[0, 1] == pytest.approx(rho_old - 3.0 - 2.0)
    # the schedule survives a round trip through JSON-like params (nested lists)
    again = get_system("lorenz", **a.params())
    np.testing.assert_array_equal(again.switch_times, a.switch_times)
    with pytest.raises(ConfigError, match="regimes"):
        SwitchingLorenz(regimes=[[10.0, 28.0]])
    with pytest.raises(ConfigError, match="max_dwell"):
        SwitchingLorenz(min_dwell=2.0, max_dwell=1.0)


def test_lorenz_switch_on_sample_instant():
    """A switch on a sample instant needs no split and still matches the reference."""
    plant = SwitchingLorenz(min_dwell=0.05, max_dwell=0.05, horizon=1.0, schedule_seed=1)
    ts = 0.01  # switches every 5 samples, exactly on the grid up to rounding
    u = np.zeros((30, 3))
    x0 = np.array([-3.0, 4.0, 25.0])
    ref = _lorenz_reference(plant, x0, u, ts)
    np.testing.assert_allclose(plant.simulate(x0, u, ts), ref, rtol=0, atol=TOL)


def test_rk4_zoh_is_fourth_order():
    """Error of rk4_zoh on the forced chaotic Duffing falls by 2^4 per halving of the step."""
    plant = get_system("duffing_chaotic")
    rng = np.random.default_rng(2)
    u = rng.uniform(-0.3, 0.3, size=(1, 20, 1))
    x0 = np.array([[0.5, -0.2]])
    ts = 0.25
    ref = rk4_zoh(plant.f, x0, u, ts, substeps=256)
    errs = [np.abs(rk4_zoh(plant.f, x0, u, ts, substeps=s) - ref).max() for s in (2, 4, 8)]
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all((orders > 3.7) & (orders < 4.3)), orders


def test_simulate_input_validation():
    plant = get_system("duffing")
    with pytest.raises(ShapeError, match=r"x0: expected shape \(\*, 2\)"):
        plant.simulate(np.zeros((2, 3)), np.zeros((2, 5, 1)))
    with pytest.raises(ShapeError, match="batch"):
        plant.simulate(np.zeros((2, 2)), np.zeros((3, 5, 1)))
    u = np.zeros((5, 1))
    u[2] = np.nan
    with pytest.raises(NonFiniteError):
        plant.simulate(np.zeros(2), u)
    with pytest.raises(ConfigError, match="ts"):
        plant.simulate(np.zeros(2), np.zeros((5, 1)), ts=-0.1)
    lorenz = get_system("lorenz")
    with pytest.raises(ConfigError, match="ts"):
        lorenz.simulate(np.zeros(3), np.zeros((5, 3)), ts=0.0)
    with pytest.raises(ShapeError, match="u: expected shape"):
        lorenz.simulate(np.zeros(3), np.zeros((5, 2)))
    # unbatched in, unbatched out
    assert plant.simulate(np.zeros(2), np.zeros((5, 1))).shape == (6, 2)
    assert lorenz.simulate(np.ones(3), np.zeros((5, 3))).shape == (6, 3)


def test_excite_is_the_one_place_a_plant_names_its_dataset_excitation():
    from icndm_mpc.data import simulate_dataset

    for name in ("duffing", "vanderpol", "lorenz", "pmsm_nominal"):
        ds = simulate_dataset(name, 2, 30, seed=4)
        plant = get_system(name, **ds.meta["params"])
        x, u, generator = plant.excite(2, 30, 4, ds.ts)
        np.testing.assert_array_equal(x, ds.x)
        np.testing.assert_array_equal(u, ds.u)
        assert generator == ds.meta["generator"]

    class Bare(System):
        state_names = ("x",)
        input_names = ("u",)

        def f(self, x, u, t=0.0):
            return -x + u

    with pytest.raises(ConfigError, match="no dataset excitation"):
        Bare().excite(1, 5, 0, 0.1)
