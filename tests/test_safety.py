"""Issue #26: nothing lost, nothing foreign loaded.

Training output (a fresh sibling folder swapped in when finished, the lock, resume checks),
non-finite weights, the dataset's metadata checksum, evaluation on foreign data, the private
compiled-code cache, one clear line for each bad input, the streaming import and the umask.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import duffing_data

from icndm_mpc import cli
from icndm_mpc._core.errors import DataFileError, ModelFileError, TrainingError
from icndm_mpc.data import Dataset, save_dataset
from icndm_mpc.training import TrainConfig, build_model, fit, load_model, loop
from icndm_mpc.training.output import output_lock, staging_dir

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[1]
SMALL = dict(epochs=2, steps_per_epoch=3, batch_size=4, window=5, n_contraction=16,
             val_horizon=20, val_windows=4, monitor_samples=64, cert_samples=0, cert_pairs=2,
             cert_horizon=20, threads=1)
HP = dict(hidden=(8,), encoder_hidden=(), latent=2, metric_hidden=(4,))


@pytest.fixture(scope="module")
def data():
    return duffing_data(6, 100, 0), duffing_data(2, 100, 1)


def _bytes(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


def _interrupt_after(monkeypatch, calls: int) -> None:
    """``val_mse`` raises KeyboardInterrupt on call ``calls`` (a kill in mid-run)."""
    real, seen = loop.val_mse, {"n": 0}

    def crash(*args, **kwargs):
        seen["n"] += 1
        if seen["n"] == calls:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(loop, "val_mse", crash)


# --- 1. training output ------------------------------------------------------------------------


def test_interrupted_train_leaves_the_trained_model_and_a_refused_unfinished_folder(
        data, tmp_path, monkeypatch):
    train, val = data
    cfg = TrainConfig(**SMALL)
    out = tmp_path / "m"
    fit(build_model("icndm", train, seed=1, **HP), train, val, cfg, out, progress=False)
    (out / "README.md").write_text("mine\n")
    before = _bytes(out)
    assert {"weights.pt", "model.json", "card.json", "last.pt", "last.json"} <= set(before)
    _interrupt_after(monkeypatch, 3)
    with pytest.raises(KeyboardInterrupt):
        fit(build_model("icndm", train, seed=2, **HP), train, val, cfg, out, progress=False,
            command="icndm-mpc train d.npz --out m")
    assert _bytes(out) == before  # byte-identical
    stage = staging_dir(out)
    assert (stage / "UNFINISHED.json").is_file()
    with pytest.raises(ModelFileError, match=r"unfinished training run.*resume it with: "
                       r"icndm-mpc train d.npz --out m --resume"):
        load_model(stage)
    assert cli.main(["export", str(stage), "--ts", "0.05", "--out", str(tmp_path / "e")]) == 2
    assert not (tmp_path / "e.casadi").exists()
    monkeypatch.undo()
    res = fit(build_model("icndm", train, seed=2, **HP), train, val, cfg, out, resume=True,
              progress=False)
    assert res.out_dir == out.resolve() and not stage.exists()
    assert not (tmp_path / ".m.lock").exists()
    assert (out / "README.md").read_text() == "mine\n"  # the user's file is carried over
    assert _bytes(out)["weights.pt"] != before["weights.pt"]
    load_model(out)


def test_a_second_process_training_into_the_same_folder_exits_2(data, tmp_path, capsys):
    train, _ = data
    ds = save_dataset(train, tmp_path / "d.npz")
    out = tmp_path / "m"
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time\nfrom icndm_mpc.training.output import "
         "output_lock\nwith output_lock(sys.argv[1]):\n print('held', flush=True)\n"
         " time.sleep(60)\n", str(out)],
        stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    try:
        assert holder.stdout.readline().strip() == "held"
        assert cli.main(["train", str(ds), "--out", str(out), "--epochs", "1", "--quiet"]) == 2
        err = capsys.readouterr().err
        assert f"in use by another training run (pid {holder.pid}" in err
        assert err.count("\n") == 1
        assert not out.exists() and not staging_dir(out).exists()
    finally:
        holder.kill()
        holder.wait()
    # the kernel dropped the killed holder's lock: its file stays but no longer blocks
    assert (tmp_path / ".m.lock").is_file()
    with output_lock(out) as lock:
        assert lock.read_text().strip() == str(os.getpid())
    assert not lock.exists()  # a run that ends removes it


def test_the_lock_also_refuses_fit_in_process(data, tmp_path):
    train, val = data
    with output_lock(tmp_path / "m"), pytest.raises(TrainingError, match=f"pid {os.getpid()}"):
        fit(build_model("icndm", train, seed=1, **HP), train, val, TrainConfig(**SMALL),
            tmp_path / "m", progress=False)


def test_resume_refuses_another_dataset_other_settings_and_damaged_files(
        data, tmp_path, monkeypatch):
    train, val = data
    cfg = TrainConfig(**{**SMALL, "epochs": 3})
    out = tmp_path / "m"
    _interrupt_after(monkeypatch, 3)
    with pytest.raises(KeyboardInterrupt):
        fit(build_model("icndm", train, seed=1, **HP), train, val, cfg, out, progress=False)
    monkeypatch.undo()
    other = duffing_data(6, 100, 5)
    with pytest.raises(TrainingError, match="expected the dataset of the run .* got another"):
        fit(build_model("icndm", other, seed=1, **HP), other, val, cfg, out, resume=True,
            progress=False)
    with pytest.raises(TrainingError, match=r"differ .* in epochs \(run: 3, now: 4\); resume"):
        fit(build_model("icndm", train, seed=1, **HP), train, val,
            TrainConfig(**{**SMALL, "epochs": 4}), out, resume=True, progress=False,
            command="other")
    with pytest.raises(ModelFileError, match="resume it with: fit"):  # still the run's command
        load_model(staging_dir(out))
    last = staging_dir(out) / "last.pt"
    good = last.read_bytes()
    for damaged in (good[: len(good) // 2], b""):
        last.write_bytes(damaged)
        with pytest.raises(TrainingError, match="damaged or does not belong"):
            fit(build_model("icndm", train, seed=1, **HP), train, val, cfg, out, resume=True,
                progress=False)
    (staging_dir(out) / "last.json").write_text("{")
    last.write_bytes(good)
    with pytest.raises(TrainingError, match="damaged or does not belong"):
        fit(build_model("icndm", train, seed=1, **HP), train, val, cfg, out, resume=True,
            progress=False)


def test_cli_resume_on_another_dataset_exits_2(data, tmp_path, capsys, monkeypatch):
    train, _ = data
    a = save_dataset(duffing_data(8, 100, 0), tmp_path / "a.npz")
    b = save_dataset(duffing_data(8, 100, 7), tmp_path / "b.npz")
    cfg = tmp_path / "c.toml"
    cfg.write_text("\n".join(f"{k} = {v}" for k, v in SMALL.items())
                   + "\n[model]\nhidden = [8]\nmetric_hidden = [4]\n")
    out = tmp_path / "m"
    _interrupt_after(monkeypatch, 3)
    with pytest.raises(KeyboardInterrupt):
        cli.main(["train", str(a), "--out", str(out), "--config", str(cfg), "--quiet"])
    monkeypatch.undo()
    assert cli.main(["train", str(b), "--out", str(out), "--config", str(cfg), "--quiet",
                     "--resume"]) == 2
    err = capsys.readouterr().err
    assert "another one" in err and err.count("\n") == 1
    assert cli.main(["train", str(a), "--out", str(out), "--config", str(cfg), "--quiet",
                     "--resume"]) == 0
    assert (out / "weights.pt").is_file() and not staging_dir(out).exists()


@pytest.mark.slow
def test_sigkilled_cli_train_leaves_the_model_byte_identical(data, tmp_path):
    """The issue's "done when", shortened: SIGKILL once the run has written its first epoch."""
    train, _ = data
    ds = save_dataset(duffing_data(8, 100, 0), tmp_path / "d.npz")
    cfg = tmp_path / "c.toml"
    cfg.write_text("\n".join(f"{k} = {v}" for k, v in {**SMALL, "epochs": 1}.items())
                   + "\n[model]\nhidden = [8]\nmetric_hidden = [4]\n")
    out = tmp_path / "m"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "icndm_mpc.cli", "train", str(ds), "--out", str(out),
           "--config", str(cfg), "--quiet"]
    subprocess.run(cmd, check=True, env=env, capture_output=True, timeout=300)
    before = _bytes(out)
    long = tmp_path / "long.toml"
    long.write_text(cfg.read_text().replace("epochs = 1", "epochs = 100000"))
    proc = subprocess.Popen([*cmd[:-3], "--config", str(long), "--quiet"], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 120
        while not (staging_dir(out) / "last.json").is_file():
            assert time.monotonic() < deadline and proc.poll() is None
            time.sleep(0.2)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert _bytes(out) == before
    with pytest.raises(ModelFileError, match="--resume"):
        load_model(staging_dir(out))


# --- 2. non-finite weights, the metadata checksum, foreign data -------------------------------


@pytest.fixture
def nan_model(data, tmp_path) -> tuple[Path, str]:
    train, _ = data
    from icndm_mpc.training import save_checkpoint

    model = build_model("icndm", train, seed=0, **HP)
    name = next(n for n, _ in model.named_parameters())
    with torch.no_grad():
        dict(model.named_parameters())[name].view(-1)[0] = float("nan")
    return save_checkpoint(model, tmp_path / "nan", ts=train.ts, dataset_meta=train.meta), name


def test_non_finite_weights_are_refused_naming_the_tensor(nan_model, tmp_path, capsys, data):
    nan_model, name = nan_model
    with pytest.raises(ModelFileError, match=f"tensor '{name}' holds 1 non-finite"):
        load_model(nan_model)
    ds = save_dataset(data[1], tmp_path / "v.npz")
    for argv in (["export", str(nan_model), "--ts", "0.05", "--out", str(tmp_path / "e")],
                 ["certify", str(nan_model)],
                 ["evaluate", str(nan_model), str(ds), "--horizon", "5"],
                 ["codegen", str(nan_model), "--out", str(tmp_path / "c")]):
        assert cli.main(argv) == 2, argv
        err = capsys.readouterr().err
        assert f"tensor '{name}'" in err and err.count("\n") == 1, argv
    assert not (tmp_path / "e.casadi").exists() and not (tmp_path / "e.json").exists()
    assert not (tmp_path / "c").exists()


def test_edited_dataset_metadata_fails_the_checksum(data, tmp_path):
    from icndm_mpc.data import load_dataset

    path = save_dataset(data[0], tmp_path / "d.npz")
    js = path.with_suffix(".json")
    header = json.loads(js.read_text())
    for key, value in (("ts", 0.1), ("state_names", ["v", "x"]),
                       ("motor", {"name": "other"})):
        js.write_text(json.dumps({**header, key: value}))
        with pytest.raises(DataFileError, match="edited after the file was written"):
            load_dataset(path)
    js.write_text(json.dumps({**header, "note": "free text is not checked"}))
    assert load_dataset(path).ts == data[0].ts


def test_evaluate_refuses_data_of_another_sample_time_or_motor(data, tmp_path, capsys):
    train, val = data
    out = tmp_path / "m"
    fit(build_model("icndm", train, seed=1, **HP), train, val, TrainConfig(**SMALL), out,
        progress=False)
    same = save_dataset(val, tmp_path / "same.npz")
    slow = save_dataset(Dataset(val.x, val.u, 0.1, val.meta), tmp_path / "ts.npz")
    motor = save_dataset(Dataset(val.x, val.u, val.ts, {**val.meta, "params": {"u_dc": 48.0}}),
                         tmp_path / "motor.npz")
    train_m = Dataset(train.x, train.u, train.ts, {**train.meta, "params": {"u_dc": 300.0}})
    out_m = tmp_path / "mm"
    fit(build_model("icndm", train_m, seed=1, **HP), train_m, val, TrainConfig(**SMALL), out_m,
        progress=False)
    assert cli.main(["evaluate", str(out), str(same), "--horizon", "5"]) == 0
    capsys.readouterr()
    for model, ds, what in ((out, slow, "ts = 0.05 s .* got ts = 0.1 s"),
                            (out_m, motor, "u_dc = 48.0 \\(model: 300.0\\)")):
        assert cli.main(["evaluate", str(model), str(ds), "--horizon", "5"]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "--allow-other-data" in err
        import re
        assert re.search(what, err), err
        assert cli.main(["evaluate", str(model), str(ds), "--horizon", "5",
                         "--allow-other-data"]) == 0


# --- 3. the private compiled-code cache, checkpoints without pickle ----------------------------


def _tiny_function():
    import casadi as ca

    x = ca.SX.sym("x", 2)
    return ca.Function("tiny", [x], [2 * x + 1])


def test_codegen_folders_of_others_or_writable_by_others_are_refused(tmp_path):
    from icndm_mpc._core.errors import ConfigError
    from icndm_mpc.export.codegen import compile_library, private_dir

    fresh = private_dir(tmp_path / "a" / "cache")
    assert (fresh.stat().st_mode & 0o777) == 0o700
    open_dir = tmp_path / "open"
    open_dir.mkdir()
    open_dir.chmod(0o777)
    with pytest.raises(ConfigError, match=r"writable by group or others \(mode 0777\)"):
        compile_library([_tiny_function()], open_dir)
    assert list(open_dir.iterdir()) == []  # nothing written
    if os.getuid() == 0:  # only root can give a folder to another user
        theirs = tmp_path / "theirs"
        theirs.mkdir(mode=0o755)
        os.chown(theirs, 12345, 12345)
        with pytest.raises(ConfigError, match="owned by uid 12345, not by you"):
            compile_library([_tiny_function()], theirs)


@pytest.mark.parametrize("umask", [0o002, 0o022, 0o277])
def test_a_codegen_folder_we_create_is_0700_whatever_the_umask(tmp_path, umask, monkeypatch):
    # umask 002 (a shared group's default) must not give a folder that we then refuse, and
    # 0277 must not give one we cannot write; a group-writable folder that already exists
    # is still refused
    from icndm_mpc._core.errors import ConfigError
    from icndm_mpc.export.codegen import compile_library, private_dir

    old = os.umask(umask)
    try:
        made = private_dir(tmp_path / "p" / "cache")
        assert (made.stat().st_mode & 0o777) == 0o700
        assert compile_library([_tiny_function()], tmp_path / "q" / "cache").compiled
        # a file system that ignores the mode asked for (default ACLs, some mounts)
        mkdir = os.mkdir
        monkeypatch.setattr(os, "mkdir", lambda p, mode=0o777, **kw: mkdir(p, 0o777, **kw))
        assert (private_dir(tmp_path / "r").stat().st_mode & 0o777) == 0o700
        monkeypatch.undo()
        existing = tmp_path / "group"
        existing.mkdir()
        existing.chmod(0o770)
        with pytest.raises(ConfigError, match=r"writable by group or others \(mode 0770\)"):
            private_dir(existing)
    finally:
        os.umask(old)


def test_a_tampered_or_unhashed_cached_library_is_rebuilt_not_loaded(tmp_path):
    from icndm_mpc.control.compiled.abi import load_private
    from icndm_mpc.export.codegen import CompiledFunction, check_library, compile_library

    first = compile_library([_tiny_function()], tmp_path)
    assert first.compiled and check_library(first.library)
    assert not compile_library([_tiny_function()], tmp_path).compiled  # a verified hit
    good = first.library.read_bytes()
    first.library.write_bytes(good + b"planted")
    assert not check_library(first.library)
    with pytest.raises(Exception, match="does not match the SHA-256"):
        load_private(first.library)  # the compiled controller's loader checks the copy too
    again = compile_library([_tiny_function()], tmp_path)
    assert again.compiled and again.library.read_bytes() == good
    Path(str(again.library) + ".sha256").unlink()
    assert compile_library([_tiny_function()], tmp_path).compiled
    f = CompiledFunction(_tiny_function(), tmp_path)
    f.inputs[0][:, 0] = [1.0, 2.0]
    f()
    assert f.outputs[0][:, 0].tolist() == [3.0, 5.0]


def test_the_default_cache_is_per_user_and_ignores_a_planted_temp_folder(tmp_path, monkeypatch):
    import tempfile

    from icndm_mpc.control.compiled.controller import _default_cache
    from icndm_mpc.control.linearization import default_codegen_dir, make_linearization

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    planted = tmp_path / "tmp" / "icndm_mpc_codegen"
    planted.mkdir(parents=True)
    planted.chmod(0o777)
    assert _default_cache() == default_codegen_dir() == tmp_path / "xdg" / "icndm_mpc" / "codegen"
    lin = make_linearization("c", "")
    lin.setup(_tiny_function(), _tiny_function())
    assert list(planted.iterdir()) == []
    assert (tmp_path / "xdg" / "icndm_mpc" / "codegen").stat().st_mode & 0o777 == 0o700
    assert any(p.suffix == ".so" for p in (tmp_path / "xdg" / "icndm_mpc" / "codegen").iterdir())


@pytest.mark.slow
def test_icndm_rti_builds_in_the_user_cache_not_a_world_writable_temp_folder(
        tmp_path, monkeypatch, nominal_model):
    import tempfile

    from icndm_mpc._core.resources import RESOURCES
    from icndm_mpc.control.base import load_settings
    from icndm_mpc.control.compiled import CompiledRTIController
    from icndm_mpc.control.settings import RTISettings

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))
    planted = tmp_path / "tmp" / "icndm_mpc_codegen"
    planted.mkdir(parents=True)
    planted.chmod(0o777)
    s = load_settings(RTISettings, RESOURCES / "controllers" / "rti.toml")
    import dataclasses
    s = dataclasses.replace(s, codegen_dir="", current_tightening=False)
    c = CompiledRTIController(nominal_model, s, 300.0 / 3**0.5, 400.0)
    assert c.library.parent == tmp_path / "xdg" / "icndm_mpc" / "codegen"
    assert list(planted.iterdir()) == []


def test_checkpoints_and_resume_state_load_without_pickle(data, tmp_path):
    train, val = data
    out = tmp_path / "m"
    fit(build_model("icndm", train, seed=1, **HP), train, val, TrainConfig(**SMALL), out,
        progress=False)
    for name in ("weights.pt", "last.pt"):
        torch.load(out / name, weights_only=True)  # no pickle of the folder is executed
    meta = json.loads((out / "last.json").read_text())
    assert {"epoch", "history", "config", "rng", "data_hash", "last_pt_sha256"} <= set(meta)


# --- 4. one clear line for each bad input ------------------------------------------------------

_HEADER = "traj,t,i_d,i_q,v_d,v_q,omega_e\n"


def _rows(n: int = 12, traj: str = "0", t0: float = 0.0) -> str:
    rng = np.random.default_rng(0)
    return "".join(f"{traj},{t0 + k * 1e-4!r},{rng.normal():.6g},{rng.normal():.6g},"
                   f"{rng.normal():.6g},{rng.normal():.6g},300\n" for k in range(n))


def _import(capsys, path: Path, *extra: str) -> tuple[int, str]:
    rc = cli.main(["import", str(path), "--ts", "1e-4", "--states", "i_d,i_q", "--inputs",
                   "v_d,v_q,omega_e", "--exogenous", "omega_e", "--trajectory-column", "traj",
                   "--min-steps", "5", "--out", str(path.with_suffix(".npz")), *extra])
    err = capsys.readouterr().err
    assert rc == 0 or err.count("\n") == 1, err  # one line, no traceback
    return rc, err


def _csv(tmp_path: Path, name: str, content: str | bytes) -> Path:
    path = tmp_path / name
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    return path


@pytest.mark.parametrize(("content", "expected"), [
    (_HEADER, r"expected data rows below the header"),
    (_HEADER.encode() + b"0,0,\xff\xfe,1,1,1,300\n", r"expected UTF-8 text, got the byte 0xff"),
    (_HEADER.replace(",", ";") + _rows().replace(",", ";"),
     r"the file looks semicolon-separated: header 'traj;t;"),
    (_HEADER + _rows().replace("0,", "0.5,", 1), r"trajectory ids must be integers, got 0\.5 "
     r"\(1 rows, first at row 2\)"),
    (_HEADER + _rows(6) + _rows(6, t0=5e-4), r"duplicated time at t = 0\.0005 s \(row 8;"),
    (_HEADER + _rows(6) + _rows(6, t0=1e-4), r"time decreases at row 8 \(t = 0\.0005 s, then "
     r"0\.0001 s;"),
])
def test_import_names_the_actual_problem(tmp_path, capsys, content, expected):
    import re

    rc, err = _import(capsys, _csv(tmp_path, "m.csv", content))
    assert rc == 2 and re.search(expected, err), err


def test_import_accepts_a_byte_order_mark(tmp_path, capsys):
    from icndm_mpc.data import load_dataset

    plain = _csv(tmp_path, "plain.csv", _HEADER + _rows())
    bom = _csv(tmp_path, "bom.csv", b"\xef\xbb\xbf" + (_HEADER + _rows()).encode())
    assert _import(capsys, plain)[0] == 0 and _import(capsys, bom)[0] == 0
    a, b = load_dataset(tmp_path / "plain.npz"), load_dataset(tmp_path / "bom.npz")
    assert np.array_equal(a.x, b.x) and np.array_equal(a.u, b.u)


def test_streamed_csv_blocks_equal_a_plain_parse(tmp_path, monkeypatch):
    import csv as csv_module

    from icndm_mpc.data import columns as measurements  # the CSV reader of the import

    text = _HEADER + _rows(50) + "1,0,1,2,3,4,300\n" + _rows(7, traj="2") + "\n"
    text = text.replace("0,0.0004,", "0,0.0004,,", 1).replace(",300\n", ",300\n", 1)
    path = _csv(tmp_path, "m.csv", text.replace("0,0.0004,,", "0,0.0004,", 1)
                .replace("\n0,0.0005,", "\n0,0.0005, ", 1))
    rows = list(csv_module.reader(path.read_text().splitlines()))
    want = np.array([[float(c) for c in r] for r in rows[1:] if r])
    for block in (1, 7, 8192):
        monkeypatch.setattr(measurements, "_BLOCK", block)
        cols = measurements.read_columns(path)
        got = np.column_stack([cols[h] for h in rows[0]])
        assert np.array_equal(got, want), block
    empty = _csv(tmp_path, "e.csv", _HEADER + "0,0,,1,1,1,300\n0,1e-4,1,1,1,1,300\n")
    monkeypatch.setattr(measurements, "_BLOCK", 1)
    assert np.isnan(measurements.read_columns(empty)["i_d"][0])
    bad = _csv(tmp_path, "b.csv", _HEADER + "0,0,1,1,1,1,300\n0,1e-4,1,x,1,1,300\n")
    with pytest.raises(DataFileError, match=r"row 3, column 'i_q': expected a number, got 'x'"):
        measurements.read_columns(bad)


def test_settings_lines_name_the_actual_problem(tmp_path):
    from icndm_mpc._core.errors import ConfigError
    from icndm_mpc.control.base import load_settings
    from icndm_mpc.control.settings import MAX_HORIZON, RTISettings

    with pytest.raises(ConfigError, match=r"current_weights and terminal_weights: expected one "
                       r"weight per current in each .* got 1 \(\[1\.0\]\) and 2"):
        RTISettings(current_weights=(1.0,))
    with pytest.raises(ConfigError, match=rf"horizon: expected at most {MAX_HORIZON} steps, got "
                       r"1000000 \(.* would alone need 29.1 TiB of memory\)"):
        RTISettings(horizon=1000000)
    empty = tmp_path / "rti.toml"
    empty.write_text("# nothing\n")
    with pytest.raises(ConfigError, match="expected settings, got an empty file"):
        load_settings(RTISettings, empty)


def test_motor_sample_time_beyond_the_electrical_time_constant(tmp_path, capsys):
    from icndm_mpc._core.resources import RESOURCES

    text = (RESOURCES / "motors" / "default.toml").read_text()
    slow = tmp_path / "slow.toml"
    slow.write_text(text.replace("ts = 1e-4", "ts = 1", 1))
    assert cli.main(["simulate", "pmsm", "--motor", str(slow), "--out",
                     str(tmp_path / "d.npz")]) == 2
    err = capsys.readouterr().err
    assert "below the motor's electrical time constant min(L) / r_s = 16.7 ms" in err
    assert "got 1 s" in err and err.count("\n") == 1


def test_codegen_bad_settings_or_a_failure_midway_leave_no_folder(tmp_path, capsys, monkeypatch):
    from icndm_mpc._core.errors import SolverError
    from icndm_mpc._core.resources import RESOURCES
    from icndm_mpc.control.compiled import standalone

    model = str(RESOURCES / "models" / "pmsm_icndm_small")
    huge = tmp_path / "huge.toml"
    huge.write_text((RESOURCES / "controllers" / "rti.toml").read_text().replace(
        "horizon = 10 ", "horizon = 1000000 ", 1))
    empty = tmp_path / "empty.toml"
    empty.write_text("")
    for toml, what in ((huge, "would alone need"), (empty, "empty file")):
        assert cli.main(["codegen", model, "--controller", str(toml), "--out",
                         str(tmp_path / "c")]) == 2
        err = capsys.readouterr().err
        assert what in err and err.count("\n") == 1
        assert not (tmp_path / "c").exists()

    def fail(*args, **kwargs):
        raise SolverError("injected: the generator failed")

    monkeypatch.setattr(standalone, "_generate", fail)
    assert cli.main(["codegen", model, "--out", str(tmp_path / "c")]) == 2
    assert "injected" in capsys.readouterr().err and not (tmp_path / "c").exists()
    (tmp_path / "keep").mkdir()
    (tmp_path / "keep" / "mine.txt").write_text("x")
    assert cli.main(["codegen", model, "--out", str(tmp_path / "keep")]) == 2
    assert (tmp_path / "keep" / "mine.txt").read_text() == "x"  # a folder it did not create


# --- 5. the streaming import, 6. the umask -----------------------------------------------------


@pytest.mark.slow
def test_a_million_row_import_peaks_below_3x_the_file_size(tmp_path):
    """Peak resident memory of a fresh process, interpreter included: ``VmHWM`` of
    ``/proc/self/status`` (``ru_maxrss`` would also count the pytest process it was forked
    from: Linux carries the high-water mark over ``exec``)."""
    if not Path("/proc/self/status").is_file():
        pytest.skip("needs Linux's /proc/self/status")
    path = tmp_path / "big.csv"
    rng = np.random.default_rng(0)
    with open(path, "w") as fh:
        fh.write(_HEADER)
        for j in range(10):
            k = np.arange(100_000)
            a = np.column_stack([np.full(k.size, j), k * 1e-4, rng.normal(0, 50, (k.size, 4)),
                                 np.full(k.size, 300.0)])
            np.savetxt(fh, a, fmt=["%d", "%.6g"] + ["%.7g"] * 4 + ["%.6g"], delimiter=",")
    size = path.stat().st_size
    code = ("import sys\nfrom icndm_mpc import cli\nrc = cli.main(sys.argv[1:])\n"
            "hwm = [ln for ln in open('/proc/self/status') if ln.startswith('VmHWM')]\n"
            "print(rc, hwm[0].split()[1])\n")
    proc = subprocess.run(
        [sys.executable, "-c", code, "import", str(path), "--ts", "1e-4", "--states", "i_d,i_q",
         "--inputs", "v_d,v_q,omega_e", "--exogenous", "omega_e", "--trajectory-column", "traj",
         "--out", str(tmp_path / "big.npz")],
        capture_output=True, text=True, timeout=300, check=True,
        env={**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"})
    rc, peak_kib = map(int, proc.stdout.split()[-2:])
    assert rc == 0
    assert peak_kib * 1024 < 3 * size, (peak_kib * 1024 / size, size)


def test_written_files_follow_the_umask(tmp_path, data):
    from icndm_mpc._core.io import write_json

    old = os.umask(0o027)
    try:
        write_json(tmp_path / "a.json", {"a": 1})
        save_dataset(data[0], tmp_path / "d.npz")
        os.umask(0o002)
        write_json(tmp_path / "b.json", {"b": 1})
    finally:
        os.umask(old)
    assert (tmp_path / "a.json").stat().st_mode & 0o777 == 0o640
    assert (tmp_path / "d.npz").stat().st_mode & 0o777 == 0o640
    assert (tmp_path / "d.json").stat().st_mode & 0o777 == 0o640
    assert (tmp_path / "b.json").stat().st_mode & 0o777 == 0o664


@pytest.mark.parametrize("argv", [
    ["simulate", "pmsm", "--motor", "{bad}.toml", "--out", "{tmp}/x.npz"],
    ["train", "{data}", "--out", "{tmp}/m", "--config", "{bad}.toml"],
    ["train", "{data}", "--out", "{tmp}/m", "--config", "{bad}.json"],
    ["codegen", "models/pmsm_icndm_small", "--controller", "{bad}.toml", "--out", "{tmp}/c"],
])
def test_non_utf8_settings_files_give_one_line(tmp_path, capsys, data, argv):
    for suffix in (".toml", ".json"):
        (tmp_path / f"bad{suffix}").write_bytes(b'{"ts": 1}\xff\n')
    ds = save_dataset(data[0], tmp_path / "d.npz")
    argv = [a.format(bad=tmp_path / "bad", tmp=tmp_path, data=ds) for a in argv]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert "0xff" in err and "UTF-8" in err and err.count("\n") == 1, err
    assert not (tmp_path / "m").exists() and not (tmp_path / "c").exists()
