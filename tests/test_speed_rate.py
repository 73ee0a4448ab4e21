"""The speed screen's rate bound from the motor file's mechanics (issue #24 item 1): the
``[mechanics]`` table, the derived default of the Python screen and of the C library's data,
and the stated fallback without it."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest

from icndm_mpc._core.errors import ConfigError
from icndm_mpc._core.resources import RESOURCES
from icndm_mpc.control.compiled.build import exogenous_bounds
from icndm_mpc.control.plausibility import ExogenousScreen, for_drive
from icndm_mpc.control.settings import NMPCSettings, RTISettings
from icndm_mpc.plants.motor import DEFAULT_MOTOR, load_motor

MOTORS = RESOURCES / "motors"


@pytest.mark.parametrize("name", ["default", "example_48v"])
def test_the_shipped_motor_files_state_their_mechanics(name):
    path = MOTORS / f"{name}.toml"
    motor = load_motor(path)
    table = tomllib.loads(path.read_text())["mechanics"]
    assert motor.mechanics.to_dict() == table
    p = motor.params
    assert motor.speed_rate() == pytest.approx(
        p.p * (table["t_peak"] + table["t_load_max"]) / table["j"] * motor.ts, rel=1e-15)
    # t_peak: the flux map's largest torque on the current circle, to the file's rounding
    from icndm_mpc.control.torque import max_torque_on_circle
    from icndm_mpc.plants.pmsm.flux import electromagnetic_torque

    t_max = max_torque_on_circle(lambda a, b: electromagnetic_torque(a, b, p), p.i_max)[0]
    assert table["t_peak"] == pytest.approx(t_max, rel=2e-3)
    assert table["t_peak"] >= t_max  # rounded up: a bound


def test_the_default_motor_has_gym_electric_motors_rotor_inertia():
    pmsm = pytest.importorskip("gym_electric_motor.physical_systems.electric_motors")
    j = pmsm.PermanentMagnetSynchronousMotor._default_motor_parameter["j_rotor"]
    assert load_motor(DEFAULT_MOTOR).mechanics.j == j


def test_mechanics_defaults_and_errors(tmp_path):
    text = (MOTORS / "example_48v.toml").read_text().split("[mechanics]")[0]
    f = tmp_path / "m.toml"
    f.write_text(text + "[mechanics]\nj = 2e-3\n")
    m = load_motor(f)
    p = m.params
    bound = 1.5 * p.p * p.i_max * (p.psi_p + abs(p.l_d - p.l_q) * p.i_max / 2)
    assert m.mechanics.t_peak == pytest.approx(bound)
    assert m.mechanics.t_load_max == m.mechanics.t_peak
    assert m.to_dict()["mechanics"] == m.mechanics.to_dict()
    f.write_text(text)
    assert load_motor(f).mechanics is None and load_motor(f).speed_rate() is None
    assert "mechanics" not in load_motor(f).to_dict()
    for extra, match in (("t_peak = 10.0\n", r"missing key \['j'\]"),
                         ("j = -1.0\n", "mechanics j: expected a finite number > 0"),
                         ("j = 1e-3\nt_load_max = -2.0\n", "t_load_max: expected"),
                         ("j = 1e-3\nj_load = 1.0\n", r"unknown keys \['j_load'\]"),
                         ("j = 'heavy'\n", "expected numbers")):
        f.write_text(text + "[mechanics]\n" + extra)
        with pytest.raises(ConfigError, match=match):
            load_motor(f)


def test_the_screen_and_the_c_library_take_the_rate_bound_from_the_mechanics(tmp_path):
    motor = load_motor(DEFAULT_MOTOR)
    w_max = motor.params.omega_e_max
    for cls in (RTISettings, NMPCSettings):
        s = for_drive(cls(), motor)
        assert s.speed_max == w_max
        scr = ExogenousScreen.from_settings(s, 1)
        assert scr.step.tolist() == pytest.approx([2.0 * motor.speed_rate()], rel=1e-12)
        assert scr.limit.tolist() == [1.5 * w_max]
        limit, step = exogenous_bounds(s, 1)  # the C library's settings data
        assert step == pytest.approx(tuple(scr.step)) and limit == tuple(scr.limit)
        # speed_safety scales it; 0 keeps speed_step as given
        assert for_drive(cls(speed_safety=3.0), motor).speed_step * w_max == pytest.approx(
            3.0 * motor.speed_rate())
        assert for_drive(cls(speed_safety=0.0, speed_step=0.25), motor).speed_step == 0.25
        # the fallback: parameters without a motor file, or a file without mechanics
        assert for_drive(cls(), motor.params).speed_step == 1.0
    f = tmp_path / "bare.toml"
    f.write_text((MOTORS / "example_48v.toml").read_text().split("[mechanics]")[0])
    bare = load_motor(f)
    assert for_drive(RTISettings(), bare).speed_step == 1.0
    assert ExogenousScreen.from_settings(for_drive(RTISettings(), bare), 1).step.tolist() == [
        bare.params.omega_e_max]


def test_a_jump_the_mechanics_forbid_is_flagged_where_the_fallback_passed_it():
    motor = load_motor(DEFAULT_MOTOR)
    jump = 50.0  # rad/s in one sample: 0.04 of the top speed, 5.7x the derived bound
    new = ExogenousScreen.from_settings(for_drive(RTISettings(), motor), 1)
    old = ExogenousScreen.from_settings(for_drive(RTISettings(), motor.params), 1)
    assert new.step[0] < jump < old.step[0]
    for scr, flagged, used in ((new, [True] * 5 + [False], [300.0] * 4 + [350.0] * 2),
                               (old, [False] * 6, [350.0] * 6)):
        st = {"good": None, "gap": 1, "run": 0, "total": 0}
        scr.screen(np.array([300.0]), st)
        got = [scr.screen(np.array([300.0 + jump]), st) for _ in range(6)]
        assert [f for _, f in got] == flagged  # re-anchored on the 5th (max_implausible)
        assert [float(w[0]) for w, _ in got] == used


def test_the_registry_builds_controllers_with_the_derived_bound():
    from icndm_mpc.campaigns.registry import build_controller

    motor = load_motor(DEFAULT_MOTOR)
    ctrl = build_controller("nominal-nmpc", motor)
    assert ctrl.exogenous_screen.step.tolist() == pytest.approx([2.0 * motor.speed_rate()])
    ctrl = build_controller("nominal-nmpc", motor.params)
    assert ctrl.exogenous_screen.step.tolist() == [motor.params.omega_e_max]


def test_codegen_writes_the_derived_bound_into_the_librarys_default_settings(nominal_model,
                                                                           tmp_path):
    from icndm_mpc.control.compiled.standalone import write_library

    motor = load_motor(DEFAULT_MOTOR)
    s = RTISettings(horizon=3, qp_solver="osqp")
    texts = {}
    for name, drive in (("motor", motor), ("params", motor.params)):
        out = write_library(nominal_model, s, tmp_path / name, params=drive, yardstick=False)
        texts[name] = (out / "icndm_rti_data.c").read_text().split("icndm_rti_defaults")[1]
    step = exogenous_bounds(for_drive(s, motor), 1)[1][0]
    assert step == pytest.approx(2.0 * motor.speed_rate(), rel=1e-12)
    derived = f"{{{step:.17g}}}"
    fallback = f"{{{motor.params.omega_e_max:.17g}}}"
    assert derived in texts["motor"] and fallback not in texts["motor"]
    assert fallback in texts["params"] and derived not in texts["params"]


def test_an_empty_mechanics_table_is_refused(tmp_path):
    text = (MOTORS / "default.toml").read_text()
    head = text[:text.index("[mechanics]")]
    (tmp_path / "m.toml").write_text(head + "[mechanics]\n")
    with pytest.raises(ConfigError, match=r"\[mechanics\]: missing key \['j'\]"):
        load_motor(tmp_path / "m.toml")


def test_the_rate_bound_is_per_sample_of_the_controllers_sample_time():
    import dataclasses

    motor = load_motor()
    s = RTISettings()
    at = {ts: for_drive(dataclasses.replace(s, ts=ts), motor) for ts in (motor.ts, motor.ts / 2)}
    per_sample = {ts: v.speed_step * v.speed_max for ts, v in at.items()}
    assert per_sample[motor.ts] == pytest.approx(s.speed_safety * motor.speed_rate(), rel=1e-12)
    assert per_sample[motor.ts / 2] == pytest.approx(per_sample[motor.ts] / 2, rel=1e-12)
