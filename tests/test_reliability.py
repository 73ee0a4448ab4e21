"""Reliability: every bad input and OS error in one line (exit 2), outputs written all or
nothing, nothing of the user's deleted, bounded work, calibration that checks its data.

The table :data:`CASES` is the fault campaign's list: each case runs ``icndm-mpc`` in-process
(``cli.main``) and must end with exit code 2 and exactly one line on stderr, naming what was
refused. The full-disk cases run a command in a subprocess under ``RLIMIT_FSIZE`` (a file-size
limit: writes beyond it fail with ``EFBIG`` as on a full disk) over a previous output and check
that it is left byte for byte as it was.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT

from icndm_mpc import cli
from icndm_mpc._core.errors import ConfigError, OutputError, one_line, run_reporting
from icndm_mpc._core.io import atomic_write_text, finish_interrupted, staged_outputs

SMALL = ROOT / "models" / "pmsm_icndm_small"
DEFAULT_MOTOR = (ROOT / "motors" / "default.toml").read_text()


def _motor(tmp: Path, name: str, old: str, new: str) -> str:
    text = DEFAULT_MOTOR.replace(old, new, 1)
    assert text != DEFAULT_MOTOR, old
    path = tmp / f"{name}.toml"
    path.write_text(text)
    return str(path)


def _make_read_only(folder: Path) -> Callable[[], None]:
    """Make ``folder`` refuse new files (mode 0555; for root, who ignores modes, the immutable
    attribute); returns the undo. Skips where neither refuses a file."""
    folder.chmod(0o555)
    undo = [lambda: folder.chmod(0o755)]
    if _writable(folder) and shutil.which("chattr"):
        if subprocess.run(["chattr", "+i", str(folder)], capture_output=True).returncode == 0:
            undo.insert(0, lambda: subprocess.run(["chattr", "-i", str(folder)], check=True))
    if _writable(folder):
        for step in undo:
            step()
        pytest.skip("no way to make a folder read-only here")
    return lambda: [step() for step in undo]


def _writable(folder: Path) -> bool:
    try:
        (folder / ".probe").touch()
    except OSError:
        return False
    (folder / ".probe").unlink()
    return True


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> Iterator[dict[str, str]]:
    """The campaign's bad inputs, written once; ``ro`` (an empty folder) and ``ro_model`` (a
    model folder) refuse new files."""
    import torch

    tmp = tmp_path_factory.mktemp("campaign")
    f = {"tmp": str(tmp)}
    f["ts_str"] = _motor(tmp, "ts_str", "ts = 1e-4", 'ts = "abc"')
    f["ts_bool"] = _motor(tmp, "ts_bool", "ts = 1e-4", "ts = true")
    f["ts_5e5"] = _motor(tmp, "ts_5e5", "ts = 1e-4", "ts = 5e-5")
    f["ts_tiny"] = _motor(tmp, "ts_tiny", "ts = 1e-4", "ts = 1e-12")
    f["delay2"] = _motor(tmp, "delay2", "delay_steps = 1", "delay_steps = 2")
    f["delay_huge"] = _motor(tmp, "delay_huge", "delay_steps = 1", "delay_steps = 1000000")
    f["t_peak"] = _motor(tmp, "t_peak", "t_peak = 283.0", "t_peak = 1e308")
    f["j_tiny"] = _motor(tmp, "j_tiny", "j = 0.03883", "j = 5e-324")
    f["u_dc"] = _motor(tmp, "u_dc", "u_dc = 300.0", "u_dc = 1e300")
    f["mech"] = _motor(tmp, "mech", "j = 0.03883", "j = 0.5")
    (tmp / "afile").write_text("a user's file\n")
    f["afile"] = str(tmp / "afile")
    user = tmp / "user"
    (user / "daqp").mkdir(parents=True)
    (user / "main.c").write_text("int main(void) { return 0; }\n")
    (user / "daqp" / "mine.c").write_text("/* the user's */\n")
    f["user"] = str(user)
    # a model whose weights.pt holds a pickled object (refused by weights_only loading)
    pickled = tmp / "pickled"
    shutil.copytree(SMALL, pickled)
    torch.save({"payload": argparse_namespace()}, pickled / "weights.pt")
    f["pickled"] = str(pickled)
    zero = tmp / "zero_std"
    shutil.copytree(SMALL, zero)
    state = torch.load(zero / "weights.pt", weights_only=True)
    state["x_std"][0] = 0.0  # the buffers travel in the weights
    torch.save(state, zero / "weights.pt")
    f["zero_std"] = str(zero)
    rti = (ROOT / "controllers" / "rti.toml").read_text()
    for name, old, new in (("h1000", "horizon = 10 ", "horizon = 1000 "),
                           ("osqp", 'qp_solver = "daqp"', 'qp_solver = "osqp"')):
        assert old in rti, old
        (tmp / f"{name}.toml").write_text(rti.replace(old, new, 1))
        f[name] = str(tmp / f"{name}.toml")
    (tmp / "dir.fmu").mkdir()
    f["dir_fmu"] = str(tmp / "dir.fmu")
    (tmp / "ro").mkdir()
    shutil.copytree(SMALL, tmp / "ro_model")
    f["ro"], f["ro_model"] = str(tmp / "ro"), str(tmp / "ro_model")
    undo = [_make_read_only(tmp / "ro"), _make_read_only(tmp / "ro_model")]
    yield f
    for step in undo:
        step()


def argparse_namespace():
    import argparse

    return argparse.Namespace(code="not a tensor")


@pytest.fixture(scope="module")
def cal(files) -> dict[str, str]:
    """Calibration sets of the small model's kind: all zero, currents x 1e6, too short."""
    from icndm_mpc.data import Dataset, save_dataset, simulate_dataset

    tmp = Path(files["tmp"])
    ds = simulate_dataset("pmsm", 1, 30, seed=7, ts=1e-4)
    sets = {"zeros": (np.zeros_like(ds.x), np.zeros_like(ds.u)), "mega": (ds.x * 1e6, ds.u),
            "short": (ds.x, ds.u)}
    return {k: str(save_dataset(Dataset(x, u, ds.ts, ds.meta), tmp / f"{k}.npz"))
            for k, (x, u) in sets.items()}


def _one_line(rc: int, err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2, (rc, err)
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def _cli(argv: list[str], capsys) -> tuple[int, str]:
    try:
        rc = cli.main(argv)
    except SystemExit as exc:  # argparse's own refusals
        rc = exc.code
    return rc, capsys.readouterr().err


# (case, argv with {placeholders} of `files`/`cal`, what the one line must say)
CASES = [
    ("drive ts a string (references)", "references nominal --motor {ts_str} --out {tmp}/r.npz",
     "[drive] ts: expected a number"),
    ("drive ts a string (codegen)", "codegen models/pmsm_icndm_small --motor {ts_str} "
     "--out {tmp}/cg", "[drive] ts: expected a number"),
    ("drive ts true", "references nominal --motor {ts_bool} --out {tmp}/r.npz",
     "[drive] ts: expected a number"),
    ("drive ts 1e-12", "simulate pmsm --motor {ts_tiny} --out {tmp}/s.npz",
     "[drive] ts: expected a finite value in [1e-07, 1]"),
    ("delay 1e6", "simulate pmsm --motor {delay_huge} --out {tmp}/s.npz",
     "[drive] delay_steps"),
    ("t_peak 1e308", "simulate pmsm --motor {t_peak} --out {tmp}/s.npz", "[mechanics] t_peak"),
    ("j 5e-324", "simulate pmsm --motor {j_tiny} --out {tmp}/s.npz", "[mechanics] j"),
    ("u_dc 1e300", "references nominal --motor {u_dc} --out {tmp}/r.npz", "[motor] u_dc"),
    ("codegen motor ts", "codegen models/pmsm_icndm_small --motor {ts_5e5} --out {tmp}/cg",
     "expected ts = 0.0001 s (the model's sample time"),
    ("codegen motor delay", "codegen models/pmsm_icndm_small --motor {delay2} --out {tmp}/cg",
     "expected delay_steps = 1"),
    ("codegen --out a file", "codegen models/pmsm_icndm_small --out {afile}",
     "expected a folder"),
    ("codegen --out a user's folder", "codegen models/pmsm_icndm_small --out {user}",
     "codegen never deletes what it did not write"),
    ("codegen --prefix yard", "codegen models/pmsm_icndm_small --out {tmp}/cg --prefix yard",
     "prefix: expected a lower-case C identifier not starting with"),
    ("codegen single with OSQP", "codegen models/pmsm_icndm_small --controller {osqp} "
     "--out {tmp}/cg --precision single", "precision: 'single' expects qp_solver = 'daqp'"),
    ("codegen horizon 1000", "codegen models/pmsm_icndm_small --controller {h1000} "
     "--out {tmp}/cg", "horizon: expected at most 200 steps"),
    ("references --grid 100000", "references nominal --out {tmp}/r.npz --grid 100000",
     "--grid: expected an int in [5, 401]"),
    ("references --torques 100000", "references nominal --out {tmp}/r.npz --torques 100000",
     "--torques: expected an int in [2, 201]"),
    ("simulate too large", "simulate pmsm --trajectories 10000 --steps 1000000 --out "
     "{tmp}/s.npz", "expected at most 50,000,000 samples"),
    ("pickle in weights.pt", "export {pickled} --ts 1e-4 --out {tmp}/p.casadi",
     "holds a pickled object other than tensors"),
    ("x_std = 0", "export {zero_std} --ts 1e-4 --out {tmp}/z.casadi",
     "normalisation x_std: expected finite and > 0"),
    ("export under a file", "export models/pmsm_icndm_small --ts 1e-4 --out {afile}/F.casadi",
     "File exists"),
    ("simulate under a file", "simulate pmsm --trajectories 1 --steps 5 --out {afile}/s.npz",
     "File exists"),
    ("import a missing file", "import {tmp}/missing.csv --states i_d,i_q --inputs v_d,v_q,"
     "omega_e --exogenous omega_e --ts 1e-4 --out {tmp}/i.npz", "missing.csv"),
    ("train a missing dataset", "train {tmp}/missing.npz --out {tmp}/m", "missing"),
    ("evaluate a missing model", "evaluate {tmp}/nomodel {tmp}/x.npz --horizon 5", "nomodel"),
    ("calibrate all-zero data", "calibrate models/pmsm_icndm_small {zeros}",
     "expected i_d excited (varying), got the constant 0"),
    ("calibrate currents x 1e6", "calibrate models/pmsm_icndm_small {mega}", "another unit?"),
    ("calibrate too little data", "calibrate models/pmsm_icndm_small {short}",
     "calibration data"),
    ("calibrate --eps 0", "calibrate models/pmsm_icndm_small {mega} --eps 0", "eps"),
    ("calibrate --stride 0", "calibrate models/pmsm_icndm_small {zeros} --stride 0",
     "stride: expected an int >= 1"),
    ("calibrate --steps 0", "calibrate models/pmsm_icndm_small {zeros} --steps 0",
     "--steps: expected an int in [1, 200]"),
    ("calibrate a missing dataset", "calibrate models/pmsm_icndm_small {tmp}/none.npz", "none"),
    ("calibrate a missing model", "calibrate {tmp}/nomodel {zeros}", "nomodel"),
    ("calibrate a bad option", "calibrate models/pmsm_icndm_small {zeros} --eps abc",
     "invalid float value"),
    ("calibrate --write into a read-only model", "calibrate {ro_model} {zeros} --write",
     "could not write it ("),
    # the commands of the toolkit's campaigns and the FMU: their outputs checked before work
    ("track --out a file", "track --controllers pi --out {afile}", "expected a folder"),
    ("track --out under a file", "track --controllers pi --out {afile}/r", "is a file"),
    ("track --out read-only", "track --controllers pi --out {ro}/r",
     "could not write it ("),
    ("track --out a user's folder", "track --controllers pi --out {user}",
     "track never deletes what it did not write"),
    ("track --duration 1e9", "track --controllers pi --duration 1e9 --out {tmp}/tr",
     "duration: expected at most"),
    ("track --duration nan", "track --controllers pi --duration nan --out {tmp}/tr",
     "duration: expected a finite number"),
    ("track drive ts a string", "track --controllers pi --motor {ts_str} --out {tmp}/tr",
     "[drive] ts: expected a number"),
    ("track unknown controller", "track --controllers pi,nope --out {tmp}/tr",
     "--controllers: expected a non-empty subset"),
    ("track a missing profile", "track --controllers pi --profile {tmp}/none.toml --out "
     "{tmp}/tr", "none.toml"),
    ("track a plant not importable", "track --controllers pi --plant nomodule:X --out "
     "{tmp}/tr", "--plant nomodule:X: expected an importable module:NAME"),
    ("torque --out a file", "torque --quick --out {afile}", "expected a folder"),
    ("torque --out read-only", "torque --quick --out {ro}/t",
     "could not write it ("),
    ("torque --out a user's folder", "torque --quick --out {user}",
     "torque never deletes what it did not write"),
    ("torque --hold 1e9", "torque --hold 1e9 --out {tmp}/tq", "--hold: expected a finite value"),
    ("torque --hold nan", "torque --hold nan --out {tmp}/tq", "--hold: expected a finite value"),
    ("torque motor u_dc 1e300", "torque --quick --motor {u_dc} --out {tmp}/tq", "[motor] u_dc"),
    ("fmu --out not .fmu", "fmu nominal --out {tmp}/x.zip", "expected a file NAME.fmu"),
    ("fmu --out a folder", "fmu nominal --out {dir_fmu}", "got a folder"),
    ("fmu --out under a file", "fmu nominal --out {afile}/x.fmu", "is a file"),
    ("fmu --out read-only", "fmu nominal --out {ro}/x.fmu",
     "could not write it ("),
    ("fmu --substeps 100000", "fmu nominal --plant --substeps 100000 --out {tmp}/p.fmu",
     "--substeps: expected an int in [1, "),
    ("fmu horizon 1000", "fmu nominal --controller {h1000} --out {tmp}/c.fmu",
     "horizon: expected at most 200 steps"),
    ("fmu OSQP", "fmu nominal --controller {osqp} --out {tmp}/c.fmu",
     "expected qp_solver = 'daqp'"),
    ("fmu motor ts", "fmu models/pmsm_icndm_small --motor {ts_5e5} --out {tmp}/c.fmu",
     "expected ts = 0.0001 s"),
    ("fmu drive ts a string", "fmu nominal --motor {ts_str} --out {tmp}/c.fmu",
     "[drive] ts: expected a number"),
]


@pytest.mark.slow
@pytest.mark.parametrize("case,argv,says", CASES, ids=[c[0] for c in CASES])
def test_campaign_case_is_one_line_exit_2(case, argv, says, files, cal, capsys):
    line = _one_line(*_cli(argv.format(**files, **cal).split(), capsys))
    assert says in line, line


def test_codegen_refusal_keeps_the_users_folder(files, capsys):
    user = Path(files["user"])
    before = sorted(p.relative_to(user) for p in user.rglob("*"))
    _one_line(*_cli(["codegen", "models/pmsm_icndm_small", "--out", str(user)], capsys))
    assert sorted(p.relative_to(user) for p in user.rglob("*")) == before
    assert (user / "daqp" / "mine.c").read_text() == "/* the user's */\n"


def test_write_sources_never_clears_a_folder(tmp_path, nominal_model):
    from icndm_mpc.control.compiled.build import ControllerSpec, write_sources
    from icndm_mpc.control.settings import RTISettings

    (tmp_path / "osqp").mkdir()
    (tmp_path / "osqp" / "mine.c").write_text("x")
    spec = ControllerSpec(nominal_model, RTISettings(qp_solver="osqp", horizon=3), 170.0,
                          400.0, "sparse")
    with pytest.raises(ConfigError, match="expected a new or empty folder"):
        write_sources(spec, tmp_path)
    assert (tmp_path / "osqp" / "mine.c").read_text() == "x"


def test_c_numbers_refuses_nan_inf_and_overflow():
    from icndm_mpc.control.compiled.build import c_numbers

    c_numbers("ok", (1.0, (2.0, 3.0), np.ones(3)))
    for bad in (float("nan"), float("inf"), 1e300):
        with pytest.raises(ConfigError, match="expected finite numbers of magnitude"):
            c_numbers("limits", (1.0, bad))


def test_torque_scenario_takes_a_motor_whose_mechanics_differ(files, monkeypatch, capsys):
    sys.path.insert(0, str(ROOT / "scenarios"))
    try:
        import pmsm_torque
    finally:
        sys.path.remove(str(ROOT / "scenarios"))

    def reached(*_a, **_k):  # the first thing after the motor's checks
        raise ConfigError("reached the models")

    from icndm_mpc.campaigns import torque_scenario

    monkeypatch.setattr(torque_scenario, "load_named_model", reached)
    rc = pmsm_torque.main(["--motor", files["mech"], "--out", f"{files['tmp']}/tq", "--quiet"])
    assert "reached the models" in _one_line(rc, capsys.readouterr().err)
    rc = pmsm_torque.main(["--motor", files["u_dc"], "--out", f"{files['tmp']}/tq"])
    assert "[motor] u_dc" in _one_line(rc, capsys.readouterr().err)


def test_tracking_scenario_refuses_a_string_ts_in_one_line(files, capsys):
    sys.path.insert(0, str(ROOT / "scenarios"))
    try:
        import pmsm_tracking
    finally:
        sys.path.remove(str(ROOT / "scenarios"))
    rc = pmsm_tracking.main(["--motor", files["ts_str"], "--out", f"{files['tmp']}/tr"])
    assert "[drive] ts: expected a number" in _one_line(rc, capsys.readouterr().err)


# ----------------------------------------------------------------------------- the mechanism


def test_run_reporting_turns_errors_into_one_line(capsys):
    def fails(exc):
        raise exc

    assert run_reporting("prog", fails, ConfigError("a\nb  c")) == 2
    assert capsys.readouterr().err == "prog: error: a b c\n"
    assert run_reporting("prog", fails, PermissionError(13, "Permission denied", "/x")) == 2
    assert capsys.readouterr().err.count("\n") == 1
    with pytest.raises(ZeroDivisionError):  # a bug keeps its traceback
        run_reporting("prog", lambda: 1 / 0)
    assert len(one_line(ConfigError("x" * 5000))) <= 600


def test_staged_outputs_swap_a_pair_or_nothing(tmp_path):
    a, b = tmp_path / "F.casadi", tmp_path / "F.json"
    a.write_text("old a")
    b.write_text("old b")
    with pytest.raises(RuntimeError), staged_outputs(a, b) as (ta, tb):
        ta.write_text("new a")
        tb.write_text("new b")
        raise RuntimeError("the check failed")
    assert (a.read_text(), b.read_text()) == ("old a", "old b")
    with staged_outputs(a, b) as (ta, tb):
        ta.write_text("new a")
        tb.write_text("new b")
    assert (a.read_text(), b.read_text()) == ("new a", "new b")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["F.casadi", "F.json"]  # no .tmp


def test_staged_outputs_os_error_is_one_output_error(tmp_path):
    (tmp_path / "afile").write_text("x")
    with pytest.raises(OutputError, match="nothing written"):
        atomic_write_text(tmp_path / "afile" / "out.json", "{}")


def test_a_kill_between_the_renames_is_rolled_forward(tmp_path):
    """A writer killed after its first rename (os._exit: no clean-up runs) leaves a journal;
    the next reader completes the pair."""
    script = (
        "import os, sys\n"
        "from pathlib import Path\n"
        "import icndm_mpc._core.io as io\n"
        "real, n = os.replace, [0]\n"
        "def replace(a, b):\n"
        "    if str(b).endswith(('F.casadi', 'F.json')):\n"
        "        n[0] += 1\n"
        "        if n[0] == 2: os._exit(9)\n"
        "    real(a, b)\n"
        "io.os.replace = replace\n"
        "d = Path(sys.argv[1])\n"
        "with io.staged_outputs(d / 'F.casadi', d / 'F.json') as (a, b):\n"
        "    a.write_text('new model'); b.write_text('new card')\n")
    (tmp_path / "F.casadi").write_text("old model")
    (tmp_path / "F.json").write_text("old card")
    rc = subprocess.run([sys.executable, "-c", script, str(tmp_path)], timeout=60).returncode
    assert rc == 9
    assert (tmp_path / "F.casadi").read_text() == "new model"
    assert (tmp_path / "F.json").read_text() == "old card"  # the kill's moment
    finish_interrupted(tmp_path / "F.casadi")
    assert (tmp_path / "F.json").read_text() == "new card"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["F.casadi", "F.json"]


def test_temporaries_of_a_killed_writer_are_removed(tmp_path):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True).stdout.strip()
    left = tmp_path / f".F.json.{dead}.abcd.tmp"
    left.write_text("half")
    atomic_write_text(tmp_path / "F.json", "{}")
    assert not left.exists()


# ----------------------------------------------------------------------------- full disk


LIMITED = """
import json, resource, signal, sys
from icndm_mpc import cli

signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # the write call reports EFBIG instead
runs = json.loads(sys.argv[1])
out = []
for limit, argv in runs:
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, resource.RLIM_INFINITY))
    out.append(cli.main(argv))
    sys.stderr.write("@@\\n")
print(json.dumps(out))
"""


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file()}


@pytest.mark.slow
def test_full_disk_keeps_the_previous_outputs_of_export_train_and_codegen(tmp_path):
    """Export, train and codegen over previous outputs, every file limited to a few KiB
    (RLIMIT_FSIZE: writes beyond it fail with EFBIG, as on a full disk; one subprocess): each
    exits 2 with one line saying the previous outputs are left, and they are, byte for byte,
    with nothing of the attempt left beside them."""
    from icndm_mpc.control.compiled.daqp_source import sdist
    from icndm_mpc.control.compiled.standalone import MARKER
    from icndm_mpc.data import save_dataset, simulate_dataset

    sdist()  # DAQP's sources in the user's cache first: the writes of codegen are under test
    data = save_dataset(simulate_dataset("duffing", 4, 40, seed=0), tmp_path / "d.npz")
    cfg = tmp_path / "train.toml"
    cfg.write_text("epochs = 1\nsteps_per_epoch = 2\nbatch_size = 4\nwindow = 5\n"
                   "val_horizon = 10\nval_windows = 2\ncert_samples = 0\nthreads = 1\n")
    export, model, cg = tmp_path / "export", tmp_path / "model", tmp_path / "cg"
    export.mkdir()
    (export / "F.casadi").write_bytes(b"the previous model")
    (export / "F.json").write_text('{"previous": "card"}')
    shutil.copytree(SMALL, model)
    cg.mkdir()
    (cg / MARKER).write_text("a previous codegen output\n")
    (cg / "main.c").write_text("/* previous */\n")
    (cg / "closed_loop").write_bytes(b"built by build.sh")
    before = {d: _snapshot(d) for d in (export, model, cg)}
    runs = [(4096, ["export", str(SMALL), "--ts", "1e-4", "--out", str(export / "F.casadi")]),
            (2048, ["train", str(data), "--model", "node", "--config", str(cfg), "--out",
                    str(model), "--quiet"]),
            (8192, ["codegen", str(SMALL), "--out", str(cg)])]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONDONTWRITEBYTECODE": "1"}
    proc = subprocess.run([sys.executable, "-c", LIMITED, json.dumps(runs)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    codes, errs = json.loads(proc.stdout.splitlines()[-1]), proc.stderr.split("@@\n")[:3]
    # export: CasADi's serialiser reports no error, the file's load-back check finds it
    for (_, argv), code, err, says in zip(runs, codes, errs, (
            "did not load back", "(File too large", "(File too large"), strict=True):
        line = _one_line(code, err)
        assert says in line and ("left as they were" in line or "left as it was" in line), (
            argv[0], line)
    for d, snap in before.items():
        assert _snapshot(d) == snap, d
    # (train keeps its run in model.unfinished for --resume, as after a kill)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cg", "d.json", "d.npz", "export",
                                                          "model", "model.unfinished",
                                                          "train.toml"]


def test_codegen_replaces_its_own_previous_output_as_a_whole(tmp_path, monkeypatch, capsys):
    """A marked folder is codegen's: replaced as a whole (the swap, not a merge)."""
    from icndm_mpc.control.compiled import standalone

    out = tmp_path / "cg"
    out.mkdir()
    (out / standalone.MARKER).write_text("x")
    (out / "closed_loop").write_bytes(b"old")

    def fake(model, settings, stage, **kw):  # the library's content is not the point here
        (Path(stage) / "main.c").write_text("new")
        (Path(stage) / "build.sh").write_text("true")

    monkeypatch.setattr(standalone, "write_library", fake)
    assert cli.main(["codegen", "models/pmsm_icndm_small", "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == sorted([standalone.MARKER, "build.sh",
                                                            "main.c"])
    assert [p.name for p in tmp_path.iterdir()] == ["cg"]  # no staging folder left
    # a user's folder with --force: only codegen's entries are replaced, the rest kept
    user = tmp_path / "user"
    user.mkdir()
    (user / "notes.txt").write_text("mine")
    (user / "main.c").write_text("mine")
    assert cli.main(["codegen", "models/pmsm_icndm_small", "--out", str(user), "--force"]) == 0
    assert (user / "notes.txt").read_text() == "mine" and (user / "main.c").read_text() == "new"
    assert not (user / standalone.MARKER).exists()  # still the user's: refused without --force
    capsys.readouterr()


# ----------------------------------------------------------------------------- calibration


def test_calibration_bound_shrink_needs_force(tmp_path):
    from icndm_mpc.control.calibration import SHRINK_MAX, check_shrink

    model = tmp_path / "m"
    model.mkdir()
    (model / "card.json").write_text(json.dumps({"model_error_bound": {"value": 5.99}}))
    check_shrink(model, {"value": 5.99 / SHRINK_MAX})
    with pytest.raises(ConfigError, match="expected at most a 2x shrink"):
        check_shrink(model, {"value": 0.16})
    check_shrink(model, {"value": 0.16}, force=True)


def test_edited_error_bound_is_refused(tmp_path):
    from icndm_mpc.control.tube import CARD_KEY, check_card_binding, record_digest

    card = json.loads((SMALL / "card.json").read_text())
    bound = card[CARD_KEY]
    assert bound["record_sha256"] == record_digest(bound)  # the shipped card is sealed

    class Model:
        card = {"weights_sha256": bound["weights_sha256"]}

    check_card_binding(card, Model())
    edited = {**card, CARD_KEY: {**bound, "value": 0.0}}
    with pytest.raises(ConfigError, match="a record edited after it was written"):
        check_card_binding(edited, Model(), require=False)
    unsealed = {**card, CARD_KEY: {k: v for k, v in bound.items() if k != "record_sha256"}}
    with pytest.raises(ConfigError, match="none recorded"):
        check_card_binding(unsealed, Model(), require=True)


# ----------------------------------------------------------------------------- concurrency

BUILD = """
import sys
from icndm_mpc.control.compiled.controller import CompiledRTIController
from icndm_mpc.control.settings import RTISettings
from icndm_mpc.export import to_casadi
from icndm_mpc.plants.pmsm import PMSMNominal

plant = PMSMNominal()
s = RTISettings(codegen_dir=sys.argv[1], horizon=3, qp_solver="osqp", qp_form="sparse",
                current_tightening=False, model_monitor=False)
c = CompiledRTIController(to_casadi(plant), s, plant.u_max, plant.i_max)
print(c.library)
"""


@pytest.mark.slow
def test_eight_concurrent_builds_of_one_controller_all_succeed(tmp_path):
    """Eight processes build the same controller into one empty cache at once: each gets the
    library (one compiles under the cache's lock, the others load it), and the cache holds
    one library, its sources and no temporaries. Then a foreign library with a matching
    .sha256 under its name is refused naming it (no AttributeError)."""
    cache = tmp_path / "cache"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    procs = [subprocess.Popen([sys.executable, "-c", BUILD, str(cache)], cwd=ROOT, env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for _ in range(8)]
    outs = [p.communicate(timeout=900) for p in procs]
    assert [p.returncode for p in procs] == [0] * 8, [err[-2000:] for _, err in outs]
    libraries = {out.strip() for out, _ in outs}
    assert len(libraries) == 1
    names = sorted(p.name for p in cache.iterdir())
    assert [n for n in names if n.endswith(".so")] == [Path(libraries.pop()).name]
    assert not [n for n in names if n.startswith(".") or n.endswith(".tmp")], names
    assert len([n for n in names if n.startswith("ccontrol_src_")]) == 1
    # a library replaced in the cache together with its .sha256: refused in one message
    import hashlib

    from icndm_mpc._core.errors import ExportError

    lib = cache / [n for n in names if n.endswith(".so")][0]
    src = tmp_path / "foreign.c"
    src.write_text("int foreign(void) { return 1; }\n")
    subprocess.run(["gcc", "-shared", "-fPIC", str(src), "-o", str(lib)], check=True)
    lib.with_name(lib.name + ".sha256").write_text(hashlib.sha256(lib.read_bytes()).hexdigest())
    again = subprocess.run([sys.executable, "-c", BUILD, str(cache)], cwd=ROOT, env=env,
                           capture_output=True, text=True, timeout=900)
    assert again.returncode != 0 and "AttributeError" not in again.stderr
    assert f"{ExportError.__module__}.ExportError: compiled controller " in again.stderr
    assert "expected a library of icndm-mpc (with icndm_rti_layout), got another" in again.stderr
