"""docs/your_motor.md end to end: the doc's own commands, on a tiny budget, and the command-line
pieces they use (simulate --motor/--csv, import, train --split/--test, evaluate --split test)."""

from __future__ import annotations

import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import DOC_BLOCKS, doc_commands

from icndm_mpc._core.resources import RESOURCES
from icndm_mpc.cli import main
from icndm_mpc.data import load_dataset
from icndm_mpc.plants.motor import load_motor

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "your_motor.md"
EXAMPLE = str(RESOURCES / "motors" / "example_48v.toml")
IMPORT = ["--states", "i_d,i_q", "--inputs", "v_d,v_q,omega_e", "--trajectory-column", "traj"]
#: A training config for seconds, not minutes (the doc uses models/gem_icndm/train.toml).
TINY = """epochs = 2
steps_per_epoch = 3
batch_size = 32
window = 5
val_horizon = 40
val_windows = 4
monitor_samples = 128
n_contraction = 32
cert_samples = 200
cert_pairs = 2
cert_horizon = 40
threads = 1
[model]
latent = 4
encoder_hidden = [8]
flux_units = 4
"""


def _tiny(argv: list[str], out: Path, config: Path) -> list[str]:
    """The doc's command with the tiny budget and ``out/m48`` moved to ``out``."""
    small = {"--trajectories": "3", "--steps": "240", "--config": str(config),
             "--horizon": "40", "--samples": "200", "--pairs": "2", "--torques": "3",
             "--speeds": "2", "--grid": "15"}
    res = []
    for i, a in enumerate(argv):
        prev = argv[i - 1] if i else ""
        if prev in small:
            a = small[prev]
            if prev == "--trajectories" and "--seed" in argv and \
                    argv[argv.index("--seed") + 1] == "1":
                a = "2"  # the test bench's second session: fewer trajectories
            if prev == "--trajectories" and "--seed" in argv and \
                    argv[argv.index("--seed") + 1] == "2":
                a = "4"  # the calibration session: enough rollout starts at eps = 0.01
        res.append(a.replace("out/m48", str(out)))
    if res[:2] == ["python", "scenarios/gem_tracking.py"]:
        res = [sys.executable, *res[1:], "--duration", "0.02", "--noest", "none", "--quiet"]
    elif res[0] == "python":
        res = [sys.executable, *res[1:]]
    elif res[1] == "track":
        res = [*res, "--duration", "0.02", "--noest", "none", "--quiet"]
    return res


@pytest.mark.slow
def test_tutorial_commands_end_to_end(tmp_path):
    pytest.importorskip("gym_electric_motor")
    config = tmp_path / "tiny.toml"
    config.write_text(TINY)
    out = tmp_path / "m48"
    commands = doc_commands(DOC, "tutorial")
    stages = [c[1] if c[0] == "icndm-mpc" else c[1] for c in commands]
    assert stages == ["simulate", "simulate", "import", "import", "train", "evaluate",
                      "certify", "export", "simulate", "import", "-m", "references",
                      "scenarios/gem_tracking.py", "track"]
    for argv in commands:
        cmd = _tiny(argv, out, config)
        if cmd[0] == "icndm-mpc":
            rc = main(cmd[1:])
            assert rc == 0 or (cmd[1] == "certify" and rc == 1), cmd  # 1: certificate fails
        else:
            done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
            assert done.returncode == 0, done.stderr[-2000:]
    motor = load_motor(ROOT / EXAMPLE)
    data, test = load_dataset(out / "data.npz"), load_dataset(out / "test.npz")
    assert (data.n_trajectories, data.n_steps, test.n_trajectories) == (3, 240, 2)
    for ds in (data, test):
        assert ds.meta["params"] == motor.params.to_dict() and ds.meta["system"] == "pmsm"
        assert ds.meta["exogenous_inputs"] == ["omega_e"] and ds.ts == motor.ts
    card = json.loads((out / "model" / "card.json").read_text())
    assert card["test_data"] == str(out / "test.npz") and card["evaluation_test"]["horizon"] == 40
    assert card["certificate"] is not None
    export = json.loads((out / "model.json").read_text())
    assert export["input_names"] == ["v_d", "v_q", "omega_e"] and export["n_exogenous"] == 1
    report = out / "report"
    config_json = json.loads((report / "config.json").read_text())
    assert config_json["motor"] == motor.params.to_dict()
    assert config_json["sim"]["ts"] == motor.ts and config_json["sim"]["delay_steps"] == 1
    metrics = json.loads((report / "metrics.json").read_text())
    assert {"icndm-nmpc", "nominal-nmpc", "pi"} <= set(json.dumps(metrics).split('"'))
    assert (report / "report.md").is_file()
    from icndm_mpc.control.references import ReferenceLUT

    lut = ReferenceLUT.load(out / "references.npz")
    assert lut.i_d.shape == (3, 2) and lut.meta["i_max"] == motor.params.i_max
    assert np.hypot(lut.i_d, lut.i_q).max() <= motor.params.i_max
    # the calibration stored its bounds in the card; the NMPC on the model folder ran with its
    # monitor (the report's monitor section)
    bound = json.loads((out / "model" / "card.json").read_text())["model_error_bound"]
    assert bound["statistic"] == "calibrated" and bound["eps"] == 0.01
    track = json.loads((out / "track" / "metrics.json").read_text())
    assert set(track["controllers"]) == {"icndm-nmpc", "pi"}
    # the tiny model (2 epochs on 3 short trajectories) is no controller: its loop runs every
    # sample, and the monitor sees it leave its data on the profile's top speeds
    run = track["controllers"]["icndm-nmpc"]
    assert run["error"] is None and run["n_steps"] == 200
    mon = run["model_monitor"]
    assert mon["samples_outside_data"] > 0 and mon["samples_flagged"] == run["monitor_flags"]
    assert "Runtime model monitor" in (out / "track" / "report.md").read_text()


def test_simulate_with_a_motor_file_and_the_bench_csv(tmp_path, capsys):
    npz, csv = tmp_path / "d.npz", tmp_path / "d.csv"
    assert main(["simulate", "pmsm", "--motor", EXAMPLE, "--trajectories", "2", "--steps",
                 "60", "--seed", "3", "--out", str(npz), "--csv", str(csv)]) == 0
    ds = load_dataset(npz)
    motor = load_motor(ROOT / EXAMPLE)
    assert ds.meta["params"] == motor.params.to_dict() and ds.meta["motor"]["name"] == "example_48v"
    assert ds.ts == motor.ts
    assert np.hypot(ds.u[..., 0], ds.u[..., 1]).max() <= motor.params.u_max * (1 + 1e-12)
    assert main(["import", str(csv), "--motor", EXAMPLE, *IMPORT, "--exogenous", "omega_e",
                 "--out", str(tmp_path / "back.npz")]) == 0
    assert "0 warning(s)" in capsys.readouterr().out
    back = load_dataset(tmp_path / "back.npz")
    assert back.x.tobytes() == ds.x.tobytes() and back.u.tobytes() == ds.u.tobytes()
    assert back.meta["state_units"] == ["A", "A"] and back.meta["params"] == ds.meta["params"]
    # a plant a motor file does not describe
    assert main(["simulate", "duffing", "--motor", EXAMPLE, "--out", str(npz)]) == 2


def test_import_checks_and_no_silent_exogenous_default(tmp_path, capsys):
    csv = tmp_path / "d.csv"
    assert main(["simulate", "pmsm", "--motor", EXAMPLE, "--trajectories", "2", "--steps",
                 "40", "--csv", str(csv)]) == 0
    out = str(tmp_path / "i.npz")
    with pytest.raises(SystemExit) as exc:  # --exogenous is required
        main(["import", str(csv), "--ts", "1e-4", *IMPORT, "--out", out])
    assert exc.value.code == 2
    assert "--exogenous" in capsys.readouterr().err
    assert main(["import", str(csv), *IMPORT, "--exogenous", "omega_e", "--out", out]) == 2
    assert "--ts" in capsys.readouterr().err  # neither --ts nor --motor
    assert main(["import", str(csv), "--ts", "1e-4", *IMPORT, "--exogenous", "none",
                 "--out", out]) == 0
    assert load_dataset(out).meta["exogenous_inputs"] == []
    # currents in mA instead of A: the motor's ranges catch the unit mix-up
    lines = csv.read_text().splitlines()
    header = lines[0].split(",")
    k = header.index("i_q")
    rows = [r.split(",") for r in lines[1:]]
    for r in rows:
        r[k] = repr(1000 * float(r[k]))
    bad = tmp_path / "ma.csv"
    bad.write_text("\n".join([lines[0], *(",".join(r) for r in rows)]) + "\n")
    assert main(["import", str(bad), "--motor", EXAMPLE, *IMPORT, "--exogenous", "omega_e",
                 "--out", out]) == 2
    assert "wrong units" in capsys.readouterr().err
    assert main(["import", str(csv), "--motor", EXAMPLE, "--ts", "2e-4", *IMPORT,
                 "--exogenous", "omega_e", "--out", out]) == 2
    assert "motor file's ts" in capsys.readouterr().err


@pytest.mark.slow
def test_train_split_and_separate_test_set(tmp_path, capsys):
    data, test = tmp_path / "d.npz", tmp_path / "t.npz"
    for path, n, seed in ((data, "4", "0"), (test, "2", "1")):
        assert main(["simulate", "pmsm", "--motor", EXAMPLE, "--trajectories", n, "--steps",
                     "120", "--seed", seed, "--out", str(path)]) == 0
    config = tmp_path / "tiny.toml"
    config.write_text(TINY)
    model = tmp_path / "m"
    base = ["train", str(data), "--config", str(config), "--out", str(model), "--quiet"]
    assert main([*base, "--split", "0.5,0.5"]) == 2  # three parts without --test
    assert "--split" in capsys.readouterr().err
    assert main([*base, "--test", str(test), "--split", "0.75,0.25"]) == 0
    card = json.loads((model / "card.json").read_text())
    meta = json.loads((model / "model.json").read_text())["dataset_meta"]
    assert meta["split_fractions"] == [0.75, 0.25] and meta["test_data"] == str(test)
    assert len(meta["trajectories"]) == 3
    ev = card["evaluation_test"]
    capsys.readouterr()
    assert main(["evaluate", str(model), "--horizon", "40", "--split", "test", "--json"]) == 0
    again = json.loads(capsys.readouterr().out)
    assert again["mse_h"] == ev["mse_h"]  # the same saved model on the same file
    assert main(["evaluate", str(model), str(data), "--horizon", "40", "--split", "test"]) == 2
    assert "separate test set" in capsys.readouterr().err
    # a test set of another system is refused before training
    other = tmp_path / "o.npz"
    assert main(["simulate", "duffing", "--trajectories", "2", "--steps", "50",
                 "--out", str(other)]) == 0
    assert main([*base, "--test", str(other)]) == 2
    assert "as the training data" in capsys.readouterr().err


@pytest.mark.parametrize("model", ["gem_icndm", "pmsm_icndm", "pmsm_node"])
def test_recorded_regenerate_commands_parse(model):
    """Every ``icndm-mpc`` command a shipped card records is a valid command line (issue #15
    item 7: the GEM card's export command lacked the required --ts)."""
    from icndm_mpc.cli import build_parser

    card = json.loads((RESOURCES / "models" / model / "card.json").read_text())
    commands = [c for c in [*(card.get("regenerate") or []), card.get("command") or ""]
                if c.startswith("icndm-mpc ")]
    assert commands, f"{model}: expected recorded commands"
    for c in commands:
        build_parser().parse_args(shlex.split(c)[1:])  # SystemExit(2) on a missing option


def test_a_bad_motor_file_is_one_line_exit_2(tmp_path, capsys):
    bad = tmp_path / "m.toml"
    bad.write_text((ROOT / EXAMPLE).read_text().replace("i_nom = 100.0", "i_nom = 180.0"))
    for argv in (["simulate", "gem", "--motor", str(bad), "--out", str(tmp_path / "d.npz")],
                 ["import", "x.csv", "--motor", str(bad), *IMPORT, "--exogenous", "omega_e",
                  "--out", str(tmp_path / "d.npz")]):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "i_nom: expected <= i_max = 155, got 180" in err
    assert not list(tmp_path.glob("d.*"))


def test_every_shell_block_in_docs_is_run_by_a_test():
    # docs/*.md: each ```bash block is marked as one a test runs command by command (the
    # tutorial above, the FMU commands in test_fmu.py: the test file names the marker) or
    # holds the suite's own entry points (docs/testing.md: `make test` is what runs this test)
    suite, seen = {"make test", "make test-fast"}, set()
    for doc in sorted((ROOT / "docs").glob("*.md")):
        for marker, block in re.findall(r"(?:<!-- ([\w-]+) -->\s*)?```(?:bash|sh|console)\n"
                                        r"(.*?)```", doc.read_text(), re.S):
            if marker in DOC_BLOCKS:
                runner = (ROOT / "tests" / DOC_BLOCKS[marker]).read_text()
                assert f'"{marker}")' in runner, (doc.name, marker, DOC_BLOCKS[marker])
                seen.add(marker)
                continue
            commands = {ln.split("#")[0].strip() for ln in block.splitlines()} - {""}
            assert commands <= suite, (doc.name, sorted(commands - suite))
    assert seen == set(DOC_BLOCKS)


def test_the_tutorials_training_config_resolves_from_any_folder(tmp_path, monkeypatch):
    # `train --config models/gem_icndm/train.toml` outside a checkout: the shipped file, unless
    # a local file of that name exists
    from icndm_mpc.training import load_train_config

    monkeypatch.chdir(tmp_path)
    cfg, hparams = load_train_config("models/gem_icndm/train.toml")
    assert cfg.epochs == 40 and hparams["flux_units"] == 16
    (tmp_path / "models" / "gem_icndm").mkdir(parents=True)
    (tmp_path / "models" / "gem_icndm" / "train.toml").write_text("epochs = 3\n")
    assert load_train_config("models/gem_icndm/train.toml")[0].epochs == 3
