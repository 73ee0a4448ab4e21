"""SQP/OSQP real-time-iteration MPC: the NMPC problem linearised once per sample.

Same problem as :mod:`icndm_mpc.control.mpc` (read its module docstring), with three changes:

* the dynamics are linearised along the shifted previous solution with ONE batched call of
  ``FJ.map(N)`` (compiled C through ``ctypes`` by default, or the CasADi Function);
* the voltage circle becomes the inscribed regular polygon with ``polygon_sides`` sides
  (vertices on the circle), so every plan is feasible for the inverter;
* the soft current limit ``|x|^2 <= i_max^2 (1 + s)`` is linearised at the same trajectory.

The QP (Gauss-Newton Hessian = the exact cost Hessian, which is constant) is set up in ``osqp``
once at construction with every structurally non-zero entry present, so that each step only calls
``update(q=, l=, u=, Ax=)``, ``warm_start`` and ``solve``. With ``sqp_iterations > 0`` the model
is relinearised around the new solution and the QP solved again (full SQP steps); the fixed point
is a KKT point of the NMPC problem with the polygon in place of the circle.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
import osqp
import scipy.sparse as sp

from icndm_mpc._validate import positive
from icndm_mpc.control.mpc import MPCBase, _check_bool, _check_int, _validate_common
from icndm_mpc.errors import ConfigError, ExportError, ShapeError

__all__ = ["RTISettings", "RTIController", "CompiledFunction", "LINEARIZATIONS"]

#: How the batched Jacobians are evaluated: generated C via ctypes, or the CasADi Function.
LINEARIZATIONS = ("c", "casadi")

# OSQP statuses whose iterate is used (max-iter: the ADMM iterate of a warm-started RTI step
# is still the best plan available; ``info["qp_status"]`` says so).
_OSQP_USABLE = (1, 2, 7)


@dataclass(frozen=True)
class RTISettings:
    """Settings of :class:`RTIController` (``controllers/rti.toml`` documents every key).

    The horizon, weights, slack, delay and disturbance keys mean what they mean in
    :class:`~icndm_mpc.control.mpc.NMPCSettings`.
    """

    horizon: int = 10
    ts: float = 1e-4
    substeps: int = 1
    current_weights: tuple[float, ...] = (1.0, 1.0)
    move_weights: tuple[float, ...] = (1e-3, 1e-3)
    terminal_weights: tuple[float, ...] = (0.0, 0.0)
    slack_weight_linear: float = 100.0
    slack_weight_quadratic: float = 1000.0
    delay_compensation: bool = True
    disturbance_estimator: bool = True
    disturbance_gain: float = 0.2
    max_failures: int = 5
    sqp_iterations: int = 0
    polygon_sides: int = 16
    osqp_eps_abs: float = 1e-4
    osqp_eps_rel: float = 1e-4
    osqp_max_iter: int = 200
    osqp_polishing: bool = False
    osqp_check_termination: int = 5
    linearization: str = "c"
    codegen_dir: str = ""

    def __post_init__(self) -> None:
        _validate_common(self)
        _check_int(self.sqp_iterations, "sqp_iterations", 0)
        _check_int(self.polygon_sides, "polygon_sides", 4)
        positive(self.osqp_eps_abs, "osqp_eps_abs", allow_zero=True)
        positive(self.osqp_eps_rel, "osqp_eps_rel", allow_zero=True)
        if self.osqp_eps_abs == 0 and self.osqp_eps_rel == 0:
            raise ConfigError("osqp_eps_abs, osqp_eps_rel: expected at least one > 0, got both 0")
        _check_int(self.osqp_max_iter, "osqp_max_iter", 1)
        _check_bool(self.osqp_polishing, "osqp_polishing")
        _check_int(self.osqp_check_termination, "osqp_check_termination", 1)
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
    ``timings`` (dict of lists, seconds) records per step the linearisation, the QP (update,
    warm start, solve) and the total, for the step-time benchmark.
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
        M = s.polygon_sides
        ang = 2 * np.pi * np.arange(M) / M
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
        # Sources in column-major buffers: A (nx, nx N), B (nx, m N), xtraj (nx, N).
        Sa = selector(dyn_a, (da[:, 1] * nx + da[:, 3]) * nx + da[:, 2], nx * nx * N, -1.0)
        Sb = selector(dyn_b, (db[:, 1] * m_in + db[:, 3]) * nx + db[:, 2], nx * m_in * N,
                      -um / im)
        Sc = selector(cur, (dc[:, 1] - 1) * nx + dc[:, 2], nx * N, 2.0 / im)
        base_csc = np.asarray(base)[order]

        # --- symbolic QP data: one Function = one batched FJ.map(N) call plus the assembly.
        FJm = self.model.jacobians(s.ts, substeps=s.substeps).map(N)
        x0 = ca.MX.sym("x0", nx)
        xt = ca.MX.sym("xtraj", nx, N)
        ub = ca.MX.sym("ubar", nu, N)
        w = ca.MX.sym("w", ne)
        d = ca.MX.sym("d", nx)
        ref = ca.MX.sym("ref", nx)
        up = ca.MX.sym("u_prev", nu)
        xbar = ca.horzcat(x0, xt[:, : N - 1])
        Fb, Ab, Bb = FJm(xbar, ca.vertcat(ub, ca.repmat(w, 1, N)))
        ax = ca.DM(base_csc) + ca.mtimes(Sa, ca.vec(Ab)) + ca.mtimes(Sb, ca.vec(Bb)) \
            + ca.mtimes(Sc, ca.vec(xt))
        cs = []
        for k in range(N):
            ck = Fb[:, k] + d - ca.mtimes(Bb[:, k * m_in : k * m_in + nu], ub[:, k])
            if k > 0:
                ck = ck - ca.mtimes(Ab[:, k * nx : (k + 1) * nx], xbar[:, k])
            cs.append(ck / im)
        c_dyn = ca.vertcat(*cs)
        cur_up = 1.0 + ca.sum1((xt / im) ** 2).T
        big = 1e30  # OSQP's infinity
        h = float(np.cos(np.pi / M))  # inscribed polygon: facets at cos(pi/M) u_max
        l_const_poly = np.full(N * M, -big)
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
        l_expr = ca.vertcat(ca.DM(Ed) * c_dyn, ca.DM(l_const_poly), ca.DM(np.full(N, -big)),
                            ca.DM(np.zeros(N)))
        u_expr = ca.vertcat(ca.DM(Ed) * c_dyn, ca.DM(u_const_poly * Ep),
                            ca.DM(Ei) * cur_up, ca.DM(np.full(N, big)))
        del Es
        qpd = ca.Function(
            "qpdata", [x0, xt, ub, w, d, ref, up],
            [ca.DM(sA) * ax, l_expr, u_expr, ca.DM(cost * Dz) * q_expr],
            ["x0", "xtraj", "ubar", "w", "d", "ref", "u_prev"], ["Ax", "l", "u", "q"],
        )
        if s.linearization == "c":
            cdir = Path(s.codegen_dir) if s.codegen_dir else _default_codegen_dir()
            self._cqp = CompiledFunction(qpd, cdir)
            self._cf2 = CompiledFunction(self.F.map(2), cdir)
        else:
            self._qpd = qpd.expand() if _expandable(qpd) else qpd
        Ps = sp.csc_matrix(np.triu(cost * (Dz[:, None] * P * Dz[None, :])))
        Ax0, l0, u0, qs0 = (np.asarray(v).ravel() for v in qpd(*zero))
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
                "scaling": 0,  # scaled once above
                # A fixed interval: the default (0) adapts rho on wall-clock time, which would
                # make closed-loop runs depend on machine load.
                "adaptive_rho_interval": 25,
            },
        )
        self._new_qp()

        def shift(blocks: list[tuple[int, int]]) -> np.ndarray:
            idx, off = [], 0
            for n, size in blocks:
                b = np.arange(off, off + n * size).reshape(n, size)
                idx.append(np.vstack([b[1:], b[-1:]]).ravel())
                off += n * size
            return np.concatenate(idx)

        self._zshift = shift([(N, nu), (N, nx), (N, 1)])
        self._yshift = shift([(N, nx), (N, M), (N, 1), (N, 1)])
        self._zratio = Dz[self._zshift] / Dz
        self._yratio = Ec[self._yshift] / Ec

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
        self.timings: dict[str, list[float]] = {"linearize": [], "qp": [], "total": []}

    # ------------------------------------------------------------------ pieces
    def _predict_pair(
        self, xa: np.ndarray, ua: np.ndarray, xb: np.ndarray, ub: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        if self.settings.linearization != "c":
            return super()._predict_pair(xa, ua, xb, ub)
        xin, uin = self._cf2.inputs
        xin[:, 0], xin[:, 1], uin[:, 0], uin[:, 1] = xa, xb, ua, ub
        self._cf2()
        out = self._cf2.outputs[0]
        return out[:, 0].copy(), out[:, 1].copy()

    def _qp_data(
        self, x0: np.ndarray, xtraj: np.ndarray, ubar: np.ndarray, w: np.ndarray,
        d: np.ndarray, ref: np.ndarray, u_prev: np.ndarray,
    ) -> tuple[np.ndarray, ...]:
        """Linearise at ``x_k = [x0, xtraj[:, :-1]]``, ``u_k = ubar``: scaled (Ax, l, u, q)."""
        if self.settings.linearization == "c":
            ins = self._cqp.inputs
            ins[0][:, 0] = x0
            ins[1][:] = xtraj
            ins[2][:] = ubar
            ins[3][:, 0] = w
            ins[4][:, 0] = d
            ins[5][:, 0] = ref
            ins[6][:, 0] = u_prev
            self._cqp()
            return tuple(o.ravel(order="F") for o in self._cqp.outputs)
        out = self._qpd(x0, xtraj, ubar, w, d, ref, u_prev)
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
        t0 = time.perf_counter()
        N, nx, nu = self.N, self.nx, self.nu
        nU, nX = nu * N, nx * N
        im, um, Dz = self.i_max, self.u_max, self._Dz
        if self._zs is None:
            z = np.concatenate([np.tile(u_prev / um, N), np.tile(x0 / im, N), np.zeros(N)])
            zs0: np.ndarray | None = z / Dz
            ys0: np.ndarray | None = np.zeros(self.n_con)
        else:
            zs0 = self._zs[self._zshift] * self._zratio
            ys0 = self._ys[self._yshift] * self._yratio
            z = zs0 * Dz
        ubar = z[:nU].reshape(N, nu).T * um
        xtraj = z[nU : nU + nX].reshape(N, nx).T * im
        t_lin = t_qp = 0.0
        iters = status = 0
        zs = ys = None
        for it in range(self.settings.sqp_iterations + 1):
            t1 = time.perf_counter()
            ax, lo, up, q = self._qp_data(x0, xtraj, ubar, w, d, ref, u_prev)
            t2 = time.perf_counter()
            # Later SQP iterations: same q, OSQP's own warm start (the last iterate).
            status, n_it, zs, ys = self._qp_solve(
                ax, lo, up, q if it == 0 else None, zs0 if it == 0 else None,
                ys0 if it == 0 else None,
            )
            t3 = time.perf_counter()
            t_lin += t2 - t1
            t_qp += t3 - t2
            iters += n_it
            if status not in _OSQP_USABLE or not np.all(np.isfinite(zs)):
                break
            z = zs * Dz
            ubar = z[:nU].reshape(N, nu).T * um
            xtraj = z[nU : nU + nX].reshape(N, nx).T * im
        info: dict[str, Any] = {"qp_status": status}
        self.timings["linearize"].append(t_lin)
        self.timings["qp"].append(t_qp)
        self.timings["total"].append(time.perf_counter() - t0)
        if status not in _OSQP_USABLE or zs is None or not np.all(np.isfinite(zs)):
            info["message"] = f"osqp status {status}"
            return None, iters, info
        self._zs, self._ys = zs, ys
        info["message"] = "ok" if status == 1 else f"osqp status {status}"
        info["x_pred"] = xtraj.T.copy()
        return ubar.T.copy(), iters, info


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
