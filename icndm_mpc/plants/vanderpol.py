"""Driven Van der Pol oscillator (limit cycle at zero input)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from icndm_mpc._core.errors import ConfigError
from icndm_mpc._core.validate import from_mapping
from icndm_mpc.plants.base import System
from icndm_mpc.plants.excitation import Excitation

__all__ = ["VanDerPolParams", "VanDerPol"]


@dataclass(frozen=True)
class VanDerPolParams:
    """Coefficient of ``x'' - mu (1 - x^2) x' + x = u``.

    Attributes
    ----------
    mu
        Nonlinear damping, ``>= 0`` (1/s; ``mu = 0`` is the harmonic oscillator). Nondimensional
        time scale: the linear natural frequency is 1 rad/s.
    """

    mu: float = 1.0

    def __post_init__(self) -> None:
        v = self.mu
        if isinstance(v, bool) or not isinstance(v, int | float | np.floating | np.integer):
            raise ConfigError(f"VanDerPol mu: expected a number, got {v!r}")
        if not np.isfinite(v) or v < 0:
            raise ConfigError(f"VanDerPol mu: expected a finite number >= 0, got {v!r}")
        object.__setattr__(self, "mu", float(v))


class VanDerPol(System):
    """Driven Van der Pol oscillator, states ``(x, v)``, input additive on the velocity equation.

    ``x' = v``, ``v' = mu (1 - x^2) v - x + u``. Nondimensional: states and input carry the
    unit ``"1"`` (time in s). At ``u = 0`` and ``mu > 0`` every trajectory except the origin
    converges to a limit cycle, which a contracting model cannot represent.

    Parameters
    ----------
    params
        Coefficients (default ``mu = 1``).
    **overrides
        ``mu=...``; unknown names raise :class:`~icndm_mpc._core.errors.ConfigError`.
    """

    name = "vanderpol"
    state_names = ("x", "v")
    state_units = ("1", "1/s")
    input_names = ("u",)
    input_units = ("1/s^2",)
    default_ts = 0.05
    default_substeps = 10
    # Limit cycle of amplitude 2 at mu = 1, period ~6.7 s.
    excitation = Excitation((-3.0, -3.0), (3.0, 3.0), 1.0, 0.01, 1.0, 1.0, 10, 60)

    def __init__(self, params: VanDerPolParams | None = None, **overrides: Any) -> None:
        base = VanDerPolParams() if params is None else params
        if not isinstance(base, VanDerPolParams):
            raise ConfigError(
                f"VanDerPol params: expected VanDerPolParams, got {type(base).__name__}"
            )
        self.p = from_mapping(
            VanDerPolParams, {**dataclasses.asdict(base), **overrides}, "vanderpol parameters"
        )

    def f(self, x: np.ndarray, u: np.ndarray, t: float = 0.0) -> np.ndarray:
        """Batched vector field, ``x`` (B, 2), ``u`` (B, 1) -> (B, 2)."""
        pos, vel = x[..., 0], x[..., 1]
        acc = self.p.mu * (1.0 - pos**2) * vel - pos + u[..., 0]
        return np.stack([vel, acc], axis=-1)

    def params(self) -> dict:
        """The coefficients (``VanDerPolParams`` fields) as a dict."""
        return dataclasses.asdict(self.p)
