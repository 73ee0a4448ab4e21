"""Stress cases (icndm_mpc.campaigns.stress, scenarios/pmsm_stress.py): sensor faults, profiles,
settings
overrides, verdicts, and the quick variant end to end."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT

from icndm_mpc._core.errors import ConfigError
from icndm_mpc._core.resources import RESOURCES
from icndm_mpc.campaigns.stress import (
    CASE_CONTROLLERS,
    CASES,
    SensorFault,
    planned,
    rotor_angle,
    settings_dir,
    stress_profile,
    training_speed,
)
from icndm_mpc.campaigns.stress_report import compare
from icndm_mpc.closedloop.sim import SimSettings, build_plant
from icndm_mpc.control.base import load_settings
from icndm_mpc.control.settings import NMPCSettings
from icndm_mpc.plants.pmsm import PMSMParams, PMSMTruth

SCRIPT = ROOT / "scenarios" / "pmsm_stress.py"
KEYS = ("max_current_A", "current_limit_violations", "rmse_A", "rmse_excess_over_oracle_A",
        "recovered", "fallbacks", "solver_errors")


def _dq_to_abc(i_dq: np.ndarray, theta: float) -> np.ndarray:
    alpha = i_dq[0] * math.cos(theta) - i_dq[1] * math.sin(theta)
    beta = i_dq[0] * math.sin(theta) + i_dq[1] * math.cos(theta)
    return np.array([alpha, -alpha / 2 + math.sqrt(3) / 2 * beta,
                     -alpha / 2 - math.sqrt(3) / 2 * beta])


def _abc_to_dq(i_abc: np.ndarray, theta: float) -> np.ndarray:
    alpha = (2 / 3) * (i_abc[0] - (i_abc[1] + i_abc[2]) / 2)
    beta = (i_abc[1] - i_abc[2]) / math.sqrt(3)
    return np.array([alpha * math.cos(theta) + beta * math.sin(theta),
                     -alpha * math.sin(theta) + beta * math.cos(theta)])


def test_glitch_is_a_phase_a_spike_seen_in_dq() -> None:
    w, theta0, delta = 900.0, 0.3, 500.0
    theta = rotor_angle(np.full(10, w), 1e-4, theta0)
    assert theta[3] == pytest.approx(theta0 + 3 * w * 1e-4)
    fault = SensorFault({3: delta}, [], theta)
    y = np.array([10.0, 20.0])
    got = fault(3, y)
    abc = _dq_to_abc(y, theta[3])
    abc[0] += delta  # the spike on phase a only
    assert np.allclose(got, _abc_to_dq(abc, theta[3]), atol=1e-9)
    assert np.linalg.norm(got - y) == pytest.approx(2 / 3 * delta)
    assert np.array_equal(fault(2, y), y) and np.array_equal(fault(4, y), y)


def test_stuck_sensor_holds_the_last_good_measurement() -> None:
    fault = SensorFault({}, [(2, 3)], np.zeros(10))
    got = [fault(k, np.array([k, -k], dtype=float))[0] for k in range(7)]
    assert got == [0, 1, 1, 1, 1, 5, 6]


def test_plant_applies_the_fault_to_the_measurement_only(pmsm_params) -> None:
    sim = SimSettings(ts=1e-4, delay_steps=1, progress=False)
    plant = build_plant(PMSMTruth(pmsm_params), sim)
    plant.sensor_fault = SensorFault({2: 600.0}, [], np.zeros(10))
    plant.reset((0.0, 100.0))
    for k in (1, 2, 3):
        meas = plant.step(np.array([0.0, 5.0]), 300.0)
        jump = np.linalg.norm(meas - plant.i_true)
        assert jump == (pytest.approx(400.0) if k == 2 else 0.0), k


def test_settings_dir_replaces_and_adds_keys(tmp_path: Path) -> None:
    folder = settings_dir({"nmpc.toml": {"horizon": 40, "max_iter": 7}}, tmp_path)
    s = load_settings(NMPCSettings, folder / "nmpc.toml")
    shipped = load_settings(NMPCSettings, RESOURCES / "controllers" / "nmpc.toml")
    assert (s.horizon, s.max_iter) == (40, 7)
    assert s.move_weights == shipped.move_weights and s.tol == shipped.tol
    with pytest.raises(ConfigError, match="unknown"):  # an added key the settings lack
        load_settings(NMPCSettings, settings_dir({"nmpc.toml": {"no_such_key": 1}},
                                                 tmp_path / "b") / "nmpc.toml")


def test_profiles_beyond_training_speed_and_on_the_current_limit() -> None:
    p = PMSMParams()
    _, w, segs = stress_profile(CASES["speed-beyond"], 0.012, 1e-4, p)
    w_train = training_speed()
    assert np.allclose(sorted(set(np.round(w / w_train, 9))), [1.2, 1.4])
    assert all(s["reachable"] for s in segs)
    refs, _, segs = stress_profile(CASES["current-limit"], 0.012, 1e-4, p)
    assert np.allclose(np.linalg.norm(refs, axis=1), p.i_max, rtol=1e-12)
    with pytest.raises(ConfigError, match="duration"):
        stress_profile(CASES["sensor-glitch"], 0.004, 1e-4, p)


def test_planned_runs() -> None:
    labels = [r[0] for r in planned(CASES["current-limit"])]
    assert labels == [*CASE_CONTROLLERS, "pi", "icndm-nmpc-tight", "icndm-rti-tight"]
    scarce = {r[0]: r[3] for r in planned(CASES["scarce-data"])}
    assert "pi" not in scarce and scarce["node-nmpc"] and not scarce["node-nmpc-noest"]
    (_, _, overrides, _), *_ = planned(CASES["long-horizon"])
    # the RTI at N = 40 in the sparse form (faster there, and its C compiles in seconds),
    # with OSQP (the file's DAQP solves the condensed form only)
    assert overrides == {"nmpc.toml": {"horizon": 40},
                         "rti.toml": {"horizon": 40, "qp_form": "sparse", "qp_solver": "osqp"}}


def test_compare_order_of_criteria() -> None:
    base = {"solver_errors": 0, "recovered": True, "current_limit_violations": 0,
            "rmse_A": 50.0}
    assert compare(base, {**base, "rmse_A": 50.9})[0] == "tie"  # within 2 % of 50.9
    assert compare(base, {**base, "rmse_A": 60.0})[0] == "win"
    assert compare({**base, "rmse_A": 60.0}, base)[0] == "loss"
    # A solver error loses against any RMSE; violations before recovery before RMSE.
    assert compare({**base, "rmse_A": 1.0, "solver_errors": 1}, base)[0] == "loss"
    verdict, why = compare({**base, "recovered": False}, {**base, "current_limit_violations": 9})
    assert verdict == "win" and "recovered" in why and "current_limit_violations" in why
    assert compare({**base, "recovered": False}, base)[0] == "loss"
    assert compare(base, {**base, "rmse_A": 1.0, "current_limit_violations": 1})[0] == "win"


#: The end-to-end test's case: a sensor fault with the PI (every case's profile and plan are
#: checked above, the tube at the current limit in tests/test_mpc_context.py and
#: tests/test_stress_tubes.py; the full run is the scenario's).
E2E_CASES = ("sensor-glitch",)


@pytest.mark.slow
def test_quick_variant_writes_the_report_from_its_metrics(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, str(SCRIPT), "--quick", "--cases",
                           ",".join(E2E_CASES), "--out", str(tmp_path), "--quiet"],
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert list(metrics["cases"]) == list(E2E_CASES)
    report = (tmp_path / "report.md").read_text()
    for name, runs in metrics["cases"].items():
        case = CASES[name]
        want = [lbl for lbl, *_ in planned(case)
                if lbl not in metrics["case_info"][name]["pending"]]
        assert list(runs) == want, name
        oracle = runs["oracle-nmpc"]["rmse_A"]
        for label, o in runs.items():
            assert set(KEYS) <= set(o), (name, label)
            assert o["rmse_excess_over_oracle_A"] == pytest.approx(o["rmse_A"] - oracle)
            assert o["n_steps"] == 160 or o["solver_errors"] == 1
            row = next(ln for ln in report.split(f"## {name}\n", 1)[1].splitlines()
                       if ln.startswith(f"| {label} |"))
            assert f"| {o['rmse_A']:.2f} | {o['rmse_excess_over_oracle_A']:.2f} |" in row
        assert (tmp_path / f"case_{name}.png").stat().st_size > 0
        # the case's data coverage, one line per controller with a model card's region
        cov = report.split(f"### Data coverage: {name}\n", 1)[1].split("\n#", 1)[0]
        assert "- `icndm-nmpc`:" in cov and "- `oracle-nmpc`" not in cov
    glitch = metrics["case_info"]["sensor-glitch"]["glitch_samples"]
    assert len(glitch) == 8  # two per segment
