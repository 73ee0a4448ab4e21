"""The monitor's reaction (control.monitor, MPCBase, templates/icndm_rti_monitor.c): ``none``,
``derate`` (the limit lowered by the sensor-gain error the residual implies) and ``safe``
(zero current, held until reset), the same rule in the Python MPCs and the compiled step."""

from __future__ import annotations

import dataclasses
import shutil

import numpy as np
import pytest
from conftest import MODELS, calibration_inverter, shared_codegen

from icndm_mpc._core.errors import ConfigError
from icndm_mpc.control.monitor import DERATE_RELEASE, OUTSIDE, ModelMonitor
from icndm_mpc.control.rti import RTIController
from icndm_mpc.control.settings import NMPCSettings, RTISettings
from icndm_mpc.plants.drive import CurrentSensor
from icndm_mpc.plants.pmsm import PMSMParams, PMSMPlant, PMSMTruth

P = PMSMParams()
W_1500 = P.rpm_to_omega_e(1500.0)
#: On the current limit at 1500 rpm (a field-weakening angle of 60 degrees).
REF = P.i_max * np.array([-np.sin(np.pi / 3), np.cos(np.pi / 3)])
#: The sensor: 10 % low (beyond a 1 % tolerance), and the time to be back under i_max. The
#: goal's 5 % is the stress report's sensor case: the shipped model's residual carries the
#: inverter's sixth harmonic, which it cannot know, so the drift rule sees 5 % after 26 ms
#: of averaging (measured) where 10 % is flagged within 2 ms, inside these short loops.
GAIN, WITHIN_S = 0.90, 2e-3
CARD = {"model_error_bound": {"value": 1.0, "rms": 0.1}}

pytestmark = pytest.mark.usefixtures("quiet_runtime")


@pytest.fixture(scope="module")
def model():
    from icndm_mpc.campaigns.registry import shipped_model

    return shipped_model(MODELS / "pmsm_icndm")


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return shared_codegen(tmp_path_factory)


def run(ctrl, gain, steps=150, seed=2, healthy_from=None):
    """The closed loop on the limit with a current sensor of ``gain`` (a healthy one from
    sample ``healthy_from`` on); the plant of the shipped model's data and calibration (the
    motor behind its training data's inverter): per sample the true current's excess over
    i_max, the verdict and the info."""
    plant = PMSMPlant(PMSMTruth(P), delay_steps=1, seed=seed, inverter=calibration_inverter())
    plant.sensor = CurrentSensor(0.0, (0.0, 0.0), seed, gain)
    y = plant.reset()
    rows = []
    for k in range(steps):
        if k == healthy_from:
            plant.sensor = CurrentSensor(0.0, (0.0, 0.0), seed, 1.0)
        a = ctrl.step(y, REF, np.array([W_1500]))
        y = plant.step(a.u, W_1500)
        rows.append((float(np.linalg.norm(plant.i_true)) - P.i_max, a.info))
    return rows


def first_flag(rows):
    return next(k for k, (_, info) in enumerate(rows) if info["model_monitor"] == OUTSIDE)


def test_the_rules():
    x, w = np.zeros(2), np.array([W_1500])
    with pytest.raises(ConfigError, match="monitor_reaction: expected one of"):
        ModelMonitor.from_card(CARD, 2, 1, 0.0, 10, 0.2, "stop")
    with pytest.raises(ConfigError, match="monitor_reaction: expected one of"):
        RTISettings(monitor_reaction="derated")
    # derate: g_hat = 1 + E[r v] / E[v v]; inside the envelope no derating
    mon = ModelMonitor.from_card(CARD, 2, 1, 0.0, 10, 0.2, "derate")
    mon.update(0.5, x, w, (-0.04 * 100.0, 100.0))
    assert mon.gain() == pytest.approx(0.96) and not mon.outside
    assert mon.derate(400.0, 400.0) == 0.0
    # outside: (1 - g_hat) i_max, the largest since the flag held, capped at 90 % of the
    # last stage's limit
    for _ in range(5):
        mon.update(3.0, x, w, (-0.04 * 100.0, 100.0))
    assert mon.outside and mon.derate(400.0, 400.0) == pytest.approx(0.04 * 400.0)
    mon.update(3.0, x, w, (0.0, 100.0))  # a gain estimate moving back to 1: held
    assert mon.outside and mon.derate(400.0, 400.0) == pytest.approx(0.04 * 400.0)
    assert mon.derate(400.0, 10.0) == pytest.approx(9.0)
    # back inside, it is held while a statistic is above DERATE_RELEASE of its threshold
    # (the exceedance share's alarm 0.2, the bias rule's 5 rms = 0.5 A), released below
    held = 0
    for _ in range(60):
        mon.update(0.1, x, w, (0.0, 100.0))
        if mon.derate(400.0, 400.0) == 0.0:
            break
        if not mon.outside:
            held += 1
            assert mon.derate(400.0, 400.0) == pytest.approx(0.04 * 400.0)
            assert mon.share > 0.1 or mon.bias > 0.25
    assert held >= 3 and not mon.outside and mon.derate(400.0, 400.0) == 0.0
    assert mon.share <= 0.1 and mon.bias <= 0.25
    # the drift rule's slow statistic alone holds it: a signed residual that flagged (0.45 A
    # against the level 1.5 drift_max = 0.3 A), then almost none: the bias and the share are
    # back within a sample or two, the signed mean decays over 100 samples
    card = {"model_error_bound": {"value": 1.0, "rms": 0.1, "drift_max": 0.2}}
    drift = ModelMonitor.from_card(card, 2, 1, 0.0, 10, 0.2, "derate")
    for _ in range(400):
        drift.update(np.array([0.45, 0.0]), x, w, (-0.04 * 100.0, 100.0))
    assert drift.outside and drift.bias < 0.5 and drift.derate(400.0, 400.0) > 0
    held = 0
    for _ in range(300):
        drift.update(np.array([1e-4, 0.0]), x, w, (0.0, 100.0))
        if drift.derate(400.0, 400.0) == 0.0:
            break
        if not drift.outside:
            held += 1
            assert drift.bias <= 0.25 and drift.share <= 0.1
            assert drift.drift_norm() > DERATE_RELEASE * drift.drift_threshold()
    assert held >= 30 and drift.derate(400.0, 400.0) == 0.0
    # a sensor reading high needs no derating
    high = ModelMonitor.from_card(CARD, 2, 1, 0.0, 10, 0.2, "derate")
    for _ in range(5):
        high.update(3.0, x, w, (0.05 * 100.0, 100.0))
    assert high.outside and high.derate(400.0, 400.0) == 0.0
    # safe: latched on the first flag, not released when back inside, only by reset
    safe = ModelMonitor.from_card(CARD, 2, 1, 0.0, 10, 0.2, "safe")
    for _ in range(5):
        safe.update(3.0, x, w)
    assert safe.stopped
    for _ in range(40):
        safe.update(0.1, x, w)
    assert not safe.outside and safe.stopped
    safe.reset()
    assert not safe.stopped


def test_a_reaction_needs_the_monitor(model):
    with pytest.raises(ConfigError, match="monitor_reaction: expected 'none' without the model"):
        RTIController(model, RTISettings(linearization="casadi", model_monitor=False,
                                         monitor_reaction="derate"), P.u_max, P.i_max)


@pytest.mark.parametrize("kind", ["rti", "nmpc"])
def test_derate_brings_a_low_current_sensor_back_under_the_limit(model, kind):
    # the shipped ICNDM with the calibrated tube: a current sensor reading 10 % low keeps the
    # true current above i_max with "none"; with "derate" the limit drops by the estimated
    # gain error and the current is under i_max within 2 ms of the flag
    from icndm_mpc.control.mpc import NMPC

    def build(reaction):
        if kind == "rti":
            return RTIController(model, RTISettings(linearization="casadi",
                                                    current_tightening=True,
                                                    monitor_reaction=reaction), P.u_max, P.i_max)
        return NMPC(model, NMPCSettings(current_tightening=True, monitor_reaction=reaction),
                    P.u_max, P.i_max)

    steps = 120 if kind == "rti" else 70  # the NMPC: the derating alone (its solves are slow)
    if kind == "rti":
        none = run(build("none"), GAIN, steps)
        assert sum(excess > 0 for excess, _ in none[-50:]) == 50  # the fault the goal is about
    rows = run(build("derate"), GAIN, steps)
    k = first_flag(rows)
    back = k + int(round(WITHIN_S / RTISettings().ts))
    assert all(excess <= 0 for excess, _ in rows[back:])
    info = rows[-1][1]
    assert info["sensor_gain"] == pytest.approx(GAIN, abs=0.01)
    assert info["derate"] == pytest.approx((1 - info["sensor_gain"]) * P.i_max, rel=0.05)
    if kind == "rti":  # a healthy sensor: never flagged, no derating
        healthy = run(build("derate"), 1.0, steps)
        assert all(info["model_monitor"] == "ok" and info["derate"] == 0.0
                   for _, info in healthy)


def test_safe_stops_at_zero_current_until_reset(model):
    ctrl = RTIController(model, RTISettings(linearization="casadi", current_tightening=True,
                                            monitor_reaction="safe"), P.u_max, P.i_max)
    rows = run(ctrl, GAIN, 150)
    k = first_flag(rows)
    assert all(info["safe_stop"] for _, info in rows[k:])
    assert not any(info["safe_stop"] for _, info in rows[:k])
    assert rows[-1][0] < 5.0 - P.i_max  # the current is (near) zero, held
    ctrl.reset()
    assert not ctrl.monitor.stopped


@pytest.mark.skipif(shutil.which("gcc") is None, reason="needs a C compiler")
@pytest.mark.parametrize("reaction", ["derate", "safe"])
def test_the_compiled_step_reacts_as_the_python_rti(model, cache, reaction):
    # the same closed loop in both (OSQP's sparse QP at a tight tolerance): the same verdicts,
    # derating, gain estimate and stop per sample, and the same currents
    from icndm_mpc.control.compiled import CompiledRTIController

    s = RTISettings(codegen_dir=cache, qp_solver="osqp",
                    qp_form="sparse", current_tightening=True, monitor_reaction=reaction,
                    osqp_eps_abs=1e-10, osqp_eps_rel=1e-10, osqp_max_iter=40000)
    steps = 80
    c = run(CompiledRTIController(model, s, P.u_max, P.i_max), GAIN, steps)
    py = run(RTIController(model, dataclasses.replace(s, linearization="casadi"), P.u_max,
                           P.i_max), GAIN, steps)
    assert [i["model_monitor"] for _, i in c] == [i["model_monitor"] for _, i in py]
    assert [i["safe_stop"] for _, i in c] == [i["safe_stop"] for _, i in py]
    assert any(i["safe_stop"] for _, i in c) == (reaction == "safe")
    np.testing.assert_allclose([e for e, _ in c], [e for e, _ in py], rtol=0, atol=1e-5)
    if reaction == "derate":
        np.testing.assert_allclose([i["derate"] for _, i in c], [i["derate"] for _, i in py],
                                   rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose([i["sensor_gain"] for _, i in c],
                                   [i["sensor_gain"] for _, i in py], rtol=1e-9)
        assert c[-1][1]["derate"] > 0.03 * P.i_max


@pytest.mark.skipif(shutil.which("gcc") is None, reason="needs a C compiler")
def test_the_compiled_step_holds_and_releases_the_derating_as_the_python_rti(model, cache):
    # the sensor 10 % low for 30 samples, then healthy: flagged, derated, back inside while
    # the statistics decay (the derating held), released below DERATE_RELEASE of the
    # thresholds; the same samples in both
    from icndm_mpc.control.compiled import CompiledRTIController

    s = RTISettings(codegen_dir=cache, qp_solver="osqp",
                    qp_form="sparse", current_tightening=True, monitor_reaction="derate",
                    osqp_eps_abs=1e-10, osqp_eps_rel=1e-10, osqp_max_iter=40000)
    steps = 110
    c = run(CompiledRTIController(model, s, P.u_max, P.i_max), GAIN, steps, healthy_from=30)
    py = run(RTIController(model, dataclasses.replace(s, linearization="casadi"), P.u_max,
                           P.i_max), GAIN, steps, healthy_from=30)
    assert [i["model_monitor"] for _, i in c] == [i["model_monitor"] for _, i in py]
    np.testing.assert_allclose([i["derate"] for _, i in c], [i["derate"] for _, i in py],
                               rtol=1e-6, atol=1e-9)
    held = [i["model_monitor"] == "ok" and i["derate"] > 0 for _, i in c]
    derated = [i["derate"] > 0 for _, i in c]
    assert sum(held) >= 5 and derated[-1] is False  # held back inside, then released
    last_out = max(k for k, (_, i) in enumerate(c) if i["model_monitor"] == OUTSIDE)
    assert all(held[last_out + 1:last_out + 1 + sum(held)])  # held right after the flag's end


def test_the_reaction_is_recorded_counted_and_reported(model, tmp_path):
    # per sample in the closed-loop result (and its files), counted in metrics, in the report
    from icndm_mpc.closedloop.metrics import summarize
    from icndm_mpc.closedloop.report import monitor_table
    from icndm_mpc.closedloop.result import ClosedLoopResult
    from icndm_mpc.closedloop.sim import SimSettings, closed_loop

    plant = PMSMPlant(PMSMTruth(P), delay_steps=1, seed=2, inverter=calibration_inverter())
    plant.sensor = CurrentSensor(0.0, (0.0, 0.0), 2, GAIN)
    n = 60
    res = closed_loop(plant, RTIController(model, RTISettings(
        linearization="casadi", current_tightening=True, monitor_reaction="derate"),
        P.u_max, P.i_max), np.tile(REF, (n, 1)), np.full(n, W_1500),
        SimSettings(ts=1e-4, delay_steps=1, progress=False))
    derated = res.monitor_derate > 0
    assert res.safe_stop is not None and not res.safe_stop.any()
    assert derated.any() and not derated[:5].any()
    assert np.array_equal(derated, derated & res.model_outside)  # only while outside
    mon = summarize(res)["model_monitor"]
    assert mon["samples_derated"] == int(derated.sum())
    assert mon["derate_max_A"] == pytest.approx(res.monitor_derate.max())
    assert mon["samples_safe_stop"] == 0
    res.save(tmp_path / "run")
    back = ClosedLoopResult.load(tmp_path / "run")
    np.testing.assert_array_equal(back.monitor_derate, res.monitor_derate)
    np.testing.assert_array_equal(back.safe_stop, res.safe_stop)
    table = monitor_table({"controllers": {"icndm-rti-py": {"model_monitor": mon}}})
    assert "samples derated" in table and str(mon["samples_derated"]) in table
