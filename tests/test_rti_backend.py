"""The RTI's backends (issue #14): the compiled sample is the default, the Python RTI the
reference, and the two give the same closed loop."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import numpy as np
import pytest

from icndm_mpc.ccontrol import CompiledRTIController
from icndm_mpc.control.base import load_settings
from icndm_mpc.control.inject import can_inject, fail_next_solves
from icndm_mpc.control.rti import BACKENDS, RTIController, RTISettings, make_rti
from icndm_mpc.errors import ConfigError, SolverError
from icndm_mpc.sim import SimSettings, closed_loop
from icndm_mpc.systems.pmsm import PMSMNominal, PMSMParams, PMSMTruth

ROOT = Path(__file__).resolve().parents[1]
NOMINAL = PMSMNominal()
U_MAX, I_MAX = NOMINAL.u_max, NOMINAL.i_max
W_NOM = NOMINAL.motor_params.omega_e_nom
STEPS = [(-50.0, 100.0), (-100.0, 200.0), (0.0, -150.0), (-150.0, 100.0), (-30.0, 50.0)]

pytestmark = [pytest.mark.skipif(shutil.which("gcc") is None, reason="needs a C compiler"),
              pytest.mark.usefixtures("quiet_runtime")]


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return str(tmp_path_factory.mktemp("rti_backend"))


def _run(ctrl, steps: int) -> np.ndarray:
    refs = np.array(STEPS)[(np.arange(steps) // 200) % len(STEPS)]
    sim = SimSettings(noise_std=0.5, seed=3, progress=False)
    return closed_loop(PMSMTruth(), ctrl, refs, np.full(steps, W_NOM), sim).i_true


def test_the_shipped_rti_file_runs_the_compiled_condensed_sample():
    s = load_settings(RTISettings, ROOT / "controllers" / "rti.toml")
    assert (s.backend, s.qp_form) == ("c", "condensed")
    d = RTISettings()  # the dataclass defaults are the file's
    assert (d.backend, d.qp_form) == (s.backend, s.qp_form)
    assert BACKENDS == ("c", "python")


def test_unknown_backend_or_form_is_named():
    with pytest.raises(ConfigError, match=r"backend: expected one of \('c', 'python'\), "
                                          r"got 'fortran'"):
        RTISettings(backend="fortran")
    with pytest.raises(ConfigError, match="qp_form: expected one of .*got 'dense'"):
        RTISettings(qp_form="dense")
    with pytest.raises(ConfigError, match="settings: expected RTISettings"):
        make_rti(None, object(), U_MAX, I_MAX)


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
    from icndm_mpc.controllers import CONTROLLER_FILES, CONTROLLERS, build_controller

    assert "icndm-rti-py" in CONTROLLERS
    settings = tmp_path / "controllers"
    shutil.copytree(CONTROLLER_FILES, settings)
    f = settings / "rti.toml"
    f.write_text(f.read_text().replace('codegen_dir = ""', f'codegen_dir = "{cache}"'))
    known = ("nominal-rti", "nominal-rti-py")
    c = build_controller("nominal-rti", PMSMParams(), known=known, settings_dir=settings)
    py = build_controller("nominal-rti-py", PMSMParams(), known=known, settings_dir=settings)
    assert type(c) is CompiledRTIController and type(py) is RTIController
    assert c.settings == dataclasses.replace(py.settings, backend="c")


@pytest.mark.slow
def test_default_compiled_closed_loop_equals_the_python_rti(cache):
    # The parity check on the default form: shipped ICNDM, saturating plant, delay,
    # noise, 1000 steps, the same (tight) QP tolerances for both. The condensed QP is the
    # sparse one with the states eliminated, so ADMM's answers agree to its tolerance:
    # measured 3.5e-6 A at 1e-10, 2.5e-7 A at 1e-11, 2.6e-8 A at 1e-12.
    from icndm_mpc.controllers import MODEL_DIRS, shipped_model

    model = shipped_model(MODEL_DIRS["icndm"])
    s = RTISettings(codegen_dir=cache, osqp_eps_abs=1e-11, osqp_eps_rel=1e-11,
                    osqp_max_iter=200_000)
    py = _run(make_rti(model, dataclasses.replace(s, backend="python"), U_MAX, I_MAX), 1000)
    c = _run(make_rti(model, s, U_MAX, I_MAX), 1000)
    assert np.abs(c - py).max() < 1e-6
    assert np.abs(py[-100:] - np.array(STEPS[4])).max() < 5.0  # it tracks (not a vacuous run)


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
    from icndm_mpc.ccontrol.build import RUNTIME_SETTINGS, ControllerSpec, cache_key

    s = RTISettings(codegen_dir=cache, horizon=5)
    runtime = dataclasses.replace(s, plausibility_check=False, disturbance_gain=0.5,
                                  osqp_max_iter=50, max_failures=2, backend="python")
    key = [cache_key(ControllerSpec(nominal_model, v, U_MAX, I_MAX, "condensed"))
           for v in (s, runtime, dataclasses.replace(s, horizon=6),
                     dataclasses.replace(s, polygon_sides=8))]
    assert key[0] == key[1] and len(set(key)) == 3
    assert {"plausibility_check", "current_tightening", "osqp_eps_abs"} <= RUNTIME_SETTINGS
    assert not {"horizon", "polygon_sides", "linearization_points"} & RUNTIME_SETTINGS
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
