"""The static scaling of the RTI's QP: Ruiz equilibration of the KKT matrix, as OSQP does it.

Computed once per controller, at a cold linearisation, by :func:`~icndm_mpc.control.qp.build_qp`
(a solver's own scaling would be recomputed at every matrix update). The iteration follows
OSQP's ``scaling`` routine (Stellato et al., OSQP: an operator splitting solver for quadratic
programs): column and row norms of ``[P A'; A 0]`` and a cost scaling, clipped to
``[1e-4, 1e4]``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse as sp

__all__ = ["ruiz", "csc_keys", "csc_matrix_of"]


def ruiz(
    P: sp.csc_matrix, q: np.ndarray, A: sp.csc_matrix, iters: int = 15
) -> tuple[np.ndarray, np.ndarray, float]:
    """Ruiz equilibration of the KKT matrix ``[P A'; A 0]`` and cost scaling (as OSQP does).

    Returns ``(D, E, c)``: the scaled problem has ``c D P D``, ``c D q``, ``E A D``, ``E l``,
    ``E u``; its solution maps back as ``x = D x'``, ``y = E y' / c``.
    """
    D, E, c = np.ones(P.shape[0]), np.ones(A.shape[0]), 1.0
    Pa, Aa = abs(P).tocsc(), abs(A).tocsc()

    def clip(v: np.ndarray) -> np.ndarray:
        v = np.where(v < 1e-4, 1.0, v)  # empty rows/columns stay unscaled
        return np.minimum(v, 1e4)

    for _ in range(iters):
        Ps = sp.diags(D) @ Pa @ sp.diags(D)
        As = sp.diags(E) @ Aa @ sp.diags(D)
        col = np.maximum(np.asarray(Ps.max(axis=0).todense()).ravel(),
                         np.asarray(As.max(axis=0).todense()).ravel())
        row = np.asarray(As.max(axis=1).todense()).ravel()
        D = D / np.sqrt(clip(col))
        E = E / np.sqrt(clip(row))
        Ps = sp.diags(D) @ Pa @ sp.diags(D)
        mean_col = float(np.mean(np.asarray(Ps.max(axis=0).todense()).ravel())) * c
        qn = float(np.max(np.abs(D * q))) * c
        gamma = 1.0 / max(min(max(mean_col, qn), 1e4), 1e-4)
        c *= gamma
    return D, E, c


def csc_keys(entries: dict[tuple[int, int], Any]) -> list[tuple[int, int]]:
    """The ``(row, col)`` keys in CSC order (by column, then row)."""
    return sorted(entries, key=lambda rc: (rc[1], rc[0]))


def csc_matrix_of(keys: list[tuple[int, int]], values: np.ndarray, shape: tuple[int, int]
         ) -> sp.csc_matrix:
    """A CSC matrix with exactly the entries ``keys`` (explicit zeros kept), sorted."""
    rows = np.array([k[0] for k in keys])
    cols = np.array([k[1] for k in keys])
    indptr = np.searchsorted(cols, np.arange(shape[1] + 1))
    return sp.csc_matrix((np.asarray(values, dtype=float), rows, indptr), shape=shape)
