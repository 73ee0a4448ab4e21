"""The package works when installed from a wheel, outside the checkout.

The shipped controller settings, motor files and models are package data
(:mod:`icndm_mpc._core.resources`): a wheel carries them, and nothing reads the checkout.
"""

from __future__ import annotations

import json
import os
import re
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


def run_installed(site: Path, args: list[str], cwd: Path,
                  program: str | None = None) -> subprocess.CompletedProcess:
    """``python ARGS`` (or the wheel's ``program`` from its ``bin/``, e.g. ``icndm-mpc``) with
    the wheel's copy of the package imported."""
    # PYTHONPATH comes before the editable install's finder, so the wheel's copy is imported
    env = {**os.environ, "PYTHONPATH": str(site)}
    head = [sys.executable] if program is None else [str(site / "bin" / program)]
    return subprocess.run([*head, *args], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=600)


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


@pytest.mark.slow
def test_track_from_the_wheel_writes_the_report(installed, tmp_path):
    # the closed loop as a command of the installed package, with a motor file, and with a
    # model for icndm-rti; the report's table rows are the controllers that ran
    runs = {"datasheet": ["--motor", "motors/default.toml", "--controllers", "pi,nominal-rti"],
            "model": ["--model", "models/pmsm_icndm", "--controllers", "icndm-rti"]}
    for name, args in runs.items():
        out = tmp_path / name
        proc = run_installed(installed, ["track", *args, "--duration", "0.03", "--noest",
                                         "none", "--quiet", "--out", str(out)], tmp_path,
                             program="icndm-mpc")
        assert proc.returncode == 0, proc.stderr[-2000:]
        metrics = json.loads((out / "metrics.json").read_text())
        assert set(metrics["controllers"]) == set(args[3].split(","))
        report = (out / "report.md").read_text()
        for label, m in metrics["controllers"].items():
            assert m["n_steps"] == 300 and m["fallbacks"] == 0
            # the main table's row: controller, QP solver, RMSE
            assert re.search(rf"\| {re.escape(label)} \| [^|]+ \| {m['rmse_i']:.3f} \|",
                             report), label


@pytest.mark.slow
def test_track_refuses_the_shipped_icndm_on_another_motor_in_one_line(installed, tmp_path):
    proc = run_installed(installed, ["-m", "icndm_mpc.cli", "track", "--motor",
                                     "motors/example_48v.toml", "--controllers", "icndm-rti",
                                     "--out", str(tmp_path / "x")], tmp_path)
    assert proc.returncode == 2
    assert len(proc.stderr.strip().splitlines()) == 1 and "--model" in proc.stderr


@pytest.mark.slow
def test_the_facade_imports_from_the_wheel(installed, tmp_path):
    code = ("from icndm_mpc import load_motor, make_controller; "
            "c = make_controller('pi', load_motor('motors/example_48v.toml')); "
            "print(c.ts, c.delay_steps)")
    proc = run_installed(installed, ["-c", code], tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["0.0001", "1"]


@pytest.mark.slow
def test_the_readme_example_runs_from_the_wheel(installed, tmp_path):
    from test_readme import readme_example

    script = tmp_path / "example.py"
    script.write_text(readme_example())
    proc = run_installed(installed, [str(script)], tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert [ln.split(":")[0] for ln in proc.stdout.strip().splitlines()] == ["pi", "icndm-rti"]


@pytest.mark.slow
def test_torque_from_the_wheel_writes_its_report(installed, tmp_path):
    # icndm-mpc torque --quick (2 torques x 2 speeds on the shipped saturating motor), the
    # wheel's console script; the learned references' goal (within 2 % of rated torque) on
    # these points, and every report figure from its metrics
    out = tmp_path / "torque"
    proc = run_installed(installed, ["torque", "--quick", "--out", str(out)], tmp_path,
                         program="icndm-mpc")
    assert proc.returncode == 0, proc.stderr[-2000:]
    m = json.loads((out / "metrics.json").read_text())
    assert len(m["operating_points"]) == 4 and m["quick"]
    assert m["learned_worst_torque_error_pct"] <= 2.0
    assert m["datasheet_worst_torque_error_pct"] > 3 * m["learned_worst_torque_error_pct"]
    # the headline is over the points inside the motor's envelope (its truth's references
    # reach them), the rest reported apart; the errors are in % of the nameplate t_nom
    from icndm_mpc.plants.motor import load_motor

    assert m["rated_torque_Nm"] == load_motor().t_nom and "t_nom" in m["rated_torque_source"]
    inside = m["inside_envelope"]
    assert any(inside)
    for run in m["closed_loop"].values():
        assert run["fallbacks"] == 0 and run["error"] is None
        errors = [abs(r["torque_error_pct"]) for r in run["rows"]]
        assert [r["inside_envelope"] for r in run["rows"]] == inside
        pairs = list(zip(errors, inside, strict=True))
        assert run["worst_torque_error_pct"] == max(e for e, ok in pairs if ok)
        beyond = [e for e, ok in pairs if not ok]
        if beyond:
            assert run["beyond_envelope_worst_torque_error_pct"] == max(beyond)
    report = (out / "report.md").read_text()
    assert "(saturating truth plant)" in report.splitlines()[0]
    assert "max |error| [% rated]" in report.replace("\\|", "|")
    assert f"{m['learned_worst_torque_error_pct']:.2f} %" in report
    for png in ("torque_error.png", "references_learned.png"):
        assert (out / png).stat().st_size > 0
