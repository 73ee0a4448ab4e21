"""Shared test fixtures and paths.

Tests marked ``slow`` (end-to-end runs over a few seconds) run in ``make test`` and CI;
``make test-fast`` skips them for the inner loop.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from icndm_mpc._core.resources import RESOURCES

#: The repository root (reports/, docs/, scenarios/ live there; the shipped files are package
#: data, icndm_mpc.resources).
ROOT = Path(__file__).resolve().parents[1]
MODELS = RESOURCES / "models"
CONTROLLERS = RESOURCES / "controllers"


def shared_codegen(tmp_path_factory: pytest.TempPathFactory) -> str:
    """One compiled-code folder for the session, both xdist workers' modules included: a
    controller or Jacobian library that several modules build (the same content key) is
    compiled once. The builds lock and rename atomically
    (``tests/test_reliability.py``); a test about building itself uses its own folder."""
    base = tmp_path_factory.getbasetemp()
    root = base.parent if base.name.startswith("popen-gw") else base
    folder = root / "codegen_shared"
    folder.mkdir(mode=0o700, exist_ok=True)
    return str(folder)


#: The markers (``<!-- NAME -->`` before a ```bash block in docs/) whose commands a test runs,
#: with the test file that runs them (every other block holds the suite's own make targets).
DOC_BLOCKS = {"tutorial": "test_your_motor.py", "fmu-commands": "test_fmu.py"}


def doc_commands(doc: Path, marker: str) -> list[list[str]]:
    """The commands (one per line, ``\\`` continuations joined, comments dropped) of the
    ```bash block after ``<!-- marker -->`` in ``doc``."""
    import re
    import shlex

    block = re.search(rf"<!-- {re.escape(marker)} -->\s*```bash\n(.*?)```", doc.read_text(),
                      re.S)
    assert block, f"{doc.name}: expected a ```bash block after <!-- {marker} -->"
    text = block.group(1).replace("\\\n", " ")
    return [shlex.split(line, comments=True) for line in text.splitlines()
            if line.strip() and not line.lstrip().startswith("#")]


def calibration_inverter() -> Any:
    """The shipped ICNDM's calibration plant's inverter: the one its training data recorded
    (:func:`~icndm_mpc.campaigns.registry.model_inverter`). A test of the shipped model's tube
    or monitor runs its truth plant behind it: behind another, the model's error is not the
    one calibrated."""
    from icndm_mpc.campaigns.registry import model_inverter

    return model_inverter(MODELS / "pmsm_icndm")


def with_bound(card: dict, drop: tuple[str, ...] = (), **values: Any) -> dict:
    """``card`` with its model-error bound's ``values`` set and its keys ``drop`` left out,
    sealed again (``record_sha256``): the tests' own bounds, which the controllers would
    otherwise refuse as edited."""
    from icndm_mpc.control.tube import CARD_KEY, record_digest

    bound = {k: v for k, v in card[CARD_KEY].items() if k not in drop}
    bound.update(values)
    return {**card, CARD_KEY: {**bound, "record_sha256": record_digest(bound)}}


def duffing(x, u, t=0.0):
    # Driven Duffing x'' + 1.0 x' + x + 0.3 x^3 = u (a well-damped hardening spring: contracting
    # on the data range, so the prior fits; the chaotic regime cannot: docs/design.md section 4).
    return np.stack([x[:, 1], -1.0 * x[:, 1] - x[:, 0] - 0.3 * x[:, 0] ** 3 + u[:, 0]], -1)


def duffing_data(n: int, steps: int, seed: int, ts: float = 0.05) -> Any:
    """A small seeded Duffing dataset (training and safety tests): ``n`` trajectories of
    ``steps`` samples under piecewise-constant inputs."""
    from icndm_mpc.data import Dataset
    from icndm_mpc.plants.base import rk4_zoh

    rng = np.random.default_rng(seed)
    u = np.repeat(rng.uniform(-1.5, 1.5, (n, steps // 20, 1)), 20, axis=1)
    x0 = rng.uniform(-1, 1, (n, 2))
    meta = {"system": "duffing-test", "seed": seed, "state_names": ["x", "v"],
            "input_names": ["u"], "exogenous_inputs": []}
    return Dataset(rk4_zoh(duffing, x0, u, ts, 10), u, ts, meta)


@pytest.fixture(scope="session")
def root() -> Path:
    """The repository root."""
    return ROOT


@pytest.fixture(scope="session")
def pmsm_params():
    """The shipped default motor's parameters."""
    from icndm_mpc.plants.pmsm import PMSMParams

    return PMSMParams()


@pytest.fixture
def quiet_runtime():
    """Silence RuntimeWarnings: the plant's circle projection divides by |v| = 0 on the first
    zero command, and diverging bad-input runs overflow (both harmless, both expected)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        yield


@pytest.fixture(scope="module")
def nominal_model():
    """The nominal PMSM (shipped motor) exported to CasADi."""
    from icndm_mpc.export import to_casadi
    from icndm_mpc.plants.pmsm import PMSMNominal

    return to_casadi(PMSMNominal())
