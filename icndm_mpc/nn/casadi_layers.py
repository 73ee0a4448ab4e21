"""Torch layers to CasADi expressions, and the small CasADi algebra the models' forms share.

The models' CasADi forms (``casadi_normalized`` beside ``f_normalized`` in :mod:`icndm_mpc.nn`)
are written with these helpers, so that torch and CasADi forms sit side by side. torch is
imported only inside the functions that read torch modules.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from icndm_mpc._core.errors import ExportError, ShapeError

__all__ = ["Sym", "as_numpy64", "layer_to_casadi", "mlp_to_casadi", "row_major", "softplus",
           "spd_solve"]

Sym = Any  # casadi.SX or casadi.MX expression


def as_numpy64(t: Any) -> np.ndarray:
    """A torch tensor (parameter, buffer) as a float64 numpy array, detached."""
    return t.detach().cpu().double().numpy()


def softplus(p: Any) -> float:
    """``softplus`` of a scalar torch parameter, in float64."""
    return float(np.logaddexp(0.0, float(p.detach().double())))


def _linear(layer: Any, z: Sym, where: str) -> Sym:
    w = as_numpy64(layer.weight)
    if z.shape != (w.shape[1], 1):
        raise ShapeError(f"{where} (Linear): expected input ({w.shape[1]}, 1), got {z.shape}")
    out = ca.mtimes(ca.DM(w), z)
    if layer.bias is not None:
        out = out + ca.DM(as_numpy64(layer.bias).reshape(-1, 1))
    return out


def layer_to_casadi(layer: Any, z: Sym, where: str) -> Sym:
    """One torch layer (``Linear``, an activation or a ``Sequential`` of them) on a column.

    Raises
    ------
    ExportError
        On any other layer, naming it and ``where``.
    """
    from torch import nn  # torch only at export time

    if isinstance(layer, nn.Sequential):
        for j, sub in enumerate(layer):
            z = layer_to_casadi(sub, z, f"{where}.{j}")
        return z
    # exact class checks: a subclass may override forward
    kind = type(layer)
    if kind is nn.Linear:
        return _linear(layer, z, where)
    if kind is nn.Tanh:
        return ca.tanh(z)
    if kind is nn.Sigmoid:
        return 1.0 / (1.0 + ca.exp(-z))
    if kind is nn.SiLU:
        return z / (1.0 + ca.exp(-z))
    if kind is nn.ReLU:
        return ca.fmax(z, 0.0)
    if kind is nn.Identity:
        return z
    if kind is nn.Softplus:
        # torch: x where beta * x > threshold, else log1p(exp(beta * x)) / beta
        beta, threshold = float(layer.beta), float(layer.threshold)
        bz = beta * z
        return ca.if_else(bz > threshold, z, ca.log1p(ca.exp(bz)) / beta)
    raise ExportError(
        f"{where}: layer {kind.__name__} cannot be exported to CasADi; expected nn.Linear or one "
        "of the activations of icndm_mpc.nn.mlp.ACTIVATIONS (Tanh, SiLU, Softplus, ReLU, "
        "Sigmoid, Identity)"
    )


def mlp_to_casadi(seq: Any, z: Sym, name: str = "mlp") -> Sym:
    """Evaluate an ``nn.Sequential`` of ``Linear`` + activations on a CasADi column.

    Parameters
    ----------
    seq
        A torch ``nn.Sequential`` as built by :func:`icndm_mpc.nn.mlp.mlp` (nested
        ``Sequential`` allowed). Weights are copied as float64 constant matrices.
    z
        Input column (n_in, 1), ``casadi.SX`` or ``casadi.MX``.
    name
        Name of the network in error messages.

    Returns
    -------
    casadi.SX or casadi.MX
        Output column (n_out, 1), same symbolic type as ``z``.

    Raises
    ------
    ExportError
        On a layer other than ``Linear`` and the activations in ``ACTIVATIONS``, naming it.
    ShapeError
        If ``z`` does not fit the first layer.
    """
    from torch import nn

    if not isinstance(seq, nn.Module):
        raise ExportError(f"{name}: expected a torch nn.Module, got {type(seq).__name__}")
    return layer_to_casadi(seq, z, name)


def row_major(vec: Sym, rows: int, cols: int) -> Sym:
    """torch's ``reshape(rows, cols)`` of a column (CasADi reshapes column-major)."""
    return ca.reshape(vec, cols, rows).T


def spd_solve(a: Sym, b: Sym) -> Sym:
    """``a^-1 b`` for a symmetric positive definite ``a`` by an unrolled Cholesky factorisation.

    Plain arithmetic, so the graph expands to SX and generates C (CasADi's linear-solver nodes
    allow one or the other); no pivoting is needed for an SPD matrix.
    """
    n = a.shape[0]
    low = [[None] * n for _ in range(n)]
    for i in range(n):
        for j in range(i + 1):
            acc = a[i, j] - sum((low[i][k] * low[j][k] for k in range(j)), 0)
            low[i][j] = ca.sqrt(acc) if i == j else acc / low[j][j]
    y = []
    for i in range(n):
        y.append((b[i] - sum((low[i][k] * y[k] for k in range(i)), 0)) / low[i][i])
    x = [None] * n
    for i in reversed(range(n)):
        x[i] = (y[i] - sum((low[k][i] * x[k] for k in range(i + 1, n)), 0)) / low[i][i]
    return ca.vertcat(*x)
