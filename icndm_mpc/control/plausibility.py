"""Implausible current measurements: samples no voltage in the circle could have produced.

A current sensor glitch (a single-sample spike of a few times the rated current) fed to an MPC
moves its initial state and, through the disturbance estimator, its model offset for many
samples. The test here flags such a sample from the prediction model itself, so it works for
any motor:

* the model's *per-volt reach* ``rho`` (A/V) is the largest one-step current change per volt
  of input difference, ``|F(x, v) - F(x, -v)| / (2 |v|)``, over a grid of states in the
  current disc ``|x| <= i_max`` and voltages on the circle ``|v| = u_max`` (16 directions), at
  zero speed: computed once, at construction (:func:`per_volt_reach`);
* a measurement ``y_k`` is *implausible* when it lies farther than
  ``R = factor * rho * (u_max + |u_a|) + margin * i_max`` from the one-step prediction
  ``p = F(x_{k-1}, u_a) + d`` (``u_a`` the voltage assumed to have acted on ``[t_{k-1}, t_k)``,
  ``d`` the disturbance estimate of the last sample): every voltage ``v`` of the circle gives
  ``|F(x, v) - F(x, u_a)| <= rho |v - u_a| <= rho (u_max + |u_a|)``. ``factor >= 1`` covers a
  plant whose inductance is below the model's (2: down to half of it), ``margin`` (per unit of
  ``i_max``) the sensor noise and the model error;
* or when ``|y_k|`` exceeds ``sensor_range * i_max`` (``sensor_range > 0``).

:class:`~icndm_mpc.control.mpc_base.MPCBase` then replaces the sample by ``p`` (it
predicts through it; at the first sample, with nothing to predict from, by zero current),
leaves the disturbance estimate alone, counts it (``Action.info``) and raises a
:class:`~icndm_mpc._core.errors.SolverError` on the ``max_implausible``-th in a row.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

__all__ = ["PlausibilityCheck", "per_volt_reach"]

#: Voltage directions of the reach computation.
_DIRECTIONS = 16
#: States per axis of the reach grid over ``[-i_max, i_max]^2`` (points outside the disc dropped).
_GRID = 9


def _state_grid(n: int, i_max: float) -> np.ndarray:
    """States (n, K) of the reach: a grid in the ball ``|x| <= i_max`` (its axes for n > 3)."""
    g = np.linspace(-i_max, i_max, _GRID)
    if n <= 3:
        grid = np.stack(np.meshgrid(*([g] * n), indexing="ij")).reshape(n, -1)
        return grid[:, np.sum(grid**2, axis=0) <= i_max**2 * (1 + 1e-12)]
    return np.hstack([np.zeros((n, 1)), *(np.outer(np.eye(n)[i], g) for i in range(n))])


def per_volt_reach(F: Any, n_states: int, n_inputs: int, n_exogenous: int, u_max: float,
                   i_max: float) -> float:
    """The model's largest one-step current change per volt (A/V), see the module docstring.

    Parameters
    ----------
    F
        The discrete step ``F(x, u) -> x_next`` (a CasADi Function, ``u = [v, w]``).
    n_states, n_inputs, n_exogenous
        Sizes of ``x``, of the manipulated inputs ``v`` and of the exogenous inputs ``w``.
    u_max, i_max
        Voltage-circle radius (V) and current limit (A): the grid of the secants.

    Returns
    -------
    float
        ``max |F(x, v) - F(x, -v)| / (2 u_max)`` over the grid (finite, > 0 for a model that
        the inputs move).
    """
    xs = _state_grid(n_states, i_max)
    ang = 2 * np.pi * np.arange(_DIRECTIONS) / _DIRECTIONS
    dirs = np.zeros((n_inputs, _DIRECTIONS))
    dirs[0] = np.cos(ang)
    if n_inputs > 1:
        dirs[1] = np.sin(ang)
    X = np.repeat(xs, _DIRECTIONS, axis=1)
    V = np.tile(dirs, (1, xs.shape[1])) * u_max
    W = np.zeros((n_exogenous, X.shape[1]))
    Fm = F.map(X.shape[1])
    plus = np.asarray(Fm(X, ca.DM(np.vstack([V, W]))))
    minus = np.asarray(Fm(X, ca.DM(np.vstack([-V, W]))))
    return float(np.max(np.linalg.norm(plus - minus, axis=0)) / (2.0 * u_max))


@dataclass(frozen=True)
class PlausibilityCheck:
    """The implausibility test of one controller (module docstring).

    Attributes
    ----------
    reach
        Per-volt reach ``rho`` of the model (A/V).
    factor
        Inflation ``>= 1`` of the reachable set.
    margin
        Noise and model-error margin in A.
    sensor_range
        Largest plausible ``|y|`` in A (``inf``: no range check).
    """

    reach: float
    factor: float
    margin: float
    sensor_range: float

    def radius(self, u_max: float, u_assumed: np.ndarray) -> float:
        """``R``: the largest plausible distance (A) from the one-step prediction."""
        return (self.factor * self.reach * (u_max + math.sqrt(float(u_assumed @ u_assumed)))
                + self.margin)

    def implausible(self, y: np.ndarray, predicted: np.ndarray | None, u_max: float,
                    u_assumed: np.ndarray) -> bool:
        """Whether ``y`` is out of the sensor range or out of reach of ``predicted``.

        ``predicted`` is ``None`` at the first sample (only the range is checked).
        """
        if float(y @ y) > self.sensor_range**2:
            return True
        if predicted is None:
            return False
        e = y - predicted
        return float(e @ e) > self.radius(u_max, u_assumed) ** 2
