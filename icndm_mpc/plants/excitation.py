"""The default dataset excitation of a plant: initial states uniform in a box, inputs a
multi-sine plus an APRBS (:class:`Excitation`, :func:`multisine_aprbs`)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from icndm_mpc._core.errors import ConfigError
from icndm_mpc._core.validate import as_array, positive
from icndm_mpc.plants import signals as sig

if TYPE_CHECKING:
    from icndm_mpc.plants.base import System

__all__ = ["Excitation", "multisine_aprbs"]


@dataclass(frozen=True)
class Excitation:
    """Initial-state box and input family of a simulated dataset.

    Each trajectory starts at ``x0 ~ U[x0_low, x0_high]`` (per state) and is driven by the
    sum of a multi-sine (peak ``ms_amplitude``, ``n_freq`` sines evenly spaced in
    ``[f_min, f_max]`` Hz, random phases) and an APRBS (levels ``U[-aprbs_level, aprbs_level]``,
    held ``min_hold .. max_hold`` samples), drawn independently per trajectory and channel; so
    ``|u| <= ms_amplitude + aprbs_level``.
    """

    x0_low: tuple[float, ...]
    x0_high: tuple[float, ...]
    ms_amplitude: float
    f_min: float
    f_max: float
    aprbs_level: float
    min_hold: int
    max_hold: int
    n_freq: int = 8

    def __post_init__(self) -> None:
        lo = as_array(self.x0_low, "x0_low", (None,))
        hi = as_array(self.x0_high, "x0_high", (lo.shape[0],))
        if np.any(lo > hi):
            raise ConfigError(f"x0_low: expected <= x0_high {hi.tolist()}, got {lo.tolist()}")
        object.__setattr__(self, "x0_low", tuple(lo.tolist()))
        object.__setattr__(self, "x0_high", tuple(hi.tolist()))
        for name in ("ms_amplitude", "aprbs_level"):
            object.__setattr__(self, name, positive(getattr(self, name), name, allow_zero=True))
        object.__setattr__(self, "f_min", positive(self.f_min, "f_min"))
        object.__setattr__(self, "f_max", positive(self.f_max, "f_max"))
        if self.f_max < self.f_min:
            raise ConfigError(f"f_max: expected >= f_min = {self.f_min:g}, got {self.f_max:g}")
        if not 1 <= int(self.min_hold) <= int(self.max_hold) or int(self.n_freq) < 1:
            raise ConfigError(
                f"min_hold, max_hold, n_freq: expected 1 <= min_hold <= max_hold and "
                f"n_freq >= 1, got {self.min_hold}, {self.max_hold}, {self.n_freq}"
            )


def multisine_aprbs(
    plant: System, exc: Excitation, n_trajectories: int, n_steps: int, seed: int, ts: float
) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
    """Simulate ``plant`` from random initial states under multi-sine + APRBS inputs.

    The multi-sine's ``f_max`` is capped at ``0.4 / ts`` (and ``f_min`` at ``f_max``). Draws,
    in order from ``numpy.random.default_rng(seed)``: all initial states, then per trajectory
    the multi-sine and the APRBS of every channel.

    Parameters
    ----------
    plant
        The plant (its ``simulate`` from ``t = 0``).
    exc
        The excitation.
    n_trajectories, n_steps
        N trajectories of T samples.
    seed
        Seed of every draw.
    ts
        Sample time in s.

    Returns
    -------
    tuple
        ``x`` (N, T + 1, n) (possibly non-finite for a diverging plant: the caller checks),
        ``u`` (N, T, m) and the ``generator`` metadata (``kind`` and the excitation's fields,
        with the frequencies used).
    """
    f_max = min(exc.f_max, 0.4 / ts)
    f_min = min(exc.f_min, f_max)
    rng = np.random.default_rng(seed)
    x0 = rng.uniform(exc.x0_low, exc.x0_high, size=(n_trajectories, plant.n_states))
    u = np.empty((n_trajectories, n_steps, plant.n_inputs))
    for i in range(n_trajectories):
        u[i] = sig.multisine(
            n_steps, ts, plant.n_inputs, rng, exc.ms_amplitude, f_min, f_max, exc.n_freq
        )
        u[i] += sig.aprbs(
            n_steps, plant.n_inputs, rng, -exc.aprbs_level, exc.aprbs_level, exc.min_hold,
            exc.max_hold,
        )
    with np.errstate(over="ignore", invalid="ignore"):
        x = plant.simulate(x0, u, ts)
    generator = {"kind": "multisine+aprbs", **dataclasses.asdict(exc), "f_min": f_min,
                 "f_max": f_max}
    generator["x0_low"], generator["x0_high"] = list(exc.x0_low), list(exc.x0_high)
    return x, u, generator
