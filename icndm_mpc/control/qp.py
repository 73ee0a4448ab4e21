"""The RTI's QP, per sample, as one CasADi Function: the one builder of every RTI (two forms).

The Python RTI (:mod:`~icndm_mpc.control.rti`, the readable reference: it hands the sparse
form to OSQP) and the compiled controller (:mod:`~icndm_mpc.control.compiled`, either form,
OSQP's or DAQP's C) both call :func:`build_qp`; a constraint row is added here, once. The
problem is :class:`~icndm_mpc.control.ocp.TrackingOCP` linearised along the shifted previous
solution, the voltage circle as the inscribed polygon, the soft current limit linearised at
the same trajectory, a static Ruiz scaling (:func:`~icndm_mpc.control.scaling.ruiz`)
computed once at a cold linearisation (``x = u = w = 0``). The polygon's facets scale
with ``rho``, this sample's limit over the nominal ``u_max``. For the SQP of
:mod:`~icndm_mpc.control.compiled.sqp` (``circle = "linearized"``, condensed form only) the circle
is instead linearised at the iterate, ``2 ub.u <= rho^2 + |ub|^2`` (one row per step, after
the slack rows), the polygon is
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
from icndm_mpc.control.scaling import csc_keys, csc_matrix_of, ruiz
from icndm_mpc.control.settings import CIRCLES, QP_FORMS

__all__ = ["QPForm", "QP_INPUTS", "QP_OUTPUTS", "build_qp", "linearization"]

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


@dataclass(frozen=True)
class _Dims:
    """Sizes, index sets and constant data of one QP (form, circle, horizon, model)."""

    N: int
    nx: int
    nu: int
    ne: int
    K: int  # linearisation points
    M: int  # polygon rows per step (sides / 2)
    idx: tuple[int, ...]  # the steps linearised
    pt: tuple[int, ...]  # per step, the last linearisation point at or before it
    normals: np.ndarray  # (M, 2) facet normals of the polygon
    h: float  # facet distance over the radius
    sparse: bool
    lin_circle: bool
    im: float
    um: float
    cost: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]  # P, q0, Qr, Qu

    @property
    def nU(self) -> int:  # noqa: N802 - the block's name in the docs
        return self.nu * self.N

    @property
    def nX(self) -> int:  # noqa: N802
        return self.nx * self.N

    @property
    def nz(self) -> int:
        return self.nU + self.nX + self.N if self.sparse else self.nU + self.N

    @property
    def m(self) -> int:
        nc = self.N if self.lin_circle else 0  # rows of the linearised circle
        return (self.nX if self.sparse else 0) + self.N * self.M + 2 * self.N + nc


def _dims(model: Any, s: Any, u_max: float, i_max: float, form: str, circle: str) -> _Dims:
    """Check the form, circle and linearisation points; the QP's sizes and constants."""
    if form not in QP_FORMS:
        raise ConfigError(f"qp_form: expected one of {QP_FORMS}, got {form!r}")
    if circle not in CIRCLES:
        raise ConfigError(f"circle: expected one of {CIRCLES}, got {circle!r}")
    if circle == "linearized" and form != "condensed":
        raise ConfigError("circle: expected the condensed form with a linearised circle (its "
                          "curvature enters the Hessian, constant in the sparse form), got "
                          f"{form!r}")
    N = s.horizon
    nx, ne = int(model.n_states), int(model.n_exogenous)
    nu = int(model.n_inputs) - ne
    if s.linearization_points > N:
        raise ConfigError(f"linearization_points: expected at most horizon = {N}, "
                          f"got {s.linearization_points}")
    im, um = float(i_max), float(u_max)
    K = s.linearization_points or N
    idx = tuple((p * N) // K for p in range(K))
    pt = tuple(max(p for p in range(K) if idx[p] <= k) for k in range(N))
    M = s.polygon_sides // 2
    ang = 2 * np.pi * np.arange(M) / s.polygon_sides
    lin_circle = circle == "linearized"
    # inscribed polygon (facets at cos(pi/sides)), or circumscribed around the circle
    h = 1.0 if lin_circle else float(np.cos(np.pi / s.polygon_sides))
    cost = TrackingOCP.from_settings(s, nx, nu, ne, um, im).quadratic_cost()
    return _Dims(N, nx, nu, ne, K, M, idx, pt, np.column_stack([np.cos(ang), np.sin(ang)]), h,
                 form == "sparse", lin_circle, im, um, cost)


def _symbols(D: _Dims) -> list[Any]:
    """The SX symbols of :data:`QP_INPUTS`, in order."""
    sym = ca.SX
    return [sym.sym("x0", D.nx), sym.sym("z_prev", D.nz), sym.sym("y_prev", D.m),
            sym.sym("xt_prev", D.nX), sym.sym("w", D.ne), sym.sym("d", D.nx),
            sym.sym("ref", D.nx), sym.sym("u_prev", D.nu), sym.sym("mode"),
            sym.sym("rho")]  # rho: this sample's voltage limit / u_max (1: nominal)


def _warm_start(D: _Dims, ins: list[Any], Dz: np.ndarray, Ec: np.ndarray) -> dict[str, Any]:
    """The linearisation point: ``z_lin``, ``y_ws`` (scaled) and ``ub``, ``xt`` (physical).

    ``mode`` 0 holds ``x0`` and ``u_prev``; 1 shifts the previous solution one step; 2 takes
    it as it is. The condensed form linearises along the previous predicted states.
    """
    x0, zp, yp, xtp, _, _, _, up, mode, _ = ins
    N, nU, nX, sym = D.N, D.nU, D.nX, ca.SX
    zsh = _shift([(N, D.nu), (N, D.nx), (N, 1)] if D.sparse else [(N, D.nu), (N, 1)])
    yblocks = [(N, D.M), (N, 1), (N, 1)] + ([(N, 1)] if D.lin_circle else [])
    ysh = _shift([(N, D.nx), *yblocks] if D.sparse else yblocks)
    z_cold = ca.vertcat(ca.repmat(up / D.um, N, 1),
                        ca.repmat(x0 / D.im, N, 1) if D.sparse else sym(0, 1),
                        sym.zeros(N)) / ca.DM(Dz)
    z_lin = ca.if_else(mode == 0, z_cold,
                       ca.if_else(mode == 1, zp[list(zsh)] * ca.DM(Dz[zsh] / Dz), zp))
    y_ws = ca.if_else(mode == 1, yp[list(ysh)] * ca.DM(Ec[ysh] / Ec),
                      ca.if_else(mode == 0, sym.zeros(D.m), yp))
    zph = ca.DM(Dz) * z_lin
    ub = ca.reshape(zph[:nU], D.nu, N) * D.um
    if D.sparse:
        xt = ca.reshape(zph[nU : nU + nX], D.nx, N) * D.im
    else:
        xsh = _shift([(N, D.nx)])
        xts = ca.if_else(mode == 0, ca.repmat(x0 / D.im, N, 1),
                         ca.if_else(mode == 1, xtp[list(xsh)], xtp))
        xt = ca.reshape(xts, D.nx, N) * D.im
    return {"z_lin": z_lin, "y_ws": y_ws, "ub": ub, "xt": xt}


def _dynamics(D: _Dims, ins: list[Any], ub: Any, xt: Any) -> dict[str, Any]:
    """The dynamics linearised at ``(xt, ub)``, over the symbols of the map's outputs.

    Scaled: ``X_{k+1} = A_k X_k - Bm_k U_k + c_k`` with ``Bm_k = -B_k u_max / i_max``,
    ``X_0`` folded into ``c_0``. ``lin`` are the symbols ``(Fb, Ab, Bb)`` of the map's
    outputs at ``points``.
    """
    x0, w, d = ins[0], ins[4], ins[5]
    N, nx, nu, K, sym = D.N, D.nx, D.nu, D.K, ca.SX
    xbar = ca.horzcat(x0, xt[:, : N - 1])
    xl, ul = xbar[:, list(D.idx)], ub[:, list(D.idx)]
    Fb, Ab, Bb = sym.sym("Fb", nx, K), sym.sym("Ab", nx, nx * K), sym.sym("Bb", nx, nu * K)
    As, Bm, c = [], [], []
    for k in range(N):
        p = D.pt[k]
        Ap, Bp = Ab[:, p * nx : (p + 1) * nx], Bb[:, p * nu : (p + 1) * nu]
        ck = Fb[:, p] + d - ca.mtimes(Ap, xl[:, p]) - ca.mtimes(Bp, ul[:, p])
        if k == 0:
            ck = ck + ca.mtimes(Ap, x0)
        As.append(Ap)
        Bm.append((-D.um / D.im) * Bp)
        c.append(ck / D.im)
    return {"As": As, "Bm": Bm, "c": c, "lin": [Fb, Ab, Bb],
            "points": [xl, ca.vertcat(ul, ca.repmat(w, 1, K))]}


def _sparse_rows(D: _Dims, dyn: dict[str, Any], Pe: dict, Ae: dict) -> list[tuple[Any, bool]]:
    """The constant Hessian and the dynamics' equality rows; their bounds ``c``."""
    P = D.cost[0]
    for i, j in zip(*np.nonzero(np.triu(P)), strict=True):
        Pe[(int(i), int(j))] = float(P[i, j])
    As, Bm, nU, nx = dyn["As"], dyn["Bm"], D.nU, D.nx
    r = 0
    for k in range(D.N):
        for i in range(nx):
            Ae[(r + i, nU + k * nx + i)] = 1.0
            if k > 0:
                for j in range(nx):
                    Ae[(r + i, nU + (k - 1) * nx + j)] = -As[k][i, j]
            for j in range(D.nu):
                Ae[(r + i, k * D.nu + j)] = Bm[k][i, j]
        r += nx
    return [(ca.vertcat(*dyn["c"]), True)]


def _condense(D: _Dims, dyn: dict[str, Any], q: Any, ws: dict[str, Any],
              scaling: tuple[np.ndarray, float], Pe: dict) -> dict[str, Any]:
    """The states eliminated: ``X_k = G_k U + g_k`` (scaled), the dense Hessian and gradient.

    With the linearised circle its curvature ``mu_k I`` (``mu_k`` the unscaled multiplier of
    its row at the linearisation point, ``y = E y' / c``) enters the Hessian's ``U_k`` block.
    """
    As, Bm, c = dyn["As"], dyn["Bm"], dyn["c"]
    N, nx, nu, nU, nX, M = D.N, D.nx, D.nu, D.nU, D.nX, D.M
    P = D.cost[0]
    G, g = [], []
    Gk = ca.horzcat(-Bm[0], ca.SX.zeros(nx, nU - nu))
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
    if D.lin_circle:
        Ec, cost = scaling
        r0 = N * M + 2 * N
        mu = ca.fmax(0, ws["y_ws"][r0 : r0 + N] * ca.DM(Ec[r0 : r0 + N] / cost))
        H = H + ca.diag(ca.vec(ca.repmat(mu.T, nu, 1)))
    qU = q[:nU] + ca.mtimes(Gall.T, px * gall + q[nU : nU + nX])
    for j in range(nU):
        for i in range(j + 1):
            Pe[(i, j)] = H[i, j]
    for k in range(N):
        Pe[(nU + k, nU + k)] = float(P[nU + nX + k, nU + nX + k])
    return {"q": ca.vertcat(qU, q[nU + nX :]), "G": G, "g": g, "Gall": Gall, "gall": gall}


def _limit_rows(D: _Dims, ins: list[Any], ws: dict[str, Any], cond: dict[str, Any] | None,
                Ae: dict) -> tuple[list[tuple[Any, bool]], list[tuple[Any, bool]]]:
    """Polygon, current limit, slack and (linearised circle) rows: their bounds ``(l, u)``.

    The current rows ``|xbar_k|^2 + 2 xbar_k (x_k - xbar_k) <= i_max^2 (1 + s_k)`` (scaled),
    in the condensed form over ``U`` through ``G_k``; ``(x, finite)`` blocks, the infinite
    ones unscaled.
    """
    rho, ub, xt = ins[9], ws["ub"], ws["xt"]
    N, nu, nU, nX, M, sym = D.N, D.nu, D.nU, D.nX, D.M, ca.SX
    cur = [(2.0 / D.im) * xt[:, k] for k in range(N)]  # current-row gradients, scaled
    cur_up = 1.0 + ca.sum1((xt / D.im) ** 2).T
    if cond is not None:
        cur_hi = []
        for k in range(N):
            row = ca.mtimes(cur[k].T, cond["G"][k])
            for cc in range(nu * (k + 1)):  # x_{k+1} depends on U_0..U_k
                Ae[(N * M + k, cc)] = row[0, cc]
            cur_hi.append(cur_up[k] - ca.dot(cur[k], cond["g"][k]))
        cur_up = ca.vertcat(*cur_hi)
    off = 0 if cond is not None else nX
    for k in range(N):
        for j in range(M):
            for cc in range(nu):
                Ae[(off + k * M + j, k * nu + cc)] = float(D.normals[j, cc])
    for k in range(N):
        if cond is None:
            for i in range(D.nx):
                Ae[(off + N * M + k, nU + k * D.nx + i)] = cur[k][i]
        col_s = (nU if cond is not None else nU + nX) + k
        Ae[(off + N * M + k, col_s)] = -1.0
        Ae[(off + N * M + N + k, col_s)] = 1.0
    lo = [(-D.h * rho * sym.ones(N * M), True), (sym(ca.DM(np.full(N, -_BIG))), False),
          (sym.zeros(N), True)]
    hi = [(D.h * rho * sym.ones(N * M), True), (cur_up, True),
          (sym(ca.DM(np.full(N, _BIG))), False)]
    if D.lin_circle:
        # |u_k|^2 <= rho^2 linearised at the iterate: 2 ub.u <= rho^2 + |ub|^2 (scaled)
        us = ub / D.um
        for k in range(N):
            for cc in range(nu):
                Ae[(off + N * M + 2 * N + k, k * nu + cc)] = us[cc, k]
        lo.append((sym(ca.DM(np.full(N, -_BIG))), False))
        hi.append((0.5 * (rho**2 + ca.sum1(us**2).T), True))
    return lo, hi


def _problem(D: _Dims, ins: list[Any], Dz: np.ndarray, Ec: np.ndarray,
             cost: float) -> dict[str, Any]:
    """Unscaled entries of the QP linearised at the warm start of scaling ``Dz``, ``Ec``."""
    ws = _warm_start(D, ins, Dz, Ec)
    dyn = _dynamics(D, ins, ws["ub"], ws["xt"])
    _, q0, Qr, Qu = D.cost
    q = ca.DM(q0) + ca.mtimes(ca.DM(Qr), ins[6]) + ca.mtimes(ca.DM(Qu), ins[7])
    Pe: dict[tuple[int, int], Any] = {}
    Ae: dict[tuple[int, int], Any] = {}
    out: dict[str, Any] = {"z_lin": ws["z_lin"], "y_ws": ws["y_ws"], "lin": dyn["lin"],
                           "points": dyn["points"]}
    if D.sparse:
        rows = _sparse_rows(D, dyn, Pe, Ae)
        lo, hi = list(rows), list(rows)
        cond = None
        out.update(q=q, xt_lin=ca.SX(0, 1))
    else:
        cond = _condense(D, dyn, q, ws, (Ec, cost), Pe)
        lo, hi = [], []
        out.update(q=cond["q"], G=cond["Gall"], g=cond["gall"], xt_lin=ca.vec(ws["xt"]) / D.im)
    lim_lo, lim_hi = _limit_rows(D, ins, ws, cond, Ae)
    out.update(P=Pe, A=Ae, l=lo + lim_lo, u=hi + lim_hi)
    return out


def _qp_function(D: _Dims, ins: list[Any], lin: ca.Function, Dz: np.ndarray, Ec: np.ndarray,
                 cost: float) -> tuple[ca.Function, list, list]:
    """``icr_qp`` in the solver's scaled variables (plus the set-up output ``P_all``) and
    the CSC keys of ``P`` and ``A``.

    Scalar (SX) code around one call of the linearisation's map ``lin``, so that the map is
    not unrolled into the C.
    """
    pr = _problem(D, ins, Dz, Ec, cost)
    pk, ak = csc_keys(pr["P"]), csc_keys(pr["A"])
    pxs = [pr["P"][key] * (cost * Dz[key[0]] * Dz[key[1]]) for key in pk]
    axs = [pr["A"][key] * (Ec[key[0]] * Dz[key[1]]) for key in ak]

    def bounds(blocks: list[tuple[Any, bool]]) -> Any:
        parts, r = [], 0
        for v, finite in blocks:
            n = v.numel()
            parts.append(v * ca.DM(Ec[r : r + n]) if finite else v)
            r += n
        return ca.vertcat(*parts)

    empty = ca.SX(0, 1)
    res = [
        empty if D.sparse else ca.vertcat(*pxs), ca.vertcat(*axs), bounds(pr["l"]),
        bounds(pr["u"]), ca.DM(cost * Dz) * pr["q"], pr["z_lin"], pr["y_ws"],
        empty if D.sparse else ca.vec(ca.mtimes(pr["G"], ca.diag(ca.DM(Dz[: D.nU])))),
        empty if D.sparse else pr["g"], pr["xt_lin"], ca.vertcat(*pxs),
    ]
    names, onames = list(QP_INPUTS), [*QP_OUTPUTS, "P_all"]
    points = ca.Function("icr_points", ins, pr["points"], {"cse": True})
    assemble = ca.Function("icr_assemble", [*ins, *pr["lin"]], res, {"cse": True})
    mx = [ca.MX.sym(nm, *a.shape) for nm, a in zip(names, ins, strict=True)]
    lo = lin(*points(*mx))
    return ca.Function("icr_qp", mx, assemble(*mx, *lo), names, onames), pk, ak


def build_qp(model: Any, settings: Any, u_max: float, i_max: float, form: str,
             circle: str = "polygon") -> QPForm:
    """The RTI's QP of ``model`` in ``form`` (:data:`QP_FORMS`): the one builder.

    Built twice: once unscaled at a cold linearisation (``x = u = w = 0``, ``rho = 1``) for
    :func:`ruiz`, then in the scaled variables.

    Parameters
    ----------
    model
        :class:`~icndm_mpc.export.PredictionModel` (2 manipulated inputs).
    settings
        :class:`~icndm_mpc.control.settings.RTISettings`.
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
    D = _dims(model, settings, u_max, i_max, form, circle)
    s = settings
    lin = linearization(model, s.ts, s.substeps, D.nu).map(D.K)
    ins = _symbols(D)
    nz, m = D.nz, D.m
    zero = [np.zeros(a.shape) for a in ins]
    zero[-1] = np.ones(1)  # the nominal circle
    raw, pk, ak = _qp_function(D, ins, lin, np.ones(nz), np.ones(m), 1.0)
    res = [np.asarray(v).ravel() for v in raw(*zero)]
    P0, A0 = csc_matrix_of(pk, res[10], (nz, nz)), csc_matrix_of(ak, res[1], (m, nz))
    Dz, Ec, cost = ruiz(P0 + sp.triu(P0, 1).T, res[4], A0)
    full, _, _ = _qp_function(D, ins, lin, Dz, Ec, cost)
    res = [np.asarray(v).ravel() for v in full(*zero)]
    # The per-sample Function without the set-up-only output ``P_all``.
    mx = full.mx_in()
    fun = ca.Function("icr_qp", mx, full(*mx)[:10], list(QP_INPUTS), list(QP_OUTPUTS))
    scale = np.concatenate([np.full(D.nU, D.um), np.full(0 if not D.sparse else D.nX, D.im),
                            np.ones(D.N)])
    P, A = csc_matrix_of(pk, res[10], (nz, nz)), csc_matrix_of(ak, res[1], (m, nz))
    return QPForm(form, fun, P, A, res[4], res[2], res[3], Dz * scale, Dz, D.nU, not D.sparse,
                  circle, Ec=Ec,
                  row_cur=(D.nX if D.sparse else 0) + D.N * D.M)
