"""Driven Duffing oscillator in two regimes: damped hardening spring and double-well chaos."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from icndm_mpc._core.errors import ConfigError
from icndm_mpc._core.validate import from_mapping, positive
from icndm_mpc.plants.base import System
from icndm_mpc.plants.excitation import Excitation

__all__ = ["DuffingParams", "Duffing", "DUFFING_REGIMES"]


@dataclass(frozen=True)
class DuffingParams:
    """Coefficients of ``x'' + delta x' + alpha x + beta x^3 = u + gamma cos(omega t)``.

    Unit mass (1 kg): ``x`` in m, ``u`` and the forcing in N, ``delta`` in 1/s, ``alpha`` in
    N/m per kg (1/s^2), ``beta`` in 1/(m^2 s^2), ``omega`` in rad/s.

    Attributes
    ----------
    delta
        Damping, ``>= 0``.
    alpha
        Linear stiffness (negative for the double well).
    beta
        Cubic stiffness (``> 0`` hardening).
    gamma
        Amplitude of the internal periodic forcing (0: none).
    omega
        Angular frequency of the forcing, ``> 0``.
    """

    delta: float = 0.5
    alpha: float = 1.0
    beta: float = 1.0
    gamma: float = 0.0
    omega: float = 1.0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, int | float | np.floating | np.integer):
                raise ConfigError(f"Duffing {f.name}: expected a number, got {v!r}")
            if not np.isfinite(v):
                raise ConfigError(f"Duffing {f.name}: expected a finite number, got {v!r}")
            object.__setattr__(self, f.name, float(v))
        positive(self.delta, "Duffing delta", allow_zero=True)
        positive(self.omega, "Duffing omega")


#: The documented regimes. ``hardening``: damped hardening spring, unforced, one stable
#: equilibrium at u = 0. ``chaotic``: the classic double-well (Ueda/Holmes) regime with internal
#: forcing ``0.5 cos(1.2 t)``, chaotic at u = 0.
DUFFING_REGIMES: dict[str, DuffingParams] = {
    "hardening": DuffingParams(delta=0.5, alpha=1.0, beta=1.0, gamma=0.0, omega=1.0),
    "chaotic": DuffingParams(delta=0.3, alpha=-1.0, beta=1.0, gamma=0.5, omega=1.2),
}


#: Dataset excitation per regime: the box covers the region the free plant visits, the
#: frequencies span its bandwidth.
DUFFING_EXCITATIONS: dict[str, Excitation] = {
    # Hardening spring: natural frequency 1 rad/s (0.16 Hz), stiffer at large |x|.
    "hardening": Excitation((-2.0, -2.0), (2.0, 2.0), 1.0, 0.01, 1.0, 1.0, 10, 60),
    # Double well: small input next to the 0.5 cos(1.2 t) forcing, so chaos is retained.
    "chaotic": Excitation((-1.5, -1.5), (1.5, 1.5), 0.3, 0.01, 1.0, 0.3, 10, 60),
}


class Duffing(System):
    """Driven Duffing oscillator, states ``(x, v)``, input the force ``u``.

    ``x' = v``, ``v' = -delta v - alpha x - beta x^3 + u + gamma cos(omega t)``.

    The forcing ``gamma cos(omega t)`` of the chaotic regime is a function of absolute time
    ``t``, not of the input: a model that sees only ``(x, u)`` cannot know it (it is a hidden,
    time-varying disturbance). Datasets record it in ``meta["forcing"]``; trajectories start at
    ``t = 0``, so all of them see the same forcing phase.

    Parameters
    ----------
    params
        Coefficients; default those of ``regime``.
    regime
        ``"hardening"`` (default, registered as ``"duffing"``) or ``"chaotic"``
        (``"duffing_chaotic"``).
    **overrides
        Individual coefficients replacing those of ``params`` / the regime
        (e.g. ``beta=0.0``); unknown names raise :class:`~icndm_mpc._core.errors.ConfigError`.
    """

    name = "duffing"
    state_names = ("x", "v")
    state_units = ("m", "m/s")
    input_names = ("u",)
    input_units = ("N",)
    default_ts = 0.05
    default_substeps = 10

    def __init__(
        self, params: DuffingParams | None = None, *, regime: str = "hardening", **overrides: Any
    ) -> None:
        if regime not in DUFFING_REGIMES:
            raise ConfigError(
                f"Duffing regime: expected one of {sorted(DUFFING_REGIMES)}, got {regime!r}"
            )
        base = DUFFING_REGIMES[regime] if params is None else params
        if not isinstance(base, DuffingParams):
            raise ConfigError(f"Duffing params: expected DuffingParams, got {type(base).__name__}")
        self.regime = regime
        self.excitation = DUFFING_EXCITATIONS[regime]
        self.p = from_mapping(
            DuffingParams, {**dataclasses.asdict(base), **overrides}, f"{self.name} parameters"
        )
        if regime != "hardening":
            self.name = f"duffing_{regime}"

    def forcing(self, t: float | np.ndarray) -> float | np.ndarray:
        """The internal forcing ``gamma cos(omega t)`` in N."""
        return self.p.gamma * np.cos(self.p.omega * t)

    def f(self, x: np.ndarray, u: np.ndarray, t: float = 0.0) -> np.ndarray:
        """Batched vector field, ``x`` (B, 2), ``u`` (B, 1) -> (B, 2)."""
        p = self.p
        pos, vel = x[..., 0], x[..., 1]
        acc = -p.delta * vel - p.alpha * pos - p.beta * pos**3 + u[..., 0]
        if p.gamma != 0.0:
            acc = acc + self.forcing(t)
        return np.stack([vel, acc], axis=-1)

    def params(self) -> dict:
        """The coefficients (``DuffingParams`` fields) as a dict."""
        return dataclasses.asdict(self.p)

    def dataset_meta(self, n_steps: int, ts: float) -> dict[str, Any]:
        """The internal forcing, where there is one (``meta["forcing"]``)."""
        if self.p.gamma == 0.0:
            return {}
        return {"forcing": {
            "expression": "gamma * cos(omega * t)",
            "gamma": self.p.gamma,
            "omega": self.p.omega,
            "t0": 0.0,
            "note": "time-varying forcing added to the input; not part of u",
        }}
