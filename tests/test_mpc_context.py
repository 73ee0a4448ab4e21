"""MPC per-sample context: the measured voltage circle, the applied voltage, implausible
measurements (sensor spikes) and the certified current tube."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import MODELS

from icndm_mpc._core.errors import ConfigError, NonFiniteError, ShapeError, SolverError
from icndm_mpc.control.base import SampleContext
from icndm_mpc.control.mpc import NMPC
from icndm_mpc.control.rti import RTIController
from icndm_mpc.control.settings import NMPCSettings, RTISettings
from icndm_mpc.control.tube import CARD_KEY, current_tube, write_model_error_bound
from icndm_mpc.plants.pmsm import PMSMNominal, PMSMPlant, PMSMTruth

NOMINAL = PMSMNominal()


def _ideal() -> PMSMPlant:
    """The nominal motor behind an ideal inverter: these checks are of the MPC's context
    logic, against inverters the tests write themselves (no dead time)."""
    return PMSMPlant(NOMINAL, substeps=1, delay_steps=1, inverter=None)
U_MAX, I_MAX = NOMINAL.u_max, NOMINAL.i_max
W_1500 = 1500 / 60 * 2 * np.pi * NOMINAL.motor_params.p  # electrical rad/s


pytestmark = pytest.mark.usefixtures("quiet_runtime")


def card(name):
    return json.loads((MODELS / name / "card.json").read_text())


def nmpc(model, **kw):
    return NMPC(model, NMPCSettings(horizon=6, **kw), U_MAX, I_MAX)


def rti(model, **kw):
    return RTIController(model, RTISettings(linearization="casadi", **kw), U_MAX, I_MAX)


class Inverter:
    """A plant whose inverter multiplies every command by ``gain`` (2x2) before it acts and
    whose sensor adds ``spike(k)`` to the measurement of sample ``k``."""

    def __init__(self, plant, gain=None, spike=None):
        self.plant, self.gain, self.spike, self.k = plant, gain, spike, 0

    def reset(self):
        self.k = 0
        return self.plant.reset()

    def step(self, u, w):
        y = self.plant.step(u if self.gain is None else self.gain @ u, w)
        self.k += 1
        return y if self.spike is None else y + self.spike(self.k)


def run(ctrl, plant, refs, w, context=None):
    """Closed loop by hand; ``context(plant, k)`` gives each sample's SampleContext."""
    y = plant.reset()
    ctrl.reset()
    us, acts, true = [], [], []
    inner = getattr(plant, "plant", plant)
    for k, ref in enumerate(refs):
        a = ctrl.step(y, ref, np.array([w]), None if context is None else context(inner, k))
        y = plant.step(a.u, w)
        us.append(a.u)
        acts.append(a)
        true.append(inner.i_true)
    return np.array(us), acts, np.array(true)


# --------------------------------------------------------------------------- context
def test_controllers_state_their_sample_time_and_delay(nominal_model):
    assert (nmpc(nominal_model).ts, nmpc(nominal_model).delay_steps) == (1e-4, 1)
    c = nmpc(nominal_model, ts=2e-4, delay_compensation=False)
    assert (c.ts, c.delay_steps) == (2e-4, 0)
    assert rti(nominal_model).delay_steps == 1


@pytest.mark.parametrize("build", [nmpc, rti])
def test_a_context_that_says_what_was_assumed_changes_nothing(nominal_model, build):
    """Nominal limit and the applied voltage equal to the commands: the steps of context=None."""
    refs = np.tile([-50.0, 120.0], (40, 1))
    out = {}
    for name, ctx in (("none", None),
                      ("same", lambda p, k: SampleContext(U_MAX, p.last_applied_voltage))):
        ctrl = build(nominal_model, estimator_voltage="applied")
        out[name], _, _ = run(ctrl, _ideal(), refs, W_1500,
                              ctx)
    np.testing.assert_allclose(out["same"], out["none"], rtol=0, atol=1e-9)
    assert np.abs(out["none"]).max() > 10.0  # the commands did something


@pytest.mark.parametrize("build", [nmpc, rti])
@pytest.mark.parametrize("ratio", [0.8, 1.1])
def test_the_measured_circle_bounds_the_commands(nominal_model, build, ratio):
    """Unreachable reference: commands saturate on the measured circle when it is smaller, on
    the controller's own (nominal) circle when it is larger: a reported limit above u_max
    never widens the commands."""
    refs = np.tile([0.0, 350.0], (40, 1))
    um = ratio * U_MAX
    us, acts, _ = run(build(nominal_model), _ideal(), refs,
                      2 * W_1500, lambda p, k: SampleContext(u_max=um))
    norms = np.linalg.norm(us, axis=1)
    bound = min(um, U_MAX)
    assert norms.max() <= bound + 1e-9
    floor = bound * (np.cos(np.pi / 16) if build is rti else 1.0) * (1 - 1e-3)
    assert np.all(norms[10:] > floor)  # saturated on that circle
    assert all(a.status == "ok" for a in acts)


def test_bad_contexts_are_refused(nominal_model):
    ctrl = nmpc(nominal_model)
    y, ref, w = np.zeros(2), np.zeros(2), np.array([100.0])
    with pytest.raises(ConfigError, match="context"):
        ctrl.step(y, ref, w, {"u_max": 100.0})
    with pytest.raises(ConfigError, match="context.u_max"):
        ctrl.step(y, ref, w, SampleContext(u_max=0.0))
    with pytest.raises(ShapeError, match="context.applied"):
        ctrl.step(y, ref, w, SampleContext(applied=np.zeros(3)))
    with pytest.raises(NonFiniteError, match="context.applied"):
        ctrl.step(y, ref, w, SampleContext(applied=np.array([np.nan, 0.0])))
    with pytest.raises(ConfigError, match="estimator_voltage"):
        NMPCSettings(estimator_voltage="measured")


@pytest.mark.parametrize("gain", [0.9 * np.eye(2), np.array([[np.cos(0.1), -np.sin(0.1)],
                                                             [np.sin(0.1), np.cos(0.1)]])])
def test_estimator_voltage_with_a_scaling_or_rotating_inverter(nominal_model, gain):
    """The plant's own model, an inverter that scales or rotates every command.

    With the issued commands the estimate absorbs the inverter's error: no offset. With the
    applied voltage the estimate is the model error alone (zero here), so nothing corrects
    the commands: an offset remains. This is why "issued" is the default.
    """
    ref = np.array([-40.0, 150.0])
    refs = np.tile(ref, (250, 1))
    off = {}
    for mode in ("issued", "applied"):
        plant = Inverter(_ideal(), gain=gain)
        _, _, true = run(rti(nominal_model, estimator_voltage=mode), plant, refs, W_1500,
                         lambda p, k: SampleContext(applied=p.last_applied_voltage))
        off[mode] = np.abs(true[-30:] - ref).max()
    assert off["issued"] < 0.05
    assert off["applied"] > 0.5


# --------------------------------------------------------------------------- spikes
def spikes(period=50, amp=1500.0):
    """+d, +q, -d, -q single-sample spikes every ``period`` samples."""
    dirs = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])
    return lambda k: amp * dirs[(k // period - 1) % 4] if k % period == 0 else np.zeros(2)


@pytest.mark.parametrize("build", [nmpc, rti])
def test_single_sample_spikes_are_predicted_through(nominal_model, build):
    """Nominal model on the saturating truth, 1500 A spikes every 5 ms, reference held."""
    ref = np.array([-40.0, 150.0])
    T = 200 if build is nmpc else 300
    refs = np.tile(ref, (T, 1))
    peak, flags, dev = {}, {}, {}
    for check in (False, True):
        plant = Inverter(PMSMPlant(PMSMTruth(), delay_steps=1), spike=spikes())
        _, acts, true = run(build(nominal_model, plausibility_check=check), plant, refs, W_1500)
        peak[check] = np.linalg.norm(true, axis=1).max()
        dev[check] = np.linalg.norm(true[30:] - ref, axis=1).max()  # after the first step
        flags[check] = sum(a.info["implausible"] for a in acts)
        total = acts[-1].info["implausible_total"]
    n_spikes = (T - 1) // 50
    assert flags[False] == 0 and flags[True] == n_spikes == total
    assert peak[True] < 200.0  # the reference is 155 A
    assert peak[False] > 190.0  # the unscreened controller is thrown off (measured 205-2221 A)
    assert dev[True] < 5.0 and dev[False] > 50.0


def test_an_offset_sensor_reanchors_and_one_out_of_range_raises(nominal_model):
    # a 300 A offset from sample 20: out of reach of the prediction twice, accepted on the
    # max_implausible-th (re-anchored, the estimate restarts), plausible afterwards; 700 A
    # (1.75 i_max) is out of the sensor range
    spike = lambda k: np.array([0.0, 300.0]) if k >= 20 else np.zeros(2)  # noqa: E731
    ctrl = rti(nominal_model, max_implausible=3)
    _, acts, _ = run(ctrl, Inverter(PMSMPlant(PMSMTruth(), delay_steps=1), spike=spike),
                     np.tile([-40.0, 150.0], (40, 1)), W_1500)
    assert [k for k, a in enumerate(acts) if a.info["implausible"]] == [20, 21, 22]
    assert [k for k, a in enumerate(acts) if a.info["reanchored"]] == [22]
    assert np.all(acts[22].info["disturbance"] == 0.0) and acts[-1].info["reanchor_total"] == 1
    # out of the sensor range no current could be: never accepted, the 3rd in a row raises
    ctrl = rti(nominal_model, max_implausible=3, sensor_range=1.5)
    spike = lambda k: np.array([0.0, 700.0]) if k >= 20 else np.zeros(2)  # noqa: E731
    with pytest.raises(SolverError, match="implausible measurements in a row, got 3"):
        run(ctrl, Inverter(PMSMPlant(PMSMTruth(), delay_steps=1), spike=spike),
            np.tile([-40.0, 150.0], (40, 1)), W_1500)


def test_sensor_range_flags_the_first_sample(nominal_model):
    ctrl = rti(nominal_model, sensor_range=1.5)
    a = ctrl.step(np.array([0.0, 1.6 * I_MAX]), np.zeros(2), np.array([W_1500]))
    assert a.info["implausible"] and np.allclose(a.info["x0"], ctrl._predict(
        np.zeros(2), np.zeros(2), np.array([W_1500])))


def test_no_false_flags_in_fast_transients_with_noise(nominal_model):
    """Large steps, reversals, 2 A noise, nominal model on the saturating truth: no flag."""
    refs = np.repeat([[-100.0, 300.0], [-50.0, -300.0], [-300.0, 100.0], [0.0, 0.0]], 40, axis=0)
    plant = PMSMPlant(PMSMTruth(), delay_steps=1, noise_std=2.0, seed=3)
    _, acts, _ = run(rti(nominal_model), plant, refs, 2 * W_1500)
    assert sum(a.info["implausible"] for a in acts) == 0


# --------------------------------------------------------------------------- tube
def test_the_tube_follows_the_certificate():
    c = card("pmsm_icndm")
    # the certified propagation alone (a bound without m-step values: the test split's max)
    old = {**c, CARD_KEY: c["model_error_bound_test_max"]}
    tube = current_tube(old, 10, 1e-4, I_MAX, delay_compensation=True)
    w = old[CARD_KEY]["value"]
    kappa = c["certificate"]["iss"]["condition"]
    rho = np.exp(-0.5 * c["certificate"]["pair_test"]["rate_checked"] * 1e-4)
    assert tube.w == w and tube.condition == kappa and not tube.calibrated.any()
    np.testing.assert_allclose(tube.margins[0], kappa * w * (1 + rho), rtol=1e-12)
    assert np.all(np.diff(tube.margins) > 0) and tube.margins[-1] < 11 * kappa * w
    no_delay = current_tube(old, 10, 1e-4, I_MAX, delay_compensation=False)
    np.testing.assert_allclose(no_delay.margins[0], kappa * w, rtol=1e-12)
    np.testing.assert_allclose(tube.scaled_sq, ((I_MAX - tube.margins) / I_MAX) ** 2)
    with pytest.raises(ConfigError, match="inside the limit"):
        current_tube(old, 10, 1e-4, 5.0, True)


def test_the_shipped_tube_is_the_calibrated_bound_within_the_propagation():
    c = card("pmsm_icndm")
    b = np.asarray(c[CARD_KEY]["m_step"])
    assert c[CARD_KEY]["statistic"] == "calibrated" and b.size == 11
    tube = current_tube(c, 10, 1e-4, I_MAX, delay_compensation=True)
    w, kappa = c[CARD_KEY]["value"], c["certificate"]["iss"]["condition"]
    rho = np.exp(-0.5 * c["certificate"]["pair_test"]["rate_checked"] * 1e-4)
    m = np.arange(2, 12)
    prop = kappa * w * (1 - rho**m) / (1 - rho)
    np.testing.assert_allclose(tube.propagated, prop, rtol=1e-12)
    np.testing.assert_allclose(tube.margins, np.minimum(prop, b[m - 1]), rtol=1e-12)
    assert tube.calibrated.all() and tube.margins[0] < 8.0  # the done-when's shortfall
    # beyond the calibrated M = 11 steps (N = 20): the certified propagation keeps it finite
    # (at N = 40 it passes i_max: kappa w sum rho^j, w = b_1 of the closed-loop calibration)
    long = current_tube(c, 20, 1e-4, I_MAX, delay_compensation=True)
    np.testing.assert_allclose(long.margins[:10], tube.margins, rtol=1e-12)
    np.testing.assert_allclose(long.margins[10:], long.propagated[10:], rtol=1e-12)
    assert not long.calibrated[10:].any() and np.isfinite(long.margins).all()
    # the adaptive scale multiplies the model-error term
    np.testing.assert_allclose(current_tube(c, 10, 1e-4, I_MAX, True, w_scale=2.0).margins,
                               2 * tube.margins, rtol=1e-12)
    for bad in ([1.0, -1.0], "2.0", [float("nan")]):
        with pytest.raises(ConfigError, match="m_step"):
            current_tube({**c, CARD_KEY: {**c[CARD_KEY], "m_step": bad}}, 10, 1e-4, I_MAX, True)


def test_the_tube_keeps_its_noise_and_model_error_parts():
    # with measurement noise the margins are w_scale times the model-error part plus the
    # noise part, at every scale; the scale cap keeps 10 % of the last stage's noise-only limit
    c = card("pmsm_icndm")
    one = current_tube(c, 10, 1e-4, I_MAX, True, noise=0.7)
    assert np.all(one.noise_margin > 0) and np.all(one.model_margin > 0)
    for scale in (1.0, 1.5, 3.0):
        np.testing.assert_allclose(current_tube(c, 10, 1e-4, I_MAX, True, 0.7, scale).margins,
                                   scale * one.model_margin + one.noise_margin, rtol=1e-12)
    cap = one.scale_cap(I_MAX)
    c_cap = cap * one.model_margin[-1] + one.noise_margin[-1]
    np.testing.assert_allclose(I_MAX - c_cap, 0.1 * (I_MAX - one.noise_margin[-1]), rtol=1e-12)
    np.testing.assert_allclose(current_tube(c, 10, 1e-4, I_MAX, True, 0.7, cap).margins[-1],
                               c_cap, rtol=1e-12)
    assert current_tube(c, 10, 1e-4, I_MAX, True).noise_margin.max() == 0.0


def test_tightening_needs_a_passing_certificate_and_a_bound(nominal_model):
    with pytest.raises(ConfigError, match="certificate passes"):
        NMPC(nominal_model, NMPCSettings(horizon=6, current_tightening=True), U_MAX, I_MAX,
             card=card("pmsm_node"))
    with pytest.raises(ConfigError, match="certificate"):  # a physics model has none
        rti(nominal_model, current_tightening=True)
    no_bound = {k: v for k, v in card("pmsm_icndm").items() if k != CARD_KEY}
    with pytest.raises(ConfigError, match=CARD_KEY):
        RTIController(nominal_model, RTISettings(linearization="casadi", current_tightening=True),
                      U_MAX, I_MAX, card=no_bound)


@pytest.mark.parametrize("build", [NMPC, RTIController])
def test_tightened_bounds_are_the_tube(nominal_model, build):
    """The current rows' bounds: (i_max - c_k)^2 / i_max^2 (NMPC) and that minus 1 on the
    linearised rows (RTI); nothing else moves."""
    from icndm_mpc.export import to_casadi

    c = card("pmsm_icndm")
    S = NMPCSettings if build is NMPC else RTISettings
    extra = {} if build is NMPC else {"linearization": "casadi"}
    # the ICNDM's card on a fast model: bound to it here on purpose (the tube's arithmetic;
    # tests/test_card_binding.py refuses an unbound one)
    bound = to_casadi(PMSMNominal())
    bound.update_card(weights_sha256=c["certificate"]["weights_sha256"])
    on = build(bound, S(horizon=6, current_tightening=True, **extra), U_MAX, I_MAX, card=c)
    off = build(nominal_model, S(horizon=6, **extra), U_MAX, I_MAX)
    tube = current_tube(c, 6, 1e-4, I_MAX, True)
    N, nx = 6, 2
    if build is NMPC:
        np.testing.assert_array_equal(on._ubg[nx * N + N :], tube.scaled_sq)
        np.testing.assert_array_equal(on._ubg[: nx * N + N], off._ubg[: nx * N + N])
        return
    args = (np.array([10.0, 20.0]), None, None, np.array([W_1500]), np.zeros(2),
            np.array([0.0, 100.0]), np.zeros(2), 0)
    lo_on, up_on = on._qp_data(*args)[1:3]
    lo_off, up_off = off._qp_data(*args)[1:3]
    rows = slice(on._row_cur, on._row_cur + N)
    np.testing.assert_array_equal(lo_on, lo_off)
    np.testing.assert_allclose(up_off[rows] - up_on[rows],
                               on._Ec[rows] * (1 - tube.scaled_sq), rtol=1e-12)
    keep = np.ones(up_on.size, bool)
    keep[rows] = False
    np.testing.assert_array_equal(up_on[keep], up_off[keep])


def test_the_bound_is_one_added_key(tmp_path):
    src = (MODELS / "pmsm_icndm" / "card.json").read_text()
    stored = json.loads(src)[CARD_KEY]
    for key in ("value", "statistic", "data", "data_command", "m_step", "sensitivity", "rank",
                "n_samples", "eps", "delta", "command"):
        assert key in stored
    assert stored["statistic"] == "calibrated" and "calibration" in stored["command"]
    old = json.loads(src)["model_error_bound_test_max"]
    assert old["statistic"] == "max" and old["split"] == "test" and "--key" in old["command"]
    before = {k: v for k, v in json.loads(src).items() if k != CARD_KEY}
    (tmp_path / "card.json").write_text(json.dumps(before))
    write_model_error_bound(tmp_path, {"value": 1.0})
    after = json.loads((tmp_path / "card.json").read_text())
    sealed = after[CARD_KEY].pop("record_sha256")  # the record sealed as it is written
    assert after == {**before, CARD_KEY: {"value": 1.0}} and len(sealed) == 64


# --------------------------------------------------------------------------- shipped ICNDM
def limit_profile(seg):
    """References on the current limit: steps and reversals around the circle |i| = i_max."""
    ang = np.deg2rad([90, 30, 150, 0, 180, 60, 120, 90, 10, 170])
    return np.repeat(np.column_stack([-I_MAX * np.sin(ang), I_MAX * np.cos(ang)]), seg, axis=0)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["nmpc", "rti"])
def test_tightening_keeps_the_true_current_inside_the_limit(kind):
    """Shipped ICNDM on the truth plant, steps and reversals along the limit (the RTI 0.05 s,
    the NMPC its first 0.03 s), with the card's calibrated tube: the NMPC never crosses the
    limit. The RTI's QP bounds its linearised prediction, whose error the tube does not
    cover: it crosses by 0.50 A on 1 sample (measured; by 3.6 A on 117 untightened)."""
    from icndm_mpc.campaigns.registry import shipped_model
    from icndm_mpc.control.mpc import NMPC
    from icndm_mpc.control.settings import NMPCSettings
    from icndm_mpc.control.tube import attach_card

    model = attach_card(shipped_model(MODELS / "pmsm_icndm"), MODELS / "pmsm_icndm")
    seg, n_seg = 50, 10 if kind == "rti" else 6  # the NMPC: the first six (its solves are slow)
    refs = limit_profile(seg)[:n_seg * seg]
    last = np.concatenate([np.arange(j * seg + 40, (j + 1) * seg) for j in range(n_seg)])
    out = {}
    for tight in (False, True):
        ctrl = (rti(model, current_tightening=tight) if kind == "rti" else
                NMPC(model, NMPCSettings(current_tightening=tight), U_MAX, I_MAX))
        _, acts, true = run(ctrl, PMSMPlant(PMSMTruth(), delay_steps=1), refs, W_1500,
                            lambda p, k: SampleContext(p.u_max, p.last_applied_voltage))
        over = np.linalg.norm(true, axis=1) - I_MAX
        ss = np.sqrt(np.mean(np.sum((true[last] - refs[last]) ** 2, axis=1)))
        out[tight] = (int((over > 0).sum()), over.max(), ss)
        assert all(a.status == "ok" for a in acts)
    print(f"{kind} untightened: {out[False]}, tightened: {out[True]} (samples over, max over "
          "A, steady RMSE A)")
    assert out[False][0] > 0  # without it the limit is crossed (the test can fail)
    if kind == "nmpc":
        assert out[True][0] == 0  # never above i_max with the tube
    else:
        assert out[True][0] < out[False][0] / 10 and out[True][1] < 1.0


@pytest.mark.slow
def test_the_shipped_node_cannot_tighten():
    from icndm_mpc.campaigns.registry import shipped_model
    from icndm_mpc.control.tube import attach_card

    model = attach_card(shipped_model(MODELS / "pmsm_node"), MODELS / "pmsm_node")
    with pytest.raises(ConfigError, match="pair_test.passed=False"):
        rti(model, current_tightening=True)
