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
    """:func:`daqp_layout` and the index maps of the DAQP adapter as C arrays.

    With ``ms`` simple bounds first, ``H`` in DAQP's order is ``diag(h_s)`` and a coupled
    block ``H_u`` (``nu = nz - ms``): ``icr_dq_pdst[k]`` is where ``P``'s entry ``k`` goes
    (``>= 0``: ``H_u``'s upper triangle, row-major ``a nu + b``; ``< 0``: ``h_s[-1 - k]``).
    The general rows in DAQP's order as CSR: ``icr_dq_gptr`` (``nc - ms + 1``),
    ``icr_dq_gcol`` (DAQP's columns, ascending) and ``icr_dq_gax`` (the entry's index in
    ``A``'s CSC values); ``icr_dq_qrow``: the QP row of DAQP's row; ``icr_dq_bax[j]``: that
    of simple bound ``j``'s coefficient; ``icr_dq_gpair[g]``: for a general row of two entries,
    both on coupled columns, the index of its column pair (rows of one pair share R^-1's Gram
    matrix of those two rows), else -1.

    Raises
    ------
    ConfigError
        If ``P`` couples a simple-bound variable (:func:`daqp_layout` never makes one).
    """
    perm, rows, ms, _ = daqp_layout(qp)
    iperm = np.argsort(perm)
    nu = qp.n_z - ms

    def ints(values: Any) -> str:
        return c_array([int(v) for v in values]) if len(values) else "0"

    P = qp.P.tocsc()
    pdst = []
    for c in range(qp.n_z):
        for k in range(P.indptr[c], P.indptr[c + 1]):
            a, b = sorted((int(iperm[P.indices[k]]), int(iperm[c])))
            if a < ms and a != b:
                raise ConfigError(f"daqp layout: expected no coupling of simple-bound "
                                  f"variable {a}, got P entry ({a}, {b})")
            pdst.append(-1 - a if a < ms else (a - ms) * nu + (b - ms))
    A = qp.A.tocsc()
    entries: list[list[tuple[int, int]]] = [[] for _ in range(qp.n_con - ms)]
    bax = np.zeros(max(ms, 1), dtype=int)
    for c in range(qp.n_z):
        for k in range(A.indptr[c], A.indptr[c + 1]):
            d = int(rows[A.indices[k]])
            if d < ms:
                bax[d] = k
            else:
                entries[d - ms].append((int(iperm[c]), k))
    gptr = np.cumsum([0] + [len(e) for e in entries])
    flat = [e for row in entries for e in sorted(row)]
    pairs: dict[tuple[int, int], int] = {}
    gpair = [pairs.setdefault((row[0][0], row[1][0]), len(pairs))
             if len(row) == 2 and min(c for c, _ in row) >= ms else -1
             for row in (sorted(r) for r in entries)]
    return (f"\nconst int icr_dq_perm[ICR_NZ] = {{\n    {ints(perm)}\n}};\n"
            f"const int icr_dq_row[ICR_NCON] = {{\n    {ints(rows)}\n}};\n"
            f"const int icr_dq_qrow[ICR_NCON] = {{\n    {ints(np.argsort(rows))}\n}};\n"
            f"const int icr_dq_pdst[{max(len(pdst), 1)}] = {{\n    {ints(pdst)}\n}};\n"
            f"const int icr_dq_gptr[{len(gptr)}] = {{\n    {ints(gptr)}\n}};\n"
            f"const int icr_dq_gcol[{max(len(flat), 1)}] = {{\n    "
            f"{ints([c for c, _ in flat])}\n}};\n"
            f"const int icr_dq_gax[{max(len(flat), 1)}] = {{\n    "
            f"{ints([k for _, k in flat])}\n}};\n"
            f"const int icr_dq_bax[{len(bax)}] = {{\n    {ints(bax)}\n}};\n"
            f"const int icr_dq_gpair[{max(len(gpair), 1)}] = {{\n    {ints(gpair)}\n}};\n")
