"""The DAQP adapter writes DAQP's structs itself (DAQP's public set-up allocates from the
heap): every field it writes has a compile-time check of its name and type
(``ICR_DAQP_FIELD`` in ``templates/icndm_rti_daqp.c``), and the check fails the build when the
type differs."""

from __future__ import annotations

import re
import shutil
import subprocess
from importlib import resources

import pytest

from icndm_mpc.control.compiled import daqp_source

ADAPTER = resources.files("icndm_mpc.control.compiled").joinpath(
    "templates", "icndm_rti_daqp.c").read_text()
STRUCTS = ("DAQPWorkspace", "DAQPSettings", "DAQPProblem")


def _checked() -> set[tuple[str, str]]:
    return set(re.findall(r"^ICR_DAQP_FIELD\((\w+), (\w+), [^)]+\);", ADAPTER, re.M))


def _written() -> set[tuple[str, str]]:
    """(struct, field) of every assignment through a pointer to, or a member of, DAQP's
    structs: pointers by their declarations, members by ``icr_daqp``'s (``qp``, ``settings``,
    ``work``)."""
    pointers = dict((v, t) for t, v in re.findall(
        rf"\b({'|'.join(STRUCTS)})\s*\*\s*(\w+)\s*=", ADAPTER))
    members = {"qp": "DAQPProblem", "settings": "DAQPSettings", "work": "DAQPWorkspace"}
    out = set()
    assign = r"\s*(?:\[[^]]*\])?\s*(?:[-+*/|&]?=(?!=))"
    for var, field in re.findall(rf"\b(\w+)->(\w+){assign}", ADAPTER):
        if var in pointers:
            out.add((pointers[var], field))
    for member, field in re.findall(rf"\bq->(\w+)\.(\w+){assign}", ADAPTER):
        if member in members:
            out.add((members[member], field))
    return out


def test_every_written_daqp_field_has_its_compile_time_check():
    written = _written()
    assert {s for s, _ in written} == set(STRUCTS)  # the parse sees all three structs
    assert len(written) >= 40  # the settings, the problem, the workspace
    missing = sorted(written - _checked())
    assert not missing, f"fields written without ICR_DAQP_FIELD: {missing}"


@pytest.mark.skipif(shutil.which("gcc") is None, reason="needs a C compiler")
def test_the_check_stops_the_build_on_another_type(tmp_path):
    daqp_source.unpack(tmp_path / "daqp")
    lines = [ln for ln in ADAPTER.splitlines() if ln.startswith(("#define ICR_DAQP_FIELD",
                                                                 "    _Static_assert(_Generic",
                                                                 "                   \" in"))]
    macro = "\n".join(lines)
    good = '#include "types.h"\n' + macro + "\nICR_DAQP_FIELD(DAQPWorkspace, n, int);\n"
    bad = good.replace("DAQPWorkspace, n, int", "DAQPWorkspace, n, long")
    inc = f"-I{tmp_path / 'daqp' / 'include'}"
    for text, ok in ((good, True), (bad, False)):
        src = tmp_path / "t.c"
        src.write_text(text)
        r = subprocess.run(["gcc", "-std=c11", inc, "-c", str(src), "-o",
                            str(tmp_path / "t.o")], capture_output=True, text=True)
        assert (r.returncode == 0) == ok, r.stderr
    assert "DAQPWorkspace.n: long in DAQP 0.11" in r.stderr
