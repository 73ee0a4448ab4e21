"""Datasets: simulation, bit-exact files, rejection of bad files, splits, normalisation."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from icndm_mpc._core.errors import ConfigError, DataFileError, SolverError
from icndm_mpc.data import (
    FORMAT_TAG,
    FORMAT_VERSION,
    Dataset,
    Normalization,
    load_dataset,
    save_dataset,
    simulate_dataset,
    split,
)
from icndm_mpc.plants import get_system


@pytest.fixture(scope="module")
def duffing_ds() -> Dataset:
    return simulate_dataset("duffing", 10, 60, seed=3)


def _saved(ds: Dataset, tmp_path: Path) -> tuple[Path, Path]:
    npz = save_dataset(ds, tmp_path / "d.npz")
    return npz, npz.with_suffix(".json")


# ---------------------------------------------------------------- simulate_dataset


@pytest.mark.parametrize("name", ["duffing", "duffing_chaotic", "vanderpol", "lorenz"])
def test_simulate_dataset_deterministic_and_documented(name):
    a = simulate_dataset(name, 3, 40, seed=5)
    b = simulate_dataset(name, 3, 40, seed=5)
    c = simulate_dataset(name, 3, 40, seed=6)
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.u, b.u)
    assert not np.array_equal(a.u, c.u) and not np.array_equal(a.x[:, 0], c.x[:, 0])
    plant = get_system(name, **a.meta["params"])
    exc = plant.excitation
    assert a.ts == plant.default_ts
    assert a.x.shape == (3, 41, plant.n_states) and a.u.shape == (3, 40, plant.n_inputs)
    assert a.meta["system"] == name and a.meta["seed"] == 5
    assert a.meta["state_names"] == list(plant.state_names)
    assert a.meta["input_units"] == list(plant.input_units)
    assert a.meta["exogenous_inputs"] == []
    assert a.meta["generator"]["kind"] == "multisine+aprbs"
    # initial states in the documented box, inputs within the documented bound
    assert np.all(a.x[:, 0] >= exc.x0_low) and np.all(a.x[:, 0] <= exc.x0_high)
    assert np.abs(a.u).max() <= exc.ms_amplitude + exc.aprbs_level
    # the states are the plant's response to the recorded inputs
    np.testing.assert_array_equal(plant.simulate(a.x[:, 0], a.u, a.ts), a.x)


def test_simulate_dataset_time_dependence_is_recorded():
    d = simulate_dataset("duffing_chaotic", 2, 20, seed=0)
    assert d.meta["forcing"]["gamma"] == 0.5 and d.meta["forcing"]["omega"] == 1.2
    assert "forcing" not in simulate_dataset("duffing", 2, 20, seed=0).meta
    lz = simulate_dataset("lorenz", 2, 300, seed=4)
    assert lz.meta["params"]["schedule_seed"] == 4  # the dataset seed seeds the schedule
    sched = lz.meta["schedule"]
    assert sched["switch_times"][0] == 0.0 and max(sched["switch_times"]) <= 300 * lz.ts
    assert len(sched["switch_times"]) == len(sched["regimes"])
    other = simulate_dataset("lorenz", 2, 300, seed=4, schedule_seed=9)
    assert other.meta["params"]["schedule_seed"] == 9
    np.testing.assert_array_equal(other.u, lz.u)  # same inputs, another schedule
    assert not np.array_equal(other.x, lz.x)


def test_simulate_dataset_ts_and_params():
    d = simulate_dataset("vanderpol", 2, 30, seed=0, ts=0.1, mu=0.5)
    assert d.ts == 0.1 and d.meta["params"] == {"mu": 0.5}
    assert d.meta["generator"]["f_max"] <= 0.4 / 0.1


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"system": "duffin"}, "unknown system 'duffin'.*duffing"),
        ({"n_trajectories": 0}, "n_trajectories: expected an integer >= 1, got 0"),
        ({"n_trajectories": 2.5}, "n_trajectories"),
        ({"n_steps": -3}, "n_steps: expected an integer >= 1, got -3"),
        ({"seed": -1}, "seed: expected an integer >= 0"),
        ({"ts": -0.01}, "ts: expected a finite number > 0"),
        ({"ts": float("nan")}, "ts"),
        ({"gama": 1.0}, "unknown key"),
    ],
)
def test_simulate_dataset_rejects_bad_arguments(kwargs, match):
    args = {"system": "duffing", "n_trajectories": 2, "n_steps": 5, "seed": 0, **kwargs}
    with pytest.raises(ConfigError, match=match):
        simulate_dataset(**args)


def test_simulate_dataset_pmsm_uses_closed_loop_excitation():
    pmsm = pytest.importorskip("icndm_mpc.plants.pmsm")
    for name, truth in (("pmsm", True), ("pmsm_nominal", False)):
        ds = simulate_dataset(name, 2, 40, seed=3)
        # the truth's data behind the typical inverter (commands recorded), the nominal's not
        inverter = get_system(name).inverter
        assert (inverter is not None) is truth
        x, u = pmsm.excite(2, 40, 3, ts=1e-4, truth=truth, inverter=inverter)
        np.testing.assert_array_equal(ds.x, x)
        np.testing.assert_array_equal(ds.u, u)
        assert ds.ts == 1e-4 and ds.meta["generator"]["truth"] is truth
        assert ds.meta["exogenous_inputs"] == ["omega_e"]
        assert ds.meta["input_names"][-1] == "omega_e"


def test_simulate_dataset_divergence_is_an_error():
    with pytest.raises(SolverError, match="finite.*ts=10"):
        simulate_dataset("duffing", 2, 20, seed=0, ts=10.0)


# ---------------------------------------------------------------- files


def test_round_trip_is_bit_exact(duffing_ds, tmp_path):
    npz, js = _saved(duffing_ds, tmp_path)
    assert npz == tmp_path / "d.npz" and js.is_file()
    for path in (npz, js, tmp_path / "d"):
        back = load_dataset(path)
        assert back.x.tobytes() == duffing_ds.x.tobytes()
        assert back.u.tobytes() == duffing_ds.u.tobytes()
        assert back.ts == duffing_ds.ts
        assert back.meta == json.loads(json.dumps(duffing_ds.meta))
    header = json.loads(js.read_text())
    assert header["format"] == FORMAT_TAG and header["version"] == FORMAT_VERSION
    for key in ("system", "params", "seed", "ts", "state_names", "state_units", "input_names"):
        assert key in header
    assert header["exogenous_inputs"] == [] and header["generator"]["kind"] == "multisine+aprbs"
    assert len(header["arrays"]["sha256"]) == 64
    # atomic writes leave no temporary files behind
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.json", "d.npz"]


def test_round_trip_of_a_split_and_of_a_lorenz_dataset(tmp_path):
    lz = simulate_dataset("lorenz", 4, 30, seed=1)
    train, _, _ = split(lz, seed=2)
    for i, ds in enumerate((lz, train)):
        back = load_dataset(save_dataset(ds, tmp_path / f"sub{i}" / "l.npz"))
        assert back.x.tobytes() == ds.x.tobytes() and back.u.tobytes() == ds.u.tobytes()
        assert back.meta["schedule"] == lz.meta["schedule"]
    assert load_dataset(tmp_path / "sub1" / "l").meta["split"] == "train"


def test_save_rejects_bad_metadata(tmp_path):
    x, u = np.zeros((1, 3, 2)), np.zeros((1, 2, 1))
    with pytest.raises(ConfigError, match="state_names"):
        save_dataset(Dataset(x, u, 0.1, {"input_names": ["u"]}), tmp_path / "a.npz")
    meta = {"state_names": ["a"], "input_names": ["u"], "exogenous_inputs": []}
    with pytest.raises(ConfigError, match="expected 2 state_names"):
        save_dataset(Dataset(x, u, 0.1, meta), tmp_path / "a.npz")
    meta = {"state_names": ["a", "b"], "input_names": ["u"], "version": 3, "exogenous_inputs": []}
    with pytest.raises(ConfigError, match="reserved"):
        save_dataset(Dataset(x, u, 0.1, meta), tmp_path / "a.npz")
    meta = {"state_names": ["a", "b"], "input_names": ["u"], "obj": object(),
            "exogenous_inputs": []}
    with pytest.raises(ConfigError, match="JSON"):
        save_dataset(Dataset(x, u, 0.1, meta), tmp_path / "a.npz")
    assert list(tmp_path.iterdir()) == []
    # exogenous_inputs has no default: left out, nothing is written and the message names
    # the key and the input names
    meta = {"state_names": ["a", "b"], "input_names": ["u"], "n": np.int64(3)}
    with pytest.raises(ConfigError, match=r"'exogenous_inputs'.*\['u'\]"):
        save_dataset(Dataset(x, u, 0.1, meta), tmp_path / "a.npz")
    assert list(tmp_path.iterdir()) == []
    # a minimal dataset saves, with no exogenous inputs said explicitly
    meta = {**meta, "exogenous_inputs": []}
    back = load_dataset(save_dataset(Dataset(x, u, 0.1, meta), tmp_path / "a"))
    assert back.meta == {**meta, "n": 3}


def test_missing_files(duffing_ds, tmp_path):
    with pytest.raises(DataFileError, match="found none"):
        load_dataset(tmp_path / "nothing.npz")
    npz, js = _saved(duffing_ds, tmp_path)
    js.unlink()
    with pytest.raises(DataFileError, match=r"d\.json.*found none"):
        load_dataset(npz)


def test_truncated_npz(duffing_ds, tmp_path):
    npz, _ = _saved(duffing_ds, tmp_path)
    data = npz.read_bytes()
    for cut in (0, 10, len(data) // 2, len(data) - 5):
        npz.write_bytes(data[:cut])
        with pytest.raises(DataFileError, match="truncated or corrupt"):
            load_dataset(npz)


def test_corrupt_npz(duffing_ds, tmp_path):
    npz, _ = _saved(duffing_ds, tmp_path)
    data = bytearray(npz.read_bytes())
    data[len(data) // 3] ^= 0xFF  # inside the stored x array
    npz.write_bytes(bytes(data))
    with pytest.raises(DataFileError, match="truncated or corrupt|sha256"):
        load_dataset(npz)


def test_checksum_mismatch(duffing_ds, tmp_path):
    npz, _ = _saved(duffing_ds, tmp_path)
    x = duffing_ds.x.copy()
    x[1, 2, 0] = np.nextafter(x[1, 2, 0], np.inf)  # one ulp
    np.savez(npz, x=x, u=duffing_ds.u)  # a valid archive with other data
    with pytest.raises(DataFileError, match="expected sha256 [0-9a-f]{64}.*got [0-9a-f]{64}"):
        load_dataset(npz)


def test_foreign_files(duffing_ds, tmp_path):
    npz, js = _saved(duffing_ds, tmp_path)
    header = json.loads(js.read_text())
    js.write_text(json.dumps({**header, "format": "something-else"}))
    with pytest.raises(DataFileError, match="expected format 'icndm-mpc-dataset', got 'some"):
        load_dataset(npz)
    js.write_text(json.dumps([1, 2, 3]))
    with pytest.raises(DataFileError, match="expected format"):
        load_dataset(npz)
    js.write_text("{not json")
    with pytest.raises(DataFileError, match="expected JSON"):
        load_dataset(npz)
    js.write_text(json.dumps({**header, "version": FORMAT_VERSION + 1}))
    with pytest.raises(DataFileError, match=f"expected format version {FORMAT_VERSION}, got 2"):
        load_dataset(npz)
    js.write_text(json.dumps(header))
    np.savez(npz, states=duffing_ds.x, u=duffing_ds.u)
    with pytest.raises(DataFileError, match=r"expected arrays \['u', 'x'\], got \['states', 'u'\]"):
        load_dataset(npz)
    npz.write_bytes(b"PK\x03\x04 this is not a zip archive at all")
    with pytest.raises(DataFileError, match="truncated or corrupt"):
        load_dataset(npz)


def test_shape_and_name_mismatch(duffing_ds, tmp_path):
    npz, js = _saved(duffing_ds, tmp_path)
    header = json.loads(js.read_text())
    js.write_text(json.dumps({**header, "state_names": ["x", "v", "w"]}))
    with pytest.raises(DataFileError, match=r"expected 2 state_names .*got 3"):
        load_dataset(npz)
    js.write_text(json.dumps({**header, "exogenous_inputs": ["omega_e"]}))
    with pytest.raises(DataFileError, match="exogenous_inputs"):
        load_dataset(npz)
    bad = {**header, "arrays": {**header["arrays"], "x": [10, 61, 3]}}
    js.write_text(json.dumps(bad))
    with pytest.raises(
        DataFileError, match=r"expected x of shape \(10, 61, 3\).*got \(10, 61, 2\)"
    ):
        load_dataset(npz)
    js.write_text(json.dumps({**header, "ts": -1.0}))
    with pytest.raises(DataFileError, match="ts"):
        load_dataset(npz)
    np.savez(npz, x=duffing_ds.x.astype(np.float32), u=duffing_ds.u)
    js.write_text(json.dumps(header))
    with pytest.raises(DataFileError, match="float64, got float32"):
        load_dataset(npz)


# ---------------------------------------------------------------- splits and normalisation


def test_split_disjoint_nonempty_seeded(duffing_ds):
    train, val, test = split(duffing_ds, seed=1)
    idx = [p.meta["trajectories"] for p in (train, val, test)]
    assert [len(i) for i in idx] == [7, 2, 1]  # largest remainder: the tie goes to val
    assert sorted(sum(idx, [])) == list(range(10))
    for part, name in zip((train, val, test), ("train", "val", "test"), strict=True):
        assert part.meta["split"] == name
        np.testing.assert_array_equal(part.x, duffing_ds.x[part.meta["trajectories"]])
        np.testing.assert_array_equal(part.u, duffing_ds.u[part.meta["trajectories"]])
    again = split(duffing_ds, seed=1)
    assert [p.meta["trajectories"] for p in again] == idx
    other = split(duffing_ds, seed=2)
    assert [p.meta["trajectories"] for p in other] != idx
    three = split(simulate_dataset("duffing", 3, 5, seed=0), seed=0)
    assert [p.n_trajectories for p in three] == [1, 1, 1]


def test_split_rejects_too_few_and_bad_fractions(duffing_ds):
    two = simulate_dataset("duffing", 2, 5, seed=0)
    with pytest.raises(ConfigError, match="at least 3 trajectories.*got 2"):
        split(two)
    with pytest.raises(ConfigError, match="summing to 1"):
        split(duffing_ds, fractions=(0.7, 0.2, 0.2))
    with pytest.raises(ConfigError, match="> 0"):
        split(duffing_ds, fractions=(1.0, 0.0, 0.0))


def test_normalisation_from_training_split_only(duffing_ds):
    train, val, test = split(duffing_ds, seed=0)
    norm = Normalization.from_dataset(train)
    x = duffing_ds.x[train.meta["trajectories"]].reshape(-1, 2)
    np.testing.assert_allclose(norm.x_mean, x.mean(0), rtol=1e-14)
    np.testing.assert_allclose(norm.x_std, x.std(0), rtol=1e-14)
    rate = np.diff(duffing_ds.x[train.meta["trajectories"]], axis=1) / duffing_ds.ts
    np.testing.assert_allclose(norm.dx_scale, rate.reshape(-1, 2).std(0), rtol=1e-14)
    full = Normalization.from_dataset(duffing_ds)
    assert not np.allclose(full.x_mean, norm.x_mean)  # val/test data would have changed it
