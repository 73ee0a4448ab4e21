"""``icndm-mpc track``: a user's profile file and a user's plant by import path, in process."""

from __future__ import annotations

import json
import sys
import textwrap
from pathlib import Path

import pytest

from icndm_mpc.cli import main

EXAMPLE = "motors/example_48v.toml"

PROFILE = textwrap.dedent("""
    [[segment]]
    name = "hold"
    duration = 0.004
    speed_rpm = [600.0, 600.0]
    torque_Nm = [2.0, 5.0]

    [[segment]]
    name = "ramp"
    duration = 0.006
    speed_pct = [20.0, 40.0]
    currents_A = [[-10.0, 60.0]]
""")

PLANT = textwrap.dedent("""
    from icndm_mpc.plants.pmsm import PMSMNominal, PMSMPlant

    class MyPlant(PMSMPlant):
        # the motor file's constant-inductance motor behind its inverter, as a user's own class
        def __init__(self, motor):
            super().__init__(PMSMNominal(motor.params), ts=motor.ts,
                             delay_steps=motor.delay_steps, inverter=motor.inverter)
""")


def _track(out: Path, *args: str) -> dict:
    assert main(["track", "--motor", EXAMPLE, "--controllers", "pi", "--noest", "none",
                 "--quiet", "--out", str(out), *args]) == 0
    return json.loads((out / "metrics.json").read_text())


@pytest.mark.slow
def test_track_runs_a_profile_file_on_a_users_plant(tmp_path, monkeypatch, capsys):
    profile = tmp_path / "mine.toml"
    profile.write_text(PROFILE)
    (tmp_path / "my_plant.py").write_text(PLANT)
    monkeypatch.syspath_prepend(str(tmp_path))
    truth = _track(tmp_path / "truth", "--profile", str(profile))
    mine = _track(tmp_path / "mine", "--profile", str(profile), "--plant", "my_plant:MyPlant")
    segs = truth["config"]["segments"]
    assert [s["name"] for s in segs] == ["hold", "ramp"]
    assert truth["controllers"]["pi"]["n_steps"] == 100  # 10 ms at the motor's 100 us
    assert segs[1]["references_A"] == [[-10.0, 60.0]]
    assert mine["config"]["plant"] == "my_plant:MyPlant"
    # the motor has no saturation: its truth is the constant-inductance motor, sample for
    # sample the same loop as the user's class (integrated in flux coordinates there: to 1e-9)
    for key in ("rmse_id", "rmse_iq", "voltage_violations"):
        assert mine["controllers"]["pi"][key] == pytest.approx(truth["controllers"]["pi"][key],
                                                               rel=1e-9, abs=1e-12)
    assert "PMSM current tracking on the simulated truth plant (constant inductances)" in (
        tmp_path / "truth" / "report.md").read_text()


def test_track_refuses_a_plant_it_cannot_import_and_one_without_the_protocol(
        tmp_path, monkeypatch, capsys):
    (tmp_path / "not_a_plant.py").write_text("class Thing:\n    pass\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    for spec, words in (("nowhere_module:X", "importable module:NAME"),
                        ("warp", "module:NAME"),
                        ("not_a_plant:Thing", "lacks")):
        assert main(["track", "--controllers", "pi", "--plant", spec, "--duration", "0.03",
                     "--quiet", "--out", str(tmp_path / "x")]) == 2
        err = capsys.readouterr().err
        assert words in err and len(err.strip().splitlines()) == 1, err
    sys.modules.pop("not_a_plant", None)
