"""SQP/OSQP real-time-iteration MPC: the NMPC problem linearised once per sample.

Same problem as :mod:`icndm_mpc.control.mpc` (read its module docstring), with three changes:

* the dynamics are linearised along the shifted previous solution with ONE batched call of
  ``FJ.map(K)``: at every step (``K = N``, the default) or, to save Jacobians of an expensive
  model, at ``K = linearization_points`` steps, each step using the last point at or before
  it (then the SQP fixed point is that of the piecewise-linearised model);
* the voltage circle becomes the inscribed regular polygon with ``polygon_sides`` sides
  (vertices on the circle; opposite facets share one two-sided row);
* the soft current limit ``|x|^2 <= i_max^2 (1 + s)`` is linearised at the same trajectory.

The sparse QP over ``z = [U, X, S]`` (Gauss-Newton Hessian = the exact cost Hessian, constant)
is set up in ``osqp`` once at construction with every structurally non-zero entry present and a
static Ruiz scaling (OSQP's own scaling would be recomputed at every matrix update). Per sample,
one CasADi Function -- generated C called through ``ctypes`` by default -- returns the warm start
(the previous solution shifted by one step) and, linearised along it, the QP values ``Ax``,
``l``, ``u``, ``q`` in OSQP's order; Python only passes them to ``update``, ``warm_start`` and
``solve``. With ``sqp_iterations > 0`` the model is relinearised around the new solution and the
QP solved again (full SQP steps); the fixed point is a KKT point of the NMPC problem with the
polygon in place of the circle. ADMM meets the polygon only to its tolerance, so the applied
command is projected onto the circle (the same guard as the NMPC's).
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
import osqp
import scipy.sparse as sp

from icndm_mpc._validate import check_bool, check_int, positive
from icndm_mpc.control.mpc_base import MPCBase, MPCSettings
from icndm_mpc.errors import ConfigError, ExportError, ShapeError

__all__ = ["RTISettings", "RTIController", "CompiledFunction", "LINEARIZATIONS"]

#: How the batched Jacobians are evaluated: generated C via ctypes, or the CasADi Function.
LINEARIZATIONS = ("c", "casadi")

# OSQP statuses whose iterate is used (max-iter: the ADMM iterate of a warm-started RTI step
# is still the best plan available; ``info["qp_status"]`` says so).
_OSQP_USABLE = (1, 2, 7)


#: Per-step diagnostics (``timings``, ``qp_status``) kept: the most recent samples only.
DIAGNOSTICS_KEPT = 10_000


@dataclass(frozen=True)
class RTISettings(MPCSettings):
    """Settings of :class:`RTIController` (``controllers/rti.toml`` documents every key).

    The horizon, weights, slack, delay and disturbance keys are those of
    :class:`~icndm_mpc.control.mpc.MPCSettings`.
    """

    sqp_iterations: int = 0
    polygon_sides: int = 16
    osqp_eps_abs: float = 1e-3
    osqp_eps_rel: float = 1e-3
    osqp_max_iter: int = 200
    osqp_polishing: bool = False
    osqp_check_termination: int = 5
    osqp_check_dualgap: bool = False
    linearization: str = "c"
    linearization_points: int = 0
    codegen_dir: str = ""

    def __post_init__(self) -> None:
        super().__post_init__()
        check_int(self.sqp_iterations, "sqp_iterations", 0)
        check_int(self.polygon_sides, "polygon_sides", 4)
        if self.polygon_sides % 2:
            # even: opposite facets share one two-sided row (half the rows of the QP)
            raise ConfigError(f"polygon_sides: expected an even number, got {self.polygon_sides}")
        positive(self.osqp_eps_abs, "osqp_eps_abs", allow_zero=True)
        positive(self.osqp_eps_rel, "osqp_eps_rel", allow_zero=True)
        if self.osqp_eps_abs == 0 and self.osqp_eps_rel == 0:
            raise ConfigError("osqp_eps_abs, osqp_eps_rel: expected at least one > 0, got both 0")
        check_int(self.osqp_max_iter, "osqp_max_iter", 1)
        check_bool(self.osqp_polishing, "osqp_polishing")
        check_int(self.osqp_check_termination, "osqp_check_termination", 1)
        check_bool(self.osqp_check_dualgap, "osqp_check_dualgap")
        check_int(self.linearization_points, "linearization_points", 0)
        if self.linearization not in LINEARIZATIONS:
            raise ConfigError(
                f"linearization: expected one of {LINEARIZATIONS}, got {self.linearization!r}"
            )
        if not isinstance(self.codegen_dir, str):
            raise ConfigError(f"codegen_dir: expected a path string, got {self.codegen_dir!r}")


class CompiledFunction:
    """A CasADi Function as generated C, compiled with gcc and called through ``ctypes``.

    The call costs a few microseconds instead of the tens that CasADi's Python binding spends on
    argument conversion. Inputs and outputs live in preallocated Fortran-ordered buffers
    (CasADi's column-major layout): write into :attr:`inputs`, call, read :attr:`outputs`.

    Parameters
    ----------
    fun
        Function with dense inputs and outputs.
    directory
        Cache folder; the library is named by a hash of the serialised Function, the flags and
        the CasADi version and reused when present.
    flags
        Compiler flags.

    Raises
    ------
    ExportError
        If gcc is missing or fails.
    """

    def __init__(
        self,
        fun: ca.Function,
        directory: str | os.PathLike,
        flags: tuple[str, ...] = ("-O3", "-fPIC", "-shared"),
    ) -> None:
        key = hashlib.sha256(
            (fun.serialize() + repr(flags) + ca.__version__).encode()
        ).hexdigest()[:16]
        name = f"rti_{key}"
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        library = directory / f"{name}.so"
        if not library.exists():
            if shutil.which("gcc") is None:
                raise ExportError("CompiledFunction: expected the C compiler 'gcc', not found")
            with tempfile.TemporaryDirectory(dir=directory) as tmp:
                gen = ca.CodeGenerator(f"{name}.c", {"with_header": False})
                gen.add(fun)
                gen.generate(tmp + os.sep)
                tmp_lib = Path(tmp) / f"{name}.so"
                proc = subprocess.run(
                    ["gcc", *flags, str(Path(tmp) / f"{name}.c"), "-o", str(tmp_lib), "-lm"],
                    capture_output=True,
                    text=True,
                    timeout=600,
                    check=False,
                )
                if proc.returncode != 0:
                    raise ExportError(
                        f"CompiledFunction: expected gcc to compile {name}.c, it failed with "
                        f"code {proc.returncode}: {proc.stderr.strip()[-500:]}"
                    )
                os.replace(tmp_lib, library)  # atomic for concurrent builders
        self.library = library
        self._lib = ctypes.CDLL(str(library))
        fname = fun.name()
        self._fn = getattr(self._lib, fname)
        self._fn.argtypes = [ctypes.c_void_p] * 4 + [ctypes.c_int]
        self._fn.restype = ctypes.c_int
        sizes = [ctypes.c_longlong() for _ in range(4)]
        getattr(self._lib, fname + "_work")(*[ctypes.byref(s) for s in sizes])
        n_arg, n_res, n_iw, n_w = (max(int(s.value), 1) for s in sizes)
        self.inputs = [
            np.zeros((fun.size1_in(i), fun.size2_in(i)), order="F") for i in range(fun.n_in())
        ]
        self.outputs = [
            np.zeros((fun.size1_out(i), fun.size2_out(i)), order="F") for i in range(fun.n_out())
        ]
        dp = ctypes.POINTER(ctypes.c_double)
        self._arg = (dp * max(n_arg, fun.n_in()))(*[a.ctypes.data_as(dp) for a in self.inputs])
        self._res = (dp * max(n_res, fun.n_out()))(*[a.ctypes.data_as(dp) for a in self.outputs])
        self._iw = np.zeros(n_iw, dtype=np.int64)
        self._w = np.zeros(n_w)
        self._args = (
            ctypes.addressof(self._arg),
            ctypes.addressof(self._res),
            self._iw.ctypes.data,
            self._w.ctypes.data,
            0,
        )

    def __call__(self) -> None:
        """Evaluate with the current :attr:`inputs` into :attr:`outputs`."""
        if self._fn(*self._args) != 0:
            raise ExportError("CompiledFunction: the generated code returned an error")


def _default_codegen_dir() -> Path:
    return Path(tempfile.gettempdir()) / "icndm_mpc_codegen"


class RTIController(MPCBase):
    """Real-time-iteration MPC: one linearisation and one sparse OSQP solve per sample.

    Parameters
    ----------
    model
        :class:`~icndm_mpc.export.PredictionModel` (``jacobians(ts, substeps)`` is used).
    settings
        :class:`RTISettings`.
    u_max
        Radius of the voltage circle (V); the polygon is inscribed in it.
    i_max
        Current limit (A), soft.

    Notes
    -----
    ``timings`` (dict of deques of the last :data:`DIAGNOSTICS_KEPT` steps, seconds) records
    per step the QP data (linearisation and
    assembly), the QP (update, warm start, solve) and the total of the solve; ``qp_status`` the
    OSQP status per step (1 solved, 7 iteration limit: its iterate is still used). Both are
    cleared by :meth:`reset`.
    """

    name = "rti"

    def __init__(
        self, model: Any, settings: RTISettings, u_max: float, i_max: float
    ) -> None:
        if not isinstance(settings, RTISettings):
            raise ConfigError(f"settings: expected RTISettings, got {type(settings).__name__}")
        super().__init__(model, settings, u_max, i_max)
        if self.nu != 2:
            raise ShapeError(
                f"model: the voltage polygon needs 2 manipulated inputs, got {self.nu}"
            )
        self._build()

    # ------------------------------------------------------------------ build
    def _build(self) -> None:
        s, N, nx, nu, ne = self.settings, self.N, self.nx, self.nu, self.ne
        m_in = int(self.model.n_inputs)
        if s.linearization_points > N:
            raise ConfigError(
                f"linearization_points: expected at most horizon = {N}, "
                f"got {s.linearization_points}"
            )
        self.n_lin = s.linearization_points or N
        im, um = self.i_max, self.u_max
        nU, nX = nu * N, nx * N
        self.nz = nz = nU + nX + N

        def iU(k: int, j: int) -> int:
            return k * nu + j

        def iX(k: int, i: int) -> int:  # k = 1..N
            return nU + (k - 1) * nx + i

        def iS(k: int) -> int:  # k = 1..N
            return nU + nX + (k - 1)

        # --- constant cost Hessian (OSQP: 0.5 z'Pz + q'z) on z = [U, X, S] (scaled by limits).
        P = np.zeros((nz, nz))
        qw, rw, tw = (np.asarray(v, dtype=float) for v in (s.current_weights, s.move_weights,
                                                            s.terminal_weights))
        for k in range(1, N + 1):
            for i in range(nx):
                P[iX(k, i), iX(k, i)] += 2 * qw[i] + (2 * tw[i] if k == N else 0.0)
            P[iS(k), iS(k)] = 2 * s.slack_weight_quadratic
        for k in range(N):
            for j in range(nu):
                P[iU(k, j), iU(k, j)] += 2 * rw[j]
                if k > 0:
                    P[iU(k - 1, j), iU(k - 1, j)] += 2 * rw[j]
                    P[iU(k - 1, j), iU(k, j)] -= 2 * rw[j]
                    P[iU(k, j), iU(k - 1, j)] -= 2 * rw[j]
        # q = q0 + Qr ref + Qu u_prev (reference and move-from-last-command terms).
        q0 = np.zeros(nz)
        q0[nU + nX :] = s.slack_weight_linear
        Qr = np.zeros((nz, nx))
        for k in range(1, N + 1):
            for i in range(nx):
                Qr[iX(k, i), i] = -(2 * qw[i] + (2 * tw[i] if k == N else 0.0)) / im
        Qu = np.zeros((nz, nu))
        for j in range(nu):
            Qu[iU(0, j), j] = -2 * rw[j] / um

        # --- constraint rows: dynamics (nx N), polygon (M N), current (N), slack >= 0 (N).
        rows: list[int] = []
        cols: list[int] = []
        base: list[float] = []
        dyn_a: list[tuple[int, int, int, int]] = []  # (entry, k, i, j): -A_k[i, j]
        dyn_b: list[tuple[int, int, int, int]] = []  # (entry, k, i, j): -B_k[i, j] um/im
        cur: list[tuple[int, int, int]] = []  # (entry, k, i): 2 xbar_k[i] / im

        def add(r: int, c: int, v: float) -> int:
            rows.append(r)
            cols.append(c)
            base.append(v)
            return len(base) - 1

        r = 0
        for k in range(N):
            for i in range(nx):
                add(r + i, iX(k + 1, i), 1.0)
                if k > 0:
                    for j in range(nx):
                        dyn_a.append((add(r + i, iX(k, j), 0.0), k, i, j))
                for j in range(nu):
                    dyn_b.append((add(r + i, iU(k, j), 0.0), k, i, j))
            r += nx
        # Regular polygon with vertices on the unit circle: facet normals at 2 pi j / sides,
        # facet distance cos(pi / sides); opposite facets form one row -h <= n_j.u <= h.
        M = s.polygon_sides // 2
        ang = 2 * np.pi * np.arange(M) / s.polygon_sides
        normals = np.column_stack([np.cos(ang), np.sin(ang)])
        for k in range(N):
            for j in range(M):
                for c in range(nu):
                    add(r, iU(k, c), float(normals[j, c]))
                r += 1
        self._row_cur = r
        for k in range(1, N + 1):
            for i in range(nx):
                cur.append((add(r, iX(k, i), 0.0), k, i))
            add(r, iS(k), -1.0)
            r += 1
        for k in range(1, N + 1):
            add(r, iS(k), 1.0)
            r += 1
        self.n_con = m = r
        # CSC order of the entries; data = entry number + 1 so that no entry is dropped as 0.
        A = sp.coo_matrix(
            (np.arange(1, len(base) + 1, dtype=float), (rows, cols)), shape=(m, nz)
        ).tocsc()
        A.sort_indices()
        order = A.data.astype(np.int64) - 1  # order[p] = entry stored at CSC position p
        if order.size != len(base):
            raise ShapeError("RTI: duplicate constraint entries (internal pattern error)")
        pos = np.empty_like(order)
        pos[order] = np.arange(order.size)
        nnz = order.size

        def selector(
            entries: list[tuple[int, ...]], src: np.ndarray, n_src: int, gain: float
        ) -> ca.DM:
            e = np.array([t[0] for t in entries], dtype=np.int64)
            return ca.DM(sp.csc_matrix((np.full(e.size, gain), (pos[e], src)),
                                       shape=(nnz, n_src)))

        da = np.array(dyn_a, dtype=np.int64)
        db = np.array(dyn_b, dtype=np.int64)
        dc = np.array(cur, dtype=np.int64)
        # Linearisation points: K of the N steps; step k uses the last point at or before it.
        K = self.n_lin
        idx = [(p * N) // K for p in range(K)]
        pt = np.array([max(p for p in range(K) if idx[p] <= k) for k in range(N)])
        # Sources in column-major buffers: A (nx, nx K), B (nx, m K), xtraj (nx, N).
        Sa = selector(dyn_a, (pt[da[:, 1]] * nx + da[:, 3]) * nx + da[:, 2], nx * nx * K, -1.0)
        Sb = selector(dyn_b, (pt[db[:, 1]] * m_in + db[:, 3]) * nx + db[:, 2], nx * m_in * K,
                      -um / im)
        Sc = selector(cur, (dc[:, 1] - 1) * nx + dc[:, 2], nx * N, 2.0 / im)
        base_csc = np.asarray(base)[order]

        # --- symbolic QP data: one Function = one batched FJ.map(K) call plus the assembly.
        fj = self.model.jacobians(s.ts, substeps=s.substeps)
        expanded = s.linearization == "c" and not fj.is_a("SXFunction") and _expandable(fj)
        if expanded:
            # Scalar code for one point, called K times by the map's loop: ~1.6x faster than
            # the C of the MX graph for the 2x32 ICNDM (dense matrix products become scalar
            # operations; benchmarks/export_speed.py, "C-SX").
            fj = fj.expand()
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
        big = 1e30  # OSQP's infinity
        h = float(np.cos(np.pi / s.polygon_sides))  # facets at cos(pi / sides) u_max
        l_const_poly = np.full(N * M, -h)
        u_const_poly = np.full(N * M, h)
        q_expr = ca.DM(q0) + ca.mtimes(ca.DM(Qr), ref) + ca.mtimes(ca.DM(Qu), up)
        raw = ca.Function(
            "qp_raw", [x0, xt, ub, w, d, ref, up],
            [ax, c_dyn, cur_up, q_expr],
        )
        # --- static Ruiz equilibration, once, at a cold linearisation (x = u = w = 0): the
        # solver's own scaling would be recomputed at every matrix update (tens of us).
        zero = [np.zeros(a.shape) for a in (x0, xt, ub, w, d, ref, up)]
        ax0, c0, cu0, q_0 = (np.asarray(v).ravel() for v in raw(*zero))
        A0 = sp.csc_matrix((ax0, A.indices, A.indptr), shape=(m, nz))
        Dz, Ec, cost = _ruiz(sp.csc_matrix(P), q_0, A0)
        self._Dz, self._Ec, self._cost = Dz, Ec, cost
        sA = Ec[A0.tocoo().row] * Dz[A0.tocoo().col]  # CSC position p -> E_row D_col
        # (tocoo of a sorted CSC keeps the CSC order)
        Ed, Ep = Ec[: nx * N], Ec[nx * N : nx * N + N * M]
        Ei, Es = Ec[nx * N + N * M : nx * N + N * M + N], Ec[nx * N + N * M + N :]
        l_expr = ca.vertcat(ca.DM(Ed) * c_dyn, ca.DM(l_const_poly * Ep),
                            ca.DM(np.full(N, -big)),
                            ca.DM(np.zeros(N)))
        u_expr = ca.vertcat(ca.DM(Ed) * c_dyn, ca.DM(u_const_poly * Ep),
                            ca.DM(Ei) * cur_up, ca.DM(np.full(N, big)))
        del Es
        phys = ca.Function(
            "qp_phys", [x0, xt, ub, w, d, ref, up],
            [ca.DM(sA) * ax, l_expr, u_expr, ca.DM(cost * Dz) * q_expr],
        )

        # --- the per-sample entry point: the warm start (shifted previous solution, in the
        # solver's scaled variables) and the linearisation along it, in one call.
        def shift(blocks: list[tuple[int, int]], scale: np.ndarray) -> ca.DM:
            idx, off = [], 0
            for n, size in blocks:
                b = np.arange(off, off + n * size).reshape(n, size)
                idx.append(np.vstack([b[1:], b[-1:]]).ravel())
                off += n * size
            src = np.concatenate(idx)
            k = src.size
            return ca.DM(sp.csc_matrix((scale[src] / scale, (np.arange(k), src)), shape=(k, k)))

        Tz = shift([(N, nu), (N, nx), (N, 1)], Dz)
        Ty = shift([(N, nx), (N, M), (N, 1), (N, 1)], Ec)
        zp = ca.MX.sym("z_prev", nz)
        yp = ca.MX.sym("y_prev", m)
        mode = ca.MX.sym("mode")  # 0: cold, 1: new sample (shift), 2: SQP iteration (as is)
        z_cold = ca.vertcat(ca.repmat(up / um, N, 1), ca.repmat(x0 / im, N, 1),
                            ca.DM.zeros(N)) / ca.DM(Dz)
        z_lin = ca.if_else(mode == 0, z_cold, ca.if_else(mode == 1, ca.mtimes(Tz, zp), zp))
        y_ws = ca.if_else(mode == 1, ca.mtimes(Ty, yp),
                          ca.if_else(mode == 0, ca.DM.zeros(m), yp))
        zph = ca.DM(Dz) * z_lin
        ub_lin = ca.reshape(zph[:nU], nu, N) * um
        xt_lin = ca.reshape(zph[nU : nU + nX], nx, N) * im
        qp_out = phys(x0, xt_lin, ub_lin, w, d, ref, up)
        qpd = ca.Function(
            "qpdata", [x0, zp, yp, w, d, ref, up, mode], [*qp_out, z_lin, y_ws],
            ["x0", "z_prev", "y_prev", "w", "d", "ref", "u_prev", "mode"],
            ["Ax", "l", "u", "q", "z_ws", "y_ws"],
        )
        if s.linearization == "c":
            cdir = Path(s.codegen_dir) if s.codegen_dir else _default_codegen_dir()
            # -O1: for an expanded neural model (~10^5 scalar operations) it halves gcc's time
            # against -O3 at the same run time (measured on the shipped PMSM ICNDM).
            flags = ("-O1", "-fPIC", "-shared") if expanded else ("-O3", "-fPIC", "-shared")
            self._cqp = CompiledFunction(qpd, cdir, flags=flags)
            self._cf = CompiledFunction(self.F, cdir)
        else:
            self._qpd = qpd.expand() if _expandable(qpd) else qpd
        Ps = sp.csc_matrix(np.triu(cost * (Dz[:, None] * P * Dz[None, :])))
        zero = [np.zeros(nx), np.zeros(nz), np.zeros(m), np.zeros(ne), np.zeros(nx),
                np.zeros(nx), np.zeros(nu), 0.0]
        Ax0, l0, u0, qs0 = (np.asarray(v).ravel() for v in qpd(*zero)[:4])
        self._setup_args = (
            Ps, qs0, sp.csc_matrix((Ax0, A.indices, A.indptr), shape=(m, nz)), l0, u0,
            {
                "verbose": False,
                "eps_abs": s.osqp_eps_abs,
                "eps_rel": s.osqp_eps_rel,
                "max_iter": s.osqp_max_iter,
                "polishing": s.osqp_polishing,
                "warm_starting": True,
                "check_termination": s.osqp_check_termination,
                "check_dualgap": s.osqp_check_dualgap,
                "scaling": 0,  # scaled once above
                # A fixed interval: the default (0) adapts rho on wall-clock time, which would
                # make closed-loop runs depend on machine load.
                "adaptive_rho_interval": 25,
            },
        )
        self._new_qp()

    def _new_qp(self) -> None:
        """(Re)create the OSQP workspace: a reset run must not inherit an adapted rho."""
        P, q, A, lo, up, opts = self._setup_args
        self._qp = osqp.OSQP()
        self._qp.setup(P, q, A, lo, up, **opts)
        # Fast path: the extension object behind the Python wrapper (osqp 1.1) skips the
        # wrapper's per-call bookkeeping (~40 us per step); the public API is the fallback.
        self._raw = getattr(self._qp, "_solver", None)

    def _reset_solver(self) -> None:
        if hasattr(self, "_setup_args"):
            self._new_qp()
        self._zs: np.ndarray | None = None  # scaled primal of the last QP
        self._ys: np.ndarray | None = None  # scaled dual of the last QP
        # Bounded, so that a long closed loop does not grow memory with the diagnostics.
        keep = DIAGNOSTICS_KEPT
        self.timings: dict[str, deque[float]] = {
            k: deque(maxlen=keep) for k in ("linearize", "qp", "total")
        }
        self.qp_status: deque[int] = deque(maxlen=keep)  # OSQP status (1 solved, 7 max-iter)

    # ------------------------------------------------------------------ pieces
    def _predict(self, x: np.ndarray, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        if self.settings.linearization != "c":
            return super()._predict(x, u, w)
        xin, uin = self._cf.inputs
        xin[:, 0] = x
        uin[: self.nu, 0] = u
        uin[self.nu :, 0] = w
        self._cf()
        return self._cf.outputs[0][:, 0].copy()

    def _qp_data(
        self, x0: np.ndarray, z_prev: np.ndarray | None, y_prev: np.ndarray | None,
        w: np.ndarray, d: np.ndarray, ref: np.ndarray, u_prev: np.ndarray, mode: int,
    ) -> tuple[np.ndarray, ...]:
        """Warm start and QP data in one call: scaled ``(Ax, l, u, q, z_ws, y_ws)``.

        ``mode`` 0: cold start from ``x0`` and ``u_prev``; 1: a new sample, shift the previous
        solution ``z_prev``, ``y_prev`` one step; 2: an extra SQP iteration, linearise at
        ``z_prev`` as it is.
        """
        if self.settings.linearization == "c":
            ins = self._cqp.inputs
            ins[0][:, 0] = x0
            if z_prev is not None:
                ins[1][:, 0] = z_prev
                ins[2][:, 0] = y_prev
            ins[3][:, 0] = w
            ins[4][:, 0] = d
            ins[5][:, 0] = ref
            ins[6][:, 0] = u_prev
            ins[7][0, 0] = mode
            self._cqp()
            return tuple(o[:, 0] for o in self._cqp.outputs)
        zp = np.zeros(self.nz) if z_prev is None else z_prev
        yp = np.zeros(self.n_con) if y_prev is None else y_prev
        out = self._qpd(x0, zp, yp, w, d, ref, u_prev, float(mode))
        return tuple(np.asarray(o).ravel() for o in out)

    def _qp_solve(
        self, ax: np.ndarray, lo: np.ndarray, up: np.ndarray, q: np.ndarray | None,
        z0: np.ndarray | None, y0: np.ndarray | None,
    ) -> tuple[int, int, np.ndarray, np.ndarray]:
        """Load the values, warm start, solve: (status, iterations, scaled x, scaled y)."""
        raw = self._raw
        if raw is not None:
            raw.update_data_vec(q=q, l=lo, u=up)
            raw.update_data_mat(P_x=None, P_i=None, A_x=ax, A_i=None)
            if z0 is not None:
                raw.warm_start(z0, y0)
            raw.solve()
            info, sol = raw.info, raw.solution
            return int(info.status_val), int(info.iter), np.array(sol.x), np.array(sol.y)
        if q is None:
            self._qp.update(Ax=ax, l=lo, u=up)
        else:
            self._qp.update(q=q, Ax=ax, l=lo, u=up)
        if z0 is not None:
            self._qp.warm_start(x=z0, y=y0)
        res = self._qp.solve(raise_error=False)
        return int(res.info.status_val), int(res.info.iter), np.array(res.x), np.array(res.y)

    # ------------------------------------------------------------------ solve
    def _solve(
        self, x0: np.ndarray, u_prev: np.ndarray, w: np.ndarray, ref: np.ndarray, d: np.ndarray
    ) -> tuple[np.ndarray | None, int, dict[str, Any]]:
        pc = time.perf_counter
        t0 = pc()
        zs, ys = self._zs, self._ys
        mode = 0 if zs is None else 1
        t_lin = t_qp = 0.0
        iters = status = 0
        for it in range(self.settings.sqp_iterations + 1):
            t1 = pc()
            ax, lo, up, q, z_ws, y_ws = self._qp_data(x0, zs, ys, w, d, ref, u_prev, mode)
            t2 = pc()
            # Later SQP iterations: q is unchanged and OSQP continues from its last iterate.
            status, n_it, zs, ys = self._qp_solve(
                ax, lo, up, q if it == 0 else None, z_ws if it == 0 else None,
                y_ws if it == 0 else None,
            )
            t_lin += t2 - t1
            t_qp += pc() - t2
            iters += n_it
            mode = 2
            if status not in _OSQP_USABLE:
                break
        timings = self.timings
        timings["linearize"].append(t_lin)
        timings["qp"].append(t_qp)
        self.qp_status.append(status)
        info: dict[str, Any] = {"qp_status": status}
        if status not in _OSQP_USABLE or not np.isfinite(zs).all():
            info["message"] = f"osqp status {status}"
            timings["total"].append(pc() - t0)
            return None, iters, info
        self._zs, self._ys = zs, ys
        z = zs * self._Dz
        nU = self.nu * self.N
        plan = (z[:nU] * self.u_max).reshape(self.N, self.nu)
        info["message"] = "ok" if status == 1 else f"osqp status {status}"
        info["x_pred"] = (z[nU : nU + self.nx * self.N] * self.i_max).reshape(self.N, self.nx)
        timings["total"].append(pc() - t0)
        return plan, iters, info


def _expandable(f: ca.Function) -> bool:
    try:
        f.expand()
    except RuntimeError:
        return False
    return True


def _ruiz(
    P: sp.csc_matrix, q: np.ndarray, A: sp.csc_matrix, iters: int = 15
) -> tuple[np.ndarray, np.ndarray, float]:
    """Ruiz equilibration of the KKT matrix ``[P A'; A 0]`` and cost scaling (as OSQP does).

    Returns ``(D, E, c)``: the scaled problem has ``c D P D``, ``c D q``, ``E A D``, ``E l``,
    ``E u``; its solution maps back as ``x = D x'``, ``y = E y' / c``.
    """
    n, m = P.shape[0], A.shape[0]
    D, E, c = np.ones(n), np.ones(m), 1.0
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
