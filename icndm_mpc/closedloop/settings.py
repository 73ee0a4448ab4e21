"""Settings of one closed-loop run (:class:`SimSettings`), shared by the runner and its record.

:mod:`~icndm_mpc.closedloop.sim` runs with them and :mod:`~icndm_mpc.closedloop.result`
stores and reloads them; neither imports the other's module for them.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from icndm_mpc._core.errors import ConfigError
from icndm_mpc._core.validate import as_array, check_bool, positive

__all__ = ["SimSettings"]


@dataclass(frozen=True)
class SimSettings:
    """Settings of one closed-loop run.

    The plant declares the sample time and the delay; ``ts`` and ``delay_steps`` here are
    either ``None`` (take the plant's) or a check that the plant has them (a ready-made plant
    that disagrees is a :class:`ConfigError`). A plant built from a motor takes them from here,
    else from the :class:`~icndm_mpc.plants.motor.Motor`'s ``[drive]`` table (a bare ``PMSMTruth`` /
    ``PMSMNominal``: the shipped motor file's). The recorded settings hold the plant's values.

    Attributes
    ----------
    ts
        Sample time in s (``None``: the plant's).
    delay_steps
        Delay of the plant in samples, an integer >= 0 (``None``: the plant's).
    noise_std
        Current-sensor noise (std, A, per axis).
    offset
        Current-sensor offset ``(d, q)`` in A.
    seed
        Seed of the sensor noise (the plant is re-seeded with it at the start of the run).
    substeps
        RK4 substeps of the plant per sample (``None``: the motor's default).
    i0
        Initial true current ``(i_d, i_q)`` in A.
    stop_on_error
        On a :class:`~icndm_mpc._core.errors.SolverError` from the controller: re-raise it (with the
        steps done so far attached as ``exc.partial_result``) when true; when false, end the run
        there and return the truncated result with ``error`` set.
    progress
        Show a tqdm progress bar.
    allow_timing_mismatch
        Run a controller whose ``ts`` or ``delay_steps`` differ from the plant's (on purpose:
        the fault campaign's extra delay); the mismatch is recorded in ``meta["timing"]``.
    """

    ts: float | None = None
    delay_steps: int | None = None
    noise_std: float = 0.0
    offset: tuple[float, float] = (0.0, 0.0)
    seed: int = 0
    substeps: int | None = None
    i0: tuple[float, float] = (0.0, 0.0)
    stop_on_error: bool = True
    progress: bool = True
    allow_timing_mismatch: bool = False

    def __post_init__(self) -> None:
        if self.ts is not None:
            object.__setattr__(self, "ts", positive(self.ts, "SimSettings.ts"))
        delay = self.delay_steps
        if delay is not None:
            if isinstance(delay, bool) or not isinstance(delay, int | np.integer) or delay < 0:
                raise ConfigError(
                    f"SimSettings.delay_steps: expected None or an integer >= 0, got {delay!r}")
            object.__setattr__(self, "delay_steps", int(delay))
        positive(self.noise_std, "SimSettings.noise_std", allow_zero=True)
        for name in ("offset", "i0"):
            arr = as_array(getattr(self, name), f"SimSettings.{name}", (2,))
            object.__setattr__(self, name, (float(arr[0]), float(arr[1])))
        if isinstance(self.seed, bool) or not isinstance(self.seed, int | np.integer):
            raise ConfigError(f"SimSettings.seed: expected an integer, got {self.seed!r}")
        if self.substeps is not None and (
            isinstance(self.substeps, bool)
            or not isinstance(self.substeps, int | np.integer)
            or self.substeps < 1
        ):
            raise ConfigError(
                f"SimSettings.substeps: expected None or an integer >= 1, got {self.substeps!r}"
            )
        for name in ("stop_on_error", "progress", "allow_timing_mismatch"):
            check_bool(getattr(self, name), f"SimSettings.{name}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable dict of the fields."""
        d = dataclasses.asdict(self)
        d["offset"], d["i0"] = list(self.offset), list(self.i0)
        d["seed"] = int(self.seed)
        return d
