"""The RTI's QP, per sample, as one CasADi Function: the one builder of every RTI (two forms).

The Python RTI (:mod:`~icndm_mpc.control.rti`, the readable reference: it hands the sparse
form to OSQP) and the compiled controller (:mod:`~icndm_mpc.control.compiled`, either form,
OSQP's or DAQP's C) both call :func:`build_qp`; a constraint row is added here, once. The
problem is :class:`~icndm_mpc.control.ocp.TrackingOCP` linearised along the shifted previous
solution, the voltage circle as the inscribed polygon, the soft current limit linearised at
the same trajectory, a static Ruiz scaling (:func:`ruiz`) computed once at a cold
linearisation (``x = u = w = 0``). The polygon's facets scale with ``rho``, this sample's
limit over the nominal ``u_max``. For the SQP of :mod:`~icndm_mpc.control.compiled.sqp`
(``circle = "linearized"``, condensed form only) the circle is instead linearised at the
iterate, ``2 ub.u <= rho^2 + |ub|^2`` (one row per step, after the slack rows), the polygon is
circumscribed (a bound on the step, not the constraint), and the circle's curvature ``mu_k I``
(``mu_k`` its multiplier at the linearisation point) is added to the Hessian's ``U_k`` block:
the Hessian of the Lagrangian but for the model's curvature.

* ``"sparse"``: variables ``z = [U, X, S]`` (50 at ``N = 10``), the dynamics as equality rows
  (120 rows). The cost Hessian is constant; only ``A`` changes per sample.
* ``"condensed"``: the states eliminated, ``X = G U + g`` (``G``, ``g`` from the linearised
  dynamics), variables ``v = [U, S]`` (30 at ``N = 10``: 20 inputs and the 10 current-limit
  slacks, which the soft limit needs), 100 rows (polygon, current, slack). The Hessian
  ``P_UU + G' P_XX G`` is dense in ``U`` and changes per sample with ``A``.

:func:`build_qp` returns a :class:`QPForm`: the per-sample Function ``icr_qp(x0, z_prev,
y_prev, xt_prev, w, d, ref, u_prev, mode, rho) -> (Px, Ax, l, u, q, z_ws, y_ws, G, g,
xt_lin)`` (:data:`QP_INPUTS`, :data:`QP_OUTPUTS`; ``mode`` 0: cold start, 1: shift the
previous solution one step, 2: an SQP iteration at it as it is; ``z_ws``, ``y_ws``,
``xt_lin`` the linearisation point; ``xt_prev`` the previous predicted states over ``i_max``,
along which the condensed form linearises; ``Px``, ``G``, ``g`` are empty for the sparse form,
else the Hessian's values and the prediction ``X / i_max = G z[:nU] + g`` of a scaled solution
``z``), plus the solvers' set-up data. Scalar (SX) code around one call of the linearisation's
``map``. The linearisation is ``PredictionModel.jacobians`` expanded to SX with common
subexpressions eliminated and the unused speed column of ``B`` pruned (about 0.6x the
operations of the plain expansion for the shipped ICNDM).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
import scipy.sparse as sp

from icndm_mpc._core.errors import ConfigError
from icndm_mpc.control.ocp import TrackingOCP
from icndm_mpc.control.settings import CIRCLES, QP_FORMS

__all__ = ["QPForm", "QP_INPUTS", "QP_OUTPUTS", "build_qp", "linearization", "ruiz"]

#: Inputs of the per-sample QP Function, in order (module docstring).
QP_INPUTS = ("x0", "z_prev", "y_prev", "xt_prev", "w", "d", "ref", "u_prev", "mode", "rho")
#: Its outputs, in order.
QP_OUTPUTS = ("Px", "Ax", "l", "u", "q", "z_ws", "y_ws", "G", "g", "xt_lin")

_BIG = 1e30  # OSQP's infinity


@dataclass(frozen=True)
class QPForm:
    """One form of the RTI's QP: its per-sample Function and OSQP's set-up data.

    Attributes
    ----------
    form
        ``"sparse"`` or ``"condensed"``.
    fun
        The per-sample Function (module docstring), outputs in OSQP's (scaled) order.
    P, A
        Set-up matrices (CSC, ``P`` upper triangular, scaled), every structurally non-zero
        entry present.
    q, lower, upper
        Set-up vectors (scaled): gradient and constraint bounds.
    z_scale
        Physical values of the scaled variables: ``U`` (V), ``X`` (A), ``S`` are
        ``z_scale * z_scaled``.
    Dz
        The Ruiz variable scaling alone (``z / limits = Dz * z_scaled``).
    n_u
        Entries of ``U`` at the start of ``z``.
    p_varies
        True when ``P`` changes per sample (condensed).
    circle
        :data:`CIRCLES` entry.
    Ec
        The Ruiz row scaling of the constraints (scaled row = ``Ec`` times the row).
    row_cur
        The first of the ``N`` current-limit rows (``nX + N M`` sparse, ``N M`` condensed,
        ``M = polygon_sides / 2``): ``current_tightening`` lowers their upper bounds.
    """

    form: str
    fun: ca.Function
    P: sp.csc_matrix
    A: sp.csc_matrix
    q: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    z_scale: np.ndarray
    Dz: np.ndarray
    n_u: int
    p_varies: bool
    circle: str = "polygon"
    Ec: np.ndarray | None = None
    row_cur: int = 0

    @property
    def n_z(self) -> int:
        """Number of QP variables."""
        return int(self.P.shape[0])

    @property
    def n_con(self) -> int:
        """Number of constraint rows."""
        return int(self.A.shape[0])


def linearization(model: Any, ts: float, substeps: int, n_manip: int) -> ca.Function:
    """``FJ(x, u) -> (x_next, A, B[:, :n_manip])`` of the model as an SX Function (CSE on).

    ``B``'s exogenous columns are not used by the QP; leaving them out of the outputs drops
    their operations. A model that does not expand (CasADi nodes without SX form) is kept as
    it is (MX), which generates C all the same.
    """
    fj = model.jacobians(ts, substeps=substeps)
    try:
        fje = fj if fj.is_a("SXFunction") else fj.expand()
    except RuntimeError:
        x, u = ca.MX.sym("x", fj.size1_in(0)), ca.MX.sym("u", fj.size1_in(1))
        xn, A, B = fj(x, u)
        return ca.Function("lin", [x, u], [xn, A, B[:, :n_manip]])
    x, u = ca.SX.sym("x", fje.size1_in(0)), ca.SX.sym("u", fje.size1_in(1))
    xn, A, B = fje(x, u)
    return ca.Function("lin", [x, u], [xn, A, B[:, :n_manip]], {"cse": True})


def _shift(blocks: list[tuple[int, int]]) -> np.ndarray:
    """Index map of the one-step shift of stacked ``(steps, size)`` blocks (last repeated)."""
    idx, off = [], 0
    for n, size in blocks:
        b = np.arange(off, off + n * size).reshape(n, size)
        idx.append(np.vstack([b[1:], b[-1:]]).ravel())
        off += n * size
    return np.concatenate(idx)


def build_qp(model: Any, settings: Any, u_max: float, i_max: float, form: str,
             circle: str = "polygon") -> QPForm:
    """The RTI's QP of ``model`` in ``form`` (:data:`QP_FORMS`).

    Longer than the package's ~80-line rule, by exception: it builds one CasADi graph whose
    pieces (warm start, dynamics rows, condensing, current and voltage rows, scaling) share a
    dozen symbols and index sets; it is written once for both forms, and its C is cached by a
    hash of this file. Splitting it into per-block builders is a known follow-up.

    Parameters
    ----------
    model
        :class:`~icndm_mpc.export.PredictionModel` (2 manipulated inputs).
    settings
        :class:`~icndm_mpc.control.rti.RTISettings`.
    u_max, i_max
        Voltage circle radius (V) and current limit (A).
    form
        ``"sparse"`` or ``"condensed"``.
    circle
        ``"polygon"`` or ``"linearized"`` (:data:`CIRCLES`).

    Returns
    -------
    QPForm

    Raises
    ------
    ConfigError
        On an unknown form or circle, or more linearisation points than steps.
    """
    if form not in QP_FORMS:
        raise ConfigError(f"qp_form: expected one of {QP_FORMS}, got {form!r}")
    if circle not in CIRCLES:
        raise ConfigError(f"circle: expected one of {CIRCLES}, got {circle!r}")
    if circle == "linearized" and form != "condensed":
        raise ConfigError("circle: expected the condensed form with a linearised circle (its "
                          "curvature enters the Hessian, constant in the sparse form), got "
                          f"{form!r}")
    lin_circle = circle == "linearized"
    s, N = settings, settings.horizon
    nx, ne = int(model.n_states), int(model.n_exogenous)
    nu = int(model.n_inputs) - ne
    if s.linearization_points > N:
        raise ConfigError(f"linearization_points: expected at most horizon = {N}, "
                          f"got {s.linearization_points}")
    im, um = float(i_max), float(u_max)
    K = s.linearization_points or N
    idx = [(p * N) // K for p in range(K)]
    pt = [max(p for p in range(K) if idx[p] <= k) for k in range(N)]
    M = s.polygon_sides // 2
    ang = 2 * np.pi * np.arange(M) / s.polygon_sides
    normals = np.column_stack([np.cos(ang), np.sin(ang)])
    # inscribed polygon (facets at cos(pi/sides)), or circumscribed around the circle
    h = 1.0 if lin_circle else float(np.cos(np.pi / s.polygon_sides))
    P, q0, Qr, Qu = TrackingOCP.from_settings(s, nx, nu, ne, um, im).quadratic_cost()
    lin = linearization(model, s.ts, s.substeps, nu).map(K)
    # The warm start and the assembly are scalar (SX) code around one call of the
    # linearisation's map, so the map is not unrolled into the C.
    sym = ca.SX
    nU, nX = nu * N, nx * N
    sparse = form == "sparse"
    nz = nU + nX + N if sparse else nU + N
    nc = N if lin_circle else 0  # rows of the linearised circle
    m = (nX if sparse else 0) + N * M + 2 * N + nc
    x0, w, d = sym.sym("x0", nx), sym.sym("w", ne), sym.sym("d", nx)
    ref, up, mode = sym.sym("ref", nx), sym.sym("u_prev", nu), sym.sym("mode")
    rho = sym.sym("rho")  # this sample's voltage limit / u_max (1: the nominal circle)
    zp, yp, xtp = sym.sym("z_prev", nz), sym.sym("y_prev", m), sym.sym("xt_prev", nX)
    ins = [x0, zp, yp, xtp, w, d, ref, up, mode, rho]
    zsh = _shift([(N, nu), (N, nx), (N, 1)] if sparse else [(N, nu), (N, 1)])
    yblocks = [(N, M), (N, 1), (N, 1)] + ([(N, 1)] if lin_circle else [])
    ysh = _shift([(N, nx), *yblocks] if sparse else yblocks)
    xsh = _shift([(N, nx)])

    def problem(Dz: np.ndarray, Ec: np.ndarray, cost: float) -> dict[str, Any]:
        """Unscaled entries of the QP linearised at the warm start of scaling ``Dz``, ``Ec``."""
        z_cold = ca.vertcat(ca.repmat(up / um, N, 1),
                            ca.repmat(x0 / im, N, 1) if sparse else sym(0, 1),
                            sym.zeros(N)) / ca.DM(Dz)
        z_lin = ca.if_else(mode == 0, z_cold,
                           ca.if_else(mode == 1, zp[list(zsh)] * ca.DM(Dz[zsh] / Dz), zp))
        y_ws = ca.if_else(mode == 1, yp[list(ysh)] * ca.DM(Ec[ysh] / Ec),
                          ca.if_else(mode == 0, sym.zeros(m), yp))
        zph = ca.DM(Dz) * z_lin
        ub = ca.reshape(zph[:nU], nu, N) * um
        if sparse:
            xt = ca.reshape(zph[nU : nU + nX], nx, N) * im
        else:
            xts = ca.if_else(mode == 0, ca.repmat(x0 / im, N, 1),
                             ca.if_else(mode == 1, xtp[list(xsh)], xtp))
            xt = ca.reshape(xts, nx, N) * im
        xbar = ca.horzcat(x0, xt[:, : N - 1])
        xl, ul = xbar[:, idx], ub[:, idx]
        Fb, Ab, Bb = sym.sym("Fb", nx, K), sym.sym("Ab", nx, nx * K), sym.sym("Bb", nx, nu * K)
        q = ca.DM(q0) + ca.mtimes(ca.DM(Qr), ref) + ca.mtimes(ca.DM(Qu), up)
        cur_up = 1.0 + ca.sum1((xt / im) ** 2).T
        # Dynamics in the scaled variables: X_{k+1} = A_k X_k - Bm_k U_k + c_k with
        # Bm_k = -B_k u_max / i_max (as the Python RTI forms it), X_0 folded into c_0.
        As, Bm, c = [], [], []
        for k in range(N):
            p = pt[k]
            Ap, Bp = Ab[:, p * nx : (p + 1) * nx], Bb[:, p * nu : (p + 1) * nu]
            ck = Fb[:, p] + d - ca.mtimes(Ap, xl[:, p]) - ca.mtimes(Bp, ul[:, p])
            if k == 0:
                ck = ck + ca.mtimes(Ap, x0)
            As.append(Ap)
            Bm.append((-um / im) * Bp)
            c.append(ck / im)
        cur = [(2.0 / im) * xt[:, k] for k in range(N)]  # current-row gradients, scaled
        poly = {}
        for k in range(N):
            for j in range(M):
                for cc in range(nu):
                    poly[(k, j, cc)] = float(normals[j, cc])
        out: dict[str, Any] = {"q": q, "z_lin": z_lin, "y_ws": y_ws, "lin": [Fb, Ab, Bb],
                               "points": [xl, ca.vertcat(ul, ca.repmat(w, 1, K))],
                               "xt_lin": sym(0, 1) if sparse else ca.vec(xt) / im}
        Pe: dict[tuple[int, int], Any] = {}
        Ae: dict[tuple[int, int], Any] = {}
        if sparse:
            for i, j in zip(*np.nonzero(np.triu(P)), strict=True):
                Pe[(int(i), int(j))] = float(P[i, j])
            r = 0
            for k in range(N):
                for i in range(nx):
                    Ae[(r + i, nU + k * nx + i)] = 1.0
                    if k > 0:
                        for j in range(nx):
                            Ae[(r + i, nU + (k - 1) * nx + j)] = -As[k][i, j]
                    for j in range(nu):
                        Ae[(r + i, k * nu + j)] = Bm[k][i, j]
                r += nx
            cdyn = ca.vertcat(*c)
            lo = [(cdyn, True)]
            hi = [(cdyn, True)]
        else:
            # X_k = G_k U + g_k (k = 1..N), scaled.
            G, g = [], []
            Gk = ca.horzcat(-Bm[0], sym.zeros(nx, nU - nu))
            gk = c[0]
            for k in range(N):
                if k > 0:
                    Gk = ca.mtimes(As[k], Gk)
                    Gk[:, k * nu : (k + 1) * nu] = Gk[:, k * nu : (k + 1) * nu] - Bm[k]
                    gk = ca.mtimes(As[k], gk) + c[k]
                G.append(Gk)
                g.append(gk)
            Gall, gall = ca.vertcat(*G), ca.vertcat(*g)
            px = ca.DM(np.diag(P)[nU : nU + nX])  # the states' block of P is diagonal
            H = ca.DM(P[:nU, :nU]) + ca.mtimes(Gall.T, px * Gall)
            if lin_circle:
                # the circle's curvature in the Hessian of the Lagrangian: mu_k I on U_k, mu_k
                # the (unscaled, y = E y' / c) multiplier of its row at the linearisation point
                r0 = N * M + 2 * N
                mu = ca.fmax(0, y_ws[r0 : r0 + N] * ca.DM(Ec[r0 : r0 + N] / cost))
                H = H + ca.diag(ca.vec(ca.repmat(mu.T, nu, 1)))
            qU = q[:nU] + ca.mtimes(Gall.T, px * gall + q[nU : nU + nX])
            for j in range(nU):
                for i in range(j + 1):
                    Pe[(i, j)] = H[i, j]
            for k in range(N):
                Pe[(nU + k, nU + k)] = float(P[nU + nX + k, nU + nX + k])
            out["q"] = ca.vertcat(qU, q[nU + nX :])
            out["G"], out["g"] = Gall, gall
            cur_hi = []
            for k in range(N):
                row = ca.mtimes(cur[k].T, G[k])
                for cc in range(nu * (k + 1)):  # x_{k+1} depends on U_0..U_k
                    Ae[(N * M + k, cc)] = row[0, cc]
                cur_hi.append(cur_up[k] - ca.dot(cur[k], g[k]))
            lo, hi = [], []
            cur_up = ca.vertcat(*cur_hi)
        off = nX if sparse else 0
        for (k, j, cc), v in poly.items():
            Ae[(off + k * M + j, k * nu + cc)] = v
        for k in range(N):
            if sparse:
                for i in range(nx):
                    Ae[(off + N * M + k, nU + k * nx + i)] = cur[k][i]
            col_s = (nU + nX if sparse else nU) + k
            Ae[(off + N * M + k, col_s)] = -1.0
            Ae[(off + N * M + N + k, col_s)] = 1.0
        lo += [(-h * rho * sym.ones(N * M), True), (sym(ca.DM(np.full(N, -_BIG))), False),
               (sym.zeros(N), True)]
        hi += [(h * rho * sym.ones(N * M), True), (cur_up, True),
               (sym(ca.DM(np.full(N, _BIG))), False)]
        if lin_circle:
            # |u_k|^2 <= rho^2 linearised at the iterate: 2 ub.u <= rho^2 + |ub|^2 (scaled)
            us = ub / um
            for k in range(N):
                for cc in range(nu):
                    Ae[(off + N * M + 2 * N + k, k * nu + cc)] = us[cc, k]
            lo.append((sym(ca.DM(np.full(N, -_BIG))), False))
            hi.append((0.5 * (rho**2 + ca.sum1(us**2).T), True))
        out.update(P=Pe, A=Ae, l=lo, u=hi)
        return out

    def outputs(Dz: np.ndarray, Ec: np.ndarray, cost: float) -> list[Any]:
        pr = problem(Dz, Ec, cost)
        pk, ak = _csc_keys(pr["P"]), _csc_keys(pr["A"])
        pxs = [pr["P"][key] * (cost * Dz[key[0]] * Dz[key[1]]) for key in pk]
        axs = [pr["A"][key] * (Ec[key[0]] * Dz[key[1]]) for key in ak]

        def bounds(blocks: list[tuple[Any, bool]]) -> Any:
            parts, r = [], 0
            for v, finite in blocks:
                n = v.numel()
                parts.append(v * ca.DM(Ec[r : r + n]) if finite else v)
                r += n
            return ca.vertcat(*parts)

        empty = sym(0, 1)
        res = [
            ca.vertcat(*pxs) if not sparse else empty, ca.vertcat(*axs), bounds(pr["l"]),
            bounds(pr["u"]), ca.DM(cost * Dz) * pr["q"], pr["z_lin"], pr["y_ws"],
            ca.vec(ca.mtimes(pr["G"], ca.diag(ca.DM(Dz[:nU])))) if not sparse else empty,
            pr["g"] if not sparse else empty, pr["xt_lin"], ca.vertcat(*pxs),
        ]
        points = ca.Function("icr_points", ins, pr["points"], {"cse": True})
        assemble = ca.Function("icr_assemble", [*ins, *pr["lin"]], res, {"cse": True})
        mx = [ca.MX.sym(nm, *a.shape) for nm, a in zip(names, ins, strict=True)]
        lo = lin(*points(*mx))
        return ca.Function("icr_qp", mx, assemble(*mx, *lo), names, onames), pk, ak

    names = list(QP_INPUTS)
    onames = [*QP_OUTPUTS, "P_all"]
    zero = [np.zeros(a.shape) for a in ins]
    zero[-1] = np.ones(1)  # the nominal circle
    raw, pk, ak = outputs(np.ones(nz), np.ones(m), 1.0)
    res = [np.asarray(v).ravel() for v in raw(*zero)]
    P0, A0 = _csc(pk, res[10], (nz, nz)), _csc(ak, res[1], (m, nz))
    Dz, Ec, cost = ruiz(P0 + sp.triu(P0, 1).T, res[4], A0)
    full, _, _ = outputs(Dz, Ec, cost)
    res = [np.asarray(v).ravel() for v in full(*zero)]
    # The per-sample Function without the set-up-only output ``P_all``.
    mx = full.mx_in()
    fun = ca.Function("icr_qp", mx, full(*mx)[:10], names, onames[:10])
    scale = np.concatenate([np.full(nU, um), np.full(nX if sparse else 0, im), np.ones(N)])
    return QPForm(form, fun, _csc(pk, res[10], (nz, nz)), _csc(ak, res[1], (m, nz)), res[4],
                  res[2], res[3], Dz * scale, Dz, nU, not sparse, circle, Ec=Ec,
                  row_cur=(nX if sparse else 0) + N * M)


def _csc_keys(entries: dict[tuple[int, int], Any]) -> list[tuple[int, int]]:
    """The ``(row, col)`` keys in CSC order (by column, then row)."""
    return sorted(entries, key=lambda rc: (rc[1], rc[0]))


def _csc(keys: list[tuple[int, int]], values: np.ndarray, shape: tuple[int, int]
         ) -> sp.csc_matrix:
    """A CSC matrix with exactly the entries ``keys`` (explicit zeros kept), sorted."""
    rows = np.array([k[0] for k in keys])
    cols = np.array([k[1] for k in keys])
    indptr = np.searchsorted(cols, np.arange(shape[1] + 1))
    return sp.csc_matrix((np.asarray(values, dtype=float), rows, indptr), shape=shape)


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
