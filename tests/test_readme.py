"""The README's closed-loop example runs as written, and the facade it uses takes the motor's
limits, sample time and delay."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import ROOT

from icndm_mpc._core.errors import ConfigError

MARK = "<!-- readme-example -->"


def readme_example() -> str:
    text = (ROOT / "README.md").read_text()
    (block,) = re.findall(re.escape(MARK) + r"\n```python\n(.*?)\n```", text, flags=re.S)
    return block


@pytest.mark.slow
def test_readme_example_runs(tmp_path: Path) -> None:
    # verbatim, from a folder outside the checkout (the shipped names resolve there too)
    script = tmp_path / "example.py"
    script.write_text(readme_example())
    proc = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True,
                          text=True, timeout=600, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stderr[-2000:]
    lines = proc.stdout.strip().splitlines()
    assert [ln.split(":")[0] for ln in lines] == ["pi", "icndm-rti"]
    rmse = {ln.split(":")[0]: float(ln.split("RMSE ")[1].split(" A")[0]) for ln in lines}
    assert all(r > 0 for r in rmse.values())
    assert rmse["icndm-rti"] < rmse["pi"]  # the MPC tracks the step faster than the PI
    assert all(", 0 voltage violations" in ln for ln in lines)


def test_readme_example_is_about_20_lines() -> None:
    code = [ln for ln in readme_example().splitlines() if ln.strip()]
    assert len(code) <= 20, len(code)


def test_make_controller_takes_the_motor_files_limits_and_drive() -> None:
    from icndm_mpc import load_motor, make_controller

    motor = load_motor("motors/example_48v.toml")
    pi = make_controller("pi", motor)
    assert (pi.ts, pi.delay_steps) == (motor.ts, motor.delay_steps)
    nmpc = make_controller("nominal-nmpc", "motors/example_48v.toml", estimator=False)
    assert nmpc.u_max == pytest.approx(motor.params.u_max) and nmpc.i_max == motor.params.i_max
    assert nmpc.settings.ts == motor.ts and not nmpc.settings.disturbance_estimator


def test_make_controller_refuses_what_it_cannot_build() -> None:
    from icndm_mpc import make_controller

    with pytest.raises(ConfigError, match="trained on the shipped motor"):
        make_controller("rti", "motors/example_48v.toml")
    with pytest.raises(ConfigError, match="only an RTI"):
        make_controller("pi", None, backend="python")
    with pytest.raises(ConfigError, match="backend: expected one of"):
        make_controller("nominal-rti", None, backend="fortran")
    with pytest.raises(ConfigError, match="expected a prediction model"):
        from icndm_mpc.control.settings import NMPCSettings

        make_controller(NMPCSettings(), None)
