"""Closed-loop runner: recording, determinism per seed, solver errors, save/load."""

from __future__ import annotations

import json

import numpy as np
import pytest

from icndm_mpc._core.errors import (
    ConfigError,
    DataFileError,
    NonFiniteError,
    ShapeError,
    SolverError,
)
from icndm_mpc.closedloop.metrics import summarize
from icndm_mpc.closedloop.sim import ClosedLoopResult, SimSettings, build_plant, closed_loop
from icndm_mpc.control.base import Action, Controller
from icndm_mpc.control.pi import PIController
from icndm_mpc.plants.pmsm import PMSMNominal, PMSMParams, PMSMPlant

P = PMSMParams()
N = 120


def _profile(n: int = N) -> tuple[np.ndarray, np.ndarray]:
    ref = np.zeros((n, 2))
    ref[10:] = (-30.0, 80.0)
    return ref, np.linspace(200.0, 400.0, n)


class _Scripted(Controller):
    """Constant voltage; statuses and failures on chosen steps."""

    name = "scripted"

    def __init__(self, v=(5.0, 20.0), fallback_at=(), fail_at=None, ts=1e-4,
                 delay_steps=1) -> None:
        self.v, self.fallback_at, self.fail_at = np.asarray(v, float), set(fallback_at), fail_at
        self.ts, self.delay_steps = ts, delay_steps
        self.k = 0

    def reset(self) -> None:
        self.k = 0

    def step(self, measurement, reference, exogenous) -> Action:
        k, self.k = self.k, self.k + 1
        if self.fail_at is not None and k >= self.fail_at:
            raise SolverError(f"injected failure at step {k}")
        status = "fallback" if k in self.fallback_at else "ok"
        return Action(u=self.v.copy(), status=status, iterations=k % 3, compute_time_s=1e-6 * k)


def test_records_are_consistent_with_the_plant() -> None:
    ref, w = _profile()
    s = SimSettings(progress=False, delay_steps=1, offset=(0.5, -0.25), i0=(1.0, 2.0))
    res = closed_loop(PMSMNominal(P), _Scripted(), ref, w, s)
    assert res.n_steps == N and res.completed
    assert (res.settings.ts, res.settings.delay_steps) == (1e-4, 1)  # the plant's, recorded
    assert res.t.shape == (N + 1,) and res.t[-1] == pytest.approx(N * res.settings.ts)
    assert np.array_equal(res.i_true[0], [1.0, 2.0])
    # No noise: measurement = truth + offset, at every sample.
    assert np.allclose(res.i_meas - res.i_true, [0.5, -0.25], atol=1e-12)
    # One-step delay: the command of step k acts during step k + 1; zero pending at the start.
    assert np.array_equal(res.v_applied[0], [0.0, 0.0])
    assert np.array_equal(res.v_applied[1:], res.v_cmd[:-1])
    assert np.array_equal(res.omega_e, w) and np.array_equal(res.i_ref, ref)
    assert np.array_equal(res.iterations, np.arange(N) % 3)
    # The same voltages replayed open loop through an identical plant give the same currents.
    plant = PMSMPlant(PMSMNominal(P), ts=res.settings.ts, delay_steps=1)
    plant.reset((1.0, 2.0))
    for k in range(N):
        plant.step(res.v_cmd[k], w[k])
    assert np.array_equal(plant.i_true, res.i_true[-1])


def test_no_delay_applies_the_command_at_once() -> None:
    ref, w = _profile()
    res = closed_loop(PMSMNominal(P), _Scripted(delay_steps=0), ref, w,
                      SimSettings(progress=False, delay_steps=0))
    assert np.array_equal(res.v_applied, res.v_cmd)


def test_deterministic_per_seed_with_noise() -> None:
    ref, w = _profile()

    def run(seed: int) -> ClosedLoopResult:
        s = SimSettings(progress=False, noise_std=2.0, seed=seed)
        return closed_loop(PMSMNominal(P), PIController(P), ref, w, s)

    a, b, c = run(3), run(3), run(4)
    for name in ("i_meas", "i_true", "v_cmd", "v_applied"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert not np.allclose(a.i_meas, c.i_meas)
    assert not np.allclose(a.i_true, c.i_true)  # noise feeds back through the controller
    # A plant built once and reused is re-seeded by every run.
    plant = build_plant(PMSMNominal(P), SimSettings(noise_std=2.0, seed=3))
    s = SimSettings(progress=False, noise_std=2.0, seed=3)
    r1 = closed_loop(plant, PIController(P), ref, w, s)
    r2 = closed_loop(plant, PIController(P), ref, w, s)
    assert np.array_equal(r1.i_meas, a.i_meas) and np.array_equal(r2.i_meas, a.i_meas)


def test_plant_disagreeing_with_settings_is_rejected() -> None:
    ref, w = _profile()
    plant = PMSMPlant(PMSMNominal(P), delay_steps=0, noise_std=1.0)
    with pytest.raises(ConfigError, match="delay_steps"):
        closed_loop(plant, _Scripted(), ref, w, SimSettings(progress=False, noise_std=1.0))
    with pytest.raises(ConfigError, match="noise_std"):
        closed_loop(plant, _Scripted(delay_steps=0), ref, w,
                    SimSettings(progress=False, delay_steps=0))


def test_bad_inputs_raise() -> None:
    ref, w = _profile()
    s = SimSettings(progress=False)
    with pytest.raises(ShapeError):
        closed_loop(PMSMNominal(P), _Scripted(), np.zeros((N, 3)), w, s)
    with pytest.raises(ShapeError, match=f"expected shape \\({N},\\)"):
        closed_loop(PMSMNominal(P), _Scripted(), ref, w[:-1], s)
    bad = ref.copy()
    bad[5, 1] = np.nan
    with pytest.raises(NonFiniteError):
        closed_loop(PMSMNominal(P), _Scripted(), bad, w, s)
    for delay in (-1, 1.5, True):  # any integer >= 0 is a delay line (the plant's deque)
        with pytest.raises(ConfigError, match="delay_steps"):
            SimSettings(delay_steps=delay)
    assert SimSettings(delay_steps=np.int64(2)).delay_steps == 2
    with pytest.raises(ConfigError):
        SimSettings(noise_std=-1.0)


def test_solver_error_reraised_or_recorded() -> None:
    ref, w = _profile()
    with pytest.raises(SolverError, match="injected") as info:
        closed_loop(PMSMNominal(P), _Scripted(fail_at=7), ref, w, SimSettings(progress=False))
    partial = info.value.partial_result
    assert partial.n_steps == 7 and "step 7" in partial.error
    res = closed_loop(PMSMNominal(P), _Scripted(fail_at=7), ref, w,
                      SimSettings(progress=False, stop_on_error=False))
    assert res.n_steps == 7 and not res.completed and "injected" in res.error
    assert res.i_true.shape == (8, 2)
    assert np.array_equal(res.i_true, partial.i_true)


def test_save_load_round_trip(tmp_path) -> None:
    ref, w = _profile()
    s = SimSettings(progress=False, noise_std=0.5, seed=11, offset=(0.1, 0.2))
    res = closed_loop(PMSMNominal(P), _Scripted(fallback_at=(3, 4)), ref, w, s)
    for target in (tmp_path / "run_a", tmp_path / "folder" / "pi.npz"):
        npz, js = res.save(target)
        assert npz.exists() and js.exists() and npz.suffix == ".npz" and js.suffix == ".json"
        back = ClosedLoopResult.load(target)
        for name in ("t", "i_meas", "i_true", "i_ref", "v_cmd", "v_applied", "omega_e",
                     "status", "iterations", "compute_time_s"):
            assert np.array_equal(getattr(back, name), getattr(res, name)), name
        assert back.settings == res.settings
        assert (back.controller, back.u_max, back.i_max, back.error) == \
            (res.controller, res.u_max, res.i_max, res.error)
        assert back.meta == json.loads(json.dumps(res.meta))
        assert summarize(back) == summarize(res)
        assert summarize(back)["fallbacks"] == 2
    # A directory target holds result.npz / result.json; no temporary files are left behind.
    d = tmp_path / "dir"
    d.mkdir()
    res.save(d)
    assert sorted(p.name for p in d.iterdir()) == ["result.json", "result.npz"]
    assert ClosedLoopResult.load(d).n_steps == N


def test_load_rejects_missing_and_foreign_files(tmp_path) -> None:
    with pytest.raises(DataFileError, match="found nothing"):
        ClosedLoopResult.load(tmp_path / "nothing")
    (tmp_path / "x.json").write_text(json.dumps({"format": "something else"}))
    with pytest.raises(DataFileError, match="format"):
        ClosedLoopResult.load(tmp_path / "x")
    ref, w = _profile()
    res = closed_loop(PMSMNominal(P), _Scripted(), ref, w, SimSettings(progress=False))
    res.save(tmp_path / "y")
    good = (tmp_path / "y.npz").read_bytes()
    for broken in (b"not a zip file", good[: len(good) // 2]):
        (tmp_path / "y.npz").write_bytes(broken)
        with pytest.raises(DataFileError):
            ClosedLoopResult.load(tmp_path / "y")
