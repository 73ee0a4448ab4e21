"""The tracking optimal control problem that every MPC of the package solves.

One description, consumed by the NMPC (:mod:`icndm_mpc.control.mpc`, symbolically) and the RTI
(:mod:`icndm_mpc.control.rti`, as a sparse QP):

* decision variables, scaled by the limits: inputs ``U_0..U_{N-1}`` (``v / u_max``), states
  ``X_1..X_N`` (``i / i_max``) and one current-limit slack ``s_k >= 0`` per predicted step,
  stacked as ``z = [vec U, vec X, S]`` (:meth:`TrackingOCP.iU`, ``iX``, ``iS``);
* dynamics ``x_{k+1} = F(x_k, [u_k, w]) + d`` with ``x_0`` the measured (or, with delay
  compensation, one-step-predicted) current, ``w`` the measured speed held over the horizon and
  ``d`` the disturbance estimate (:mod:`icndm_mpc.control.disturbance`);
* cost ``sum_k q.(x_k - r)^2 + sum_k rho.(u_k - u_{k-1})^2 + qN.(x_N - r)^2
  + sum_k (c1 s_k + c2 s_k^2)`` on scaled quantities, ``u_{-1}`` the last issued command
  (:meth:`TrackingOCP.cost`, and as ``0.5 z'Pz + q'z``: :meth:`TrackingOCP.quadratic_cost`);
* voltage circle ``|u_k| <= u_max`` hard (the RTI: the inscribed regular polygon,
  :meth:`TrackingOCP.polygon`), current limit ``|x_k|^2 <= i_max^2 (1 + s_k)`` soft.

Only moves are penalised, not the input itself, so a reachable constant reference is tracked
without offset.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

__all__ = ["TrackingOCP"]


@dataclass(frozen=True)
class TrackingOCP:
    """Sizes, limits, weights and constraint shapes of the tracking problem.

    Attributes
    ----------
    horizon
        Prediction steps ``N``.
    n_states, n_inputs, n_exogenous
        Sizes of ``x``, of the manipulated inputs ``u`` and of the measured inputs ``w``.
    u_max, i_max
        Voltage circle radius (V) and current limit (A): the scales of ``U`` and ``X``.
    current_weights, move_weights, terminal_weights
        ``q``, ``rho``, ``qN`` on the scaled errors and moves.
    slack_weight_linear, slack_weight_quadratic
        ``c1``, ``c2`` of the current-limit slack.
    delay_compensation
        Start the horizon at the one-step prediction with the last command.
    """

    horizon: int
    n_states: int
    n_inputs: int
    n_exogenous: int
    u_max: float
    i_max: float
    current_weights: tuple[float, ...]
    move_weights: tuple[float, ...]
    terminal_weights: tuple[float, ...]
    slack_weight_linear: float
    slack_weight_quadratic: float
    delay_compensation: bool

    @classmethod
    def from_settings(
        cls, settings: Any, n_states: int, n_inputs: int, n_exogenous: int,
        u_max: float, i_max: float,
    ) -> TrackingOCP:
        """The problem of an :class:`~icndm_mpc.control.mpc_base.MPCSettings` (checked there)."""
        s = settings
        return cls(
            s.horizon, n_states, n_inputs, n_exogenous, float(u_max), float(i_max),
            tuple(s.current_weights), tuple(s.move_weights), tuple(s.terminal_weights),
            float(s.slack_weight_linear), float(s.slack_weight_quadratic),
            bool(s.delay_compensation),
        )

    # ---------------------------------------------------------------- layout
    @property
    def n_u(self) -> int:
        """Entries of ``vec U`` (``n_inputs * N``)."""
        return self.n_inputs * self.horizon

    @property
    def n_x(self) -> int:
        """Entries of ``vec X`` (``n_states * N``)."""
        return self.n_states * self.horizon

    @property
    def n_z(self) -> int:
        """Decision variables ``[vec U, vec X, S]``."""
        return self.n_u + self.n_x + self.horizon

    @property
    def n_p(self) -> int:
        """Parameters ``[x0, u_prev, w, ref, d]``."""
        return 3 * self.n_states + self.n_inputs + self.n_exogenous

    def iU(self, k: int, j: int) -> int:
        """Index of ``U[j, k]`` in ``z`` (``k = 0..N-1``)."""
        return k * self.n_inputs + j

    def iX(self, k: int, i: int) -> int:
        """Index of ``X[i, k]`` in ``z`` (``k = 1..N``)."""
        return self.n_u + (k - 1) * self.n_states + i

    def iS(self, k: int) -> int:
        """Index of the slack of step ``k`` in ``z`` (``k = 1..N``)."""
        return self.n_u + self.n_x + (k - 1)

    def variable_blocks(self) -> list[tuple[int, int]]:
        """``(steps, size)`` of the blocks of ``z`` (U, X, S), for warm-start shifts."""
        N = self.horizon
        return [(N, self.n_inputs), (N, self.n_states), (N, 1)]

    def split_parameters(self, p: Any) -> tuple[Any, Any, Any, Any, Any]:
        """``(x0, u_prev, w, ref, d)`` of the parameter vector ``p`` (any CasADi type)."""
        nx, nu, ne = self.n_states, self.n_inputs, self.n_exogenous
        return (p[:nx], p[nx : nx + nu], p[nx + nu : nx + nu + ne],
                p[nx + nu + ne : 2 * nx + nu + ne], p[2 * nx + nu + ne :])

    def split_solution(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Physical ``(plan (N, nu), predicted states (N, nx))`` of an unscaled ``z``."""
        N, nu, nx = self.horizon, self.n_inputs, self.n_states
        plan = z[: self.n_u].reshape(N, nu) * self.u_max
        x_pred = z[self.n_u : self.n_u + self.n_x].reshape(N, nx) * self.i_max
        return plan, x_pred

    # ------------------------------------------------------------------ cost
    def cost(self, U: Any, X: Any, S: Any, ref: Any, u_prev: Any) -> Any:
        """The cost, symbolically, of scaled ``U`` (nu, N), ``X`` (nx, N), ``S`` (1, N).

        ``ref`` and ``u_prev`` are physical (A, V).
        """
        N = self.horizon
        q = ca.DM(self.current_weights)
        r = ca.DM(self.move_weights)
        qn = ca.DM(self.terminal_weights)
        e = X - ca.repmat(ref / self.i_max, 1, N)
        du = U - ca.horzcat(u_prev / self.u_max, U[:, : N - 1])
        return (
            ca.sum2(ca.sum1(ca.repmat(q, 1, N) * e**2))
            + ca.sum2(ca.sum1(ca.repmat(r, 1, N) * du**2))
            + ca.sum1(qn * e[:, N - 1] ** 2)
            + self.slack_weight_linear * ca.sum2(S)
            + self.slack_weight_quadratic * ca.sum2(S**2)
        )

    def quadratic_cost(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The same cost as ``0.5 z'Pz + (q0 + Qr ref + Qu u_prev)'z + const``.

        Returns
        -------
        P, q0, Qr, Qu
            Hessian (n_z, n_z), constant gradient (n_z,), gradient per reference (n_z, nx)
            and per last command (n_z, nu); ``ref`` and ``u_prev`` physical.
        """
        N, nx, nu, nz = self.horizon, self.n_states, self.n_inputs, self.n_z
        iU, iX, iS = self.iU, self.iX, self.iS
        qw, rw, tw = (np.asarray(v, dtype=float) for v in (
            self.current_weights, self.move_weights, self.terminal_weights))
        P = np.zeros((nz, nz))
        for k in range(1, N + 1):
            for i in range(nx):
                P[iX(k, i), iX(k, i)] += 2 * qw[i] + (2 * tw[i] if k == N else 0.0)
            P[iS(k), iS(k)] = 2 * self.slack_weight_quadratic
        for k in range(N):
            for j in range(nu):
                P[iU(k, j), iU(k, j)] += 2 * rw[j]
                if k > 0:
                    P[iU(k - 1, j), iU(k - 1, j)] += 2 * rw[j]
                    P[iU(k - 1, j), iU(k, j)] -= 2 * rw[j]
                    P[iU(k, j), iU(k - 1, j)] -= 2 * rw[j]
        q0 = np.zeros(nz)
        q0[self.n_u + self.n_x :] = self.slack_weight_linear
        Qr = np.zeros((nz, nx))
        for k in range(1, N + 1):
            for i in range(nx):
                Qr[iX(k, i), i] = -(2 * qw[i] + (2 * tw[i] if k == N else 0.0)) / self.i_max
        Qu = np.zeros((nz, nu))
        for j in range(nu):
            Qu[iU(0, j), j] = -2 * rw[j] / self.u_max
        return P, q0, Qr, Qu

    # ----------------------------------------------------------- constraints
    def dynamics_residual(self, F: ca.Function, U: Any, X: Any, p: Any) -> Any:
        """Multiple-shooting defects ``(F(x_k, [u_k, w]) + d) / i_max - X_{k+1}`` (nx, N)."""
        N = self.horizon
        x0, _, w, _, d = self.split_parameters(p)
        xs = ca.horzcat(x0 / self.i_max, X[:, : N - 1]) * self.i_max
        us = ca.vertcat(U * self.u_max, ca.repmat(w, 1, N))
        xn = F.map(N)(xs, us)
        return (xn + ca.repmat(d, 1, N)) / self.i_max - X

    @staticmethod
    def voltage_circle(U: Any) -> Any:
        """``|u_k|^2`` scaled (1, N); the constraint is ``<= 1``."""
        return ca.sum1(U**2)

    @staticmethod
    def current_limit(X: Any, S: Any) -> Any:
        """``|x_k|^2 - s_k`` scaled (1, N); the soft constraint is ``<= 1``."""
        return ca.sum1(X**2) - S

    @staticmethod
    def polygon(sides: int) -> tuple[np.ndarray, float]:
        """The regular polygon inscribed in the unit circle, vertices on it.

        Returns ``(normals (sides / 2, 2), h)``: facet normals at ``2 pi j / sides`` and the
        facet distance ``h = cos(pi / sides)``; opposite facets form one two-sided row
        ``-h <= n_j . u <= h`` (``sides`` even).
        """
        ang = 2 * np.pi * np.arange(sides // 2) / sides
        return np.column_stack([np.cos(ang), np.sin(ang)]), float(np.cos(np.pi / sides))

    def nlp_bounds(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``(lbx, ubx, lbg, ubg)`` for ``z`` and ``g = [defects, circle, current]``."""
        N, nu, nx = self.horizon, self.n_inputs, self.n_states
        inf = np.inf
        lbx = np.concatenate([-np.ones(nu * N), np.full(nx * N, -inf), np.zeros(N)])
        ubx = np.concatenate([np.ones(nu * N), np.full(nx * N, inf), np.full(N, inf)])
        lbg = np.concatenate([np.zeros(nx * N), np.full(2 * N, -inf)])
        ubg = np.concatenate([np.zeros(nx * N), np.ones(2 * N)])
        return lbx, ubx, lbg, ubg
