"""Input validation shared by every module (never ``assert`` on user input)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from typing import Any, TypeVar

import numpy as np

from icndm_mpc._core.errors import ConfigError, NonFiniteError, ShapeError

T = TypeVar("T")


def as_array(
    value: Any,
    name: str,
    shape: Sequence[int | None] | None = None,
    *,
    finite: bool = True,
    dtype: type = np.float64,
) -> np.ndarray:
    """Convert ``value`` to an array and check its shape and finiteness.

    Parameters
    ----------
    value
        Anything ``np.asarray`` accepts.
    name
        Name used in error messages.
    shape
        Expected shape; ``None`` entries match any size. ``None`` skips the check.
    finite
        Reject NaN and inf when true.
    dtype
        Target dtype.

    Returns
    -------
    numpy.ndarray
        The converted array.

    Raises
    ------
    ShapeError
        If the shape does not match.
    NonFiniteError
        If ``finite`` and the array holds NaN or inf.
    """
    try:
        arr = np.asarray(value, dtype=dtype)
    except (TypeError, ValueError) as exc:
        raise ShapeError(f"{name}: expected a numeric array, got {type(value).__name__}") from exc
    if shape is not None:
        ok = arr.ndim == len(shape) and all(
            s is None or s == a for s, a in zip(shape, arr.shape, strict=False)
        )
        if not ok:
            want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
            raise ShapeError(f"{name}: expected shape {want}, got {arr.shape}")
    if finite and arr.size and not np.all(np.isfinite(arr)):
        bad = int(np.size(arr) - np.count_nonzero(np.isfinite(arr)))
        raise NonFiniteError(f"{name}: expected finite values, got {bad} NaN/inf entries")
    return arr


def positive(value: float, name: str, *, allow_zero: bool = False) -> float:
    """Check that a scalar is finite and positive (or non-negative) and return it as float."""
    if isinstance(value, bool | str | bytes):  # float(True) is 1.0, float("1e-4") a number
        raise ConfigError(f"{name}: expected a number, got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{name}: expected a number, got {value!r}") from exc
    if not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):  # math: ~10x np's cost
        want = "a finite number >= 0" if allow_zero else "a finite number > 0"
        raise ConfigError(f"{name}: expected {want}, got {value!r}")
    return v


def from_mapping(cls: type[T], data: Mapping[str, Any], where: str) -> T:
    """Build the frozen dataclass ``cls`` from a mapping, rejecting unknown keys.

    Parameters
    ----------
    cls
        A dataclass type.
    data
        Keys must be a subset of the dataclass fields.
    where
        Where the mapping came from (file name, section), for error messages.

    Raises
    ------
    ConfigError
        On unknown keys or when the dataclass rejects a value.
    """
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: expected a table of settings, got {type(data).__name__}")
    names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(
            f"{where}: unknown key(s) {unknown}; expected a subset of {sorted(names)}"
        )
    kwargs = {}
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        if f.name in data:
            v = data[f.name]
            # TOML/JSON give lists where the dataclass stores tuples.
            kwargs[f.name] = tuple(v) if isinstance(v, list) else v
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from exc


def check_int(value: Any, name: str, low: int) -> int:
    """Check that ``value`` is an ``int`` (not a ``bool``) and ``>= low``; return it.

    Raises
    ------
    ConfigError
        If it is not an int or below ``low``.
    """
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ConfigError(f"{name}: expected an int >= {low}, got {value!r}")
    return value


def check_size(value: Any, name: str, low: int, high: int) -> int:
    """Check that a size a user sets (grid points, samples, horizon) is an ``int`` in
    ``[low, high]``; ``high`` is the documented upper bound that keeps the work bounded.

    Raises
    ------
    ConfigError
        If it is not an int or outside the range (the message names both bounds).
    """
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise ConfigError(f"{name}: expected an int in [{low}, {high}], got {value!r}")
    return value


def in_range(value: Any, name: str, low: float, high: float, unit: str = "") -> float:
    """Check that ``value`` is a finite number (not a bool or a string) in ``[low, high]``;
    return it as float.

    Raises
    ------
    ConfigError
        Naming the range and the unit.
    """
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ConfigError(f"{name}: expected a number, got {value!r}")
    v = float(value)
    if not (math.isfinite(v) and low <= v <= high):
        raise ConfigError(f"{name}: expected a finite value in [{low:g}, {high:g}]"
                          f"{' ' + unit if unit else ''}, got {value!r}")
    return v


def check_bool(value: Any, name: str) -> bool:
    """Check that ``value`` is a ``bool`` (TOML ``true``/``false``); return it.

    Raises
    ------
    ConfigError
        If it is anything else (``0``, ``"yes"``, ...).
    """
    if not isinstance(value, bool):
        raise ConfigError(f"{name}: expected true or false, got {value!r}")
    return value
