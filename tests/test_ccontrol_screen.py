"""Compiled RTI (icndm_mpc.control.compiled) against the Python RTI: the plausibility screen, the
re-projection when the voltage circle shrank, and the certified current tightening."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from conftest import MODELS, shared_codegen

from icndm_mpc._core.errors import ConfigError, SolverError
from icndm_mpc.control.base import SampleContext
from icndm_mpc.control.compiled import CompiledRTIController
from icndm_mpc.control.rti import RTIController
from icndm_mpc.control.settings import RTISettings
from icndm_mpc.plants.pmsm import PMSMNominal, PMSMPlant, PMSMTruth

NOMINAL = PMSMNominal()
U_MAX, I_MAX = NOMINAL.u_max, NOMINAL.i_max
W_1500 = 1500 / 60 * 2 * np.pi * NOMINAL.motor_params.p  # electrical rad/s
#: Tight QP tolerances: the sparse compiled QP then has the Python RTI's iterates.
TIGHT = {"osqp_eps_abs": 1e-7, "osqp_eps_rel": 1e-7, "osqp_max_iter": 4000}

pytestmark = [pytest.mark.skipif(shutil.which("gcc") is None, reason="needs a C compiler"),
              pytest.mark.usefixtures("quiet_runtime")]


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return shared_codegen(tmp_path_factory)


@pytest.fixture(scope="module")
def icndm():
    """The shipped ICNDM with its card (certificate, model-error bound), as the registry."""
    from icndm_mpc.campaigns.registry import shipped_model

    return shipped_model(MODELS / "pmsm_icndm")


class Sensor:
    """The plant with ``spike(k)`` added to the measurement of sample ``k``."""

    def __init__(self, plant, spike=None):
        self.plant, self.spike, self.k = plant, spike, 0

    def reset(self):
        self.k = 0
        return self.plant.reset()

    def step(self, u, w):
        y = self.plant.step(u, w)
        self.k += 1
        return y if self.spike is None else y + self.spike(self.k)


def _ideal():
    """The truth plant behind an ideal inverter: the two implementations are compared at the
    same states (the dead time's sign switching would magnify their rounding)."""
    return PMSMPlant(PMSMTruth(), delay_steps=1, inverter=None)


def spikes(period=50, amp=1500.0):
    """+d, +q, -d, -q single-sample spikes every ``period`` samples, and two in a row."""
    dirs = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])

    def spike(k):
        if k % period == 0 or (k > 1 and k % (7 * period) == 1):
            return amp * dirs[(k // period - 1) % 4]
        return np.zeros(2)

    return spike


def run(ctrl, plant, refs, w, context=None):
    """Closed loop by hand; ``context(plant, k)`` gives each sample's SampleContext."""
    y = plant.reset()
    ctrl.reset()
    acts, true = [], []
    inner = getattr(plant, "plant", plant)
    for k, ref in enumerate(refs):
        a = ctrl.step(y, ref, np.array([w]), None if context is None else context(inner, k))
        y = plant.step(a.u, w)
        acts.append(a)
        true.append(inner.i_true)
    return acts, np.array(true)


def on_the_limit(steps, deg=60.0):
    """A reference on the current limit |i| = i_max, from zero current."""
    ang = np.deg2rad(deg)
    return np.tile([-I_MAX * np.sin(ang), I_MAX * np.cos(ang)], (steps, 1))


def pair(model, s, **kw):
    """(Python RTI, compiled sparse RTI) of the same settings."""
    return (RTIController(model, s, U_MAX, I_MAX, **kw),
            CompiledRTIController(model, s, U_MAX, I_MAX, form="sparse", **kw))


def test_screen_closed_loop_equals_the_python_rti(nominal_model, cache):
    # nominal model on the saturating truth, 1500 A spikes (single and two in a row), noise
    s = RTISettings(codegen_dir=cache, **TIGHT)
    refs = np.repeat([[-50.0, 100.0], [-100.0, 200.0], [0.0, -150.0], [-150.0, 100.0],
                      [-30.0, 50.0]], 200, axis=0)
    out = {}
    for name, ctrl in zip(("py", "c"), pair(nominal_model, s), strict=True):
        plant = Sensor(PMSMPlant(PMSMTruth(), delay_steps=1, noise_std=0.5, seed=3), spikes())
        out[name] = run(ctrl, plant, refs, W_1500)
    (a_py, i_py), (a_c, i_c) = out["py"], out["c"]
    assert np.abs(i_c - i_py).max() < 1e-6
    flags_py = [a.info["implausible"] for a in a_py]
    flags_c = [a.info["implausible"] for a in a_c]
    assert flags_c == flags_py
    assert all(type(f) is bool for f in flags_c)
    n = sum(flags_c)
    assert n == (len(refs) - 1) // 50 + 2  # every spike flagged (two pairs), nothing else
    assert a_c[-1].info["implausible_total"] == a_py[-1].info["implausible_total"] == n
    assert all(a.status == "ok" for a in a_c)
    # the screen is what keeps the compiled loop on track: without it the spikes throw it off
    off = CompiledRTIController(nominal_model, RTISettings(codegen_dir=cache,
                                                           plausibility_check=False, **TIGHT),
                                U_MAX, I_MAX, form="sparse")
    plant = Sensor(PMSMPlant(PMSMTruth(), delay_steps=1, noise_std=0.5, seed=3), spikes())
    a_off, i_off = run(off, plant, refs, W_1500)
    assert not any(a.info["implausible"] for a in a_off)
    assert np.abs(i_off - i_c).max() > 20.0


def test_max_implausible_in_a_row_raises_in_both(nominal_model, cache):
    s = RTISettings(codegen_dir=cache, horizon=5, max_implausible=3, sensor_range=1.5)
    py, c = pair(nominal_model, s)
    refs = np.tile([-40.0, 150.0], (40, 1))
    for ctrl in (py, c):
        plant = Sensor(_ideal(),
                       lambda k: np.array([0.0, 2000.0]) if k >= 20 else np.zeros(2))
        with pytest.raises(SolverError, match="implausible measurements in a row, got 3") as e:
            run(ctrl, plant, refs, W_1500)
        assert "predicted [" in str(e.value)
    # reset clears the counts; the sensor range flags the first sample (no prediction: zeros)
    for ctrl in (py, c):
        ctrl.reset()
    y, w = np.array([0.0, 1.6 * I_MAX]), np.array([W_1500])
    a_py, a_c = py.step(y, refs[0], w), c.step(y, refs[0], w)
    assert a_c.info["implausible"] and a_py.info["implausible"]
    assert a_c.info["implausible_total"] == a_py.info["implausible_total"] == 1
    np.testing.assert_allclose(a_c.info["x0"], a_py.info["x0"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(a_c.u, a_py.u, rtol=0, atol=1e-6)
    for ctrl in (py, c):
        ctrl.step(y, refs[0], w)
        with pytest.raises(SolverError, match="got 3 .*no prediction|got 3 .*predicted"):
            ctrl.step(y, refs[0], w)


def test_tightening_on_the_shipped_icndm_equals_the_python_rti(icndm, cache):
    # the step to a reference on the limit and 300 samples held there (the tightened rows
    # active): the same loop to 1e-7 A (measured 1.1e-7 A). Reversals along the limit make
    # QPs of 10^4 ADMM iterations, where the two differ by the tolerance, with or without
    # the tube (2.9e-3 A untightened at eps 1e-7).
    # The shipped card's calibrated tube is the same array in both; the loop is compared
    # with the test split's max as the bound (the tube before #24, c_2 = 15.6 A): with the
    # calibrated 2.3 A the two loops differ by 5.9e-6 A on one sample of the step (measured,
    # at OSQP 1e-7 and 1e-9 alike), the tube's rows becoming active on the transient.
    model = icndm
    s = RTISettings(codegen_dir=cache, current_tightening=True, **TIGHT)
    py, c = pair(model, s)
    assert c.tube is not None and c.tube.calibrated.all()
    np.testing.assert_array_equal(c.tube.limits, py.tube.limits)
    old = json.loads((MODELS / "pmsm_icndm" / "card.json").read_text())
    card = {**icndm.card, "model_error_bound": old["model_error_bound_test_max"]}
    py, c = pair(model, s, card=card)
    np.testing.assert_array_equal(c.tube.limits, py.tube.limits)
    refs = on_the_limit(300)
    ctx = lambda p, k: SampleContext(p.u_max, p.last_applied_voltage)  # noqa: E731
    (a_py, i_py), (a_c, i_c) = (run(ctrl, _ideal(), refs, W_1500,
                                    ctx) for ctrl in (py, c))
    assert np.abs(i_c - i_py).max() < 1e-6
    assert all(a.status == "ok" for a in a_c)
    # the tube moved the loop (the test can fail): the untightened compiled one differs
    off = CompiledRTIController(model, RTISettings(codegen_dir=cache, **TIGHT), U_MAX, I_MAX,
                                form="sparse")
    assert off.tube is None
    _, i_off = run(off, _ideal(), refs, W_1500, ctx)
    assert np.abs(i_off - i_c).max() > 1.0
    assert np.linalg.norm(i_c, axis=1).max() < I_MAX - 10.0 < np.linalg.norm(i_off, axis=1).max()


def test_tightening_in_the_condensed_form_and_without_a_certificate(nominal_model, icndm, cache):
    # the ICNDM's card on the nominal model (the tube depends on the card alone), bound to it
    # here on purpose (tests/test_card_binding.py refuses an unbound one)
    from icndm_mpc.export import to_casadi

    bound = to_casadi(PMSMNominal())
    bound.update_card(weights_sha256=icndm.card["weights_sha256"])
    s = RTISettings(codegen_dir=cache, horizon=6, current_tightening=True,
                    osqp_eps_abs=1e-9, osqp_eps_rel=1e-9, osqp_max_iter=20000)
    # the test split's max as the bound (the tube before #24: c_2 = 15.6 A): the nominal
    # model's error on the saturating truth is far above the calibrated ICNDM's 2.3 A
    old = json.loads((MODELS / "pmsm_icndm" / "card.json").read_text())
    card = {**icndm.card, "model_error_bound": old["model_error_bound_test_max"]}
    py = RTIController(bound, s, U_MAX, I_MAX, card=card)
    c = CompiledRTIController(bound, s, U_MAX, I_MAX, form="condensed", card=card)
    refs = on_the_limit(200)
    (_, i_py), (_, i_c) = (run(ctrl, _ideal(), refs, W_1500)
                           for ctrl in (py, c))
    assert np.abs(i_c - i_py).max() < 1e-3
    assert np.linalg.norm(i_c, axis=1).max() < I_MAX - 10.0  # the tube acted
    with pytest.raises(ConfigError, match="current_tightening.*certificate"):  # physics card
        CompiledRTIController(nominal_model, s, U_MAX, I_MAX)
    node = {**icndm.card, "certificate": {**icndm.card["certificate"], "passed": False}}
    with pytest.raises(ConfigError, match="certificate passes") as e_c:
        CompiledRTIController(nominal_model, s, U_MAX, I_MAX, card=node)
    with pytest.raises(ConfigError) as e_py:
        RTIController(nominal_model, s, U_MAX, I_MAX, card=node)
    assert str(e_c.value) == str(e_py.value)


def test_shrinking_voltage_limit_equals_the_python_rti(nominal_model, cache):
    # a sagging DC link: the circle shrinks sample by sample (the last command is re-projected
    # for the delay prediction), then recovers; the nominal limit up to rounding is nominal.
    # Saturated QPs: at eps 1e-7 the two loops differ by ~1e-4 A with or without a context
    # (ADMM stops on a tolerance); at 1e-10 by 2.6e-6 A (measured). Without the re-projection
    # in C they differ by far more.
    s = RTISettings(codegen_dir=cache, horizon=5, osqp_eps_abs=1e-10, osqp_eps_rel=1e-10,
                    osqp_max_iter=40000)
    py, c = pair(nominal_model, s)
    T = 300
    refs = np.tile([-100.0, 250.0], (T, 1))
    sag = np.concatenate([np.full(50, 1.0), np.linspace(1.0, 0.6, 100), np.full(50, 0.6),
                          np.linspace(0.6, 1.0, 100)])
    um = U_MAX * sag
    um[:50] = U_MAX * (1 + 9e-13)
    ctx = lambda p, k: SampleContext(u_max=float(um[k]))  # noqa: E731
    (a_py, i_py), (a_c, i_c) = (run(ctrl, _ideal(), refs, 2 * W_1500,
                                    ctx) for ctrl in (py, c))
    assert np.abs(i_c - i_py).max() < 2e-5
    u_c = np.array([a.u for a in a_c])
    # saturated while the circle shrank: the issued command lies outside the next circle
    assert (np.hypot(*u_c[50:149].T) > um[51:150] * (1 + 1e-9)).sum() > 25
    # the nominal limit up to rounding is the nominal one: saturated commands on the nominal
    # circle, not on the reported one (9e-13 relative, 1.5e-10 V, larger)
    r = np.hypot(*u_c[:50].T)
    assert r.max() <= U_MAX * (1 + 1e-13) and np.abs(r - U_MAX).min() < 1e-12 * U_MAX
    np.testing.assert_allclose(u_c, [a.u for a in a_py], rtol=0, atol=1e-4)
