"""Nonlinear MPC of the PMSM currents: multiple shooting over the exported discrete model.

The optimisation problem (shared with :mod:`icndm_mpc.control.rti`, which linearises it):

* decision variables, scaled by the limits: inputs ``U_0..U_{N-1}`` (``v / u_max``), states
  ``X_1..X_N`` (``i / i_max``) and one current-limit slack ``s_k >= 0`` per predicted step;
* dynamics ``x_{k+1} = F(x_k, [u_k, w]) + d`` with ``x_0`` the measured (or, with delay
  compensation, one-step-predicted) current, ``w`` the measured speed held over the horizon and
  ``d`` the disturbance estimate (:mod:`icndm_mpc.control.disturbance`);
* cost ``sum_k q.(x_k - r)^2 + sum_k rho.(u_k - u_{k-1})^2 + qN.(x_N - r)^2
  + sum_k (c1 s_k + c2 s_k^2)`` on scaled quantities, ``u_{-1}`` the last issued command;
* voltage circle ``|u_k| <= u_max`` hard, current limit ``|x_k|^2 <= i_max^2 (1 + s_k)`` soft.

Only moves are penalised, not the input itself, so a reachable constant reference is tracked
without offset.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from icndm_mpc._validate import as_array, positive
from icndm_mpc.control.base import Action, Controller
from icndm_mpc.control.disturbance import DisturbanceEstimator
from icndm_mpc.errors import ConfigError, ShapeError, SolverError

__all__ = ["MPCSettings", "NMPCSettings", "NMPC", "NMPC_SOLVERS", "MPCBase"]

#: Solvers the NMPC accepts: interior point (ipopt) or CasADi's SQP with the qrqp QP solver.
NMPC_SOLVERS = ("ipopt", "sqpmethod")
#: Hessian of the Lagrangian: exact (second derivatives of the model) or a quasi-Newton
#: ("limited-memory") approximation that needs only first derivatives of the model.
NMPC_HESSIANS = ("exact", "limited-memory")


def _check_int(value: Any, name: str, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ConfigError(f"{name}: expected an int >= {low}, got {value!r}")
    return value


def _check_bool(value: Any, name: str) -> bool:
    if not isinstance(value, bool):
        raise ConfigError(f"{name}: expected true or false, got {value!r}")
    return value


def _check_weights(value: Any, name: str) -> tuple[float, ...]:
    if not isinstance(value, tuple | list) or len(value) == 0:
        raise ConfigError(f"{name}: expected a non-empty list of weights, got {value!r}")
    return tuple(positive(v, f"{name}[{i}]", allow_zero=True) for i, v in enumerate(value))


def _vec(value: Any, name: str, n: int) -> np.ndarray:
    """``as_array(value, name, (n,))`` with a fast path for float64 vectors (hot loop)."""
    if type(value) is np.ndarray and value.shape == (n,) and value.dtype == np.float64:
        items = value.tolist()  # per-element math.isfinite beats numpy for n = 1..3
        if all(map(math.isfinite, items)):
            return np.array(items)  # a copy: callers may reuse their buffer
    return as_array(value, name, (n,))


def _validate_common(s: Any) -> None:
    """Checks of :class:`MPCSettings` (run in its ``__post_init__``)."""
    _check_int(s.horizon, "horizon", 1)
    positive(s.ts, "ts")
    _check_int(s.substeps, "substeps", 1)
    q = _check_weights(s.current_weights, "current_weights")
    r = _check_weights(s.move_weights, "move_weights")
    t = _check_weights(s.terminal_weights, "terminal_weights")
    if len(t) != len(q):
        raise ConfigError(
            f"terminal_weights: expected {len(q)} entries (as current_weights), got {len(t)}"
        )
    if not any(v > 0 for v in q):
        raise ConfigError(f"current_weights: expected at least one weight > 0, got {q}")
    if not all(v > 0 for v in r):
        # Strictly positive move weights keep the QP/NLP Hessian positive definite in u.
        raise ConfigError(f"move_weights: expected every weight > 0, got {r}")
    positive(s.slack_weight_linear, "slack_weight_linear", allow_zero=True)
    positive(s.slack_weight_quadratic, "slack_weight_quadratic")
    _check_bool(s.delay_compensation, "delay_compensation")
    _check_bool(s.disturbance_estimator, "disturbance_estimator")
    a = positive(s.disturbance_gain, "disturbance_gain")
    if a > 1.0:
        raise ConfigError(f"disturbance_gain: expected a value in (0, 1], got {a!r}")
    _check_int(s.max_failures, "max_failures", 1)
    # Store tuples (from_mapping already converts lists; direct construction may pass lists).
    object.__setattr__(s, "current_weights", q)
    object.__setattr__(s, "move_weights", r)
    object.__setattr__(s, "terminal_weights", t)


@dataclass(frozen=True)
class MPCSettings:
    """Settings shared by every MPC variant (:class:`NMPCSettings`, ``RTISettings``).

    Weights act on quantities scaled by the limits: current error ``(i - i*) / i_max`` per axis,
    input moves ``(v_k - v_{k-1}) / u_max`` per axis, slack ``s = |i|^2 / i_max^2 - 1``.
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

    def __post_init__(self) -> None:
        _validate_common(self)


@dataclass(frozen=True)
class NMPCSettings(MPCSettings):
    """Settings of :class:`NMPC` (``controllers/nmpc.toml`` documents every key)."""

    solver: str = "ipopt"
    hessian: str = "exact"
    max_iter: int = 100
    tol: float = 1e-8

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.solver not in NMPC_SOLVERS:
            raise ConfigError(f"solver: expected one of {NMPC_SOLVERS}, got {self.solver!r}")
        if self.hessian not in NMPC_HESSIANS:
            raise ConfigError(f"hessian: expected one of {NMPC_HESSIANS}, got {self.hessian!r}")
        _check_int(self.max_iter, "max_iter", 1)
        positive(self.tol, "tol")


class MPCBase(Controller):
    """Bookkeeping shared by the NMPC and the RTI: checks, delay, disturbance, fallback.

    Subclasses implement :meth:`_solve` (one optimisation from a given initial state) and may
    override :meth:`_predict` (the model's one-step prediction, without the disturbance).

    Fallback: when :meth:`_solve` fails or returns non-finite values, the controller applies the
    next input of the previous plan (shifted once per failed step; the last command once the plan
    is used up, i.e. zero voltage change) and flags the step ``"fallback"``. The
    ``max_failures``-th failure in a row raises :class:`SolverError`. Tests inject failures with
    :meth:`fail_next`.
    """

    name = "mpc"

    def __init__(self, model: Any, settings: Any, u_max: float, i_max: float) -> None:
        for attr in ("n_states", "n_inputs", "n_exogenous", "discrete"):
            if not hasattr(model, attr):
                raise ConfigError(
                    f"model: expected a PredictionModel with {attr!r}, got {type(model).__name__}"
                )
        self.model = model
        self.settings = settings
        self.u_max = positive(u_max, "u_max")
        self.i_max = positive(i_max, "i_max")
        self.nx = int(model.n_states)
        self.ne = int(model.n_exogenous)
        self.nu = int(model.n_inputs) - self.ne
        if self.nu < 1:
            raise ShapeError(
                f"model: expected at least one manipulated input, got n_inputs={model.n_inputs}"
                f" with n_exogenous={model.n_exogenous}"
            )
        if len(settings.current_weights) != self.nx:
            raise ConfigError(
                f"current_weights: expected {self.nx} entries (one per state), "
                f"got {len(settings.current_weights)}"
            )
        if len(settings.move_weights) != self.nu:
            raise ConfigError(
                f"move_weights: expected {self.nu} entries (one per manipulated input), "
                f"got {len(settings.move_weights)}"
            )
        self.N = settings.horizon
        self.F = model.discrete(settings.ts, substeps=settings.substeps)
        self.estimator = DisturbanceEstimator(
            self.nx, settings.disturbance_gain, settings.disturbance_estimator
        )
        self._inject = 0
        self.reset()

    # ----------------------------------------------------------------- state
    def reset(self) -> None:
        """Forget warm starts, the disturbance estimate, past commands and failure counts."""
        self.estimator.reset()
        self._u_last = np.zeros(self.nu)  # command issued at the previous sample
        self._u_applied = np.zeros(self.nu)  # input the plant applies on [t_k, t_k+1)
        self._y_prev: np.ndarray | None = None
        self._pred_next = np.zeros(self.nx)  # F(y_k, [u applied on [t_k, t_k+1), w_k])
        self._w_prev: np.ndarray | None = None
        self._plan: np.ndarray | None = None  # (N, nu) physical inputs of the last solve
        self._plan_pos = 0  # index of the plan entry applied last
        self._failures = 0
        self._reset_solver()

    def fail_next(self, n: int = 1) -> None:
        """Test hook: treat the next ``n`` solves as failed (the solver is not called).

        The count survives :meth:`reset`, so it can be armed before a ``closed_loop`` run.
        """
        self._inject = _check_int(n, "n", 0)

    # ----------------------------------------------------------- subclasses
    def _reset_solver(self) -> None:
        """Drop warm-start data (subclasses)."""

    def _solve(
        self, x0: np.ndarray, u_prev: np.ndarray, w: np.ndarray, ref: np.ndarray, d: np.ndarray
    ) -> tuple[np.ndarray | None, int, dict[str, Any]]:
        """Return ``(plan (N, nu) physical or None on failure, iterations, info)``."""
        raise NotImplementedError

    def _predict(self, x: np.ndarray, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        """One step of the model without disturbance, ``F(x, [u, w])``."""
        return np.asarray(self.F(x, np.concatenate([u, w]))).ravel()

    # ------------------------------------------------------------------ step
    def step(
        self, measurement: np.ndarray, reference: np.ndarray, exogenous: np.ndarray
    ) -> Action:
        """One sample: estimate, predict the delay, optimise, fall back if needed.

        Parameters
        ----------
        measurement
            Measured currents ``[i_d, i_q]`` (A), shape (n_states,), finite.
        reference
            Current reference (A), shape (n_states,), finite.
        exogenous
            Measured speed ``[omega_e]`` (rad/s), shape (n_exogenous,), finite.

        Returns
        -------
        Action
            ``u`` the voltage command (V), inside the circle ``|u| <= u_max``.

        Raises
        ------
        ShapeError, NonFiniteError
            On a wrongly shaped or non-finite argument.
        SolverError
            On the ``max_failures``-th failed solve in a row.
        """
        t0 = time.perf_counter()
        y = _vec(measurement, "measurement", self.nx)
        ref = _vec(reference, "reference", self.nx)
        w = _vec(exogenous, "exogenous", self.ne)
        s = self.settings
        est = self.estimator
        need_dist = est.enabled and self._y_prev is not None
        if s.delay_compensation:
            # With a one-step computation delay the command computed now acts from t_{k+1}:
            # start the horizon at the prediction of x_{k+1}; the plant applies u_last on
            # [t_k, t_{k+1}). The same prediction is the estimator's at the next sample.
            if need_dist:
                est.update(y, self._pred_next)
            pred_now = self._predict(y, self._u_last, w)
            d = est.value
            x0 = pred_now + d
        else:
            if need_dist:
                est.update(y, self._predict(self._y_prev, self._u_applied, self._w_prev))
            d = est.value
            x0 = y
        if self._inject > 0:
            self._inject -= 1
            plan, iters, info = None, 0, {"message": "injected failure (fail_next)"}
        else:
            plan, iters, info = self._solve(x0, self._u_last, w, ref, d)
            if plan is not None and not np.isfinite(plan).all():
                plan, info = None, {**info, "message": "non-finite solution"}
        if plan is None:
            self._failures += 1
            if self._failures >= s.max_failures:
                raise SolverError(
                    f"{self.name}: expected at most {s.max_failures - 1} failed solves in a row, "
                    f"got {self._failures} (last: {info.get('message', 'unknown')})"
                )
            if self._plan is not None and self._plan_pos + 1 < self.N:
                self._plan_pos += 1
                u = self._plan[self._plan_pos].copy()
            else:
                u = self._u_last.copy()  # plan used up: zero voltage change
            status = "fallback"
        else:
            self._failures = 0
            self._plan, self._plan_pos = plan, 0
            u = plan[0].copy()
            status = "ok"
        # Guard against solver tolerance: never command outside the circle.
        norm = math.sqrt(float(u @ u))
        if norm > self.u_max:
            u *= self.u_max / norm
        if s.delay_compensation:
            self._pred_next = pred_now
        self._u_applied = self._u_last if s.delay_compensation else u
        self._u_last = u
        self._y_prev, self._w_prev = y, w
        info = {**info, "disturbance": d, "x0": x0}
        return Action(u.copy(), status, int(iters), time.perf_counter() - t0, info)


class NMPC(MPCBase):
    """Multiple-shooting NMPC on a :class:`~icndm_mpc.export.PredictionModel`.

    Parameters
    ----------
    model
        Prediction model with ``discrete(ts, substeps)`` -> ``F(x, u) -> x_next`` whose trailing
        ``n_exogenous`` inputs are measured (PMSM: ``u = [v_d, v_q, omega_e]``).
    settings
        :class:`NMPCSettings`.
    u_max
        Radius of the voltage circle (V), ``U_dc / sqrt(3)``.
    i_max
        Current limit (A), enforced softly.

    Notes
    -----
    The NLP and its solver are built once here; each step only passes parameters
    ``p = [x0, u_prev, w, ref, d]`` and the shifted previous primal/dual solution.
    """

    name = "nmpc"

    def __init__(
        self, model: Any, settings: NMPCSettings, u_max: float, i_max: float
    ) -> None:
        if not isinstance(settings, NMPCSettings):
            raise ConfigError(f"settings: expected NMPCSettings, got {type(settings).__name__}")
        super().__init__(model, settings, u_max, i_max)
        self._build()

    def _build(self) -> None:
        s, N, nx, nu, ne = self.settings, self.N, self.nx, self.nu, self.ne
        U = ca.MX.sym("U", nu, N)
        X = ca.MX.sym("X", nx, N)
        S = ca.MX.sym("S", 1, N)
        p = ca.MX.sym("p", nx + nu + ne + nx + nx)
        x0, up = p[:nx], p[nx : nx + nu]
        w = p[nx + nu : nx + nu + ne]
        ref = p[nx + nu + ne : 2 * nx + nu + ne]
        d = p[2 * nx + nu + ne :]
        xs = ca.horzcat(x0 / self.i_max, X[:, : N - 1]) * self.i_max
        us = ca.vertcat(U * self.u_max, ca.repmat(w, 1, N))
        xn = self.F.map(N)(xs, us)
        g_dyn = (xn + ca.repmat(d, 1, N)) / self.i_max - X
        g_v = ca.sum1(U**2)
        g_i = ca.sum1(X**2) - S
        q = ca.DM(s.current_weights)
        r = ca.DM(s.move_weights)
        qn = ca.DM(s.terminal_weights)
        e = X - ca.repmat(ref / self.i_max, 1, N)
        du = U - ca.horzcat(up / self.u_max, U[:, : N - 1])
        cost = (
            ca.sum2(ca.sum1(ca.repmat(q, 1, N) * e**2))
            + ca.sum2(ca.sum1(ca.repmat(r, 1, N) * du**2))
            + ca.sum1(qn * e[:, N - 1] ** 2)
            + s.slack_weight_linear * ca.sum2(S)
            + s.slack_weight_quadratic * ca.sum2(S**2)
        )
        wv = ca.vertcat(ca.vec(U), ca.vec(X), ca.vec(S))
        g = ca.vertcat(ca.vec(g_dyn), ca.vec(g_v), ca.vec(g_i))
        nlp = {"x": wv, "p": p, "f": cost, "g": g}
        inf = np.inf
        self._lbx = np.concatenate([-np.ones(nu * N), np.full(nx * N, -inf), np.zeros(N)])
        self._ubx = np.concatenate([np.ones(nu * N), np.full(nx * N, inf), np.full(N, inf)])
        self._lbg = np.concatenate([np.zeros(nx * N), np.full(2 * N, -inf)])
        self._ubg = np.concatenate([np.zeros(nx * N), np.ones(2 * N)])
        if s.solver == "ipopt":
            opts: dict[str, Any] = {
                "ipopt": {
                    "print_level": 0,
                    "sb": "yes",
                    "tol": s.tol,
                    "max_iter": s.max_iter,
                    "warm_start_init_point": "yes",
                    "warm_start_bound_push": 1e-9,
                    "warm_start_mult_bound_push": 1e-9,
                    "mu_init": 1e-4,
                    "hessian_approximation": s.hessian,
                },
                "print_time": False,
            }
        else:
            opts = {
                "qpsol": "qrqp",
                "qpsol_options": {"print_iter": False, "print_header": False, "print_info": False,
                                  "error_on_fail": False},
                "print_header": False,
                "print_iteration": False,
                "print_status": False,
                "print_time": False,
                "max_iter": s.max_iter,
                "tol_pr": s.tol,
                "tol_du": s.tol,
                "convexify_strategy": "regularize",
                "hessian_approximation": s.hessian,
                "error_on_fail": False,
            }
        # Scalar (SX) models are expanded into one SX NLP (fastest for the physics models); MX
        # models with dense weight matrices stay MX: measured ~2x faster per step than
        # expanded for the 2x32 ICNDM, identical solutions.
        expand = getattr(self.model, "symbolic", "SX") == "SX"
        try:
            self._solver = ca.nlpsol("nmpc", s.solver, nlp, {**opts, "expand": expand})
        except RuntimeError:
            # Models with operations SX cannot represent stay MX (slower, same result).
            self._solver = ca.nlpsol("nmpc", s.solver, nlp, opts)
        self._nw, self._ng = wv.shape[0], g.shape[0]

    def _reset_solver(self) -> None:
        self._w0: np.ndarray | None = None
        self._lam_x0: np.ndarray | None = None
        self._lam_g0: np.ndarray | None = None

    def _initial_guess(self, x0: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
        """Shift the previous solution by one step (repeat its last entry); cold: hold."""
        N, nx, nu = self.N, self.nx, self.nu
        if self._w0 is None:
            U = np.tile(u_prev / self.u_max, N)
            X = np.tile(x0 / self.i_max, N)
            return np.concatenate([U, X, np.zeros(N)])
        w = self._w0
        U = w[: nu * N].reshape(N, nu)
        X = w[nu * N : (nu + nx) * N].reshape(N, nx)
        S = w[(nu + nx) * N :]
        U = np.vstack([U[1:], U[-1:]])
        X = np.vstack([X[1:], X[-1:]])
        S = np.concatenate([S[1:], S[-1:]])
        return np.concatenate([U.ravel(), X.ravel(), S])

    @staticmethod
    def _shift_blocks(v: np.ndarray, sizes: list[tuple[int, int]]) -> np.ndarray:
        """Shift each (N, k) block of ``v`` one step forward (multipliers for warm start)."""
        out, i = [], 0
        for n, k in sizes:
            b = v[i : i + n * k].reshape(n, k)
            out.append(np.vstack([b[1:], b[-1:]]).ravel())
            i += n * k
        return np.concatenate(out)

    def _solve(
        self, x0: np.ndarray, u_prev: np.ndarray, w: np.ndarray, ref: np.ndarray, d: np.ndarray
    ) -> tuple[np.ndarray | None, int, dict[str, Any]]:
        N, nx, nu = self.N, self.nx, self.nu
        p = np.concatenate([x0, u_prev, w, ref, d])
        args: dict[str, Any] = {
            "x0": self._initial_guess(x0, u_prev),
            "p": p,
            "lbx": self._lbx,
            "ubx": self._ubx,
            "lbg": self._lbg,
            "ubg": self._ubg,
        }
        if self._lam_x0 is not None:
            args["lam_x0"] = self._shift_blocks(self._lam_x0, [(N, nu), (N, nx), (N, 1)])
            args["lam_g0"] = self._shift_blocks(self._lam_g0, [(N, nx), (N, 1), (N, 1)])
        try:
            sol = self._solver(**args)
        except RuntimeError as exc:  # casadi raises on evaluation errors (NaN in the model)
            return None, 0, {"message": f"solver raised: {exc}"}
        stats = self._solver.stats()
        iters = int(stats.get("iter_count", 0))
        msg = str(stats.get("return_status", ""))
        wsol = np.asarray(sol["x"]).ravel()
        if not stats.get("success", False) or not np.all(np.isfinite(wsol)):
            return None, iters, {"message": msg}
        self._w0 = wsol
        self._lam_x0 = np.asarray(sol["lam_x"]).ravel()
        self._lam_g0 = np.asarray(sol["lam_g"]).ravel()
        plan = wsol[: nu * N].reshape(N, nu) * self.u_max
        X = wsol[nu * N : (nu + nx) * N].reshape(N, nx) * self.i_max
        return plan, iters, {"message": msg, "cost": float(sol["f"]), "x_pred": X}

