"""Bad-input campaign: wrong shapes, NaN/inf, empty and huge arrays, unknown keys, truncated and
foreign files, references beyond the current limit, failed saves, CLI misuse.

Every public entry point must answer bad input with a subclass of
:class:`icndm_mpc._core.errors.IcndmError` naming what it expected (or, on the command line, exit
code
2 with a one-line message and no traceback), and a failed save must leave no partial file.

Documented decisions tested here:

- references beyond the current limit: :func:`icndm_mpc.closedloop.sim.closed_loop` rejects a
profile with
  ``|i_ref| > i_max`` (``ConfigError``) before the first step; the controllers' ``step`` accepts
  any finite reference (the MPCs treat the current limit softly, the PI has none), which is why
  the runner guards the profile;
- unknown keys in settings files and mappings raise ``ConfigError``; an unknown *keyword* to a
  settings dataclass constructor raises Python's own ``TypeError`` (a programming error, not
  data), which is not tested here.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from icndm_mpc import cli
from icndm_mpc._core.errors import (
    ConfigError,
    DataFileError,
    ExportError,
    ModelFileError,
    NonFiniteError,
    OutputError,
    ShapeError,
    SolverError,
)
from icndm_mpc._core.resources import RESOURCES
from icndm_mpc.closedloop.metrics import summarize, timing_stats, tracking_rmse
from icndm_mpc.closedloop.report import render_report
from icndm_mpc.closedloop.sim import ClosedLoopResult, SimSettings, closed_loop
from icndm_mpc.contraction import Domain, certify
from icndm_mpc.control.base import load_settings
from icndm_mpc.control.inject import fail_next_solves
from icndm_mpc.control.mpc import NMPC
from icndm_mpc.control.pi import PIController, design_pi
from icndm_mpc.control.settings import NMPCSettings, PISettings, RTISettings
from icndm_mpc.data import (
    Dataset,
    Normalization,
    load_dataset,
    save_dataset,
    simulate_dataset,
)
from icndm_mpc.export import load_prediction_model, to_casadi
from icndm_mpc.plants import get_system
from icndm_mpc.plants.pmsm import PMSMNominal, PMSMParams, PMSMPlant, PMSMTruth
from icndm_mpc.training import TrainConfig, build_model, evaluate, load_model, save_checkpoint
from icndm_mpc.training.evaluation import normalized_mse

P = PMSMParams()
NAN, INF = float("nan"), float("inf")
FAST = settings(max_examples=15, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture])
QUIET = SimSettings(progress=False)


@pytest.fixture(scope="module")
def nmpc() -> NMPC:
    s = load_settings(NMPCSettings, RESOURCES / "controllers" / "nmpc.toml")
    return NMPC(to_casadi(PMSMNominal(P)), s, P.u_max, P.i_max)


@pytest.fixture(scope="module")
def pi() -> PIController:
    return PIController(P, load_settings(PISettings, RESOURCES / "controllers" / "pi.toml"))


@pytest.fixture(scope="module")
def duffing_ds() -> Dataset:
    return simulate_dataset("duffing", 4, 20, seed=0)


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory: pytest.TempPathFactory, duffing_ds: Dataset) -> Path:
    d = tmp_path_factory.mktemp("model") / "node"
    save_checkpoint(build_model("node", duffing_ds, seed=0), d, ts=duffing_ds.ts)
    return d


def _bad_shape(draw: st.DrawFn, good: tuple[int, ...]) -> tuple[int, ...]:
    shape = draw(st.lists(st.integers(0, 4), min_size=0, max_size=3).map(tuple))
    return shape if shape != good else (*good, 1)


@st.composite
def wrong_shapes(draw: st.DrawFn, good: tuple[int, ...]) -> np.ndarray:
    return np.zeros(_bad_shape(draw, good))


@st.composite
def with_nonfinite(draw: st.DrawFn, shape: tuple[int, ...]) -> np.ndarray:
    a = draw(st.lists(st.floats(-500, 500), min_size=int(np.prod(shape)),
                      max_size=int(np.prod(shape)))).copy()
    a = np.asarray(a, dtype=np.float64).reshape(shape)
    idx = draw(st.integers(0, a.size - 1))
    a.flat[idx] = draw(st.sampled_from([NAN, INF, -INF]))
    return a


# --- arrays into the dynamics, the plant, the controllers and the runner -----------------------


@FAST
@given(x=wrong_shapes((1, 2)))
def test_truth_f_rejects_wrong_shapes(x: np.ndarray) -> None:
    if x.ndim == 2 and x.shape[1] == 2:  # another batch size: then u must disagree
        with pytest.raises(ShapeError, match="u: expected shape"):
            PMSMTruth(P).f(x, np.zeros((x.shape[0] + 1, 3)))
    else:
        with pytest.raises(ShapeError, match="x: expected shape"):
            PMSMTruth(P).f(x, np.zeros((1, 3)))


@FAST
@given(x=with_nonfinite((3, 2)))
def test_truth_f_and_simulate_reject_nonfinite(x: np.ndarray) -> None:
    with pytest.raises(NonFiniteError, match="x: expected finite"):
        PMSMTruth(P).f(x, np.zeros((3, 3)))
    with pytest.raises(NonFiniteError, match="u: expected finite"):
        PMSMTruth(P).simulate(np.zeros(2), np.concatenate([x, np.zeros((3, 1))], axis=1))


def test_truth_simulate_bad_arguments() -> None:
    tr = PMSMTruth(P)
    with pytest.raises(ShapeError, match="substeps"):
        tr.simulate(np.zeros(2), np.zeros((5, 3)), substeps=1.5)
    with pytest.raises(ShapeError, match="u: expected shape"):
        tr.simulate(np.zeros(2), [[1.0, 2.0]])  # a list, wrong width
    with pytest.raises(ShapeError, match="u: expected a numeric array"):
        tr.simulate(np.zeros(2), "abc")
    # a list input is accepted as the array it spells
    out = tr.simulate(np.zeros(2), [[1.0, 2.0, 0.0]])
    assert out.shape == (2, 2)
    with pytest.raises(ConfigError, match="ts"):
        tr.simulate(np.zeros(2), np.zeros((5, 3)), ts=NAN)
    # a voltage far outside anything physical: the flux solver reports, no raw overflow
    with pytest.raises(SolverError):
        tr.simulate(np.zeros(2), np.full((5, 3), 1e300))


@FAST
@given(v=st.one_of(wrong_shapes((2,)), with_nonfinite((2,))))
def test_plant_step_rejects_bad_commands(v: np.ndarray) -> None:
    plant = PMSMPlant(PMSMTruth(P), delay_steps=1)
    with pytest.raises((ShapeError, NonFiniteError), match="v_cmd"):
        plant.step(v, 100.0)


def test_plant_bad_construction_and_speeds() -> None:
    with pytest.raises(ConfigError, match="seed"):
        PMSMPlant(PMSMTruth(P), seed="a")
    for bad in (-1, 1.5, True):  # any integer N >= 0 is a delay of N samples
        with pytest.raises(ConfigError, match="delay_steps"):
            PMSMPlant(PMSMTruth(P), delay_steps=bad)
    with pytest.raises(ConfigError, match="noise_std"):
        PMSMPlant(PMSMTruth(P), noise_std=-1.0)
    with pytest.raises(ConfigError, match="motor"):
        PMSMPlant("pmsm")
    for bad in (0.0, -300.0, NAN, "300"):  # a DC link is a voltage > 0 or a schedule
        with pytest.raises(ConfigError, match="u_dc"):
            PMSMPlant(PMSMTruth(P), u_dc=bad)
    for bad_value in (0.0, NAN, None, True):
        sag = PMSMPlant(PMSMTruth(P), u_dc=lambda k, v=bad_value: 300.0 if k < 2 else v)
        sag.step(np.zeros(2), 0.0)
        sag.step(np.zeros(2), 0.0)
        with pytest.raises(ConfigError, match="u_dc schedule: expected a finite voltage > 0 "
                                              "at sample 2"):
            sag.step(np.zeros(2), 0.0)
    with pytest.raises(ConfigError, match="sensor_fault"):
        PMSMPlant(PMSMTruth(P), sensor_fault=3)
    with pytest.raises(ShapeError, match="sensor_fault at sample 0"):
        PMSMPlant(PMSMTruth(P), sensor_fault=lambda k, y: y[:1])
    plant = PMSMPlant(PMSMTruth(P))
    with pytest.raises(NonFiniteError, match="omega_e"):
        plant.step(np.zeros(2), INF)
    with pytest.raises(NonFiniteError, match="i0"):
        plant.reset((NAN, 0.0))
    with pytest.raises(SolverError):  # a huge speed diverges: reported, not a raw overflow
        plant.step(np.zeros(2), 1e300)


def test_params_reject_garbage_and_unknown_keys() -> None:
    for bad in ({"r_s": NAN}, {"r_s": "a"}, {"p": 2.5}, {"l_d": -1.0}, {"u_dc": INF}):
        with pytest.raises(ConfigError):
            PMSMParams(**bad)
    with pytest.raises(ConfigError, match="unknown key"):
        PMSMTruth(foo=1.0)
    with pytest.raises(ConfigError, match="unknown key"):
        get_system("duffing", foo=1.0)
    with pytest.raises(ConfigError, match="unknown system"):
        get_system("nope")


@FAST
@given(data=st.data())
def test_controllers_reject_bad_measurements(data: st.DataObject, nmpc: NMPC,
                                             pi: PIController) -> None:
    ctrl = data.draw(st.sampled_from([nmpc, pi]))
    which = data.draw(st.integers(0, 2))
    good = [np.zeros(2), np.array([0.0, 50.0]), np.array([100.0])]
    shape = good[which].shape
    bad = data.draw(st.one_of(wrong_shapes(shape), with_nonfinite(shape)))
    args = list(good)
    args[which] = bad
    name = ("measurement", "reference", "exogenous")[which]
    with pytest.raises((ShapeError, NonFiniteError), match=name):
        ctrl.step(*args)


def test_controller_and_settings_construction(nmpc: NMPC) -> None:
    model = to_casadi(PMSMNominal(P))
    with pytest.raises(ConfigError, match="model"):
        NMPC(None, NMPCSettings(), P.u_max, P.i_max)
    with pytest.raises(ConfigError, match="u_max"):
        NMPC(model, NMPCSettings(), -1.0, P.i_max)
    with pytest.raises(ConfigError, match="horizon"):
        NMPCSettings(horizon=0)
    with pytest.raises(ConfigError, match="current_weights"):
        NMPCSettings(current_weights=(NAN, 1.0))
    with pytest.raises(ConfigError, match="polygon_sides"):
        RTISettings(polygon_sides=3)
    with pytest.raises(ConfigError, match="bandwidth"):
        PISettings(bandwidth_rad_s=NAN)
    with pytest.raises(ConfigError, match="n"):
        fail_next_solves(nmpc, -1)
    with pytest.raises(ConfigError, match="placed pole"):  # exp(-wb ts) underflows to 0
        design_pi(1e-3, 0.01, 1e9, 1e-4)
    with pytest.raises(ConfigError, match="L"):
        design_pi(NAN, 0.01, 2000.0, 1e-4)


@FAST
@given(refs=st.one_of(wrong_shapes((20, 2)), with_nonfinite((20, 2))))
def test_closed_loop_rejects_bad_references(refs: np.ndarray, pi: PIController) -> None:
    # any (T >= 1, 2) array of finite numbers is a valid profile
    assume(not (refs.ndim == 2 and refs.shape[0] >= 1 and refs.shape[1] == 2
                and np.isfinite(refs).all()))
    w = np.zeros(refs.shape[0] if refs.ndim >= 1 else 1)
    with pytest.raises((ShapeError, NonFiniteError), match="references"):
        closed_loop(PMSMTruth(P), pi, refs, w, QUIET)


def test_closed_loop_rejects_empty_runs_and_mismatched_speed(pi: PIController) -> None:
    with pytest.raises(ShapeError, match="at least one sample"):
        closed_loop(PMSMTruth(P), pi, np.zeros((0, 2)), np.zeros(0), QUIET)
    with pytest.raises(ShapeError, match="speed_profile"):
        closed_loop(PMSMTruth(P), pi, np.zeros((5, 2)), np.zeros(6), QUIET)
    with pytest.raises(NonFiniteError, match="speed_profile"):
        closed_loop(PMSMTruth(P), pi, np.zeros((5, 2)), np.full(5, NAN), QUIET)
    with pytest.raises(ConfigError, match="settings"):
        closed_loop(PMSMTruth(P), pi, np.zeros((5, 2)), np.zeros(5), {})
    with pytest.raises(ConfigError, match="controller"):
        closed_loop(PMSMTruth(P), "pi", np.zeros((5, 2)), np.zeros(5), QUIET)


# --- references beyond the current limit -------------------------------------------------------


@pytest.mark.parametrize("ref", [(0.0, 400.001), (-300.0, 300.0), (0.0, 1e12)])
def test_closed_loop_rejects_references_beyond_the_current_limit(ref, pi, nmpc) -> None:
    refs = np.zeros((30, 2))
    refs[17] = ref
    for ctrl in (pi, nmpc):
        with pytest.raises(ConfigError, match=r"current limit 400 A.*sample 17"):
            closed_loop(PMSMTruth(P), ctrl, refs, np.zeros(30), QUIET)


def test_reference_at_the_limit_runs_and_why_the_runner_guards(pi: PIController) -> None:
    """At the limit the profile runs; the PI given a beyond-limit reference directly (no
    runner) drives the current far past ``i_max``: it has no current limit."""
    refs = np.tile([0.0, P.i_max], (5, 1))
    res = closed_loop(PMSMTruth(P), pi, refs, np.zeros(5), QUIET)
    assert res.completed and res.n_steps == 5
    plant = PMSMPlant(PMSMTruth(P), delay_steps=1)
    y = plant.reset()
    pi.reset()
    w = np.array([P.rpm_to_omega_e(300.0)])
    for _ in range(300):
        y = plant.step(pi.step(y, np.array([0.0, 600.0]), w).u, w[0])
    assert np.hypot(*plant.i_true) > 1.3 * P.i_max


def test_mpc_step_accepts_a_beyond_limit_reference_softly(nmpc: NMPC) -> None:
    """The MPC's own step does not raise on such a reference: it returns a command inside the
    voltage circle (its current limit is soft)."""
    nmpc.reset()
    a = nmpc.step(np.zeros(2), np.array([0.0, 1e4]), np.array([100.0]))
    assert np.all(np.isfinite(a.u)) and np.hypot(*a.u) <= P.u_max + 1e-9


# --- settings files ----------------------------------------------------------------------------


@pytest.mark.parametrize("content, match", [
    (b"[horizon]\nhorizon = 10\n[solver]\nfoo = 1\n", "unknown key"),
    (b"horizon = [1, 2\n", "valid TOML"),
    (bytes(range(128, 256)), "UTF-8"),
    (b'[solver]\nsolver = "magic"\n', "solver"),
    (b"[horizon]\nhorizon = 1e400\n", "horizon"),
])
def test_load_settings_bad_files(tmp_path: Path, content: bytes, match: str) -> None:
    f = tmp_path / "s.toml"
    f.write_bytes(content)
    with pytest.raises(ConfigError, match=match):
        load_settings(NMPCSettings, f)


def test_load_settings_missing_folder_and_section(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="found nothing"):
        load_settings(NMPCSettings, tmp_path / "none.toml")
    with pytest.raises(ConfigError, match="UTF-8 TOML"):
        load_settings(NMPCSettings, tmp_path)
    with pytest.raises(ConfigError, match=r"\[x\] table"):
        load_settings(NMPCSettings, RESOURCES / "controllers" / "nmpc.toml", "x")


# --- data files --------------------------------------------------------------------------------


def test_dataset_construction_rejects_empty_and_garbage() -> None:
    with pytest.raises(ShapeError, match="at least 1 trajectory"):
        Dataset(np.zeros((0, 5, 2)), np.zeros((0, 4, 1)), 0.01)
    with pytest.raises(ShapeError, match="at least 1 trajectory"):
        Dataset(np.zeros((2, 1, 2)), np.zeros((2, 0, 1)), 0.01)
    with pytest.raises(ShapeError, match="dataset u"):
        Dataset(np.zeros((2, 5, 2)), np.zeros((2, 5, 1)), 0.01)
    with pytest.raises(NonFiniteError):
        Dataset(np.full((2, 5, 2), INF), np.zeros((2, 4, 1)), 0.01)
    with pytest.raises(ConfigError, match="ts"):
        Dataset(np.zeros((2, 5, 2)), np.zeros((2, 4, 1)), -1.0)
    with pytest.raises(ConfigError, match="expected a Dataset"):
        Normalization.from_dataset("x")
    with pytest.raises(ConfigError, match="expected a Dataset"):
        save_dataset("x", "x.npz")


def _corruptions(src_npz: Path, src_json: Path, out: Path) -> dict[str, Path]:
    """Truncated / foreign / missing variants of a saved ``.npz`` + ``.json`` pair."""
    raw_npz, raw_json = src_npz.read_bytes(), src_json.read_text()
    cases = {
        "truncated npz": (raw_npz[: len(raw_npz) // 3], raw_json),
        "truncated json": (raw_npz, raw_json[: len(raw_json) // 2]),
        "foreign json": (raw_npz, json.dumps({"format": "something else", "version": 1})),
        "json list": (raw_npz, "[1, 2, 3]"),
        "random npz": (os.urandom(256), raw_json),
        "empty files": (b"", ""),
    }
    paths = {}
    for i, (name, (npz, js)) in enumerate(cases.items()):
        base = out / f"c{i}"
        base.with_suffix(".npz").write_bytes(npz)
        base.with_suffix(".json").write_text(js)
        paths[name] = base
    only_json = out / "only_json"
    only_json.with_suffix(".json").write_text(raw_json)
    paths["missing npz"] = only_json
    paths["missing both"] = out / "nothing"
    return paths


def test_load_dataset_truncated_foreign_missing(tmp_path: Path, duffing_ds: Dataset) -> None:
    npz = save_dataset(duffing_ds, tmp_path / "ds.npz")
    for name, base in _corruptions(npz, npz.with_suffix(".json"), tmp_path).items():
        with pytest.raises(DataFileError):
            load_dataset(base.with_suffix(".npz"))
        assert name  # each case raised


def test_result_load_truncated_foreign_missing(tmp_path: Path, pi: PIController) -> None:
    res = closed_loop(PMSMTruth(P), pi, np.zeros((10, 2)), np.zeros(10), QUIET)
    npz, js = res.save(tmp_path / "r")
    for _name, base in _corruptions(npz, js, tmp_path).items():
        with pytest.raises(DataFileError):
            ClosedLoopResult.load(base)
    # a dataset is not a result, and vice versa
    ds_npz = save_dataset(simulate_dataset("duffing", 3, 5, seed=0), tmp_path / "ds.npz")
    with pytest.raises(DataFileError, match="format"):
        ClosedLoopResult.load(ds_npz)
    with pytest.raises(DataFileError, match="format"):
        load_dataset(npz)


def test_model_files_truncated_foreign_missing(tmp_path: Path, model_dir: Path,
                                               duffing_ds: Dataset) -> None:
    with pytest.raises(ModelFileError):
        load_model(tmp_path / "none")
    with pytest.raises(ModelFileError):
        load_model(tmp_path)  # a folder without model.json
    for name, cut in (("weights.pt", 100), ("model.json", 40)):
        d = tmp_path / f"cut_{name}"
        save_checkpoint(build_model("node", duffing_ds), d, ts=duffing_ds.ts)
        data = (d / name).read_bytes()
        (d / name).write_bytes(data[:cut])
        with pytest.raises(ModelFileError, match=name):
            load_model(d)
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "model.json").write_text(json.dumps({"format": "keras", "layers": []}))
    (foreign / "weights.pt").write_bytes(b"not torch")
    with pytest.raises(ModelFileError, match="format"):
        load_model(foreign)
    with pytest.raises(ModelFileError):
        load_prediction_model(tmp_path / "none.casadi")
    (tmp_path / "g.casadi").write_bytes(os.urandom(200))
    with pytest.raises(ModelFileError):
        load_prediction_model(tmp_path / "g.casadi")
    good = to_casadi(PMSMNominal(P)).save(tmp_path / "pm.casadi", ts=1e-4)
    (tmp_path / "cut.casadi").write_bytes(good.read_bytes()[:300])
    with pytest.raises(ModelFileError):
        load_prediction_model(tmp_path / "cut.casadi")
    assert load_model(model_dir).n_states == 2  # the intact checkpoint still loads


def test_training_evaluation_certificate_export_bad_arguments(model_dir: Path,
                                                              duffing_ds: Dataset) -> None:
    model = load_model(model_dir)
    with pytest.raises(ConfigError, match="epochs"):
        TrainConfig(epochs=0)
    with pytest.raises(ConfigError, match="lr"):
        TrainConfig(lr=NAN)
    with pytest.raises(ConfigError, match="model"):
        build_model("nope", duffing_ds)
    with pytest.raises(ConfigError, match="hyper-parameters"):
        build_model("icndm", duffing_ds, foo=1)
    with pytest.raises(ShapeError, match="states"):
        evaluate(model, simulate_dataset("lorenz", 3, 10, seed=0), 5)
    with pytest.raises(ConfigError, match="horizon"):
        evaluate(model, duffing_ds, 0)
    with pytest.raises(ShapeError, match="steps"):
        evaluate(model, duffing_ds, 10**6)
    dom = Domain((-1.0, -1.0), (1.0, 1.0), (-1.0,), (1.0,))
    with pytest.raises(ShapeError, match="domain"):
        certify(model, Domain((-1.0,), (1.0,), (-1.0,), (1.0,)), 1.0, 0.01, n_samples=10,
                n_pairs=2, horizon=5)
    with pytest.raises(ConfigError, match="beta"):
        certify(model, dom, NAN, 0.01, n_samples=10, n_pairs=2, horizon=5)
    with pytest.raises(ConfigError, match="n_samples"):
        certify(model, dom, 1.0, 0.01, n_samples=0, n_pairs=2, horizon=5)
    with pytest.raises(NonFiniteError):
        Domain((NAN, 0.0), (1.0, 1.0), (0.0,), (1.0,))
    with pytest.raises(ConfigError, match="x_low < x_high"):
        Domain((1.0,), (0.0,), (0.0,), (1.0,))
    with pytest.raises(ExportError):
        to_casadi("not a model")
    with pytest.raises(ShapeError, match="state_names"):
        to_casadi(model, state_names=["a"])
    pm = to_casadi(PMSMNominal(P))
    with pytest.raises(ConfigError, match="ts"):
        pm.discrete(0.0)
    with pytest.raises(ConfigError, match="method"):
        pm.discrete(1e-4, method="magic")
    with pytest.raises(ConfigError, match="substeps"):
        pm.discrete(1e-4, substeps=0)


def test_metrics_bad_arguments() -> None:
    with pytest.raises(ConfigError, match="ClosedLoopResult"):
        summarize("x")
    with pytest.raises(ShapeError, match="at least one sample"):
        tracking_rmse(np.zeros(0), np.zeros(0))
    with pytest.raises(ShapeError, match="output"):
        tracking_rmse(np.zeros(3), np.zeros(4))
    with pytest.raises(ShapeError, match="at least one"):
        timing_stats([])
    with pytest.raises(ConfigError, match="x_std"):
        normalized_mse(np.zeros((3, 2)), np.zeros((3, 2)), np.zeros(2), np.zeros(2))
    with pytest.raises(ShapeError, match="x_mean"):
        normalized_mse(np.zeros((3, 2)), np.zeros((3, 2)), np.zeros(3), np.ones(2))


def test_render_report_on_a_folder_that_is_not_a_report(tmp_path: Path) -> None:
    with pytest.raises(DataFileError, match="config.json"):
        render_report(tmp_path)
    with pytest.raises(DataFileError):
        render_report(tmp_path / "missing")
    (tmp_path / "config.json").write_text("{truncated")
    with pytest.raises(DataFileError):
        render_report(tmp_path)


# --- failed saves leave nothing half-written ---------------------------------------------------


class _DiskFull(OSError):
    pass


def _files(d: Path) -> set[str]:
    return {p.name for p in d.iterdir()}


def _fail_after_partial_write(target_arg: int = 0):
    """A writer that writes a few bytes to its ``target_arg``-th argument (a file object or a
    path) and then fails, as on a full disk."""
    def write(*args, **kwargs):
        target = args[target_arg]
        if hasattr(target, "write"):
            target.write(b"PARTIAL")
        else:
            Path(target).write_bytes(b"PARTIAL")
        raise _DiskFull("no space left on device")
    return write


def test_failed_result_save_leaves_no_partial_file(tmp_path: Path, pi: PIController,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    res = closed_loop(PMSMTruth(P), pi, np.zeros((10, 2)), np.zeros(10), QUIET)
    npz, js = res.save(tmp_path / "r")
    before = {n: (tmp_path / n).read_bytes() for n in _files(tmp_path)}
    monkeypatch.setattr(np, "savez", _fail_after_partial_write(0))
    with pytest.raises(OutputError):  # the OSError, one line saying so
        res.save(tmp_path / "r")
    with pytest.raises(OutputError):  # the OSError, one line saying so
        res.save(tmp_path / "new")
    assert {n: (tmp_path / n).read_bytes() for n in _files(tmp_path)} == before


def test_failed_dataset_save_leaves_no_partial_file(tmp_path: Path, duffing_ds: Dataset,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    import icndm_mpc.data.files as dataset_file_mod

    monkeypatch.setattr(dataset_file_mod, "_write_npz", _fail_after_partial_write(0))
    with pytest.raises(OutputError):  # the OSError, one line saying so
        save_dataset(duffing_ds, tmp_path / "ds.npz")
    assert _files(tmp_path) == set()


def test_failed_checkpoint_save_leaves_no_partial_file(tmp_path: Path, duffing_ds: Dataset,
                                                       model_dir: Path,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    import torch

    d = tmp_path / "ckpt"
    save_checkpoint(build_model("node", duffing_ds, seed=1), d, ts=duffing_ds.ts)
    before = {n: (d / n).read_bytes() for n in _files(d)}
    monkeypatch.setattr(torch, "save", _fail_after_partial_write(1))
    with pytest.raises(OutputError):  # the OSError, one line saying so
        save_checkpoint(build_model("node", duffing_ds, seed=2), d, ts=duffing_ds.ts)
    assert {n: (d / n).read_bytes() for n in _files(d)} == before
    assert load_model(d).n_states == 2


def test_failed_prediction_model_save_leaves_no_partial_file(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import casadi as ca

    pm = to_casadi(PMSMNominal(P))

    class Failing:
        def __init__(self, path: str) -> None:
            Path(path).write_bytes(b"PARTIAL")

        def pack(self, obj) -> None:
            raise _DiskFull("no space left on device")

    monkeypatch.setattr(ca, "FileSerializer", Failing)
    with pytest.raises(OutputError):  # the OSError, one line saying so
        pm.save(tmp_path / "pm.casadi", ts=1e-4)
    assert _files(tmp_path) == set()


def test_failed_scenario_json_write_leaves_no_partial_file(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from icndm_mpc._core.io import write_json  # what the scenarios write metrics.json with

    target = tmp_path / "metrics.json"
    write_json(target, {"ok": 1})
    with pytest.raises(TypeError):  # not JSON: refused before anything is written
        write_json(target, {"bad": object()})
    real_replace = os.replace

    def failing_replace(src, dst):
        raise _DiskFull("rename failed")

    monkeypatch.setattr(os, "replace", failing_replace)
    with pytest.raises(OutputError):  # the OSError, one line saying so
        write_json(target, {"new": 2})
    monkeypatch.setattr(os, "replace", real_replace)
    assert _files(tmp_path) == {"metrics.json"}
    assert json.loads(target.read_text()) == {"ok": 1}


# --- command line ------------------------------------------------------------------------------


def _cli(argv: list[str], capsys: pytest.CaptureFixture) -> tuple[int, str]:
    try:
        code = cli.main(argv)
    except SystemExit as exc:  # argparse errors
        code = exc.code
    err = capsys.readouterr().err
    return code, err


def test_cli_bad_input_exits_2_with_one_line(tmp_path: Path, capsys, duffing_ds: Dataset,
                                             model_dir: Path) -> None:
    ds = save_dataset(duffing_ds, tmp_path / "ds.npz")
    trunc = tmp_path / "trunc.npz"
    trunc.write_bytes(ds.read_bytes()[:100])
    (tmp_path / "trunc.json").write_text(ds.with_suffix(".json").read_text())
    (tmp_path / "bad.toml").write_text("epochs = 1\nfoo = 2\n")
    (tmp_path / "notamodel").mkdir()
    out = str(tmp_path / "out")
    cases = [
        ["nope"],
        ["simulate", "nope", "--out", str(tmp_path / "x.npz")],
        ["simulate", "duffing", "--trajectories", "0", "--out", str(tmp_path / "x.npz")],
        ["simulate", "duffing", "--steps", "abc", "--out", str(tmp_path / "x.npz")],
        ["simulate", "duffing"],
        ["train", str(tmp_path / "missing.npz"), "--out", out],
        ["train", str(trunc), "--out", out],
        ["train", str(ds), "--model", "nope", "--out", out],
        ["train", str(ds), "--config", str(tmp_path / "bad.toml"), "--out", out],
        ["certify", str(tmp_path / "notamodel")],
        ["certify", str(model_dir), "--samples", "0"],
        ["export", str(tmp_path / "notamodel"), "--ts", "1e-4", "--out", out + ".casadi"],
        ["export", str(model_dir), "--ts", "-1", "--out", out + ".casadi"],
        ["evaluate", str(model_dir), str(ds), "--horizon", "0"],
        ["evaluate", str(model_dir), str(trunc), "--horizon", "5"],
        ["report", str(tmp_path / "notamodel")],
        ["bench", "nope", "--out", out],
    ]
    for argv in cases:
        code, err = _cli(argv, capsys)
        assert code == 2, (argv, code, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in err, (argv, err)
    assert not (tmp_path / "x.npz").exists() and not Path(out).exists()


def _run_scenario(file: str, args: list[str]) -> tuple[int, str]:
    """Exit code and stderr of a scenario script run as its command line."""
    import subprocess

    proc = subprocess.run([sys.executable, str(ROOT / "scenarios" / file), *args],
                          capture_output=True, text=True, timeout=600)
    return proc.returncode, proc.stderr


@pytest.mark.parametrize("script, args", [
    ("pmsm_faults.py", ["--controllers", "nope"]),
    ("pmsm_faults.py", ["--controllers", "pi", "--faults", "meteor"]),
    ("pmsm_faults.py", ["--controllers", "pi", "--duration", "0.001"]),
    ("pmsm_faults.py", ["--controllers", "pi", "--duration", "nan"]),
    ("pmsm_longrun.py", ["--controllers", "pi", "--steps", "0"]),
    ("pmsm_longrun.py", ["--controllers", "pi", "--steps", "10", "--window", "20"]),
    ("pmsm_longrun.py", ["--controllers", "pi,nope"]),
    ("pmsm_tracking.py", ["--controllers", "nope"]),
    ("pmsm_tracking.py", ["--controllers", "pi", "--duration", "0.0001"]),
])
@pytest.mark.slow
def test_scenario_scripts_bad_arguments(tmp_path: Path, script: str, args: list[str]) -> None:
    code, err = _run_scenario(script, [*args, "--out", str(tmp_path / "o")])
    assert code == 2, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert not (tmp_path / "o").exists()


def test_console_entry_point_one_line_error(tmp_path: Path) -> None:
    import subprocess

    proc = subprocess.run([sys.executable, "-m", "icndm_mpc.cli", "report",
                           str(tmp_path / "missing")], capture_output=True, text=True,
                          timeout=300)
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1 and "Traceback" not in proc.stderr


# ----------------------------------------------------------------- settings nested by concern
def test_every_mpc_setting_has_one_table():
    import dataclasses

    from icndm_mpc.control.settings import MPC_TABLES, NMPCSettings, RTISettings, SQPSettings

    placed = [k for keys in MPC_TABLES.values() for k in keys]
    assert len(placed) == len(set(placed))
    for cls in (NMPCSettings, RTISettings, SQPSettings):
        assert {f.name for f in dataclasses.fields(cls)} <= set(placed), cls.__name__


@pytest.mark.parametrize("text, says", [
    # a flat file of before the nesting: every key named with its table
    ("horizon = 10\nmove_weights = [1e-3, 1e-3]\nqp_solver = \"daqp\"\n",
     r"got keys outside them: horizon -> \[horizon\], move_weights -> \[horizon\], "
     r"qp_solver -> \[solver\]"),
    ("[solver]\nhorizon = 10\n", r"\[solver\]: expected horizon in \[horizon\]"),
    ("[horizon]\nhorizn = 10\n", r"\[horizon\]: unknown key 'horizn'; expected one of"),
    ("[tube]\ncurrent_tightening = true\n", r"got keys outside them: unknown \['tube'\]"),
    ("[solver]\nsolver = \"ipopt\"\n", r"\[solver\]: unknown key 'solver'"),  # an NMPC key
])
def test_a_settings_key_outside_its_table_is_named_with_its_place(tmp_path, text, says):
    from icndm_mpc.control.settings import RTISettings

    path = tmp_path / "rti.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=says):
        load_settings(RTISettings, path)
    nested = tmp_path / "ok.toml"
    nested.write_text("[horizon]\nhorizon = 6\n[solver]\nqp_solver = \"osqp\"\n")
    s = load_settings(RTISettings, nested)
    assert (s.horizon, s.qp_solver) == (6, "osqp")
