"""Tracking, step, limit and timing metrics against hand-computable signals."""

from __future__ import annotations

import math

import numpy as np
import pytest

from icndm_mpc._core.errors import ConfigError, ShapeError
from icndm_mpc.closedloop.metrics import (
    current_violations,
    detect_steps,
    excess_over,
    limit_violations,
    reference_holds,
    steady_state,
    step_metrics,
    summarize,
    timing_stats,
    tracking_rmse,
)
from icndm_mpc.closedloop.sim import ClosedLoopResult, SimSettings
from icndm_mpc.training.evaluation import normalized_mse

TS = 1e-4


def _first_order(n: int, k0: int, tau: float, r0: float, r1: float) -> tuple[np.ndarray, ...]:
    k = np.arange(n)
    ref = np.where(k >= k0, r1, r0)
    y = np.where(k >= k0, r1 + (r0 - r1) * np.exp(-(k - k0) * TS / tau), r0)
    return ref, y


def test_normalized_mse_kept() -> None:
    assert normalized_mse(np.ones((3, 2)), np.zeros((3, 2)), np.zeros(2), np.full(2, 2.0)) == 0.25


def test_first_order_step_settling_and_no_overshoot() -> None:
    tau = 1e-3
    ref, y = _first_order(400, 50, tau, 10.0, 60.0)
    (s,) = step_metrics(ref, y, TS, band=0.02)
    assert (s.index, s.size, s.segment_end) == (50, 50.0, 400)
    assert s.overshoot_pct == 0.0
    # |e| = 50 exp(-k ts / tau) <= 1 first at k = ceil(tau ln 50 / ts) = 40 (39.12 -> 40).
    assert s.settling_time_s == pytest.approx(math.ceil(tau * math.log(50.0) / TS) * TS)
    (s5,) = step_metrics(ref, y, TS, band=0.05)  # ln 20 = 2.996 -> 30 samples
    assert s5.settling_time_s == pytest.approx(30 * TS)


def test_second_order_step_known_overshoot() -> None:
    zeta, wn = 0.3, 2000.0
    wd = wn * math.sqrt(1.0 - zeta**2)
    ts = (math.pi / wd) / 100.0  # the peak t_p = pi / wd falls on sample 100 after the step
    k = np.arange(2000)
    t = (k - 20) * ts
    ref = np.where(k >= 20, -5.0, 0.0)  # a negative step: overshoot is below the reference
    resp = 1.0 - np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / math.sqrt(1 - zeta**2)
                                             * np.sin(wd * t))
    y = np.where(k >= 20, -5.0 * resp, 0.0)
    (s,) = step_metrics(ref, y, ts)
    assert s.size == -5.0
    assert s.overshoot_pct == pytest.approx(100.0 * math.exp(-zeta * math.pi
                                                             / math.sqrt(1 - zeta**2)), rel=1e-9)
    # Envelope criterion bounds the 2 % settling time: exp(-zeta wn t) / sqrt(1 - zeta^2) = 0.02.
    bound = -math.log(0.02 * math.sqrt(1 - zeta**2)) / (zeta * wn)
    assert 100 * ts < s.settling_time_s <= bound + ts  # after the 37 % peak, within the bound


def test_multiple_steps_and_unsettled_segment() -> None:
    ref = np.zeros(300)
    ref[100:200], ref[200:] = 4.0, 1.0
    y = ref.copy()
    y[100:110] = np.linspace(0.0, 4.0, 10)  # reaches the band on sample 109
    y[200:] = 3.0  # never follows the last step
    assert detect_steps(ref).tolist() == [100, 200]
    first, last = step_metrics(ref, y, TS)
    assert first.size == 4.0 and first.overshoot_pct == 0.0
    assert first.settling_time_s == pytest.approx(9 * TS)
    assert last.size == -3.0 and math.isnan(last.settling_time_s)
    assert last.overshoot_pct == 0.0  # the error is on the side of the old value


def test_step_at_sample_zero_from_initial_output_and_ramps_ignored() -> None:
    ref = np.full(100, 2.0)
    y = 2.0 - 2.0 * 0.5 ** np.arange(100)
    (s,) = step_metrics(ref, y, TS, initial=0.0)
    assert (s.index, s.size) == (0, 2.0)
    # 2 * 0.5^k <= 0.04 first at k = 6 (0.03125).
    assert s.settling_time_s == pytest.approx(6 * TS)
    ramp = np.linspace(0.0, 100.0, 1000)
    assert detect_steps(ramp).size == 0
    assert detect_steps(np.zeros(10)).size == 0


def test_tracking_rmse_arrays_and_window() -> None:
    ref = np.zeros((100, 2))
    y = np.zeros((100, 2))
    y[:, 0] = 3.0
    y[50:, 1] = 4.0
    assert np.allclose(tracking_rmse(ref, y), [3.0, math.sqrt(8.0)])
    assert np.allclose(tracking_rmse(ref, y, window=(50 * TS, 1.0), ts=TS), [3.0, 4.0])
    with pytest.raises(ConfigError, match="ts"):
        tracking_rmse(ref, y, window=(0.0, 1.0))
    with pytest.raises(ShapeError):
        tracking_rmse(ref, y[:, :1])


def test_limit_violations_on_the_boundary() -> None:
    u = 10.0
    v = np.array([[6.0, 8.0], [10.0, 0.0], [0.0, -10.0 - 1e-3], [7.1, 7.1], [1.0, 1.0]])
    # |v| = 10 exactly is allowed; 10.001 and 10.041 are not.
    assert limit_violations(v, u) == 2
    assert limit_violations(v, u, tol=0.01) == 1
    assert current_violations(np.array([[400.0, 0.0], [300.0, 300.0]]), 400.0) == 1


def test_timing_stats_against_numpy() -> None:
    t = np.arange(1.0, 101.0) * 1e-6
    st = timing_stats(t)
    assert st["median"] == pytest.approx(50.5e-6)
    assert st["p90"] == pytest.approx(90.1e-6)
    assert st["p99"] == pytest.approx(99.01e-6)
    assert st["max"] == pytest.approx(100e-6)
    with pytest.raises(ShapeError):
        timing_stats([])


def test_summarize_hand_built_result() -> None:
    n = 400
    ref_q, y_q = _first_order(n + 1, 100, 1e-3, 0.0, 50.0)
    i_true = np.stack([np.zeros(n + 1), y_q], axis=1)
    i_true[250, 0] = 500.0  # one sample above i_max = 400 A
    v = np.zeros((n, 2))
    v[:, 1] = 100.0
    v[7] = (200.0, 0.0)  # one command outside u_max = 173.2 V
    status = np.array(["ok"] * n, dtype="<U8")
    status[[3, 9, 11]] = "fallback"
    res = ClosedLoopResult(
        t=np.arange(n + 1) * TS, i_meas=i_true, i_true=i_true,
        i_ref=np.stack([np.zeros(n), ref_q[:n]], axis=1), v_cmd=v, v_applied=v,
        omega_e=np.zeros(n), status=status, iterations=np.ones(n, dtype=int),
        compute_time_s=np.arange(1.0, n + 1.0) * 1e-6, controller="hand",
        settings=SimSettings(progress=False), u_max=300.0 / math.sqrt(3.0), i_max=400.0,
    )
    m = summarize(res)
    err_q = y_q[:n] - ref_q[:n]
    assert m["rmse_iq"] == pytest.approx(math.sqrt(np.mean(err_q**2)))
    assert m["rmse_id"] == pytest.approx(500.0 / math.sqrt(n))
    err = res.i_true[:n] - res.i_ref[:n]
    assert m["rmse_i"] == pytest.approx(math.sqrt(np.mean(np.sum(err**2, axis=1))))
    assert m["overshoot_iq_pct"] == 0.0 and m["steps_iq"] == 1
    assert m["settling_time_iq_s"] == pytest.approx(40 * TS)
    assert m["voltage_violations"] == 1 and m["current_violations"] == 1
    assert m["fallbacks"] == 3 and m["n_steps"] == n
    assert m["step_time_median_s"] == pytest.approx(np.median(res.compute_time_s))
    assert m["step_time_p99_s"] == pytest.approx(np.percentile(res.compute_time_s, 99))
    for key in ("rmse_id", "rmse_iq", "overshoot_id_pct", "overshoot_iq_pct",
                "settling_time_id_s", "settling_time_iq_s", "voltage_violations",
                "current_violations", "step_time_median_s", "step_time_p99_s", "fallbacks"):
        assert key in m
    # A stricter limit passed explicitly counts more violations.
    assert summarize(res, u_max=99.0)["voltage_violations"] == n


def _result(ref: np.ndarray, y: np.ndarray) -> ClosedLoopResult:
    n = ref.shape[0]
    y_full = np.vstack([y, y[-1:]])
    return ClosedLoopResult(
        t=np.arange(n + 1) * TS, i_meas=y_full, i_true=y_full, i_ref=ref,
        v_cmd=np.zeros((n, 2)), v_applied=np.zeros((n, 2)), omega_e=np.zeros(n),
        status=np.array(["ok"] * n, dtype="<U8"), iterations=np.zeros(n, dtype=int),
        compute_time_s=np.full(n, 1e-6), controller="hand", settings=SimSettings(progress=False),
        u_max=100.0, i_max=400.0,
    )


def test_reference_holds_split_where_any_axis_changes() -> None:
    ref = np.zeros((10, 2))
    ref[4:, 0] = 1.0
    ref[7:, 1] = 2.0
    assert reference_holds(ref) == [(0, 4), (4, 7), (7, 10)]
    assert reference_holds(np.zeros((0, 2))) == []


def test_steady_state_limit_cycle_and_offset_known_values() -> None:
    # Two holds of 100 samples: the first settles on a +-30 A square wave on i_q (a limit
    # cycle, peak-to-peak 60 A, zero mean), the second on an offset of (3, 4) A (|mean| 5 A).
    ref = np.zeros((200, 2))
    ref[100:] = (-40.0, 250.0)
    y = ref.copy()
    y[:50, 1] = 80.0  # transient in the first half of the hold: not counted
    y[50:100, 1] = np.where(np.arange(50) % 2 == 0, 30.0, -30.0)
    y[100:150] = 0.0  # transient
    y[150:] = ref[150:] + (3.0, 4.0)
    ss = steady_state(_result(ref, y))
    assert ss["ss_holds"] == 2
    assert ss["ss_p2p_a"] == pytest.approx(60.0)
    assert ss["ss_offset_a"] == pytest.approx(5.0)
    # Only the first hold in the window; with tail 1 its transient counts as well.
    first = steady_state(_result(ref, y), window=(0.0, 100 * TS))
    assert (first["ss_p2p_a"], first["ss_offset_a"]) == (pytest.approx(60.0), 0.0)
    assert steady_state(_result(ref, y), window=(0.0, 100 * TS), tail=1.0)["ss_p2p_a"] == \
        pytest.approx(110.0)
    # Holds too short for min_samples count as none.
    none = steady_state(_result(ref, y), min_samples=60)
    assert none == {"ss_p2p_a": None, "ss_offset_a": None, "ss_holds": 0}
    with pytest.raises(ConfigError, match="tail"):
        steady_state(_result(ref, y), tail=1.5)


def test_excess_over_reference() -> None:
    vals = {"a": {"r": 5.0}, "oracle": {"r": 3.5}, "b": {"r": None}}
    assert excess_over(vals, "oracle", "r") == {"a": 1.5, "oracle": 0.0, "b": None}
    assert excess_over(vals, "missing", "r") == {"a": None, "oracle": None, "b": None}


def _fake(i_true, i_ref, omega, ts=1e-4):
    from types import SimpleNamespace

    return SimpleNamespace(i_true=i_true, i_ref=i_ref, omega_e=omega, n_steps=len(i_ref),
                           settings=SimpleNamespace(ts=ts))


def test_sixth_harmonic_reads_the_amplitude_of_a_synthetic_ripple():
    from icndm_mpc.closedloop.metrics import sixth_harmonic

    n, ts, w = 600, 1e-4, 157.0
    theta = np.arange(n) * w * ts
    ref = np.tile([-50.0, 80.0], (n, 1))
    err = np.stack([1.5 * np.cos(6 * theta + 0.3), 2.0 * np.sin(6 * theta) + 0.4], axis=1)
    i_true = np.vstack([ref[:1], ref + err])
    amp = sixth_harmonic(_fake(i_true, ref, np.full(n, w)), (100, 600))
    assert amp == pytest.approx(math.hypot(1.5, 2.0), rel=1e-9)
    assert sixth_harmonic(_fake(i_true, ref, np.full(n, w)), (100, 105)) is None


def test_torque_errors_compare_the_plants_torque_with_the_request():
    from icndm_mpc.closedloop.metrics import torque_errors
    from icndm_mpc.plants.pmsm import PMSMParams, electromagnetic_torque

    p = PMSMParams()
    i = np.array([-60.0, 120.0])
    tau = float(electromagnetic_torque(i[0], i[1], p))
    n = 100
    ref = np.tile(i, (n, 1))
    res = _fake(np.vstack([ref[:1], ref]), ref, np.zeros(n))
    seg = {"name": "s", "k0": 0, "k1": n, "torque_Nm": [tau, tau + 10.0],
           "references_A": [list(i), list(i)], "reachable": True}
    rows = torque_errors(res, [seg], p, rated=100.0)
    assert [r["error_pct_rated"] for r in rows] == [pytest.approx(0.0, abs=1e-9),
                                                   pytest.approx(-10.0)]
