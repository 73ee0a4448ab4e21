"""Implausible current measurements: samples no voltage in the circle could have produced.

A current sensor glitch (a single-sample spike of a few times the rated current) fed to an MPC
moves its initial state and, through the disturbance estimator, its model offset for many
samples. The test here flags such a sample from the prediction model itself, so it works for
any motor:

* the model's *per-volt reach* ``rho`` (A/V) is the largest one-step current change per volt
  of input difference, ``|F(x, v) - F(x, -v)| / (2 |v|)``, over a grid of states in the
  current disc ``|x| <= i_max`` and voltages on the circle ``|v| = u_max`` (16 directions), at
  zero speed: computed once, at construction (:func:`per_volt_reach`);
* a measurement ``y_k`` is *implausible* when it lies farther than
  ``R = factor * rho * (u_max + |u_a|) + margin * i_max`` from the one-step prediction
  ``p = F(x_{k-1}, u_a) + d`` (``u_a`` the voltage assumed to have acted on ``[t_{k-1}, t_k)``,
  ``d`` the disturbance estimate of the last sample): every voltage ``v`` of the circle gives
  ``|F(x, v) - F(x, u_a)| <= rho |v - u_a| <= rho (u_max + |u_a|)``. ``factor >= 1`` covers a
  plant whose inductance is below the model's (2: down to half of it), ``margin`` (per unit of
  ``i_max``) the sensor noise and the model error;
* or when ``|y_k|`` exceeds ``sensor_range * i_max`` (``sensor_range > 0``).

:class:`~icndm_mpc.control.mpc_base.MPCBase` then replaces the sample by ``p`` (it
predicts through it; at the first sample, with nothing to predict from, by zero current) and
leaves the disturbance estimate alone. ``p`` is predicted from the last *accepted* state (the
chain of predictions since the last plausible measurement), so a bad prediction can only be
judged against for a few samples: the ``max_implausible``-th out-of-reach measurement in a row
is accepted instead (the screen *re-anchors* on it, flagged ``Action.info["reanchored"]``) and
the disturbance estimate restarts from zero. A screen therefore never latches on good samples.
Only a measurement out of the sensor range, which no current could produce, is never accepted:
the ``max_implausible``-th of those in a row raises a
:class:`~icndm_mpc._core.errors.SolverError` (a broken sensor). A non-finite prediction (a model
driven off its data) makes every measurement out of reach, so the re-anchoring catches it too.

The exogenous inputs (the speed) are screened by :class:`ExogenousScreen`: a speed above the
motor's limit (``speed_range`` times ``speed_max``, the electrical speed at ``n_max``), or one
that moved by more than ``speed_step * speed_max`` per sample since the last plausible one, is
replaced by the last plausible speed (zero at the first sample) and flagged
(``info["exogenous_implausible"]``). A speed within the limit that breaks only the rate bound
``max_implausible`` times in a row is accepted (the rate bound, not the speed, was wrong); one
above the limit never is (no motor spins there). The compiled step
(``templates/icndm_rti.c``) implements the same rules, with the same bounds as data
(``build.exogenous_bounds``). The rate bound of a controller built for a motor file with
``[mechanics]`` (:func:`for_drive`) is the mechanics' ``speed_safety`` x ``p (t_peak +
t_load_max) / j * ts`` (:meth:`~icndm_mpc.plants.motor.Motor.speed_rate`: the speed cannot
change faster; the factor, 2 by default, leaves room for the speed measurement's own noise);
without mechanics it stays ``speed_step * speed_max`` (default 1.0 speed_max per sample, a
fallback that only catches gross glitches).

The other inputs of a sample are screened too, with fixed rules (the same in C, where the
generated header carries these constants): an applied voltage (``SampleContext.applied``,
used with ``estimator_voltage = "applied"``) longer than :data:`APPLIED_RANGE` times the
controller's ``u_max`` is one no inverter of this drive applied (:func:`applied_plausible`):
the step uses the command as issued instead and keeps the sample out of the estimator; a
reference longer than :data:`REFERENCE_RANGE` times ``i_max`` is scaled onto that circle
(:func:`clip_reference`): it is beyond the current limit either way, and a reference of
1e300 A would otherwise overflow the QP's data.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

__all__ = ["PlausibilityCheck", "ExogenousScreen", "for_drive", "per_volt_reach", "RANGE",
           "REACH", "APPLIED_RANGE", "REFERENCE_RANGE", "applied_plausible", "clip_reference"]

#: Verdicts of :meth:`PlausibilityCheck.verdict`: out of the sensor range, out of reach.
RANGE, REACH = "range", "reach"

#: An applied voltage longer than this times ``u_max`` is implausible (the inverter's circle is
#: ``u_max``; the half above it leaves room for a measured DC link above the nominal one).
APPLIED_RANGE = 1.5
#: A reference longer than this times ``i_max`` is scaled onto that circle.
REFERENCE_RANGE = 2.0

#: Voltage directions of the reach computation.
_DIRECTIONS = 16
#: States per axis of the reach grid over ``[-i_max, i_max]^2`` (points outside the disc dropped).
_GRID = 9


def _state_grid(n: int, i_max: float) -> np.ndarray:
    """States (n, K) of the reach: a grid in the ball ``|x| <= i_max`` (its axes for n > 3)."""
    g = np.linspace(-i_max, i_max, _GRID)
    if n <= 3:
        grid = np.stack(np.meshgrid(*([g] * n), indexing="ij")).reshape(n, -1)
        return grid[:, np.sum(grid**2, axis=0) <= i_max**2 * (1 + 1e-12)]
    return np.hstack([np.zeros((n, 1)), *(np.outer(np.eye(n)[i], g) for i in range(n))])


def per_volt_reach(F: Any, n_states: int, n_inputs: int, n_exogenous: int, u_max: float,
                   i_max: float) -> float:
    """The model's largest one-step current change per volt (A/V), see the module docstring.

    Parameters
    ----------
    F
        The discrete step ``F(x, u) -> x_next`` (a CasADi Function, ``u = [v, w]``).
    n_states, n_inputs, n_exogenous
        Sizes of ``x``, of the manipulated inputs ``v`` and of the exogenous inputs ``w``.
    u_max, i_max
        Voltage-circle radius (V) and current limit (A): the grid of the secants.

    Returns
    -------
    float
        ``max |F(x, v) - F(x, -v)| / (2 u_max)`` over the grid (finite, > 0 for a model that
        the inputs move).
    """
    xs = _state_grid(n_states, i_max)
    ang = 2 * np.pi * np.arange(_DIRECTIONS) / _DIRECTIONS
    dirs = np.zeros((n_inputs, _DIRECTIONS))
    dirs[0] = np.cos(ang)
    if n_inputs > 1:
        dirs[1] = np.sin(ang)
    X = np.repeat(xs, _DIRECTIONS, axis=1)
    V = np.tile(dirs, (1, xs.shape[1])) * u_max
    W = np.zeros((n_exogenous, X.shape[1]))
    Fm = F.map(X.shape[1])
    plus = np.asarray(Fm(X, ca.DM(np.vstack([V, W]))))
    minus = np.asarray(Fm(X, ca.DM(np.vstack([-V, W]))))
    return float(np.max(np.linalg.norm(plus - minus, axis=0)) / (2.0 * u_max))


def applied_plausible(applied: np.ndarray, u_max: float) -> bool:
    """Whether a reported applied voltage lies within ``APPLIED_RANGE * u_max`` (module
    docstring)."""
    lim = APPLIED_RANGE * u_max
    return float(applied @ applied) <= lim * lim


def clip_reference(ref: np.ndarray, i_max: float) -> tuple[np.ndarray, bool]:
    """``(reference to use, clipped)``: ``ref`` scaled onto the circle of radius
    ``REFERENCE_RANGE * i_max`` when it is longer (module docstring)."""
    lim = REFERENCE_RANGE * i_max
    norm = math.hypot(*ref.tolist())  # no overflow for a reference of 1e300 A
    if norm <= lim:
        return ref, False
    return ref * (lim / norm), True


@dataclass(frozen=True)
class PlausibilityCheck:
    """The implausibility test of one controller (module docstring).

    Attributes
    ----------
    reach
        Per-volt reach ``rho`` of the model (A/V).
    factor
        Inflation ``>= 1`` of the reachable set.
    margin
        Noise and model-error margin in A.
    sensor_range
        Largest plausible ``|y|`` in A (``inf``: no range check).
    """

    reach: float
    factor: float
    margin: float
    sensor_range: float

    def radius(self, u_max: float, u_assumed: np.ndarray) -> float:
        """``R``: the largest plausible distance (A) from the one-step prediction."""
        return (self.factor * self.reach * (u_max + math.sqrt(float(u_assumed @ u_assumed)))
                + self.margin)

    def verdict(self, y: np.ndarray, predicted: np.ndarray | None, u_max: float,
                u_assumed: np.ndarray) -> str | None:
        """:data:`RANGE` (out of the sensor range), :data:`REACH` (out of reach of
        ``predicted``; a non-finite prediction reaches nothing) or ``None`` (plausible).

        ``predicted`` is ``None`` at the first sample (only the range is checked).
        """
        if float(y @ y) > self.sensor_range**2:
            return RANGE
        if predicted is None:
            return None
        e = y - predicted
        # written so that a NaN distance is out of reach
        return None if float(e @ e) <= self.radius(u_max, u_assumed) ** 2 else REACH

    def implausible(self, y: np.ndarray, predicted: np.ndarray | None, u_max: float,
                    u_assumed: np.ndarray) -> bool:
        """Whether ``y`` is out of the sensor range or out of reach of ``predicted``."""
        return self.verdict(y, predicted, u_max, u_assumed) is not None


@dataclass(frozen=True)
class ExogenousScreen:
    """The screen of the exogenous inputs (module docstring), with its state.

    Attributes
    ----------
    limit
        Largest plausible ``|w_j|`` per input (``inf``: none).
    step
        Largest plausible change of ``w_j`` per sample (``inf``: none).
    max_run
        Rate-bound violations in a row after which the input is accepted (re-anchored).
    """

    limit: np.ndarray
    step: np.ndarray
    max_run: int

    @classmethod
    def from_settings(cls, s: Any, n_exogenous: int) -> ExogenousScreen | None:
        """The screen of MPC settings (``None`` without ``plausibility_check`` or
        ``speed_max``, or with both bounds off)."""
        if not s.plausibility_check or s.speed_max <= 0 or n_exogenous < 1:
            return None
        lim = s.speed_range * s.speed_max if s.speed_range > 0 else math.inf
        stp = s.speed_step * s.speed_max if s.speed_step > 0 else math.inf
        if math.isinf(lim) and math.isinf(stp):
            return None
        return cls(np.full(n_exogenous, lim), np.full(n_exogenous, stp), int(s.max_implausible))

    def screen(self, w: np.ndarray, state: dict[str, Any]) -> tuple[np.ndarray, bool]:
        """``(input to use, flagged)``; ``state`` (``good``: last plausible input or ``None``,
        ``gap``: samples since, ``run``, ``total``, ``reanchor``: whether this sample
        re-anchored) is updated in place."""
        good = state["good"]
        state["reanchor"] = False
        if bool(np.any(np.abs(w) > self.limit)):
            bad_step = False
            out_of_range = True
        else:
            out_of_range = False
            bad_step = good is not None and bool(
                np.any(np.abs(w - good) > self.step * state["gap"]))
        if not (out_of_range or bad_step):
            state.update(good=w, gap=1, run=0)
            return w, False
        state["run"] += 1
        state["total"] += 1
        if bad_step and state["run"] >= self.max_run:  # re-anchor on a plausible speed
            state.update(good=w, gap=1, run=0, reanchor=True)
            return w, True
        state["gap"] += 1
        return (np.zeros_like(w) if good is None else good.copy()), True


def for_drive(settings: Any, drive: Any) -> Any:
    """MPC settings with the speed screen's bounds of a drive (module docstring).

    Parameters
    ----------
    settings
        MPC settings (:class:`~icndm_mpc.control.settings.MPCSettings` or a subclass).
    drive
        A :class:`~icndm_mpc.plants.motor.Motor` (motor file) or its ``PMSMParams``.

    Returns
    -------
    settings
        With ``speed_max = omega_e_max`` where it is 0 (unknown), and, for a motor file with
        ``[mechanics]`` and ``speed_safety > 0``, ``speed_step = (speed_safety * speed_rate +
        2 q) / speed_max`` (the rate bound per unit of ``speed_max``; ``q`` the declared speed
        sensor's quantum, :meth:`~icndm_mpc.plants.motor.Sensors.speed_quantum`, 0 without
        one: a healthy quantised speed is no glitch); otherwise as given; where both are 0,
        the current sensor's tolerances of the motor file's ``[sensors]``
        (``current_gain_tolerance``, ``current_offset_tolerance``: the tube's sensor term);
        and, where it is 0 and the file declares a speed sensor, ``speed_tolerance = 2 q``
        (two counts: the monitor's allowance for the measured speed's quantisation).
    """
    import dataclasses

    params = getattr(drive, "params", drive)
    if not hasattr(params, "omega_e_max"):
        return settings
    if settings.speed_max == 0:  # the speed screen's limit from the motor
        settings = dataclasses.replace(settings, speed_max=float(params.omega_e_max))
    sensors = getattr(drive, "sensors", None)
    if sensors is not None and settings.current_gain_tolerance == 0 \
            and settings.current_offset_tolerance == 0:  # the tube's sensor term
        settings = dataclasses.replace(settings,
                                       current_gain_tolerance=sensors.current_gain_tol,
                                       current_offset_tolerance=sensors.current_offset_tol)
    rate = drive.speed_rate() if callable(getattr(drive, "speed_rate", None)) else None
    if rate is not None:  # per sample of the motor file's ts: per sample of the controller's
        rate = rate * float(settings.ts) / float(drive.ts)
    quantum = (sensors.speed_quantum(int(params.p), float(drive.ts)) if sensors is not None
               and hasattr(sensors, "speed_quantum") else None)
    if quantum and settings.speed_tolerance == 0:
        settings = dataclasses.replace(settings, speed_tolerance=2.0 * quantum)
    if rate is not None and settings.speed_safety > 0 and settings.speed_max > 0:
        # a quantised speed moves by up to two counts a sample (one entering the filter's
        # window, one leaving it) on top of what the shaft can do
        step = settings.speed_safety * rate + (2.0 * quantum if quantum else 0.0)
        settings = dataclasses.replace(settings, speed_step=step / settings.speed_max)
    return settings
