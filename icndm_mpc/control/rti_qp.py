"""The tracking OCP linearised along a trajectory, as a sparse QP with a fixed pattern.

Built once per :class:`~icndm_mpc.control.rti.RTIController`, in steps:

1. :func:`constraint_pattern`: the rows of ``A`` over ``z = [U, X, S]`` (dynamics, voltage
   polygon, linearised current limit, slack ``>= 0``) with the entries the linearisation fills;
2. :func:`csc_layout`: OSQP's CSC order of those entries;
3. :func:`assembly_function`: one CasADi Function mapping the trajectory and the parameters to
   ``Ax``, the dynamics offsets, the current-limit bounds and ``q`` (ONE batched ``FJ.map(K)``);
4. :func:`ruiz`: a static equilibration at a cold linearisation, folded into
   :func:`scaled_qp_function`;
5. :func:`qpdata_function`: the per-sample entry point, warm start and scaled QP data in one call.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca
import numpy as np
import scipy.sparse as sp

from icndm_mpc.control.ocp import TrackingOCP
from icndm_mpc.errors import ShapeError

__all__ = ["ConstraintPattern", "QPExpressions", "CSCLayout", "constraint_pattern", "csc_layout",
           "linearization_points", "assembly_function", "ruiz", "scaled_qp_function",
           "qpdata_function", "QP_INFINITY", "QP_INPUTS"]

#: OSQP's infinity.
QP_INFINITY = 1e30
#: Inputs of the assembly Functions, in order.
QP_INPUTS = ("x0", "xtraj", "ubar", "w", "d", "ref", "u_prev")


@dataclass
class ConstraintPattern:
    """Entries of the constraint matrix in insertion order (``rows``, ``cols``, ``base``).

    ``dyn_a`` ``(entry, k, i, j)``: ``-A_k[i, j]``; ``dyn_b`` ``(entry, k, i, j)``:
    ``-B_k[i, j] u_max / i_max``; ``cur`` ``(entry, k, i)``: ``2 xbar_k[i] / i_max``.
    Row blocks: dynamics (nx N), polygon (sides/2 N), current (N), slack (N).
    """

    rows: list[int] = field(default_factory=list)
    cols: list[int] = field(default_factory=list)
    base: list[float] = field(default_factory=list)
    dyn_a: list[tuple[int, int, int, int]] = field(default_factory=list)
    dyn_b: list[tuple[int, int, int, int]] = field(default_factory=list)
    cur: list[tuple[int, int, int]] = field(default_factory=list)
    n_rows: int = 0
    n_facets: int = 0  # polygon rows per step (sides / 2)

    def add(self, r: int, c: int, v: float) -> int:
        """Append one entry; return its number."""
        self.rows.append(r)
        self.cols.append(c)
        self.base.append(v)
        return len(self.base) - 1


@dataclass(frozen=True)
class QPExpressions:
    """Symbolic unscaled QP data over the :data:`QP_INPUTS` symbols ``inputs``."""

    inputs: list
    ax: ca.MX
    c_dyn: ca.MX
    cur_up: ca.MX
    q: ca.MX

    def function(self) -> ca.Function:
        """``qp_raw(*QP_INPUTS) -> (Ax, c_dyn, cur_up, q)``."""
        return ca.Function("qp_raw", self.inputs, [self.ax, self.c_dyn, self.cur_up, self.q])


def constraint_pattern(ocp: TrackingOCP, polygon_sides: int) -> ConstraintPattern:
    """Every structurally non-zero entry of ``A`` (constant ones with their values)."""
    N, nx, nu = ocp.horizon, ocp.n_states, ocp.n_inputs
    iU, iX, iS = ocp.iU, ocp.iX, ocp.iS
    pat = ConstraintPattern()
    add = pat.add
    r = 0
    for k in range(N):
        for i in range(nx):
            add(r + i, iX(k + 1, i), 1.0)
            if k > 0:
                for j in range(nx):
                    pat.dyn_a.append((add(r + i, iX(k, j), 0.0), k, i, j))
            for j in range(nu):
                pat.dyn_b.append((add(r + i, iU(k, j), 0.0), k, i, j))
        r += nx
    normals, _ = ocp.polygon(polygon_sides)
    M = pat.n_facets = normals.shape[0]
    for k in range(N):
        for j in range(M):
            for c in range(nu):
                add(r, iU(k, c), float(normals[j, c]))
            r += 1
    for k in range(1, N + 1):
        for i in range(nx):
            pat.cur.append((add(r, iX(k, i), 0.0), k, i))
        add(r, iS(k), -1.0)
        r += 1
    for k in range(1, N + 1):
        add(r, iS(k), 1.0)
        r += 1
    pat.n_rows = r
    return pat


@dataclass(frozen=True)
class CSCLayout:
    """``A``'s sparsity in CSC order: ``pos[entry]`` is the CSC position of an entry."""

    indices: np.ndarray
    indptr: np.ndarray
    order: np.ndarray  # order[p] = entry stored at CSC position p
    pos: np.ndarray
    shape: tuple[int, int]

    def matrix(self, data: np.ndarray) -> sp.csc_matrix:
        """The CSC matrix with ``data`` in this layout's order."""
        return sp.csc_matrix((data, self.indices, self.indptr), shape=self.shape)


def csc_layout(pat: ConstraintPattern, n_z: int) -> CSCLayout:
    """The CSC order of the pattern's entries (duplicates are an internal error)."""
    # data = entry number + 1 so that no entry is dropped as 0.
    A = sp.coo_matrix(
        (np.arange(1, len(pat.base) + 1, dtype=float), (pat.rows, pat.cols)),
        shape=(pat.n_rows, n_z),
    ).tocsc()
    A.sort_indices()
    order = A.data.astype(np.int64) - 1
    if order.size != len(pat.base):
        raise ShapeError("RTI: duplicate constraint entries (internal pattern error)")
    pos = np.empty_like(order)
    pos[order] = np.arange(order.size)
    return CSCLayout(A.indices, A.indptr, order, pos, (pat.n_rows, n_z))


def linearization_points(N: int, K: int) -> tuple[list[int], np.ndarray]:
    """``(idx, pt)``: the K steps linearised, and per step the last point at or before it."""
    idx = [(p * N) // K for p in range(K)]
    pt = np.array([max(p for p in range(K) if idx[p] <= k) for k in range(N)])
    return idx, pt


def _selectors(
    ocp: TrackingOCP, pat: ConstraintPattern, lay: CSCLayout, pt: np.ndarray, K: int, m_in: int
) -> tuple[ca.DM, ca.DM, ca.DM]:
    """Sparse maps from the column-major Jacobian/trajectory buffers to CSC positions."""
    nx, N = ocp.n_states, ocp.horizon
    nnz = lay.order.size

    def selector(entries: list, src: np.ndarray, n_src: int, gain: float) -> ca.DM:
        e = np.array([t[0] for t in entries], dtype=np.int64)
        return ca.DM(sp.csc_matrix((np.full(e.size, gain), (lay.pos[e], src)),
                                   shape=(nnz, n_src)))

    da = np.array(pat.dyn_a, dtype=np.int64)
    db = np.array(pat.dyn_b, dtype=np.int64)
    dc = np.array(pat.cur, dtype=np.int64)
    # Sources in column-major buffers: A (nx, nx K), B (nx, m K), xtraj (nx, N).
    Sa = selector(pat.dyn_a, (pt[da[:, 1]] * nx + da[:, 3]) * nx + da[:, 2], nx * nx * K, -1.0)
    Sb = selector(pat.dyn_b, (pt[db[:, 1]] * m_in + db[:, 3]) * nx + db[:, 2], nx * m_in * K,
                  -ocp.u_max / ocp.i_max)
    Sc = selector(pat.cur, (dc[:, 1] - 1) * nx + dc[:, 2], nx * N, 2.0 / ocp.i_max)
    return Sa, Sb, Sc


def assembly_function(
    ocp: TrackingOCP, pat: ConstraintPattern, lay: CSCLayout, fj: ca.Function, K: int,
    m_in: int, q_terms: tuple[np.ndarray, np.ndarray, np.ndarray],
) -> QPExpressions:
    """The unscaled QP data ``(Ax, c_dyn, cur_up, q)`` of ``(x0, xtraj, ubar, w, d, ref, u_prev)``.

    One batched ``fj.map(K)`` at the K linearisation points of the trajectory
    ``xbar = [x0, xtraj[:, :N-1]]``, ``ubar``; ``Ax`` in CSC order, ``c_dyn`` the scaled
    dynamics offsets, ``cur_up`` the current rows' upper bounds, ``q`` the cost gradient.
    """
    N, nx, nu, ne, im = ocp.horizon, ocp.n_states, ocp.n_inputs, ocp.n_exogenous, ocp.i_max
    idx, pt = linearization_points(N, K)
    Sa, Sb, Sc = _selectors(ocp, pat, lay, pt, K, m_in)
    base_csc = np.asarray(pat.base)[lay.order]
    FJm = fj.map(K)
    x0 = ca.MX.sym("x0", nx)
    xt = ca.MX.sym("xtraj", nx, N)
    ub = ca.MX.sym("ubar", nu, N)
    w = ca.MX.sym("w", ne)
    d = ca.MX.sym("d", nx)
    ref = ca.MX.sym("ref", nx)
    up = ca.MX.sym("u_prev", nu)
    xbar = ca.horzcat(x0, xt[:, : N - 1])
    xl, ul = xbar[:, idx], ub[:, idx]
    Fb, Ab, Bb = FJm(xl, ca.vertcat(ul, ca.repmat(w, 1, K)))
    ax = ca.DM(base_csc) + ca.mtimes(Sa, ca.vec(Ab)) + ca.mtimes(Sb, ca.vec(Bb)) \
        + ca.mtimes(Sc, ca.vec(xt))
    cs = []
    for k in range(N):
        # x_{k+1} = Fb_p + A_p (x_k - xl_p) + B_p (u_k - ul_p) + d, p = pt[k]; the
        # x_0 = x0 term is a constant, x_k (k >= 1) a variable.
        p = int(pt[k])
        Ap = Ab[:, p * nx : (p + 1) * nx]
        Bp = Bb[:, p * m_in : p * m_in + nu]
        ck = Fb[:, p] + d - ca.mtimes(Ap, xl[:, p]) - ca.mtimes(Bp, ul[:, p])
        if k == 0:
            ck = ck + ca.mtimes(Ap, x0)
        cs.append(ck / im)
    c_dyn = ca.vertcat(*cs)
    cur_up = 1.0 + ca.sum1((xt / im) ** 2).T
    q0, Qr, Qu = q_terms
    q_expr = ca.DM(q0) + ca.mtimes(ca.DM(Qr), ref) + ca.mtimes(ca.DM(Qu), up)
    return QPExpressions([x0, xt, ub, w, d, ref, up], ax, c_dyn, cur_up, q_expr)


def scaled_qp_function(
    ocp: TrackingOCP, pat: ConstraintPattern, raw: QPExpressions, scaling: tuple, sA: np.ndarray,
) -> ca.Function:
    """``qp_phys``: the QP of ``raw`` in the solver's scaled variables.

    ``scaling = (D, E, c)`` of :func:`ruiz`; ``sA`` the scale of each CSC entry of ``A``.
    Returns ``(Ax, l, u, q)`` with the polygon's and the slack's constant bounds.
    """
    Dz, Ec, cost = scaling
    N, nx, M = ocp.horizon, ocp.n_states, pat.n_facets
    _, h = ocp.polygon(2 * M)  # facets at cos(pi / sides) u_max
    big = QP_INFINITY
    sym, ax, c_dyn, cur_up, q_expr = raw.inputs, raw.ax, raw.c_dyn, raw.cur_up, raw.q
    Ed, Ep = Ec[: nx * N], Ec[nx * N : nx * N + N * M]
    Ei = Ec[nx * N + N * M : nx * N + N * M + N]
    l_expr = ca.vertcat(ca.DM(Ed) * c_dyn, ca.DM(np.full(N * M, -h) * Ep),
                        ca.DM(np.full(N, -big)), ca.DM(np.zeros(N)))
    u_expr = ca.vertcat(ca.DM(Ed) * c_dyn, ca.DM(np.full(N * M, h) * Ep),
                        ca.DM(Ei) * cur_up, ca.DM(np.full(N, big)))
    return ca.Function("qp_phys", sym, [ca.DM(sA) * ax, l_expr, u_expr,
                                        ca.DM(cost * Dz) * q_expr])


def _shift_matrix(blocks: list[tuple[int, int]], scale: np.ndarray) -> ca.DM:
    """Shift each (n, size) block one step (repeat the last), in variables scaled by ``scale``."""
    idx, off = [], 0
    for n, size in blocks:
        b = np.arange(off, off + n * size).reshape(n, size)
        idx.append(np.vstack([b[1:], b[-1:]]).ravel())
        off += n * size
    src = np.concatenate(idx)
    k = src.size
    return ca.DM(sp.csc_matrix((scale[src] / scale, (np.arange(k), src)), shape=(k, k)))


def qpdata_function(
    ocp: TrackingOCP, pat: ConstraintPattern, phys: ca.Function, Dz: np.ndarray, Ec: np.ndarray,
) -> ca.Function:
    """``qpdata(x0, z_prev, y_prev, w, d, ref, u_prev, mode) -> (Ax, l, u, q, z_ws, y_ws)``.

    ``mode`` 0: cold start (hold ``x0`` and ``u_prev``); 1: new sample, shift the previous
    scaled solution one step; 2: SQP iteration, linearise at ``z_prev`` as it is.
    """
    N, nx, nu, ne, M = ocp.horizon, ocp.n_states, ocp.n_inputs, ocp.n_exogenous, pat.n_facets
    nU, nX, nz, m = ocp.n_u, ocp.n_x, ocp.n_z, pat.n_rows
    um, im = ocp.u_max, ocp.i_max
    Tz = _shift_matrix(ocp.variable_blocks(), Dz)
    Ty = _shift_matrix([(N, nx), (N, M), (N, 1), (N, 1)], Ec)
    x0, w, d = ca.MX.sym("x0", nx), ca.MX.sym("w", ne), ca.MX.sym("d", nx)
    ref, up = ca.MX.sym("ref", nx), ca.MX.sym("u_prev", nu)
    zp = ca.MX.sym("z_prev", nz)
    yp = ca.MX.sym("y_prev", m)
    mode = ca.MX.sym("mode")
    z_cold = ca.vertcat(ca.repmat(up / um, N, 1), ca.repmat(x0 / im, N, 1),
                        ca.DM.zeros(N)) / ca.DM(Dz)
    z_lin = ca.if_else(mode == 0, z_cold, ca.if_else(mode == 1, ca.mtimes(Tz, zp), zp))
    y_ws = ca.if_else(mode == 1, ca.mtimes(Ty, yp),
                      ca.if_else(mode == 0, ca.DM.zeros(m), yp))
    zph = ca.DM(Dz) * z_lin
    ub_lin = ca.reshape(zph[:nU], nu, N) * um
    xt_lin = ca.reshape(zph[nU : nU + nX], nx, N) * im
    qp_out = phys(x0, xt_lin, ub_lin, w, d, ref, up)
    return ca.Function(
        "qpdata", [x0, zp, yp, w, d, ref, up, mode], [*qp_out, z_lin, y_ws],
        ["x0", "z_prev", "y_prev", "w", "d", "ref", "u_prev", "mode"],
        ["Ax", "l", "u", "q", "z_ws", "y_ws"],
    )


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
