"""The measurement screens (issue #24): the speed screen and the current screen's re-anchoring,
in the Python MPCs and the compiled step, with the same semantics (shared tests)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from conftest import shared_codegen

from icndm_mpc._core.errors import ConfigError
from icndm_mpc.control.compiled import CompiledRTIController
from icndm_mpc.control.mpc import NMPC
from icndm_mpc.control.plausibility import RANGE, REACH, ExogenousScreen, PlausibilityCheck
from icndm_mpc.control.rti import RTIController
from icndm_mpc.control.settings import NMPCSettings, RTISettings
from icndm_mpc.plants.pmsm import PMSMNominal, PMSMPlant, PMSMTruth

NOMINAL = PMSMNominal()
P = NOMINAL.motor_params
U_MAX, I_MAX = NOMINAL.u_max, NOMINAL.i_max
W_MAX = P.omega_e_max
W_1500 = P.rpm_to_omega_e(1500.0)
#: Tight QP tolerances: the sparse compiled QP then has the Python RTI's iterates.
TIGHT = {"osqp_eps_abs": 1e-7, "osqp_eps_rel": 1e-7, "osqp_max_iter": 4000}
#: The four speed glitches of issue #24: (value in rad/s, samples in a row).
GLITCHES = ((1e6, 1), (1e5, 1), (3e4, 10), (1e4, 100))
needs_gcc = pytest.mark.skipif(shutil.which("gcc") is None, reason="needs a C compiler")

pytestmark = pytest.mark.usefixtures("quiet_runtime")


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return shared_codegen(tmp_path_factory)


def run(ctrl, speed, refs, spike=None, seed=1):
    """Closed loop by hand: the plant turns at 1500 rpm, the controller is told ``speed[k]``
    and sees the measurement plus ``spike(k)``. Returns (actions, true currents)."""
    # an ideal inverter: the speed screen is under test, not the bare MPCs' dead-time error
    plant = PMSMPlant(PMSMTruth(), delay_steps=1, noise_std=0.5, seed=seed, inverter=None)
    y = plant.reset()
    ctrl.reset()
    acts, true = [], []
    for k, ref in enumerate(refs):
        if spike is not None:
            y = y + spike(k)
        a = ctrl.step(y, ref, np.array([speed[k]]))
        y = plant.step(a.u, W_1500)
        acts.append(a)
        true.append(plant.i_true)
    return acts, np.array(true)


def profile(k0, n, good=200):
    """References (a step half-way through the glitch) and the glitch-free speed."""
    T = k0 + n + good
    refs = np.tile([-40.0, 150.0], (T, 1))
    refs[k0 + n // 2:] = [-60.0, 220.0]
    return refs, np.full(T, W_1500)


# ----------------------------------------------------------------------------- rules
def test_exogenous_screen_rules():
    scr = ExogenousScreen(np.array([100.0]), np.array([10.0]), max_run=3)
    st = {"good": None, "gap": 1, "run": 0, "total": 0}
    w, f = scr.screen(np.array([500.0]), st)  # first sample, out of range: nothing plausible
    assert f and w.tolist() == [0.0] and st["good"] is None
    w, f = scr.screen(np.array([50.0]), st)  # no rate bound without a plausible speed
    assert not f and w.tolist() == [50.0]
    for _ in range(10):  # above the limit: replaced however long it lasts, never accepted
        w, f = scr.screen(np.array([-101.0]), st)
        assert f and w.tolist() == [50.0]
    assert st["total"] == 11 and st["gap"] == 11
    w, f = scr.screen(np.array([-55.0]), st)  # 105 in 11 samples: within 11 x 10
    assert not f and st["gap"] == 1 and st["run"] == 0
    # 35 in one sample: above 1 x 10, 2 x 10 and 3 x 10; the 3rd in a row is accepted
    seq = [scr.screen(np.array([-20.0]), st) for _ in range(4)]
    assert [f for _, f in seq] == [True, True, True, False]
    assert [w.tolist() for w, _ in seq] == [[-55.0], [-55.0], [-20.0], [-20.0]]
    assert st["good"].tolist() == [-20.0] and st["run"] == 0
    s = RTISettings(speed_max=W_MAX)
    scr = ExogenousScreen.from_settings(s, 1)
    assert scr.limit.tolist() == [1.5 * W_MAX] and scr.step.tolist() == [1.0 * W_MAX]
    assert ExogenousScreen.from_settings(RTISettings(), 1) is None  # no motor: no limit
    assert ExogenousScreen.from_settings(RTISettings(speed_max=W_MAX,
                                                     plausibility_check=False), 1) is None
    with pytest.raises(ConfigError, match="speed_step"):
        RTISettings(speed_step=-1.0)


def test_a_nan_prediction_reaches_nothing():
    chk = PlausibilityCheck(0.5, 2.0, 40.0, 600.0)
    y, u = np.array([10.0, 20.0]), np.zeros(2)
    assert chk.verdict(y, np.array([np.nan, 0.0]), U_MAX, u) == REACH
    assert chk.verdict(y, np.array([np.inf, 0.0]), U_MAX, u) == REACH
    assert chk.verdict(y, y, U_MAX, u) is None
    assert chk.verdict(np.array([700.0, 0.0]), None, U_MAX, u) == RANGE


# ------------------------------------------------------------------------ closed loop
def controllers(model, cache, **kw):
    """The three MPCs of the same screen settings (small horizon)."""
    common = {"horizon": 6, "speed_max": W_MAX, **kw}
    return {
        "rti-py": RTIController(model, RTISettings(linearization="casadi", **common),
                                U_MAX, I_MAX),
        "rti-c": CompiledRTIController(model, RTISettings(codegen_dir=cache, **common),
                                       U_MAX, I_MAX),
        "nmpc": NMPC(model, NMPCSettings(**common), U_MAX, I_MAX),
    }


@needs_gcc
@pytest.mark.slow
def test_speed_glitches_leave_the_good_samples_alone(nominal_model, cache):
    # issue #24: a glitch of the measured speed made every MPC flag (and then raise on) the
    # good current samples after it; now the speed is screened: at most 5 of the 200 good
    # samples after each glitch flagged, their RMSE within 1 A of a glitch-free run
    k0 = 30
    for name, ctrl in controllers(nominal_model, cache).items():
        for value, n in GLITCHES:
            refs, speed = profile(k0, n)
            free, i_free = run(ctrl, speed, refs)
            speed[k0:k0 + n] = value
            acts, i_true = run(ctrl, speed, refs)
            good = slice(k0 + n, len(refs))
            flagged = sum(a.info["implausible"] or a.info["exogenous_implausible"]
                          for a in acts[good])
            assert flagged <= 5, (name, value, n)
            assert [a.info["exogenous_implausible"] for a in acts[k0:k0 + n]] == [True] * n
            assert acts[-1].info["exogenous_implausible_total"] == n
            rmse = [np.sqrt(np.mean(np.sum((i[good] - refs[good]) ** 2, axis=1)))
                    for i in (i_true, i_free)]
            # not worse by more than 1 A: while the speed is screened out the estimate holds,
            # which here also keeps it out of the reference step's transient inside the
            # glitch (rti-py, 3e4 x 10: 3.06 A against 7.51 A glitch-free, measured)
            assert rmse[0] - rmse[1] < 1.0, (name, value, n, rmse)


@needs_gcc
def test_speed_screen_and_reanchoring_equal_in_python_and_c(nominal_model, cache):
    # the same loop to 1e-6 A and the same flags: a speed above the limit (replaced), a speed
    # step within the limit but above the rate bound (replaced 4 times, accepted on the 5th),
    # and a persistent 300 A offset of the current sensor (out of reach 4 times, re-anchored
    # on the 5th: the estimate restarts, no SolverError)
    # After the re-anchorings the QPs are hard (up to 47,000 ADMM iterations): at 1e-7 the two
    # OSQPs part by 1e-3 A near their iteration limit, at 1e-9 they agree to 1e-7 A (measured)
    s = RTISettings(codegen_dir=cache, horizon=5, speed_max=W_MAX, speed_step=0.05,
                    osqp_eps_abs=1e-9, osqp_eps_rel=1e-9, osqp_max_iter=200000)
    py = RTIController(nominal_model, s, U_MAX, I_MAX)
    c = CompiledRTIController(nominal_model, s, U_MAX, I_MAX, form="sparse")
    T = 160
    refs = np.tile([-40.0, 150.0], (T, 1))
    speed = np.full(T, W_1500)
    speed[20:23] = 3.0 * W_MAX
    # the controller's speed steps by 0.27 W_MAX (the plant's stays): above 1..5 x 0.05 W_MAX
    speed[60:] = W_1500 + 0.27 * W_MAX
    offset = lambda k: np.array([0.0, 300.0]) if k >= 100 else np.zeros(2)  # noqa: E731
    out = {}
    for name, ctrl in (("py", py), ("c", c)):
        out[name] = run(ctrl, speed, refs, spike=offset)
    (a_py, i_py), (a_c, i_c) = out["py"], out["c"]
    assert np.abs(i_c - i_py).max() < 1e-6
    for key in ("implausible", "reanchored", "exogenous_implausible", "exogenous_reanchored"):
        f_py, f_c = [a.info[key] for a in a_py], [a.info[key] for a in a_c]
        assert f_c == f_py, key
        assert all(type(f) is bool for f in f_c)
    w_flags = [k for k, a in enumerate(a_c) if a.info["exogenous_implausible"]]
    assert w_flags == [20, 21, 22, 60, 61, 62, 63, 64]
    # the 5th speed in a row above the rate bound is accepted: the screen re-anchors on it
    assert [k for k, a in enumerate(a_c) if a.info["exogenous_reanchored"]] == [64]
    i_flags = [k for k, a in enumerate(a_c) if a.info["implausible"]]
    assert i_flags == [100, 101, 102, 103, 104]
    assert [k for k, a in enumerate(a_c) if a.info["reanchored"]] == [104]
    for a in (a_py[104], a_c[104]):
        assert a.info["reanchor_total"] == 1 and np.all(a.info["disturbance"] == 0.0)
    assert a_c[-1].info["exogenous_implausible_total"] == 8
    assert all(a.status == "ok" for a in a_c)


@needs_gcc
def test_without_the_speed_screen_the_current_screen_does_not_latch(nominal_model, cache):
    # the failure: a 1e6 rad/s speed sample runs the prediction off (to 1e8 A and
    # beyond); every good sample after it was judged against that prediction. Now the
    # max_implausible-th re-anchors, and nothing raises (the Python and the compiled RTI; the
    # NMPC's solver fails on the glitch sample's absurd initial state and the 4 predicted
    # through after it: its 5th failed solve raises, as max_failures says)
    k0 = 30
    refs, speed = profile(k0, 1)
    speed[k0] = 1e6
    ctrls = controllers(nominal_model, cache, speed_max=0.0)
    for name in ("rti-py", "rti-c"):
        ctrl = ctrls[name]
        acts, _ = run(ctrl, speed, refs)
        flags = [a.info["implausible"] for a in acts[k0 + 1:]]
        assert 1 <= sum(flags) <= 5, name  # the glitch moved the prediction; no latch
        assert not any(a.info["exogenous_implausible"] for a in acts), name


# ------------------------------------------------------------------- the campaign
@needs_gcc
@pytest.mark.slow
def test_the_glitch_campaign_judges_against_the_glitch_free_run(nominal_model, tmp_path):
    # campaigns.speed_glitch on small controllers: the standalone C library stepped with its
    # compiled-in defaults (the motor's speed limit written into them), and the Python RTI
    # without a speed screen, which the 1e6 glitch throws off (the verdict can fail)
    from icndm_mpc.campaigns.speed_glitch import LibraryStepper, glitch_table, run_glitch

    s = RTISettings(horizon=5)
    lib = LibraryStepper(nominal_model, s, P, tmp_path / "lib")
    r = run_glitch(lib, 1e6, 1, P, inverter=None)  # the held-out sample's effect alone
    assert r["done"] and r["flagged_good"] == 0 and r["speed_flagged_in_glitch"] == 1
    # the sample after the glitch is kept out of the estimator (its prediction used the
    # replaced speed): the two runs part by about 2e-5 A there, no longer bit for bit
    assert r["error_glitch"] is None and 0.0 < abs(r["rmse_excess_A"]) < 1e-3
    unscreened = RTIController(nominal_model, RTISettings(horizon=5, linearization="casadi"),
                               U_MAX, I_MAX)
    r0 = run_glitch(unscreened, 1e6, 1, P)
    assert not r0["done"] and r0["speed_flagged_in_glitch"] == 0
    assert r0["rmse_excess_A"] > 1.0 and 1 <= r0["flagged_good"] <= 5
    head, rows = glitch_table({"c-library": [r], "rti-py": [r0]})
    done = head.index("within 5 flags and 1 A")
    assert len(rows) == 2 and rows[0][done] == "yes" and rows[1][done] == "no"
    assert [row[head.index("outside the data region")] for row in rows] == ["-", "-"]  # no card
