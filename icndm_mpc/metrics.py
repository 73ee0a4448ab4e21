"""Error and timing metrics: rollout MSE on normalised states, tracking and timing statistics."""

from __future__ import annotations

import numpy as np

from icndm_mpc._validate import as_array
from icndm_mpc.errors import ShapeError

__all__ = ["normalized_mse"]


def normalized_mse(
    pred: np.ndarray, true: np.ndarray, x_mean: np.ndarray, x_std: np.ndarray
) -> float:
    """Mean squared error on states normalised by the training set's mean and std.

    Parameters
    ----------
    pred, true
        Arrays of the same shape ``(..., n)`` in physical units.
    x_mean, x_std
        Training-set statistics, shape (n,).

    Returns
    -------
    float
        ``mean(((pred - true) / x_std) ** 2)`` (the mean cancels; it is taken for symmetry
        with the normalisation of the models and checked for shape).
    """
    pred = as_array(pred, "pred", finite=False)
    true = as_array(true, "true")
    if pred.shape != true.shape:
        raise ShapeError(f"pred: expected shape {true.shape} (as true), got {pred.shape}")
    n = true.shape[-1]
    x_mean = as_array(x_mean, "x_mean", (n,))
    x_std = as_array(x_std, "x_std", (n,))
    err = ((pred - x_mean) - (true - x_mean)) / x_std
    return float(np.mean(err**2))
