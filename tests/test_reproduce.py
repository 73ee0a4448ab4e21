"""The shipped PMSM models' data regenerate bit for bit from the commands in their cards
(``simulate pmsm ...``: behind the motor's inverter, references up to i_max and speeds at
n_max), checked against the data hashes the cards' records hold."""

from __future__ import annotations

import json
import shlex

import pytest
from conftest import MODELS

from icndm_mpc.cli import main
from icndm_mpc.data import load_dataset
from icndm_mpc.data.files import dataset_sha256
from icndm_mpc.plants.pmsm.inverter import data_inverter


def _simulate(command: str, tmp_path) -> str:
    """Run a card's ``icndm-mpc simulate`` command with its ``--out`` under ``tmp_path``."""
    argv = shlex.split(command)
    assert argv[:2] == ["icndm-mpc", "simulate"], command
    k = argv.index("--out")
    out = tmp_path / argv[k + 1].split("/")[-1]
    argv[k + 1] = str(out)
    assert main(argv[1:]) == 0
    return str(out)


@pytest.mark.parametrize("model, key", [("pmsm_icndm_small", "model_error_bound"),
                                        ("pmsm_icndm", "model_error_bound_test_max")])
def test_a_cards_data_command_reproduces_its_data_hash(model, key, tmp_path):
    record = json.loads((MODELS / model / "card.json").read_text())[key]
    assert "--inverter" not in record["data_command"] and "--reach" not in record["data_command"]
    path = _simulate(record["data_command"], tmp_path)
    assert dataset_sha256(path) == record["data_with_meta_sha256"]
    meta = load_dataset(path).meta
    assert data_inverter(meta) is True  # the model learned the inverter: no feed-forward
    assert meta["generator"]["reach"] == "rated"


def test_the_default_reach_is_recorded_and_the_options_are_checked(tmp_path, capsys):
    out = tmp_path / "r.npz"
    assert main(["simulate", "pmsm", "--trajectories", "1", "--steps", "20",
                 "--out", str(out)]) == 0
    gen = load_dataset(out).meta["generator"]
    assert gen["reach"] == "rated" and gen["inverter"]["enabled"]
    assert data_inverter(load_dataset(out).meta) is True
    for argv, what in ((["gem", "--inverter", "ideal"], "--inverter ideal: expected the plant "
                        "pmsm"), (["gem", "--reach", "earlier"], "--reach earlier: expected "
                                  "the plant pmsm or pmsm_nominal")):
        assert main(["simulate", *argv, "--trajectories", "1", "--steps", "20",
                     "--out", str(tmp_path / "g.npz")]) == 2
        assert what in capsys.readouterr().err
    assert not (tmp_path / "g.npz").exists()


def test_the_retrain_commands_are_the_ones_the_cards_record(root):
    # scenarios/pmsm_tracking.py --retrain regenerates what the cards say made them
    import importlib.util

    spec = importlib.util.spec_from_file_location("pmsm_tracking",
                                                  root / "scenarios" / "pmsm_tracking.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    commands = set(mod.RETRAIN_COMMANDS)
    for model in ("pmsm_icndm", "pmsm_node", "pmsm_icndm_small", "pmsm_node_small"):
        card = json.loads((MODELS / model / "card.json").read_text())
        assert card["command"] in commands, (model, card["command"])
    card = json.loads((MODELS / "pmsm_icndm" / "card.json").read_text())
    for key in ("model_error_bound", "model_error_bound_open_loop",
                "model_error_bound_test_max"):
        assert card[key]["data_command"] in commands, key
    loop = card["model_error_bound"]
    for cmd in (*loop["closed_loop"]["data_commands"], *loop["held_out"]["data_commands"]):
        assert cmd in commands, cmd
    small = json.loads((MODELS / "pmsm_icndm_small" / "card.json").read_text())
    assert small["model_error_bound"]["data_command"] in commands
