"""The standalone library on ARM (issue #25): the closed loop built for aarch64 runs under
qemu-user and prints the host build's rmse_A; the library compiles for a Cortex-M7 (newlib,
hard float) with no heap.

The toolchains are Debian packages, installed by ``make cross-tools`` (a prerequisite of
``make test``); where one is missing the test skips, naming it and its package.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from icndm_mpc._core.resources import RESOURCES
from icndm_mpc.control.base import load_settings
from icndm_mpc.control.compiled.footprint import (
    HEAP,
    compile_objects,
    section_sizes,
    undefined_symbols,
)
from icndm_mpc.control.compiled.standalone import motor_params, write_library
from icndm_mpc.control.settings import RTISettings

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(shutil.which("gcc") is None, reason="needs a C compiler")]

#: tool (or file) -> the Debian packages that provide it
PACKAGES = {
    "aarch64-linux-gnu-gcc": ("gcc-aarch64-linux-gnu", "libc6-dev-arm64-cross"),
    "qemu-aarch64": ("qemu-user",),
    "arm-none-eabi-gcc": ("gcc-arm-none-eabi",),
    "/usr/lib/arm-none-eabi/include/math.h": ("libnewlib-arm-none-eabi",),
}
M7 = ("-mcpu=cortex-m7", "-mfpu=fpv5-d16", "-mfloat-abi=hard", "-mthumb")


def toolchain(*tools: str) -> None:
    """Skip, naming the missing ``tools`` and their packages (``make cross-tools``)."""
    missing = [t for t in tools if not (Path(t).is_file() if t.startswith("/")
                                        else shutil.which(t))]
    if missing:
        pkgs = sorted({p for t in missing for p in PACKAGES[t]})
        pytest.skip(f"missing {', '.join(missing)} (Debian packages {' '.join(pkgs)}: "
                    f"make cross-tools)")


@pytest.fixture(scope="module")
def library(tmp_path_factory):
    """The default codegen library (shipped ICNDM, shipped rti.toml: DAQP) with its harness."""
    from icndm_mpc.export import to_casadi
    from icndm_mpc.training import load_model

    model_dir = RESOURCES / "models" / "pmsm_icndm"
    model = to_casadi(load_model(model_dir).double())
    s = load_settings(RTISettings, RESOURCES / "controllers" / "rti.toml")
    return write_library(model, s, tmp_path_factory.mktemp("cross") / "lib",
                         params=motor_params(model_dir))


def _rmse(out: str) -> float:
    m = re.search(r"rmse_A=(\S+)\s*$", out)
    assert m, out
    return float(m.group(1))


def _build(library: Path, cc: str, cflags: str, name: str) -> Path:
    env = {**os.environ, "CC": cc, "CFLAGS": cflags}
    subprocess.run(["sh", str(library / "build.sh")], check=True, capture_output=True,
                   env=env, timeout=600)
    exe = library / name
    (library / "closed_loop").rename(exe)
    return exe


def test_aarch64_closed_loop_under_qemu_prints_the_hosts_rmse(library):
    toolchain("aarch64-linux-gnu-gcc", "qemu-aarch64")
    # no FMA contraction on either side: the same operations in the same order
    host = _build(library, "gcc", "-O2 -ffp-contract=off", "closed_loop_host")
    arm = _build(library, "aarch64-linux-gnu-gcc", "-O2 -ffp-contract=off -static",
                 "closed_loop_aarch64")
    steps = "2000"
    h = subprocess.run([str(host), steps], check=True, capture_output=True, text=True,
                       timeout=300).stdout
    a = subprocess.run(["qemu-aarch64", str(arm), steps], check=True, capture_output=True,
                       text=True, timeout=600).stdout
    assert "fallbacks=0" in h and "fallbacks=0" in a
    assert abs(_rmse(a) - _rmse(h)) <= 1e-6, (h, a)
    assert 1.0 < _rmse(h) < 80.0


def test_library_compiles_for_a_cortex_m7_without_heap(library, tmp_path):
    toolchain("arm-none-eabi-gcc", "/usr/lib/arm-none-eabi/include/math.h")
    objs = compile_objects(library, tmp_path, "arm-none-eabi-gcc",
                           ("-O2", *M7, "-std=c11", "-ffunction-sections", "-fdata-sections"))
    need = undefined_symbols(objs, "arm-none-eabi-nm")
    assert not need & HEAP, need
    sizes = section_sizes(objs, "arm-none-eabi-size")
    assert sizes["data"] + sizes["bss"] <= 64, sizes
    assert sizes["text"] > 1000
