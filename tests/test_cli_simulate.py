"""`icndm-mpc simulate`: files, determinism per seed, exit code 2 on bad input."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from icndm_mpc.cli import main
from icndm_mpc.data import load_dataset


def _simulate(tmp_path: Path, name: str, *extra: str) -> int:
    return main(["simulate", "duffing", "--trajectories", "2", "--steps", "50",
                 "--out", str(tmp_path / name), *extra])  # fmt: skip


def test_simulate_writes_dataset_deterministic_per_seed(tmp_path, capsys):
    assert _simulate(tmp_path, "a.npz", "--seed", "0") == 0
    out = capsys.readouterr().out
    assert "a.npz" in out and "2 trajectories x 50 steps" in out
    assert _simulate(tmp_path, "b.npz", "--seed", "0") == 0
    assert _simulate(tmp_path, "c.npz", "--seed", "1") == 0
    a, b, c = (load_dataset(tmp_path / f"{n}.npz") for n in "abc")
    assert a.x.shape == (2, 51, 2) and a.u.shape == (2, 50, 1)
    assert a.meta["system"] == "duffing" and a.meta["seed"] == 0
    assert a.x.tobytes() == b.x.tobytes() and a.u.tobytes() == b.u.tobytes()
    for ext in ("npz", "json"):  # byte-identical files (no timestamps in the archive)
        assert (tmp_path / f"a.{ext}").read_bytes() == (tmp_path / f"b.{ext}").read_bytes()
    assert not np.array_equal(a.x, c.x)


def test_simulate_ts_and_list(tmp_path, capsys):
    assert _simulate(tmp_path, "t.npz", "--ts", "0.02") == 0
    assert load_dataset(tmp_path / "t.npz").ts == 0.02
    capsys.readouterr()
    assert main(["simulate", "--list"]) == 0
    names = capsys.readouterr().out.split()
    assert {"duffing", "duffing_chaotic", "vanderpol", "lorenz", "pmsm", "pmsm_nominal"} <= set(
        names
    )


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["simulate", "nosuch", "--out", "x.npz"], "unknown system 'nosuch'"),
        (["simulate", "duffing", "--ts", "-0.1", "--out", "x.npz"], "ts: expected"),
        (["simulate", "duffing", "--trajectories", "0", "--out", "x.npz"], "n_trajectories"),
        (["simulate", "duffing", "--steps", "-5", "--out", "x.npz"], "n_steps"),
        (["simulate", "duffing", "--seed", "-2", "--out", "x.npz"], "seed"),
        (["simulate", "duffing", "--steps", "many", "--out", "x.npz"], "invalid int value"),
        (["simulate", "duffing"], "--out"),
    ],
)
def test_bad_input_exit_code_2_one_line(argv, match, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse errors exit through SystemExit
        code = exc.code
    err = capsys.readouterr().err
    assert code == 2
    assert match in err
    assert "Traceback" not in err
    assert len(err.strip().splitlines()) == 1, err
    assert list(tmp_path.iterdir()) == []  # nothing written


def test_console_script_help_lists_simulate():
    # the console script installed beside the interpreter running the tests (.venv/bin)
    exe = Path(sys.executable).parent / "icndm-mpc"
    assert exe.exists(), f"expected the console script at {exe}; install the project"
    res = subprocess.run([str(exe), "--help"], capture_output=True, text=True, timeout=120,
                         check=False)  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert "simulate" in res.stdout


def test_simulate_pmsm(tmp_path):
    pytest.importorskip("icndm_mpc.plants.pmsm")
    argv = ["simulate", "pmsm", "--trajectories", "2", "--steps", "500", "--seed", "0",
            "--out", str(tmp_path / "p.npz")]  # fmt: skip
    assert main(argv) == 0
    ds = load_dataset(tmp_path / "p.npz")
    assert ds.meta["state_names"] == ["i_d", "i_q"]
    assert ds.meta["input_names"] == ["v_d", "v_q", "omega_e"]
    assert ds.meta["state_units"] == ["A", "A"]
    assert ds.meta["input_units"] == ["V", "V", "rad/s"]
    assert ds.meta["exogenous_inputs"] == ["omega_e"]
    assert ds.ts == 1e-4
    assert ds.x.shape == (2, 501, 2) and ds.u.shape == (2, 500, 3)
    assert ds.meta["system"] == "pmsm" and ds.meta["generator"]["truth"] is True
