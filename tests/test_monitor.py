"""The runtime model monitor (icndm_mpc.control.monitor, issue #24 item 3): its rules, and the
Python MPCs' diagnostics and adaptive tube."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import MODELS, with_bound

from icndm_mpc.control.monitor import (
    BIAS_FACTOR,
    DRIFT_MARGIN,
    DRIFT_WINDOWS,
    OUTSIDE,
    ModelMonitor,
)
from icndm_mpc.control.rti import RTIController
from icndm_mpc.control.settings import RTISettings
from icndm_mpc.plants.pmsm import PMSMParams, PMSMPlant, PMSMTruth
from icndm_mpc.plants.pmsm.inverter import TYPICAL

P = PMSMParams()
W_1500 = P.rpm_to_omega_e(1500.0)
CARD = {"model_error_bound": {"value": 1.0, "rms": 0.1},
        "data_region": {"x_low": [-400.0, -400.0], "x_high": [400.0, 400.0],
                        "u_low": [-170.0, -170.0, -1000.0], "u_high": [170.0, 170.0, 1000.0]}}

pytestmark = pytest.mark.usefixtures("quiet_runtime")


def test_the_rules():
    mon = ModelMonitor.from_card(CARD, 2, 1, 0.0, 10, 0.2)
    x, w = np.zeros(2), np.array([500.0])
    out = [mon.update(0.1, x, w) for _ in range(50)]
    assert all(o["model_monitor"] == "ok" for o in out) and mon.w_scale() == 1.0
    assert out[-1]["outside_data"] is False
    # residuals above w: the exceedance share passes 0.2 on the 3rd (1 - 0.9^3 = 0.27)
    out = [mon.update(3.0, x, w) for _ in range(3)]
    assert [o["model_monitor"] for o in out] == ["ok", OUTSIDE, OUTSIDE]
    assert mon.w_scale() == pytest.approx(3.0)  # the adaptive tube's w: the residual peak
    # a persistent bias within w: outside by the bias rule alone
    mon.reset()
    r = BIAS_FACTOR * 0.1 * 1.5
    out = [mon.update(r, x, w)["model_monitor"] for _ in range(30)]
    assert out[0] == "ok" and out[-1] == OUTSIDE and mon.share == 0.0
    assert mon.w_scale() == 1.0  # the peak is within w: the tube stays
    # the declared noise widens both rules; outside the data box is flagged
    noisy = ModelMonitor.from_card(CARD, 2, 1, 1.5, 10, 0.2)
    assert all(noisy.update(3.0, x, w)["model_monitor"] == "ok" for _ in range(30))
    assert noisy.update(None, x, np.array([1200.0]))["outside_data"] is True
    assert ModelMonitor.from_card({"certificate": {}}, 2, 1, 0.0, 10, 0.2) is None



def test_the_drift_level_is_the_cards_only_at_its_calibrated_averaging():
    # the card's drift_max was calibrated over drift_samples = DRIFT_WINDOWS x window: a monitor
    # that averages over as many takes DRIFT_MARGIN drift_max; another window (here 20 and 500
    # samples) falls back to the uncalibrated BIAS_FACTOR rms, as does a card without drift_max
    bound = {"value": 1.0, "rms": 0.1, "drift_max": 0.04, "drift_samples": DRIFT_WINDOWS * 10}
    card = {"model_error_bound": bound}
    assert ModelMonitor.from_card(card, 2, 1, 0.0, 10, 0.2).drift_level() == pytest.approx(
        DRIFT_MARGIN * 0.04)
    for window in (2, 50):
        mon = ModelMonitor.from_card(card, 2, 1, 0.0, window, 0.2)
        assert mon.drift_max == 0.0 and mon.drift_level() == pytest.approx(BIAS_FACTOR * 0.1)
    assert ModelMonitor.from_card(CARD, 2, 1, 0.0, 10, 0.2).drift_level() == pytest.approx(
        BIAS_FACTOR * 0.1)

def test_declared_noise_does_not_hide_a_bias():
    # the residual of a noisy sensor is n_k - A n_{k-1} (here A = 0.95 I) plus the model's
    # error: 2 A of Gaussian noise per axis, declared as nu = 7.43 A (exceeded with 1e-3), and
    # a 1 A bias within w. The bias rule's threshold carries 2 nu (15.5 A) and never fires;
    # the drift rule averages the signed residual, where the noise cancels, and flags the bias
    # alone; fed norms only (no vector) it stays silent, as the bias rule does
    from icndm_mpc.control.monitor import DRIFT_WINDOWS

    card = {"model_error_bound": {"value": 2.5, "rms": 0.13}}
    rng = np.random.default_rng(0)
    n = rng.normal(0.0, 2.0, (5000, 2))
    noise = n[1:] - 0.95 * n[:-1]
    x, w = np.zeros(2), np.array([500.0])

    def run(bias, vectors=True):
        mon = ModelMonitor.from_card(card, 2, 1, 7.43, 50, 0.2)
        flags = []
        for e in noise + bias:
            flags.append(mon.update(e if vectors else float(np.linalg.norm(e)), x, w)
                         ["model_monitor"] == OUTSIDE)
        return np.array(flags), mon

    healthy, mon = run(np.zeros(2))
    assert not healthy.any() and mon.bias < BIAS_FACTOR * 0.13 + 2 * 7.43
    assert mon.drift_threshold() == pytest.approx(BIAS_FACTOR * 0.13
                                                  + 4 * 7.43 / (DRIFT_WINDOWS * 50))
    drift, mon = run(np.array([0.8, -0.6]))
    first = int(np.argmax(drift))
    # flagged within 0.1 s (measured 61.5 ms, flickering for 14 samples as the mean crosses)
    # and from then on
    assert drift.any() and first * 1e-4 <= 0.1 and drift[first + 100:].all()
    assert mon.drift_norm() == pytest.approx(1.0, abs=0.15)
    assert not run(np.array([0.8, -0.6]), vectors=False)[0].any()


@pytest.mark.slow
def test_the_monitor_flags_a_drift_the_bound_still_covers():
    # the shipped ICNDM in the Python RTI, on the limit at 1500 rpm, the motor behind the
    # inverter of the model's data (its calibration plant): nominal plant never flagged;
    # r_s and psi_p -20 %: a one-step residual within w, flagged by the drift rule within
    # 80 ms (measured 43 ms: the residual's sixth harmonic, which the model cannot know,
    # needs the averaging); the same motor behind an ideal inverter, whose dead time the
    # model learned and which is not there, is flagged at once
    from icndm_mpc.campaigns.registry import shipped_model

    model = shipped_model(MODELS / "pmsm_icndm")
    assert "data_region" in model.card
    ref = np.array([-400 * np.sin(np.pi / 3), 400 * np.cos(np.pi / 3)])
    first = {}
    for drift, inverter in ((0.0, TYPICAL), (-0.2, TYPICAL), ("ideal", None)):
        k_drift = 0.0 if drift == "ideal" else drift
        p = dataclasses.replace(P, r_s=P.r_s * (1 + k_drift), psi_p=P.psi_p * (1 + k_drift))
        plant = PMSMPlant(PMSMTruth(p), delay_steps=1, seed=2, inverter=inverter)
        ctrl = RTIController(model, RTISettings(linearization="casadi", current_tightening=True,
                                                adaptive_tightening=True), P.u_max, P.i_max)
        y = plant.reset()
        first[drift] = None
        for k in range(800 if drift == -0.2 else 150):
            a = ctrl.step(y, ref, np.array([W_1500]))
            y = plant.step(a.u, W_1500)
            assert np.linalg.norm(plant.i_true) <= P.i_max
            if a.info["model_monitor"] == OUTSIDE and first[drift] is None:
                first[drift] = k
            assert a.info["monitor_residual"] is None \
                or a.info["monitor_residual"] < a.info["tube_w"] or drift == "ideal"
        assert a.info["tube_w"] == pytest.approx(model.card["model_error_bound"]["value"]) \
            or drift == "ideal"
    assert first[0.0] is None
    assert first[-0.2] is not None and first[-0.2] * 1e-4 <= 80e-3
    assert first["ideal"] is not None and first["ideal"] * 1e-4 <= 5e-3


@pytest.mark.parametrize("kind", ["rti", "nmpc"])
def test_the_adaptive_tube_grows_in_the_python_mpcs(kind):
    # the ICNDM's certificate with a bound far below the nominal model's error on the
    # saturating truth (bound to a fresh nominal model here on purpose): outside its envelope,
    # the tube takes the residual peak, the tightened bounds move, reset restores them
    import json

    from icndm_mpc.control.mpc import NMPC
    from icndm_mpc.control.settings import NMPCSettings
    from icndm_mpc.export import to_casadi
    from icndm_mpc.plants.pmsm import PMSMNominal

    card = json.loads((MODELS / "pmsm_icndm" / "card.json").read_text())
    card = with_bound(card, value=0.05, rms=0.01)
    model = to_casadi(PMSMNominal())
    model.update_card(weights_sha256=card["certificate"]["weights_sha256"])
    kw = {"horizon": 5, "current_tightening": True, "adaptive_tightening": True}
    ctrl = (RTIController(model, RTISettings(linearization="casadi", **kw), P.u_max, P.i_max,
                          card=card) if kind == "rti" else
            NMPC(model, NMPCSettings(**kw), P.u_max, P.i_max, card=card))
    limits0 = ctrl.tube.limits.copy()
    plant = PMSMPlant(PMSMTruth(), delay_steps=1, seed=2)
    y = plant.reset()
    for _ in range(60):
        a = ctrl.step(y, np.array([-150.0, 250.0]), np.array([W_1500]))
        y = plant.step(a.u, W_1500)
    assert a.info["model_monitor"] == OUTSIDE and a.info["tube_w"] > 0.05 * 1.5
    assert np.all(ctrl.tube.limits < limits0) and ctrl.tube.limits[-1] > 0
    assert a.info["tube_at_limit"] in (True, False)
    if kind == "rti":
        np.testing.assert_allclose(ctrl._cur_shift[1], ctrl._Ec[ctrl._cur_shift[0]]
                                   * (1 - ctrl.tube.scaled_sq))
    else:
        np.testing.assert_array_equal(ctrl._ubg[2 * 5 + 5:], ctrl.tube.scaled_sq)
    ctrl.reset()
    np.testing.assert_array_equal(ctrl.tube.limits, limits0)


def test_the_adaptive_tube_stops_short_of_the_limit():
    # a residual peak the tube cannot take (c_N would pass i_max): the largest scale that
    # keeps 10 % of the last stage's limit, flagged tube_at_limit
    import json

    from icndm_mpc.export import to_casadi
    from icndm_mpc.plants.pmsm import PMSMNominal

    card = json.loads((MODELS / "pmsm_icndm" / "card.json").read_text())
    model = to_casadi(PMSMNominal())
    model.update_card(weights_sha256=card["certificate"]["weights_sha256"])
    ctrl = RTIController(model, RTISettings(linearization="casadi", horizon=5,
                                            current_tightening=True, adaptive_tightening=True),
                         P.u_max, P.i_max, card=card)
    ctrl.monitor.update(200.0, np.zeros(2), np.array([W_1500]))  # outside at once: w x 136
    ctrl.monitor.share = 1.0
    info = ctrl._monitor(np.zeros(2), None, False, np.zeros(2), np.array([W_1500]))
    assert info["tube_at_limit"] is True
    np.testing.assert_allclose(ctrl.tube.limits[-1], 0.1 * P.i_max, rtol=1e-9)
