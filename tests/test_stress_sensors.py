"""The stress scenario's sensor-faults case (campaigns.stress_sensors): a short run, its outcome
and its table."""

from __future__ import annotations

import pytest

from icndm_mpc._core.errors import ConfigError
from icndm_mpc.campaigns.stress_sensors import VARIANTS, run_sensor, sensor_table

pytestmark = pytest.mark.usefixtures("quiet_runtime")


def test_the_sensor_case_measures_the_reaction():
    # the Python RTI, 12 ms: 10 % low with derate: flagged, derated, and nothing above i_max
    # after the flag's sample; the same sensor without a reaction stays above (5 %, the
    # report's case, takes the drift rule's averaging: the model's residual carries the
    # inverter's sixth harmonic, which it cannot know)
    derate = run_sensor("icndm-rti-py", "gain-10%", "derate", 0.012)
    none = run_sensor("icndm-rti-py", "gain-10%", "none", 0.012)
    mon = derate["model_monitor"]
    assert mon["first_flag_s"] is not None and mon["samples_derated"] > 0
    assert derate["last_above_after_flag_ms"] <= 0.1 + 1e-9
    assert none["samples_above_i_max"] > derate["samples_above_i_max"]
    assert none["model_monitor"]["samples_derated"] == 0
    table = sensor_table({"runs": {"icndm-rti-py": {"gain-10%": {"derate": derate,
                                                                "none": none}}}})
    assert table.count("\n") == 3 and "largest derating" in table
    with pytest.raises(ConfigError, match="expected a \\(condition, variant\\)"):
        run_sensor("icndm-rti-py", "gain-5%", "safe", 0.012)
    assert ("gain-1%", "declared") in VARIANTS


def test_a_declared_offset_keeps_the_current_under_the_limit():
    # the Python RTI, 12 ms on the limit: the q current read 8 A low (beyond the tube's
    # model-error margin) crosses i_max undeclared and never with its 8 A declared
    undeclared = run_sensor("icndm-rti-py", "offset-8A", "undeclared", 0.012)
    declared = run_sensor("icndm-rti-py", "offset-8A", "declared", 0.012)
    assert undeclared["offset_A"] == declared["offset_A"] == -8.0
    assert undeclared["samples_above_i_max"] > 0 and declared["samples_above_i_max"] == 0
    assert declared["declared_offset_tolerance_A"] == 8.0 and not declared["error"]
