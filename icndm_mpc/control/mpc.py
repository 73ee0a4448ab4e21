"""Nonlinear MPC of the PMSM currents: multiple shooting over the exported discrete model.

The problem is :class:`~icndm_mpc.control.ocp.TrackingOCP` (read its module docstring), with
the exact voltage circle; it is built once as a CasADi NLP and solved by ipopt or sqpmethod
at every sample from the shifted previous primal/dual solution.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import casadi as ca
import numpy as np

from icndm_mpc._core.errors import ConfigError
from icndm_mpc.control.mpc_base import MPCBase
from icndm_mpc.control.ocp import TrackingOCP
from icndm_mpc.control.settings import NMPCSettings

__all__ = ["NMPC", "MPCBase", "nlpsol_options"]

def _merge(base: dict[str, Any], extra: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` with ``extra`` merged over it; nested tables merge key by key."""
    out = dict(base)
    for k, v in extra.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = _merge(dict(out[k]), v)
        else:
            out[k] = _thaw(v)
    return out


def _thaw(v: Any) -> Any:
    return {k: _thaw(x) for k, x in v.items()} if isinstance(v, Mapping) else v


def nlpsol_options(s: NMPCSettings) -> dict[str, Any]:
    """The options given to ``casadi.nlpsol``: the defaults of the solver, then the user's.

    Parameters
    ----------
    s
        The settings (``solver``, ``hessian``, ``max_iter``, ``tol``, ``nlpsol_options``).

    Returns
    -------
    dict
        A fresh options dict (without ``expand``, which :class:`NMPC` chooses).
    """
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
    return _merge(opts, s.nlpsol_options)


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
    card
        The model card with ``certificate`` and ``model_error_bound``, needed by
        ``current_tightening`` (default: ``model.card``;
        :func:`icndm_mpc.control.tube.attach_card`).

    Notes
    -----
    The NLP and its solver are built once here; each step only passes parameters
    ``p = [x0, u_prev, w, ref, d]``, the bounds and the shifted previous primal/dual solution.
    This sample's voltage-circle radius (``SampleContext.u_max``) and the tightened current
    limits (``current_tightening``) are bounds of the circle and current rows (scaled
    ``|u_k|^2 <= (u_now / u_max)^2``, ``|x_k|^2 - s_k <= ((i_max - c_k) / i_max)^2``): NLP
    arguments, not a rebuild.
    """

    name = "nmpc"

    def __init__(
        self, model: Any, settings: NMPCSettings, u_max: float, i_max: float,
        card: Mapping[str, Any] | None = None,
    ) -> None:
        if not isinstance(settings, NMPCSettings):
            raise ConfigError(f"settings: expected NMPCSettings, got {type(settings).__name__}")
        super().__init__(model, settings, u_max, i_max, card)
        self.ocp = TrackingOCP.from_settings(settings, self.nx, self.nu, self.ne,
                                             self.u_max, self.i_max)
        self._build()

    def _build(self) -> None:
        ocp, N, nx, nu = self.ocp, self.N, self.nx, self.nu
        U = ca.MX.sym("U", nu, N)
        X = ca.MX.sym("X", nx, N)
        S = ca.MX.sym("S", 1, N)
        p = ca.MX.sym("p", ocp.n_p)
        _, up, _, ref, _ = ocp.split_parameters(p)
        g_dyn = ocp.dynamics_residual(self.F, U, X, p)
        cost = ocp.cost(U, X, S, ref, up)
        wv = ca.vertcat(ca.vec(U), ca.vec(X), ca.vec(S))
        g = ca.vertcat(ca.vec(g_dyn), ca.vec(ocp.voltage_circle(U)),
                       ca.vec(ocp.current_limit(X, S)))
        nlp = {"x": wv, "p": p, "f": cost, "g": g}
        self._lbx, self._ubx, self._lbg, self._ubg = ocp.nlp_bounds()
        if self.tube is not None:
            self._ubg = self._ubg.copy()
            self._ubg[nx * N + N :] = self.tube.scaled_sq
        s = self.settings
        opts = nlpsol_options(s)
        try:
            if "expand" in opts:  # the user chose
                self._solver = ca.nlpsol("nmpc", s.solver, nlp, opts)
            else:
                self._solver = self._nlpsol_auto_expand(nlp, opts)
        except RuntimeError as exc:
            if not s.nlpsol_options:
                raise
            raise ConfigError(f"nlpsol_options: casadi.nlpsol rejected the options: {exc}") \
                from exc
        self._nw, self._ng = wv.shape[0], g.shape[0]

    def _nlpsol_auto_expand(self, nlp: dict[str, Any], opts: dict[str, Any]) -> ca.Function:
        # Scalar (SX) models are expanded into one SX NLP (fastest for the physics models); MX
        # models with dense weight matrices stay MX: measured ~2x faster per step than
        # expanded for the 2x32 ICNDM, identical solutions.
        s = self.settings
        expand = getattr(self.model, "symbolic", "SX") == "SX"
        try:
            return ca.nlpsol("nmpc", s.solver, nlp, {**opts, "expand": expand})
        except RuntimeError:
            # Models with operations SX cannot represent stay MX (slower, same result).
            return ca.nlpsol("nmpc", s.solver, nlp, opts)

    def _reset_solver(self) -> None:
        self._w0: np.ndarray | None = None
        self._lam_x0: np.ndarray | None = None
        self._lam_g0: np.ndarray | None = None

    def _initial_guess(self, x0: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
        """Shift the previous solution by one step (repeat its last entry); cold: hold."""
        N = self.N
        if self._w0 is None:
            U = np.tile(u_prev / self.u_max, N)
            X = np.tile(x0 / self.i_max, N)
            return np.concatenate([U, X, np.zeros(N)])
        return self._shift_blocks(self._w0, self.ocp.variable_blocks())

    def _apply_tube(self, tube: Any) -> None:
        """The tube's scaled limits on the current rows of ``ubg`` (adaptive tightening, the
        monitor's derating; ``None``: the untightened 1)."""
        super()._apply_tube(tube)
        nx, N = self.nx, self.N
        self._ubg = self._ubg.copy()
        self._ubg[nx * N + N :] = 1.0 if tube is None else tube.scaled_sq

    def _bounds(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(lbx, ubx, ubg)`` of this sample: the circle of radius ``_u_now``."""
        scale = self._u_now / self.u_max
        if scale == 1.0:
            return self._lbx, self._ubx, self._ubg
        nU, N, nx = self.ocp.n_u, self.N, self.nx
        lbx, ubx, ubg = self._lbx.copy(), self._ubx.copy(), self._ubg.copy()
        lbx[:nU], ubx[:nU] = -scale, scale
        ubg[nx * N : nx * N + N] = scale**2
        return lbx, ubx, ubg

    @staticmethod
    def _shift_blocks(v: np.ndarray, sizes: list[tuple[int, int]]) -> np.ndarray:
        """Shift each (N, k) block of ``v`` one step forward (repeat the last entry)."""
        out, i = [], 0
        for n, k in sizes:
            b = v[i : i + n * k].reshape(n, k)
            out.append(np.vstack([b[1:], b[-1:]]).ravel())
            i += n * k
        return np.concatenate(out)

    def _solve(
        self, x0: np.ndarray, u_prev: np.ndarray, w: np.ndarray, ref: np.ndarray, d: np.ndarray
    ) -> tuple[np.ndarray | None, int, dict[str, Any]]:
        N, nx = self.N, self.nx
        p = np.concatenate([x0, u_prev, w, ref, d])
        lbx, ubx, ubg = self._bounds()
        args: dict[str, Any] = {
            "x0": self._initial_guess(x0, u_prev),
            "p": p,
            "lbx": lbx,
            "ubx": ubx,
            "lbg": self._lbg,
            "ubg": ubg,
        }
        if self._lam_x0 is not None:
            args["lam_x0"] = self._shift_blocks(self._lam_x0, self.ocp.variable_blocks())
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
        plan, X = self.ocp.split_solution(wsol)
        return plan, iters, {"message": msg, "cost": float(sol["f"]), "x_pred": X}
