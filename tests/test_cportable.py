"""The compiled RTI as a portable C library (issue #25): one workspace per controller (two in
one process, one library loaded once), no heap, no operating system, no writable statics,
the layout checked on load, DAQP from its source distribution."""

from __future__ import annotations

import ctypes
import shutil
import subprocess

import numpy as np
import pytest
from conftest import shared_codegen

from icndm_mpc._core.errors import ConfigError, ExportError
from icndm_mpc.control.compiled import CompiledRTIController, daqp_source
from icndm_mpc.control.compiled.controller import check_layout
from icndm_mpc.control.compiled.footprint import (
    HEAP,
    STACK_FLAGS,
    compile_objects,
    section_sizes,
    stack_depth,
    undefined_symbols,
    workspace_size,
)
from icndm_mpc.control.compiled.standalone import REFERENCE_STEPS, reachable_steps, write_library
from icndm_mpc.control.settings import RTISettings
from icndm_mpc.plants.pmsm import PMSMNominal

NOMINAL = PMSMNominal()
U_MAX, I_MAX = NOMINAL.u_max, NOMINAL.i_max
W_NOM = NOMINAL.motor_params.omega_e_nom

pytestmark = [pytest.mark.skipif(shutil.which("gcc") is None, reason="needs a C compiler"),
              pytest.mark.usefixtures("quiet_runtime")]


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return shared_codegen(tmp_path_factory)


def _settings(cache, **kw):
    return RTISettings(codegen_dir=cache, horizon=5, qp_solver="daqp", qp_form="condensed",
                       **kw)


def _drive(ctrl, ys, ref, w):
    return np.array([ctrl.step(y, ref, w).u for y in ys])


def test_two_workspaces_share_one_library_and_run_independently(nominal_model, cache):
    s = _settings(cache)
    a, b = (CompiledRTIController(nominal_model, s, U_MAX, I_MAX) for _ in range(2))
    assert a._lib is b._lib  # one image in the process, two workspaces
    rng = np.random.default_rng(4)
    ya, yb = rng.normal(0.0, 30.0, (40, 2)), rng.normal(50.0, 30.0, (40, 2))
    ref_a, ref_b, w = np.array([-20.0, 50.0]), np.array([-60.0, 150.0]), np.array([W_NOM])
    ua, ub = [], []
    for k in range(40):  # interleaved, with different data
        ua.append(a.step(ya[k], ref_a, w).u)
        ub.append(b.step(yb[k], ref_b, w).u)
    alone_a = _drive(CompiledRTIController(nominal_model, s, U_MAX, I_MAX), ya, ref_a, w)
    alone_b = _drive(CompiledRTIController(nominal_model, s, U_MAX, I_MAX), yb, ref_b, w)
    np.testing.assert_array_equal(np.array(ua), alone_a)
    np.testing.assert_array_equal(np.array(ub), alone_b)
    assert np.abs(alone_a - alone_b).max() > 1.0  # the two runs differ: a shared state shows


def test_layout_is_checked_against_the_ctypes_mirrors(nominal_model, cache):
    c = CompiledRTIController(nominal_model, _settings(cache), U_MAX, I_MAX)
    size = check_layout(c._lib, 2, 2, 1, 5, True)
    assert size >= 8 and ctypes.sizeof(c._ws) >= size
    with pytest.raises(ExportError, match=r"sizeof\(icndm_rti_settings\): expected \d+, got "
                                          r"\d+; sizeof\(icndm_rti_info\): expected"):
        check_layout(c._lib, 2, 2, 1, 6, True)
    with pytest.raises(ExportError, match="ICNDM_RTI_DAQP: expected 0, got 1"):
        check_layout(c._lib, 2, 2, 1, 5, False)


@pytest.fixture(scope="module")
def library(nominal_model, tmp_path_factory):
    s = RTISettings(horizon=5, qp_solver="daqp", qp_form="condensed")
    return write_library(nominal_model, s, tmp_path_factory.mktemp("portable") / "lib")


def test_library_has_no_heap_no_os_and_no_writable_statics(library, tmp_path):
    names = {p.name for p in library.iterdir()}
    assert "osqp" not in names and {"daqp", "icndm_rti_daqp.c", "daqp_version.h"} <= names
    assert "MIT License" in (library / "daqp" / "LICENSE").read_text()
    objs = compile_objects(library, tmp_path, "gcc",
                           ("-O2", "-std=c11", "-Wall", "-Werror", *STACK_FLAGS))
    need = undefined_symbols(objs)
    assert not need & HEAP, need
    # libm and the string functions only: no clock, no stdio, nothing of the OS
    assert need <= {"memcpy", "memset", "memmove", "sqrt", "tanh", "exp", "expm1", "log1p",
                    "fabs", "log", "fmax", "fmin", "pow"}, need
    sizes = section_sizes(objs)
    assert sizes["data"] + sizes["bss"] <= 64, sizes
    assert sizes["text"] > 1000
    stack, chain = stack_depth(objs)  # the worst path from the step, through the QP solver
    assert chain[0] == "icndm_rti_step" and stack >= 1000, (stack, chain)


def test_workspace_holds_the_work_vectors_the_generated_code_indexes(library):
    # the header's CasADi work sizes are those of the generated C (its NAME_work), which needs
    # fewer than Function.sz_w() (its SX parts' temporaries are locals): not more, not fewer
    import re

    header = (library / "icndm_rti.h").read_text()
    code = (library / "icndm_rti_model.c").read_text()
    for fun, tag in (("icr_qp", "QP"), ("icr_F", "F")):
        generated = re.search(rf"int {fun}_work\([^)]*\) \{{.*?\*sz_w = (\d+);", code, re.S)
        stated = re.search(rf"#define ICR_{tag}_SZ_W (\d+)", header)
        assert generated and stated and generated.group(1) == stated.group(1), fun


def _c_ints(text, name):
    import re

    m = re.search(rf"const int {name}\[[^\]]*\] = \{{([^}}]*)\}}", text)
    return np.array([int(v) for v in m.group(1).replace("\n", " ").split(",")])


def test_daqp_index_maps_rebuild_the_qp_in_daqps_order(nominal_model):
    # the adapter's maps (daqp_layout.patterns): H's entries into diag(h_s) and H_u's upper
    # triangle, A's general rows as CSR over A's CSC values, the bound rows' coefficients, the
    # row maps and the pairs of the two-entry rows reproduce H and A permuted to DAQP's order
    from icndm_mpc.control.compiled.daqp_layout import daqp_layout, patterns
    from icndm_mpc.control.qp import build_qp

    qp = build_qp(nominal_model, RTISettings(horizon=4), U_MAX, I_MAX, "condensed")
    perm, rows, ms, _ = daqp_layout(qp)
    text = patterns(qp)
    c = {n: _c_ints(text, f"icr_dq_{n}") for n in
         ("perm", "row", "qrow", "pdst", "gptr", "gcol", "gax", "bax", "gpair")}
    rng = np.random.default_rng(0)
    P, A = qp.P.tocsc().copy(), qp.A.tocsc().copy()
    P.data, A.data = rng.normal(size=P.nnz), rng.normal(size=A.nnz)  # every entry its own
    full = np.triu(P.toarray()) + np.triu(P.toarray(), 1).T
    H = full[np.ix_(perm, perm)]
    nu = qp.n_z - ms
    hs, Hu = np.zeros(ms), np.zeros(nu * nu)
    for k, d in enumerate(c["pdst"]):
        if d < 0:
            hs[-1 - d] = P.data[k]
        else:
            Hu[d] = P.data[k]
    np.testing.assert_array_equal(hs, np.diag(H)[:ms])
    np.testing.assert_array_equal(Hu.reshape(nu, nu), np.triu(H[ms:, ms:]))
    assert not H[:ms, ms:].any() and not np.triu(H[:ms, :ms], 1).any()
    Ad = A.toarray()
    G = np.zeros((qp.n_con - ms, qp.n_z))
    for g in range(qp.n_con - ms):
        ks = range(c["gptr"][g], c["gptr"][g + 1])
        assert list(c["gcol"][ks]) == sorted(c["gcol"][ks])
        G[g, c["gcol"][ks]] = A.data[c["gax"][ks]]
        if c["gpair"][g] >= 0:
            assert len(ks) == 2 and c["gcol"][ks].min() >= ms
    np.testing.assert_array_equal(G, Ad[np.argsort(rows)[ms:]][:, perm])
    for j in range(ms):
        r = np.argsort(rows)[j]
        assert Ad[r, perm[j]] == A.data[c["bax"][j]] != 0
    np.testing.assert_array_equal(c["perm"], perm)
    np.testing.assert_array_equal(c["row"], rows)
    np.testing.assert_array_equal(c["row"][c["qrow"]], np.arange(qp.n_con))
    pairs = {}
    for g in np.flatnonzero(c["gpair"] >= 0):  # one pair of columns per index
        key = tuple(c["gcol"][c["gptr"][g]:c["gptr"][g] + 2])
        assert pairs.setdefault(c["gpair"][g], key) == key
    assert len(set(pairs.values())) == len(pairs) == qp.n_u // 2  # one per stage's polygon


def test_harness_references_are_scaled_to_a_motor_and_reachable():
    from icndm_mpc.plants.motor import load_motor

    default = load_motor().params
    assert reachable_steps(default, margin=10.0) == REFERENCE_STEPS  # no limit: unchanged
    p = load_motor("motors/example_48v.toml").params
    steps = reachable_steps(p)
    assert len(steps) == len(REFERENCE_STEPS)
    for (d, q), (d0, q0) in zip(steps, REFERENCE_STEPS, strict=True):
        scale = p.i_max / 400.0
        assert abs(d) <= abs(d0) * scale + 1e-9 and abs(q) <= abs(q0) * scale + 1e-9
        w = p.omega_e_nom  # the constant-inductance steady state is inside the circle
        v = np.hypot(p.r_s * d - w * p.l_q * q, p.r_s * q + w * (p.l_d * d + p.psi_p))
        assert v <= 0.9 * p.u_max + 1e-9


def test_daqp_sources_are_fetched_once_and_a_failed_fetch_is_named(monkeypatch, tmp_path):
    archive = daqp_source.sdist()  # cached after the first generation
    assert archive.name == f"daqp-{daqp_source.DAQP_VERSION}.tar.gz"
    dest = daqp_source.unpack(tmp_path / "daqp")
    assert {f"{f}" for f in daqp_source.DAQP_CORE} <= {p.name for p in (dest / "src").iterdir()}
    assert (dest / "include" / "types.h").is_file()

    def no_network(cmd, **kw):
        return subprocess.CompletedProcess(cmd, 1, "", "ERROR: No matching distribution\n")

    monkeypatch.setattr(daqp_source.subprocess, "run", no_network)
    with pytest.raises(ExportError, match=r"qp_solver = 'daqp': expected pip to fetch "
                                          r"daqp-\S+\.tar\.gz, got exit 1 \(ERROR: No "
                                          r"matching distribution\); or place the file in"):
        daqp_source.sdist(tmp_path / "empty")


def _harness_rmse(lib, tmp_path) -> tuple[float, str]:
    import os
    import re

    env = {**os.environ, "CFLAGS": "-O2 -ffp-contract=off -Wall -Werror=incompatible-pointer-types"}
    subprocess.run(["sh", str(lib / "build.sh")], check=True, capture_output=True, env=env,
                   timeout=600)
    out = subprocess.run([str(lib / "closed_loop"), "3000"], check=True, capture_output=True,
                         text=True, timeout=300).stdout
    fb = re.search(r"fallbacks=(\d+)", out).group(1)
    return float(re.search(r"rmse_A=(\S+)\s*$", out).group(1)), fb


@pytest.mark.slow
def test_single_precision_library_tracks_as_the_double_one(nominal_model, tmp_path):
    from icndm_mpc.control.base import load_settings

    s = load_settings(RTISettings, "controllers/rti.toml")  # DAQP, N = 10
    runs = {}
    for precision in ("double", "single"):
        lib = write_library(nominal_model, s, tmp_path / precision, precision=precision)
        header = (lib / "icndm_rti.h").read_text()
        assert f"typedef {'float' if precision == 'single' else 'double'} icndm_rti_real;" in header
        runs[precision] = _harness_rmse(lib, tmp_path)
    (rd, fd), (rs, fs) = runs["double"], runs["single"]
    assert fd == fs  # the same fallbacks
    assert abs(rs - rd) <= 0.5, runs  # the issue's goal
    # the issue's RAM goal, met in single precision at N = 10 (measured 32,384 B; double
    # 63,040 B)
    assert workspace_size(tmp_path / "single") <= 32 * 1024
    assert 1.0 < rd < 80.0


TWO = r"""
#include <stdio.h>
#include "pa.h"
#include "pb.h"
int main(int argc, char **argv) {
    static pa_workspace wa;
    static pb_workspace wb;
    double y[2] = {3.0, -4.0}, r[2] = {-20.0, 50.0}, w[1] = {%r}, ua[2], ub[2];
    int both = argc < 2;
    if (pa_init(&wa, &pa_defaults) != PA_OK) return 1;
    if (both && pb_init(&wb, &pb_defaults) != PB_OK) return 1;
    for (int k = 0; k < 30; ++k) {
        y[0] += 1.0;
        if (pa_step(&wa, y, r, w, ua, 0) != PA_OK) return 2;
        printf("a %%.17g %%.17g\n", ua[0], ua[1]);
        if (both && pb_step(&wb, y, r, w, ub, 0) != PB_OK) return 3;
        if (both) printf("b %%.17g %%.17g\n", ub[0], ub[1]);
    }
    return 0;
}
"""


@pytest.mark.slow
@pytest.mark.parametrize("solver", ["daqp", "osqp"])
def test_two_prefixed_libraries_link_into_one_program(nominal_model, tmp_path, solver):
    # codegen --prefix: every global symbol renamed, so two controllers (different horizons)
    # link into one C program; a's commands do not depend on b being there
    libs = {}
    for prefix, horizon in (("pa", 5), ("pb", 7)):
        s = RTISettings(horizon=horizon, qp_solver=solver, qp_form="condensed")
        libs[prefix] = write_library(nominal_model, s, tmp_path / prefix, prefix=prefix)
        subprocess.run(["sh", str(libs[prefix] / "build.sh")], check=True, capture_output=True,
                       timeout=600)
        assert (libs[prefix] / f"lib{prefix}.o").is_file()
        assert "icndm_rti" not in (libs[prefix] / f"{prefix}.h").read_text().split("*/", 1)[1]
    src = tmp_path / "two.c"
    src.write_text(TWO % W_NOM)
    exe = tmp_path / "two"
    subprocess.run(["gcc", "-O2", f"-I{libs['pa']}", f"-I{libs['pb']}", str(src),
                    str(libs["pa"] / "libpa.o"), str(libs["pb"] / "libpb.o"), "-o", str(exe),
                    "-lm"], check=True, capture_output=True, timeout=300)
    both = subprocess.run([str(exe)], check=True, capture_output=True, text=True).stdout
    alone = subprocess.run([str(exe), "a"], check=True, capture_output=True, text=True).stdout
    a = [ln for ln in both.splitlines() if ln.startswith("a ")]
    b = [ln for ln in both.splitlines() if ln.startswith("b ")]
    assert a == alone.splitlines() and len(a) == len(b) == 30
    assert a != [ln.replace("b ", "a ", 1) for ln in b]  # two controllers, two answers
    with pytest.raises(ConfigError, match="prefix: expected a lower-case C identifier"):
        write_library(nominal_model, RTISettings(), tmp_path / "bad", prefix="Bad-Name")
