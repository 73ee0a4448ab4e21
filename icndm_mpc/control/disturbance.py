"""Offset-free tracking: the additive output-disturbance estimate shared by every MPC variant.

The estimate is the low-pass filtered one-step prediction error,
``d_k = (1 - a) d_{k-1} + a (y_k - F(y_{k-1}, u_{k-1}))``, where ``F`` is the prediction model's
discrete step (without the disturbance) and ``u_{k-1}`` the input that acted on
``[t_{k-1}, t_k)``: by default the command as the controller issued it (so ``d`` also absorbs a
steady inverter error, e.g. a scaled or rotated voltage, which the controller's predictions of
its own commands then include), or, with ``estimator_voltage = "applied"``, the voltage the plant
reports (``SampleContext.applied``: ``d`` is then the model error alone, and a steady inverter
error leaves an offset; measured in ``tests/test_mpc_context.py``). Measurements that the
plausibility screen rejects (:mod:`icndm_mpc.control.plausibility`) are not folded in.
The controllers hold ``d_k`` constant over the horizon and add it to every
predicted step, ``x_{j+1} = F(x_j, u_j) + d_k``. At a steady state ``y = F(y, u) + d``, so the
model with the estimate has its equilibrium at the measured current and the optimiser drives
the *measured* current to the reference: no offset, whatever the (constant) model error.
"""

from __future__ import annotations

import math

import numpy as np

from icndm_mpc._core.errors import ConfigError
from icndm_mpc._core.validate import as_array, positive

__all__ = ["DisturbanceEstimator"]


def _ok(v: object, n: int) -> bool:
    """Fast path of the checks for float64 vectors of the right size (hot loop)."""
    return (
        type(v) is np.ndarray
        and v.shape == (n,)
        and v.dtype == np.float64
        and all(map(math.isfinite, v.tolist()))
    )


class DisturbanceEstimator:
    """Filtered one-step prediction error, held over the horizon as an additive term.

    Parameters
    ----------
    n_states
        Number of predicted states (PMSM: 2).
    gain
        Filter constant ``a`` in (0, 1]: the weight of the newest prediction error
        (1: no filtering; small: slow, noise-robust). The filter's time constant is about
        ``ts / a`` for small ``a``.
    enabled
        When false the estimate stays zero (the model is used as it is), so that reports can
        show model quality without the estimator.
    """

    def __init__(self, n_states: int, gain: float, enabled: bool = True) -> None:
        if not isinstance(n_states, int) or n_states < 1:
            raise ConfigError(f"n_states: expected an int >= 1, got {n_states!r}")
        gain = positive(gain, "disturbance gain")
        if gain > 1.0:
            raise ConfigError(f"disturbance gain: expected a value in (0, 1], got {gain!r}")
        self.n_states = n_states
        self.gain = gain
        self.enabled = bool(enabled)
        self._d = np.zeros(n_states)

    @property
    def value(self) -> np.ndarray:
        """The current estimate, shape (n_states,), zeros when disabled (a copy)."""
        return self._d.copy()

    def reset(self) -> None:
        """Forget the estimate."""
        self._d = np.zeros(self.n_states)

    def restart(self, value: np.ndarray) -> None:
        """Restart the estimate from ``value`` (shape (n_states,), finite; ignored when
        disabled)."""
        if self.enabled:
            self._d = as_array(value, "disturbance", (self.n_states,)).copy()

    def update(self, measured: np.ndarray, predicted: np.ndarray) -> np.ndarray:
        """Fold in one prediction error and return the new estimate.

        Parameters
        ----------
        measured
            The measurement ``y_k``, shape (n_states,).
        predicted
            The model's prediction of it from the previous measurement and the input applied
            in between, *without* the disturbance, shape (n_states,).

        Returns
        -------
        numpy.ndarray
            The updated estimate (a copy), shape (n_states,).
        """
        if not self.enabled:
            return self._d.copy()
        n = self.n_states
        y = measured if _ok(measured, n) else as_array(measured, "measured", (n,))
        p = predicted if _ok(predicted, n) else as_array(predicted, "predicted", (n,))
        self._d += self.gain * (y - p - self._d)  # = (1 - a) d + a (y - p)
        return self._d.copy()
