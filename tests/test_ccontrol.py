"""Compiled RTI (icndm_mpc.control.compiled): the same closed loop as the Python RTI, errors,
fallbacks,
the standalone C library's closed-loop harness, and the RTI's backends (the compiled sample is
the default of ``rti.toml``, the Python RTI the reference)."""

from __future__ import annotations

import dataclasses
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from conftest import shared_codegen

from icndm_mpc._core.errors import ConfigError, IcndmError, SolverError
from icndm_mpc._core.resources import RESOURCES
from icndm_mpc.closedloop.sim import SimSettings, closed_loop
from icndm_mpc.control.base import load_settings
from icndm_mpc.control.compiled import CompiledRTIController
from icndm_mpc.control.compiled.backends import make_rti
from icndm_mpc.control.compiled.standalone import motor_params, write_library
from icndm_mpc.control.inject import can_inject, fail_next_solves
from icndm_mpc.control.qp import QP_OUTPUTS
from icndm_mpc.control.rti import RTIController
from icndm_mpc.control.settings import BACKENDS, RTISettings
from icndm_mpc.export import to_casadi
from icndm_mpc.export.codegen import CompiledFunction
from icndm_mpc.plants.pmsm import PMSMNominal, PMSMParams, PMSMTruth

ROOT = Path(__file__).resolve().parents[1]
NOMINAL = PMSMNominal()
U_MAX, I_MAX = NOMINAL.u_max, NOMINAL.i_max
W_NOM = NOMINAL.motor_params.omega_e_nom
STEPS = [(-50.0, 100.0), (-100.0, 200.0), (0.0, -150.0), (-150.0, 100.0), (-30.0, 50.0)]

pytestmark = [pytest.mark.skipif(shutil.which("gcc") is None, reason="needs a C compiler"),
              pytest.mark.usefixtures("quiet_runtime")]

@pytest.fixture(scope="module")
def icndm():
    from icndm_mpc.training import load_model

    return to_casadi(load_model(RESOURCES / "models" / "pmsm_icndm").double())


@pytest.fixture(scope="module")
def nominal(nominal_model):
    return nominal_model


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return shared_codegen(tmp_path_factory)


def _profile(steps: int) -> tuple[np.ndarray, np.ndarray]:
    refs = np.array(STEPS)[(np.arange(steps) // 200) % len(STEPS)]
    return refs, np.full(steps, W_NOM)


def _run(ctrl, steps: int) -> np.ndarray:
    refs, speed = _profile(steps)
    sim = SimSettings(noise_std=0.5, seed=3, progress=False)
    return closed_loop(PMSMTruth(), ctrl, refs, speed, sim).i_true


def test_sparse_compiled_qp_data_is_the_python_rtis(icndm, cache):
    """One QP builder: the compiled library's ``icr_qp`` and the Python RTI's QP Function are
    the same Function (control.qp.build_qp), the same numbers at any input."""
    s = RTISettings(codegen_dir=cache, current_tightening=False)
    py = RTIController(icndm, s, U_MAX, I_MAX)
    c = CompiledRTIController(icndm, s, U_MAX, I_MAX, form="sparse")
    compiled = CompiledFunction.from_library(c._lib, py.qp_form.fun)
    rng = np.random.default_rng(0)
    n = 0
    for mode in (0.0, 1.0, 2.0):
        for _ in range(5):
            x0 = rng.uniform(-200, 200, 2)
            ins = [x0, rng.normal(size=py.nz), rng.normal(size=py.n_con), np.zeros(2 * py.N),
                   rng.uniform(-3000, 3000, 1), rng.normal(0, 5, 2), rng.uniform(-300, 300, 2),
                   rng.uniform(-100, 100, 2), mode, rng.uniform(0.8, 1.0)]
            want = py.lin.qp_data(ins)
            for buf, v in zip(compiled.inputs, ins, strict=True):
                buf[:, 0] = v
            compiled()
            for name, a, b in zip(QP_OUTPUTS, want, compiled.outputs, strict=True):
                np.testing.assert_allclose(b[:, 0], a, rtol=1e-12, atol=1e-12, err_msg=name)
                n += a.size
    assert n > 3 * 5 * (py.n_con + py.nz)


def test_sparse_closed_loop_equals_the_python_rti(icndm, cache):
    """The sparse form's closed loop (OSQP's generated C) equals the Python RTI's (the osqp
    package) far within the QP solver's own accuracy.

    ADMM stops at a residual tolerance: at 1e-7 its iterates here are 5.6 mA from those at
    1e-9 (this loop, measured), and two implementations of it on equal data part by a few uA
    where a termination check falls differently. So the bound is the solver's accuracy,
    measured in the same run, divided by 100.
    """
    s = RTISettings(codegen_dir=cache, osqp_eps_abs=1e-7, osqp_eps_rel=1e-7,
                    osqp_max_iter=4000)
    py = _run(RTIController(icndm, s, U_MAX, I_MAX), 1000)
    c = _run(CompiledRTIController(icndm, s, U_MAX, I_MAX, form="sparse"), 1000)
    tight = dataclasses.replace(s, osqp_eps_abs=1e-9, osqp_eps_rel=1e-9, osqp_max_iter=40000)
    accuracy = np.abs(_run(RTIController(icndm, tight, U_MAX, I_MAX), 1000) - py).max()
    assert np.abs(c - py).max() < 0.01 * accuracy
    assert np.abs(py[-100:] - np.array(STEPS[4])).max() < 5.0  # it tracks (not a vacuous run)


def test_condensed_closed_loop_solves_the_same_qp(nominal, cache):
    # the condensed QP has the same solution; ADMM meets it to its tolerance (1e-9 here)
    s = RTISettings(codegen_dir=cache, osqp_eps_abs=1e-9, osqp_eps_rel=1e-9,
                    osqp_max_iter=20000)
    py = _run(RTIController(nominal, s, U_MAX, I_MAX), 300)
    c = _run(CompiledRTIController(nominal, s, U_MAX, I_MAX, form="condensed"), 300)
    assert np.abs(c - py).max() < 1e-3


def test_bad_input_raises_what_the_python_rti_raises(nominal, cache):
    s = RTISettings(codegen_dir=cache, horizon=5)
    py = RTIController(nominal, s, U_MAX, I_MAX)
    c = CompiledRTIController(nominal, s, U_MAX, I_MAX, form="sparse")
    good = (np.array([1.0, 2.0]), np.array([-20.0, 50.0]), np.array([W_NOM]))
    bad = [np.zeros(3), [0.0, np.nan], np.array([np.inf, 0.0]), np.array([[1.0, 2.0]]), "x"]
    for pos in range(3):
        for b in bad:
            args = list(good)
            args[pos] = b if pos < 2 else (np.array([np.nan]) if b is bad[1] else b)
            with pytest.raises(IcndmError) as e_py:
                py.step(*args)
            with pytest.raises(IcndmError) as e_c:
                c.step(*args)
            assert type(e_c.value) is type(e_py.value)
            assert str(e_c.value) == str(e_py.value)
    # nothing changed: the next good step is that of a fresh controller (and the Python RTI's)
    fresh = CompiledRTIController(nominal, s, U_MAX, I_MAX, form="sparse")
    u_c = c.step([1.0, 2.0], [-20, 50], [W_NOM]).u  # lists are converted, as in Python
    np.testing.assert_array_equal(u_c, fresh.step(*good).u)
    np.testing.assert_allclose(u_c, py.step(*good).u, rtol=0, atol=1e-9)
    with pytest.raises(ConfigError):
        CompiledRTIController(nominal, RTISettings(codegen_dir=cache, osqp_polishing=True),
                              U_MAX, I_MAX)


def test_qp_failures_fall_back_like_the_python_rti(nominal, cache):
    # the screens off in both: the fallbacks are those of the QP alone
    s = RTISettings(codegen_dir=cache, horizon=5, max_failures=3, plausibility_check=False)
    py = RTIController(nominal, s, U_MAX, I_MAX)
    c = CompiledRTIController(nominal, s, U_MAX, I_MAX, form="sparse")  # the same QP iterates
    y, ref, w = np.zeros(2), np.array([-20.0, 50.0]), np.array([W_NOM])
    for ctrl in (py, c):
        assert ctrl.step(y, ref, w).status == "ok"
    # injected failures: the shifted plan, flagged, then SolverError on the 3rd in a row
    fail_next_solves(py, 3)
    c.fail_next(3)
    for _ in range(2):
        a_py, a_c = py.step(y, ref, w), c.step(y, ref, w)
        assert a_c.status == a_py.status == "fallback"
        np.testing.assert_allclose(a_c.u, a_py.u, rtol=0, atol=1e-9)
        assert a_c.info["message"] == a_py.info["message"]
    for ctrl in (py, c):
        with pytest.raises(SolverError, match="got 3"):
            ctrl.step(y, ref, w)
    # a real QP failure (overflowing data: OSQP rejects it): the same flagged fallbacks
    py.reset()
    c.reset()
    for meas in ([0.0, 0.0], [1e200, 0.0], [1e200, 0.0]):
        a_py, a_c = py.step(np.array(meas), ref, w), c.step(np.array(meas), ref, w)
        assert a_c.status == a_py.status
        assert a_c.info["message"] == a_py.info["message"]
        np.testing.assert_allclose(a_c.u, a_py.u, rtol=0, atol=1e-9)
    assert a_c.status == "fallback"


def test_daqp_layout_makes_the_slacks_simple_bounds(nominal):
    # the condensed QP's s >= 0 rows (one entry, on a variable H does not couple) become
    # DAQP's simple bounds, their variables first; every other row stays a general row
    from icndm_mpc.control.compiled.build import daqp_layout
    from icndm_mpc.control.qp import build_qp

    s = RTISettings(horizon=5)
    qp = build_qp(nominal, s, U_MAX, I_MAX, "condensed")
    perm, rows, ms, reach = daqp_layout(qp)
    n_u = qp.n_u
    assert ms == s.horizon == qp.n_z - n_u  # one slack per stage
    assert sorted(perm.tolist()) == list(range(qp.n_z))
    assert set(perm[:ms].tolist()) == set(range(n_u, qp.n_z))  # the slacks lead
    assert sorted(rows.tolist()) == list(range(qp.n_con))  # each row once
    A = qp.A.tocsr()
    for r in np.flatnonzero(rows < ms):
        assert A.indices[A.indptr[r] : A.indptr[r + 1]].tolist() == [perm[rows[r]]]
    # the general rows in the order of their first column in DAQP's variables, and reach[j]
    # the rows that start at or before column j: A R^-1 is zero outside that prefix
    iperm = np.argsort(perm)
    start = np.empty(qp.n_con - ms, dtype=int)
    for r in np.flatnonzero(rows >= ms):
        start[rows[r] - ms] = iperm[A.indices[A.indptr[r] : A.indptr[r + 1]]].min()
    assert np.all(np.diff(start) >= 0)
    np.testing.assert_array_equal(reach, [(start <= j).sum() for j in range(qp.n_z)])
    assert reach[ms] < reach[-1] == qp.n_con - ms  # late stages' polygon rows start late
    R = np.linalg.cholesky(qp.P.toarray()[np.ix_(perm, perm)]
                           + np.triu(qp.P.toarray(), 1).T[np.ix_(perm, perm)]).T
    M = np.zeros((qp.n_con - ms, qp.n_z))
    for r in np.flatnonzero(rows >= ms):
        M[rows[r] - ms] = qp.A.toarray()[r, perm]
    M = M @ np.linalg.inv(R)
    for j in range(qp.n_z):
        assert np.abs(M[reach[j]:, j]).max(initial=0.0) < 1e-12 * np.abs(M).max()
    with pytest.raises(ConfigError, match="condensed"):
        daqp_layout(build_qp(nominal, s, U_MAX, I_MAX, "sparse"))
    with pytest.raises(ConfigError, match="form: qp_solver = 'daqp' expects 'condensed', got "
                                          "'sparse'"):
        CompiledRTIController(nominal, dataclasses.replace(s, qp_solver="daqp"), U_MAX, I_MAX,
                              form="sparse")


def test_daqp_falls_back_and_names_its_exit_flag(nominal, cache):
    # an overflowing measurement: DAQP reports the QP infeasible, the step falls back (flagged)
    # to the shifted plan as OSQP's does, the message names DAQP's exit flag; a reset recovers
    s = RTISettings(codegen_dir=cache, horizon=5, max_failures=3, plausibility_check=False,
                    qp_solver="daqp")
    c = CompiledRTIController(nominal, s, U_MAX, I_MAX)
    ref, w = np.array([-20.0, 50.0]), np.array([W_NOM])
    assert c.step(np.zeros(2), ref, w).status == "ok"
    for _ in range(2):
        a = c.step(np.array([1e200, 0.0]), ref, w)
        assert a.status == "fallback" and np.all(np.isfinite(a.u))
        assert a.info["message"] == "daqp exit flag -1 (infeasible)"
    c.reset()  # (the unscreened estimator took the overflow in: a reset clears it)
    assert c.step(np.zeros(2), ref, w).status == "ok"
    c.fail_next(3)
    for _ in range(2):
        assert c.step(np.zeros(2), ref, w).status == "fallback"
    with pytest.raises(SolverError, match="got 3"):
        c.step(np.zeros(2), ref, w)
    # daqp_max_iter bounds the active-set iterations (a runtime setting: the same library);
    # from no working set the first QP needs several, so with 1 it fails, flagged
    one = CompiledRTIController(nominal, dataclasses.replace(s, daqp_max_iter=1), U_MAX, I_MAX)
    assert one.library == c.library
    a = one.step(np.zeros(2), ref, w)
    assert a.status == "fallback"
    assert a.info["message"] == "daqp exit flag -4 (iteration limit)"
    with pytest.raises(ConfigError, match="daqp_max_iter: expected an int >= 1, got 0"):
        dataclasses.replace(s, daqp_max_iter=0)


def test_a_spent_daqp_budget_goes_on_from_the_working_set_reached(nominal, cache):
    # from rest a reference jump's QP needs n active-set iterations; with a budget of a third
    # of them the step falls back (flagged) and the next samples go on from the working set
    # reached, so the QP is solved before max_failures fallbacks in a row (starting over each
    # sample it never would be)
    s = RTISettings(codegen_dir=cache, horizon=5, max_failures=5, qp_solver="daqp")
    y, ref, w = np.zeros(2), np.array([-0.5 * I_MAX, 0.8 * I_MAX]), np.array([W_NOM])
    n = CompiledRTIController(nominal, s, U_MAX, I_MAX).step(y, ref, w).iterations
    assert n >= 6, n
    c = CompiledRTIController(nominal, dataclasses.replace(s, daqp_max_iter=-(-n // 3)),
                              U_MAX, I_MAX)
    statuses = []
    for _ in range(s.max_failures):
        statuses.append(c.step(y, ref, w).status)
        if statuses[-1] == "ok":
            break
    assert statuses[0] == "fallback" and statuses[-1] == "ok", statuses
    assert set(statuses[:-1]) == {"fallback"}, statuses


def test_instances_are_independent(nominal, cache):
    s = RTISettings(codegen_dir=cache, horizon=5)
    a, b = (CompiledRTIController(nominal, s, U_MAX, I_MAX) for _ in range(2))
    y, ref, w = np.array([3.0, -4.0]), np.array([-20.0, 50.0]), np.array([W_NOM])
    for _ in range(5):
        a.step(y, ref, w)
    first_b = b.step(y, ref, w).u
    a.reset()
    np.testing.assert_array_equal(a.step(y, ref, w).u, first_b)


@pytest.mark.slow
@pytest.mark.parametrize("solver", ["osqp", "daqp"])
def test_standalone_library_builds_and_runs_its_closed_loop(icndm, tmp_path, solver):
    # the dataclass's settings (OSQP: its generated C and licence) and the shipped file's
    # (DAQP: its sources and licence travel in the folder, build.sh compiles them; no OSQP)
    s = RTISettings() if solver == "osqp" else load_settings(
        RTISettings, RESOURCES / "controllers" / "rti.toml")
    assert s.qp_solver == solver
    out = write_library(icndm, s, tmp_path / "lib",
                        params=motor_params(RESOURCES / "models" / "pmsm_icndm"))
    names = {p.name for p in out.iterdir()}
    assert {"icndm_rti.h", "main.c", "build.sh", "icndm_rti_model.c", solver} <= names
    assert ("daqp" in names) == (solver == "daqp") == ("osqp" not in names)
    if solver == "daqp":  # MIT: its notice travels with the sources
        assert "MIT License" in (out / "daqp" / "LICENSE").read_text()
    else:  # Apache-2.0
        assert "Apache License" in (out / "osqp" / "LICENSE").read_text()
    assert ("daqp/" in (out / "build.sh").read_text()) == (solver == "daqp")
    # one public header (the internal one is the workspace's layout)
    assert {n for n in names if n.endswith(".h")} == {"icndm_rti.h", "icndm_rti_internal.h"} | (
        {"daqp_version.h"} if solver == "daqp" else set())
    subprocess.run(["sh", str(out / "build.sh")], check=True, capture_output=True, timeout=300)
    proc = subprocess.run([str(out / "closed_loop"), "3000"], check=True, capture_output=True,
                          text=True, timeout=120)
    last = proc.stdout.strip().splitlines()[-1]
    m = re.fullmatch(r"median_us=(\S+) p99_us=(\S+) max_us=(\S+) rmse_A=(\S+)", last)
    assert m, last
    med, p99, mx, rmse = map(float, m.groups())
    assert 0 < med <= p99 <= mx
    assert "fallbacks=0" in proc.stdout
    assert 1.0 < rmse < 80.0  # steps and field-weakening points: transients, no divergence
    # the yardstick: the same loop with the exact constant-inductance model predicting
    ym = re.search(r"yardstick_rmse_A=(\S+) yardstick_fallbacks=0", proc.stdout)
    assert ym, proc.stdout
    assert 1.0 < float(ym.group(1)) < 80.0 and float(ym.group(1)) != rmse


def _ipopt_record(model, refs, speed, horizon=10):
    """An ipopt NMPC closed loop: per sample (x0, d, u) and the previous command."""
    from icndm_mpc.control.mpc import NMPC
    from icndm_mpc.control.settings import NMPCSettings

    n = NMPC(model, NMPCSettings(horizon=horizon, plausibility_check=False), U_MAX, I_MAX)
    x0, d, u = [], [], []
    inner = n.step

    def step(*args, **kw):
        a = inner(*args, **kw)
        x0.append(a.info["x0"])
        d.append(a.info["disturbance"])
        u.append(a.u)
        return a

    n.step = step
    # the states the SQP is compared at: the truth behind an ideal inverter (its dead time would
    # only move them; the comparison is of the QPs at the same states)
    from icndm_mpc.plants.pmsm import PMSMPlant
    from icndm_mpc.plants.protocol import default_drive

    ts, delay = default_drive()
    plant = PMSMPlant(PMSMTruth(), ts=ts, delay_steps=delay, noise_std=0.5, seed=1,
                      inverter=None)
    closed_loop(plant, n, refs, speed, SimSettings(noise_std=0.5, seed=1, progress=False))
    u = np.array(u)
    return np.array(x0), np.array(d), u, np.vstack([np.zeros((1, 2)), u[:-1]])


def _replay(ctrl, rec, refs, speed):
    x0, d, u_ip, u_prev = rec
    dv = []
    for k in range(len(u_ip)):
        plan = ctrl.solve_from(x0[k], u_prev[k], speed[k : k + 1], refs[k], d[k])
        u = plan[0] * min(1.0, U_MAX / float(np.hypot(*plan[0])))
        dv.append(np.abs(u - u_ip[k]).max())
    return np.array(dv)


@pytest.mark.slow
@pytest.mark.parametrize("solver", ["osqp", "daqp"])
def test_sqp_meets_ipopt_where_the_rti_does_not(nominal, cache, solver):
    # with either QP solver: the SQP's Hessian takes the circle's curvature from the QP's
    # multipliers, so wrong multipliers (sign or scale) lose this agreement
    from icndm_mpc.control.compiled.sqp import CompiledSQPController
    from icndm_mpc.control.settings import SQPSettings

    # nominal speed: a field-weakening point, then a torque reversal into the voltage limit
    refs = np.array([(-100.0, 150.0)] * 120 + [(-100.0, -150.0)] * 120)
    speed = np.full(len(refs), W_NOM)
    rec = _ipopt_record(nominal, refs, speed)
    # the defaults (at most 5 QPs of 100 ADMM iterations: the real-time budget) ...
    sqp = CompiledSQPController(nominal, SQPSettings(codegen_dir=cache, qp_solver=solver),
                                U_MAX, I_MAX)
    rti = CompiledRTIController(nominal, RTISettings(codegen_dir=cache, qp_solver=solver),
                                U_MAX, I_MAX)
    dv_sqp, dv_rti = _replay(sqp, rec, refs, speed), _replay(rti, rec, refs, speed)
    assert np.abs(rec[2][-1]).max() > 10.0  # a real solve, not zeros
    # measured 0.73 V (OSQP), 0.56 (DAQP; with its multipliers wrongly scaled this failed)
    assert np.percentile(dv_sqp, 99) < 0.005 * U_MAX
    assert dv_sqp.max() < 0.03 * U_MAX  # the reversal's first sample: 4.1 V (OSQP), 0.95
    assert dv_rti.max() > 3 * dv_sqp.max()  # what the iterations buy (polygon, one QP)
    # ... and given more iterations the same machinery converges onto ipopt's solution
    more = SQPSettings(codegen_dir=cache, sqp_iterations=8, osqp_max_iter=400,
                       qp_solver=solver)
    dv_more = _replay(CompiledSQPController(nominal, more, U_MAX, I_MAX), rec, refs, speed)
    assert dv_more.max() < 0.005 * U_MAX  # measured 0.57 V (OSQP), 0.24 (DAQP)
    a = sqp.step(np.zeros(2), refs[0], speed[:1])
    assert a.info["qps"] >= 2 and isinstance(a.info["converged"], bool)


def test_sqp_settings_and_form_are_checked(nominal, cache):
    from icndm_mpc.control.compiled.sqp import CompiledSQPController
    from icndm_mpc.control.settings import SQPSettings

    with pytest.raises(ConfigError, match="sqp_iterations"):
        SQPSettings(sqp_iterations=0)
    with pytest.raises(ConfigError, match="sqp_tol"):
        SQPSettings(sqp_tol=0.0)
    # an SQP linearises at every step (its fixed point is the model's), whatever the RTI's
    with pytest.raises(ConfigError, match="linearization_points: expected 0"):
        SQPSettings(linearization_points=2)
    from icndm_mpc.control.settings import sqp_settings

    rti_file = load_settings(RTISettings, RESOURCES / "controllers" / "rti.toml")
    assert rti_file.linearization_points == 2
    assert sqp_settings(rti_file).linearization_points == 0
    assert SQPSettings(linearization_points=10).linearization_points == 10  # = horizon
    with pytest.raises(ConfigError, match="condensed"):
        CompiledSQPController(nominal, SQPSettings(codegen_dir=cache, horizon=5), U_MAX, I_MAX,
                              form="sparse")
    with pytest.raises(ConfigError, match="SQPSettings"):
        CompiledSQPController(nominal, RTISettings(codegen_dir=cache), U_MAX, I_MAX)
    with pytest.raises(ConfigError, match="current_tightening"):
        CompiledRTIController(nominal, RTISettings(codegen_dir=cache, current_tightening=True),
                              U_MAX, I_MAX)


def test_sample_context_limit_and_applied_voltage(nominal, cache):
    from icndm_mpc._core.errors import NonFiniteError
    from icndm_mpc.control.base import SampleContext

    s = RTISettings(codegen_dir=cache, horizon=5, plausibility_check=False)
    a, b = (CompiledRTIController(nominal, s, U_MAX, I_MAX) for _ in range(2))
    y, ref, w = np.array([0.0, 0.0]), np.array([-100.0, 250.0]), np.array([W_NOM])
    for _ in range(5):  # an empty context is no context, bit for bit
        np.testing.assert_array_equal(a.step(y, ref, w).u,
                                      b.step(y, ref, w, context=SampleContext()).u)
    u = b.step(y, ref, w, context=SampleContext(u_max=100.0)).u
    # pushed onto this sample's smaller circle (the last command re-projected onto it for the
    # delay prediction, as in Python: the QP's polygon is active, the circle within 0.1 %)
    assert 99.0 < np.hypot(*u) <= 100.0 * (1 + 1e-12)
    for bad in (-1.0, np.nan):
        with pytest.raises(ConfigError, match="context.u_max"):
            b.step(y, ref, w, context=SampleContext(u_max=bad))
    # the applied voltage: ignored with estimator_voltage = "issued" (as in Python) ...
    ctx = SampleContext(applied=np.array([5.0, -5.0]))
    b.reset()
    a.reset()
    for _ in range(3):
        np.testing.assert_array_equal(a.step(y, ref, w).u, b.step(y, ref, w, context=ctx).u)
    # ... and with "applied" it is the estimator's voltage, as in the Python RTI
    sa = RTISettings(codegen_dir=cache, horizon=5, plausibility_check=False,
                     estimator_voltage="applied")
    c = CompiledRTIController(nominal, sa, U_MAX, I_MAX, form="sparse")
    py = RTIController(nominal, sa, U_MAX, I_MAX)
    refs, speed = _profile(60)
    meas = np.zeros(2)
    applied = np.zeros(2)
    for k in range(60):
        ctx = SampleContext(applied=applied)
        a_c = c.step(meas, refs[k], speed[k : k + 1], context=ctx)
        a_py = py.step(meas, refs[k], speed[k : k + 1], context=ctx)
        np.testing.assert_allclose(a_c.u, a_py.u, rtol=0, atol=1e-6)
        np.testing.assert_allclose(a_c.info["disturbance"], a_py.info["disturbance"], atol=1e-8)
        applied = 0.9 * a_c.u  # an inverter that delivers 90 %
        meas = meas + 0.05 * (refs[k] - meas)
    assert np.abs(a_c.info["disturbance"]).max() > 1e-3  # the estimator saw something
    with pytest.raises(NonFiniteError):
        c.step(meas, refs[0], speed[:1], context=SampleContext(applied=np.array([np.nan, 0.0])))


def test_registry_builds_the_compiled_controllers(cache, tmp_path):
    # MODEL-rti (compiled by default) and MODEL-sqp through the scenarios' registry
    from icndm_mpc.campaigns.registry import CONTROLLER_FILES, build_controller
    from icndm_mpc.control.compiled.sqp import CompiledSQPController
    from icndm_mpc.control.deadtime import DeadTimeCompensated
    from icndm_mpc.plants.pmsm import PMSMParams

    settings = tmp_path / "controllers"
    shutil.copytree(CONTROLLER_FILES, settings)
    for name in ("rti.toml", "sqp.toml"):  # the test's compile cache, not the system's
        f = settings / name
        f.write_text(f.read_text().replace('codegen_dir = ""', f'codegen_dir = "{cache}"'))
    known = ("nominal-rti", "nominal-sqp")
    for name, cls in zip(known, (CompiledRTIController, CompiledSQPController), strict=True):
        ctrl = build_controller(name, PMSMParams(), known=known, settings_dir=settings)
        # a physics-model MPC drives the typical inverter through the dead-time feed-forward
        assert type(ctrl) is DeadTimeCompensated and type(ctrl.inner) is cls
        a = ctrl.step(np.zeros(2), np.array([-20.0, 50.0]), np.array([W_NOM]))
        assert a.status == "ok" and np.hypot(*a.u) <= U_MAX * (1 + 1e-9)


# --- the RTI's backends: the compiled sample is the default, the Python RTI the reference

def test_unknown_backend_or_form_is_named():
    with pytest.raises(ConfigError, match=r"backend: expected one of \('c', 'python'\), "
                                          r"got 'fortran'"):
        RTISettings(backend="fortran")
    with pytest.raises(ConfigError, match="qp_form: expected one of .*got 'dense'"):
        RTISettings(qp_form="dense")
    with pytest.raises(ConfigError, match="settings: expected RTISettings"):
        make_rti(None, object(), U_MAX, I_MAX)
    with pytest.raises(ConfigError, match=r"qp_solver: expected one of \('osqp', 'daqp'\), "
                                          r"got 'qpoases'"):
        RTISettings(qp_solver="qpoases")
    with pytest.raises(ConfigError, match="qp_solver = 'daqp': expected qp_form = 'condensed', "
                                          "got 'sparse'"):
        RTISettings(qp_solver="daqp", qp_form="sparse")


def test_make_rti_builds_the_backend_of_the_settings(nominal_model, cache):
    s = RTISettings(codegen_dir=cache, horizon=5)
    c = make_rti(nominal_model, s, U_MAX, I_MAX)
    assert type(c) is CompiledRTIController and c.form == "condensed"
    sp = make_rti(nominal_model, dataclasses.replace(s, qp_form="sparse"), U_MAX, I_MAX)
    assert type(sp) is CompiledRTIController and sp.form == "sparse"
    py = make_rti(nominal_model, dataclasses.replace(s, backend="python"), U_MAX, I_MAX)
    assert type(py) is RTIController
    # one sample of each: the same command to the QP tolerance
    args = (np.array([10.0, 20.0]), np.array([-40.0, 120.0]), np.array([W_NOM]))
    u = [ctrl.step(*args).u for ctrl in (c, sp, py)]
    assert np.abs(u[1] - u[2]).max() < 1e-6 * U_MAX  # sparse: the reference's own iterates
    assert np.abs(u[0] - u[2]).max() < 2e-2 * U_MAX  # condensed: the same QP, ADMM tolerance


def test_registry_rti_is_compiled_and_rti_py_the_reference(cache, tmp_path):
    from icndm_mpc.campaigns.registry import CONTROLLER_FILES, CONTROLLERS, build_controller

    assert "icndm-rti-py" in CONTROLLERS
    settings = tmp_path / "controllers"
    shutil.copytree(CONTROLLER_FILES, settings)
    f = settings / "rti.toml"
    f.write_text(f.read_text().replace('codegen_dir = ""', f'codegen_dir = "{cache}"'))
    known = ("nominal-rti", "nominal-rti-py")
    c, py = (build_controller(n, PMSMParams(), known=known, settings_dir=settings).inner
             for n in known)  # each inside the dead-time feed-forward (type checked above)
    assert type(c) is CompiledRTIController and type(py) is RTIController
    assert c.settings == dataclasses.replace(py.settings, backend="c")


@pytest.mark.slow
@pytest.mark.parametrize("solver", ["osqp", "daqp"])
def test_default_compiled_closed_loop_equals_the_python_rti(cache, solver):
    # The parity check on the default form, with either QP solver: shipped ICNDM,
    # saturating plant, delay, noise, 1000 steps, the Python RTI's OSQP at tight tolerances.
    # The condensed QP is the sparse one with the states eliminated, so ADMM's answers agree
    # to its tolerance: measured 3.5e-6 A at 1e-10, 2.5e-7 A at 1e-11, 2.6e-8 A at 1e-12.
    # DAQP's active set solves the QP to its own (default) tolerances: measured 4.4e-7 A
    # (4.7e-7 A with the adapter's structured transformation: other rounding, the same QP).
    from icndm_mpc.campaigns.registry import MODEL_DIRS, shipped_model

    model = shipped_model(MODEL_DIRS["icndm"])
    s = dataclasses.replace(load_settings(RTISettings, RESOURCES / "controllers" / "rti.toml"),
                            codegen_dir=cache, osqp_eps_abs=1e-11, osqp_eps_rel=1e-11,
                            osqp_max_iter=200_000, qp_solver=solver)
    assert s.linearization_points == 2  # the shipped file's, as the compiled default runs
    py = _run(make_rti(model, dataclasses.replace(s, backend="python"), U_MAX, I_MAX), 1000)
    c = _run(make_rti(model, s, U_MAX, I_MAX), 1000)
    assert np.abs(c - py).max() < 1e-6
    assert np.abs(py[-100:] - np.array(STEPS[4])).max() < 5.0  # it tracks (not a vacuous run)



@pytest.mark.slow
def test_two_linearisation_points_track_as_every_step(cache):
    # rti.toml's 2 points (steps 0 and N/2) against a Jacobian at every step, compiled, on the
    # main scenario's profile (field weakening, torque reversals, the unreachable reference):
    # the same tracking within 1 % (measured here: 51.05 vs 51.20 A)
    from icndm_mpc.campaigns.registry import MODEL_DIRS, shipped_model
    from icndm_mpc.campaigns.scenario import reference_profile

    model = shipped_model(MODEL_DIRS["icndm"])
    refs, speed, _ = reference_profile(0.1, 1e-4, PMSMParams())
    shipped = dataclasses.replace(
        load_settings(RTISettings, RESOURCES / "controllers" / "rti.toml"), codegen_dir=cache)
    sim = SimSettings(noise_std=0.0, seed=0, progress=False)
    rmse = {}
    for k in (shipped.linearization_points, 0):
        ctrl = make_rti(model, dataclasses.replace(shipped, linearization_points=k), U_MAX,
                        I_MAX)
        res = closed_loop(PMSMTruth(), ctrl, refs, speed, sim)
        e = res.i_true[1:] - res.i_ref
        assert not np.any(res.status == "fallback")
        rmse[k] = float(np.sqrt(np.mean(np.sum(e**2, axis=1))))
    assert shipped.linearization_points == 2
    assert abs(rmse[2] / rmse[0] - 1.0) < 0.01, rmse
    assert rmse[0] < 60.0  # it tracks (the voltage-limited transients dominate the RMSE)

def test_failures_are_injected_into_the_compiled_sample(nominal_model, cache):
    # the fault campaign arms failures through one function for both backends
    s = RTISettings(codegen_dir=cache, horizon=5, max_failures=3)
    for backend in BACKENDS:
        ctrl = make_rti(nominal_model, dataclasses.replace(s, backend=backend), U_MAX, I_MAX)
        assert can_inject(ctrl)
        args = (np.zeros(2), np.array([-20.0, 60.0]), np.array([W_NOM]))
        ok = ctrl.step(*args)
        fail_next_solves(ctrl, 1)
        a = ctrl.step(*args)
        assert (ok.status, a.status) == ("ok", "fallback"), backend
        assert ctrl.step(*args).status == "ok", backend


def test_runtime_settings_share_one_library_and_code_settings_do_not(nominal_model, cache):
    # settings passed at icndm_rti_init do not regenerate the code; the horizon does
    from icndm_mpc.control.compiled.build import RUNTIME_SETTINGS, ControllerSpec, cache_key

    s = RTISettings(codegen_dir=cache, horizon=5)
    runtime = dataclasses.replace(s, plausibility_check=False, disturbance_gain=0.5,
                                  osqp_max_iter=50, max_failures=2, backend="python")
    key = [cache_key(ControllerSpec(nominal_model, v, U_MAX, I_MAX, "condensed"))
           for v in (s, runtime, dataclasses.replace(s, horizon=6),
                     dataclasses.replace(s, polygon_sides=8))]
    assert key[0] == key[1] and len(set(key)) == 3
    assert {"plausibility_check", "current_tightening", "osqp_eps_abs"} <= RUNTIME_SETTINGS
    assert not {"horizon", "polygon_sides", "linearization_points", "qp_solver"} & \
        RUNTIME_SETTINGS
    # and a library built for one runs the other's settings (they are passed at init)
    a = CompiledRTIController(nominal_model, s, U_MAX, I_MAX)
    b = CompiledRTIController(nominal_model, runtime, U_MAX, I_MAX)
    assert a.library == b.library
    args = (np.zeros(2), np.array([-20.0, 60.0]), np.array([W_NOM]))
    for ctrl in (a, b):
        fail_next_solves(ctrl, 2)
        assert ctrl.step(*args).status == "fallback"
    assert a.step(*args).status == "fallback"  # max_failures 5: a second failure is allowed
    with pytest.raises(SolverError, match="at most 1 failed solves"):
        b.step(*args)  # max_failures 2, passed at init to the same library
