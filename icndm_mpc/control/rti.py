"""SQP/OSQP real-time-iteration MPC: the NMPC problem linearised once per sample.

Same problem as the NMPC, :class:`~icndm_mpc.control.ocp.TrackingOCP` (read its module
docstring), with three changes:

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
``l``, ``u``, ``q`` in OSQP's order; Python only passes them to OSQP's ``update``, ``warm_start``
and ``solve`` (the extension object's, or the public API's: ``_new_qp`` says why). The QP
construction is :mod:`icndm_mpc.control.rti_qp`; how it is evaluated (C or CasADi) is a
strategy of :mod:`icndm_mpc.control.linearization`.
With ``sqp_iterations > 0`` the model is relinearised around the new solution and the QP is
solved again (full SQP steps); the fixed point is a KKT point of the NMPC problem with the
polygon in place of the circle. ADMM meets the polygon only to its tolerance, so the applied
command is projected onto the circle (the same guard as the NMPC's).

This sample's circle radius (``SampleContext.u_max``) scales the polygon rows' bounds by
``u_now / u_max`` and ``current_tightening`` lowers the current rows' upper bounds to
``((i_max - c_k) / i_max)^2 + |xbar_k|^2`` (scaled): values of ``l`` and ``u`` only, the QP
pattern, the generated C and the Ruiz scaling stay as built.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import osqp
import scipy.sparse as sp

from icndm_mpc._validate import check_bool, check_int, positive
from icndm_mpc.control import rti_qp
from icndm_mpc.control.linearization import LINEARIZATIONS, make_linearization
from icndm_mpc.control.mpc_base import MPCBase, MPCSettings
from icndm_mpc.control.ocp import TrackingOCP
from icndm_mpc.errors import ConfigError, ShapeError

__all__ = ["BACKENDS", "RTISettings", "RTIController", "LINEARIZATIONS", "DIAGNOSTICS_KEPT",
           "make_rti"]

#: Where the RTI's sample runs: ``"c"`` the whole sample as one generated C function
#: (:class:`~icndm_mpc.ccontrol.CompiledRTIController`, the default), ``"python"`` this
#: module's :class:`RTIController` (the readable reference; the tests compare the two).
BACKENDS = ("c", "python")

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
    backend: str = "c"
    qp_form: str = "condensed"
    qp_solver: str = "osqp"
    daqp_max_iter: int = 1000

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.backend not in BACKENDS:
            raise ConfigError(f"backend: expected one of {BACKENDS}, got {self.backend!r}")
        # imported here: the compiled controller's package imports this module
        from icndm_mpc.ccontrol.qp import QP_FORMS, QP_SOLVERS

        if self.qp_form not in QP_FORMS:
            raise ConfigError(f"qp_form: expected one of {QP_FORMS}, got {self.qp_form!r}")
        if self.qp_solver not in QP_SOLVERS:
            raise ConfigError(f"qp_solver: expected one of {QP_SOLVERS}, got {self.qp_solver!r}")
        if self.qp_solver == "daqp" and self.qp_form != "condensed":
            # a dense active-set method: the sparse form's 50 x 120 would be solved densely
            raise ConfigError(f"qp_solver = 'daqp': expected qp_form = 'condensed', got "
                              f"{self.qp_form!r} (the sparse form needs qp_solver = 'osqp')")
        check_int(self.daqp_max_iter, "daqp_max_iter", 1)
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
    card
        The model card for ``current_tightening`` (default: ``model.card``).

    Notes
    -----
    ``timings`` (dict of deques of the last :data:`DIAGNOSTICS_KEPT` steps, seconds) records
    per step the QP data (linearisation and
    assembly), the QP (update, warm start, solve) and the total of the solve; ``qp_status`` the
    OSQP status per step (1 solved, 7 iteration limit: its iterate is still used). Both are
    cleared by :meth:`reset`.
    """

    name = "rti"
    #: Use OSQP's extension object directly when it has the expected methods (see _new_qp).
    osqp_fast_path: bool = True

    def __init__(
        self, model: Any, settings: RTISettings, u_max: float, i_max: float,
        card: Mapping[str, Any] | None = None,
    ) -> None:
        if not isinstance(settings, RTISettings):
            raise ConfigError(f"settings: expected RTISettings, got {type(settings).__name__}")
        super().__init__(model, settings, u_max, i_max, card)
        if self.nu != 2:
            raise ShapeError(
                f"model: the voltage polygon needs 2 manipulated inputs, got {self.nu}"
            )
        self.ocp = TrackingOCP.from_settings(settings, self.nx, self.nu, self.ne,
                                             self.u_max, self.i_max)
        self._build()

    # ------------------------------------------------------------------ build
    def _build(self) -> None:
        """Pattern, assembly, scaling, the per-sample Function, then the OSQP workspace."""
        s, N = self.settings, self.N
        if s.linearization_points > N:
            raise ConfigError(
                f"linearization_points: expected at most horizon = {N}, "
                f"got {s.linearization_points}"
            )
        self.n_lin = K = s.linearization_points or N
        ocp = self.ocp
        self.nz = ocp.n_z
        P, q0, Qr, Qu = ocp.quadratic_cost()  # OSQP: 0.5 z'Pz + q'z on scaled z = [U, X, S]
        pat = rti_qp.constraint_pattern(ocp, s.polygon_sides)
        self._row_cur = ocp.n_x + pat.n_facets * N
        self._rows_poly = slice(ocp.n_x, self._row_cur)
        self.n_con = pat.n_rows
        lay = rti_qp.csc_layout(pat, ocp.n_z)
        self.lin = make_linearization(s.linearization, s.codegen_dir)
        fj = self.lin.prepare_jacobian(self.model.jacobians(s.ts, substeps=s.substeps))
        raw = rti_qp.assembly_function(ocp, pat, lay, fj, K, int(self.model.n_inputs),
                                       (q0, Qr, Qu))
        Dz, Ec, cost, sA = self._scaling(P, raw, lay)
        # current_tightening: the scaled upper bounds of the current rows drop by E (1 - t_k^2)
        rows_cur = slice(self._row_cur, self._row_cur + N)
        self._cur_shift = (None if self.tube is None else
                           (rows_cur, Ec[rows_cur] * (1.0 - self.tube.scaled_sq)))
        phys = rti_qp.scaled_qp_function(ocp, pat, raw, (Dz, Ec, cost), sA)
        qpd = rti_qp.qpdata_function(ocp, pat, phys, Dz, Ec)
        self.lin.setup(qpd, self.F)
        self._setup_args = self._osqp_setup_args(P, qpd, lay, (Dz, cost))
        self._new_qp()

    def _scaling(
        self, P: np.ndarray, raw: rti_qp.QPExpressions, lay: rti_qp.CSCLayout
    ) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
        """Static Ruiz equilibration, once, at a cold linearisation (x = u = w = 0).

        The solver's own scaling would be recomputed at every matrix update (tens of us).
        Returns ``(D, E, c, sA)`` with ``sA`` the scale ``E_row D_col`` per CSC entry of A.
        """
        zero = [np.zeros(a.shape) for a in raw.inputs]
        ax0, _, _, q_0 = (np.asarray(v).ravel() for v in raw.function()(*zero))
        A0 = lay.matrix(ax0)
        Dz, Ec, cost = rti_qp.ruiz(sp.csc_matrix(P), q_0, A0)
        self._Dz, self._Ec, self._cost = Dz, Ec, cost
        coo = A0.tocoo()  # tocoo of a sorted CSC keeps the CSC order
        return Dz, Ec, cost, Ec[coo.row] * Dz[coo.col]

    def _osqp_setup_args(
        self, P: np.ndarray, qpd: Any, lay: rti_qp.CSCLayout, scaling: tuple[np.ndarray, float]
    ) -> tuple[Any, ...]:
        """``osqp.setup`` arguments: scaled P (upper triangle), cold QP data, settings."""
        s = self.settings
        Dz, cost = scaling
        nx, nu, ne = self.nx, self.nu, self.ne
        Ps = sp.csc_matrix(np.triu(cost * (Dz[:, None] * P * Dz[None, :])))
        zero = [np.zeros(nx), np.zeros(self.nz), np.zeros(self.n_con), np.zeros(ne),
                np.zeros(nx), np.zeros(nx), np.zeros(nu), 0.0]
        Ax0, l0, u0, qs0 = (np.asarray(v).ravel() for v in qpd(*zero)[:4])
        return (
            Ps, qs0, lay.matrix(Ax0), l0, u0,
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

    def _new_qp(self) -> None:
        """(Re)create the OSQP workspace: a reset run must not inherit an adapted rho."""
        P, q, A, lo, up, opts = self._setup_args
        self._qp = osqp.OSQP()
        self._qp.setup(P, q, A, lo, up, **opts)
        # The public API costs ~20 us more per step than the extension object behind it
        # (osqp 1.1: constant() lookups in update(), an info namespace in solve()); measured
        # with benchmarks/controller_step.py (shipped ICNDM, N = 10): median step 98-106 us
        # on the extension, 124 us on the public API, same numbers. So the extension is used
        # when it has the expected methods, the public API otherwise (tests run both).
        raw = getattr(self._qp, "_solver", None) if self.osqp_fast_path else None
        ok = raw is not None and all(
            hasattr(raw, a) for a in ("update_data_vec", "update_data_mat", "warm_start",
                                      "solve", "info", "solution"))
        self._raw = raw if ok else None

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
        return self.lin.predict(x, u, w)

    def _qp_data(
        self, x0: np.ndarray, z_prev: np.ndarray | None, y_prev: np.ndarray | None,
        w: np.ndarray, d: np.ndarray, ref: np.ndarray, u_prev: np.ndarray, mode: int,
    ) -> tuple[np.ndarray, ...]:
        """Warm start and QP data in one call: scaled ``(Ax, l, u, q, z_ws, y_ws)``.

        ``mode`` 0: cold start from ``x0`` and ``u_prev``; 1: a new sample, shift the previous
        solution ``z_prev``, ``y_prev`` one step; 2: an extra SQP iteration, linearise at
        ``z_prev`` as it is.
        """
        out = self.lin.qp_data(x0, z_prev, y_prev, w, d, ref, u_prev, mode)
        scale = self._u_now / self.u_max
        if scale != 1.0 or self._cur_shift is not None:
            ax, lo, up, *rest = out
            lo, up = lo.copy(), up.copy()
            if scale != 1.0:
                lo[self._rows_poly] *= scale
                up[self._rows_poly] *= scale
            if self._cur_shift is not None:
                rows, shift = self._cur_shift
                up[rows] -= shift
            out = (ax, lo, up, *rest)
        return out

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
        qp = self._qp
        if q is None:
            qp.update(Ax=ax, l=lo, u=up)
        else:
            qp.update(q=q, Ax=ax, l=lo, u=up)
        if z0 is not None:
            qp.warm_start(x=z0, y=y0)
        res = qp.solve(raise_error=False)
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


def make_rti(model: Any, settings: RTISettings, u_max: float, i_max: float,
             card: Mapping[str, Any] | None = None) -> Any:
    """The RTI controller of ``settings.backend`` (:data:`BACKENDS`).

    ``"c"``: :class:`~icndm_mpc.ccontrol.CompiledRTIController` in ``settings.qp_form``
    (generated, compiled and cached on first use); ``"python"``: :class:`RTIController`.
    Same settings, limits and model card (``current_tightening``) for both.

    Raises
    ------
    ConfigError
        If ``settings`` is not :class:`RTISettings` (or as the controllers raise).
    """
    if not isinstance(settings, RTISettings):
        raise ConfigError(f"settings: expected RTISettings, got {type(settings).__name__}")
    if settings.backend == "python":
        return RTIController(model, settings, u_max, i_max, card)
    from icndm_mpc.ccontrol import CompiledRTIController

    return CompiledRTIController(model, settings, u_max, i_max, form=settings.qp_form,
                                 card=card)
