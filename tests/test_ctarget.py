"""The library on a Cortex-M7: a short recorded sequence counted in unicorn (as a Cortex-M7)
against the committed figure of ``icndm-mpc codegen ... --precision single --footprint``
(``reports/controller_step/footprint_m7_single.json``), and the closed loop on qemu's MPS2
AN500 board printing the host's rmse_A.

The cross tools are Debian packages (``make cross-tools``) and unicorn a Python package (the
dev extra); where one is missing the tests skip, naming it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from icndm_mpc._core.resources import RESOURCES
from icndm_mpc.control.compiled import target

pytestmark = pytest.mark.slow

FIGURES = Path(__file__).resolve().parents[1] / "reports" / "controller_step" / \
    "footprint_m7_single.json"


def _need(loop: bool = False) -> None:
    miss = target.missing_tools(loop)
    if miss:
        pytest.skip(f"missing {', '.join(miss)} (make cross-tools; pip install -e '.[dev]')")


@pytest.fixture(scope="module")
def libraries(tmp_path_factory):
    """The codegen library by precision (shipped ICNDM, shipped rti.toml), as ``icndm-mpc
    codegen models/pmsm_icndm --precision P`` writes it, each built once for the module:
    ``(folder, references, object cache)``."""
    _need()
    from icndm_mpc.control.base import load_settings
    from icndm_mpc.control.compiled.standalone import write_library
    from icndm_mpc.control.settings import RTISettings
    from icndm_mpc.export import to_casadi
    from icndm_mpc.plants.motor import load_motor
    from icndm_mpc.training import load_model

    built: dict = {}

    def get(precision: str):
        if precision not in built:
            model = to_casadi(load_model(RESOURCES / "models" / "pmsm_icndm").double())
            s = load_settings(RTISettings, RESOURCES / "controllers" / "rti.toml")
            motor = load_motor()  # the shipped model's motor: codegen's default motor file
            root = tmp_path_factory.mktemp(f"m7_{precision}")
            out = write_library(model, s, root / "lib", params=motor, precision=precision,
                                yardstick=False)
            # one compile of the library's objects per toolchain for all tests of the module
            built[precision] = (out, target.target_refs(motor.params), root / "objects")
        return built[precision]

    return get


@pytest.fixture(scope="module")
def library(libraries):
    """The single-precision library of the committed figure."""
    return libraries("single")


def test_short_sequence_counted_on_the_target_stays_at_the_committed_figure(library, tmp_path):
    out, refs, cache = library
    ref = json.loads(FIGURES.read_text())["cortex_m7"]["short"]
    got = target.measure(out, tmp_path, refs, target.SHORT["hold"], target.SHORT["steps"],
                         cache=cache)
    assert got["mismatches"] == [], got["mismatches"]
    assert got["steps"] == ref["steps"] == target.SHORT["steps"]
    total, committed = sum(got["per_step"]), sum(ref["per_step"])
    assert total <= 1.02 * committed, (total, committed, got["per_step"], ref["per_step"])
    assert got["max"] <= 1.02 * ref["max"], (got["max"], ref["max"])
    assert got["stack"] > 0 and got["workspace"] > 0


def test_count_sees_a_change_of_the_work(library, tmp_path):
    """The replay's outputs are checked step by step: a host record that differs in one
    step's QP iterations is flagged at that step."""
    out, refs, cache = library
    hold, steps = target.SHORT["hold"], target.SHORT["steps"]
    rec = target.record(out, tmp_path, refs, hold, steps, cache)
    bad = rec.codes.copy()
    bad[steps // 2, 1] += 1
    elf = target.build_elf(out, tmp_path, "replay", refs, hold, steps, rec.inputs, cache=cache)
    forged = target.Record(rec.inputs, bad, rec.u, rec.rmse)
    c = target.count(elf, forged)
    assert len(c.per_step) == steps and np.all(c.per_step > 1000)
    assert any(f"step {steps // 2}:" in m for m in c.mismatches), c.mismatches


#: The closed loop's rmse_A on the board against the host's, by precision: double is the
#: host's arithmetic (no contraction on either); single differs in libm's last bits.
LOOP_ATOL = {"double": 1e-6, "single": 1e-3}


@pytest.mark.parametrize("precision", ["single"])  # double: the target report's test below
def test_closed_loop_on_the_mps2_an500_board_prints_the_host_harness_rmse(libraries, precision,
                                                                          tmp_path):
    """The harness's own profile (main.c's references, 200 samples each) once through: the
    board's rmse_A against what the host's harness prints."""
    _need(loop=True)
    from icndm_mpc.control.compiled.standalone import REFERENCE_STEPS

    out, _, cache = libraries(precision)
    hold, steps = 200, 200 * len(REFERENCE_STEPS)
    harness, harness_fallbacks = target.harness_rmse(out, tmp_path, steps, cache)
    elf = target.build_elf(out, tmp_path, "loop", REFERENCE_STEPS, hold, steps, cache=cache)
    rmse, fallbacks = target.run_loop(elf, timeout=300)
    assert fallbacks == harness_fallbacks
    assert abs(rmse - harness) <= LOOP_ATOL[precision], (rmse, harness)
    assert 1.0 < harness < 400.0


def test_the_double_librarys_target_report_runs_it_on_the_board(libraries, tmp_path):
    # unicorn takes no double-precision arithmetic: the report says so and gives the board's
    # closed loop against the host harness's instead of failing the footprint
    _need(loop=True)
    from icndm_mpc._core.errors import ExportError

    out, refs, cache = libraries("double")
    # the reason the report gives holds: a replay of the double library faults in unicorn
    with pytest.raises(ExportError, match="UC_ERR_INSN_INVALID"):
        target.measure(out, tmp_path / "m", refs, target.SHORT["hold"], target.SHORT["steps"],
                       cache=cache)
    md, data = target.report(out, tmp_path / "r", refs)
    assert "Not counted" in md and "not_counted" in data
    loop = data["loop"]
    assert loop["fallbacks"] == loop["host_fallbacks"] and loop["steps"] == 1000
    assert abs(loop["rmse_A"] - loop["host_rmse_A"]) <= LOOP_ATOL["double"]
    assert 1.0 < loop["host_rmse_A"] < 400.0

