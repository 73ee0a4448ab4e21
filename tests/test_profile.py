"""The one profile builder: segments, profile files, the main profile's physics."""

from __future__ import annotations

import json

import numpy as np
import pytest

from icndm_mpc._core.errors import ConfigError
from icndm_mpc._core.resources import RESOURCES
from icndm_mpc.campaigns.profile import (
    MAIN_PROFILE,
    Segment,
    build_profile,
    load_profile,
    scaled,
    speed_steps,
    total_duration,
)
from icndm_mpc.control.torque import rated_torque
from icndm_mpc.plants.motor import load_motor
from icndm_mpc.plants.pmsm import PMSMParams, nominal_flux_linkage

P = PMSMParams()


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"name": ""}, "segment name: expected a non-empty text"),
    ({"duration": 0.0}, "duration: expected a finite number of seconds > 0, got 0.0"),
    ({"duration": float("nan")}, "duration: expected"),
    ({"speed_rpm": (1.0,)}, "speed_rpm: expected 2 finite numbers, got"),
    ({"speed_rpm": (1.0, float("inf"))}, "speed_rpm: expected 2 finite numbers"),
    ({"currents": ((0.0, 10.0),)}, "exactly one of torque and currents, got both"),
    ({"torque": None}, "exactly one of torque and currents, got neither"),
    ({"torque": ()}, "torque: expected a non-empty list of finite numbers, got ()"),
    ({"how": "mtpa"}, "how: expected one of \\['generator', 'no field weakening'\\], got 'mtpa'"),
])
def test_segment_names_the_field_expected_and_got(kwargs, match):
    base = {"name": "s", "duration": 0.01, "speed_rpm": (0.0, 100.0), "torque": (10.0,)}
    with pytest.raises(ConfigError, match=match):
        Segment(**{**base, **kwargs})


def test_builder_holds_commands_and_ramps_the_speed():
    segs = (Segment("a", 0.0010, (0.0, 0.0), currents=((0.0, 10.0), (-5.0, 20.0))),
            Segment("b", 0.0015, (0.0, 600.0), currents=((1.0, 2.0),)))
    refs, w, table = build_profile(segs, 1e-4, P)
    assert refs.shape == (25, 2) and w.shape == (25,)
    np.testing.assert_array_equal(refs[:5], [[0.0, 10.0]] * 5)
    np.testing.assert_array_equal(refs[5:10], [[-5.0, 20.0]] * 5)
    np.testing.assert_allclose(w[10:], P.rpm_to_omega_e(np.linspace(0.0, 600.0, 15)))
    assert [(t["k0"], t["k1"]) for t in table] == [(0, 10), (10, 25)]
    assert table[1]["reference_modes"] == ["given"] and table[1]["torque_Nm"] is None
    assert set(table[0]) == {"name", "k0", "k1", "t0", "t1", "speed_rpm", "torque_Nm",
                             "references_A", "reference_modes", "max_steady_state_voltage_V",
                             "reachable"}
    with pytest.raises(ConfigError, match="expected at least 2 samples"):
        build_profile((Segment("c", 1e-4, (0.0, 0.0), currents=((0, 1), (0, 2))),), 1e-4, P)


def test_profile_file_refuses_unknown_keys_and_resolves_percentages(tmp_path):
    f = tmp_path / "p.toml"
    f.write_text('[[segment]]\nname = "x"\nduration = 0.01\nspeed_pct = [50, 100]\n'
                 'torque_pct = [40]\n[[segment]]\nname = "y"\nduration = 0.02\n'
                 'speed_rpm = [10, 10]\ntorque_Nm = [5.5]\nhow = "no field weakening"\n')
    a, b = load_profile(f, P)
    assert a.speed_rpm == (0.5 * P.n_nom, P.n_nom)
    assert a.torque == pytest.approx((0.4 * rated_torque(P, nominal_flux_linkage),))
    assert b.torque == (5.5,) and b.how == "no field weakening" and b.duration == 0.02
    f.write_text('[[segment]]\nname = "x"\nduration = 0.01\nspeed_rpm = [0, 0]\n'
                 'torque_Nm = [1]\nspeed = 3\n')
    with pytest.raises(ConfigError, match="unknown keys \\['speed'\\]"):
        load_profile(f, P)
    f.write_text('[[segment]]\nname = "x"\nduration = 0.01\nspeed_rpm = [0, 0]\n'
                 'torque_Nm = [1]\ntorque_pct = [2]\n')
    with pytest.raises(ConfigError, match="exactly one of torque_Nm, torque_pct, currents_A"):
        load_profile(f, P)
    with pytest.raises(ConfigError, match="expected a TOML file"):
        load_profile(tmp_path / "none.toml", P)


def test_main_profile_is_physical_and_inside_the_shipped_data():
    # the speed moves no faster than the shipped motor's mechanics allow, stays within the
    # shipped ICNDM's training speeds, and every command is held long enough to settle
    motor = load_motor()
    segs = load_profile(MAIN_PROFILE, motor.params)
    refs, w, table = build_profile(segs, motor.ts, motor.params)
    assert 0 < speed_steps(w) <= motor.speed_rate()
    box = json.loads((RESOURCES / "models" / "pmsm_icndm" / "model.json").read_text())["domain"]
    assert box["u_low"][-1] <= w.min() and w.max() <= box["u_high"][-1]
    holds = [(t["k1"] - t["k0"]) / len(t["references_A"]) for t in table]
    assert min(holds) >= 50  # samples, several settling times of the current loop
    assert len(refs) == round(total_duration(segs) / motor.ts)
    assert [t["reachable"] for t in table] == [not s.name.startswith("unreachable")
                                               for s in segs]
    # a shortened profile changes the speed faster by the same factor
    _, w2, _ = build_profile(scaled(segs, total_duration(segs) / 2), motor.ts, motor.params)
    assert speed_steps(w2) == pytest.approx(2 * speed_steps(w), rel=0.05)
