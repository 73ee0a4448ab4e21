"""Import of measured trajectories (CSV / column npz): round trip and every check firing."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from icndm_mpc._core.errors import ConfigError, DataFileError
from icndm_mpc.data import load_dataset, save_dataset, simulate_dataset
from icndm_mpc.data.measurements import (
    ImportSettings,
    import_measurements,
    motor_ranges,
    read_columns,
    write_csv,
)
from icndm_mpc.plants.pmsm import PMSMParams

PMSM = dict(ts=1e-4, states=("i_d", "i_q"), inputs=("v_d", "v_q", "omega_e"),
            exogenous=("omega_e",))


@pytest.fixture(scope="module")
def pmsm_ds():
    return simulate_dataset("pmsm", 3, 60, seed=4)


def _rows(path: Path) -> list[list[str]]:
    with open(path, newline="") as fh:
        return list(csv.reader(fh))


def _write_rows(path: Path, rows: list[list[str]]) -> Path:
    with open(path, "w", newline="") as fh:
        csv.writer(fh).writerows(rows)
    return path


def test_csv_round_trip_is_bit_exact(pmsm_ds, tmp_path):
    f = write_csv(pmsm_ds, tmp_path / "bench.csv")
    ds, report = import_measurements([f], ImportSettings(**PMSM, trajectory_column="traj"))
    np.testing.assert_array_equal(ds.x, pmsm_ds.x)
    np.testing.assert_array_equal(ds.u, pmsm_ds.u)
    assert ds.meta["exogenous_inputs"] == ["omega_e"]
    assert report.lengths == [60, 60, 60] and report.warnings == []
    # and it saves as a regular dataset
    back = load_dataset(save_dataset(ds, tmp_path / "d.npz"))
    np.testing.assert_array_equal(back.x, pmsm_ds.x)


def test_one_file_per_trajectory_and_npz_columns(pmsm_ds, tmp_path):
    files = []
    for i in range(2):
        cols = {"i_d": pmsm_ds.x[i, :, 0], "i_q": pmsm_ds.x[i, :, 1]}
        u = np.vstack([pmsm_ds.u[i], pmsm_ds.u[i, -1:]])
        cols.update(v_d=u[:, 0], v_q=u[:, 1], omega_e=u[:, 2])
        np.savez(tmp_path / f"t{i}.npz", **cols)
        files.append(tmp_path / f"t{i}.npz")
    ds, _ = import_measurements(files, ImportSettings(**PMSM))
    np.testing.assert_array_equal(ds.u, pmsm_ds.u[:2])


def test_each_check_fires(pmsm_ds, tmp_path):
    f = write_csv(pmsm_ds, tmp_path / "bench.csv")
    rows = _rows(f)
    s = ImportSettings(**PMSM, trajectory_column="traj")
    header = rows[0]
    col = {h: j for j, h in enumerate(header)}

    gap = [r[:] for r in rows]
    gap[5][col["i_q"]] = ""
    with pytest.raises(DataFileError, match="'i_q'.*1 empty or NaN"):
        import_measurements([_write_rows(tmp_path / "gap.csv", gap)], s)

    jit = [r[:] for r in rows]
    jit[10][col["t"]] = repr(float(jit[10][col["t"]]) + 0.2e-4)
    with pytest.raises(DataFileError, match="jitter"):
        import_measurements([_write_rows(tmp_path / "jit.csv", jit)], s)

    hole = [rows[0]] + rows[1:20] + rows[22:]
    with pytest.raises(DataFileError, match="gaps"):
        import_measurements([_write_rows(tmp_path / "hole.csv", hole)], s)

    short = [rows[0]] + rows[1:6]
    with pytest.raises(DataFileError, match="too short"):
        import_measurements([_write_rows(tmp_path / "short.csv", short)], s)

    bad = [[h if h != "omega_e" else "speed" for h in rows[0]]] + rows[1:]
    with pytest.raises(DataFileError, match="missing"):
        import_measurements([_write_rows(tmp_path / "cols.csv", bad)], s)

    milli = [rows[0]] + [r[:] for r in rows[1:]]
    for r in milli[1:]:
        r[col["i_d"]] = repr(float(r[col["i_d"]]) * 1000.0)  # mA instead of A
    units = ImportSettings(**PMSM, trajectory_column="traj", units=motor_ranges(PMSMParams()))
    with pytest.raises(DataFileError, match="wrong units"):
        import_measurements([_write_rows(tmp_path / "milli.csv", milli)], units)

    clip = [rows[0]] + [r[:] for r in rows[1:]]
    top = max(float(r[col["v_d"]]) for r in clip[1:]) + 1.0
    for r in clip[3:8]:
        r[col["v_d"]] = repr(top)
    _, report = import_measurements([_write_rows(tmp_path / "clip.csv", clip)], s)
    assert any("'v_d'" in w and "5 samples look clipped" in w for w in report.warnings)


def test_settings_are_checked():
    with pytest.raises(ConfigError, match="exogenous"):
        ImportSettings(**{**PMSM, "exogenous": ("v_d",)})
    with pytest.raises(ConfigError, match="repeated"):
        ImportSettings(**{**PMSM, "states": ("i_d", "v_d")})
    with pytest.raises(ConfigError, match="paths"):
        import_measurements("x.csv", ImportSettings(**PMSM))
    with pytest.raises(DataFileError, match="no such file"):
        read_columns("/nonexistent/file.csv")


def test_the_import_reports_what_the_data_cover(pmsm_ds, tmp_path):
    # issue #24: samples above i_max counted (a warning), the speed range against n_max
    import dataclasses

    from icndm_mpc.data.measurements import import_for_motor
    from icndm_mpc.plants.motor import load_motor

    motor = load_motor("motors/default.toml")
    ds = dataclasses.replace(pmsm_ds, x=pmsm_ds.x.copy())
    ds.x[0, 5] = [-300.0, 350.0]  # 461 A: above i_max = 400 A
    write_csv(ds, tmp_path / "d.csv")
    got, report = import_for_motor([tmp_path / "d.csv"],
                                   ImportSettings(**PMSM, trajectory_column="traj"), motor)
    cov = got.meta["coverage"]
    assert cov["samples_above_i_max"] == 1 and cov["current_max_per_i_max"] > 1.15
    w = ds.u[..., 2] / motor.params.omega_e_max
    assert cov["speed_range_per_max"] == [pytest.approx(w.min()), pytest.approx(w.max())]
    assert [m for m in report.warnings if "above i_max" in m] == [
        f"1 of {ds.x.size // 2} current samples above i_max = 400 A (largest 461 A, 1.15 i_max)"]
    assert report.coverage.startswith("coverage: speed ") and report.coverage in report.summary()
