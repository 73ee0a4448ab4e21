"""Shared test fixtures and paths.

Tests marked ``slow`` (end-to-end runs over a few seconds) run in ``make test`` and CI;
``make test-fast`` skips them for the inner loop.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest

#: The repository root (models/, controllers/, motors/, reports/ live there).
ROOT = Path(__file__).resolve().parents[1]
MODELS = ROOT / "models"
CONTROLLERS = ROOT / "controllers"


@pytest.fixture(scope="session")
def root() -> Path:
    """The repository root."""
    return ROOT


@pytest.fixture(scope="session")
def pmsm_params():
    """The shipped default motor's parameters."""
    from icndm_mpc.systems.pmsm import PMSMParams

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
    from icndm_mpc.systems.pmsm import PMSMNominal

    return to_casadi(PMSMNominal())
