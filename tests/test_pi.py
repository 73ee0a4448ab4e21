"""PI current controller: design checked with python-control, closed loop on the nominal PMSM."""

from __future__ import annotations

import math
import warnings

import control
import numpy as np
import pytest

from icndm_mpc._core.errors import ConfigError, NonFiniteError, ShapeError
from icndm_mpc._core.resources import RESOURCES
from icndm_mpc.closedloop.metrics import limit_violations, step_metrics
from icndm_mpc.closedloop.sim import SimSettings, closed_loop
from icndm_mpc.control.base import Controller
from icndm_mpc.control.pi import PIController, PIDesign, design_pi, limit_voltage
from icndm_mpc.control.settings import PISettings
from icndm_mpc.plants.pmsm import PMSMNominal, PMSMParams, PMSMPlant

P = PMSMParams()
TS = 1e-4
REPO_TOML = str(RESOURCES / "controllers" / "pi.toml")


def _independent_step_bandwidth(d: PIDesign) -> tuple[float, float]:
    """Rebuild the loop from the gains alone and measure (bandwidth, phase margin)."""
    plant = control.c2d(control.tf([1.0], [d.L, d.R]), d.ts, method="zoh")
    pi = control.tf([d.kp + d.ki * d.ts, -d.kp], [1.0, -1.0], d.ts)
    delay = control.tf([1.0], [1.0] + [0.0] * d.delay_steps, d.ts)
    loop = pi * delay * plant
    closed = control.feedback(loop, 1)
    t = np.arange(0.0, 20.0 / d.bandwidth_rad_s, d.ts)
    resp = control.step_response(closed, T=t)
    y = np.asarray(resp.outputs).reshape(-1)
    yf = float(control.dcgain(closed))

    def cross(level: float) -> float:
        i = int(np.nonzero(y >= level * yf)[0][0])
        return t[i - 1] + (level * yf - y[i - 1]) / (y[i] - y[i - 1]) * d.ts

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        _, pm, *_ = control.stability_margins(loop)
    return math.log(9.0) / (cross(0.9) - cross(0.1)), float(pm)


@pytest.mark.parametrize("L", [P.l_d, P.l_q])
@pytest.mark.parametrize("wb", [1000.0, 2000.0, 3000.0])
def test_gains_reproduce_designed_bandwidth(L: float, wb: float) -> None:
    d = design_pi(L, P.r_s, wb, TS, 1)
    bw, pm = _independent_step_bandwidth(d)
    assert abs(bw - wb) / wb < 0.05
    assert abs(d.measured_bandwidth_rad_s - bw) / bw < 1e-9
    assert d.phase_margin_deg == pytest.approx(pm, abs=1e-9)
    # The placed pole exp(-wb ts) is a closed-loop pole and dominates.
    p = math.exp(-wb * TS)
    assert min(abs(z - p) for z in d.closed_loop_poles) < 1e-9
    assert max(abs(z) for z in d.closed_loop_poles) == pytest.approx(p, rel=1e-9)
    assert d.overshoot_pct < 1e-6


def test_design_tends_to_continuous_imc_gains() -> None:
    # Kp = L wb, Ki = R wb in the limit ts -> 0 (the delay vanishes with it).
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # margin search on a stiff loop
        d = design_pi(P.l_q, P.r_s, 2000.0, 1e-7, 1)
    assert d.kp == pytest.approx(P.l_q * 2000.0, rel=1e-3)
    assert d.ki == pytest.approx(P.r_s * 2000.0, rel=1e-3)


def test_low_phase_margin_is_rejected() -> None:
    d = design_pi(P.l_d, P.r_s, 2000.0, TS, 1)
    with pytest.raises(ConfigError, match="phase margin") as info:
        design_pi(P.l_d, P.r_s, 2000.0, TS, 1, min_phase_margin_deg=d.phase_margin_deg + 1.0)
    assert f"{d.phase_margin_deg:.2f}" in str(info.value)
    with pytest.raises(ConfigError, match="phase margin"):
        PIController(P, PISettings(min_phase_margin_deg=d.phase_margin_deg + 1.0))
    # Each step of delay costs margin: a 75 deg floor passes with one step, fails with two.
    margins = [design_pi(P.l_d, P.r_s, 2000.0, TS, k).phase_margin_deg for k in (0, 1, 2)]
    assert margins[0] > margins[1] > margins[2]
    PIController(P, PISettings(min_phase_margin_deg=75.0, delay_steps=1))
    with pytest.raises(ConfigError, match="phase margin"):
        PIController(P, PISettings(min_phase_margin_deg=75.0, delay_steps=2))


def test_unreachable_bandwidth_is_rejected() -> None:
    # With one step of delay the loop k / (z (z - 1)) has its poles at p and 1 - p.
    with pytest.raises(ConfigError, match="too high"):
        design_pi(P.l_d, P.r_s, 8000.0, TS, 1)  # p < 1/2: not even dominant
    with pytest.raises(ConfigError, match="too high"):
        design_pi(P.l_d, P.r_s, 5000.0, TS, 1)  # 1 - p > p^2: no time-scale separation


def test_settings_from_repo_toml_and_unknown_keys(tmp_path) -> None:
    s = PISettings.from_toml(REPO_TOML)
    assert isinstance(s, PISettings)
    bad = tmp_path / "pi.toml"
    bad.write_text('bandwidth_rad_s = 1000.0\nbandwith_hz = 3.0\n')
    with pytest.raises(ConfigError, match="unknown key"):
        PISettings.from_toml(bad)
    with pytest.raises(ConfigError):
        PISettings(anti_windup="reset")
    with pytest.raises(ConfigError):
        PISettings(delay_steps=-1)
    with pytest.raises(ConfigError):
        PISettings(bandwidth_rad_s=float("nan"))


def test_limit_voltage_modes() -> None:
    u = 10.0
    inside = np.array([3.0, -4.0])
    for mode in ("d_priority", "scale"):
        assert np.array_equal(limit_voltage(inside, u, mode), inside)
    v = np.array([-8.0, 9.0])
    d = limit_voltage(v, u, "d_priority")
    assert d[0] == -8.0 and d[1] == pytest.approx(6.0, rel=1e-15)
    s = limit_voltage(v, u, "scale")
    assert np.hypot(*s) == pytest.approx(u, rel=1e-15)
    assert s[1] / s[0] == pytest.approx(v[1] / v[0], rel=1e-15)
    big_d = limit_voltage(np.array([25.0, 1.0]), u, "d_priority")
    assert np.array_equal(big_d, [10.0, 0.0])


def test_bad_measurement_raises() -> None:
    c = PIController(P)
    assert isinstance(c, Controller)
    with pytest.raises(NonFiniteError):
        c.step(np.array([np.nan, 0.0]), np.zeros(2), np.array([100.0]))
    with pytest.raises(NonFiniteError):
        c.step(np.zeros(2), np.array([0.0, np.inf]), np.array([100.0]))
    with pytest.raises(ShapeError, match=r"expected shape \(2\)"):
        c.step(np.zeros(3), np.zeros(2), np.array([100.0]))
    with pytest.raises(ShapeError):
        c.step(np.zeros(2), np.zeros(2), 100.0)


@pytest.fixture(scope="module")
def reachable_run():
    # i_d* = -40 A, i_q* = 60 A at 300 rad/s, held 0.4 s: six slow-mode (L_q / R) time constants.
    n = 4000
    ref = np.zeros((n, 2))
    ref[20:] = (-40.0, 60.0)
    ctrl = PIController(P, PISettings())
    # the design check: the nominal motor behind an ideal inverter (no dead time)
    plant = PMSMPlant(PMSMNominal(P), ts=1e-4, delay_steps=1, inverter=None)
    res = closed_loop(plant, ctrl, ref, np.full(n, 300.0), SimSettings(progress=False))
    return ctrl, res


def test_reachable_step_zero_steady_state_error(reachable_run) -> None:
    ctrl, res = reachable_run
    err = res.i_true[-100:] - res.i_ref[-1]
    assert np.max(np.abs(err)) < 1e-3  # A, on steps of 40 / 60 A
    # The fast part is the designed first-order lag: i_q reaches 63 % within ~1/wb + delay.
    k63 = int(np.nonzero(res.i_true[:, 1] >= 0.63 * 60.0)[0][0]) - 20
    assert k63 * TS < 1.0 / 2000.0 + 3 * TS
    # Steady state of the nominal plant: the feed-forward carries the speed terms, so the
    # integrators hold only the resistive drop R i*.
    assert np.allclose(ctrl.integral, P.r_s * res.i_ref[-1], atol=1e-4)
    assert limit_violations(res.v_cmd, P.u_max, tol=1e-9) == 0


def test_saturating_step_never_leaves_voltage_circle() -> None:
    # A 150 A step asks Kp * e = 267 V on q at once, beyond u_max = 173 V.
    n = 300
    ref = np.zeros((n, 2))
    ref[10:, 1] = 150.0
    res = closed_loop(PMSMNominal(P), PIController(P), ref, np.full(n, 500.0),
                      SimSettings(progress=False))
    norms = np.linalg.norm(res.v_cmd, axis=1)
    assert norms.max() == pytest.approx(P.u_max, rel=1e-12)  # the limit did bind
    assert limit_violations(res.v_cmd, P.u_max, tol=1e-9) == 0


def _field_weakening_run(anti_windup: str):
    # Nominal speed, i_d* = -100 A; i_q* = 250 A is beyond the voltage circle (v_d alone would
    # need omega L_q i_q = 283 V > 173 V), then back to a reachable 100 A.
    n = 600
    ref = np.tile([-100.0, 100.0], (n, 1))
    ref[100:300, 1] = 250.0
    ctrl = PIController(P, PISettings(anti_windup=anti_windup))
    res = closed_loop(PMSMNominal(P), ctrl, ref, np.full(n, P.omega_e_nom),
                      SimSettings(progress=False, i0=(-100.0, 100.0)))
    return res


def test_anti_windup_recovers_from_saturation() -> None:
    res = _field_weakening_run("clamping")
    assert limit_violations(res.v_cmd, P.u_max, tol=1e-9) == 0
    # While the reference is unreachable the voltage sits on the circle.
    assert np.allclose(np.linalg.norm(res.v_cmd[150:300], axis=1), P.u_max, rtol=1e-9)
    steps = step_metrics(res.i_ref[:, 1], res.i_true[:-1, 1], TS)
    assert [s.index for s in steps] == [100, 300]
    back = steps[1]
    assert back.settling_time_s < 5e-3  # 2 % band of the 150 A step back
    assert back.overshoot_pct < 5.0
    # Without anti-windup the integrator keeps i_q away from 100 A for the whole 30 ms left.
    wound = _field_weakening_run("none")
    unwound = step_metrics(wound.i_ref[:, 1], wound.i_true[:-1, 1], TS)[1]
    assert math.isnan(unwound.settling_time_s)
    # The d axis stays controlled throughout (d-axis priority).
    assert np.max(np.abs(res.i_true[:, 0] + 100.0)) < 40.0
