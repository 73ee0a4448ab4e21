"""Faults that end cleanly, in the Python RTI and the compiled step alike: the applied voltage
and the reference screened, the output inside the controller's circle, a failed QP that
restarts the solver and the estimate, ``info`` written on every return, a speed re-anchoring
that restarts the estimate, and a short fuzz after whose every burst the step is ok again
within 10 clean samples, without a reset."""

from __future__ import annotations

import ctypes
import dataclasses
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import shared_codegen

from icndm_mpc._core.errors import SolverError
from icndm_mpc.campaigns.fault_ending import fuzz, recovery_summary
from icndm_mpc.control.base import SampleContext
from icndm_mpc.control.compiled import CompiledRTIController
from icndm_mpc.control.compiled.abi import CODES
from icndm_mpc.control.inject import fail_next_solves
from icndm_mpc.control.plausibility import APPLIED_RANGE, REFERENCE_RANGE
from icndm_mpc.control.rti import RTIController
from icndm_mpc.control.settings import RTISettings
from icndm_mpc.plants.pmsm import PMSMNominal, PMSMPlant, PMSMTruth

NOMINAL = PMSMNominal()
U_MAX, I_MAX = NOMINAL.u_max, NOMINAL.i_max
W_1500 = 1500 / 60 * 2 * np.pi * NOMINAL.motor_params.p
W_MAX = NOMINAL.motor_params.omega_e_max
TIGHT = {"osqp_eps_abs": 1e-9, "osqp_eps_rel": 1e-9, "osqp_max_iter": 100000}

pytestmark = [pytest.mark.skipif(shutil.which("gcc") is None, reason="needs a C compiler"),
              pytest.mark.usefixtures("quiet_runtime")]


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return shared_codegen(tmp_path_factory)


def pair(model, cache, **kw):
    """The Python RTI and the compiled one (sparse: the same QP iterates), same settings."""
    s = RTISettings(codegen_dir=cache, horizon=5, estimator_voltage="applied",
                    speed_max=W_MAX, **{**TIGHT, **kw})
    return (RTIController(model, dataclasses.replace(s, linearization="casadi"), U_MAX, I_MAX),
            CompiledRTIController(model, s, U_MAX, I_MAX, form="sparse"))


def loop(ctrl, T, refs=None, speed=None, fault=None, inject=None):
    """Closed loop on the truth plant reporting its applied voltage; ``fault(k, y, ref, w,
    ctx)`` may change one sample's arguments, ``inject(ctrl, k)`` arm a failure."""
    plant = PMSMPlant(PMSMTruth(), delay_steps=1, noise_std=0.3, seed=3)
    y = plant.reset()
    ctrl.reset()
    refs = np.tile([-40.0, 150.0], (T, 1)) if refs is None else refs
    speed = np.full(T, W_1500) if speed is None else speed
    acts = []
    for k in range(T):
        args = (y, refs[k], np.array([speed[k]]),
                SampleContext(applied=plant.last_applied_voltage))
        if fault is not None:
            args = fault(k, *args)
        if inject is not None:
            inject(ctrl, k)
        a = ctrl.step(*args)
        y = plant.step(a.u, W_1500)
        acts.append(a)
    return acts, np.array([a.u for a in acts])


def test_the_screens_constants_reach_the_header(nominal_model, cache):
    pair(nominal_model, cache)
    heads = [p.read_text() for p in Path(cache).glob("*/icndm_rti.h")]
    assert heads
    for head in heads:
        assert f"#define ICNDM_RTI_APPLIED_RANGE {float(APPLIED_RANGE)!r}" in head
        assert f"#define ICNDM_RTI_REFERENCE_RANGE {float(REFERENCE_RANGE)!r}" in head


def test_an_applied_voltage_out_of_range_is_ignored(nominal_model, cache):
    # one reported applied voltage of 1 kV or 1 MV: the step uses the command as issued and
    # keeps the sample out of the estimate, in Python and in C (the same loop to 1e-6 A)
    def bad(k, y, ref, w, ctx):
        if k in (40, 41, 80):
            return y, ref, w, SampleContext(applied=np.array([1e3 if k < 80 else 1e6, 0.0]))
        return y, ref, w, ctx

    out = {}
    for ctrl in pair(nominal_model, cache):
        acts, us = loop(ctrl, 120, fault=bad)
        flags = [k for k, a in enumerate(acts) if a.info["applied_implausible"]]
        assert flags == [40, 41, 80]
        # the estimate is not moved by the flagged samples (held over them)
        for k in (40, 41, 80):
            np.testing.assert_array_equal(acts[k].info["disturbance"],
                                          acts[k - 1].info["disturbance"] if k != 41 else
                                          acts[39].info["disturbance"])
        assert all(a.status == "ok" for a in acts)
        out[type(ctrl).__name__] = us
    u_py, u_c = out.values()
    assert np.abs(u_py - u_c).max() < 1e-6


def test_the_commands_never_leave_the_controllers_circle(nominal_model, cache):
    # a reported limit of 1 MV with an unreachable reference: the commands stay on the
    # controller's own circle (the compiled U_MAX), in Python and in C
    refs = np.tile([0.0, 1.9 * I_MAX], (30, 1))
    for ctrl in pair(nominal_model, cache):
        ctrl.reset()
        y = np.zeros(2)
        norms = []
        for k in range(30):
            a = ctrl.step(y, refs[k], np.array([2 * W_1500]), SampleContext(u_max=1e6))
            norms.append(np.hypot(*a.u))
        assert max(norms) <= U_MAX * (1 + 1e-9)
        assert max(norms) > 0.9 * U_MAX  # saturated there, not on a larger circle


def test_a_huge_reference_is_clipped_to_the_reference_range(nominal_model, cache):
    for ctrl in pair(nominal_model, cache):
        twin = type(ctrl)(ctrl.model, ctrl.settings, U_MAX, I_MAX,
                          **({"form": "sparse"} if isinstance(ctrl, CompiledRTIController)
                             else {}))
        for c in (ctrl, twin):
            c.reset()
        y, w = np.array([-40.0, 150.0]), np.array([W_1500])
        for ref_big, ref_clip in (([1e300, 0.0], [REFERENCE_RANGE * I_MAX, 0.0]),
                                  ([0.0, -3 * I_MAX], [0.0, -REFERENCE_RANGE * I_MAX])):
            a = ctrl.step(y, np.array(ref_big), w)
            b = twin.step(y, np.array(ref_clip), w)
            assert a.info["reference_clipped"] and not b.info["reference_clipped"]
            assert a.status == "ok"
            np.testing.assert_allclose(a.u, b.u, rtol=0, atol=1e-9)


def test_a_failed_solve_restarts_the_solver_and_the_estimate(nominal_model, cache):
    # failures at samples 30 (one) and 60-61 (two in a row): each is flagged recovered and
    # leaves a zero estimate and no warm start behind (checked on the Python RTI's state);
    # Python and C agree throughout (so the compiled step does the same)
    after = []

    def inject(ctrl, k):
        if isinstance(ctrl, RTIController) and k in (31, 61, 62):
            after.append((ctrl.estimator.value.copy(), ctrl._zs))
        if k in (30, 60):
            n = 1 if k == 30 else 2
            ctrl.fail_next(n) if isinstance(ctrl, CompiledRTIController) else \
                fail_next_solves(ctrl, n)

    out = {}
    for ctrl in pair(nominal_model, cache):
        acts, us = loop(ctrl, 100, inject=inject)
        assert [k for k, a in enumerate(acts) if a.info["recovered"]] == [30, 60, 61]
        assert [k for k, a in enumerate(acts) if a.status != "ok"] == [30, 60, 61]
        assert np.linalg.norm(acts[29].info["disturbance"]) > 0.1  # something to forget
        out[type(ctrl).__name__] = us
    assert len(after) == 3
    for d, zs in after:
        assert np.all(d == 0.0) and zs is None
    u_py, u_c = out.values()
    assert np.abs(u_py - u_c).max() < 1e-6


def test_max_failures_counts_consecutive_failures_and_the_next_sample_solves(nominal_model,
                                                                            cache):
    y, ref, w = np.array([-40.0, 150.0]), np.array([-40.0, 150.0]), np.array([W_1500])
    for ctrl in pair(nominal_model, cache, max_failures=3):
        ctrl.reset()
        arm = (ctrl.fail_next if isinstance(ctrl, CompiledRTIController)
               else lambda n, c=ctrl: fail_next_solves(c, n))
        for _ in range(3):
            ctrl.step(y, ref, w)
        arm(2)
        assert [ctrl.step(y, ref, w).status for _ in range(3)] == ["fallback", "fallback", "ok"]
        arm(3)
        assert [ctrl.step(y, ref, w).status for _ in range(2)] == ["fallback", "fallback"]
        with pytest.raises(SolverError, match="got 3"):
            ctrl.step(y, ref, w)
        a = ctrl.step(y, ref, w)  # no reset: the solver restarted with the failure
        assert a.status == "ok" and not a.info["recovered"]


def test_info_carries_the_status_on_every_return(nominal_model, cache):
    _, c = pair(nominal_model, cache)
    lib, info = c._lib, c._info
    step = lib.icndm_rti_step_ctx
    good = [np.array(v, float) for v in ([-40.0, 150.0], [-40.0, 150.0], [W_1500])]
    u = np.zeros(2)
    cases = {"BAD_MEASUREMENT": ([np.nan, 0.0], 0, U_MAX, None),
             "BAD_REFERENCE": ([np.inf, 0.0], 1, U_MAX, None),
             "BAD_EXOGENOUS": ([np.nan], 2, U_MAX, None),
             "BAD_LIMIT": (None, None, -1.0, None),
             "BAD_APPLIED": (None, None, U_MAX, np.array([np.nan, 0.0]))}
    for code, (bad, i, um, applied) in cases.items():
        args = [g.copy() for g in good]
        if bad is not None:
            args[i] = np.array(bad, float)
        info.status = 12345
        rc = step(c._wsa, *(a.ctypes.data for a in args), um,
                  None if applied is None else applied.ctypes.data, u.ctypes.data,
                  ctypes.addressof(info))
        assert rc == CODES[code] and info.status == rc, code


def test_a_speed_reanchoring_restarts_the_estimate(nominal_model, cache):
    # the controller's speed jumps by 0.27 speed_max (above the rate bound): replaced 4 times
    # (the estimate held from the sample after the first: its prediction used the replaced
    # speed), accepted on the 5th, where the estimate restarts from that sample's residual
    speed = np.full(120, W_1500)
    speed[60:] = W_1500 + 0.27 * W_MAX
    out = {}
    for ctrl in pair(nominal_model, cache, speed_step=0.05):
        acts, us = loop(ctrl, 120, speed=speed)
        assert [k for k, a in enumerate(acts) if a.info["exogenous_implausible"]] == list(
            range(60, 65))
        d = np.array([a.info["disturbance"] for a in acts])
        assert np.all(d[61:64] == d[60])  # held while the speed is a guess
        assert not np.allclose(d[64], d[63], atol=1e-3)  # restarted on the accepted speed
        out[type(ctrl).__name__] = (us, d)
    (u_py, d_py), (u_c, d_c) = out.values()
    assert np.abs(u_py - u_c).max() < 1e-6 and np.abs(d_py - d_c).max() < 1e-6


@pytest.mark.slow
def test_a_short_fuzz_recovers_within_ten_samples(nominal_model, cache):
    # bursts of NaN, inf and huge measurements, references, speeds, applied voltages and
    # limits; after each the step is ok again within 10 clean samples, with no reset (the
    # full 20,000 steps: scenarios/pmsm_fault_ending.py)
    for ctrl in pair(nominal_model, cache, osqp_eps_abs=1e-3, osqp_eps_rel=1e-3,
                     osqp_max_iter=200):
        summary = recovery_summary(fuzz(ctrl, 1500, seed=7))
        assert summary["bursts"] >= 20
        assert summary["recovered_within"] == summary["bursts"], summary
