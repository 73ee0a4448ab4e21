"""A model card bound to its weights and data (issue #24 item 5), and ``certify`` on a model
whose rollout overflows."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from conftest import MODELS

from icndm_mpc._core.errors import ConfigError, DataFileError
from icndm_mpc.cli import main
from icndm_mpc.control.rti import RTIController
from icndm_mpc.control.settings import RTISettings
from icndm_mpc.control.tube import CARD_KEY, check_card_binding
from icndm_mpc.plants.pmsm import PMSMNominal

NOMINAL = PMSMNominal()
U_MAX, I_MAX = NOMINAL.u_max, NOMINAL.i_max
TIGHT = RTISettings(horizon=5, current_tightening=True, linearization="casadi")

pytestmark = pytest.mark.usefixtures("quiet_runtime")


@pytest.fixture(scope="module")
def models():
    from icndm_mpc.campaigns.registry import shipped_model

    return {name: shipped_model(MODELS / f"pmsm_{name}") for name in ("icndm", "node")}


def test_the_weights_digest_names_the_values(models):
    from icndm_mpc.training import load_model

    m = load_model(MODELS / "pmsm_icndm")
    digest = m.weights_sha256()
    assert digest == m.double().weights_sha256() == models["icndm"].card["weights_sha256"]
    card = json.loads((MODELS / "pmsm_icndm" / "card.json").read_text())
    assert card["certificate"]["weights_sha256"] == digest  # the shipped card is bound
    assert card[CARD_KEY]["weights_sha256"] == digest
    with np.errstate(all="ignore"):
        m.dx_scale.data[0] *= 1.0 + 1e-12
    assert m.weights_sha256() != digest


def test_a_card_of_other_weights_is_refused_by_the_tightening(models):
    icndm, node = models["icndm"], models["node"]
    check_card_binding(icndm.card, icndm)  # its own card: accepted
    RTIController(icndm, TIGHT, U_MAX, I_MAX)  # and tightened with
    mine, theirs = icndm.card["weights_sha256"], node.card["weights_sha256"]
    with pytest.raises(ConfigError, match=f"certificate.weights_sha256 = {mine}.*{theirs}"):
        RTIController(node, TIGHT, U_MAX, I_MAX, card=icndm.card)
    # the NODE's own card with its certificate edited to pass and the ICNDM's bound copied
    edited = dict(node.card)
    edited["certificate"] = {**edited["certificate"], "passed": True,
                             "weights_sha256": theirs,
                             "pair_test": {**edited["certificate"]["pair_test"], "passed": True}}
    edited[CARD_KEY] = icndm.card[CARD_KEY]
    with pytest.raises(ConfigError, match=f"{CARD_KEY}.weights_sha256 = {mine}"):
        check_card_binding(edited, node)
    # a model that records no weights (a physics model) cannot be bound to a card
    with pytest.raises(ConfigError, match="weights_sha256 = none recorded"):
        check_card_binding(icndm.card, NOMINAL_MODEL())


def NOMINAL_MODEL():  # noqa: N802 - a constant-like factory
    from icndm_mpc.export import to_casadi

    return to_casadi(NOMINAL)


@pytest.mark.skipif(shutil.which("gcc") is None, reason="needs a C compiler")
def test_a_card_of_other_weights_is_refused_by_codegen(models, tmp_path, capsys):
    from icndm_mpc.control.compiled import CompiledRTIController

    icndm, node = models["icndm"], models["node"]
    with pytest.raises(ConfigError, match="weights_sha256"):  # before anything compiles
        CompiledRTIController(node, RTISettings(horizon=5, current_tightening=True,
                                                codegen_dir=str(tmp_path)),
                              U_MAX, I_MAX, card=icndm.card)
    folder = tmp_path / "node_with_icndm_card"
    shutil.copytree(MODELS / "pmsm_node", folder)
    shutil.copy(MODELS / "pmsm_icndm" / "card.json", folder / "card.json")
    assert main(["codegen", str(folder), "--out", str(tmp_path / "lib")]) == 2
    err = capsys.readouterr().err
    assert icndm.card["weights_sha256"] in err and node.card["weights_sha256"] in err
    assert not (tmp_path / "lib").exists()


def test_the_data_digest_covers_the_metadata(tmp_path):
    from icndm_mpc.data import load_dataset, save_dataset
    from icndm_mpc.data.files import dataset_sha256
    from icndm_mpc.data.simulate import simulate_dataset

    ds = simulate_dataset("vanderpol", 2, 20, seed=0)
    save_dataset(ds, tmp_path / "a.npz")
    d0 = dataset_sha256(tmp_path / "a.npz")
    meta = json.loads((tmp_path / "a.json").read_text())
    meta["ts"] = 2 * meta["ts"]  # the arrays' own checksum does not see this
    (tmp_path / "a.json").write_text(json.dumps(meta))
    assert dataset_sha256(tmp_path / "a.npz") != d0
    with pytest.raises(DataFileError, match="edited after the file was written"):
        load_dataset(tmp_path / "a.npz")  # and the file's own metadata checksum refuses it


@pytest.mark.slow
def test_certify_on_an_overflowing_model_fails_without_a_traceback(tmp_path, capsys):
    # issue #24: the shipped field scaled by 40 ran the pair rollout into a torch
    # LinAlgError; an overflowing rollout is now a failed pair
    import torch

    folder = tmp_path / "scaled"
    shutil.copytree(MODELS / "pmsm_icndm", folder)
    weights = torch.load(folder / "weights.pt")
    weights["dx_scale"] = weights["dx_scale"] * 40
    torch.save(weights, folder / "weights.pt")
    assert main(["certify", str(folder), "--samples", "2000", "--pairs", "8"]) == 1
    out = capsys.readouterr().out
    assert "certificate FAILED" in out and "pairs overflowed" in out


SHIPPED = ("pmsm_icndm", "pmsm_icndm_small", "gem_icndm", "pmsm_node", "pmsm_node_small")


@pytest.mark.parametrize("name", SHIPPED)
def test_every_shipped_card_is_bound_to_its_weights(name):
    from icndm_mpc.training import load_model

    digest = load_model(MODELS / name).weights_sha256()
    card = json.loads((MODELS / name / "card.json").read_text())
    assert card["certificate"]["weights_sha256"] == digest
    if card["certificate"]["passed"]:  # a calibrated bound only where there is a tube
        assert card[CARD_KEY]["weights_sha256"] == digest
        assert len(card[CARD_KEY]["data_with_meta_sha256"]) == 64
    else:
        assert CARD_KEY not in card


def test_a_scenario_refuses_a_card_copied_onto_other_weights(tmp_path):
    from icndm_mpc.campaigns.registry import build_controller, shipped_model
    from icndm_mpc.plants.pmsm import PMSMParams

    folder = tmp_path / "small_with_the_big_card"
    shutil.copytree(MODELS / "pmsm_icndm_small", folder)
    shipped_model(folder)  # its own card: accepted
    shutil.copy(MODELS / "pmsm_icndm" / "card.json", folder / "card.json")
    small = json.loads((MODELS / "pmsm_icndm_small" / "card.json").read_text())
    big = json.loads((MODELS / "pmsm_icndm" / "card.json").read_text())
    mine, theirs = big["certificate"]["weights_sha256"], small["certificate"]["weights_sha256"]
    with pytest.raises(ConfigError, match=f"= {mine} for a model with weights_sha256 = {theirs}"):
        shipped_model(folder)
    with pytest.raises(ConfigError, match=mine):  # the scenarios build their models so
        build_controller("icndm-nmpc", PMSMParams(), models={"icndm": lambda p: shipped_model(
            folder)})


def test_a_dataset_written_before_the_metadata_checksum_warns_with_the_rewrite(tmp_path):
    import subprocess
    import sys
    import warnings

    from icndm_mpc.data import load_dataset, save_dataset
    from icndm_mpc.data.simulate import simulate_dataset

    ds = simulate_dataset("vanderpol", 2, 20, seed=0)
    save_dataset(ds, tmp_path / "old.npz")
    header = json.loads((tmp_path / "old.json").read_text())
    del header["arrays"]["meta_sha256"]  # as written before the checksum existed
    (tmp_path / "old.json").write_text(json.dumps(header))
    with pytest.warns(UserWarning, match="written before the metadata checksum") as rec:
        old = load_dataset(tmp_path / "old.npz")
    np.testing.assert_array_equal(old.x, ds.x)
    command = str(rec[0].message).split("rewrite it once with: ")[1]
    assert command.startswith('python -c "')
    code = command[len('python -c "'):-1]
    subprocess.run([sys.executable, "-c", code], check=True, cwd=tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # rewritten: no warning
        new = load_dataset(tmp_path / "old.npz")
    np.testing.assert_array_equal(new.x, ds.x)
    np.testing.assert_array_equal(new.u, ds.u)
    assert new.ts == ds.ts and new.meta == old.meta


def test_the_monitor_refuses_a_card_of_other_weights(models):
    # the monitor's w, rms and data box are the card's claims too: with the tightening off,
    # a card copied onto other weights is refused (Python and compiled), its own accepted
    icndm, node = models["icndm"], models["node"]
    s = RTISettings(horizon=5, linearization="casadi", model_monitor=True)
    assert RTIController(icndm, s, U_MAX, I_MAX).monitor is not None
    mine, theirs = icndm.card["weights_sha256"], node.card["weights_sha256"]
    with pytest.raises(ConfigError, match=f"weights_sha256 = {mine}.*{theirs}"):
        RTIController(node, s, U_MAX, I_MAX, card=icndm.card)
    off = RTISettings(horizon=5, linearization="casadi", model_monitor=False)
    RTIController(node, off, U_MAX, I_MAX, card=icndm.card)  # nothing of the card is used


def test_the_tube_refuses_another_sample_time_and_bad_arguments(models):
    from icndm_mpc.control.tube import current_tube

    card = models["icndm"].card
    ts = card[CARD_KEY]["ts"]
    assert current_tube(card, 10, ts, I_MAX, True).margins.shape == (10,)
    with pytest.raises(ConfigError, match=rf"measured at, ts = {ts!r} s, got ts = {ts / 2!r} s"):
        current_tube(card, 10, ts / 2, I_MAX, True)
    for horizon, t, i_max in ((0, ts, I_MAX), (10, float("nan"), I_MAX),
                              (10, -ts, I_MAX), (10, ts, float("inf"))):
        with pytest.raises(ConfigError, match="expected"):
            current_tube(card, horizon, t, i_max, True)
