"""The truth plant's inverter (dead time, device drop, PWM rotation) and its compensation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from icndm_mpc._core.errors import ConfigError
from icndm_mpc.control.base import Action, Controller, SampleContext
from icndm_mpc.control.deadtime import DeadTimeCompensated, feed_forward
from icndm_mpc.plants.motor import load_motor
from icndm_mpc.plants.pmsm import PMSMParams, PMSMPlant, PMSMTruth, excite, flux_linkage
from icndm_mpc.plants.pmsm.integration import rk4_flux_dq
from icndm_mpc.plants.pmsm.inverter import (
    Inverter,
    dead_time_error,
    mean_dead_time_error,
    terminal_voltage,
)

P = PMSMParams()
INV = Inverter()
TS = 1e-4


def test_dead_time_error_of_a_hand_derived_case():
    # i = (I, 0) at theta = 0: i_abc = (I, -I/2, -I/2), signs (+, -, -); each phase loses
    # V_e = t_d / ts U_dc + V_dev against its sign; Park of -V_e (1, -1, -1) is (-4/3 V_e, 0)
    v_e = 1.5e-6 / TS * 300.0 + 1.2
    assert INV.phase_voltage(300.0, TS) == pytest.approx(v_e) and v_e == pytest.approx(5.7)
    d, q = dead_time_error(200.0, 0.0, 0.0, 0.0, v_e, 1e-3)
    assert (d, q) == (pytest.approx(-4.0 / 3.0 * v_e), pytest.approx(0.0, abs=1e-12))
    d2, q2 = dead_time_error(-200.0, 0.0, 0.0, 0.0, v_e, 1e-3)
    assert (d2, q2) == (pytest.approx(-d), pytest.approx(0.0, abs=1e-12))  # the sign follows i
    # at zero current the error crosses zero smoothly (tanh), no jump
    assert dead_time_error(0.0, 0.0, 0.3, 0.3, v_e, 5.0) == (pytest.approx(0.0, abs=1e-15),) * 2
    # near zero: i_abc = (0.5, -0.25, -0.25) A over i_zero = 5 A, d = -2/3 V_e (tanh(0.1) +
    # 2 * 1/2 tanh(0.05))
    small = dead_time_error(0.5, 0.0, 0.0, 0.0, v_e, 5.0)[0]
    assert small == pytest.approx(-2.0 / 3.0 * v_e * (math.tanh(0.1) + math.tanh(0.05)),
                                  rel=1e-12)


def test_mean_error_is_4_over_pi_against_the_current_with_a_sixth_harmonic():
    v_e = 5.7
    th = np.linspace(0.0, 2 * np.pi, 36000, endpoint=False)
    i = 150.0 * np.array([math.cos(2.0), math.sin(2.0)])  # a motoring current, both axes
    d, q = dead_time_error(i[0], i[1], th, th, v_e, 1e-3)
    mean = np.array([d.mean(), q.mean()])
    np.testing.assert_allclose(mean, -4.0 / math.pi * v_e * i / np.hypot(*i), rtol=1e-3)
    # with the typical zero crossing the quadrature of the compensation meets a fine grid's
    d5, q5 = dead_time_error(i[0], i[1], th, th, v_e, INV.i_zero)
    np.testing.assert_allclose(mean_dead_time_error(i[0], i[1], v_e, INV.i_zero),
                               [d5.mean(), q5.mean()], rtol=2e-3)
    spectrum = np.abs(np.fft.rfft(d - d.mean()))
    assert int(np.argmax(spectrum)) == 6  # the sixth harmonic of the electrical angle
    others = np.delete(spectrum, np.arange(0, len(spectrum), 6))
    assert others.max() < 1e-9 * spectrum[6]  # only multiples of six


def test_rotation_turns_the_command_by_half_a_sample():
    w = 900.0
    vd, vq = terminal_voltage(10.0, 100.0, 0.0, 0.0, 0.4, w, 300.0, TS, INV)  # i = 0: no error
    h = -0.5 * w * TS
    assert (vd, vq) == (pytest.approx(10 * math.cos(h) - 100 * math.sin(h)),
                        pytest.approx(10 * math.sin(h) + 100 * math.cos(h)))
    off = Inverter(enabled=False)
    assert terminal_voltage(10.0, 100.0, 50.0, 50.0, 0.4, w, 300.0, TS, off) == (10.0, 100.0)


def test_plant_without_inverter_is_the_plant_before_it_bit_for_bit():
    rng = np.random.default_rng(3)
    v = rng.uniform(-60, 60, (200, 2))
    w = np.linspace(0.0, 900.0, 200)
    plants = [PMSMPlant(PMSMTruth(P), delay_steps=1, inverter=None),
              PMSMPlant(PMSMTruth(P), delay_steps=1, inverter=Inverter(enabled=False))]
    for plant in plants:
        plant.reset((10.0, 40.0))
    psi = flux_linkage(10.0, 40.0, P, math)
    state = (*psi, 10.0, 40.0)
    applied = np.zeros(2)  # the delay line's first entry
    for k in range(200):
        ys = [plant.step(v[k], w[k]) for plant in plants]
        state = rk4_flux_dq(*state, float(applied[0]), float(applied[1]), float(w[k]), TS,
                            PMSMTruth(P).default_substeps, P, math)
        applied = v[k]
        for y in ys:
            assert y.tolist() == [state[2], state[3]]  # == on float64
    on = PMSMPlant(PMSMTruth(P), delay_steps=1)
    on.reset((10.0, 40.0))
    for k in range(20):
        on.step(v[k], w[k])
    assert not np.array_equal(on.last_terminal_voltage, on.last_applied_voltage)


def test_compensation_cancels_the_mean_error():
    # the compensated command through the inverter gives, averaged over the angle, the
    # voltage the inner controller asked for
    w, u_dc = 600.0, 300.0
    i = np.array([-80.0, 120.0])
    v_inner = np.array([20.0, 90.0])
    ff = feed_forward(i, INV, u_dc, TS)
    np.testing.assert_allclose(ff, -np.array(mean_dead_time_error(*i, INV.phase_voltage(
        u_dc, TS), INV.i_zero)), rtol=1e-15)
    half = 0.5 * w * TS
    c, s = math.cos(half), math.sin(half)
    # the error is taken at the sample's middle angle, so it turns with the rotation: the
    # feed-forward goes on after the advance, R(h) v + ff
    cmd = np.array([c * v_inner[0] - s * v_inner[1] + ff[0],
                    s * v_inner[0] + c * v_inner[1] + ff[1]])
    th = np.linspace(0.0, 2 * np.pi, 36000, endpoint=False)
    vt = np.stack(terminal_voltage(cmd[0], cmd[1], i[0], i[1], th, w, u_dc, TS, INV), axis=1)
    uncompensated = np.stack(terminal_voltage(*v_inner, *i, th, w, u_dc, TS, INV), axis=1)
    before = np.hypot(*(uncompensated.mean(axis=0) - v_inner))
    assert before > 7.0  # V: the mean error it cancels (dead time, drop and rotation)
    assert np.hypot(*(vt.mean(axis=0) - v_inner)) < 2e-3 * before


class _Fixed(Controller):
    name, ts, delay_steps = "fixed", TS, 1

    def reset(self) -> None:
        self.seen = None

    def step(self, measurement, reference, exogenous, context=None) -> Action:
        self.seen = context
        return Action(np.array([20.0, 90.0]))


def test_wrapper_feeds_forward_and_shortens_the_circle():
    inner = _Fixed()
    inner.reset()
    ctrl = DeadTimeCompensated(inner, INV, 300.0)
    a = ctrl.step(np.array([-80.0, 120.0]), np.zeros(2), np.array([0.0]),
                  SampleContext(u_max=300.0 / math.sqrt(3.0), applied=np.zeros(2)))
    ff = feed_forward(np.array([-80.0, 120.0]), INV, 300.0, TS)
    np.testing.assert_allclose(a.u, [20.0 + ff[0], 90.0 + ff[1]], rtol=1e-14)  # speed 0
    assert inner.seen.u_max == pytest.approx(300.0 / math.sqrt(3.0) - np.hypot(*ff))
    np.testing.assert_allclose(inner.seen.applied, -ff)


def test_the_advance_follows_the_speed_the_screen_accepted():
    # a speed the inner controller flags implausible (a glitch) must not turn the command:
    # the last accepted speed holds
    class _Screened(_Fixed):
        def step(self, measurement, reference, exogenous, context=None) -> Action:
            a = super().step(measurement, reference, exogenous, context)
            return Action(a.u, info={"exogenous_implausible": float(exogenous[0]) > 1e4})

    ctrl = DeadTimeCompensated(_Screened(), INV, 300.0)
    ctrl.reset()
    y, ctx = np.array([-80.0, 120.0]), SampleContext(u_max=300.0 / math.sqrt(3.0))
    good = ctrl.step(y, np.zeros(2), np.array([300.0]), ctx).u
    glitch = ctrl.step(y, np.zeros(2), np.array([1e6]), ctx).u
    np.testing.assert_allclose(glitch, good, rtol=1e-14)  # turned at 300 rad/s, not 1e6
    ctrl.reset()
    first = ctrl.step(y, np.zeros(2), np.array([1e6]), ctx).u  # nothing accepted yet: no turn
    ff = feed_forward(y, INV, 300.0, TS)
    np.testing.assert_allclose(first, [20.0 + ff[0], 90.0 + ff[1]], rtol=1e-14)
    assert not np.allclose(good, first)


def test_motor_file_inverter_table(tmp_path):
    motor = load_motor()
    assert motor.inverter == Inverter() and motor.inverter.enabled
    text = (load_motor.__globals__["DEFAULT_MOTOR"]).read_text()
    f = tmp_path / "m.toml"
    f.write_text(text.replace("enabled = true ", "enabled = false"))
    assert not load_motor(f).inverter.enabled
    f.write_text(text.replace("i_zero = 5.0", "i_zero = 5.0\nt_dead = 1e-6"))
    with pytest.raises(ConfigError, match="unknown keys \\['t_dead'\\]"):
        load_motor(f)
    f.write_text(text.replace("i_zero = 5.0", "i_zero = 0.0"))
    with pytest.raises(ConfigError, match="inverter i_zero: expected a finite number > 0"):
        load_motor(f)


def test_datasets_record_the_commanded_voltages():
    # the recorded u are the commands: through the inverter they reproduce the currents,
    # taken as the motor's voltage they do not
    x, u = excite(2, 60, seed=4, params=P, inverter=INV)
    motor = PMSMTruth(P)
    i = x[:, 0]
    state = motor.flux(i)
    theta = np.zeros(2)
    for k in range(60):
        vt = np.stack(terminal_voltage(u[:, k, 0], u[:, k, 1], i[:, 0], i[:, 1], theta,
                                       u[:, k, 2], P.u_dc, TS, INV), axis=1)
        theta = np.remainder(theta + u[:, k, 2] * TS, 2 * np.pi)
        state, i = motor.advance(state, i, np.concatenate([vt, u[:, k, 2:]], axis=1), TS,
                                 motor.default_substeps)
        np.testing.assert_allclose(i, x[:, k + 1], atol=1e-9)
    x_ideal, _ = excite(2, 60, seed=4, params=P, inverter=None)
    assert np.abs(x_ideal - x).max() > 1.0  # A: the inverter changes the data


def test_the_feed_forward_goes_where_the_model_lacks_the_inverter():
    # a dataset says whether its commands acted through the dead time; a learned model trained
    # behind an ideal inverter (the shipped ICNDM's data) drives the inverter through the same
    # feed-forward as the datasheet model; one trained through it, or on unknown data, not
    from icndm_mpc.campaigns.registry import build_controller, shipped_model
    from icndm_mpc.plants.pmsm.inverter import EXCITATION_KIND, data_inverter

    kind = f"{EXCITATION_KIND} (icndm_mpc.plants.pmsm.excite)"
    assert data_inverter({"generator": {"kind": kind, "truth": True}}) is False
    assert data_inverter({"generator": {"kind": kind, "truth": True,
                                        "inverter": {"enabled": True}}}) is True
    assert data_inverter({"generator": {"kind": kind, "inverter": {"enabled": False}}}) is False
    assert data_inverter({"source": "measured.csv"}) is None and data_inverter(None) is None
    motor = load_motor()
    shipped = shipped_model("models/pmsm_icndm")
    assert shipped.card["data_inverter"] is True  # trained behind the motor's inverter
    cards = {"ideal": False, "through": True, "unknown": None}
    wrapped = {}
    for label, flag in cards.items():
        def source(params, flag=flag):
            m = shipped_model("models/pmsm_icndm")
            m.update_card(data_inverter=flag)
            return m
        ctrl = build_controller("icndm-rti-py", motor, models={"icndm": source})
        wrapped[label] = isinstance(ctrl, DeadTimeCompensated)
    assert wrapped == {"ideal": True, "through": False, "unknown": False}
    # deadtime=False (a campaign whose plant is behind an ideal inverter): none fed forward
    assert not isinstance(build_controller("icndm-rti-py", motor, deadtime=False),
                          DeadTimeCompensated)


def test_a_models_calibration_plant_is_its_training_datas_inverter(tmp_path):
    # the plant a check of a model's own calibration runs: the inverter its data recorded
    import json
    import shutil

    from icndm_mpc.campaigns.registry import MODEL_DIRS, model_inverter
    from icndm_mpc.plants.pmsm.inverter import (
        EXCITATION_KIND,
        TYPICAL,
        describe,
        recorded_inverter,
    )

    kind = f"{EXCITATION_KIND} (icndm_mpc.plants.pmsm.excite)"
    rec = {"enabled": True, "dead_time": 2e-6, "v_device": 0.4, "i_zero": 3.0,
           "rotation": False}
    assert recorded_inverter({"generator": {"kind": kind, "truth": True, "inverter": rec}}) \
        == Inverter(**rec)
    assert recorded_inverter({"generator": {"kind": kind, "truth": True}}) is None  # ideal
    assert recorded_inverter({"source": "bench.csv"}, default=TYPICAL) is TYPICAL
    with pytest.raises(ConfigError, match="inverter record.*'gate'"):
        recorded_inverter({"generator": {"kind": kind, "inverter": {**rec, "gate": 1}}})
    with pytest.raises(ConfigError, match="dead_time"):
        recorded_inverter({"generator": {"kind": kind, "inverter": {**rec, "dead_time": -1}}})
    # the shipped ICNDM: the motor file's inverter, as its generator recorded it
    assert model_inverter(MODEL_DIRS["icndm"]) == load_motor().inverter
    assert "1.5 us dead time" in describe(model_inverter(MODEL_DIRS["icndm"]))
    folder = tmp_path / "m"
    shutil.copytree(MODEL_DIRS["icndm"], folder)
    info = json.loads((folder / "model.json").read_text())
    info["dataset_meta"]["generator"].pop("inverter")  # the excitation before the inverter
    (folder / "model.json").write_text(json.dumps(info))
    assert model_inverter(folder) is None and describe(None).startswith("an ideal inverter")
    info.pop("dataset_meta")
    (folder / "model.json").write_text(json.dumps(info))
    assert model_inverter(folder) is TYPICAL  # nothing recorded: the typical inverter


def test_the_inverter_floor_is_what_no_dq_model_knows(tmp_path, root, capsys):
    # benchmarks/inverter_floor.py: the truth stepped under the angle-mean inverter error leaves
    # the sixth harmonic only (well below ignoring the inverter); data that acted as commanded
    # are refused
    import importlib.util

    from icndm_mpc.data import save_dataset, simulate_dataset

    spec = importlib.util.spec_from_file_location("inverter_floor",
                                                  root / "benchmarks" / "inverter_floor.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    path = save_dataset(simulate_dataset("pmsm", 2, 300, seed=3), tmp_path / "inv.npz")
    res = bench.floor(str(path))
    assert 0.0 < np.sqrt(np.mean(res["floor"] ** 2)) < 0.5 * np.sqrt(np.mean(res["ignored"] ** 2))
    ideal = save_dataset(simulate_dataset("pmsm", 1, 50, seed=3, inverter=None),
                         tmp_path / "ideal.npz")
    assert bench.main([str(ideal)]) == 2
    assert "expected data simulated behind an inverter" in capsys.readouterr().err
