"""The plant interface of the closed loop: the docs example, the timing check against the plant,
the measured DC link handed to the controllers, violations and clipped samples counted."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from conftest import ROOT

from icndm_mpc._core.errors import ConfigError
from icndm_mpc._core.resources import RESOURCES
from icndm_mpc.closedloop.metrics import summarize
from icndm_mpc.closedloop.result import ClosedLoopResult
from icndm_mpc.closedloop.sim import SimSettings, closed_loop
from icndm_mpc.control.base import Action, Controller
from icndm_mpc.control.pi import PIController
from icndm_mpc.control.settings import PISettings
from icndm_mpc.plants.motor import load_motor
from icndm_mpc.plants.pmsm import PMSMNominal, PMSMParams, PMSMPlant
from icndm_mpc.plants.protocol import PLANT_MEMBERS, Plant, check_timing

P = PMSMParams()
QUIET = SimSettings(progress=False)


def _doc_blocks() -> list[str]:
    text = (ROOT / "docs" / "plants.md").read_text()
    return re.findall(r"```python\n(.*?)```", text, flags=re.S)


class _Const(Controller):
    """A constant command that ignores the context; states ts and delay_steps."""

    name = "const"

    def __init__(self, v, ts=1e-4, delay_steps=1) -> None:
        self.v, self.ts, self.delay_steps = np.asarray(v, float), ts, delay_steps
        self.contexts: list = []

    def reset(self) -> None:
        self.contexts = []

    def step(self, measurement, reference, exogenous, context=None) -> Action:
        self.contexts.append(context)
        return Action(u=self.v.copy())


def test_docs_example_plant_runs_through_closed_loop() -> None:
    blocks = _doc_blocks()
    assert len(blocks) == 2
    ns: dict = {}
    exec(blocks[0], ns)  # noqa: S102 - the documented example, run as a user would
    exec(blocks[1], ns)  # noqa: S102
    res, plant = ns["res"], ns["plant"]
    assert isinstance(plant, Plant) and res.n_steps == 400 and res.completed
    # the PI tracks the reference on the example plant (first-order lag, 2000 rad/s)
    np.testing.assert_allclose(res.i_true[-1], [-5.0, 20.0], atol=1e-3)
    # steady state of ell di/dt = v - r i: v = r i
    np.testing.assert_allclose(res.v_applied[-1], 0.5 * np.array([-5.0, 20.0]), atol=1e-3)
    assert res.meta["timing"]["mismatch"] == [] and res.meta["context_passed"]
    assert (res.settings.ts, res.settings.delay_steps) == (1e-4, 1)
    np.testing.assert_allclose(res.u_limit, 48.0 / math.sqrt(3.0), rtol=1e-15)
    # the documented error: a PI designed without the delay on the delayed plant
    pi0 = ns["PIController"](ns["params"], ns["PISettings"](ts=1e-4, delay_steps=0))
    with pytest.raises(ConfigError, match=r"assumes delay_steps = 0.*delay_steps = 1"):
        closed_loop(ns["RLPlant"](), pi0, ns["ref"], np.zeros(400), QUIET)


def test_timing_mismatch_names_both_values() -> None:
    ref, w = np.zeros((20, 2)), np.zeros(20)
    plant = PMSMPlant(PMSMNominal(P), ts=1e-4, delay_steps=1)
    with pytest.raises(ConfigError, match=r"delay_steps = 0.*delay_steps = 1"):
        closed_loop(plant, PIController(P, PISettings(delay_steps=0)), ref, w, QUIET)
    with pytest.raises(ConfigError, match=r"ts = 5e-05 s.*ts = 0\.0001 s"):
        closed_loop(plant, PIController(P, PISettings(ts=5e-5)), ref, w, QUIET)
    both = PIController(P, PISettings(ts=5e-5, delay_steps=2))
    with pytest.raises(ConfigError) as info:
        closed_loop(plant, both, ref, w, QUIET)
    msg = str(info.value)
    assert "5e-05" in msg and "0.0001" in msg and "delay_steps = 2" in msg \
        and "delay_steps = 1" in msg and "allow_timing_mismatch" in msg
    # the override runs it and records the mismatch
    res = closed_loop(plant, PIController(P, PISettings(delay_steps=0)), ref, w,
                      SimSettings(progress=False, allow_timing_mismatch=True))
    t = res.meta["timing"]
    assert t["mismatch"] == ["delay_steps"] and t["allowed"]
    assert (t["plant_delay_steps"], t["controller_delay_steps"]) == (1, 0)
    # the check itself, without a run
    assert check_timing(plant, PIController(P))["mismatch"] == []


def test_settings_take_the_plants_timing_or_check_it() -> None:
    ref, w = np.zeros((10, 2)), np.zeros(10)
    plant = PMSMPlant(PMSMNominal(P), ts=2e-4, delay_steps=0)
    pi = PIController(P, PISettings(ts=2e-4, delay_steps=0))
    res = closed_loop(plant, pi, ref, w, QUIET)  # None: the plant's
    assert (res.settings.ts, res.settings.delay_steps) == (2e-4, 0)
    assert res.t[-1] == pytest.approx(10 * 2e-4)
    with pytest.raises(ConfigError, match=r"plant.ts = 0.0002.*SimSettings.ts = 0.0001"):
        closed_loop(plant, pi, ref, w, SimSettings(progress=False, ts=1e-4))
    # a motor file declares them: a plant built from a Motor takes its [drive] table
    motor = load_motor()
    res = closed_loop(motor, PIController(motor.params), ref, w, QUIET)
    assert (res.settings.ts, res.settings.delay_steps) == (motor.ts, motor.delay_steps)


def test_plant_without_a_protocol_member_is_named() -> None:
    class Half:
        ts, delay_steps, u_max, i_max = 1e-4, 1, 100.0, 50.0

        def reset(self, i0=(0.0, 0.0), seed=None):
            return np.zeros(2)

        def step(self, v, w):
            return np.zeros(2)

    with pytest.raises(ConfigError, match=r"lacks \['i_true', 'last_applied_voltage', "
                                          r"'u_dc_measured', 'clipped'\]"):
        closed_loop(Half(), PIController(P), np.zeros((5, 2)), np.zeros(5), QUIET)
    assert set(PLANT_MEMBERS) >= {"u_dc_measured", "clipped", "ts", "delay_steps"}


def _sag(k_sag: int, low: float):
    return lambda k: P.u_dc if k < k_sag else low


def test_dc_link_schedule_reaches_the_pi_and_is_counted() -> None:
    n, k_sag, low = 200, 60, 0.6 * P.u_dc
    ref = np.tile([-40.0, 200.0], (n, 1))  # at 3000 rpm this needs more than the sagged circle
    w = np.full(n, P.rpm_to_omega_e(3000.0))
    plant = PMSMPlant(PMSMNominal(P), delay_steps=1, u_dc=_sag(k_sag, low))
    res = closed_loop(plant, PIController(P), ref, w, QUIET)
    want = np.where(np.arange(n) < k_sag, P.u_max, low / math.sqrt(3.0))
    np.testing.assert_allclose(res.u_limit, want, rtol=1e-15)
    norm = np.linalg.norm(res.v_cmd, axis=1)
    assert np.all(norm <= res.u_limit * (1 + 1e-12))  # the PI limits to the measured circle
    assert np.any(norm[k_sag:] >= res.u_limit[k_sag:] * (1 - 1e-9))  # and the limit binds
    assert np.any(norm[:k_sag] > low / math.sqrt(3.0))  # above the sagged circle before it
    m = summarize(res)
    assert m["voltage_violations"] == 0
    # the commands given at the nominal circle just before the sag act after it: clipped
    assert m["clipped_samples"] == int(np.count_nonzero(res.clipped)) >= 1
    assert res.clipped[k_sag] and not res.clipped[: k_sag].any()
    # without the context a controller does not see the sag: every command above the sagged
    # circle after the sag is a violation, and each is clipped one sample later
    v = np.array([0.0, 0.7 * P.u_max])
    res = closed_loop(PMSMPlant(PMSMNominal(P), delay_steps=1, u_dc=_sag(k_sag, low)),
                      _Const(v), ref, w, QUIET)
    m = summarize(res)
    assert m["voltage_violations"] == n - k_sag
    assert m["clipped_samples"] == n - k_sag and res.clipped[k_sag:].all()
    assert summarize(res, u_max=P.u_max)["voltage_violations"] == 0  # the nominal circle


def test_context_carries_the_limit_and_the_applied_voltage() -> None:
    n = 6
    ctrl = _Const([10.0, 20.0])
    res = closed_loop(PMSMPlant(PMSMNominal(P), delay_steps=1, u_dc=lambda k: 100.0 + k),
                      ctrl, np.zeros((n, 2)), np.zeros(n), QUIET)
    assert [c.u_max for c in ctrl.contexts] == pytest.approx(
        [(100.0 + k) / math.sqrt(3.0) for k in range(n)], rel=1e-15)
    applied = np.array([c.applied for c in ctrl.contexts])
    np.testing.assert_array_equal(applied[0], [0.0, 0.0])
    np.testing.assert_array_equal(applied[1:], res.v_applied[:-1])
    np.testing.assert_array_equal(res.v_applied[1:], np.tile([10.0, 20.0], (n - 1, 1)))


def test_clipped_samples_follow_the_delay() -> None:
    n = 12

    class Seq(_Const):
        def step(self, measurement, reference, exogenous, context=None) -> Action:
            k = len(self.contexts)
            self.contexts.append(context)
            big = k in (3, 4, 9)
            return Action(u=np.array([0.0, 1.5 * P.u_max if big else 10.0]))

    for delay in (0, 1, 2):
        res = closed_loop(PMSMPlant(PMSMNominal(P), delay_steps=delay),
                          Seq(0.0, delay_steps=delay), np.zeros((n, 2)), np.zeros(n), QUIET)
        assert np.flatnonzero(res.clipped).tolist() == [3 + delay, 4 + delay, 9 + delay][
            : 3 if 9 + delay < n else 2]
        assert summarize(res)["voltage_violations"] == 3
        np.testing.assert_allclose(np.linalg.norm(res.v_applied[res.clipped], axis=1), P.u_max,
                                   rtol=1e-12)


def test_results_keep_the_limit_arrays_and_old_files_rebuild_them(tmp_path) -> None:
    n = 10
    res = closed_loop(PMSMPlant(PMSMNominal(P), delay_steps=1, u_dc=_sag(4, 150.0)),
                      _Const([0.0, 120.0]), np.zeros((n, 2)), np.zeros(n), QUIET)
    res.save(tmp_path / "r")
    back = ClosedLoopResult.load(tmp_path / "r")
    np.testing.assert_array_equal(back.u_limit, res.u_limit)
    np.testing.assert_array_equal(back.clipped, res.clipped)
    assert summarize(back) == summarize(res)
    # a file written before u_limit / clipped: the nominal circle, clipping rebuilt from v_cmd
    with np.load(tmp_path / "r.npz") as data:
        old = {k: data[k] for k in data.files if k not in ("u_limit", "clipped")}
    np.savez(tmp_path / "old.npz", **old)
    (tmp_path / "old.json").write_text((tmp_path / "r.json").read_text())
    back = ClosedLoopResult.load(tmp_path / "old")
    np.testing.assert_array_equal(back.u_limit, np.full(n, P.u_max))
    assert not back.clipped.any()  # 120 V is inside the nominal 173 V circle


def test_pi_rejects_a_bad_context_limit() -> None:
    from icndm_mpc.control.base import SampleContext

    pi = PIController(P)
    for bad in (0.0, -1.0, math.nan):
        with pytest.raises(ConfigError, match="context.u_max"):
            pi.step(np.zeros(2), np.zeros(2), np.zeros(1), SampleContext(u_max=bad))
    a = pi.step(np.zeros(2), np.array([0.0, 400.0]), np.zeros(1), SampleContext(u_max=10.0))
    assert np.linalg.norm(a.u) == pytest.approx(10.0) and a.info["u_max"] == 10.0


def test_shipped_mpc_settings_on_a_plant_without_the_delay_are_refused() -> None:
    from icndm_mpc.control.base import load_settings
    from icndm_mpc.control.mpc import NMPC
    from icndm_mpc.control.settings import NMPCSettings
    from icndm_mpc.export import to_casadi

    s = load_settings(NMPCSettings, RESOURCES / "controllers" / "nmpc.toml")
    assert s.delay_compensation  # the shipped file compensates one sample
    ctrl = NMPC(to_casadi(PMSMNominal(P)), s, P.u_max, P.i_max)
    assert (ctrl.ts, ctrl.delay_steps) == (1e-4, 1)
    with pytest.raises(ConfigError, match=r"nmpc assumes delay_steps = 1, the plant delays by "
                                          r"delay_steps = 0"):
        closed_loop(PMSMPlant(PMSMNominal(P), delay_steps=0), ctrl, np.zeros((5, 2)),
                    np.zeros(5), QUIET)
