"""What every MPC of the package shares: its settings and the per-sample bookkeeping.

:class:`MPCSettings` holds the keys of the tracking problem (read by
:class:`~icndm_mpc.control.ocp.TrackingOCP`) and of the controller around it (disturbance
estimator, fallback). :class:`MPCBase` runs one sample: checks, delay compensation,
disturbance estimate, the subclass's optimisation, and the fallback when it fails.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from icndm_mpc._validate import as_array, check_bool, check_int, positive
from icndm_mpc.control.base import Action, Controller
from icndm_mpc.control.disturbance import DisturbanceEstimator
from icndm_mpc.errors import ConfigError, ShapeError, SolverError

__all__ = ["MPCSettings", "MPCBase", "check_weights"]


def check_weights(value: Any, name: str) -> tuple[float, ...]:
    """A non-empty list of finite weights ``>= 0``, returned as a tuple of floats.

    Raises
    ------
    ConfigError
        If it is empty, not a list/tuple, or holds a negative or non-finite entry.
    """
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
    check_int(s.horizon, "horizon", 1)
    positive(s.ts, "ts")
    check_int(s.substeps, "substeps", 1)
    q = check_weights(s.current_weights, "current_weights")
    r = check_weights(s.move_weights, "move_weights")
    t = check_weights(s.terminal_weights, "terminal_weights")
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
    check_bool(s.delay_compensation, "delay_compensation")
    check_bool(s.disturbance_estimator, "disturbance_estimator")
    a = positive(s.disturbance_gain, "disturbance_gain")
    if a > 1.0:
        raise ConfigError(f"disturbance_gain: expected a value in (0, 1], got {a!r}")
    check_int(s.max_failures, "max_failures", 1)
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


class MPCBase(Controller):
    """Bookkeeping shared by the NMPC and the RTI: checks, delay, disturbance, fallback.

    Subclasses implement :meth:`_solve` (one optimisation from a given initial state) and may
    override :meth:`_predict` (the model's one-step prediction, without the disturbance).

    Fallback: when :meth:`_solve` fails or returns non-finite values, the controller applies the
    next input of the previous plan (shifted once per failed step; the last command once the plan
    is used up, i.e. zero voltage change) and flags the step ``"fallback"``. The
    ``max_failures``-th failure in a row raises :class:`SolverError`. Tests and the fault
    campaign inject failures with :func:`icndm_mpc.control.inject.fail_next_solves`.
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
        plan, iters, info = self._solve(x0, self._u_last, w, ref, d)
        if plan is not None and not np.isfinite(plan).all():
            plan, info = None, {**info, "message": "non-finite solution"}
        u, status = self._apply(plan, info)
        if s.delay_compensation:
            self._pred_next = pred_now
        self._u_applied = self._u_last if s.delay_compensation else u
        self._u_last = u
        self._y_prev, self._w_prev = y, w
        info = {**info, "disturbance": d, "x0": x0}
        return Action(u.copy(), status, int(iters), time.perf_counter() - t0, info)

    def _apply(self, plan: np.ndarray | None, info: dict[str, Any]) -> tuple[np.ndarray, str]:
        """The command of this sample: the new plan's first input, or the fallback."""
        s = self.settings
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
        return u, status
