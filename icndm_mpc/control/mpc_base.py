"""What every MPC of the package shares: its settings and the per-sample bookkeeping.

:class:`MPCSettings` holds the keys of the tracking problem (read by
:class:`~icndm_mpc.control.ocp.TrackingOCP`) and of the controller around it (disturbance
estimator, fallback, implausible measurements, current tightening). :class:`MPCBase` runs one
sample: checks, the sample's context (measured voltage limit, applied voltage), the
plausibility screen of the measurement (:mod:`icndm_mpc.control.plausibility`), delay
compensation, disturbance estimate, the subclass's optimisation, and the fallback when it fails.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from typing import Any

import numpy as np

from icndm_mpc._core.errors import ConfigError, ShapeError, SolverError
from icndm_mpc._core.validate import as_array, positive
from icndm_mpc.control.base import Action, Controller, SampleContext
from icndm_mpc.control.disturbance import DisturbanceEstimator
from icndm_mpc.control.monitor import GAIN_STEP, ModelMonitor
from icndm_mpc.control.plausibility import (
    RANGE,
    ExogenousScreen,
    PlausibilityCheck,
    applied_plausible,
    clip_reference,
    per_volt_reach,
)

__all__ = ["MPCBase"]

def _vec(value: Any, name: str, n: int) -> np.ndarray:
    """``as_array(value, name, (n,))`` with a fast path for float64 vectors (hot loop)."""
    if type(value) is np.ndarray and value.shape == (n,) and value.dtype == np.float64:
        items = value.tolist()  # per-element math.isfinite beats numpy for n = 1..3
        if all(map(math.isfinite, items)):
            return np.array(items)  # a copy: callers may reuse their buffer
    return as_array(value, name, (n,))



class MPCBase(Controller):
    """Bookkeeping shared by the NMPC and the RTI: checks, delay, disturbance, fallback.

    Subclasses implement :meth:`_solve` (one optimisation from a given initial state) and may
    override :meth:`_predict` (the model's one-step prediction, without the disturbance).
    During :meth:`_solve` the attribute ``_u_now`` holds this sample's voltage-circle radius
    and ``tube`` (``None`` unless ``current_tightening``) the tightened current limits.

    Fallback: when :meth:`_solve` fails or returns non-finite values, the controller applies the
    next input of the previous plan (shifted once per failed step; the last command once the plan
    is used up, i.e. zero voltage change) and flags the step ``"fallback"``. A failed solve
    also restarts the solver (its warm start, :meth:`_recover_solver`) and the disturbance
    estimate, as a drive's firmware would (``info["recovered"]``): whatever made it fail is
    not carried into the next sample's problem. The ``max_failures``-th failure in a row
    raises :class:`SolverError` (after that restart: the next sample may solve again, and a
    solved sample resets the count). Tests and the fault campaign inject failures with
    :func:`icndm_mpc.control.inject.fail_next_solves`.

    Implausible measurements (``plausibility_check``, :mod:`icndm_mpc.control.plausibility`)
    are replaced by the controller's own one-step prediction and do not reach the disturbance
    estimator; ``Action.info["implausible"]`` flags them, ``info["implausible_total"]`` counts
    them since :meth:`reset`. The ``max_implausible``-th out-of-reach measurement in a row is
    accepted (``info["reanchored"]``, counted in ``info["reanchor_total"]``) and the
    disturbance estimate restarts; the ``max_implausible``-th out of the sensor range in a row
    raises :class:`SolverError`. An implausible speed is replaced by the last plausible one
    (``info["exogenous_implausible"]``, ``info["exogenous_implausible_total"]``), and the next
    sample, whose prediction used it, is kept out of the estimator; when the speed screen
    re-anchors (accepts a speed after a jump), the estimate learnt with the old speed is
    dropped and restarts from this sample's one-step residual with the accepted speed,
    ``y - F(y_prev, u_a, w)`` (zero when the current was implausible too). An applied
    voltage out of range (``applied_plausible``) is replaced by the command as issued and
    keeps the sample out of the estimator (``info["applied_implausible"]``); a reference
    beyond ``REFERENCE_RANGE * i_max`` is scaled onto that circle
    (``info["reference_clipped"]``); a context limit above ``u_max`` is ``u_max`` (the
    commands never leave the controller's own circle).

    Attributes
    ----------
    ts
        Sample time the controller assumes (s).
    delay_steps
        Computation delay it compensates: 1 with ``delay_compensation``, else 0.
    """

    name = "mpc"

    def __init__(self, model: Any, settings: Any, u_max: float, i_max: float,
                 card: Mapping[str, Any] | None = None) -> None:
        for attr in ("n_states", "n_inputs", "n_exogenous", "discrete"):
            if not hasattr(model, attr):
                raise ConfigError(
                    f"model: expected a PredictionModel with {attr!r}, got {type(model).__name__}"
                )
        self.model = model
        self.settings = settings
        self.u_max = positive(u_max, "u_max")
        self.i_max = positive(i_max, "i_max")
        self.ts = float(settings.ts)
        self.delay_steps = 1 if settings.delay_compensation else 0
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
        self.plausibility = self._plausibility_check(settings)
        self.exogenous_screen = ExogenousScreen.from_settings(settings, self.ne)
        card = getattr(model, "card", None) if card is None else card
        self._card = card
        self.tube = None
        if settings.current_tightening:
            self.tube = self._tube_at(1.0)
        if settings.current_tightening or settings.model_monitor:
            from icndm_mpc.control.tube import check_card_binding

            # ConfigError: a card of other weights (the tube's and the monitor's w, rms and
            # data box are its claims); unrecorded hashes only refused where the tube uses it
            check_card_binding(card, model, require=settings.current_tightening)
        self._tube0 = self.tube
        self._cap: float | None = None
        self.monitor = (ModelMonitor.from_card(card, self.nx, self.ne,
                                               settings.measurement_noise,
                                               settings.monitor_window, settings.monitor_alarm,
                                               settings.monitor_reaction)
                        if settings.model_monitor else None)
        if self.monitor is None and settings.monitor_reaction != "none":
            raise ConfigError(
                f"monitor_reaction: expected 'none' without the model monitor (model_monitor "
                f"= true and a card with a numeric model_error_bound), got "
                f"{settings.monitor_reaction!r} (model_monitor = {settings.model_monitor})")
        self._u_now = self.u_max
        self.reset()

    def _plausibility_check(self, s: Any) -> PlausibilityCheck | None:
        """The implausibility test of the settings (``None`` when off)."""
        if not s.plausibility_check:
            return None
        reach = per_volt_reach(self.F, self.nx, self.nu, self.ne, self.u_max, self.i_max)
        rng = s.sensor_range * self.i_max if s.sensor_range > 0 else math.inf
        return PlausibilityCheck(reach, float(s.plausibility_factor),
                                 float(s.plausibility_margin) * self.i_max, rng)

    # ----------------------------------------------------------------- state
    def reset(self) -> None:
        """Forget warm starts, the disturbance estimate, past commands and failure counts."""
        self.estimator.reset()
        self._u_last = np.zeros(self.nu)  # command issued at the previous sample
        self._u_issued_radius = self.u_max  # the circle it was issued within
        self._u_applied = np.zeros(self.nu)  # input the plant applies on [t_k, t_k+1)
        self._y_prev: np.ndarray | None = None  # state accepted at the last sample
        self._pred_next = np.zeros(self.nx)  # F(y_k, [u applied on [t_k, t_k+1), w_k])
        self._w_prev: np.ndarray | None = None
        self._plan: np.ndarray | None = None  # (N, nu) physical inputs of the last solve
        self._plan_pos = 0  # index of the plan entry applied last
        self._failures = 0
        self._implausible_run = 0  # implausible measurements in a row
        self._implausible_total = 0
        self._reanchor_total = 0
        self._reanchored = False
        self._w_state = {"good": None, "gap": 1, "run": 0, "total": 0, "reanchor": False}
        self._w_flag_prev = False  # the last sample's speed was screened out
        self._w_scale = 1.0
        self._clamped = False
        self._derate = 0.0
        if hasattr(self, "_tube0"):
            self._base_tube = self._tube0  # the tube before a derating (adaptive or not)
            if self.tube is not self._tube0:
                self._apply_tube(self._tube0)
        if getattr(self, "monitor", None) is not None:
            self.monitor.reset()
        self._reset_solver()

    # ----------------------------------------------------------- subclasses
    def _reset_solver(self) -> None:
        """Drop warm-start data (subclasses)."""

    def _recover_solver(self) -> None:
        """Restart the solver after a failed solve (its warm start; subclasses keep their
        diagnostics)."""
        self._reset_solver()

    def _solve(
        self, x0: np.ndarray, u_prev: np.ndarray, w: np.ndarray, ref: np.ndarray, d: np.ndarray
    ) -> tuple[np.ndarray | None, int, dict[str, Any]]:
        """Return ``(plan (N, nu) physical or None on failure, iterations, info)``."""
        raise NotImplementedError

    def _apply_tube(self, tube: Any) -> None:
        """Use ``tube`` from this sample on (``None``: the limit untightened; subclasses move
        their tightened bounds too)."""
        self.tube = tube

    def _monitor(self, y_raw: np.ndarray, p_y: np.ndarray | None, flagged: bool,
                 y: np.ndarray, w: np.ndarray,
                 applied: np.ndarray | None = None) -> dict[str, Any]:
        """The model monitor's sample (:mod:`icndm_mpc.control.monitor`), with
        ``adaptive_tightening`` the tube of its ``w`` and its reaction's derating; its
        ``Action.info`` entries."""
        mon = self.monitor
        if mon is None:
            return {}
        r = None if p_y is None or flagged else y_raw - p_y
        terms = None
        if mon.reaction == "derate" and r is not None:
            v = self._gain_secant(p_y, applied)
            terms = (float(r @ v), float(v @ v))
        if r is not None and self.settings.speed_tolerance > 0:
            r = self._speed_allowed(r, p_y, applied)
        out = mon.update(r, y, w, terms)
        base = self._base_tube
        if self.settings.adaptive_tightening and self._tube0 is not None:
            want = mon.w_scale()
            cap = self._scale_cap()
            scale = min(want, cap)  # monotone: a larger peak never gives a looser tube
            # recompute only on a 5 % change (the tube is a Python loop over the horizon)
            if abs(scale - self._w_scale) > 0.05 * self._w_scale or (scale == 1.0 !=
                                                                      self._w_scale):
                self._base_tube = self._tube_at(scale)
                self._w_scale = scale
            self._clamped = want > cap
            out["tube_w"] = self._base_tube.w
            # the monitor asks for more than the cap: the tube is held short of the limit
            out["tube_at_limit"] = self._clamped
        if mon.reaction == "derate":
            self._derate_tube(base is not self._base_tube)
            out["derate"] = self._derate
            out["sensor_gain"] = mon.gain()
        elif base is not self._base_tube:
            self._apply_tube(self._base_tube)
        out["safe_stop"] = mon.stopped
        return out

    def _tube_at(self, scale: float) -> Any:
        """The card's tube at ``w_scale = scale`` with this controller's noise and sensor
        terms."""
        from icndm_mpc.control.tube import current_tube, sensor_margin

        s = self.settings
        return current_tube(self._card, self.N, self.ts, self.i_max, s.delay_compensation,
                            s.measurement_noise, scale, sensor_margin(s, self.i_max))

    def _gain_secant(self, p_y: np.ndarray, applied: np.ndarray | None) -> np.ndarray:
        """``v = ((1 + h) F(y_prev / (1 + h)) - p_y) / h`` with the inputs of ``p_y``, the
        regressor of the sensor-gain estimate (:mod:`icndm_mpc.control.monitor`)."""
        h = GAIN_STEP
        scaled = self._predict(self._y_prev / (1.0 + h), self._u_assumed(applied), self._w_prev)
        return ((1.0 + h) * scaled - p_y) / h

    def _speed_allowed(self, r: np.ndarray, p_y: np.ndarray,
                       applied: np.ndarray | None) -> np.ndarray:
        """The residual ``r`` shortened by ``s = |F(y_prev, u_a, w_prev + e) - p_y|``, what the
        declared speed error ``e = speed_tolerance`` (on the first exogenous input, the speed)
        explains: ``r (|r| - s) / |r|``, zero where ``|r| <= s``; ``r`` itself where either is
        not finite (as the compiled step)."""
        w = np.array(self._w_prev, dtype=float)
        w[0] += self.settings.speed_tolerance
        d = self._predict(self._y_prev, self._u_assumed(applied), w) - p_y
        s = math.sqrt(float(d @ d))
        n = math.sqrt(float(r @ r))
        if not (math.isfinite(n) and math.isfinite(s)):
            return r  # judged as it is (a non-finite residual is skipped by the monitor)
        return r * ((n - s) / n) if n > s else np.zeros_like(r)

    def _derate_tube(self, base_changed: bool) -> None:
        """The tube of this sample's derating: the base tube's margins plus ``delta`` at every
        stage (the base tube itself at ``delta = 0``)."""
        from icndm_mpc.control.tube import CurrentTube

        base = self._base_tube
        c_last = 0.0 if base is None else float(base.margins[-1])
        delta = self.monitor.derate(self.i_max, self.i_max - c_last)
        if delta == self._derate and not base_changed:
            return
        self._derate = delta
        if delta == 0.0:
            self._apply_tube(base)
            return
        margins = (np.zeros(self.N) if base is None else base.margins) + delta
        limits = self.i_max - margins
        w_base = 0.0 if base is None else base.w
        kappa, rate = (0.0, 0.0) if base is None else (base.condition, base.rate)
        self._apply_tube(CurrentTube(w_base, kappa, rate, margins, limits,
                                     (limits / self.i_max) ** 2))

    def _scale_cap(self) -> float:
        """The largest adaptive scale (:meth:`~icndm_mpc.control.tube.CurrentTube.scale_cap`
        of the tube at scale 1); computed once."""
        if self._cap is None:
            self._cap = self._tube0.scale_cap(self.i_max)
        return self._cap

    def _predict(self, x: np.ndarray, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        """One step of the model without disturbance, ``F(x, [u, w])``."""
        return np.asarray(self.F(x, np.concatenate([u, w]))).ravel()

    # ------------------------------------------------------------------ step
    def step(
        self, measurement: np.ndarray, reference: np.ndarray, exogenous: np.ndarray,
        context: SampleContext | None = None,
    ) -> Action:
        """One sample: screen, estimate, predict the delay, optimise, fall back if needed.

        Parameters
        ----------
        measurement
            Measured currents ``[i_d, i_q]`` (A), shape (n_states,), finite.
        reference
            Current reference (A), shape (n_states,), finite.
        exogenous
            Measured speed ``[omega_e]`` (rad/s), shape (n_exogenous,), finite.
        context
            This sample's voltage-circle radius ``u_max`` (the constraint and the final
            projection use it; ``None``: the nominal one) and the voltage ``applied`` on the
            last sample (with ``estimator_voltage = "applied"`` the estimator and the screen
            use it; ``None``: the commands as issued).

        Returns
        -------
        Action
            ``u`` the voltage command (V), inside this sample's circle.

        Raises
        ------
        ShapeError, NonFiniteError, ConfigError
            On a wrongly shaped or non-finite argument or context.
        SolverError
            On the ``max_failures``-th failed solve or the ``max_implausible``-th measurement
            out of the sensor range in a row.
        """
        t0 = time.perf_counter()
        y = _vec(measurement, "measurement", self.nx)
        ref = _vec(reference, "reference", self.nx)
        w = _vec(exogenous, "exogenous", self.ne)
        applied = self._read_context(context)
        s = self.settings
        est = self.estimator
        ref, ref_clipped = clip_reference(ref, self.i_max)
        applied_flag = False
        if applied is not None and s.estimator_voltage == "applied" and not applied_plausible(
                applied, self.u_max):
            applied, applied_flag = None, True  # the command as issued instead
        w_flag = w_reanchor = False
        if self.exogenous_screen is not None:
            w, w_flag = self.exogenous_screen.screen(w, self._w_state)
            w_reanchor = self._w_state["reanchor"]
        # The model's prediction of this measurement (no disturbance): F(x_{k-1}, u_a, w_{k-1}).
        p_y = self._prediction_of_measurement(applied)
        self._reanchored = False
        y_raw = y
        y, flagged = self._screen(y, p_y, applied)
        monitored = self._monitor(y_raw, p_y, flagged, y, w, applied)
        if self.monitor is not None and self.monitor.stopped:
            ref = np.zeros(self.nx)  # the safe reaction's stop, held until reset
        if w_reanchor:
            self._restart_estimate(y, applied, w, flagged)
        elif est.enabled and p_y is not None and not (flagged or self._w_flag_prev
                                                      or applied_flag):
            # p_y predicts y with the last sample's speed: not learnt from where that speed
            # was screened out (a guess), nor from an applied voltage screened out
            est.update(y, p_y)
        self._w_flag_prev = w_flag and not w_reanchor  # a re-anchoring uses the measured one
        d = est.value
        if s.delay_compensation:
            # With a one-step computation delay the command computed now acts from t_{k+1}:
            # start the horizon at the prediction of x_{k+1}; the plant applies u_last on
            # [t_k, t_{k+1}) (within this sample's circle).
            u_act = self._u_last
            if self._u_now < self._u_issued_radius:  # the circle shrank since it was issued
                u_act = self._in_circle(u_act.copy())
            pred_now = self._predict(y, u_act, w)
            x0 = pred_now + d
        else:
            x0 = y
        plan, iters, info = self._solve(x0, self._u_last, w, ref, d)
        if plan is not None and not np.isfinite(plan).all():
            plan, info = None, {**info, "message": "non-finite solution"}
        u, status = self._apply(plan, info)
        info = {**info, "recovered": plan is None}
        if s.delay_compensation:
            self._pred_next = pred_now
            self._u_applied = u_act
        else:
            self._u_applied = u
        self._u_last, self._u_issued_radius = u, self._u_now
        self._y_prev, self._w_prev = y, w
        info = {**info, "disturbance": d, "x0": x0, "implausible": flagged,
                "implausible_total": self._implausible_total, "reanchored": self._reanchored,
                "reanchor_total": self._reanchor_total, "exogenous_implausible": w_flag,
                "exogenous_reanchored": w_reanchor,
                "exogenous_implausible_total": self._w_state["total"],
                "applied_implausible": applied_flag, "reference_clipped": ref_clipped,
                **monitored}
        return Action(u.copy(), status, int(iters), time.perf_counter() - t0, info)

    def _read_context(self, context: SampleContext | None) -> np.ndarray | None:
        """Set this sample's circle radius ``_u_now``; return the applied voltage or ``None``."""
        if context is None:
            self._u_now = self.u_max
            return None
        if not isinstance(context, SampleContext):
            raise ConfigError(
                f"context: expected a SampleContext or None, got {type(context).__name__}"
            )
        u_now = self.u_max if context.u_max is None else positive(context.u_max, "context.u_max")
        # A measured limit equal to the nominal one up to rounding is the nominal one (so that
        # a drive reporting the nominal DC link runs exactly as without a context); one above
        # it is the nominal one too: the commands stay inside the circle the controller (and
        # the compiled step's ICNDM_RTI_U_MAX) was built for.
        self._u_now = self.u_max if u_now - self.u_max >= -1e-12 * self.u_max else u_now
        if context.applied is None:
            return None
        return _vec(context.applied, "context.applied", self.nu)

    def _prediction_of_measurement(self, applied: np.ndarray | None) -> np.ndarray | None:
        """``F(x_{k-1}, u_a, w_{k-1})`` with ``u_a`` the applied voltage (reported or assumed)."""
        if self._y_prev is None:
            return None
        if applied is not None and self.settings.estimator_voltage == "applied":
            return self._predict(self._y_prev, applied, self._w_prev)
        if self.settings.delay_compensation:
            return self._pred_next  # computed at the last sample with the same inputs
        if not (self.estimator.enabled or self.plausibility is not None):
            return None
        return self._predict(self._y_prev, self._u_applied, self._w_prev)

    def _u_assumed(self, applied: np.ndarray | None) -> np.ndarray:
        """The voltage taken to have acted on ``[t_{k-1}, t_k)``: reported or as issued."""
        if applied is not None and self.settings.estimator_voltage == "applied":
            return applied
        return self._u_applied

    def _restart_estimate(self, y: np.ndarray, applied: np.ndarray | None, w: np.ndarray,
                          flagged: bool) -> None:
        """The estimate after the speed screen re-anchored: this sample's one-step residual
        with the accepted speed (zero without a plausible measurement to compute it from)."""
        est = self.estimator
        if not est.enabled or self._y_prev is None or flagged:
            est.reset()
            return
        est.restart(y - self._predict(self._y_prev, self._u_assumed(applied), w))

    def _screen(self, y: np.ndarray, p_y: np.ndarray | None,
                applied: np.ndarray | None) -> tuple[np.ndarray, bool]:
        """The state to use for this sample and whether ``y`` was implausible."""
        chk = self.plausibility
        if chk is None:
            return y, False
        predicted = None if p_y is None else p_y + self.estimator.value
        u_a = self._u_assumed(applied)
        verdict = chk.verdict(y, predicted, self._u_now, u_a)
        if verdict is None:
            self._implausible_run = 0
            return y, False
        self._implausible_run += 1
        self._implausible_total += 1
        limit = self.settings.max_implausible
        if self._implausible_run >= limit and verdict != RANGE:
            # the prediction, not the sensor, is what failed: re-anchor on the measurement
            # (flagged; kept out of the estimator, which restarts from zero)
            self._implausible_run = 0
            self._reanchor_total += 1
            self._reanchored = True
            self.estimator.reset()
            return y, True
        if self._implausible_run >= limit:
            raise SolverError(
                f"{self.name}: expected at most {limit - 1} implausible measurements in a "
                f"row, got {self._implausible_run} (last: {y.tolist()} A, "
                f"{'no prediction' if predicted is None else f'predicted {predicted.tolist()} A'})"
            )
        if predicted is None:  # first sample out of the sensor range: nothing to predict from
            return np.zeros(self.nx), True
        return predicted, True

    def _in_circle(self, u: np.ndarray) -> np.ndarray:
        """``u`` scaled onto this sample's circle if outside it (in place)."""
        norm = math.sqrt(float(u @ u))
        if norm > self._u_now:
            u *= self._u_now / norm
        return u

    def _apply(self, plan: np.ndarray | None, info: dict[str, Any]) -> tuple[np.ndarray, str]:
        """The command of this sample: the new plan's first input, or the fallback."""
        s = self.settings
        if plan is None:
            self._failures += 1
            # firmware's recovery: whatever made this solve fail (a warm start or an estimate
            # driven off by bad inputs) is not carried into the next sample's problem
            self.estimator.reset()
            self._recover_solver()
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
        # Guard against solver tolerance: never command outside this sample's circle.
        return self._in_circle(u), status
