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
construction is :func:`icndm_mpc.control.qp.build_qp` (the compiled controller's too, in its sparse
form); how it is evaluated (C or CasADi) is a
strategy of :mod:`icndm_mpc.control.linearization`.
With ``sqp_iterations > 0`` the model is relinearised around the new solution and the QP is
solved again (full SQP steps), until a stop rule holds: no input moved by more than
``sqp_tol`` from the last solution, or the model's own next state under the solution's first
input is within ``sqp_prediction_tol`` (A) of the QP's linearised one (the first QP's
included; the compiled step's rules); the fixed point is a KKT point of the NMPC problem with the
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
from typing import Any

import numpy as np
import osqp

from icndm_mpc._core.errors import ConfigError, ShapeError
from icndm_mpc.control.linearization import make_linearization
from icndm_mpc.control.mpc_base import MPCBase
from icndm_mpc.control.qp import build_qp
from icndm_mpc.control.settings import RTISettings, osqp_rho_interval

__all__ = ["RTIController", "DIAGNOSTICS_KEPT"]

# OSQP statuses whose iterate is used (max-iter: the ADMM iterate of a warm-started RTI step
# is still the best plan available; ``info["qp_status"]`` says so).
_OSQP_USABLE = (1, 2, 7)


#: Per-step diagnostics (``timings``, ``qp_status``) kept: the most recent samples only.
DIAGNOSTICS_KEPT = 10_000


class RTIController(MPCBase):
    """Real-time-iteration MPC: one linearisation and one sparse OSQP solve per sample, and up
    to ``sqp_iterations`` more where a stop rule (``sqp_tol``, ``sqp_prediction_tol``) is not
    met.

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
        self._build()

    # ------------------------------------------------------------------ build
    def _build(self) -> None:
        """The sparse QP of :func:`~icndm_mpc.control.qp.build_qp`, then the OSQP workspace.

        The compiled controller builds its QP with the same function: this class only
        evaluates it (generated C or CasADi, :mod:`~icndm_mpc.control.linearization`) and
        hands the values to OSQP.
        """
        s, N = self.settings, self.N
        qp = build_qp(self.model, s, self.u_max, self.i_max, "sparse")
        self.qp_form = qp
        self.nz, self.n_con = qp.n_z, qp.n_con
        self._Dz, self._Ec = qp.Dz, qp.Ec
        self._row_cur = qp.row_cur
        self._zero_z, self._zero_y = np.zeros(self.nz), np.zeros(self.n_con)
        self._xt_prev = np.zeros(self.nx * N)  # the sparse form linearises along z, not this
        # current_tightening: the scaled upper bounds of the current rows drop by E (1 - t_k^2)
        rows_cur = slice(self._row_cur, self._row_cur + N)
        self._cur_shift = (None if self.tube is None else
                           (rows_cur, qp.Ec[rows_cur] * (1.0 - self.tube.scaled_sq)))
        self.lin = make_linearization(s.linearization, s.codegen_dir)
        self.lin.setup(qp.fun, self.F)
        self._setup_args = (qp.P, qp.q, qp.A, qp.lower, qp.upper, {
            "verbose": False,
            "eps_abs": s.osqp_eps_abs,
            "eps_rel": s.osqp_eps_rel,
            "max_iter": s.osqp_max_iter,
            "polishing": s.osqp_polishing,
            "warm_starting": True,
            "check_termination": s.osqp_check_termination,
            "check_dualgap": s.osqp_check_dualgap,
            "scaling": 0,  # scaled once, in build_qp
            "adaptive_rho_interval": osqp_rho_interval(s),
        })
        self._new_qp()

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

    def _recover_solver(self) -> None:
        # a fresh OSQP (its rho adapted to the failed QP) and no warm start; diagnostics kept
        self._new_qp()
        self._zs = self._ys = None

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
        ``z_prev`` as it is. The polygon's bounds scale with this sample's voltage limit
        (``rho``, an input of the QP Function).
        """
        zp = self._zero_z if z_prev is None else z_prev
        yp = self._zero_y if y_prev is None else y_prev
        out = self.lin.qp_data((x0, zp, yp, self._xt_prev, w, d, ref, u_prev, float(mode),
                                self._u_now / self.u_max))
        ax, lo, up, q, z_ws, y_ws = out[1:7]
        if self._cur_shift is not None:
            rows, shift = self._cur_shift
            up = up.copy()
            up[rows] -= shift
        return ax, lo, up, q, z_ws, y_ws

    def _apply_tube(self, tube: Any) -> None:
        """The tube's shift of the current rows' upper bounds (adaptive tightening, the
        monitor's derating; ``None``: no shift)."""
        super()._apply_tube(tube)
        rows = slice(self._row_cur, self._row_cur + self.N)
        self._cur_shift = None if tube is None else (rows, self._Ec[rows] * (1.0 - tube.scaled_sq))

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

    def _prediction_gap(self, x0: np.ndarray, zs: np.ndarray, w: np.ndarray,
                        d: np.ndarray) -> float:
        """``|F(x0, u_0, w) + d - x_1|`` in A: the model's next state under the solution's
        first input against the QP's (linearised) one."""
        z = zs * self._Dz
        nU = self.nu * self.N
        u0 = z[: self.nu] * self.u_max
        x1 = z[nU : nU + self.nx] * self.i_max
        return float(np.linalg.norm(self._predict(x0, u0, w) + d - x1))

    # ------------------------------------------------------------------ solve
    def _solve(
        self, x0: np.ndarray, u_prev: np.ndarray, w: np.ndarray, ref: np.ndarray, d: np.ndarray
    ) -> tuple[np.ndarray | None, int, dict[str, Any]]:
        pc = time.perf_counter
        t0 = pc()
        zs, ys = self._zs, self._ys
        mode = 0 if zs is None else 1
        t_lin = t_qp = 0.0
        iters = status = qps = 0
        step, converged = 0.0, False
        nU = self.nu * self.N
        tol, pred_tol = self.settings.sqp_tol, self.settings.sqp_prediction_tol
        for it in range(self.settings.sqp_iterations + 1):
            t1 = pc()
            ax, lo, up, q, z_ws, y_ws = self._qp_data(x0, zs, ys, w, d, ref, u_prev, mode)
            # the point this QP is linearised at: the shifted plan, then the last solution
            z_lin = z_ws if it == 0 else zs
            t2 = pc()
            # Later SQP iterations: q is unchanged and OSQP continues from its last iterate.
            status, n_it, zs, ys = self._qp_solve(
                ax, lo, up, q if it == 0 else None, z_ws if it == 0 else None,
                y_ws if it == 0 else None,
            )
            t_lin += t2 - t1
            t_qp += pc() - t2
            iters += n_it
            qps += 1
            mode = 2
            if status not in _OSQP_USABLE:
                break
            # the largest input move from the linearisation point, a fraction of u_max (the
            # compiled step's rules): after the first QP, at most sqp_tol is converged
            step = float(np.max(np.abs((zs[:nU] - z_lin[:nU]) * self._Dz[:nU])))
            if tol > 0.0 and it > 0 and step <= tol:
                converged = True
                break
            # the model's own next state under the plan's first input against the QP's
            # linearised one: within sqp_prediction_tol the linearisation holds where the
            # tube's first stage is judged, and the iterations stop
            if pred_tol > 0.0 and self._prediction_gap(x0, zs, w, d) <= pred_tol:
                converged = True
                break
        timings = self.timings
        timings["linearize"].append(t_lin)
        timings["qp"].append(t_qp)
        self.qp_status.append(status)
        info: dict[str, Any] = {"qp_status": status, "qps": qps, "sqp_step": step,
                                "converged": converged}
        if status not in _OSQP_USABLE or not np.isfinite(zs).all():
            info["message"] = f"osqp status {status}"
            timings["total"].append(pc() - t0)
            return None, iters, info
        self._zs, self._ys = zs, ys
        z = zs * self._Dz
        plan = (z[:nU] * self.u_max).reshape(self.N, self.nu)
        info["message"] = "ok" if status == 1 else f"osqp status {status}"
        info["x_pred"] = (z[nU : nU + self.nx * self.N] * self.i_max).reshape(self.N, self.nx)
        timings["total"].append(pc() - t0)
        return plan, iters, info
