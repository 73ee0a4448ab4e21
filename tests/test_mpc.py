"""NMPC: settings, offset-free tracking, the voltage circle, delay compensation, fallbacks."""

# The plants here act the command as commanded (inverter=None): these tests are about the
# controller's arithmetic against its model; the inverter's dead time is tests/test_inverter.py's
# and the scenarios'.

from __future__ import annotations

import numpy as np
import pytest

from icndm_mpc._core.errors import ConfigError, NonFiniteError, ShapeError, SolverError
from icndm_mpc._core.resources import RESOURCES
from icndm_mpc.closedloop.sim import SimSettings, closed_loop
from icndm_mpc.control.base import load_settings
from icndm_mpc.control.disturbance import DisturbanceEstimator
from icndm_mpc.control.inject import can_inject, fail_next_solves
from icndm_mpc.control.mpc import NMPC
from icndm_mpc.control.settings import NMPCSettings
from icndm_mpc.plants.pmsm import PMSMNominal, PMSMPlant, PMSMTruth

NOMINAL = PMSMNominal()
U_MAX, I_MAX = NOMINAL.u_max, NOMINAL.i_max
W_NOM = NOMINAL.motor_params.omega_e_nom  # 3000 rpm, electrical rad/s


pytestmark = pytest.mark.usefixtures("quiet_runtime")


def run(ctrl, plant, ref, w, steps):
    """Closed loop by hand: returns measurements (steps, 2), commands, actions."""
    y = plant.reset()
    ctrl.reset()
    ys, us, acts = [], [], []
    for _ in range(steps):
        a = ctrl.step(y, ref, np.array([w]))
        y = plant.step(a.u, w)
        ys.append(y)
        us.append(a.u)
        acts.append(a)
    return np.array(ys), np.array(us), acts


# --------------------------------------------------------------------------- settings
def test_toml_files_load_and_unknown_keys_are_rejected(tmp_path):
    s = load_settings(NMPCSettings, RESOURCES / "controllers" / "nmpc.toml")
    assert s == NMPCSettings()  # the file documents the defaults
    bad = tmp_path / "bad.toml"
    bad.write_text((RESOURCES / "controllers" / "nmpc.toml").read_text() + "\nhorizn = 4\n")
    with pytest.raises(ConfigError, match="horizn"):
        load_settings(NMPCSettings, bad)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"horizon": 0},
        {"horizon": 2.0},
        {"solver": "snopt"},
        {"move_weights": (0.0, 1e-3)},
        {"current_weights": (0.0, 0.0)},
        {"terminal_weights": (1.0,)},
        {"disturbance_gain": 1.5},
        {"delay_compensation": 1},
        {"max_failures": 0},
        {"tol": -1.0},
    ],
)
def test_settings_reject_bad_values(kwargs):
    with pytest.raises(ConfigError):
        NMPCSettings(**kwargs)


def test_weights_must_match_the_model(nominal_model):
    with pytest.raises(ConfigError, match="current_weights"):
        NMPC(nominal_model, NMPCSettings(current_weights=(1.0, 1.0, 1.0),
                                         terminal_weights=(0.0, 0.0, 0.0)), U_MAX, I_MAX)


def test_disturbance_estimator_is_the_filtered_prediction_error():
    est = DisturbanceEstimator(2, 0.25)
    d1 = est.update(np.array([1.0, 2.0]), np.array([0.0, 0.0]))
    np.testing.assert_allclose(d1, [0.25, 0.5])
    d2 = est.update(np.array([1.0, 2.0]), np.array([1.0, 0.0]))
    np.testing.assert_allclose(d2, [0.75 * 0.25 + 0.0, 0.75 * 0.5 + 0.25 * 2.0])
    off = DisturbanceEstimator(2, 0.25, enabled=False)
    np.testing.assert_array_equal(off.update(np.ones(2), np.zeros(2)), np.zeros(2))
    with pytest.raises(ConfigError):
        DisturbanceEstimator(2, 0.0)


# --------------------------------------------------------------------------- tracking
@pytest.mark.parametrize("solver", ["ipopt", "sqpmethod"])
def test_nmpc_tracks_a_reachable_step_without_offset(nominal_model, solver):
    """Nominal plant with its own model, one-step delay, no noise: exact steady state."""
    ctrl = NMPC(nominal_model, NMPCSettings(horizon=8, solver=solver), U_MAX, I_MAX)
    plant = PMSMPlant(NOMINAL, substeps=1, delay_steps=1, inverter=None)
    ref = np.array([-50.0, 100.0])
    ys, us, acts = run(ctrl, plant, ref, W_NOM, 150)
    assert all(a.status == "ok" for a in acts)
    # settled after 100 samples (10 ms); tolerance = solver accuracy, 1e-6 of the step
    assert np.max(np.abs(ys[100:] - ref)) < 1e-4
    assert np.max(np.linalg.norm(us, axis=1)) <= U_MAX + 1e-9
    # the transient uses the full voltage (the circle is active, not a loose constraint)
    assert np.max(np.linalg.norm(us, axis=1)) > U_MAX - 1e-3


def test_nmpc_respects_the_circle_on_an_unreachable_reference(nominal_model):
    ctrl = NMPC(nominal_model, NMPCSettings(horizon=6), U_MAX, I_MAX)
    plant = PMSMPlant(NOMINAL, substeps=1, delay_steps=1, inverter=None)
    ys, us, _ = run(ctrl, plant, np.array([0.0, 350.0]), W_NOM, 60)
    norms = np.linalg.norm(us, axis=1)
    assert norms.max() <= U_MAX + 1e-9
    assert np.all(norms[10:] > U_MAX - 1e-3)  # saturated while the reference is unreachable


def test_delay_compensation_predicts_the_next_measurement(nominal_model):
    """With the exact model, x0 (the one-step prediction) equals the next measurement."""
    ctrl = NMPC(nominal_model, NMPCSettings(horizon=6), U_MAX, I_MAX)
    plant = PMSMPlant(NOMINAL, substeps=1, delay_steps=1, inverter=None)
    y = plant.reset()
    for _ in range(20):
        a = ctrl.step(y, np.array([-20.0, 60.0]), np.array([W_NOM]))
        y = plant.step(a.u, W_NOM)
        np.testing.assert_allclose(a.info["x0"], y, rtol=0, atol=1e-9)


def test_disturbance_estimator_removes_the_model_mismatch_offset(nominal_model):
    """Saturating truth plant, nominal model: offset-free only with the estimator."""
    ref = np.array([-50.0, 100.0])
    err = {}
    for est in (True, False):
        ctrl = NMPC(nominal_model, NMPCSettings(horizon=6, disturbance_estimator=est),
                    U_MAX, I_MAX)
        plant = PMSMPlant(PMSMTruth(), substeps=2, delay_steps=1, inverter=None)
        ys, _, _ = run(ctrl, plant, ref, W_NOM, 250)
        err[est] = np.max(np.abs(ys[-20:] - ref))
    assert err[True] < 1e-3
    assert err[False] > 0.1  # the nominal model alone leaves an offset


# --------------------------------------------------------------------------- robustness
def test_non_finite_or_misshaped_measurement_raises(nominal_model):
    ctrl = NMPC(nominal_model, NMPCSettings(horizon=5), U_MAX, I_MAX)
    ref, w = np.zeros(2), np.array([100.0])
    with pytest.raises(NonFiniteError, match="measurement"):
        ctrl.step(np.array([np.nan, 0.0]), ref, w)
    with pytest.raises(ShapeError, match="measurement"):
        ctrl.step(np.zeros(3), ref, w)
    with pytest.raises(NonFiniteError, match="exogenous"):
        ctrl.step(np.zeros(2), ref, np.array([np.inf]))
    with pytest.raises(ShapeError, match="reference"):
        ctrl.step(np.zeros(2), [[0.0, 0.0]], w)


def test_injected_failures_fall_back_to_the_shifted_plan_then_raise(nominal_model):
    ctrl = NMPC(nominal_model, NMPCSettings(horizon=6, max_failures=4), U_MAX, I_MAX)
    ref, w = np.array([-30.0, 80.0]), np.array([W_NOM])
    y = np.zeros(2)
    a = ctrl.step(y, ref, w)
    assert a.status == "ok"
    plan = ctrl._plan.copy()
    fail_next_solves(ctrl, 3)
    for k in (1, 2, 3):
        a = ctrl.step(y, ref, w)
        assert a.status == "fallback"
        # the shifted previous solution, guarded onto the circle like every command
        want = plan[k] * min(1.0, U_MAX / float(np.linalg.norm(plan[k])))
        np.testing.assert_array_equal(a.u, want)
    assert ctrl.step(y, ref, w).status == "ok"  # the count resets on success
    fail_next_solves(ctrl, 4)
    for _ in range(3):
        assert ctrl.step(y, ref, w).status == "fallback"
    with pytest.raises(SolverError, match="4"):
        ctrl.step(y, ref, w)


def test_a_real_solver_failure_is_flagged(nominal_model):
    """ipopt stopped after one iteration on a large step: not converged -> fallback."""
    ctrl = NMPC(nominal_model, NMPCSettings(horizon=6, max_iter=1), U_MAX, I_MAX)
    a = ctrl.step(np.zeros(2), np.array([-100.0, 200.0]), np.array([W_NOM]))
    assert a.status == "fallback"
    np.testing.assert_array_equal(a.u, np.zeros(2))  # no plan yet: zero voltage change
    assert "Maximum" in a.info["message"]


def test_closed_loop_is_deterministic_per_seed(nominal_model):
    ctrl = NMPC(nominal_model, NMPCSettings(horizon=5, solver="sqpmethod"), U_MAX, I_MAX)
    T = 40
    refs = np.tile([-20.0, 60.0], (T, 1))
    speed = np.full(T, W_NOM)

    def once(seed):
        sim = SimSettings(noise_std=0.5, seed=seed, progress=False)
        return closed_loop(PMSMNominal(), ctrl, refs, speed, sim)

    a, b, c = once(3), once(3), once(4)
    np.testing.assert_array_equal(a.v_cmd, b.v_cmd)
    np.testing.assert_array_equal(a.i_meas, b.i_meas)
    assert not np.array_equal(a.v_cmd, c.v_cmd)
    assert set(a.status) == {"ok"}


def test_solver_error_ends_a_closed_loop_run(nominal_model):
    ctrl = NMPC(nominal_model, NMPCSettings(horizon=5, max_failures=3), U_MAX, I_MAX)
    T = 10
    refs, speed = np.tile([-20.0, 60.0], (T, 1)), np.full(T, W_NOM)
    fail_next_solves(ctrl, 10)
    res = closed_loop(PMSMNominal(), ctrl, refs, speed,
                      SimSettings(progress=False, stop_on_error=False))
    assert res.n_steps == 2 and list(res.status) == ["fallback", "fallback"]
    assert "SolverError" not in res.error and "3" in res.error
    np.testing.assert_array_equal(res.v_cmd, np.zeros((2, 2)))  # no plan: hold zero volts


def test_offset_free_without_delay(nominal_model):
    """No computation delay, no compensation: the estimator uses the command just applied."""
    ctrl = NMPC(nominal_model, NMPCSettings(horizon=6, solver="sqpmethod",
                                            delay_compensation=False), U_MAX, I_MAX)
    plant = PMSMPlant(PMSMTruth(), substeps=2, delay_steps=0, inverter=None)
    ref = np.array([-60.0, 90.0])
    ys, _, acts = run(ctrl, plant, ref, W_NOM, 200)
    assert np.max(np.abs(ys[-20:] - ref)) < 1e-3
    np.testing.assert_array_equal(acts[5].info["x0"], ys[4])  # x0 is the measurement itself


# --------------------------------------------------------------------------- hooks, options
def test_failure_injection_lives_outside_the_controller(nominal_model):
    from icndm_mpc.control.pi import PIController

    ctrl = NMPC(nominal_model, NMPCSettings(horizon=5, max_failures=3), U_MAX, I_MAX)
    assert can_inject(ctrl) and not hasattr(NMPC, "fail_next")
    pi = PIController(NOMINAL.motor_params)
    assert not can_inject(pi)
    with pytest.raises(ConfigError, match="controller"):
        fail_next_solves(pi, 1)
    with pytest.raises(ConfigError, match="n"):
        fail_next_solves(ctrl, True)
    y, ref, w = np.zeros(2), np.array([-20.0, 50.0]), np.array([W_NOM])
    fail_next_solves(ctrl, 2)
    ctrl.reset()  # the count survives a reset (armed before a closed_loop run)
    acts = [ctrl.step(y, ref, w) for _ in range(3)]
    assert [a.status for a in acts] == ["fallback", "fallback", "ok"]
    assert "injected" in acts[0].info["message"]
    fail_next_solves(ctrl, 2)
    fail_next_solves(ctrl, 0)  # a new call replaces the count: disarmed
    assert ctrl.step(y, ref, w).status == "ok"


def test_nlpsol_options_merge_over_the_defaults(nominal_model, tmp_path):
    from icndm_mpc.control.mpc import nlpsol_options

    s = NMPCSettings(horizon=6, nlpsol_options={"ipopt": {"max_iter": 1}})
    opts = nlpsol_options(s)
    assert opts["ipopt"]["max_iter"] == 1 and opts["ipopt"]["tol"] == s.tol  # merged, not replaced
    assert nlpsol_options(NMPCSettings())["ipopt"]["max_iter"] == 100
    ctrl = NMPC(nominal_model, s, U_MAX, I_MAX)  # as max_iter = 1: not converged -> fallback
    a = ctrl.step(np.zeros(2), np.array([-100.0, 200.0]), np.array([W_NOM]))
    assert a.status == "fallback" and "Maximum" in a.info["message"]
    with pytest.raises(ConfigError, match="nlpsol_options"):
        NMPC(nominal_model, NMPCSettings(horizon=4, nlpsol_options={"no_such_option": 1}),
             U_MAX, I_MAX)
    with pytest.raises(ConfigError, match="nlpsol_options"):
        NMPCSettings(nlpsol_options=[1, 2])
    f = tmp_path / "opts.toml"
    f.write_text("[solver]\nsolver = \"sqpmethod\"\nhorizn = 4\n[solver.nlpsol_options]\n"
                 "max_iter = 3\n")
    with pytest.raises(ConfigError, match="horizn"):  # unknown keys still rejected
        load_settings(NMPCSettings, f)
    f.write_text("[solver]\nsolver = \"sqpmethod\"\n[solver.nlpsol_options]\nmax_iter = 3\n")
    loaded = load_settings(NMPCSettings, f)
    assert nlpsol_options(loaded)["max_iter"] == 3
    assert loaded == NMPCSettings(solver="sqpmethod", nlpsol_options={"max_iter": 3})
