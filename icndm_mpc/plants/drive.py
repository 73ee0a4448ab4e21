"""What every simulated drive adds around its motor: the delay line and the current sensor.

:class:`~icndm_mpc.plants.pmsm.PMSMPlant` and :class:`~icndm_mpc.plants.gem.GEMPlant` differ
in their motor and inverter; the computation delay, the sensor's noise, offset and seed, and
the checks of those settings are these classes, written once.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np

from icndm_mpc._core.errors import ConfigError
from icndm_mpc._core.validate import as_array, positive

__all__ = ["DelayLine", "CurrentSensor", "SensedPlant", "check_delay", "check_seed"]


def check_delay(delay_steps: Any, most: int | None = None) -> int:
    """``delay_steps`` as an int (an integer ``>= 0``, at most ``most`` when given).

    Raises
    ------
    ConfigError
        Naming the expected range and the value.
    """
    ok = not isinstance(delay_steps, bool) and isinstance(delay_steps, int | np.integer) \
        and delay_steps >= 0 and (most is None or delay_steps <= most)
    if not ok:
        want = "an integer >= 0" if most is None else f"an integer in 0..{most}"
        raise ConfigError(f"delay_steps: expected {want}, got {delay_steps!r}")
    return int(delay_steps)


def check_seed(seed: Any) -> int:
    """``seed`` as an int (any integer; a bool is refused)."""
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
        raise ConfigError(f"seed: expected an integer, got {seed!r}")
    return int(seed)


class DelayLine:
    """Commands issued but not yet applied, oldest first: ``steps`` samples of delay.

    An entry is whatever the plant keeps per command (the voltage, or the voltage and whether
    the inverter clipped it).
    """

    def __init__(self, steps: int) -> None:
        self.steps = check_delay(steps)
        self._items: deque[Any] = deque()

    def fill(self, item: Any) -> None:
        """Fill the line with ``item`` (what acts during the first ``steps`` samples)."""
        self._items = deque(item for _ in range(self.steps))

    def push(self, item: Any) -> Any:
        """Issue ``item``; return the entry that acts now (``item`` itself without delay)."""
        if not self.steps:
            return item
        self._items.append(item)
        return self._items.popleft()


class CurrentSensor:
    """The current measurement: gain times the true current, plus offset, plus zero-mean
    Gaussian noise.

    Parameters
    ----------
    noise_std
        Standard deviation of the noise in A (per axis, ``>= 0``).
    offset
        Offset ``(d, q)`` in A.
    seed
        Seed of the noise generator; :meth:`reseed` restarts it (every plant reset does).
    gain
        The sensor's gain (``> 0``; 1: exact, 0.95: it reads 5 % low).
    """

    def __init__(self, noise_std: float = 0.0, offset: Any = (0.0, 0.0), seed: int = 0,
                 gain: float = 1.0) -> None:
        self.noise_std = positive(noise_std, "noise_std", allow_zero=True)
        self.offset = as_array(offset, "offset", (2,))
        self.seed = check_seed(seed)
        self.gain = positive(gain, "gain")
        self.reseed()

    def reseed(self, seed: int | None = None) -> None:
        """Restart the noise from ``seed`` (``None``: the constructor's)."""
        self._rng = np.random.default_rng(self.seed if seed is None else seed)

    def measure(self, i: Any) -> np.ndarray:
        """The measurement (2,) of the true current ``i`` (2,) in A."""
        y = self.gain * np.asarray(i, dtype=float) + self.offset
        if self.noise_std > 0:
            y = y + self.noise_std * self._rng.standard_normal(2)
        return y


class SensedPlant:
    """A plant's ``noise_std``, ``offset`` and ``seed``: those of its ``sensor``
    (:class:`CurrentSensor`), read where they are kept."""

    sensor: CurrentSensor

    @property
    def noise_std(self) -> float:
        return self.sensor.noise_std

    @property
    def offset(self) -> np.ndarray:
        return self.sensor.offset

    @property
    def seed(self) -> int:
        return self.sensor.seed
