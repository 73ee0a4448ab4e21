"""Any motor's data: relative saturation defaults, all problems at once, nominal <= limits,
motor files, excitation scaled to the motor, controllers and scenarios built from a motor file."""

from __future__ import annotations

import argparse
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from icndm_mpc._core.errors import ConfigError
from icndm_mpc._core.resources import RESOURCES
from icndm_mpc.campaigns.registry import build_controller
from icndm_mpc.campaigns.scenario import PROFILE, reference_profile, scenario_motor
from icndm_mpc.plants.motor import DEFAULT_MOTOR, load_motor
from icndm_mpc.plants.pmsm import PMSMNominal, PMSMParams, PMSMTruth
from icndm_mpc.plants.pmsm.excitation import (
    DITHER_FRACTION,
    dither_amplitude,
    excitation_draws,
)
from icndm_mpc.plants.pmsm.flux import flux_linkage, nominal_flux_linkage
from icndm_mpc.plants.pmsm.params import (
    SATURATION_FIELDS,
    SATURATION_RATIOS,
    SHIPPED,
    resolve_params,
    scaled_default,
)

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = RESOURCES / "motors" / "example_48v.toml"
#: The unseen motor of issue #15 (only the given numbers; r_s, psi_p as in the example file).
M48 = dict(p=5, l_d=107e-6, l_q=150e-6, r_s=10e-3, psi_p=15e-3, i_max=155.0, u_dc=48.0,
           n_max=6000.0, i_nom=100.0, n_nom=3000.0)


def test_relative_defaults_reproduce_the_shipped_motor_bit_exactly():
    p = PMSMParams()
    for name, value in SHIPPED.items():
        assert getattr(p, name) == value, name  # == on float64: bit-exact
    for name, base in SATURATION_FIELDS.items():
        assert SHIPPED[base] * SATURATION_RATIOS[name] == SHIPPED[name]
    assert p.l_d * (0.30e-3 / 0.37e-3) == 0.30e-3
    assert p == PMSMParams(**p.to_dict()) == load_motor(DEFAULT_MOTOR).params
    assert p.saturated


def test_scaled_defaults_are_exact_for_the_shipped_motor_where_a_ratio_would_not_be():
    rng = np.random.default_rng(0)
    inexact = 0
    for value, ref in rng.uniform(1e-6, 1e3, (5000, 2)):
        value, ref = float(value), float(ref)
        assert scaled_default(value, ref, ref) == value  # the shipped motor: bit-exact
        inexact += ref * (value / ref) != value  # what `reference * ratio` would give
    assert inexact > 0  # the ratio form is not always exact: the order of operations matters
    assert scaled_default(0.30e-3, 107e-6, 0.37e-3) == pytest.approx(107e-6 * 30 / 37,
                                                                      rel=1e-15)


def test_unseen_motor_accepted_with_saturation_relative_to_its_own_inductances():
    p = PMSMParams(**M48)
    assert p.l_d_inf == pytest.approx(107e-6 * 0.30 / 0.37, rel=1e-15) and p.l_d_inf < p.l_d
    assert p.l_q_inf == pytest.approx(0.3 * 150e-6, rel=1e-15)
    assert p.i_sat_q == pytest.approx(0.475 * 155.0, rel=1e-15)
    # the nominal model, GEM's adapter and the PI only need the motor's own data
    assert PMSMNominal(p).motor_params == p and PMSMTruth(p).motor_params == p


def test_every_problem_reported_at_once_and_nominal_within_limits():
    with pytest.raises(ConfigError) as exc:
        PMSMParams(l_d=-1.0, i_nom=500.0, n_nom=5000.0, l_q_inf=2e-3, r_s=float("nan"))
    msg = str(exc.value)
    assert "5 problem(s)" in msg
    for part in ("l_d: expected", "r_s: expected", "l_q_inf: expected <= l_q",
                 "i_nom: expected <= i_max = 400, got 500", "n_nom: expected <= n_max"):
        assert part in msg
    PMSMParams(i_nom=400.0, n_nom=4000.0)  # equal to the limits is fine
    with pytest.raises(ConfigError, match="i_nom: expected <= i_max = 155"):
        PMSMParams(**{**M48, "i_nom": 160.0})


def test_resolve_params_keeps_relative_saturation_relative_and_absolute_absolute():
    p = resolve_params(None, {"l_d": 107e-6})
    assert p.l_d_inf == pytest.approx(107e-6 * SATURATION_RATIOS["l_d_inf"], rel=1e-15)
    assert p.l_q_inf == 0.36e-3
    q = resolve_params(None, {"l_q": 2.4e-3, "l_q_inf": 1e-3})
    assert q.l_q_inf == 1e-3 and q.l_cross == pytest.approx(2 * 0.05e-3, rel=1e-15)
    absolute = PMSMParams(l_d_inf=0.2e-3)  # not at the ratio: kept when l_d changes
    assert resolve_params(absolute, {"l_d": 0.4e-3}).l_d_inf == 0.2e-3


def test_motor_file_without_saturation_is_constant_inductance():
    m = load_motor(EXAMPLE)
    assert (m.name, m.ts, m.delay_steps, m.saturated) == ("example_48v", 1e-4, 1, False)
    assert not m.params.saturated and m.params.u_dc == 48.0 and m.params.p == 5
    i = np.random.default_rng(1).uniform(-155, 155, (50, 2))
    truth = np.stack(flux_linkage(i[:, 0], i[:, 1], m.params), 1)
    nominal = np.stack(nominal_flux_linkage(i[:, 0], i[:, 1], m.params), 1)
    np.testing.assert_allclose(truth, nominal, rtol=1e-12, atol=1e-15)


def test_motor_file_errors_name_the_problem(tmp_path):
    text = EXAMPLE.read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace("i_nom = 100.0", "i_nom = 200.0").replace("l_d = 107e-6",
                                                                            "l_d = -1.0"))
    with pytest.raises(ConfigError, match=r"bad.toml: PMSMParams: .*l_d: expected.*i_nom: "
                       r"expected <= i_max = 155, got 200"):
        load_motor(bad)
    bad.write_text(text.replace("p = 5 ", "p = 5\nq = 1 "))
    with pytest.raises(ConfigError, match=r"unknown keys \['q'\]"):
        load_motor(bad)
    bad.write_text(text + "\n[saturation]\nl_d_inf = 90e-6\n")
    with pytest.raises(ConfigError, match="missing keys"):
        load_motor(bad)


def test_excitation_amplitudes_scale_with_the_motor():
    shipped = PMSMParams()
    assert dither_amplitude(shipped) == 8.0  # the former absolute 8 V, exactly
    assert dither_amplitude(PMSMParams(**M48)) == pytest.approx(DITHER_FRACTION * 48 / 3**0.5,
                                                                rel=1e-15)
    p = PMSMParams(**M48)
    omega, ref, dither, _ = excitation_draws(np.random.default_rng(0), PMSMNominal(p), 6, 800)
    assert np.abs(dither).max() <= dither_amplitude(p) < 1.3  # V; 8 V would be 29 % of 27.7 V
    assert np.abs(dither).max() > 0.2 * dither_amplitude(p)
    assert np.hypot(ref[..., 0], ref[..., 1]).max() <= 0.95 * p.i_max
    assert np.abs(omega).max() <= p.omega_e_max * (1 + 1e-12)


def test_rated_draws_reach_the_rated_region_behind_the_inverter():
    # the training data's draws reach i_max and n_max in both directions, from the same
    # sequence of draws as the earlier reach, and keep the inverter's voltage loss free
    from icndm_mpc.plants.pmsm.excitation import inverter_headroom
    from icndm_mpc.plants.pmsm.flux import steady_state_voltage
    from icndm_mpc.plants.pmsm.inverter import TYPICAL, Inverter

    motor = PMSMTruth()
    p = motor.motor_params
    head = inverter_headroom(TYPICAL, p.u_dc, 1e-4)
    assert head == pytest.approx(4.0 / math.pi * (TYPICAL.dead_time / 1e-4 * p.u_dc
                                                  + TYPICAL.v_device), rel=1e-15)
    assert inverter_headroom(None, p.u_dc, 1e-4) == 0.0
    assert inverter_headroom(Inverter(enabled=False), p.u_dc, 1e-4) == 0.0
    rngs = [np.random.default_rng(3) for _ in range(2)]
    earlier = excitation_draws(rngs[0], motor, 12, 1500)
    omega, ref, _, _ = excitation_draws(rngs[1], motor, 12, 1500, rated=True, headroom=head)
    assert rngs[0].random() == rngs[1].random()  # the same draws were taken
    for w in (omega, earlier[0]):
        assert np.abs(w).max() <= p.omega_e_max * (1 + 1e-12)
    assert omega.max() == pytest.approx(p.omega_e_max, rel=1e-12)
    assert omega.min() == pytest.approx(-p.omega_e_max, rel=1e-12)
    assert max(earlier[0].max(), -earlier[0].min()) < p.omega_e_max * (1 - 1e-3)
    mag = np.hypot(ref[..., 0], ref[..., 1])
    assert 0.95 * p.i_max < mag.max() <= p.i_max
    assert np.hypot(earlier[1][..., 0], earlier[1][..., 1]).max() <= 0.95 * p.i_max
    # every reference fits with the headroom at its sample's speed (drawn at the segment's
    # top speed); the same draws without the headroom give some that do not
    def short(h: float) -> int:
        w, r, _, _ = excitation_draws(np.random.default_rng(3), motor, 12, 1500, True, h)
        j, k = np.nonzero(np.hypot(r[..., 0], r[..., 1]) > 0)
        v_d, v_q = steady_state_voltage(r[j, k, 0], r[j, k, 1], w[j, k], p, motor.flux_map)
        return int(np.sum(np.hypot(v_d, v_q) + head > 0.95 * p.u_max))

    assert short(head) == 0 < short(0.0)


def test_controllers_take_the_motor_files_sample_time_and_delay(tmp_path):
    text = EXAMPLE.read_text()
    f = tmp_path / "m.toml"
    f.write_text(text.replace("ts = 1e-4", "ts = 5e-5").replace("delay_steps = 1 ",
                                                                 "delay_steps = 2 "))
    m = load_motor(f)
    pi = build_controller("pi", m)
    assert (pi.ts, pi.delay_steps) == (5e-5, 2)
    assert pi.params == m.params and pi.u_max == pytest.approx(48.0 / math.sqrt(3.0))
    with pytest.raises(ConfigError, match="delay_steps of 0 or 1"):
        build_controller("nominal-rti", m)
    f.write_text(text.replace("ts = 1e-4", "ts = 5e-5"))
    rti = build_controller("nominal-rti", load_motor(f))
    assert rti.settings.ts == 5e-5 and rti.settings.delay_compensation
    assert rti.u_max == pytest.approx(48.0 / math.sqrt(3.0), rel=1e-15)
    with pytest.raises(ConfigError, match="PMSMParams or a Motor"):
        build_controller("pi", {"p": 5})


def test_reference_profile_scaled_to_the_motor():
    # speeds are fractions of the motor's n_nom / n_max, torques fractions of its datasheet
    # rated torque; the currents come from the reference generator on its datasheet model
    from icndm_mpc.control.torque import rated_torque

    for p in (PMSMParams(), PMSMParams(**M48)):
        refs, w, segs = reference_profile(0.05, 1e-4, p)
        rated = rated_torque(p, nominal_flux_linkage)
        doc = tomllib.loads(PROFILE.read_text())["segment"]
        for s, seg in zip(segs, doc, strict=True):
            assert s["speed_rpm"] == pytest.approx([v / 100 * p.n_nom for v in seg["speed_pct"]])
            assert s["torque_Nm"] == pytest.approx([t / 100 * rated for t in seg["torque_pct"]])
        assert np.hypot(refs[:, 0], refs[:, 1]).max() <= p.i_max
        # the unreachable segment (MTPA currents at n_nom) is so where the voltage limit binds
        # at n_nom: on the shipped motor, not on this 48 V one with the shipped saturation
        assert all(s["reachable"] for s in segs if not s["name"].startswith("unreachable"))
        assert [s["reachable"] for s in segs if s["name"].startswith("unreachable")] == [
            p != PMSMParams()]
        assert w.min() == pytest.approx(p.rpm_to_omega_e(0.1667 * p.n_nom))


def test_scenario_refuses_shipped_models_for_another_motor():
    args = argparse.Namespace(motor=str(EXAMPLE), model=None)
    with pytest.raises(ConfigError, match="trained on the shipped motor"):
        scenario_motor(args, ("icndm-nmpc", "node-nmpc"), ["icndm-nmpc", "pi"])
    assert scenario_motor(args, ("icndm-nmpc",), ["pi", "nominal-nmpc"]).name == "example_48v"
    args.model = "some.casadi"
    assert scenario_motor(args, ("icndm-nmpc",), ["icndm-nmpc"]).params.i_max == 155.0
    with pytest.raises(ConfigError, match="node-nmpc"):
        scenario_motor(args, ("icndm-nmpc", "node-nmpc"), ["node-nmpc"])


def test_gem_takes_the_unseen_motor():
    pytest.importorskip("gym_electric_motor")
    from icndm_mpc.plants.gem import GEMPlant

    p = PMSMParams(**M48)
    plant = GEMPlant(p, ts=1e-4, delay_steps=1)
    try:
        plant.reset((0.0, 0.0))
        w = p.omega_e_nom
        # one sample of delay: zero volts act first, and the back-EMF drives
        # di_q/dt = -omega psi_p / L_q of this motor: -15.7 A in 100 us
        i = plant.step(np.array([0.0, w * p.psi_p]), w)
        assert i[1] == pytest.approx(-w * p.psi_p * 1e-4 / p.l_q, rel=0.05)
        assert plant.u_max == pytest.approx(48.0 / math.sqrt(3.0), rel=1e-15)
    finally:
        plant.env.close()


def test_nameplate_torque_from_the_motor_file_else_the_truths_mtpa(tmp_path):
    from icndm_mpc.campaigns.torque import nameplate_torque
    from icndm_mpc.control.torque import rated_torque

    shipped = load_motor()
    assert shipped.t_nom == 138.9 and nameplate_torque(shipped)[0] == 138.9
    # the documented derivation of the shipped value: the saturating truth's MTPA at i_nom
    assert rated_torque(shipped.params) == pytest.approx(shipped.t_nom, abs=0.05)
    text = EXAMPLE.read_text()
    (tmp_path / "no_t.toml").write_text(
        "\n".join(ln for ln in text.splitlines() if not ln.startswith("t_nom")))
    bare = load_motor(tmp_path / "no_t.toml")
    assert bare.t_nom is None and "t_nom" not in bare.to_dict()
    value, where = nameplate_torque(bare)
    assert value == rated_torque(bare.params) and "no t_nom" in where
    (tmp_path / "bad_t.toml").write_text(text.replace("t_nom = 11.67", "t_nom = -1.0"))
    with pytest.raises(ConfigError, match="t_nom"):
        load_motor(tmp_path / "bad_t.toml")
