"""The runtime model monitor in the compiled RTI (templates/icndm_rti_monitor.c, issue #24
item 3): the same statistics, flags and adaptive tube as the Python MPCs' (control.monitor,
MPCBase._monitor), in the wrapper's Action.info, and in the standalone harness's output."""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
import subprocess

import numpy as np
import pytest
from conftest import MODELS, calibration_inverter, shared_codegen, with_bound

from icndm_mpc._core.errors import ConfigError
from icndm_mpc.control.compiled import CompiledRTIController, monitoring
from icndm_mpc.control.monitor import OUTSIDE
from icndm_mpc.control.rti import RTIController
from icndm_mpc.control.settings import RTISettings
from icndm_mpc.plants.pmsm import PMSMParams, PMSMPlant, PMSMTruth

P = PMSMParams()
W_1500 = P.rpm_to_omega_e(1500.0)

pytestmark = [pytest.mark.skipif(shutil.which("gcc") is None, reason="needs a C compiler"),
              pytest.mark.usefixtures("quiet_runtime")]


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return shared_codegen(tmp_path_factory)


@pytest.fixture(scope="module")
def tight_card():
    """The shipped ICNDM's certificate with a bound far below the nominal model's error on
    the saturating truth (w = 0.01 A: outside at once, the tube grows to its limit) and a
    data box that the loop leaves (i_q > 200 A, and the speed above 1.2 x 1500 rpm), bound
    to a fresh nominal model on purpose (as tests/test_monitor.py)."""
    from icndm_mpc.export import to_casadi
    from icndm_mpc.plants.pmsm import PMSMNominal

    card = json.loads((MODELS / "pmsm_icndm" / "card.json").read_text())
    # the propagated tube of that w alone: the shipped card's calibrated m-step bounds (of the
    # ICNDM, not of this model) would cap it
    card = with_bound(card, ("m_step", "sensitivity"), value=0.01, rms=0.0025)
    card["data_region"] = {"x_low": [-300.0, -300.0], "x_high": [300.0, 200.0],
                           "u_low": [-200.0, -200.0, 0.0], "u_high": [200.0, 200.0, 1.2 * W_1500]}
    model = to_casadi(PMSMNominal())
    model.update_card(weights_sha256=card["certificate"]["weights_sha256"])
    return model, card


def settings(cache, **kw):
    base = {"codegen_dir": cache, "horizon": 5, "current_tightening": True,
            "adaptive_tightening": True, "monitor_window": 10, "measurement_noise": 0.3,
            "qp_solver": "osqp", "qp_form": "sparse"}
    return RTISettings(**{**base, **kw})


REFS = np.repeat([[-150.0, 250.0], [-50.0, 100.0], [-250.0, 300.0]], 100, axis=0)


def speed(k):
    return np.array([W_1500 if k < 250 else 1.3 * W_1500])


def test_the_c_monitor_replays_the_python_monitor(tight_card, cache):
    # the C controller's closed loop; each sample's residual, state and speed fed to the
    # Python RTI's monitor (ModelMonitor.update and MPCBase._monitor's adaptive tube): the
    # same statistics, flags, scale and margins (measured: statistics equal to the bit,
    # margins within 4.3e-13 A). A 30 A offset on i_d for samples 120-124 (plausible: within
    # the screen's reach) makes a residual peak the tube cannot take: the clamp at 10 % of
    # the last stage's noise-only limit
    model, card = tight_card
    s = settings(cache)
    c = CompiledRTIController(model, s, P.u_max, P.i_max, card=card)
    i_max, (c0, _) = P.i_max, monitoring.tube_parts(s.horizon, c.tube)
    py = RTIController(model, dataclasses.replace(s, linearization="casadi"), P.u_max, P.i_max,
                       card=card)
    plant = PMSMPlant(PMSMTruth(), delay_steps=1, noise_std=0.1, seed=2)
    y = plant.reset()
    seen = {"outside": 0, "outside_data": 0, "tube_at_limit": 0, "scales": set(), "clamped": 0}
    for k, ref in enumerate(REFS):
        a = c.step(y, ref, speed(k))
        st = c.monitor_stats()
        r = a.info["monitor_residual"]
        assert (r is None) == (k == 0)  # no prediction at the first sample
        e = np.array([0.0 if r is None else r, 0.0])
        out = py._monitor(e, None if r is None else np.zeros(2), a.info["implausible"], y,
                          speed(k))
        mon = py.monitor
        for key in ("model_monitor", "outside_data", "tube_at_limit"):
            assert a.info[key] == out[key], (k, key)
        assert st["samples_outside"] == mon.samples_outside
        np.testing.assert_allclose([st["share"], st["bias"], st["peak"], st["w_scale"]],
                                   [mon.share, mon.bias, mon.peak, py._w_scale],
                                   rtol=1e-12, atol=0)
        np.testing.assert_allclose(a.info["tube_w"], out["tube_w"], rtol=1e-12)
        np.testing.assert_allclose(st["margins"], py.tube.margins, rtol=0,
                                   atol=1e-12 * P.i_max)
        np.testing.assert_allclose(a.info["monitor_share"], mon.share, rtol=1e-12)
        seen["outside"] += a.info["model_monitor"] == OUTSIDE
        seen["outside_data"] += a.info["outside_data"]
        seen["tube_at_limit"] += a.info["tube_at_limit"]
        seen["scales"].add(st["w_scale"])
        cap = i_max - 0.1 * (i_max - c0[-1])  # the last stage's margin at the capped scale
        seen["clamped"] += abs(st["margins"][-1] - cap) < 1e-9
        assert st["margins"][-1] <= cap + 1e-9  # never looser than the cap (monotone)
        y = plant.step(a.u, speed(k)[0]) + (np.array([30.0, 0.0]) if 119 <= k < 124 else 0.0)
        assert not a.info["implausible"]
    # every rule was exercised (the test can fail): outside, off the data, the tube grown in
    # steps of more than 5 % and held short of the limit
    assert 0 < seen["outside"] < len(REFS)
    assert 0 < seen["outside_data"] < len(REFS)
    # (the flag: the monitor asks for more than the cap; the tube stays at the cap until the
    # request falls 5 % below it: here every flagged sample is at the cap, and more are)
    assert 0 < seen["tube_at_limit"] <= seen["clamped"] and len(seen["scales"]) > 10
    # reset: the calibrated tube and fresh statistics
    c.reset()
    st = c.monitor_stats()
    assert st["w_scale"] == 1.0 and st["share"] == st["bias"] == st["peak"] == 0.0
    np.testing.assert_allclose(st["margins"], c.tube.margins, rtol=1e-12)


@pytest.mark.parametrize("solver, form", [  # DAQP's: its own library, compiled for it
    ("osqp", "sparse"), pytest.param("daqp", "condensed", marks=pytest.mark.slow)])
def test_the_adaptive_tube_in_closed_loop_equals_the_python_rti(tight_card, cache, solver, form):
    # both closed loops (the compiled one with OSQP's sparse QP or DAQP's condensed one;
    # the Python RTI's OSQP): the same currents, verdicts and adaptive margins in
    # every sample, with a bound (w = 0.5 A) that the tube grows from to 8.2 A and the
    # tightened rows active (|i| 254 A, last stage's limit down
    # to 140 A). The C margins are c0 + s cw, Python's kappa (s w geo + nu rho^m): equal to
    # ~1e-13 A, which ADMM's stopping test turns into loop differences of its tolerance
    # (measured 9e-4 A at eps 1e-7, 2.8e-6 A at 1e-9, 5.6e-8 A at 1e-11), hence 1e-11 here;
    # DAQP against that: 1.4e-7 A
    model, card = tight_card
    card = with_bound(card, value=0.5, rms=0.125)
    refs = np.repeat([[-50.0, 100.0], [-150.0, 200.0], [0.0, -150.0]], 100, axis=0)
    s = settings(cache, osqp_eps_abs=1e-11, osqp_eps_rel=1e-11, osqp_max_iter=40000,
                 qp_solver=solver, qp_form=form)

    def loop(ctrl):
        plant = PMSMPlant(PMSMTruth(), delay_steps=1, seed=4)
        y = plant.reset()
        rows = []
        for k, ref in enumerate(refs):
            a = ctrl.step(y, ref, speed(k))
            y = plant.step(a.u, speed(k)[0])
            margins = (ctrl.monitor_stats()["margins"] if isinstance(ctrl, CompiledRTIController)
                       else ctrl.tube.margins)
            rows.append((plant.i_true.copy(), margins.copy(), a.info["model_monitor"],
                         a.info.get("tube_at_limit"), a.info.get("tube_w")))
        return rows

    py = loop(RTIController(model, dataclasses.replace(s, linearization="casadi", qp_solver="osqp",
                                                       qp_form="sparse"), P.u_max, P.i_max,
                            card=card))
    c = loop(CompiledRTIController(model, s, P.u_max, P.i_max, card=card))
    assert max(np.abs(a[0] - b[0]).max() for a, b in zip(py, c, strict=True)) < 1e-6
    assert [r[2:4] for r in py] == [r[2:4] for r in c]
    for a, b in zip(py, c, strict=True):
        np.testing.assert_allclose(b[1], a[1], rtol=1e-8)
    # grown tenfold; never held at the limit here (the replay test above clamps)
    assert max(r[4] for r in c) > 10 * 0.5 and not any(r[3] for r in c)
    # the calibrated tube alone (no adaptive tightening) runs another loop
    off = loop(CompiledRTIController(model, dataclasses.replace(s, adaptive_tightening=False),
                                     P.u_max, P.i_max, card=card))
    # another loop: by 0.52 A at most (measured; the parity above is 1e-6 A)
    assert max(np.abs(a[0] - b[0]).max() for a, b in zip(off, c, strict=True)) > 0.25
    assert all(r[4] is None for r in off)


def test_the_monitor_off_and_a_bad_monitor_setting(tight_card, cache, monkeypatch):
    model, card = tight_card
    # model_monitor = false, or a card without a calibrated bound: no entries (as in Python)
    quiet = CompiledRTIController(model, settings(cache, model_monitor=False), P.u_max,
                                  P.i_max, card=card)
    a = quiet.step(np.zeros(2), np.array([-50.0, 100.0]), speed(0))
    assert "model_monitor" not in a.info and not quiet.monitor_stats()["active"]
    bare = CompiledRTIController(model, settings(cache, current_tightening=False),
                                 P.u_max, P.i_max, card={"certificate": card["certificate"]})
    assert "model_monitor" not in bare.step(np.zeros(2), np.zeros(2), speed(0)).info
    # without the tube the monitor runs, the adaptive tube does not
    plain = CompiledRTIController(model, settings(cache, current_tightening=False), P.u_max,
                                  P.i_max, card=card)
    info = plain.step(np.zeros(2), np.zeros(2), speed(0)).info
    assert info["model_monitor"] == "ok" and "tube_w" not in info
    assert plain.monitor_stats()["active"] and not plain.monitor_stats()["adaptive"]
    # icndm_rti_init refuses a monitor setting out of range (an alarm share of 1.5)
    real = monitoring.monitor_values

    def bad(*args, **kw):
        return {**real(*args, **kw), "monitor_alarm": 1.5}

    monkeypatch.setattr(monitoring, "monitor_values", bad)
    with pytest.raises(ConfigError, match=r"the compiled controller refused monitor_alarm: "
                                          r"expected in \(0, 1\), got 1.5"):
        CompiledRTIController(model, settings(cache), P.u_max, P.i_max, card=card)


@pytest.mark.slow
def test_icndm_rti_flags_a_drift_as_icndm_rti_py(tmp_path):
    # the registry's icndm-rti (compiled, DAQP) and icndm-rti-py (Python, OSQP) with the tube
    # and the adaptive tightening, on the limit at 1500 rpm: nominal plant never flagged;
    # r_s and psi_p -20 %: flagged by the drift rule within one sample of each other, within
    # 80 ms (the model's residual carries the inverter's sixth harmonic, which it cannot know:
    # the drift needs the rule's averaging). The two loops differ by up to 0.03 A (DAQP's
    # exact QP against OSQP's eps 1e-3 in rti.toml), which moves the residual mean the rule
    # averages: it may cross its threshold one sample apart, hence the one-sample allowance.
    # The plant is behind
    # the inverter of the model's training data (its calibration plant): behind another, the
    # inverter's difference is a model error of its own, not the drift under test
    from icndm_mpc._core.resources import RESOURCES
    from icndm_mpc.campaigns.registry import build_controller

    text = (RESOURCES / "controllers" / "rti.toml").read_text()
    for key, new in (("current_tightening", "true"), ("adaptive_tightening", "true"),
                     ("codegen_dir", json.dumps(str(tmp_path / "cache")))):
        text, n = re.subn(rf"(?m)^{key} = \S+", f"{key} = {new}", text)
        assert n == 1
    (tmp_path / "rti.toml").write_text(text)
    ref = np.array([-400 * np.sin(np.pi / 3), 400 * np.cos(np.pi / 3)])
    first = {}
    for name in ("icndm-rti", "icndm-rti-py"):
        ctrl = build_controller(name, P, settings_dir=tmp_path)
        assert isinstance(ctrl, CompiledRTIController) == (name == "icndm-rti")
        for drift in (0.0, -0.2):
            p = dataclasses.replace(P, r_s=P.r_s * (1 + drift), psi_p=P.psi_p * (1 + drift))
            plant = PMSMPlant(PMSMTruth(p), delay_steps=1, seed=2,
                              inverter=calibration_inverter())
            y = plant.reset()
            ctrl.reset()
            first[name, drift] = None
            for k in range(800 if drift else 150):
                a = ctrl.step(y, ref, np.array([W_1500]))
                y = plant.step(a.u, W_1500)
                assert np.linalg.norm(plant.i_true) <= P.i_max
                if a.info["model_monitor"] == OUTSIDE and first[name, drift] is None:
                    first[name, drift] = k
            assert a.info["outside_data"] is False
    assert first["icndm-rti", 0.0] is None and first["icndm-rti-py", 0.0] is None
    c, py = first["icndm-rti", -0.2], first["icndm-rti-py", -0.2]
    assert c is not None and py is not None and c * 1e-4 <= 80e-3
    assert abs(c - py) <= 1, (c, py)


def test_declared_noise_hides_no_drift_in_python_and_c(cache):
    # the shipped ICNDM with the calibrated tube on the limit at 1500 rpm, 2 A of sensor noise
    # per axis declared (measurement_noise = 7.43 A): r_s and psi_p 20 % low are flagged by
    # the drift rule (in both at the same sample; 21.7 ms in the stress report's noise-drift
    # table), the nominal plant with the same noise never; the sparse OSQP form at tight
    # tolerances makes the two loops the same, so the drift statistics agree to the QPs'
    # tolerance
    from icndm_mpc.campaigns.registry import shipped_model

    model = shipped_model(MODELS / "pmsm_icndm")
    s = RTISettings(codegen_dir=cache, qp_solver="osqp", qp_form="sparse",
                    current_tightening=True, measurement_noise=7.43, osqp_eps_abs=1e-9,
                    osqp_eps_rel=1e-9, osqp_max_iter=20000, linearization="casadi")
    ref = np.array([-400 * np.sin(np.pi / 3), 400 * np.cos(np.pi / 3)])
    got = {}
    for name in ("py", "c"):
        for drift in (0.0, -0.2):
            ctrl = (RTIController(model, dataclasses.replace(s, backend="python"), P.u_max,
                                  P.i_max) if name == "py"
                    else CompiledRTIController(model, s, P.u_max, P.i_max))
            p = dataclasses.replace(P, r_s=P.r_s * (1 + drift), psi_p=P.psi_p * (1 + drift))
            plant = PMSMPlant(PMSMTruth(p), delay_steps=1, seed=2,
                              inverter=calibration_inverter(), noise_std=2.0)
            y, flags, stat = plant.reset(), [], []
            for _ in range(800):
                a = ctrl.step(y, ref, np.array([W_1500]))
                y = plant.step(a.u, W_1500)
                flags.append(a.info["model_monitor"] == OUTSIDE)
                stat.append(a.info["monitor_drift"])
                assert a.info["monitor_bias"] < 2 * 7.43  # the bias rule: blind under noise
            got[name, drift] = (np.array(flags), np.array(stat))
            if name == "c":  # the statistics the C step returns: the same drift
                assert ctrl.monitor_stats()["drift"] == pytest.approx(stat[-1], abs=1e-12)
    for name in ("py", "c"):
        assert not got[name, 0.0][0].any()
        assert got[name, -0.2][0].any()
    np.testing.assert_allclose(got["c", -0.2][1], got["py", -0.2][1], atol=1e-6)
    first = [int(np.argmax(got[n, -0.2][0])) for n in ("py", "c")]
    assert abs(first[0] - first[1]) <= 1


@pytest.mark.slow
def test_the_harness_prints_the_monitor_verdict(tmp_path):
    # the standalone harness (constant-inductance plant, reference steps) with the shipped
    # ICNDM and its card: a monitor line whose counts are those of the same closed loop run
    # through the Python wrapper of the same C (built with other flags: equal to rounding)
    from icndm_mpc.campaigns.registry import shipped_model
    from icndm_mpc.control.compiled.standalone import REFERENCE_STEPS, motor_params, write_library
    from icndm_mpc.export import to_casadi
    from icndm_mpc.plants.pmsm import PMSMNominal

    model = shipped_model(MODELS / "pmsm_icndm")
    params = motor_params(MODELS / "pmsm_icndm")
    s = RTISettings(codegen_dir=str(tmp_path / "cache"), speed_max=float(params.omega_e_max))
    out = write_library(model, s, tmp_path / "lib", params=params, yardstick=False)
    subprocess.run(["sh", str(out / "build.sh")], check=True, capture_output=True, timeout=300)
    steps = 2000
    proc = subprocess.run([str(out / "closed_loop"), str(steps)], check=True,
                          capture_output=True, text=True, timeout=120)
    m = re.search(r"^monitor=(ok|outside) samples_outside=(\d+) first_outside=(-?\d+) "
                  r"outside_data=(\d+) tube_at_limit=0 share=\S+ bias_A=\S+ peak_A=\S+ "
                  r"tube_w_A=(\S+)$", proc.stdout, re.M)
    assert m, proc.stdout
    verdict, n_out, first, n_off = m.group(1), *map(int, m.group(2, 3, 4))
    assert float(m.group(5)) == pytest.approx(model.card["model_error_bound"]["value"], 1e-4)
    # the same loop in Python: the harness's plant, delay and inverter circle
    motor = PMSMNominal(params=params)
    plant = to_casadi(motor).discrete(s.ts)
    ctrl = CompiledRTIController(model, s, motor.u_max, motor.i_max)
    x, pending, flags = np.zeros(2), np.zeros(2), []
    w = np.array([float(params.omega_e_nom)])
    for k in range(steps):
        a = ctrl.step(x, np.array(REFERENCE_STEPS[(k // 200) % len(REFERENCE_STEPS)]), w)
        flags.append((a.info["model_monitor"] == OUTSIDE, a.info["outside_data"]))
        v = a.u * min(1.0, motor.u_max / max(np.hypot(*a.u), 1e-300))
        x = np.asarray(plant(x, np.r_[pending, w])).ravel()
        pending = v
    py_out = sum(f[0] for f in flags)
    py_first = next((k for k, f in enumerate(flags) if f[0]), -1)
    assert verdict == ("outside" if py_out else "ok")
    assert abs(n_out - py_out) <= 2 and abs(first - py_first) <= 1, (n_out, py_out, first,
                                                                    py_first)
    assert n_off == sum(f[1] for f in flags)


def test_codegen_writes_a_library_with_the_tube_and_the_adaptive_tube(tmp_path):
    # the harness's yardstick (the exact model, no card) is generated without the card's
    # claims: codegen with the tube on works, and the library's defaults carry the tube's
    # margins and, for the default motor's model, the mechanics' speed-rate bound
    from icndm_mpc._core.resources import RESOURCES
    from icndm_mpc.cli import main
    from icndm_mpc.plants.motor import load_motor

    text = (RESOURCES / "controllers" / "rti.toml").read_text()
    for key in ("current_tightening", "adaptive_tightening"):
        text, n = re.subn(rf"(?m)^{key} = \S+", f"{key} = true", text)
        assert n == 1
    (tmp_path / "rti.toml").write_text(text)
    out = tmp_path / "lib"
    assert main(["codegen", str(MODELS / "pmsm_icndm"), "--controller",
                 str(tmp_path / "rti.toml"), "--out", str(out)]) == 0
    data = (out / "icndm_rti_data.c").read_text()
    motor = load_motor()
    assert f"{{{2.0 * motor.speed_rate():.17g}}}" in data  # speed_safety 2 x the mechanics
    card = json.loads((MODELS / "pmsm_icndm" / "card.json").read_text())
    assert f"{card['model_error_bound']['value']:.17g}" in data  # the monitor's w
    assert (out / "yardstick" / "icndm_rti_data.c").is_file()
