"""Exceptions raised by icndm-mpc.

Every exception subclasses a built-in so that callers may catch either the precise class or the
built-in (``except ValueError``). Messages name what was expected and what came.
"""

from __future__ import annotations

__all__ = [
    "IcndmError",
    "ShapeError",
    "NonFiniteError",
    "ConfigError",
    "DataFileError",
    "ModelFileError",
    "ExportError",
    "SolverError",
    "TrainingError",
]


class IcndmError(Exception):
    """Base class of every error raised on purpose by icndm-mpc."""


class ShapeError(IcndmError, ValueError):
    """An array has the wrong shape or number of dimensions."""


class NonFiniteError(IcndmError, ValueError):
    """An array that must be finite holds NaN or inf."""


class ConfigError(IcndmError, ValueError):
    """A setting is unknown, missing, of the wrong type or out of range."""


class DataFileError(IcndmError, ValueError):
    """A dataset file is missing, truncated, corrupt or written by something else."""


class ModelFileError(IcndmError, ValueError):
    """A checkpoint or exported model file is missing, corrupt, foreign or of another version."""


class ExportError(IcndmError, TypeError):
    """A model (or one of its layers) cannot be exported to CasADi."""


class SolverError(IcndmError, RuntimeError):
    """A numerical solver failed, or failed too many times in a row in closed loop."""


class TrainingError(IcndmError, RuntimeError):
    """Training stopped on a non-finite loss or another unrecoverable condition."""
