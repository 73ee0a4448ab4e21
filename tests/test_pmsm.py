"""PMSM plants: co-energy physics, saturation, exact solutions, inverter, delay, noise, excite."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.linalg import expm

from icndm_mpc._core.errors import ConfigError, NonFiniteError, ShapeError
from icndm_mpc.plants import get_system, rk4_zoh
from icndm_mpc.plants.pmsm import (
    PMSMNominal,
    PMSMParams,
    PMSMPlant,
    PMSMTruth,
    current_derivative,
    differential_inductance,
    excite,
    flux_linkage,
    nominal_current_derivative,
    nominal_flux_linkage,
)

P = PMSMParams()


def _disk(radius: float, n_r: int = 81, n_phi: int = 181) -> tuple[np.ndarray, np.ndarray]:
    """Polar grid over the disk |i| <= radius, edge included."""
    r, phi = np.meshgrid(np.linspace(0.0, radius, n_r), np.linspace(0.0, 2 * np.pi, n_phi))
    return (r * np.cos(phi)).ravel(), (r * np.sin(phi)).ravel()


def _fd_jacobian(i_d, i_q, h=1e-3):
    """Central finite-difference Jacobian of the flux map: [[dpsi_d/di_d, dpsi_d/di_q], ...]."""
    pdp, pqp = flux_linkage(i_d + h, i_q, P)
    pdm, pqm = flux_linkage(i_d - h, i_q, P)
    j_dd, j_qd = (pdp - pdm) / (2 * h), (pqp - pqm) / (2 * h)
    pdp, pqp = flux_linkage(i_d, i_q + h, P)
    pdm, pqm = flux_linkage(i_d, i_q - h, P)
    j_dq, j_qq = (pdp - pdm) / (2 * h), (pqp - pqm) / (2 * h)
    return j_dd, j_dq, j_qd, j_qq


def _exact_nominal(x0, v, omega, ts):
    """Exact ZOH solution of the nominal model (linear at constant speed), via expm."""
    a = np.array([[-P.r_s / P.l_d, omega * P.l_q / P.l_d],
                  [-omega * P.l_d / P.l_q, -P.r_s / P.l_q]])
    aug = np.zeros((5, 5))
    aug[:2, :2] = a
    aug[:2, 2:4] = np.diag([1 / P.l_d, 1 / P.l_q])
    aug[1, 4] = -omega * P.psi_p / P.l_q  # the back-EMF as a constant input
    e = expm(aug * ts)
    out = [np.asarray(x0, float)]
    for vk in v:
        out.append(e[:2, :2] @ out[-1] + e[:2, 2:] @ np.r_[vk, 1.0])
    return np.array(out)


# --- co-energy physics ---------------------------------------------------------------------------


def test_differential_inductance_is_spd_and_reciprocal_on_the_disk():
    i_d, i_q = _disk(P.i_max)
    l_dd, l_dq, l_qq = differential_inductance(i_d, i_q, P)
    lam_min = 0.5 * (l_dd + l_qq) - np.sqrt(0.25 * (l_dd - l_qq) ** 2 + l_dq**2)
    assert lam_min.min() > 0.2 * P.l_d  # uniformly positive definite, edge included
    # energy reciprocity: the finite-difference Jacobian of the flux map is symmetric and
    # equals the analytic Hessian of the co-energy
    j_dd, j_dq, j_qd, j_qq = _fd_jacobian(i_d, i_q)
    scale = P.l_q
    np.testing.assert_allclose(j_dq, j_qd, rtol=0, atol=1e-7 * scale)
    for fd, an in ((j_dd, l_dd), (j_dq, l_dq), (j_qd, l_dq), (j_qq, l_qq)):
        np.testing.assert_allclose(fd, an, rtol=0, atol=1e-7 * scale)
    # cross-saturation is present, not a decoupled model in disguise
    assert np.max(np.abs(l_dq)) > 0.01 * P.l_q


def test_incremental_lq_at_nominal_current_is_40_to_60_percent_below():
    _, _, _, j_qq = _fd_jacobian(np.array([0.0]), np.array([P.i_nom]))
    drop = 1.0 - j_qq[0] / P.l_q
    assert 0.40 <= drop <= 0.60, drop
    # and it saturates monotonically with |i_q| (both signs)
    i_q = np.linspace(-P.i_max, P.i_max, 401)
    l_qq = differential_inductance(np.zeros_like(i_q), i_q, P)[2]
    np.testing.assert_allclose(l_qq, l_qq[::-1], rtol=1e-14)
    assert np.all(np.diff(l_qq[200:]) < 0)


def test_truth_equals_nominal_at_small_currents():
    # exact at the origin: flux (psi_p, 0), Hessian diag(L_d, L_q)
    pd, pq = flux_linkage(0.0, 0.0, P)
    assert pd == pytest.approx(P.psi_p, rel=1e-15) and pq == 0.0
    l_dd, l_dq, l_qq = differential_inductance(0.0, 0.0, P)
    np.testing.assert_allclose([l_dd, l_dq, l_qq], [P.l_d, 0.0, P.l_q], rtol=1e-15, atol=0)
    # the flux error vanishes to second order: 10x smaller currents, ~100x smaller error
    rng = np.random.default_rng(0)
    direction = rng.normal(size=(2, 50))
    errs = []
    for eps in (1.0, 0.1):
        i_d, i_q = eps * direction
        t = np.stack(flux_linkage(i_d, i_q, P))
        n = np.stack(nominal_flux_linkage(i_d, i_q, P))
        errs.append(np.max(np.abs(t - n)))
    assert errs[1] < 1e-6 * P.psi_p
    assert 50.0 < errs[0] / errs[1] < 200.0
    # the vector field: identical at i = 0 for any v, omega, converging as |i| -> 0
    truth, nominal = PMSMTruth(), PMSMNominal()
    u = np.column_stack([rng.uniform(-100, 100, (50, 2)), rng.uniform(-1200, 1200, 50)])
    x0 = np.zeros((50, 2))
    np.testing.assert_allclose(truth.f(x0, u), nominal.f(x0, u), rtol=1e-13, atol=0)
    rel = []
    for eps in (1e-1, 1e-2):
        x = eps * direction.T
        df = truth.f(x, u) - nominal.f(x, u)
        rel.append(np.max(np.abs(df)) / np.max(np.abs(nominal.f(x, u))))
    assert rel[1] < 1e-5 and 5.0 < rel[0] / rel[1] < 20.0


def test_current_derivative_solves_the_flux_equations():
    rng = np.random.default_rng(1)
    i_d, i_q = _disk(P.i_max, 21, 37)
    v_d, v_q = rng.uniform(-150, 150, (2, i_d.size))
    w = rng.uniform(-1250, 1250, i_d.size)
    did, diq = current_derivative(i_d, i_q, v_d, v_q, w, P)
    l_dd, l_dq, l_qq = differential_inductance(i_d, i_q, P)
    pd, pq = flux_linkage(i_d, i_q, P)
    np.testing.assert_allclose(l_dd * did + l_dq * diq, v_d - P.r_s * i_d + w * pq,
                               rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(l_dq * did + l_qq * diq, v_q - P.r_s * i_q - w * pd,
                               rtol=1e-12, atol=1e-9)
    # f_flux is the same dynamics in flux coordinates
    truth = PMSMTruth()
    x, u = np.column_stack([i_d, i_q]), np.column_stack([v_d, v_q, w])
    dpsi = truth.f_flux(truth.flux(x), u)
    np.testing.assert_allclose(np.einsum("bij,bj->bi", truth.inductance(x), truth.f(x, u)),
                               dpsi, rtol=1e-11, atol=1e-9)
    # the nominal helper is the documented nominal model
    nd, nq = nominal_current_derivative(i_d, i_q, v_d, v_q, w, P)
    np.testing.assert_allclose(P.l_d * nd, v_d - P.r_s * i_d + w * P.l_q * i_q, rtol=1e-12)


def test_current_from_flux_inverts_the_flux_map():
    truth = PMSMTruth()
    i_d, i_q = _disk(1.2 * P.i_max, 41, 91)
    i = np.column_stack([i_d, i_q])
    back = truth.current_from_flux(truth.flux(i))
    np.testing.assert_allclose(back, i, rtol=0, atol=1e-12 * 1.2 * P.i_max)


def test_flux_functions_accept_casadi_symbols():
    ca = pytest.importorskip("casadi")
    i = ca.SX.sym("i", 2)
    v = ca.SX.sym("v", 3)
    psi = ca.vertcat(*flux_linkage(i[0], i[1], P, xp=ca))
    lmat = differential_inductance(i[0], i[1], P, xp=ca)
    di = ca.vertcat(*current_derivative(i[0], i[1], v[0], v[1], v[2], P, xp=ca))
    fun = ca.Function("f", [i, v], [psi, ca.jacobian(psi, i), ca.vertcat(*lmat), di])
    x = np.array([-210.0, 170.0])
    u = np.array([30.0, -20.0, 900.0])
    psi_n, jac, lm, di_n = (np.asarray(a).ravel() for a in fun(x, u))
    np.testing.assert_allclose(psi_n, flux_linkage(x[0], x[1], P), rtol=1e-14)
    l_dd, l_dq, l_qq = differential_inductance(x[0], x[1], P)
    np.testing.assert_allclose(lm, [l_dd, l_dq, l_qq], rtol=1e-13)
    np.testing.assert_allclose(jac, [l_dd, l_dq, l_dq, l_qq], rtol=1e-13)
    np.testing.assert_allclose(di_n, PMSMTruth().f(x[None], u[None])[0], rtol=1e-12)


# --- simulation ----------------------------------------------------------------------------------


@pytest.mark.slow
def test_flux_coordinate_simulation_matches_current_coordinates():
    x, u = excite(3, 200, seed=5)  # realistic, heavily saturated operation
    truth = PMSMTruth()
    flux_sim = truth.simulate(x[:, 0], u)
    np.testing.assert_allclose(flux_sim, x, rtol=0, atol=1e-9)  # excite records this plant
    cur_sim = rk4_zoh(truth.f, x[:, 0], u, truth.default_ts, 40)
    np.testing.assert_allclose(flux_sim, cur_sim, rtol=0, atol=1e-8 * P.i_max)
    assert np.max(np.abs(x)) > 0.5 * P.i_nom


def test_nominal_plant_matches_exact_solution():
    rng = np.random.default_rng(2)
    ts, n_steps = 1e-4, 400
    for rpm in (3000.0, -1500.0):
        w = P.rpm_to_omega_e(rpm)
        x0 = np.array([-60.0, 40.0])
        # voltages near the steady state of x0, so that the currents stay physical
        v_ss = np.array([P.r_s * x0[0] - w * P.l_q * x0[1],
                         P.r_s * x0[1] + w * (P.l_d * x0[0] + P.psi_p)])
        v = v_ss + rng.uniform(-5, 5, (n_steps, 2))
        ref = _exact_nominal(x0, v, w, ts)
        plant = PMSMPlant(PMSMNominal(), ts=ts, inverter=None)  # the motor alone
        got = [plant.reset(x0)]
        got += [plant.step(vk, w) for vk in v]
        scale = np.max(np.abs(ref))
        np.testing.assert_allclose(np.array(got), ref, rtol=0, atol=1e-8 * scale)
        sim = PMSMNominal().simulate(x0, np.column_stack([v, np.full(n_steps, w)]))
        np.testing.assert_allclose(sim, ref, rtol=0, atol=1e-8 * scale)


def test_truth_plant_steps_like_simulate():
    truth = PMSMTruth()
    x, u = excite(1, 100, seed=8)
    plant = PMSMPlant(truth, inverter=None)  # the motor alone
    got = [plant.reset(x[0, 0])] + [plant.step(uk[:2], uk[2]) for uk in u[0]]
    np.testing.assert_allclose(np.array(got), truth.simulate(x[0, 0], u[0]), rtol=0, atol=1e-10)
    np.testing.assert_array_equal(plant.i_true, got[-1])
    # behind the typical inverter the plant steps the recorded commands as the excitation did
    x, u = excite(1, 100, seed=8, inverter=truth.inverter)
    plant = PMSMPlant(truth)
    got = [plant.reset(x[0, 0])] + [plant.step(uk[:2], uk[2]) for uk in u[0]]
    np.testing.assert_allclose(np.array(got), x[0], rtol=0, atol=1e-10)


# --- inverter, delay, noise ----------------------------------------------------------------------


def test_voltage_circle_is_enforced():
    plant = PMSMPlant(PMSMTruth())
    assert plant.u_max == pytest.approx(300.0 / np.sqrt(3.0)) and plant.i_max == 400.0
    ref = PMSMPlant(PMSMTruth())
    w = P.omega_e_nom
    for cmd in ([1000.0, 0.0], [-3e4, 4e4], [120.0, -130.0]):
        cmd = np.asarray(cmd)
        plant.step(cmd, w)
        v = plant.last_applied_voltage
        assert np.hypot(*v) == pytest.approx(plant.u_max, rel=1e-14)
        cross = v[0] * cmd[1] - v[1] * cmd[0]
        assert cross == pytest.approx(0.0, abs=1e-9 * np.hypot(*cmd))  # same angle
        assert np.dot(v, cmd) > 0
        ref.step(v, w)  # the projected command gives the same motion
        np.testing.assert_array_equal(plant.i_true, ref.i_true)
    inside = np.array([50.0, -60.0])
    plant.step(inside, w)
    np.testing.assert_array_equal(plant.last_applied_voltage, inside)


def test_one_step_delay_shifts_the_voltage_by_one_sample():
    rng = np.random.default_rng(4)
    v = rng.uniform(-30, 30, (50, 2))
    w = P.rpm_to_omega_e(2000.0)
    x0 = np.array([-20.0, 30.0])
    direct = PMSMPlant(PMSMTruth(), delay_steps=0)
    delayed = PMSMPlant(PMSMTruth(), delay_steps=1)
    direct.reset(x0)
    delayed.reset(x0)
    shifted = np.vstack([np.zeros((1, 2)), v[:-1]])
    for k in range(50):
        y1 = direct.step(shifted[k], w)
        y2 = delayed.step(v[k], w)
        np.testing.assert_array_equal(y1, y2)
        np.testing.assert_array_equal(delayed.last_applied_voltage, shifted[k])
    # the delay is real: without shifting the trajectories differ
    again = PMSMPlant(PMSMTruth())
    again.reset(x0)
    assert not np.allclose([again.step(vk, w) for vk in v][-1], y2)


@pytest.mark.parametrize("motor", [PMSMTruth(), PMSMNominal()], ids=["truth", "nominal"])
@pytest.mark.parametrize("n", [2, 3])
def test_n_step_delay_shifts_the_voltage_by_n_samples(motor, n):
    rng = np.random.default_rng(n)
    v = rng.uniform(-30, 30, (40, 2))
    v0 = np.array([4.0, -3.0])  # fills the delay line: acts during the first n samples
    w = P.rpm_to_omega_e(1500.0)
    x0 = np.array([-10.0, 25.0])
    direct = PMSMPlant(motor, delay_steps=0)
    delayed = PMSMPlant(motor, delay_steps=n)
    assert delayed.delay_steps == n
    direct.reset(x0)
    delayed.reset(x0, v0=v0)
    shifted = np.vstack([np.tile(v0, (n, 1)), v[:-n]])
    for k in range(40):
        y1 = direct.step(shifted[k], w)
        y2 = delayed.step(v[k], w)
        np.testing.assert_array_equal(y1, y2)
        np.testing.assert_array_equal(delayed.last_applied_voltage, shifted[k])
    # reset refills the line with v0
    delayed.reset(x0, v0=v0)
    delayed.step(v[0], w)
    np.testing.assert_array_equal(delayed.last_applied_voltage, v0)


def test_sensor_noise_and_offset_are_deterministic_per_seed():
    def run(seed, noise=0.5, offset=(1.0, -2.0)):
        plant = PMSMPlant(PMSMTruth(), noise_std=noise, offset=offset, seed=seed)
        ys, true = [plant.reset((10.0, 20.0))], [plant.i_true]
        for _ in range(300):
            ys.append(plant.step((0.2, 50.0), 300.0))
            true.append(plant.i_true)
        return np.array(ys), np.array(true)

    y1, t1 = run(7)
    y2, t2 = run(7)
    y3, t3 = run(8)
    np.testing.assert_array_equal(y1, y2)
    np.testing.assert_array_equal(t1, t3)  # noise is on the sensor only
    assert not np.allclose(y1, y3)
    err = y1 - t1 - np.array([1.0, -2.0])
    assert np.all(np.abs(err.mean(axis=0)) < 4 * 0.5 / np.sqrt(301))
    np.testing.assert_allclose(err.std(axis=0), 0.5, rtol=0.15)
    y0, t0 = run(7, noise=0.0, offset=(0.0, 0.0))
    np.testing.assert_array_equal(y0, t0)
    # reset re-seeds: a second episode repeats the first
    plant = PMSMPlant(PMSMTruth(), noise_std=0.5, seed=3)
    a = [plant.reset()] + [plant.step((1.0, 1.0), 0.0) for _ in range(5)]
    b = [plant.reset()] + [plant.step((1.0, 1.0), 0.0) for _ in range(5)]
    np.testing.assert_array_equal(a, b)


# --- training data -------------------------------------------------------------------------------


@pytest.mark.slow
def test_excite_is_deterministic_and_within_limits():
    x1, u1 = excite(4, 600, seed=11)
    x2, u2 = excite(4, 600, seed=11)
    np.testing.assert_array_equal(x1, x2)
    np.testing.assert_array_equal(u1, u2)
    x3, _ = excite(4, 600, seed=12)
    assert not np.allclose(x1, x3)
    assert x1.shape == (4, 601, 2) and u1.shape == (4, 600, 3)
    assert np.all(np.isfinite(x1)) and np.all(np.isfinite(u1))
    assert np.max(np.hypot(x1[..., 0], x1[..., 1])) <= 1.05 * P.i_max
    assert np.max(np.hypot(u1[..., 0], u1[..., 1])) <= P.u_max * (1 + 1e-12)
    assert np.max(np.abs(u1[..., 2])) <= P.omega_e_max * (1 + 1e-12)
    # speed is exogenous: held over each sample, recorded as given
    xn, un = excite(2, 200, seed=11, truth=False)
    np.testing.assert_allclose(PMSMNominal().simulate(xn[:, 0], un), xn, rtol=0, atol=1e-9)


@pytest.mark.slow
def test_excite_covers_the_operating_range():
    x, u = excite(12, 2000, seed=0)
    i_d, i_q = x[:, :-1, 0], x[:, :-1, 1]
    rpm = np.abs(P.omega_e_to_rpm(u[..., 2]))
    assert i_d.min() < -0.75 * P.i_max and i_q.min() < -0.6 * P.i_max < 0.6 * P.i_max < i_q.max()
    near_nominal = (rpm > 0.9 * P.n_nom) & (rpm < 1.1 * P.n_nom)
    assert near_nominal.mean() > 0.2
    # field weakening at nominal speed: negative i_d with load current, voltage near the limit
    fw = near_nominal & (i_d < -0.3 * P.i_max) & (np.abs(i_q) > 0.25 * P.i_max)
    assert fw.mean() > 0.02
    vmag = np.hypot(u[..., 0], u[..., 1])
    assert np.mean(vmag[near_nominal] > 0.8 * P.u_max) > 0.1


# --- parameters and bad input --------------------------------------------------------------------


def test_params_units_and_registry():
    truth = get_system("pmsm")
    assert isinstance(truth, PMSMTruth) and truth.name == "pmsm"
    assert isinstance(get_system("pmsm_nominal"), PMSMNominal)
    assert truth.state_names == ("i_d", "i_q") and truth.input_names == ("v_d", "v_q", "omega_e")
    assert truth.input_units == ("V", "V", "rad/s") and truth.default_ts == 1e-4
    d = json.loads(json.dumps(truth.params()))
    assert PMSMParams(**d) == P
    assert get_system("pmsm", **d).motor_params == P
    assert P.rpm_to_omega_e(3000.0) == pytest.approx(3 * 2 * np.pi * 50.0, rel=1e-15)
    assert P.omega_e_to_rpm(P.rpm_to_omega_e(1234.5)) == pytest.approx(1234.5, rel=1e-15)
    np.testing.assert_allclose(P.rpm_to_omega_e(np.array([0.0, 4000.0])), [0.0, P.omega_e_max])
    assert P.u_max == pytest.approx(300.0 / np.sqrt(3.0), rel=1e-15)
    assert PMSMTruth(r_s=0.02).motor_params.r_s == 0.02


def test_bad_input_raises():
    with pytest.raises(ConfigError, match="l_d"):
        PMSMParams(l_d=-1e-3)
    with pytest.raises(ConfigError, match="l_q_inf"):
        PMSMParams(l_q_inf=2e-3)
    with pytest.raises(ConfigError, match="integer"):
        PMSMParams(p=0)
    with pytest.raises(ConfigError, match="cross-saturation"):
        PMSMParams(l_cross=1e-3)
    with pytest.raises(ConfigError, match="unknown key"):
        PMSMTruth(l_dd=1.0)
    for bad in (-1, 1.5, True, "1"):
        with pytest.raises(ConfigError, match="delay_steps"):
            PMSMPlant(delay_steps=bad)
    with pytest.raises(ConfigError, match="noise_std"):
        PMSMPlant(noise_std=-1.0)
    plant = PMSMPlant()
    with pytest.raises(ShapeError, match=r"v_cmd: expected shape \(2\), got \(3,\)"):
        plant.step(np.zeros(3), 0.0)
    with pytest.raises(NonFiniteError, match="v_cmd"):
        plant.step([np.nan, 0.0], 0.0)
    with pytest.raises(NonFiniteError, match="omega_e"):
        plant.step([0.0, 0.0], np.inf)
    with pytest.raises(ShapeError, match="omega_e"):
        plant.step([0.0, 0.0], [1.0, 2.0])
    with pytest.raises(ShapeError, match="i0"):
        plant.reset((1.0, 2.0, 3.0))
    with pytest.raises(ShapeError, match="u"):
        PMSMTruth().f(np.zeros((4, 2)), np.zeros((4, 2)))
    with pytest.raises(ShapeError, match="x0"):
        PMSMTruth().simulate(np.zeros(3), np.zeros((5, 3)))
    with pytest.raises(ConfigError, match="n_steps"):
        excite(2, 0, seed=0)
    with pytest.raises(ConfigError, match="ts"):
        excite(2, 10, seed=0, ts=-1e-4)


@pytest.mark.parametrize("truth", [True, False], ids=["truth", "nominal"])
def test_steady_state_voltage_holds_the_currents(truth):
    from icndm_mpc.plants.pmsm import steady_state_voltage

    motor = PMSMTruth() if truth else PMSMNominal()
    flux = flux_linkage if truth else nominal_flux_linkage
    i = np.array([[-120.0, 150.0], [30.0, -200.0], [0.0, 0.0]])
    w = np.array([P.rpm_to_omega_e(2500.0), -P.rpm_to_omega_e(800.0), 100.0])
    v_d, v_q = steady_state_voltage(i[:, 0], i[:, 1], w, P, flux)
    # the currents' derivative vanishes at that voltage
    di = motor.f(i, np.stack([v_d, v_q, w], axis=1))
    np.testing.assert_allclose(di, 0.0, atol=1e-9)
    # scalars work as well (no array calls)
    assert steady_state_voltage(0.0, 0.0, 10.0, P, flux) == (0.0, 10.0 * P.psi_p)
