"""Shared test fixtures and paths.

Tests marked ``slow`` (end-to-end runs over a few seconds) run in ``make test`` and CI;
``make test-fast`` skips them for the inner loop.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest

from icndm_mpc._core.resources import RESOURCES

#: The repository root (reports/, docs/, scenarios/ live there; the shipped files are package
#: data, icndm_mpc.resources).
ROOT = Path(__file__).resolve().parents[1]
MODELS = RESOURCES / "models"
CONTROLLERS = RESOURCES / "controllers"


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
