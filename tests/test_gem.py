"""gym-electric-motor's PMSM as a plant (icndm_mpc.plants.gem): units, mapping, closed loop, data.

Skipped when the optional extra ``gem`` (gym-electric-motor) is not installed.
"""

from __future__ import annotations

import sys

import numpy as np
import pytest

pytest.importorskip("gym_electric_motor")

from icndm_mpc._core.errors import ConfigError, ShapeError  # noqa: E402
from icndm_mpc.cli import main as cli_main  # noqa: E402
from icndm_mpc.closedloop.sim import SimSettings, closed_loop  # noqa: E402
from icndm_mpc.control.pi import PIController  # noqa: E402
from icndm_mpc.control.settings import PISettings  # noqa: E402
from icndm_mpc.data import load_dataset  # noqa: E402
from icndm_mpc.plants import get_system  # noqa: E402
from icndm_mpc.plants.gem import GEMPlant, GEMSystem, gem_excite  # noqa: E402
from icndm_mpc.plants.pmsm import PMSMNominal, PMSMParams, PMSMPlant  # noqa: E402

P = PMSMParams()


@pytest.fixture(scope="module")
def plant() -> GEMPlant:
    return GEMPlant(P, ts=1e-4)


def _v_ss(i: np.ndarray, omega_e: float) -> np.ndarray:
    """Steady-state dq voltage of the constant-inductance PMSM: R i + omega J psi(i)."""
    psi_d, psi_q = P.l_d * i[0] + P.psi_p, P.l_q * i[1]
    return np.array([P.r_s * i[0] - omega_e * psi_q, P.r_s * i[1] + omega_e * psi_d])


def test_zero_voltage_at_zero_speed_keeps_zero_current(plant):
    assert np.array_equal(plant.reset(), [0.0, 0.0])
    for _ in range(20):
        i = plant.step([0.0, 0.0], 0.0)
        assert np.abs(i).max() < 1e-12
        assert np.abs(plant.last_applied_voltage).max() < 1e-12


def test_voltage_step_at_zero_speed_is_the_rl_response(plant):
    # at standstill the axes decouple: i(t) = v / R (1 - exp(-R t / L)), in A, for v in V
    v = np.array([10.0, 5.0])
    plant.reset()
    t = np.arange(1, 51) * plant.ts
    got = np.array([plant.step(v, 0.0) for _ in t])
    want = np.stack([v[0] / P.r_s * (1 - np.exp(-P.r_s * t / P.l_d)),
                     v[1] / P.r_s * (1 - np.exp(-P.r_s * t / P.l_q))], axis=1)
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(plant.last_applied_voltage, v, rtol=0, atol=1e-12)


@pytest.mark.parametrize("omega_e", [0.0, 600.0, -1100.0])
def test_steady_state_voltage_holds_the_current(plant, omega_e):
    # R i + omega J psi(i) holds i: the speed (electrical vs mechanical), dq/abc mapping and
    # normalisation of currents and voltages all enter this
    i_ss = np.array([-80.0, 120.0])
    v = _v_ss(i_ss, omega_e)
    assert np.hypot(*v) < P.u_max
    plant.reset(i_ss)
    for _ in range(200):
        i = plant.step(v, omega_e)
    np.testing.assert_allclose(i, i_ss, rtol=0, atol=1e-5)
    assert plant.observation[plant._idx["omega"]] * plant._limits[plant._idx["omega"]] == \
        pytest.approx(omega_e / P.p, rel=1e-12, abs=1e-12)


def test_agrees_with_our_nominal_plant_under_varying_speed():
    # GEM's motor is the constant-inductance model with our default parameters: the two
    # independent implementations must agree sample by sample (ramp through zero speed)
    rng = np.random.default_rng(3)
    v = rng.uniform(-60.0, 60.0, (150, 2))
    w = np.linspace(-1200.0, 1200.0, 150)
    gem_plant = GEMPlant(P, ts=1e-4)
    ours = PMSMPlant(PMSMNominal(P), ts=1e-4, inverter=None)  # GEM has no dead time
    gem_plant.reset((50.0, -30.0))
    ours.reset((50.0, -30.0))
    for k in range(150):
        np.testing.assert_allclose(gem_plant.step(v[k], w[k]), ours.step(v[k], w[k]),
                                   rtol=0, atol=1e-5)


def test_voltage_circle_and_abc_action(plant):
    # every |v| <= u_dc / sqrt(3) fits GEM's phase limits after zero-sequence injection and is
    # applied exactly; larger commands are projected onto the circle, angle kept
    ang = np.linspace(0.0, 2 * np.pi, 721)
    peaks = [np.abs(plant.abc_action(P.u_max * np.array([np.cos(a), np.sin(a)]), 0.3)).max()
             for a in ang]
    assert max(peaks) <= 1.0 + 1e-12
    assert max(peaks) == pytest.approx(1.0, abs=1e-5)  # the circle touches the hexagon
    plant.reset()
    plant.step([3 * P.u_max, 0.0], 900.0)
    np.testing.assert_allclose(plant.last_applied_voltage, [P.u_max, 0.0], atol=1e-9)
    v = 0.99 * P.u_max * np.array([np.cos(1.0), np.sin(1.0)])
    plant.step(v, 900.0)
    np.testing.assert_allclose(plant.last_applied_voltage, v, atol=1e-9)


def test_delay_noise_offset_and_bad_input():
    pl = GEMPlant(P, delay_steps=1, noise_std=0.5, offset=(1.0, -2.0), seed=4)
    a = pl.reset(v0=(7.0, 0.0))
    assert np.all(np.abs(a - [1.0, -2.0]) < 5 * 0.5)
    pl.step([0.0, 50.0], 0.0)
    np.testing.assert_allclose(pl.last_applied_voltage, [7.0, 0.0], atol=1e-12)  # v0 first
    pl.step([0.0, 0.0], 0.0)
    np.testing.assert_allclose(pl.last_applied_voltage, [0.0, 50.0], atol=1e-12)
    b = pl.reset(v0=(7.0, 0.0))
    assert np.array_equal(a, b)  # re-seeded noise
    with pytest.raises(ShapeError):
        pl.step([1.0, 2.0, 3.0], 0.0)
    with pytest.raises(ConfigError, match="speed limit"):
        pl.step([0.0, 0.0], 2.0 * P.omega_e_max)
    with pytest.raises(ConfigError, match="delay_steps"):
        GEMPlant(P, delay_steps=2)


def test_pi_closed_loop_on_gem():
    settings = SimSettings(ts=1e-4, delay_steps=1, progress=False)
    pl = GEMPlant(P, ts=1e-4, delay_steps=1)
    pi = PIController(P, PISettings(ts=1e-4, delay_steps=1))
    n = 300
    ref = np.tile([-40.0, 100.0], (n, 1))
    speed = np.full(n, P.rpm_to_omega_e(1500.0))
    res = closed_loop(pl, pi, ref, speed, settings)
    assert res.completed and res.n_steps == n
    # 2000 rad/s bandwidth: settled well within 30 ms
    np.testing.assert_allclose(res.i_true[-1], ref[-1], atol=0.5)
    assert np.all(np.hypot(*res.v_cmd.T) <= P.u_max + 1e-9)
    assert res.u_max == pytest.approx(P.u_max) and res.i_max == P.i_max
    # a plant that disagrees with the settings is refused
    with pytest.raises(ConfigError, match="delay_steps"):
        closed_loop(GEMPlant(P, delay_steps=0), pi, ref, speed, settings)


def test_gem_plant_is_a_plant_with_clipping_and_dc_link():
    from icndm_mpc.plants.protocol import Plant

    pl = GEMPlant(P, delay_steps=1)
    assert isinstance(pl, Plant) and pl.u_dc_measured == P.u_dc
    pl.reset()
    assert not pl.clipped
    pl.step([0.0, 2.0 * P.u_max], 0.0)  # clipped, but it acts one sample later
    assert not pl.clipped
    pl.step([0.0, 10.0], 0.0)
    assert pl.clipped
    np.testing.assert_allclose(np.hypot(*pl.last_applied_voltage), P.u_max, rtol=1e-9)
    pl.step([0.0, 0.0], 0.0)
    assert not pl.clipped
    # through the closed loop: the PI gets GEM's DC link, a delay-free PI is refused
    n = 20
    res = closed_loop(pl, PIController(P), np.tile([0.0, 50.0], (n, 1)), np.zeros(n),
                      SimSettings(progress=False))
    np.testing.assert_allclose(res.u_limit, P.u_max, rtol=1e-15)
    assert res.meta["timing"]["mismatch"] == []
    with pytest.raises(ConfigError, match="delay_steps = 0.*delay_steps = 1"):
        closed_loop(pl, PIController(P, PISettings(delay_steps=0)), np.zeros((n, 2)),
                    np.zeros(n), SimSettings(progress=False))


def test_simulate_gem_writes_a_replayable_dataset(tmp_path):
    out = tmp_path / "gem.npz"
    assert cli_main(["simulate", "gem", "--trajectories", "2", "--steps", "120",
                     "--seed", "5", "--out", str(out)]) == 0
    ds = load_dataset(out)
    assert ds.x.shape == (2, 121, 2) and ds.u.shape == (2, 120, 3)
    assert ds.meta["system"] == "gem" and ds.meta["exogenous_inputs"] == ["omega_e"]
    assert np.all(np.hypot(ds.u[..., 0], ds.u[..., 1]) <= P.u_max + 1e-9)
    # the recorded inputs are the voltages GEM applied: replaying them open loop on GEM
    # reproduces the recorded currents
    again = get_system("gem").simulate(ds.x[:, 0], ds.u, ds.ts)
    np.testing.assert_allclose(again, ds.x, rtol=0, atol=1e-6)
    # and the data are deterministic per seed
    x, u = gem_excite(2, 120, 5)
    assert np.array_equal(x, ds.x) and np.array_equal(u, ds.u)


def test_system_f_is_gems_motor_ode():
    s = GEMSystem()
    x = np.array([[10.0, 20.0], [-100.0, 50.0]])
    u = np.array([[5.0, -3.0, 700.0], [0.0, 40.0, -300.0]])
    np.testing.assert_allclose(s.f(x, u), PMSMNominal(P).f(x, u), rtol=1e-12)


def test_missing_gem_gives_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "gym_electric_motor", None)  # import raises ImportError
    with pytest.raises(ConfigError, match=r"pip install 'icndm-mpc\[gem\]'"):
        GEMPlant(P)
    assert isinstance(get_system("gem"), GEMSystem)  # the registry itself stays usable


@pytest.mark.slow
def test_gem_scenario_offers_the_rti_and_the_sqp(tmp_path):
    # the real-time path on GEM without writing code: the compiled RTI on the GEM ICNDM and on
    # the datasheet model, and the converged SQP, each run (no fallback) into one report
    import json
    import subprocess
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    names = "icndm-rti,icndm-sqp,nominal-rti"
    cmd = [sys.executable, str(root / "scenarios" / "gem_tracking.py"), "--controllers", names,
           "--duration", "0.02", "--noest", "none", "--quiet", "--out", str(tmp_path)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=root)
    assert done.returncode == 0, done.stderr[-2000:]
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    text = json.dumps(metrics)
    for name in names.split(","):
        assert f'"{name}"' in text
    bad = subprocess.run([*cmd[:3], "icndm-bogus", *cmd[4:]], capture_output=True, text=True,
                         timeout=120, cwd=root)
    assert bad.returncode == 2 and "icndm-rti" in bad.stderr
