"""The fault campaign (:mod:`icndm_mpc.campaigns.faults`, ``scenarios/pmsm_faults.py``): its
pieces against exact expectations and a small end-to-end campaign (2 faults x 2 controllers,
short) for the schema and the numbers."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT

from icndm_mpc._core.errors import ConfigError
from icndm_mpc.campaigns import faults as F
from icndm_mpc.closedloop.sim import ClosedLoopResult, SimSettings, build_plant, closed_loop
from icndm_mpc.control.mpc import NMPC
from icndm_mpc.control.pi import PIController
from icndm_mpc.control.settings import NMPCSettings
from icndm_mpc.export import to_casadi
from icndm_mpc.plants.pmsm import PMSMNominal, PMSMParams, PMSMTruth

SCRIPT = ROOT / "scenarios" / "pmsm_faults.py"
P = PMSMParams()
KEYS = ("max_current_A", "voltage_violations", "rmse_iq", "recovered", "fallbacks")


def test_fault_table_and_plant_parameters() -> None:
    assert set(F.FAULTS) >= {"rs+20", "rs-20", "psi+20", "psi-20", "l-15", "noise", "offset",
                             "delay+1", "speed", "udc-20", "solver-burst", "spike"}
    p = F.FAULTS["l-15"].plant_params(P)
    for k in ("l_d", "l_q", "l_d_inf", "l_q_inf", "l_cross"):
        assert getattr(p, k) == pytest.approx(0.85 * getattr(P, k), rel=1e-15)
    assert p.r_s == P.r_s and p.psi_p == P.psi_p
    # the sag acts through the plant's DC-link schedule, not the motor parameters
    sag = F.FAULTS["udc-20"]
    assert sag.plant_params(P) == P
    schedule = sag.u_dc_schedule(P, 1e-4)
    assert [schedule(k) for k in (0, 49, 50, 400)] == [P.u_dc, P.u_dc, 0.8 * P.u_dc, 0.8 * P.u_dc]
    assert F.FAULTS["none"].u_dc_schedule(P, 1e-4) is None
    assert F.FAULTS["rs-20"].plant_params(P).r_s == pytest.approx(0.8 * P.r_s, rel=1e-15)
    with pytest.raises(ConfigError, match="unknown PMSMParams"):
        F.Fault("x", "y", scale={"r_z": 1.1})
    with pytest.raises(ConfigError, match="scale"):
        F.Fault("x", "y", scale={"r_s": -1.0})


def test_sag_reaches_the_plant_and_the_controllers() -> None:
    plant, sim = F.faulted_plant(F.FAULTS["udc-20"], P, SimSettings(progress=False))
    n = 80
    res = closed_loop(plant, PIController(P), np.tile([-40.0, 200.0], (n, 1)),
                      np.full(n, P.rpm_to_omega_e(1500.0)), sim)
    np.testing.assert_allclose(res.u_limit[:50], P.u_max, rtol=1e-15)
    np.testing.assert_allclose(res.u_limit[50:], 0.8 * P.u_max, rtol=1e-15)
    assert F.evaluate_run(res, [{"k0": 0, "k1": n, "reachable": True}],
                          P.u_max)["voltage_violations"] == 0
    # reachability is judged against the circle after the sag (a lower sag: not reachable)
    low = F.Fault("x", "y", u_dc_sag=0.3, sag_at_s=1e-3)
    segs = F.fault_profile(0.02, 1e-4, False, P, u_dc=low.u_dc_schedule(P, 1e-4))[2]
    assert [s["reachable"] for s in segs] == [
        s["max_steady_state_voltage_V"] <= 0.3 * P.u_max for s in segs]
    assert not all(s["reachable"] for s in segs)


def test_spike_fault_adds_single_sample_spikes() -> None:
    spike = F.FAULTS["spike"]
    assert spike.currents == (F.SPIKE_CURRENT,) and spike.spike_A == 1500.0
    fn = spike.spike_fault(1e-4)
    y = np.array([1.0, 2.0])
    got = {k: fn(k, y) - y for k in range(0, 251)}
    hits = [k for k, d in got.items() if np.any(d != 0.0)]
    assert hits == [50, 100, 150, 200, 250]
    np.testing.assert_array_equal(np.array([got[k] for k in hits]),
                                  1500.0 * np.array([[1, 0], [0, 1], [-1, 0], [0, -1], [1, 0]]))
    assert F.FAULTS["none"].spike_fault(1e-4) is None
    # on the plant: the measurement carries the spike, the true current does not
    plant, sim = F.faulted_plant(spike, P, SimSettings(progress=False))
    n = 120
    refs, w, segs = F.fault_profile(n * 1e-4, 1e-4, False, P, spike.currents)
    assert len(segs) == 1 and np.all(refs == F.SPIKE_CURRENT)
    res = closed_loop(plant, PIController(P), refs, w, sim)
    jump = np.linalg.norm(res.i_meas - res.i_true, axis=1)
    assert np.flatnonzero(jump > 1.0).tolist() == [50, 100]
    np.testing.assert_allclose(jump[[50, 100]], 1500.0, rtol=1e-12)
    with pytest.raises(ConfigError, match="spike_A"):
        F.Fault("x", "y", spike_A=-1.0)
    with pytest.raises(ConfigError, match="speed_events"):
        F.fault_profile(0.02, 1e-4, True, P, spike.currents)


def test_profile_segments_and_reachability() -> None:
    refs, w, segs = F.fault_profile(0.02, 1e-4, False, P)
    assert refs.shape == (200, 2) and w.shape == (200,)
    assert [s["k0"] for s in segs] == [0, 50, 100, 150] and segs[-1]["k1"] == 200
    for s in segs:
        np.testing.assert_array_equal(refs[s["k0"]:s["k1"]], np.tile(s["references_A"], (50, 1)))
        assert s["reachable"]
    np.testing.assert_allclose(w, P.rpm_to_omega_e(F.SPEED_RPM), rtol=1e-15)
    _, w2, _ = F.fault_profile(0.02, 1e-4, True, P)
    rpm = P.omega_e_to_rpm(w2)
    assert rpm[0] == pytest.approx(1500.0) and rpm[80] == pytest.approx(3000.0)
    assert rpm[-1] == pytest.approx(-500.0) and rpm.min() == pytest.approx(-1500.0)
    # with the supply halved, 3000 rpm at (-40, 200) A needs more voltage than the circle gives
    weak = PMSMParams(u_dc=0.5 * P.u_dc)
    assert not all(s["reachable"] for s in F.fault_profile(0.02, 1e-4, True, weak)[2])
    with pytest.raises(ConfigError, match="duration"):
        F.fault_profile(0.001, 1e-4, False, P)


def _result(i_true: np.ndarray, i_ref: np.ndarray, v_cmd: np.ndarray, status: list[str],
            u_max: float, error: str | None = None) -> ClosedLoopResult:
    n = len(status)
    return ClosedLoopResult(
        t=np.arange(n + 1) * 1e-4, i_meas=i_true, i_true=i_true, i_ref=i_ref, v_cmd=v_cmd,
        v_applied=v_cmd, omega_e=np.zeros(n), status=np.array(status),
        iterations=np.zeros(n, dtype=np.int64), compute_time_s=np.full(n, 1e-5),
        controller="x", settings=SimSettings(progress=False), u_max=u_max, i_max=400.0,
        error=error)


def test_evaluate_run_exact_numbers() -> None:
    n = 100
    ref = np.tile([0.0, 100.0], (n, 1))
    i_true = np.tile([0.0, 100.0], (n + 1, 1))
    i_true[:50, 1] = 0.0  # tracking error 100 A for the first half
    i_true[60, :] = (300.0, 400.0)  # one sample at 500 A
    v = np.zeros((n, 2))
    v[10] = (120.0, 0.0)  # inside the controllers' circle, outside a 100 V plant circle
    v[11] = (0.0, 100.0 + 1e-9)  # within the 1e-6 V tolerance
    status = ["ok"] * n
    status[5] = status[6] = "fallback"
    segs = [{"k0": 0, "k1": 50, "reachable": True}, {"k0": 50, "k1": 100, "reachable": True}]
    out = F.evaluate_run(_result(i_true, ref, v, status, 100.0), segs, controller_u_max=173.0)
    assert out["max_current_A"] == pytest.approx(500.0)
    assert out["voltage_violations"] == 1 and out["voltage_violations_own_limit"] == 0
    # rebuilt (no delay recorded: each command acted at once): v[10]; v[11] is on the circle
    # but for 1e-11 of its radius (within CLIP_RTOL)
    assert out["clipped_samples"] == 1
    assert out["fallbacks"] == 2 and out["current_violations"] == 1
    err_q = np.concatenate([np.full(50, 100.0), np.zeros(50)])
    err_q[60] = 300.0
    assert out["rmse_iq"] == pytest.approx(np.sqrt(np.mean(err_q**2)), rel=1e-12)
    # segment 1 ends 100 A off: not recovered; segment 2 is back on the reference
    assert [s["recovered"] for s in out["segments"]] == [False, True]
    assert out["segments"][0]["final_error_A"] == pytest.approx(100.0)
    assert out["recovered"] is False and out["segments_recovered"] == "1/2"
    # an unreachable segment is not held against the controller
    segs[0]["reachable"] = False
    assert F.evaluate_run(_result(i_true, ref, v, status, 100.0), segs, 173.0)["recovered"]
    # a run that a solver error ended has not recovered
    assert not F.evaluate_run(_result(i_true, ref, v, status, 100.0, "boom"), segs,
                              173.0)["recovered"]


def test_a_faulted_run_outside_its_models_data_is_reported() -> None:
    import dataclasses

    n = 100
    ref = np.tile([0.0, 100.0], (n, 1))
    i_true = np.tile([0.0, 100.0], (n + 1, 1))
    i_true[70:, 1] = 250.0  # the last 30 samples above the data's i_q
    base = _result(i_true, ref, np.zeros((n, 2)), ["ok"] * n, 170.0)
    assert F.evaluate_run(base, [], 173.0)["data_coverage"] is None  # no model card: no check
    region = {"i_d": [-50.0, 50.0], "i_q": [0.0, 200.0], "omega_e": [-1.0, 1.0]}
    res = dataclasses.replace(base, meta={"data_region": region})
    cov = F.evaluate_run(res, [], 173.0)["data_coverage"]
    assert cov["outside"] == 30 == cov["variables"]["i_q"]["above"]
    import importlib.util

    spec = importlib.util.spec_from_file_location("pmsm_faults", ROOT / "scenarios" /
                                                  "pmsm_faults.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    metrics = F.run_campaign(["pi"], ["none"], duration=0.02, progress=False)
    row = metrics["faults"]["none"]["pi"]
    assert row["data_coverage"] is None  # the PI has no model
    row["data_coverage"] = cov
    text = script.render_markdown(metrics)
    assert "## Runs outside the model's data" in text
    assert "- **pi** under `none`: 30 of 100 samples outside its model's data-covered" in text


def test_extra_delay_plant_shifts_the_command_by_one_sample() -> None:
    sim = SimSettings(ts=1e-4, delay_steps=1)
    plain = build_plant(PMSMTruth(P), sim)
    late, late_sim = F.faulted_plant(F.FAULTS["delay+1"], P, sim)
    assert late.delay_steps == 2 and late_sim.delay_steps == 2 and sim.delay_steps == 1
    assert late_sim.allow_timing_mismatch  # the controllers keep compensating one sample
    assert not F.faulted_plant(F.FAULTS["none"], P, sim)[1].allow_timing_mismatch
    assert F.faulted_plant(F.FAULTS["none"], P, sim)[0].delay_steps == 1
    cmds = [np.array([float(k), 2.0 * k]) for k in range(1, 6)]
    plain.reset()
    late.reset()
    applied_plain, applied_late = [], []
    for c in cmds:
        plain.step(c, 100.0)
        late.step(c, 100.0)
        applied_plain.append(plain.last_applied_voltage)
        applied_late.append(late.last_applied_voltage)
    # plain: 0, c1, c2, ...; one more sample: 0, 0, c1, c2, ...
    np.testing.assert_array_equal(applied_late[2:], applied_plain[1:-1])
    np.testing.assert_array_equal(applied_late[:2], np.zeros((2, 2)))


def test_failure_burst_forces_fallbacks_at_the_given_samples() -> None:
    inner = NMPC(to_casadi(PMSMNominal(P)), NMPCSettings(horizon=5, solver="sqpmethod"),
                 P.u_max, P.i_max)
    ctrl = F.FailureBurst(inner, starts=[10, 30], length=3)
    n = 45
    res = closed_loop(PMSMTruth(P), ctrl, np.tile([-20.0, 60.0], (n, 1)), np.full(n, 300.0),
                      SimSettings(progress=False))
    fb = np.flatnonzero(res.status == "fallback").tolist()
    assert fb == [10, 11, 12, 30, 31, 32]
    # the PI has no solver: the wrapper leaves it alone
    pi = F.FailureBurst(PIController(P), starts=[1], length=3)
    res = closed_loop(PMSMTruth(P), pi, np.zeros((5, 2)), np.zeros(5),
                      SimSettings(progress=False))
    assert set(res.status) == {"ok"}


@pytest.fixture(scope="module")
def campaign(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("faults")
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), "--controllers", "pi,nominal-nmpc", "--faults",
         "rs+20,solver-burst", "--duration", "0.02", "--out", str(out), "--quiet"],
        capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return out


@pytest.mark.slow
def test_campaign_schema_and_numbers(campaign: Path) -> None:
    m = json.loads((campaign / "metrics.json").read_text())
    assert set(m["faults"]) == {"rs+20", "solver-burst"}
    for fault, per in m["faults"].items():
        assert set(per) == {"pi", "nominal-nmpc"}, fault
        for ctrl, r in per.items():
            for k in KEYS:
                assert k in r, (fault, ctrl, k)
            assert isinstance(r["recovered"], bool)
            assert r["n_steps"] == 200 and r["error"] is None
            assert 0.0 < r["max_current_A"] < P.i_max
            assert r["rmse_iq"] > 0.0
            assert r["voltage_violations"] == 0  # the plant's circle is the controllers' here
    burst = m["faults"]["solver-burst"]
    starts = m["fault_info"]["solver-burst"]["burst_starts"]
    assert len(starts) == 3 and m["fault_info"]["solver-burst"]["burst_length"] == 3
    assert burst["nominal-nmpc"]["fallbacks"] >= 9  # 3 bursts x 3 forced failures
    assert burst["nominal-nmpc"]["recovered"] is True
    assert burst["pi"]["fallbacks"] == 0 and burst["pi"]["applicable"] is False
    assert m["faults"]["rs+20"]["nominal-nmpc"]["fallbacks"] == 0
    assert m["fault_info"]["rs+20"]["plant_params"]["r_s"] == pytest.approx(1.2 * P.r_s)
    report = (campaign / "report.md").read_text()
    for fault in ("rs+20", "solver-burst"):
        assert f"| {fault} | nominal-nmpc |" in report and f"| {fault} | pi |" in report
    row = next(line for line in report.splitlines()
               if line.startswith("| solver-burst | nominal-nmpc |"))
    assert row.rstrip(" |").endswith(str(burst["nominal-nmpc"]["fallbacks"]))


def _render(metrics: dict, out: Path) -> str:
    """``report.md`` of ``metrics`` through the script's own ``--render-only``."""
    from icndm_mpc._core.io import write_json

    write_json(out / "metrics.json", metrics)
    proc = subprocess.run([sys.executable, str(SCRIPT), "--render-only", "--out", str(out)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return (out / "report.md").read_text()


def _spike_campaign() -> dict:
    """A PI-only campaign of spike and sag merged into one of ``none``, checked on the way."""
    new = F.run_campaign(["pi"], ["spike", "udc-20"], duration=0.02, progress=False)
    for fname in ("spike", "udc-20"):
        row = new["faults"][fname]["pi"]
        for k in (*KEYS, "clipped_samples", "voltage_violations_own_limit", "plant_u_max_V",
                  "segments", "n_steps", "error"):
            assert k in row, (fname, k)
        assert row["n_steps"] == 200 and row["error"] is None
        assert row["voltage_violations"] == 0  # the PI limits to the measured circle
    spike = new["faults"]["spike"]["pi"]
    assert len(spike["segments"]) == 1 and spike["max_current_A"] < 200.0
    assert new["fault_info"]["spike"]["spike_A"] == 1500.0
    assert new["fault_info"]["spike"]["segments"][0]["references_A"] == list(F.SPIKE_CURRENT)
    assert new["fault_info"]["udc-20"]["u_dc_V"] == [P.u_dc, 0.8 * P.u_dc]
    assert new["faults"]["udc-20"]["pi"]["plant_u_max_V"] == pytest.approx(0.8 * P.u_max)
    assert "clipped_samples" in new["config"]["definitions"]
    # merging into a campaign without the spike adds it, keeps the rest
    old = F.run_campaign(["pi"], ["none"], duration=0.02, progress=False)
    old["faults"]["none"]["pi"].pop("clipped_samples")  # a row written before the column
    merged = F.merge_campaigns(old, new)
    assert set(merged["faults"]) == {"none", "spike", "udc-20"}
    assert set(merged["fault_info"]) == {"none", "spike", "udc-20"}
    with pytest.raises(ConfigError, match="same duration and seed"):
        F.merge_campaigns(F.run_campaign(["pi"], ["none"], duration=0.03, progress=False), new)
    return merged


def test_spike_and_sag_rows_schema_and_merge() -> None:
    _spike_campaign()


@pytest.mark.slow
def test_spike_row_in_the_report(tmp_path: Path) -> None:
    merged = _spike_campaign()
    spike = merged["faults"]["spike"]["pi"]
    report = _render(merged, tmp_path)
    row = next(r for r in report.splitlines() if r.startswith("| spike | pi |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert len(cells) == 11 and cells[4] == str(spike["clipped_samples"])
    assert cells[2] == f"{spike['max_current_A']:.1f}"
    none_row = next(r for r in report.splitlines() if r.startswith("| none | pi |"))
    assert [c.strip() for c in none_row.strip("|").split("|")][4] == "-"
