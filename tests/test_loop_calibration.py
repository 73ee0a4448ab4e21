"""Calibration on what the loop visits: closed-loop data of the controllers' own transients
(icndm_mpc.campaigns.loop_data), calibrated beside the open-loop set, and the exceedance on
held-out closed-loop starts per region (icndm_mpc.control.calibration)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from icndm_mpc._core.errors import ConfigError
from icndm_mpc.campaigns.loop_data import GENERATOR_KIND, loop_references, simulate_loop
from icndm_mpc.control.calibration import REGIONS, calibrate_model_error
from icndm_mpc.data import save_dataset, simulate_dataset
from icndm_mpc.plants.pmsm import PMSMParams

pytestmark = pytest.mark.usefixtures("quiet_runtime")
P = PMSMParams()


def test_loop_references_hold_on_the_limit_and_inside():
    refs = loop_references(np.random.default_rng(0), 4000, P.i_max)
    mag = np.linalg.norm(refs, axis=1)
    on = np.isclose(mag, P.i_max)
    assert 0.45 < on.mean() < 0.75 and np.all(mag <= P.i_max + 1e-9)
    assert np.all(refs[:, 0] <= 1e-9)  # i_d <= 0
    holds = np.diff(np.flatnonzero(np.any(np.diff(refs, axis=0) != 0, axis=1)))
    assert holds.min() >= 20 and holds.max() < 80


@pytest.fixture(scope="module")
def sets(tmp_path_factory, root):
    d = tmp_path_factory.mktemp("loop")
    model = root / "models" / "pmsm_icndm_small"
    paths = {}
    for name, seed, runs in (("cal", 11, 6), ("held", 12, 3)):
        ds = simulate_loop(model, "icndm-rti-py", runs, seed, steps=120, progress=False)
        paths[name] = save_dataset(ds, d / f"{name}.npz")
    open_loop = simulate_dataset("pmsm", 6, 600, seed=1)  # the model's data plant: its inverter
    paths["open"] = save_dataset(open_loop, d / "open.npz")
    return model, paths


@pytest.mark.slow
def test_closed_loop_data_record_the_applied_voltage_and_the_generator(sets):
    from icndm_mpc.data import load_dataset

    _, paths = sets
    ds = load_dataset(paths["cal"])
    assert ds.x.shape == (6, 121, 2) and ds.u.shape == (6, 120, 3)
    gen = ds.meta["generator"]
    assert gen["kind"] == GENERATOR_KIND and gen["controller"] == "icndm-rti-py"
    # behind the inverter the model's own training data recorded (its calibration plant)
    from icndm_mpc.campaigns.registry import model_inverter
    from icndm_mpc.plants.pmsm.inverter import recorded_inverter

    assert recorded_inverter(ds.meta) == model_inverter(sets[0]) is not None
    # it drove towards the limit (the small model's tube keeps it some amperes inside)
    assert np.linalg.norm(ds.x, axis=-1).max() > 0.8 * P.i_max
    assert np.all(np.linalg.norm(ds.u[..., :2], axis=-1) <= P.u_max * (1 + 1e-9))
    assert np.all(np.ptp(ds.u[..., 2], axis=1) == 0)  # the speed held per run


@pytest.mark.slow
def test_the_bound_is_the_larger_of_both_families_and_held_out_is_counted(sets):
    model, paths = sets
    kw = dict(eps=0.05, delta=0.1, stride=5, steps=3)
    alone = calibrate_model_error(model, paths["open"], **kw)
    rec = calibrate_model_error(model, paths["open"], closed_loop=[paths["cal"]],
                                held_out=[paths["held"]], loop_stride=2, **kw)
    assert rec["delta_each"] == pytest.approx(alone["delta_each"] / 2)  # two families
    b_open, b_cl = (np.array(rec[k]["m_step"]) for k in ("open_loop", "closed_loop"))
    np.testing.assert_allclose(rec["m_step"], np.maximum(b_open, b_cl))
    assert rec["value"] == rec["m_step"][0]
    assert np.all(b_open >= np.array(alone["m_step"]) - 1e-12)  # a smaller delta: larger
    assert rec["closed_loop"]["controllers"] == ["icndm-rti-py"]
    assert "--closed-loop" in rec["command"] and "--held-out" in rec["command"]
    # the recorded command regenerates the closed-loop set, bit for bit
    import shlex

    from icndm_mpc.campaigns.loop_data import main
    from icndm_mpc.data.files import dataset_sha256

    argv = shlex.split(rec["closed_loop"]["data_commands"][0])[3:]
    out = argv.index("--out") + 1
    argv[out] = str(paths["cal"].parent / "again.npz")
    assert main([*argv, "--quiet"]) == 0
    assert dataset_sha256(argv[out]) == rec["closed_loop"]["data_with_meta_sha256"][0]
    # the held-out one-step exceedance, recounted here from the exported step
    from icndm_mpc.campaigns.registry import shipped_model
    from icndm_mpc.data import load_dataset

    F = shipped_model(model).discrete(1e-4)
    held = load_dataset(paths["held"])
    starts = held.u.shape[1] - 3 + 1
    x, u = held.x[:, :starts].reshape(-1, 2), held.u[:, :starts].reshape(-1, 3)
    e1 = np.linalg.norm(held.x[:, 1:starts + 1].reshape(-1, 2) - np.asarray(F(x.T, u.T)).T,
                        axis=1)
    ho = rec["held_out"]
    assert ho["starts"] == e1.size
    assert ho["exceedance_eps"]["b_1"] == pytest.approx(np.mean(e1 > rec["value"]) / 0.05)
    assert sum(r["starts"] for r in ho["regions"]) == ho["starts"]
    assert sum(r["exceeded"]["b_1"] for r in ho["regions"]) == ho["exceeded"]["b_1"]
    assert ho["exceeded"]["b_1"] == int(np.count_nonzero(e1 > rec["value"]))
    alone_ex = ho["exceedance_eps_open_loop_bound"]  # the open-loop family's bound alone
    assert set(alone_ex) == set(ho["exceedance_eps"])
    assert all(ho["exceedance_eps"][k] <= alone_ex[k] for k in alone_ex)  # b >= b_open
    assert len(ho["regions"]) <= len(REGIONS)


@pytest.mark.slow
def test_open_loop_data_are_refused_as_closed_loop_data(sets):
    model, paths = sets
    with pytest.raises(ConfigError, match="expected a dataset of icndm_mpc.campaigns.loop_data"):
        calibrate_model_error(model, paths["open"], eps=0.05, delta=0.1, stride=5, steps=3,
                              closed_loop=[paths["open"]])
    with pytest.raises(ConfigError, match="expected runs the calibration does not see"):
        calibrate_model_error(model, paths["open"], eps=0.05, delta=0.1, stride=5, steps=3,
                              closed_loop=[paths["cal"]], held_out=[paths["cal"]])


def test_the_open_loop_tube_needs_the_cards_record(tmp_path, monkeypatch, root):
    import shutil

    import icndm_mpc.campaigns.stress_tubes as st

    folder = tmp_path / "m"
    shutil.copytree(root / "models" / "pmsm_icndm", folder)
    card = json.loads((folder / "card.json").read_text())
    card.pop("model_error_bound_open_loop", None)
    (folder / "card.json").write_text(json.dumps(card))
    monkeypatch.setattr(st, "_MODEL", folder)
    with pytest.raises(ConfigError, match="expected 'model_error_bound_open_loop'"):
        st._source(st.OPEN_TUBE)
