"""Sensor tolerances of a drive (plants.motor's [sensors], control.tube.sensor_margin): the
motor file declares them, the controllers' tube covers the current sensor's gain and offset
tolerance in Python and in the compiled step's settings."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import MODELS, calibration_inverter

from icndm_mpc._core.errors import ConfigError
from icndm_mpc.campaigns import stress_sensors
from icndm_mpc.control.plausibility import for_drive
from icndm_mpc.control.rti import RTIController
from icndm_mpc.control.settings import RTISettings
from icndm_mpc.control.tube import current_tube, sensor_margin
from icndm_mpc.plants.drive import CurrentSensor
from icndm_mpc.plants.motor import DEFAULT_MOTOR, Sensors, load_motor
from icndm_mpc.plants.pmsm import PMSMParams, PMSMPlant, PMSMTruth

P = PMSMParams()
W_1500 = P.rpm_to_omega_e(1500.0)
REF = P.i_max * np.array([-np.sin(np.pi / 3), np.cos(np.pi / 3)])
TABLE = ("\n[sensors]\ncurrent_gain_tol = 0.01\ncurrent_offset_tol = 0.5\n"
         "encoder_lines = 2048\nspeed_filter = 1e-3\n")

pytestmark = pytest.mark.usefixtures("quiet_runtime")


def motor_file(tmp_path, extra):
    path = tmp_path / "sensed.toml"
    path.write_text(DEFAULT_MOTOR.read_text() + extra)
    return path


def test_the_motor_file_declares_its_sensors(tmp_path):
    motor = load_motor(motor_file(tmp_path, TABLE))
    s = motor.sensors
    assert (s.current_gain_tol, s.current_offset_tol, s.encoder_lines, s.speed_filter) == \
        (0.01, 0.5, 2048, 1e-3)
    # one count of a quadrature encoder in the filter's window, in electrical rad/s
    assert s.speed_quantum(P.p) == pytest.approx(2 * math.pi * P.p / (4 * 2048 * 1e-3))
    assert Sensors(resolver_bits=12, speed_filter=1e-3).counts_per_rev() == 4096
    assert motor.to_dict()["sensors"]["encoder_lines"] == 2048
    assert s.current_margin(400.0) == pytest.approx(4.5)
    # left out: exact sensors, nothing declared
    plain = load_motor()
    assert plain.sensors == Sensors() and "sensors" not in plain.to_dict()
    assert plain.sensors.speed_quantum(P.p) is None


@pytest.mark.parametrize("extra, message", [
    ("\n[sensors]\nencoder_lines = 1024\nresolver_bits = 12\nspeed_filter = 1e-3\n",
     "expected encoder_lines or resolver_bits, got both"),
    ("\n[sensors]\nencoder_lines = 1024\n", "expected speed_filter with encoder_lines"),
    ("\n[sensors]\ncurrent_gain_tol = 0.7\n", r"\[sensors\] current_gain_tol"),
    ("\n[sensors]\nencoder_lines = 10.5\nspeed_filter = 1e-3\n", "expected an integer"),
    ("\n[sensors]\nhall = 3\n", r"unknown keys \['hall'\]"),
])
def test_a_bad_sensors_table_names_the_problem(tmp_path, extra, message):
    with pytest.raises(ConfigError, match=message):
        load_motor(motor_file(tmp_path, extra))


def test_the_tube_adds_the_sensor_term_in_python_and_for_the_compiled_step(tmp_path):
    import json

    from icndm_mpc.control.compiled import monitoring
    from icndm_mpc.control.compiled.build import tightening
    from icndm_mpc.export import to_casadi
    from icndm_mpc.plants.pmsm import PMSMNominal

    motor = load_motor(motor_file(tmp_path, TABLE))
    s = for_drive(RTISettings(linearization="casadi", horizon=5, current_tightening=True),
                  motor)
    assert (s.current_gain_tolerance, s.current_offset_tolerance) == (0.01, 0.5)
    assert sensor_margin(s, P.i_max) == pytest.approx(0.01 * P.i_max + 0.5)
    with pytest.raises(ConfigError, match="current_gain_tolerance"):
        RTISettings(current_gain_tolerance=0.5)
    card = json.loads((MODELS / "pmsm_icndm" / "card.json").read_text())
    model = to_casadi(PMSMNominal())
    model.update_card(weights_sha256=card["certificate"]["weights_sha256"])
    bare = current_tube(card, 5, s.ts, P.i_max, True, 0.0)
    ctrl = RTIController(model, s, P.u_max, P.i_max, card=card)
    np.testing.assert_allclose(ctrl.tube.margins, bare.margins + 4.5, rtol=1e-12)
    # the compiled step's fields: its tightening and the monitor's c0 + cw
    tube, tight = tightening(card, s, P.i_max, model)
    np.testing.assert_allclose(tube.margins, ctrl.tube.margins, rtol=1e-12)
    np.testing.assert_allclose(tight, 1 - ((P.i_max - ctrl.tube.margins) / P.i_max) ** 2,
                               rtol=1e-12)
    c0, cw = monitoring.tube_parts(s.horizon, tube)
    np.testing.assert_allclose(c0 + cw, ctrl.tube.margins, rtol=1e-9)
    assert np.all(c0 >= 4.5 - 1e-9)  # the sensor term does not grow with the adaptive scale


@pytest.mark.parametrize("gain", [0.98, 1.02])
def test_a_gain_error_at_the_tolerance_never_crosses_the_limit(gain):
    # the shipped ICNDM with the calibrated tube on the limit at 1500 rpm (the motor behind
    # its training data's inverter, the plant of its calibration): a sensor 2 % low (8 A at
    # i_max, more than the tube's first margin covers) crosses i_max without the sensor
    # term, never with its 2 % tolerance declared
    from icndm_mpc.campaigns.registry import shipped_model

    model = shipped_model(MODELS / "pmsm_icndm")

    def peak(tol):
        s = RTISettings(linearization="casadi", current_tightening=True,
                        current_gain_tolerance=tol)
        ctrl = RTIController(model, s, P.u_max, P.i_max)
        plant = PMSMPlant(PMSMTruth(P), delay_steps=1, seed=3, inverter=calibration_inverter())
        plant.sensor = CurrentSensor(0.0, (0.0, 0.0), 3, gain)
        y = plant.reset()
        worst = -math.inf
        for _ in range(150):
            a = ctrl.step(y, REF, np.array([W_1500]))
            y = plant.step(a.u, W_1500)
            worst = max(worst, float(np.linalg.norm(plant.i_true)) - P.i_max)
        return worst

    assert peak(abs(1.0 - gain)) <= 0.0
    if gain < 1:
        assert peak(0.0) > 0.0  # the fault the term is for


# the stress case's encoder and sweep: the test runs what the report runs
ENCODER, _sweep = stress_sensors.ENCODER, stress_sensors.encoder_sweep


@pytest.mark.slow
@pytest.mark.parametrize("name", ["nominal-rti-py", "nominal-rti"])
def test_a_healthy_encoder_raises_no_speed_flag_from_standstill_to_n_max(tmp_path, name):
    # a 1024-line encoder differenced over 1 ms: 4.6 rad/s (electrical) a count, the speed
    # moving by two counts in a sample at 100 rpm; declared in [sensors], the speed screen
    # takes the quantum into its rate bound and flags nothing; the same speeds without the
    # declaration are flagged (the test can fail)
    from icndm_mpc.campaigns.registry import build_controller
    from icndm_mpc.campaigns.speed_glitch import SpeedSensorFault
    from icndm_mpc.closedloop.sim import SimSettings, build_plant, closed_loop

    declared = load_motor(motor_file(tmp_path, ENCODER))
    speed = _sweep(declared)
    measured = declared.sensors.measure_speed(speed, declared.ts, declared.params.p)
    q = declared.sensors.speed_quantum(declared.params.p)
    assert np.abs(np.diff(measured)).max() > 2.0 * declared.speed_rate()  # beyond the shaft's
    assert np.abs(measured - speed)[20:].max() < 2 * q + declared.speed_rate() * 10
    refs = np.tile([-20.0, 60.0], (speed.size, 1))
    sim = SimSettings(ts=declared.ts, delay_steps=1, progress=False, stop_on_error=False)
    flagged = {}
    for label, motor in (("declared", declared), ("undeclared", load_motor())):
        ctrl = SpeedSensorFault(build_controller(name, motor, known=(name,)),
                                dict(enumerate(measured)))
        res = closed_loop(build_plant(declared, sim), ctrl, refs, speed, sim)
        assert res.error is None and len(res.i_ref) == speed.size
        flagged[label] = sum(ctrl.flags["exogenous_implausible"])
    assert flagged["declared"] == 0 and flagged["undeclared"] > 10, flagged


@pytest.mark.slow
def test_a_healthy_encoder_raises_no_monitor_flag_where_its_speed_is_declared(tmp_path):
    # the shipped ICNDM (Python and compiled RTI, behind the motor's inverter, which the model
    # learned) over the same sweep, the 1024-line encoder's speed: quantised by 4.6 rad/s a
    # count, the one-step residual carries some of it; declared, each residual is shortened
    # by what two counts explain (speed_tolerance = 2 q) and the monitor stays silent. (The
    # model trained behind an ideal inverter flagged the undeclared sensor; this one's bound
    # holds the inverter's sixth harmonic, which covers the quantisation too: both silent,
    # the sensors report's encoder table.)
    from icndm_mpc.campaigns.registry import build_controller
    from icndm_mpc.campaigns.speed_glitch import SpeedSensorFault
    from icndm_mpc.closedloop.sim import SimSettings, build_plant, closed_loop

    declared = load_motor(motor_file(tmp_path, ENCODER))
    speed = _sweep(declared)
    measured = declared.sensors.measure_speed(speed, declared.ts, declared.params.p)
    q = declared.sensors.speed_quantum(declared.params.p)
    refs = np.tile([-20.0, 60.0], (speed.size, 1))
    sim = SimSettings(ts=declared.ts, delay_steps=1, progress=False, stop_on_error=False)
    flags = {}
    for name in ("icndm-rti-py", "icndm-rti"):
        for label, motor in (("declared", declared), ("undeclared", load_motor())):
            ctrl = build_controller(name, motor, known=(name,))
            want = 2 * q if label == "declared" else 0.0
            assert getattr(ctrl, "inner", ctrl).settings.speed_tolerance == pytest.approx(want)
            res = closed_loop(build_plant(declared, sim), SpeedSensorFault(
                ctrl, dict(enumerate(measured))), refs, speed, sim)
            assert res.error is None
            flags[name, label] = int(np.sum(res.model_outside))
    assert flags["icndm-rti-py", "declared"] == 0 and flags["icndm-rti", "declared"] == 0, flags
