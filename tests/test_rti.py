"""SQP/OSQP RTI: convergence to the NMPC, polygon, compiled vs CasADi linearisation, fallbacks."""

# The plants here act the command as commanded (inverter=None): these tests are about the
# controller's arithmetic against its model; the inverter's dead time is tests/test_inverter.py's
# and the scenarios'.

from __future__ import annotations

import numpy as np
import pytest
from conftest import shared_codegen

from icndm_mpc._core.errors import ConfigError, NonFiniteError, SolverError
from icndm_mpc.closedloop.sim import SimSettings, closed_loop
from icndm_mpc.control.inject import fail_next_solves
from icndm_mpc.control.mpc import NMPC
from icndm_mpc.control.rti import RTIController
from icndm_mpc.control.settings import NMPCSettings, RTISettings
from icndm_mpc.export import to_casadi
from icndm_mpc.plants.pmsm import PMSMNominal, PMSMPlant, PMSMTruth

NOMINAL = PMSMNominal()
U_MAX, I_MAX = NOMINAL.u_max, NOMINAL.i_max
W_NOM = NOMINAL.motor_params.omega_e_nom


pytestmark = pytest.mark.usefixtures("quiet_runtime")


@pytest.fixture(scope="module")
def truth_model():
    return to_casadi(PMSMTruth())


@pytest.fixture(scope="module")
def codegen_dir(tmp_path_factory):
    return shared_codegen(tmp_path_factory)


def rti(model, codegen_dir, **kw):
    return RTIController(model, RTISettings(codegen_dir=codegen_dir, **kw), U_MAX, I_MAX)


def test_bad_values_are_rejected():
    for kw in ({"polygon_sides": 3}, {"sqp_iterations": -1}, {"linearization": "jax"},
               {"osqp_eps_abs": 0.0, "osqp_eps_rel": 0.0}, {"osqp_polishing": "yes"},
               {"polygon_sides": 15}, {"qp_solver": "gurobi"},
               {"qp_solver": "daqp", "qp_form": "sparse"}):
        with pytest.raises(ConfigError):
            RTISettings(**kw)


def test_sqp_iterations_converge_to_the_nmpc_solution(truth_model, codegen_dir):
    """Same nonlinear (saturating) model and problem; constraints inactive -> same optimum."""
    common = {"horizon": 8, "move_weights": (1e-2, 1e-2)}
    y, ref, w = np.array([-40.0, 150.0]), np.array([-45.0, 160.0]), np.array([400.0])
    nmpc = NMPC(truth_model, NMPCSettings(tol=1e-12, **common), U_MAX, I_MAX)
    a_n = nmpc.step(y, ref, w)
    assert a_n.status == "ok"
    plan = nmpc._plan
    # precondition: the optimum is strictly inside the polygon and the current limit
    h = np.cos(np.pi / RTISettings().polygon_sides) * U_MAX
    assert np.max(np.linalg.norm(plan, axis=1)) < 0.9 * h
    assert np.max(np.linalg.norm(a_n.info["x_pred"], axis=1)) < 0.9 * I_MAX
    tight = {"osqp_eps_abs": 1e-11, "osqp_eps_rel": 1e-11, "osqp_max_iter": 200000,
             "osqp_polishing": True}
    err = {}
    for iters in (0, 15):
        ctrl = rti(truth_model, codegen_dir, sqp_iterations=iters, **tight, **common)
        a_r = ctrl.step(y, ref, w)
        assert a_r.status == "ok"
        err[iters] = np.linalg.norm(a_r.u - a_n.u) / np.linalg.norm(a_n.u)
    assert err[15] < 1e-4
    assert err[0] > 10 * err[15]  # the extra iterations are what closes the gap


def _assert_compiled_matches_casadi(model, codegen_dir, horizon, check_status=False):
    """The compiled ("c") and CasADi linearisations give the same steps on one sequence."""
    kw = {"horizon": horizon, "osqp_eps_abs": 1e-9, "osqp_eps_rel": 1e-9,
          "osqp_max_iter": 100000}
    c1 = rti(model, codegen_dir, linearization="c", **kw)
    c2 = rti(model, codegen_dir, linearization="casadi", **kw)
    y, w = np.array([-10.0, 30.0]), np.array([W_NOM])
    for ref in ([-40.0, 120.0], [-40.0, 120.0], [0.0, 50.0]):
        a1, a2 = c1.step(y, np.array(ref), w), c2.step(y, np.array(ref), w)
        if check_status:
            assert a1.status == a2.status == "ok"
        np.testing.assert_allclose(a1.u, a2.u, rtol=0, atol=1e-6)
        np.testing.assert_allclose(a1.info["x0"], a2.info["x0"], rtol=0, atol=1e-10)


def test_compiled_and_casadi_linearisations_agree(truth_model, codegen_dir):
    _assert_compiled_matches_casadi(truth_model, codegen_dir, horizon=6)


@pytest.mark.parametrize("form", [{"bilinear": True, "bilinear_features": 2},
                                  {"flux_units": 3}])
def test_compiled_expanded_neural_model_agrees_with_casadi(codegen_dir, form):
    # An MX (neural) model: the compiled path expands its Jacobian Function to scalar code
    # (the flux form's SPD solve must both expand and generate C).
    import torch

    from icndm_mpc.nn.icndm import ICNDM

    torch.manual_seed(0)
    norm = {"x_mean": [0.0, 0.0], "x_std": [100.0, 100.0], "u_mean": [0.0, 0.0, 0.0],
            "u_std": [100.0, 100.0, 700.0], "dx_scale": [1e5, 1e5]}
    net = ICNDM(2, 3, norm, hidden=(8,), **form).double().eval()
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.1 * torch.randn_like(p))
    model = to_casadi(net, n_exogenous=1)
    assert model.symbolic == "MX"
    _assert_compiled_matches_casadi(model, codegen_dir, horizon=5, check_status=True)


def test_rti_tracks_without_offset_and_stays_in_the_polygon(nominal_model, codegen_dir):
    ctrl = rti(nominal_model, codegen_dir, horizon=8)
    plant = PMSMPlant(NOMINAL, substeps=1, delay_steps=1, inverter=None)
    y = plant.reset()
    ref = np.array([-50.0, 100.0])
    ys, us = [], []
    for k in range(250):
        r = ref if k < 150 else np.array([0.0, 350.0])  # then an unreachable one
        a = ctrl.step(y, r, np.array([W_NOM]))
        assert a.status == "ok"
        y = plant.step(a.u, W_NOM)
        ys.append(y)
        us.append(a.u)
    ys, norms = np.array(ys), np.linalg.norm(us, axis=1)
    assert np.max(np.abs(ys[100:150] - ref)) < 1e-3
    assert norms.max() <= U_MAX + 1e-9
    h = np.cos(np.pi / ctrl.settings.polygon_sides) * U_MAX
    # saturated on the polygon, to the QP tolerance (scaled by u_max)
    assert np.all(norms[170:] > h - 2 * ctrl.settings.osqp_eps_abs * U_MAX)


def test_nan_measurement_raises(nominal_model, codegen_dir):
    ctrl = rti(nominal_model, codegen_dir, horizon=5)
    with pytest.raises(NonFiniteError):
        ctrl.step(np.array([0.0, np.nan]), np.zeros(2), np.array([10.0]))


def test_injected_failure_fallbacks_then_solver_error(nominal_model, codegen_dir):
    ctrl = rti(nominal_model, codegen_dir, horizon=5, max_failures=3)
    y, ref, w = np.zeros(2), np.array([-20.0, 50.0]), np.array([W_NOM])
    assert ctrl.step(y, ref, w).status == "ok"
    plan = ctrl._plan.copy()
    fail_next_solves(ctrl, 3)
    for k in (1, 2):
        a = ctrl.step(y, ref, w)
        assert a.status == "fallback"
        # the shifted plan, through the controller's guard onto the circle (the QP meets the
        # polygon only to its tolerance)
        want = plan[k] * min(1.0, U_MAX / np.linalg.norm(plan[k]))
        np.testing.assert_allclose(a.u, want, rtol=1e-15, atol=0)
    with pytest.raises(SolverError):
        ctrl.step(y, ref, w)


def test_closed_loop_is_deterministic_per_seed(truth_model, codegen_dir):
    ctrl = rti(truth_model, codegen_dir, horizon=6)
    T = 60
    refs = np.tile([-40.0, 120.0], (T, 1))
    speed = np.full(T, W_NOM)

    def once(seed):
        sim = SimSettings(noise_std=1.0, seed=seed, substeps=2, progress=False)
        return closed_loop(PMSMTruth(), ctrl, refs, speed, sim)

    a, b, c = once(7), once(7), once(8)
    np.testing.assert_array_equal(a.v_cmd, b.v_cmd)
    np.testing.assert_array_equal(a.iterations, b.iterations)
    assert not np.array_equal(a.v_cmd, c.v_cmd)


def test_fewer_linearisation_points(nominal_model, truth_model, codegen_dir):
    """The nominal model is affine in (x, u) at a fixed speed: one point gives the same QP."""
    kw = {"horizon": 8, "osqp_eps_abs": 1e-10, "osqp_eps_rel": 1e-10, "osqp_max_iter": 100000,
          "move_weights": (1e-2, 1e-2)}
    # inside the polygon (as in the convergence test), where the model shapes the plan
    y, ref, w = np.array([-40.0, 150.0]), np.array([-45.0, 160.0]), np.array([400.0])

    def third(model, **extra):
        ctrl = rti(model, codegen_dir, **kw, **extra)
        for _ in range(3):  # the first step linearises at a constant (cold) trajectory
            a = ctrl.step(y, ref, w)
        return a.u

    np.testing.assert_allclose(third(nominal_model, linearization_points=1),
                               third(nominal_model), rtol=0, atol=1e-6)
    # the saturating model is not affine: one point changes the plan, a little
    u_all = third(truth_model)
    diff = np.linalg.norm(third(truth_model, linearization_points=1) - u_all)
    assert 1e-4 < diff < 0.1 * np.linalg.norm(u_all)
    with pytest.raises(ConfigError, match="linearization_points"):
        rti(nominal_model, codegen_dir, horizon=4, linearization_points=5)


def test_one_ocp_description_symbolic_cost_equals_the_quadratic_form():
    """The NMPC's symbolic cost and the RTI's 0.5 z'Pz + q'z are the same function of z."""
    import casadi as ca

    from icndm_mpc.control.ocp import TrackingOCP

    s = RTISettings(horizon=4, terminal_weights=(0.5, 2.0), current_weights=(1.0, 3.0))
    ocp = TrackingOCP.from_settings(s, 2, 2, 1, U_MAX, I_MAX)
    P, q0, Qr, Qu = ocp.quadratic_cost()
    rng = np.random.default_rng(0)
    N = ocp.horizon
    values = []
    for _ in range(3):
        z = rng.normal(size=ocp.n_z)
        ref, up = rng.normal(size=2) * 100, rng.normal(size=2) * 50
        U = ca.DM(z[: ocp.n_u].reshape(N, 2).T)
        X = ca.DM(z[ocp.n_u : ocp.n_u + ocp.n_x].reshape(N, 2).T)
        S = ca.DM(z[ocp.n_u + ocp.n_x :].reshape(1, N))
        sym = float(ocp.cost(U, X, S, ca.DM(ref), ca.DM(up)))
        quad = 0.5 * z @ P @ z + (q0 + Qr @ ref + Qu @ up) @ z
        # equal up to the constant r'Q r + u_prev' R u_prev terms, which z does not change
        const = (np.sum((np.array(s.current_weights) * N + s.terminal_weights) * (ref / I_MAX)
                        ** 2) + np.sum(np.array(s.move_weights) * (up / U_MAX) ** 2))
        values.append((sym, quad + const))
    np.testing.assert_allclose(*np.array(values).T, rtol=1e-12)


def test_osqp_public_api_and_fast_path_agree(truth_model, codegen_dir):
    class PublicOnly(RTIController):
        osqp_fast_path = False

    s = RTISettings(horizon=6, codegen_dir=codegen_dir, sqp_iterations=1)
    fast = RTIController(truth_model, s, U_MAX, I_MAX)
    public = PublicOnly(truth_model, s, U_MAX, I_MAX)
    assert fast._raw is not None and public._raw is None
    y, w = np.array([-10.0, 30.0]), np.array([W_NOM])
    for ref in ([-40.0, 120.0], [-40.0, 120.0], [0.0, 50.0]):
        a1, a2 = fast.step(y, np.array(ref), w), public.step(y, np.array(ref), w)
        np.testing.assert_array_equal(a1.u, a2.u)
        assert a1.iterations == a2.iterations
