"""The package works when installed from a wheel, outside the checkout.

The shipped controller settings, motor files and models are package data
(:mod:`icndm_mpc._core.resources`): a wheel carries them, and nothing reads the checkout.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

PROBE = textwrap.dedent("""
    import json, sys
    import numpy as np
    import icndm_mpc
    from icndm_mpc._core.resources import RESOURCES
    from icndm_mpc.campaigns.registry import build_controller
    from icndm_mpc.plants.motor import load_motor

    c = build_controller("icndm-rti", load_motor())
    a = c.step(np.zeros(2), np.array([0.0, 50.0]), np.array([300.0]))
    print(json.dumps({"package": icndm_mpc.__file__, "resources": str(RESOURCES),
                      "u": [float(v) for v in a.u], "status": a.status}))
""")


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Path:
    """The project built as a wheel and installed (no dependencies) into a fresh folder."""
    tmp = tmp_path_factory.mktemp("wheel")
    wheels, site = tmp / "dist", tmp / "site"
    build = [sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps",
             "--no-build-isolation", "-w", str(wheels), str(ROOT)]
    subprocess.run(build, check=True, cwd=tmp, capture_output=True, text=True)
    (wheel,) = wheels.glob("icndm_mpc-*.whl")
    subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--target",
                    str(site), str(wheel)], check=True, capture_output=True, text=True)
    return site


def run_installed(site: Path, args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    # PYTHONPATH comes before the editable install's finder, so the wheel's copy is imported
    env = {**os.environ, "PYTHONPATH": str(site)}
    return subprocess.run([sys.executable, *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=600)


@pytest.mark.slow
def test_wheel_outside_the_checkout_builds_the_compiled_rti(installed, tmp_path):
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    proc = run_installed(installed, ["-c", PROBE], elsewhere)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert Path(out["package"]).is_relative_to(installed)  # not the checkout's copy
    assert Path(out["resources"]).is_relative_to(installed)
    assert out["status"] == "ok"
    assert np_norm(out["u"]) > 0  # it commanded a voltage towards the 50 A reference


def np_norm(u: list[float]) -> float:
    return sum(v * v for v in u) ** 0.5


@pytest.mark.slow
def test_wheel_carries_every_shipped_file(installed):
    """Each tracked file under the top-level models/, controllers/ and motors/ is in the wheel
    (under icndm_mpc/resources/), byte for byte, and the wheel carries no other such file."""
    from icndm_mpc._core.resources import KINDS

    tracked = subprocess.run(["git", "ls-files", *KINDS], cwd=ROOT,
                             capture_output=True, text=True, check=True).stdout.split()
    if not tracked:
        pytest.skip("not a git checkout: the tracked files are unknown")
    packaged = installed / "icndm_mpc" / "resources"
    missing = [f for f in tracked if not (packaged / f).is_file()
               or (packaged / f).read_bytes() != (ROOT / f).read_bytes()]
    assert missing == []
    extra = sorted(p.relative_to(packaged).as_posix() for p in packaged.rglob("*")
                   if p.is_file() and p.relative_to(packaged).as_posix() not in tracked)
    assert extra == []


@pytest.mark.slow
def test_cli_from_the_wheel_reads_a_shipped_model_by_its_name(installed, tmp_path):
    proc = run_installed(installed, ["-m", "icndm_mpc.cli", "simulate", "--list"], tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "pmsm" in proc.stdout
    code = ("from icndm_mpc.training import load_model; "
            "m = load_model('models/pmsm_icndm'); print(type(m).__name__)")
    proc = run_installed(installed, ["-c", code], tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "ICNDM"
