"""Exceptions raised by icndm-mpc.

Every exception subclasses a built-in so that callers may catch either the precise class or the
built-in (``except ValueError``). Messages name what was expected and what came.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from typing import Any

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
    "OutputError",
    "one_line",
    "run_reporting",
    "OneLineParser",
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


class OutputError(IcndmError, OSError):
    """An output could not be written (full disk, read-only or missing folder, a result that
    did not load back); the previous outputs are left as they were, and the message says so."""


#: Longest message :func:`one_line` keeps (a compiler's or a library's text can be pages).
MAX_MESSAGE = 600


def one_line(exc: BaseException) -> str:
    """``exc``'s message on one line: whitespace and line breaks collapsed, at most
    :data:`MAX_MESSAGE` characters; an ``OSError`` without a file name keeps its ``strerror``."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= MAX_MESSAGE else text[: MAX_MESSAGE - 3] + "..."


def run_reporting(prog: str, fn: Callable[..., int], *args: Any, **kwargs: Any) -> int:
    """``fn(*args, **kwargs)``, its exit code; a refusal or an OS error instead prints one line
    ``PROG: error: MESSAGE`` on stderr and returns 2.

    The one place a command turns errors into the CLI's contract: ``icndm-mpc``'s sub-commands
    and the scenarios call their work through it, and a new command does the same::

        return run_reporting("icndm-mpc track", _run_track, args)

    Caught: every :class:`IcndmError` (bad input, refused files, :class:`OutputError`) and
    every ``OSError`` (read-only, full, missing, wrong type of path). Anything else is a bug
    and keeps its traceback; ``KeyboardInterrupt`` passes (a staged write it interrupts leaves
    the previous outputs).
    """
    try:
        return fn(*args, **kwargs)
    except (IcndmError, OSError) as exc:
        print(f"{prog}: error: {one_line(exc)}", file=sys.stderr)
        return 2


class OneLineParser(argparse.ArgumentParser):
    """An argument parser whose errors are one line, exit 2 (argparse's print the usage too)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {' '.join(message.split())}\n")
