"""The RTIs' extra SQP iterations stop where the linearisation holds (``sqp_prediction_tol``):
the same rule in the Python RTI (control/rti.py) and the compiled step (templates/icndm_rti.c),
and what it buys on the limit transients."""

from __future__ import annotations

import dataclasses
import shutil

import numpy as np
import pytest
from conftest import MODELS, calibration_inverter, shared_codegen

from icndm_mpc.campaigns.stress_transients import on_limit_at, transient_case
from icndm_mpc.campaigns.stress_tubes import ONE_QP_TUBE, run_tube
from icndm_mpc.control.compiled import CompiledRTIController
from icndm_mpc.control.rti import RTIController
from icndm_mpc.control.settings import RTISettings
from icndm_mpc.plants.pmsm import PMSMParams, PMSMPlant, PMSMTruth

P = PMSMParams()
W = P.rpm_to_omega_e(2200.0)
TOL = 0.25
# on the current limit: 40 degrees from +q, a 90 degree step, and back
REFS = np.array([on_limit_at(a, P.i_max) for a in (40.0, 130.0, 40.0) for _ in range(60)])

pytestmark = [pytest.mark.skipif(shutil.which("gcc") is None, reason="needs a C compiler"),
              pytest.mark.usefixtures("quiet_runtime")]


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return shared_codegen(tmp_path_factory)


@pytest.fixture(scope="module")
def icndm():
    from icndm_mpc.campaigns.registry import shipped_model

    return shipped_model(MODELS / "pmsm_icndm")


def _loop(ctrl):
    plant = PMSMPlant(PMSMTruth(P), delay_steps=1, seed=0, inverter=calibration_inverter())
    y, acts = plant.reset(), []
    for ref in REFS:
        a = ctrl.step(y, ref, np.array([W]))
        acts.append(a)
        y = plant.step(a.u, W)
    return acts


def _gap(F, a) -> float:
    """The model's next state (``F``: its sample step) under the sample's command against the
    QP's linearised one."""
    f = np.asarray(F(a.info["x0"], np.concatenate([a.u, [W]]))).ravel()
    return float(np.linalg.norm(f + a.info["disturbance"] - a.info["x_pred"][0]))


def test_the_iterations_stop_where_the_prediction_holds_in_python_and_c(icndm, cache):
    # the sparse OSQP form at tight tolerances: the Python and the compiled RTI solve the same
    # QPs to the same iterates, so the rule stops both after the same number of QPs
    s = RTISettings(codegen_dir=cache, qp_solver="osqp", qp_form="sparse",
                    linearization_points=2, current_tightening=True, sqp_iterations=3,
                    sqp_prediction_tol=TOL, osqp_eps_abs=1e-9, osqp_eps_rel=1e-9,
                    osqp_max_iter=20000, plausibility_check=False)
    ref = RTIController(icndm, dataclasses.replace(s, backend="python"), P.u_max, P.i_max)
    py = _loop(ref)
    c = _loop(CompiledRTIController(icndm, s, P.u_max, P.i_max))
    q_py, q_c = ([a.info["qps"] for a in acts] for acts in (py, c))
    assert q_py == q_c
    # the same commands to the QPs' tolerance carried over SQP iterations (measured 4.3e-5 V)
    np.testing.assert_allclose([a.u for a in c], [a.u for a in py], atol=1e-4)
    q = np.array(q_c)
    # the steps iterate; the samples before each step (the plan settled) solve one QP
    assert q[60] > 1 and q[120] > 1
    assert np.all(q[40:60] == 1) and np.all(q[100:120] == 1) and np.all(q[160:] == 1)
    # every sample that stopped early meets the rule, and the others used every iteration
    for a in c:
        if a.info["qps"] < 4:
            assert a.info["converged"] and _gap(ref.F, a) <= TOL + 1e-6
    # with the rule off every sample solves all 4 QPs
    off = CompiledRTIController(icndm, dataclasses.replace(s, sqp_prediction_tol=0.0),
                                P.u_max, P.i_max)
    assert {a.info["qps"] for a in _loop(off)} == {4}


def test_the_shipped_form_stops_only_where_the_prediction_holds(icndm, cache):
    # the shipped compiled RTI (condensed QP, DAQP; rti.toml's rule): its gap is the condensed
    # form's predicted states, checked here against the model's own step
    from icndm_mpc.control.settings import load_settings, sqp_settings

    shipped = load_settings(RTISettings, MODELS.parent / "controllers" / "rti.toml")
    assert (shipped.sqp_prediction_tol, shipped.qp_form, shipped.qp_solver) == \
        (TOL, "condensed", "daqp")
    s = dataclasses.replace(shipped, codegen_dir=cache, current_tightening=True)
    ref = RTIController(icndm, dataclasses.replace(s, backend="python", qp_solver="osqp",
                                                   qp_form="sparse"), P.u_max, P.i_max)
    acts = _loop(CompiledRTIController(icndm, s, P.u_max, P.i_max))
    q = np.array([a.info["qps"] for a in acts])
    assert q.max() > 1 and np.mean(q == 1) > 0.8
    for a in acts:
        if a.info["qps"] < 4:
            assert a.info["converged"] and _gap(ref.F, a) <= TOL + 1e-6
    # an SQP built from these settings keeps its own rule: iterated to sqp_tol, not stopped
    # on the first stage's prediction
    assert sqp_settings(shipped).sqp_prediction_tol == 0.0


@pytest.mark.slow
def test_one_qp_crosses_the_limit_where_the_rule_does_not():
    # the limit-transients case at 2200 rpm, nominal plant, the calibrated tube: the Python
    # RTI with one QP per sample crosses i_max after the steps (the tube covers the model's
    # error, not the linearisation's); as shipped (the rule) it stays below
    case = transient_case(2200.0)
    one = run_tube("icndm-rti-py", "nominal", ONE_QP_TUBE, 0.04, case=case)
    shipped = run_tube("icndm-rti-py", "nominal", "calibrated", 0.04, case=case)
    assert not one["error"] and not shipped["error"]
    assert one["samples_above_i_max"] > 0
    assert shipped["samples_above_i_max"] == 0
