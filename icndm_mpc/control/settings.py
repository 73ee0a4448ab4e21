"""Every controller's settings, in one module: typed, frozen, validated at construction.

Each class is read from its TOML file by :func:`~icndm_mpc.control.base.load_settings`
(unknown keys are a :class:`~icndm_mpc._core.errors.ConfigError` naming them):

* :class:`MPCSettings`: the tracking problem and the bookkeeping every MPC shares;
* :class:`NMPCSettings` (``nmpc.toml``), :class:`RTISettings` (``rti.toml``),
  :class:`SQPSettings` (``sqp.toml``): the three MPCs, each adding its solver's keys;
* :class:`PISettings` (``pi.toml``): the PI current controller;
* :class:`ReferenceSettings`: the current-reference generator (MTPA, field weakening, MTPV)
  of :mod:`icndm_mpc.control.references`.

The shipped files are in ``controllers/`` (package data through ``icndm_mpc/resources/``) and
document every key. This
module imports no solver: a setting is checked against the tuples of choices here, which the
solvers' modules import from it.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from icndm_mpc._core.errors import ConfigError
from icndm_mpc._core.validate import check_bool, check_int, positive
from icndm_mpc.control.base import load_settings
from icndm_mpc.control.monitor import REACTIONS

__all__ = ["MPCSettings", "NMPCSettings", "RTISettings", "SQPSettings", "PISettings",
           "ReferenceSettings", "ESTIMATOR_VOLTAGES", "NMPC_SOLVERS", "NMPC_HESSIANS",
           "BACKENDS", "LINEARIZATIONS",
           "QP_FORMS", "QP_SOLVERS", "CIRCLES", "SQP_KEYS", "ANTI_WINDUP", "VOLTAGE_LIMITS",
           "MAX_HORIZON", "MPC_TABLES", "OSQP_RHO_INTERVAL", "check_weights", "osqp_rho_interval",
           "sqp_settings"]

#: OSQP's ``adaptive_rho_interval`` of the RTI, a fixed interval: OSQP's default (0) adapts
#: rho on wall-clock time, which would make closed-loop runs depend on machine load.
OSQP_RHO_INTERVAL = 25


def osqp_rho_interval(settings: Any) -> int:
    """OSQP's ``adaptive_rho_interval`` for ``settings``: the SQP's ``osqp_rho_interval``, else
    :data:`OSQP_RHO_INTERVAL` (the RTI has no field of it)."""
    return int(getattr(settings, "osqp_rho_interval", OSQP_RHO_INTERVAL))

#: The voltage the estimator's one-step prediction uses: the command as issued, or the
#: voltage the plant reports it applied (``SampleContext.applied``, when given).
ESTIMATOR_VOLTAGES = ("issued", "applied")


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


#: The longest prediction horizon (steps) an MPC accepts: 20 ms at the motors' 100 us (the
#: shipped controllers use 10). The QP's set-up grows as N^2 to N^3: N = 1000 ran for minutes
#: in the Python RTI and in codegen before its first step.
MAX_HORIZON = 200


def _bytes(n: float) -> str:
    """``n`` bytes with a binary prefix (``182 TiB``)."""
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if n < 1024 or unit == "PiB":
            return f"{n:.3g} {unit}"
        n /= 1024
    return f"{n:.3g} PiB"


def _validate_common(s: Any) -> None:
    """Checks of :class:`MPCSettings` (run in its ``__post_init__``)."""
    check_int(s.horizon, "horizon", 1)
    if s.horizon > MAX_HORIZON:
        # the dense 2N x 2N condensed Hessian (two voltages per stage) alone, in float64
        need = 8.0 * (2 * s.horizon) ** 2
        raise ConfigError(f"horizon: expected at most {MAX_HORIZON} steps, got {s.horizon} (one "
                          f"dense matrix over its {2 * s.horizon} voltages, as the condensed "
                          f"QP's Hessian, would alone need {_bytes(need)} of memory)")
    positive(s.ts, "ts")
    check_int(s.substeps, "substeps", 1)
    q = check_weights(s.current_weights, "current_weights")
    r = check_weights(s.move_weights, "move_weights")
    t = check_weights(s.terminal_weights, "terminal_weights")
    if len(t) != len(q):
        raise ConfigError(
            f"current_weights and terminal_weights: expected one weight per current in each "
            f"(the same number), got {len(q)} ({list(q)}) and {len(t)} ({list(t)})"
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
    check_bool(s.plausibility_check, "plausibility_check")
    if positive(s.plausibility_factor, "plausibility_factor") < 1.0:
        raise ConfigError(
            f"plausibility_factor: expected a value >= 1, got {s.plausibility_factor!r}"
        )
    positive(s.plausibility_margin, "plausibility_margin", allow_zero=True)
    positive(s.sensor_range, "sensor_range", allow_zero=True)
    check_int(s.max_implausible, "max_implausible", 1)
    for key in ("speed_max", "speed_range", "speed_step", "speed_safety", "measurement_noise"):
        positive(getattr(s, key), key, allow_zero=True)
    check_bool(s.current_tightening, "current_tightening")
    check_bool(s.model_monitor, "model_monitor")
    check_bool(s.adaptive_tightening, "adaptive_tightening")
    check_int(s.monitor_window, "monitor_window", 1)
    if not 0.0 < positive(s.monitor_alarm, "monitor_alarm") < 1.0:
        raise ConfigError(f"monitor_alarm: expected a share in (0, 1), got {s.monitor_alarm!r}")
    if not 0.0 <= positive(s.current_gain_tolerance, "current_gain_tolerance",
                           allow_zero=True) < 0.5:
        raise ConfigError(f"current_gain_tolerance: expected a fraction in [0, 0.5), got "
                          f"{s.current_gain_tolerance!r}")
    positive(s.current_offset_tolerance, "current_offset_tolerance", allow_zero=True)
    positive(s.speed_tolerance, "speed_tolerance", allow_zero=True)
    if s.monitor_reaction not in REACTIONS:
        raise ConfigError(f"monitor_reaction: expected one of {REACTIONS}, got "
                          f"{s.monitor_reaction!r}")
    if s.estimator_voltage not in ESTIMATOR_VOLTAGES:
        raise ConfigError(f"estimator_voltage: expected one of {ESTIMATOR_VOLTAGES}, got "
                          f"{s.estimator_voltage!r}")
    # Store tuples (from_mapping already converts lists; direct construction may pass lists).
    object.__setattr__(s, "current_weights", q)
    object.__setattr__(s, "move_weights", r)
    object.__setattr__(s, "terminal_weights", t)


#: The tables of an MPC settings file, by concern, and the keys each holds (every field of
#: :class:`MPCSettings` and its subclasses in one table;
#: :func:`~icndm_mpc.control.base.load_settings` reads them into the flat dataclass and
#: refuses a key outside its table, naming the table it belongs in).
MPC_TABLES: dict[str, tuple[str, ...]] = {
    "horizon": ("horizon", "ts", "substeps", "current_weights", "move_weights",
               "terminal_weights"),
    "constraints": ("slack_weight_linear", "slack_weight_quadratic", "polygon_sides",
                   "current_tightening", "measurement_noise", "current_gain_tolerance",
                   "current_offset_tolerance"),
    "estimator": ("delay_compensation", "disturbance_estimator", "disturbance_gain",
                 "estimator_voltage"),
    "screens": ("plausibility_check", "plausibility_factor", "plausibility_margin",
               "sensor_range", "max_implausible", "speed_max", "speed_range", "speed_step",
               "speed_safety"),
    "monitor": ("model_monitor", "monitor_window", "monitor_alarm", "adaptive_tightening",
               "monitor_reaction", "speed_tolerance"),
    "solver": ("max_failures", "solver", "hessian", "max_iter", "tol", "nlpsol_options",
              "backend", "linearization", "linearization_points", "sqp_iterations", "sqp_tol",
              "sqp_prediction_tol", "sqp_step_limit", "qp_form", "qp_solver", "daqp_max_iter",
              "osqp_eps_abs", "osqp_eps_rel", "osqp_max_iter", "osqp_polishing",
              "osqp_check_termination", "osqp_check_dualgap", "osqp_rho_interval",
              "codegen_dir"),
}


@dataclass(frozen=True)
class MPCSettings:
    """Settings shared by every MPC variant (:class:`NMPCSettings`, ``RTISettings``).

    Weights act on quantities scaled by the limits: current error ``(i - i*) / i_max`` per axis,
    input moves ``(v_k - v_{k-1}) / u_max`` per axis, slack ``s = |i|^2 / i_max^2 - 1``.
    ``estimator_voltage``: the voltage of the estimator's (and the screen's) one-step
    prediction, ``"issued"`` (the commands; the estimate then also absorbs a systematic
    inverter error) or ``"applied"`` (``SampleContext.applied`` when given: the model error
    alone). ``plausibility_*``, ``sensor_range`` and ``max_implausible``: the screen of implausible
    measurements (:mod:`icndm_mpc.control.plausibility`; margin and range per unit of
    ``i_max``, range 0: none); ``speed_max`` (rad/s, the electrical speed at the motor's
    ``n_max``; the registry sets it from the motor, 0: unknown, no speed screen),
    ``speed_range`` and ``speed_step`` (per unit of ``speed_max``; 0: that bound off): the
    screen of the measured speed (:class:`~icndm_mpc.control.plausibility.ExogenousScreen`);
    ``speed_safety``: the rate bound from a motor file's mechanics, ``speed_safety`` times
    :meth:`~icndm_mpc.plants.motor.Motor.speed_rate`, replaces ``speed_step`` where the
    controller is built for a motor file with ``[mechanics]``
    (:func:`~icndm_mpc.control.plausibility.for_drive`; 0: ``speed_step`` as given, which is
    also the fallback, 1.0, without mechanics);
    ``current_tightening``: the tube (certified contraction, calibrated error bound:
    :mod:`icndm_mpc.control.tube`) and ``measurement_noise`` (A, a bound on the current
    measurement's error, which the tube adds); ``model_monitor``, ``monitor_window``,
    ``monitor_alarm``, ``adaptive_tightening``: the runtime model monitor
    (:mod:`icndm_mpc.control.monitor`; every MPC, the compiled RTI's in C);
    ``monitor_reaction``: what it does while the model is outside its envelope, ``"none"``
    (the default: a verdict only; why, in :mod:`icndm_mpc.control.monitor`), ``"derate"``
    (the current limit lowered by the sensor-gain error the residual implies) or ``"safe"``
    (zero current, held until ``reset``); ``current_gain_tolerance`` (a fraction) and
    ``current_offset_tolerance`` (A): the current sensor's declared tolerances (a motor file's
    ``[sensors]``, :func:`~icndm_mpc.control.plausibility.for_drive`), which the tube adds to
    every stage's margin as ``gain_tol i_max + offset_tol``; ``speed_tolerance`` (rad/s
    electrical): the measured speed's declared error bound (a motor file's speed sensor), which
    the monitor allows for: each residual is shortened by what a speed off by it explains.
    """

    #: The file's tables (:data:`MPC_TABLES`).
    TABLES: ClassVar[dict[str, tuple[str, ...]]] = MPC_TABLES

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
    estimator_voltage: str = "issued"
    max_failures: int = 5
    plausibility_check: bool = True
    plausibility_factor: float = 2.0
    plausibility_margin: float = 0.1
    sensor_range: float = 0.0
    max_implausible: int = 5
    speed_max: float = 0.0
    speed_range: float = 1.5
    speed_step: float = 1.0
    speed_safety: float = 2.0
    current_tightening: bool = False
    measurement_noise: float = 0.0
    model_monitor: bool = True
    monitor_window: int = 50
    monitor_alarm: float = 0.2
    adaptive_tightening: bool = False
    monitor_reaction: str = "none"
    current_gain_tolerance: float = 0.0
    current_offset_tolerance: float = 0.0
    speed_tolerance: float = 0.0

    def __post_init__(self) -> None:
        _validate_common(self)




# ---------------------------------------------------------------- NMPC
#: Solvers the NMPC accepts: interior point (ipopt) or CasADi's SQP with the qrqp QP solver.
NMPC_SOLVERS = ("ipopt", "sqpmethod")
#: Hessian of the Lagrangian: exact (second derivatives of the model) or a quasi-Newton
#: ("limited-memory") approximation that needs only first derivatives of the model.
NMPC_HESSIANS = ("exact", "limited-memory")


def _checked_options(value: Any, name: str) -> dict[str, Any]:
    """A deep copy of a (nested) options table with string keys."""
    if not isinstance(value, Mapping):
        raise ConfigError(f"{name}: expected a table of options, got {type(value).__name__}")
    out: dict[str, Any] = {}
    for k, v in value.items():
        if not isinstance(k, str):
            raise ConfigError(f"{name}: expected string keys, got {k!r}")
        out[k] = _checked_options(v, f"{name}.{k}") if isinstance(v, Mapping) else v
    return out



@dataclass(frozen=True)
class NMPCSettings(MPCSettings):
    """Settings of :class:`NMPC` (``controllers/nmpc.toml`` documents every key).

    ``nlpsol_options`` is passed to ``casadi.nlpsol``, merged over the defaults of
    :func:`nlpsol_options` (nested tables such as ``ipopt`` merge key by key); CasADi checks
    its keys when the controller is built.
    """

    solver: str = "ipopt"
    hessian: str = "exact"
    max_iter: int = 100
    tol: float = 1e-8
    # A plain dict (copied here) so that settings pickle and deep-copy; not hashed.
    nlpsol_options: Mapping[str, Any] = field(default_factory=dict, hash=False)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.solver not in NMPC_SOLVERS:
            raise ConfigError(f"solver: expected one of {NMPC_SOLVERS}, got {self.solver!r}")
        if self.hessian not in NMPC_HESSIANS:
            raise ConfigError(f"hessian: expected one of {NMPC_HESSIANS}, got {self.hessian!r}")
        check_int(self.max_iter, "max_iter", 1)
        positive(self.tol, "tol")
        object.__setattr__(
            self, "nlpsol_options", _checked_options(self.nlpsol_options, "nlpsol_options")
        )



# ---------------------------------------------------------------- RTI, SQP
#: Where the RTI's sample runs: ``"c"`` the whole sample as one generated C function
#: (:class:`~icndm_mpc.control.compiled.CompiledRTIController`, the default), ``"python"`` this
#: module's :class:`RTIController` (the readable reference; the tests compare the two).
BACKENDS = ("c", "python")

#: ``linearization`` setting -> strategy.
LINEARIZATIONS = ("c", "casadi")

#: QP forms of the compiled RTI.
QP_FORMS = ("sparse", "condensed")
#: QP solvers of the compiled RTI: OSQP's generated code (ADMM) or DAQP (a dual active-set
#: method for small dense QPs; the static library and headers the casadi package ships),
#: condensed form only.
QP_SOLVERS = ("osqp", "daqp")
#: How the voltage circle enters the QP: ``"polygon"`` the inscribed polygon (the RTI's; the
#: SQP's fixed point loses ``1 - cos(pi / sides)`` of the radius), ``"linearized"`` the circle
#: ``|u|^2 <= rho^2`` linearised at the iterate plus the circumscribed polygon as a bound on
#: the step (a converged SQP meets the exact circle: the NMPC's problem).
CIRCLES = ("polygon", "linearized")

@dataclass(frozen=True)
class RTISettings(MPCSettings):
    """Settings of :class:`RTIController` (``controllers/rti.toml`` documents every key).

    The horizon, weights, slack, delay and disturbance keys are those of
    :class:`~icndm_mpc.control.mpc.MPCSettings`. ``sqp_iterations`` extra QPs per sample, each
    linearised at the last solution, stop early once one of two rules holds (each ``0``: off):
    after the first QP, no input moved by more than ``sqp_tol`` (a fraction of ``u_max``) from
    the last solution; or, the first QP's included, the model's own next state under the
    solution's first input is within ``sqp_prediction_tol`` (A) of the QP's linearised one (the
    linearisation holds where the tube's first stage is judged: a sample near its last plan
    solves one QP, a step of the reference iterates).
    """

    sqp_iterations: int = 0
    sqp_tol: float = 0.0
    sqp_prediction_tol: float = 0.0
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
        positive(self.sqp_tol, "sqp_tol", allow_zero=True)
        positive(self.sqp_prediction_tol, "sqp_prediction_tol", allow_zero=True)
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



@dataclass(frozen=True)
class SQPSettings(RTISettings):
    """Settings of :class:`CompiledSQPController`: the RTI's keys plus the SQP's.

    Attributes
    ----------
    sqp_iterations
        The most SQP iterations after the first QP (``>= 1``).
    sqp_prediction_tol
        ``0``: the RTI's early stop on the first stage's prediction is off (an SQP iterates to
        ``sqp_tol``, its fixed point the NMPC's).
    sqp_tol
        Converged when no input moves by more than this fraction of ``u_max`` between two
        iterates (``> 0``; ``2e-3`` = 0.35 V on the default motor).
    sqp_step_limit
        Longest SQP step, as a fraction of ``u_max`` per input (``0``: full steps).
    osqp_eps_abs, osqp_eps_rel
        Tighter than the RTI's (each QP must be solved well enough for the SQP to converge).
    osqp_max_iter
        ADMM iterations per QP (bounds the step time with ``sqp_iterations``).
    osqp_rho_interval
        OSQP's ``adaptive_rho_interval`` (ADMM iterations between step-size updates, each a
        refactorisation); the RTI's is 25.
    linearization_points
        ``0`` (or ``horizon``): the model is linearised at every step. Fewer points change the
        problem whose fixed point the SQP finds (the model between points is the linearisation
        of the last point), so they are refused.
    """

    sqp_iterations: int = 4
    sqp_tol: float = 2e-3
    sqp_step_limit: float = 0.25
    osqp_eps_abs: float = 1e-5
    osqp_eps_rel: float = 1e-5
    osqp_max_iter: int = 100
    osqp_rho_interval: int = OSQP_RHO_INTERVAL

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.sqp_iterations < 1:
            raise ConfigError(f"sqp_iterations: expected >= 1 for an SQP, got "
                              f"{self.sqp_iterations}")
        positive(self.sqp_tol, "sqp_tol")
        positive(self.sqp_step_limit, "sqp_step_limit", allow_zero=True)
        check_int(self.osqp_rho_interval, "osqp_rho_interval", 1)
        if self.linearization_points not in (0, self.horizon):
            raise ConfigError(
                "linearization_points: expected 0 (every step) for an SQP, whose fixed point "
                f"must be that of the model's own dynamics, got {self.linearization_points}")


#: The keys whose SQP defaults differ in meaning or value from the RTI's (``rti.toml``).
SQP_KEYS = ("sqp_iterations", "sqp_tol", "sqp_prediction_tol", "sqp_step_limit", "osqp_eps_abs",
            "osqp_eps_rel", "osqp_max_iter", "osqp_rho_interval", "linearization_points")


def sqp_settings(rti: RTISettings, **overrides: Any) -> SQPSettings:
    """SQP settings from RTI settings: the problem's keys of ``rti``, the SQP's defaults for
    :data:`SQP_KEYS`, then ``overrides``."""
    base = {f.name: getattr(rti, f.name) for f in dataclasses.fields(rti)}
    defaults = SQPSettings()
    base.update({k: getattr(defaults, k) for k in SQP_KEYS}, **overrides)
    return SQPSettings(**base)



# ---------------------------------------------------------------- PI
ANTI_WINDUP = ("back_calculation", "clamping", "none")
VOLTAGE_LIMITS = ("d_priority", "scale")


@dataclass(frozen=True)
class PISettings:
    """Settings of the PI current controller (``controllers/pi.toml``).

    Attributes
    ----------
    bandwidth_rad_s
        Closed-loop current bandwidth ``w_b`` in **rad/s** (not Hz), the same for both axes.
    ts
        Sample time in s.
    delay_steps
        Computation delay of the loop in samples (0 or more) that the design accounts for;
        :func:`~icndm_mpc.closedloop.sim.closed_loop` refuses a plant with another delay (or sample
        time).
    min_phase_margin_deg
        Designs whose phase margin (from ``control.stability_margins``) is below this are
        rejected with :class:`~icndm_mpc._core.errors.ConfigError`.
    anti_windup
        ``"clamping"`` (conditional integration: an axis stops integrating while it is limited
        and the error pushes further into the limit), ``"back_calculation"`` (the integrator is
        corrected by ``anti_windup_gain`` times the part of the voltage the limit removed) or
        ``"none"`` (only for demonstrating wind-up). Clamping is the default: with the
        pole-zero-cancelling gains an integrator pushed away by back-calculation returns only
        with the cancelled plant pole ``L / R`` (20-70 ms here), i.e. slowly.
    anti_windup_gain
        Back-calculation gain in (0, 1]: fraction of the limited-away voltage removed from the
        integrator per sample (1: the integrator tracks the limited output at once).
    voltage_limit
        ``"d_priority"``: ``v_d`` is kept (clipped to ``u_max``) and ``v_q`` gets what is left of
        the circle, as usual in field weakening; ``"scale"``: the vector is scaled back onto the
        circle, keeping its angle.
    decoupling
        Add the speed-dependent cross-coupling and back-EMF feed-forward.
    """

    bandwidth_rad_s: float = 2000.0
    ts: float = 1e-4
    delay_steps: int = 1
    min_phase_margin_deg: float = 60.0
    anti_windup: str = "clamping"
    anti_windup_gain: float = 1.0
    voltage_limit: str = "d_priority"
    decoupling: bool = True

    def __post_init__(self) -> None:
        positive(self.bandwidth_rad_s, "PISettings.bandwidth_rad_s")
        positive(self.ts, "PISettings.ts")
        if isinstance(self.delay_steps, bool) or not isinstance(self.delay_steps, int):
            raise ConfigError(
                f"PISettings.delay_steps: expected an integer >= 0, got {self.delay_steps!r}"
            )
        if self.delay_steps < 0:
            raise ConfigError(f"PISettings.delay_steps: expected >= 0, got {self.delay_steps}")
        pm = positive(self.min_phase_margin_deg, "PISettings.min_phase_margin_deg", allow_zero=True)
        if pm >= 90.0:
            raise ConfigError(f"PISettings.min_phase_margin_deg: expected < 90, got {pm}")
        if self.anti_windup not in ANTI_WINDUP:
            raise ConfigError(
                f"PISettings.anti_windup: expected one of {ANTI_WINDUP}, got {self.anti_windup!r}"
            )
        g = positive(self.anti_windup_gain, "PISettings.anti_windup_gain")
        if g > 1.0:
            raise ConfigError(f"PISettings.anti_windup_gain: expected in (0, 1], got {g}")
        if self.voltage_limit not in VOLTAGE_LIMITS:
            raise ConfigError(
                f"PISettings.voltage_limit: expected one of {VOLTAGE_LIMITS}, "
                f"got {self.voltage_limit!r}"
            )
        if not isinstance(self.decoupling, bool):
            raise ConfigError(
                f"PISettings.decoupling: expected true or false, got {self.decoupling!r}"
            )

    @classmethod
    def from_toml(cls, path: str | Path, section: str | None = None) -> PISettings:
        """Load from a TOML file (unknown keys rejected), e.g. ``controllers/pi.toml``."""
        return load_settings(cls, path, section)




@dataclass(frozen=True)
class ReferenceSettings:
    """Settings of the current-reference generator (:mod:`icndm_mpc.control.references`).

    Attributes
    ----------
    voltage_margin
        Share of the voltage circle ``u_max`` a steady-state reference may use, in ``(0, 1]``
        (the rest is the current loop's headroom for transients and model error).
    current_margin
        Share of ``i_max`` a reference may use, in ``(0, 1]``.
    angles
        Current angles of the search (half plane); the torque is met exactly along each angle,
        so this sets how close to the optimal angle a reference is (0.125 deg by default).
    radii
        Current magnitudes of the polar grid that brackets the torque and finds the largest
        torque under the limits (MTPV and current limit).
    """

    voltage_margin: float = 0.9
    current_margin: float = 1.0
    angles: int = 1441
    radii: int = 401

    def __post_init__(self) -> None:
        for name in ("voltage_margin", "current_margin"):
            v = positive(getattr(self, name), f"ReferenceSettings.{name}")
            if v > 1.0:
                raise ConfigError(f"ReferenceSettings.{name}: expected in (0, 1], got {v}")
        check_int(self.angles, "ReferenceSettings.angles", 16)
        check_int(self.radii, "ReferenceSettings.radii", 16)
