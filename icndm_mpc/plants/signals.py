"""Seeded input signal families for system identification.

Every function draws its randomness from a :class:`numpy.random.Generator` passed by the caller,
so that a dataset is reproducible from one seed. Signals are sampled: row ``k`` is the value held
(zero-order hold) on ``[k ts, (k + 1) ts)``. Multi-channel signals have shape
``(n_steps, n_channels)``; :func:`speed_profile` returns ``(n_steps,)``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from icndm_mpc._core.errors import ConfigError
from icndm_mpc._core.validate import as_array, positive

__all__ = ["multisine", "aprbs", "steps", "ramps", "speed_profile", "SPEED_KINDS"]

#: Shapes :func:`speed_profile` can draw; ``"mixed"`` picks one of the others at random.
SPEED_KINDS = ("constant", "ramps", "steps", "mixed")


def _count(value: Any, name: str, minimum: int = 1) -> int:
    """An integer ``>= minimum`` (bools and non-integral floats rejected)."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        if not (isinstance(value, float) and value.is_integer()):
            raise ConfigError(f"{name}: expected an integer >= {minimum}, got {value!r}")
    v = int(value)
    if v < minimum:
        raise ConfigError(f"{name}: expected an integer >= {minimum}, got {value!r}")
    return v


def _rng(rng: Any) -> np.random.Generator:
    if not isinstance(rng, np.random.Generator):
        raise ConfigError(
            f"rng: expected a numpy.random.Generator (numpy.random.default_rng(seed)), "
            f"got {type(rng).__name__}"
        )
    return rng


def _per_channel(value: Any, name: str, n_channels: int) -> np.ndarray:
    """A scalar broadcast to ``(n_channels,)`` or a sequence of exactly that length."""
    if np.ndim(value) == 0:
        return np.full(n_channels, float(as_array(value, name, ())))
    return np.array(as_array(value, name, (n_channels,)))


def _bounds(low: Any, high: Any, n_channels: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-channel bounds from scalars or length-``n_channels`` sequences, ``low <= high``."""
    lo = _per_channel(low, "low", n_channels)
    hi = _per_channel(high, "high", n_channels)
    if np.any(lo > hi):
        raise ConfigError(f"low, high: expected low <= high per channel, got {lo} and {hi}")
    return lo, hi


def multisine(
    n_steps: int,
    ts: float,
    n_channels: int,
    rng: np.random.Generator,
    amplitude: float | Any = 1.0,
    f_min: float | None = None,
    f_max: float | None = None,
    n_freq: int = 8,
) -> np.ndarray:
    """Sum of sines with equal amplitudes, a linear frequency grid and random phases.

    Each channel is ``sum_j sin(2 pi f_j t + phi_j)`` with ``f_j`` evenly spaced in
    ``[f_min, f_max]`` and ``phi_j ~ U[0, 2 pi)`` drawn per channel, then scaled so that its
    largest magnitude over the record equals ``amplitude`` (so ``|u| <= amplitude``, tight).

    Parameters
    ----------
    n_steps
        Number of samples.
    ts
        Sample time in seconds.
    n_channels
        Number of channels (independent phases).
    rng
        Source of randomness.
    amplitude
        Peak magnitude per channel (scalar or one per channel), ``>= 0``.
    f_min
        Lowest frequency in Hz; default one period over the record, ``1 / (n_steps ts)``.
    f_max
        Highest frequency in Hz, at most the Nyquist frequency ``0.5 / ts``; default
        ``0.1 / ts`` (a fifth of Nyquist).
    n_freq
        Number of sines per channel.

    Returns
    -------
    numpy.ndarray
        Shape (n_steps, n_channels), float64.
    """
    n_steps = _count(n_steps, "n_steps")
    n_channels = _count(n_channels, "n_channels")
    n_freq = _count(n_freq, "n_freq")
    ts = positive(ts, "ts")
    rng = _rng(rng)
    nyquist = 0.5 / ts
    f_lo = 1.0 / (n_steps * ts) if f_min is None else positive(f_min, "f_min")
    f_hi = 0.1 / ts if f_max is None else positive(f_max, "f_max")
    if f_hi > nyquist * (1 + 1e-12):
        raise ConfigError(
            f"f_max: expected at most the Nyquist frequency {nyquist:g} Hz, got {f_hi:g}"
        )
    if f_lo > f_hi:
        raise ConfigError(f"f_min: expected f_min <= f_max = {f_hi:g} Hz, got {f_lo:g}")
    amp = _per_channel(amplitude, "amplitude", n_channels)
    if np.any(amp < 0):
        raise ConfigError(f"amplitude: expected values >= 0, got {amp}")
    freqs = np.linspace(f_lo, f_hi, n_freq)
    phases = rng.uniform(0.0, 2.0 * np.pi, size=(n_channels, n_freq))
    t = np.arange(n_steps) * ts
    # (T, 1, 1) * (1, 1, F) + (1, C, F) -> sum over F.
    sig = np.sin(2.0 * np.pi * t[:, None, None] * freqs[None, None, :] + phases[None]).sum(-1)
    peak = np.abs(sig).max(axis=0)
    scale = np.divide(amp, peak, out=np.zeros(n_channels), where=peak > 0)
    return sig * scale


def aprbs(
    n_steps: int,
    n_channels: int,
    rng: np.random.Generator,
    low: float | Any = -1.0,
    high: float | Any = 1.0,
    min_hold: int = 10,
    max_hold: int = 100,
) -> np.ndarray:
    """Amplitude-modulated pseudo-random binary sequence (APRBS).

    Per channel, a piecewise-constant signal whose levels are drawn uniformly in
    ``[low, high]`` and whose hold lengths are drawn uniformly among the integers
    ``min_hold .. max_hold`` (samples). Channels switch independently.

    Parameters
    ----------
    n_steps
        Number of samples.
    n_channels
        Number of channels.
    rng
        Source of randomness.
    low, high
        Level bounds, scalars or one per channel.
    min_hold, max_hold
        Hold length bounds in samples, ``1 <= min_hold <= max_hold``.

    Returns
    -------
    numpy.ndarray
        Shape (n_steps, n_channels), values in ``[low, high]``.
    """
    n_steps = _count(n_steps, "n_steps")
    n_channels = _count(n_channels, "n_channels")
    min_hold = _count(min_hold, "min_hold")
    max_hold = _count(max_hold, "max_hold")
    if max_hold < min_hold:
        raise ConfigError(f"max_hold: expected >= min_hold = {min_hold}, got {max_hold}")
    rng = _rng(rng)
    lo, hi = _bounds(low, high, n_channels)
    out = np.empty((n_steps, n_channels))
    # Enough holds to cover the record even if every hold is the shortest.
    n_holds = n_steps // min_hold + 1
    for c in range(n_channels):
        lengths = rng.integers(min_hold, max_hold + 1, size=n_holds)
        levels = rng.uniform(lo[c], hi[c], size=n_holds)
        out[:, c] = np.repeat(levels, lengths)[:n_steps]
    return out


def _breakpoints(rng: np.random.Generator, n_steps: int, n_changes: int) -> np.ndarray:
    """Sorted distinct change instants in ``1 .. n_steps - 1`` (fewer if the record is short)."""
    n = min(n_changes, n_steps - 1)
    if n <= 0:
        return np.zeros(0, dtype=int)
    return np.sort(rng.choice(np.arange(1, n_steps), size=n, replace=False))


def steps(
    n_steps: int,
    n_channels: int,
    rng: np.random.Generator,
    low: float | Any = -1.0,
    high: float | Any = 1.0,
    n_changes: int = 3,
) -> np.ndarray:
    """Piecewise-constant signal with ``n_changes`` steps at random instants.

    Levels are drawn uniformly in ``[low, high]``; change instants uniformly among the samples
    (distinct, independent per channel; fewer when ``n_steps - 1 < n_changes``).

    Parameters
    ----------
    n_steps, n_channels
        Number of samples and of channels.
    rng
        Source of randomness.
    low, high
        Level bounds, scalars or one per channel.
    n_changes
        Number of level changes per channel (``>= 0``).

    Returns
    -------
    numpy.ndarray
        Shape (n_steps, n_channels).
    """
    n_steps = _count(n_steps, "n_steps")
    n_channels = _count(n_channels, "n_channels")
    n_changes = _count(n_changes, "n_changes", minimum=0)
    rng = _rng(rng)
    lo, hi = _bounds(low, high, n_channels)
    out = np.empty((n_steps, n_channels))
    for c in range(n_channels):
        edges = np.concatenate([[0], _breakpoints(rng, n_steps, n_changes), [n_steps]])
        levels = rng.uniform(lo[c], hi[c], size=len(edges) - 1)
        out[:, c] = np.repeat(levels, np.diff(edges))
    return out


def ramps(
    n_steps: int,
    n_channels: int,
    rng: np.random.Generator,
    low: float | Any = -1.0,
    high: float | Any = 1.0,
    n_segments: int = 4,
) -> np.ndarray:
    """Piecewise-linear signal through random levels at random breakpoints.

    The signal starts at a random level, and moves linearly to a new random level (uniform in
    ``[low, high]``) over each of ``n_segments`` segments with random lengths; it stays within
    the bounds because every knot does.

    Parameters
    ----------
    n_steps, n_channels
        Number of samples and of channels.
    rng
        Source of randomness.
    low, high
        Level bounds, scalars or one per channel.
    n_segments
        Number of linear segments per channel (fewer when the record is shorter).

    Returns
    -------
    numpy.ndarray
        Shape (n_steps, n_channels).
    """
    n_steps = _count(n_steps, "n_steps")
    n_channels = _count(n_channels, "n_channels")
    n_segments = _count(n_segments, "n_segments")
    rng = _rng(rng)
    lo, hi = _bounds(low, high, n_channels)
    out = np.empty((n_steps, n_channels))
    k = np.arange(n_steps)
    for c in range(n_channels):
        knots = np.concatenate([[0], _breakpoints(rng, n_steps, n_segments - 1), [n_steps - 1]])
        knots = np.unique(knots)
        levels = rng.uniform(lo[c], hi[c], size=len(knots))
        out[:, c] = np.interp(k, knots, levels)
    return out


def speed_profile(
    n_steps: int,
    ts: float,
    rng: np.random.Generator,
    omega_max: float,
    omega_min: float = 0.0,
    kind: str = "mixed",
    n_segments: int = 3,
) -> np.ndarray:
    """Electrical speed profile for the PMSM (speed held by a load machine).

    Parameters
    ----------
    n_steps
        Number of samples.
    ts
        Sample time in seconds (validated; the profile is defined per sample).
    rng
        Source of randomness.
    omega_max
        Upper speed bound in rad/s (electrical), ``> omega_min``.
    omega_min
        Lower speed bound in rad/s; default 0 (one direction of rotation).
    kind
        ``"constant"`` (one level drawn uniformly in the bounds), ``"ramps"`` (piecewise linear
        through ``n_segments + 1`` random levels), ``"steps"`` (``n_segments`` random levels),
        or ``"mixed"`` (one of the three, drawn with equal probability).
    n_segments
        Segments of the ramp and step profiles.

    Returns
    -------
    numpy.ndarray
        Shape (n_steps,), values in ``[omega_min, omega_max]``.
    """
    n_steps = _count(n_steps, "n_steps")
    positive(ts, "ts")
    n_segments = _count(n_segments, "n_segments")
    rng = _rng(rng)
    hi = float(as_array(omega_max, "omega_max", ()))
    lo = float(as_array(omega_min, "omega_min", ()))
    if hi <= lo:
        raise ConfigError(f"omega_max: expected > omega_min = {lo:g} rad/s, got {hi:g}")
    if kind not in SPEED_KINDS:
        raise ConfigError(f"kind: expected one of {list(SPEED_KINDS)}, got {kind!r}")
    if kind == "mixed":
        kind = SPEED_KINDS[int(rng.integers(0, 3))]
    if kind == "constant":
        return np.full(n_steps, rng.uniform(lo, hi))
    if kind == "ramps":
        return ramps(n_steps, 1, rng, lo, hi, n_segments)[:, 0]
    return steps(n_steps, 1, rng, lo, hi, n_segments - 1)[:, 0]
