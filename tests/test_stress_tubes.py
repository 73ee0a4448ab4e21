"""The current limit under noise and drift with three tubes (issue #24 item 6,
icndm_mpc.campaigns.stress_tubes), and the monitor's verdict in closed-loop results."""

from __future__ import annotations

import math

import numpy as np
import pytest

from icndm_mpc.campaigns.stress_tubes import noise_bound, run_tubes, tube_table
from icndm_mpc.closedloop.metrics import monitor_summary, summarize
from icndm_mpc.closedloop.result import ClosedLoopResult
from icndm_mpc.control.monitor import OUTSIDE

pytestmark = pytest.mark.usefixtures("quiet_runtime")


def test_the_noise_bound_is_the_rayleigh_quantile():
    nu = noise_bound(2.0, 1e-3)
    assert math.exp(-nu**2 / (2 * 2.0**2)) == pytest.approx(1e-3)
    rng = np.random.default_rng(0)
    share = np.mean(np.linalg.norm(rng.normal(0, 2.0, (200_000, 2)), axis=1) > nu)
    assert share == pytest.approx(1e-3, rel=0.2)


@pytest.mark.slow
def test_the_tubes_side_by_side_small():
    # the Python RTI, 60 samples per segment: the calibrated tube's shortfall is its c_1
    # (2.3 A), the fixed one's 15.6 A; under a -20 % drift the adaptive tube stays inside
    # and the monitor flags the model within 10 ms, never at nominal
    m = run_tubes(0.024, conditions=("nominal", "drift-20%"),
                  tubes=("fixed", "calibrated", "adaptive"), controllers=("icndm-rti-py",),
                  progress=False)
    runs = m["runs"]["icndm-rti-py"]
    nom, drift = runs["nominal"], runs["drift-20%"]
    assert nom["calibrated"]["shortfall_A"] <= 8.0 < nom["fixed"]["shortfall_A"]
    assert nom["calibrated"]["margin_stage1_A"] < nom["fixed"]["margin_stage1_A"]
    assert all(o["samples_above_i_max"] == 0 for o in nom.values())
    assert all(o["model_monitor"]["samples_flagged"] == 0 for o in nom.values())
    adaptive = drift["adaptive"]
    assert adaptive["samples_above_i_max"] == 0 and adaptive["error"] is None
    assert adaptive["model_monitor"]["verdict"] == OUTSIDE
    assert adaptive["model_monitor"]["first_flag_s"] <= 10e-3
    table = tube_table(m)
    assert table.count("\n") == 2 + 6 - 1 and OUTSIDE in table


def test_the_monitor_verdict_is_recorded_and_summarised(tmp_path):
    n = 20
    flags = np.zeros(n, dtype=bool)
    flags[7:12] = True
    off = np.zeros(n, dtype=bool)
    off[15] = True
    kw = dict(t=np.arange(n + 1) * 1e-4, i_meas=np.zeros((n + 1, 2)),
              i_true=np.zeros((n + 1, 2)), i_ref=np.zeros((n, 2)), v_cmd=np.zeros((n, 2)),
              v_applied=np.zeros((n, 2)), omega_e=np.zeros(n), status=np.array(["ok"] * n),
              iterations=np.zeros(n, dtype=np.int64), compute_time_s=np.zeros(n),
              controller="x", u_max=1.0, i_max=1.0)
    from icndm_mpc.closedloop.settings import SimSettings

    res = ClosedLoopResult(**kw, settings=SimSettings(ts=1e-4), model_outside=flags,
                           outside_data=off)
    res.save(tmp_path / "r")
    back = ClosedLoopResult.load(tmp_path / "r")
    np.testing.assert_array_equal(back.model_outside, flags)
    mon = summarize(back)["model_monitor"]
    assert mon["verdict"] == OUTSIDE and mon["samples_flagged"] == 5
    assert mon["first_flag_s"] == pytest.approx(7e-4) and mon["samples_outside_data"] == 1
    assert monitor_summary(ClosedLoopResult(**kw, settings=SimSettings(ts=1e-4))) is None
    with pytest.raises(Exception, match="model_outside"):
        ClosedLoopResult(**kw, settings=SimSettings(ts=1e-4), model_outside=np.zeros(3, bool))


def test_closed_loop_records_the_python_mpcs_monitor():
    from conftest import MODELS

    from icndm_mpc.campaigns.registry import shipped_model
    from icndm_mpc.closedloop.sim import SimSettings, closed_loop
    from icndm_mpc.control.rti import RTIController
    from icndm_mpc.control.settings import RTISettings
    from icndm_mpc.plants.pmsm import PMSMParams, PMSMTruth

    p = PMSMParams()
    ctrl = RTIController(shipped_model(MODELS / "pmsm_icndm"),
                         RTISettings(linearization="casadi"), p.u_max, p.i_max)
    refs = np.tile([0.0, 100.0], (40, 1))
    res = closed_loop(PMSMTruth(p), ctrl, refs, np.full(40, p.rpm_to_omega_e(1500.0)),
                      SimSettings(ts=1e-4, delay_steps=1, progress=False))
    assert res.model_outside is not None and res.model_outside.shape == (40,)
    assert summarize(res)["model_monitor"]["verdict"] == "inside its calibrated envelope"


def test_the_limit_transients_profile_jumps_along_the_limit():
    from icndm_mpc.campaigns.stress import stress_profile
    from icndm_mpc.campaigns.stress_transients import ANGLES_DEG, transient_case
    from icndm_mpc.plants.pmsm import PMSMParams

    p = PMSMParams()
    refs, speed, segments = stress_profile(transient_case(2200.0), 0.03, 1e-4, p)
    assert len(segments) == len(ANGLES_DEG)
    assert np.allclose(speed, p.rpm_to_omega_e(2200.0))  # held
    angles = []
    for s in segments:
        i_d, i_q = s["references_A"]
        assert math.hypot(i_d, i_q) == pytest.approx(p.i_max)  # on the limit
        assert np.allclose(refs[s["k0"]:s["k1"]], (i_d, i_q))
        angles.append(math.degrees(math.atan2(-i_d, i_q)))
    steps = np.diff(angles)
    assert np.count_nonzero(np.isclose(np.abs(steps), 90.0)) == 4  # +90 and back, twice
    reversals = [k for k in range(len(segments) - 1)
                 if np.isclose(segments[k]["references_A"][0], segments[k + 1]["references_A"][0])
                 and segments[k]["references_A"][1] * segments[k + 1]["references_A"][1] < 0]
    assert len(reversals) == 4  # i_q reversed at the same i_d, and back, twice


def test_the_limit_transients_goal_names_each_miss():
    from icndm_mpc.campaigns.stress_transients import goal_misses

    ok = {"samples_above_i_max": 0, "error": None, "max_current_A": 399.0}
    bad = {"samples_above_i_max": 3, "error": None, "max_current_A": 400.8}
    m = {"speeds": {"1500": {"runs": {"a": {"nominal": {"none": bad, "calibrated": ok}}}},
                    "3000": {"runs": {"b": {"drift+20%": {"calibrated": bad}}}}}}
    assert goal_misses(m) == ["3000 rpm b/drift+20%: 3 samples, max 400.8 A"]  # tightened only


@pytest.mark.slow
def test_the_limit_transients_report_small(tmp_path):
    import json

    from icndm_mpc.campaigns.stress_transients import write_transient_report

    path = write_transient_report(tmp_path, 0.03, controllers=("icndm-rti-py",),
                                  conditions=("nominal",), tubes=("calibrated",),
                                  speeds=(2200.0,), progress=False)
    text = path.read_text()
    m = json.loads((tmp_path / "limit_transients.json").read_text())
    o = m["speeds"]["2200"]["runs"]["icndm-rti-py"]["nominal"]["calibrated"]
    assert m["speeds"]["2200"]["config"]["case"] == "limit-transients 2200 rpm"
    assert o["error"] is None and o["max_current_A"] > 0.9 * 400.0  # it drove to the limit
    assert m["goal"]["met"] == (o["samples_above_i_max"] == 0)
    assert ("Goal, 0 samples above i_max with the calibrated tube: "
            + ("met" if m["goal"]["met"] else "missed in 1 runs")) in text
    assert "### 2200 rpm" in text and text.count("| icndm-rti-py | nominal | calibrated |") == 1


def test_a_wrapped_controller_keeps_its_models_data_region():
    from conftest import MODELS

    from icndm_mpc.campaigns.registry import shipped_model
    from icndm_mpc.campaigns.speed_glitch import SpeedSensorFault
    from icndm_mpc.closedloop.sim import _coverage_region
    from icndm_mpc.control.rti import RTIController
    from icndm_mpc.control.settings import RTISettings
    from icndm_mpc.plants.pmsm import PMSMParams

    p = PMSMParams()
    ctrl = RTIController(shipped_model(MODELS / "pmsm_icndm"), RTISettings(horizon=3),
                         p.u_max, p.i_max)
    region = _coverage_region(ctrl)
    assert region is not None and set(region) == {"i_d", "i_q", "omega_e"}
    assert _coverage_region(SpeedSensorFault(SpeedSensorFault(ctrl, {}), {})) == region
