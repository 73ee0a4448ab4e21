"""How the condensed QP goes to DAQP: its variable order, simple bounds and row order
(:func:`daqp_layout`), written as C arrays into ``icndm_rti_data.c`` (:func:`patterns`) for
the DAQP adapter (``templates/icndm_rti_daqp.c``)."""

from __future__ import annotations

from typing import Any

import numpy as np

from icndm_mpc._core.errors import ConfigError
from icndm_mpc.control.qp import QPForm

__all__ = ["c_array", "daqp_layout", "patterns"]


def c_array(values: Any) -> str:
    """Numbers as the body of a C array initialiser, four a line (17 significant digits)."""
    return ",\n    ".join(", ".join(f"{v:.17g}" for v in values[i : i + 4])
                          for i in range(0, len(values), 4))


def daqp_layout(qp: QPForm) -> tuple[np.ndarray, np.ndarray, int, np.ndarray]:
    """How the QP goes to DAQP: ``(perm, rows, ms, reach)``.

    A row with one structurally non-zero entry, on a variable whose Hessian column has only
    its diagonal (the slacks' ``s >= 0`` of the condensed form), becomes one of DAQP's simple
    bounds: in DAQP's variables ``t = R z`` (``H = R'R``) it stays a bound on one ``t``, which
    DAQP's active-set updates treat at no cost. Those variables come first.

    The general rows are ordered by their first non-zero column in DAQP's variables: ``R^-1``
    is upper triangular, so row ``r`` of ``A R^-1`` is zero left of that column, and column
    ``j`` of ``A R^-1`` touches only the rows that start at or before ``j``, a prefix (the
    polygon rows of late stages start late: about half of ``A R^-1`` is structurally zero).

    Returns
    -------
    perm
        ``perm[j]``: the QP variable that is DAQP's ``j`` (bound variables first).
    rows
        ``rows[r]``: DAQP's index of QP row ``r`` (``< ms``: the simple bound of DAQP's
        variable ``rows[r]``, else the general row ``rows[r] - ms``).
    ms
        The number of simple bounds.
    reach
        ``reach[j]``: the general rows that start at or before DAQP's column ``j`` (the
        first ``reach[j]`` of them).
    """
    if not qp.p_varies:
        raise ConfigError("qp_solver = 'daqp': expected the condensed form")
    P = (qp.P + qp.P.T).tocsc()
    A = qp.A.tocsr()
    bound_cols: list[int] = []
    bound_row: dict[int, int] = {}
    for r in range(A.shape[0]):
        cols = A.indices[A.indptr[r] : A.indptr[r + 1]]
        if len(cols) != 1:
            continue
        c = int(cols[0])
        if c in bound_row or set(P.indices[P.indptr[c] : P.indptr[c + 1]].tolist()) != {c}:
            continue
        bound_row[c] = r
        bound_cols.append(c)
    perm = np.array(bound_cols + [c for c in range(qp.n_z) if c not in bound_row], dtype=int)
    iperm = np.empty_like(perm)
    iperm[perm] = np.arange(qp.n_z)
    rows = np.empty(qp.n_con, dtype=int)
    general: list[tuple[int, int]] = []  # (first DAQP column, QP row)
    for r in range(qp.n_con):
        cols = A.indices[A.indptr[r] : A.indptr[r + 1]]
        if len(cols) == 1 and bound_row.get(int(cols[0])) == r:
            rows[r] = bound_cols.index(int(cols[0]))
        else:
            general.append((int(iperm[cols].min()) if len(cols) else qp.n_z, r))
    general.sort()  # stable in the QP's row order within one start
    ms = len(bound_cols)
    for g, (_, r) in enumerate(general):
        rows[r] = ms + g
    starts = np.array([s for s, _ in general], dtype=int)
    reach = np.searchsorted(starts, np.arange(qp.n_z), side="right")
    return perm, rows, ms, reach


def patterns(qp: QPForm) -> str:
    """The CSC patterns of ``P`` and ``A`` and :func:`daqp_layout` as C arrays."""
    perm, rows, ms, reach = daqp_layout(qp)
    iperm = np.argsort(perm)

    def ints(values: Any) -> str:
        return c_array([int(v) for v in values])

    out = "".join(
        f"\nconst int icr_{m}_colptr[ICR_NZ + 1] = {{\n    {ints(M.indptr)}\n}};\n"
        f"const int icr_{m}_rowind[{len(M.indices)}] = {{\n    {ints(M.indices)}\n}};\n"
        for m, M in (("P", qp.P), ("A", qp.A)))
    return out + (f"\nconst int icr_dq_ms = {ms};\n"
                  f"const int icr_dq_perm[ICR_NZ] = {{\n    {ints(perm)}\n}};\n"
                  f"const int icr_dq_iperm[ICR_NZ] = {{\n    {ints(iperm)}\n}};\n"
                  f"const int icr_dq_row[ICR_NCON] = {{\n    {ints(rows)}\n}};\n"
                  f"const int icr_dq_reach[ICR_NZ] = {{\n    {ints(reach)}\n}};\n")
