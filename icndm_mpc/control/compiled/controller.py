"""The compiled RTI as a Python controller: one ``ctypes`` call per sample.

:class:`CompiledRTIController` has the interface of
:class:`~icndm_mpc.control.rti.RTIController` (same settings dataclass, same limits, ``reset()``,
``step(measurement, reference, exogenous) -> Action``) and the same per-sample maths, but the
whole sample -- delay prediction, disturbance estimate, warm start, linearisation, QP assembly
and solve (DAQP compiled from its sources, or OSQP's generated C), fallback, projection onto
the voltage circle -- is the C function ``icndm_rti_step`` (:mod:`icndm_mpc.control.compiled
.build`). Python only copies the three arguments into buffers, makes the call and wraps the
result in an :class:`Action`. Each controller owns its ``icndm_rti_workspace`` (a buffer of
the library's size); a DAQP library is loaded once and shared, an OSQP one (whose generated
solver is static) is loaded as a private copy per controller. On load, the library's
``icndm_rti_layout`` (struct sizes, return codes) is checked against the mirrors here.

A :class:`~icndm_mpc.control.base.SampleContext` is mirrored in C: ``context.u_max`` is this
sample's circle (the polygon's facets, the linearised circle and the projection scale with it),
``context.applied`` (with ``estimator_voltage = "applied"``; ignored with ``"issued"``, as in
Python) the voltage that acted during the last sample, with which the disturbance estimator
predicts this measurement instead of with the command it assumed.

A context limit within ``1e-12`` relative of the nominal one is the nominal one, and the last
command is re-projected onto this sample's circle for the delay prediction when the circle
shrank since it was issued (as :meth:`~icndm_mpc.control.mpc_base.MPCBase.step`).

Also mirrored in C, with the Python MPCs' semantics:

* the plausibility screen of the measurement (``plausibility_check``, ``plausibility_factor``,
  ``plausibility_margin``, ``sensor_range``, ``max_implausible``;
  :mod:`icndm_mpc.control.plausibility`): the model's per-volt reach is computed here at
  construction, as the Python MPCs do, and passed to C; an implausible measurement is replaced
  by the one-step prediction (zeros at the first sample), is not folded into the disturbance
  estimate, is flagged in ``Action.info["implausible"]`` and counted in
  ``info["implausible_total"]``; the ``max_implausible``-th out of reach in a row is accepted
  (``info["reanchored"]``, the estimate restarts), the ``max_implausible``-th out of the sensor
  range in a row raises :class:`SolverError`; the speed screen
  (:class:`~icndm_mpc.control.plausibility.ExogenousScreen`: ``speed_max``, ``speed_range``,
  ``speed_step``, ``info["exogenous_implausible"]``);
* ``current_tightening``: the tube of the model card, a certified contraction around a
  calibrated error bound (:func:`icndm_mpc.control.tube.current_tube`; :class:`ConfigError`
  without a passing certificate, or with a card of other weights) lowers the current rows'
  upper bounds of every QP of the sample, by the same scaled amounts
  as the Python RTI (``tube``: the tube, ``None`` when off).

* the runtime model monitor and its adaptive tube (:mod:`icndm_mpc.control.monitor`;
  :mod:`~icndm_mpc.control.compiled.monitoring`): the Python MPCs' ``Action.info`` entries
  and :meth:`CompiledRTIController.monitor_stats`.

Not mirrored: ``linearization`` (how the Python RTI evaluates its linearisation; here it is
always compiled, at the ``linearization_points`` of the settings as there) and
``osqp_polishing`` (refused).
"""

from __future__ import annotations

import ctypes
import operator
import time
from pathlib import Path
from typing import Any

import numpy as np

from icndm_mpc._core.errors import ConfigError, ExportError, ShapeError, SolverError
from icndm_mpc._core.validate import as_array, positive
from icndm_mpc.control.base import Action, Controller, SampleContext
from icndm_mpc.control.compiled import monitoring, settings_table
from icndm_mpc.control.compiled.abi import (
    CODES,
    DAQP_EXIT_FLAGS,
    IMPLAUSIBLE,
    MESSAGES,
    CSettings,
    check_layout,
    info_type,
    load_library,
    load_private,
)
from icndm_mpc.control.compiled.build import (
    ControllerSpec,
    build_library,
    c_settings,
    plausibility_reach,
    tightening,
)
from icndm_mpc.control.inject import MESSAGE as INJECTED_MESSAGE
from icndm_mpc.control.monitor import REACTIONS
from icndm_mpc.control.settings import CIRCLES, QP_FORMS
from icndm_mpc.export.codegen import user_cache_dir

__all__ = ["CompiledRTIController", "DEFAULT_FORM", "CSettings", "CODES", "MESSAGES",
           "check_layout", "load_library"]

#: ``icndm_rti_info.message`` values the step reads.
_OK, _INJECTED = MESSAGES["OK"], MESSAGES["INJECTED"]
#: The fields of ``icndm_rti_info`` that every step reads, in one call (the hot path).
_INFO = operator.attrgetter("message", "qp_status", "qps", "step", "converged", "implausible",
                            "implausible_total", "reanchored", "reanchor_total",
                            "exogenous_implausible", "exogenous_implausible_total",
                            "iterations", "applied_implausible", "reference_clipped",
                            "recovered", "exogenous_reanchored")
#: The QP form of the compiled RTI unless told otherwise: the condensed one was faster at the
#: p99 (and the median) on recorded closed-loop QPs of the shipped ICNDM (benchmarks/rti_c.py).
DEFAULT_FORM = "condensed"
#: The message of a failure injected with :meth:`CompiledRTIController.fail_next`: that of
#: :func:`icndm_mpc.control.inject.fail_next_solves`.
INJECTED = INJECTED_MESSAGE
_ARGS = ("measurement", "reference", "exogenous")
def _default_cache() -> Path:
    # the per-user private cache, never a shared temp folder another user could plant code in
    return user_cache_dir()


class CompiledRTIController(Controller):
    """Real-time-iteration MPC whose whole sample is one generated C function.

    Parameters
    ----------
    model
        :class:`~icndm_mpc.export.PredictionModel` (2 manipulated inputs).
    settings
        :class:`~icndm_mpc.control.rti.RTISettings` (``linearization`` is ignored: the
        linearisation is always compiled; ``osqp_polishing`` must be false).
    u_max
        Radius of the voltage circle (V).
    i_max
        Current limit (A), soft.
    form
        QP form, ``"condensed"`` (states eliminated) or ``"sparse"`` (the Python RTI's QP,
        value for value: the same iterates); ``None``: ``settings.qp_form``.
    circle
        ``"polygon"`` (the RTI's inscribed polygon) or ``"linearized"`` (the circle
        linearised at the iterate, :data:`~icndm_mpc.control.qp.CIRCLES`).
    card
        The model card for ``current_tightening`` (default: ``model.card``).

    Notes
    -----
    The controller's state lives in its own workspace buffer (``icndm_rti_workspace``); a DAQP
    library is loaded once per process, an OSQP library (a static solver) once per
    controller, from a private copy. ``Action.info`` holds ``qp_status``, ``message``,
    ``x_pred`` (on a solved QP), ``disturbance``, ``x0``, ``implausible`` and
    ``implausible_total``, as the Python RTI's, and the model monitor's entries. ``tube``:
    the current tube (calibrated error bound, certified contraction:
    :func:`~icndm_mpc.control.tube.current_tube`; ``None`` unless ``current_tightening``); the
    adaptive tube's margins in use are :meth:`monitor_stats`'s ``margins`` (the Python RTI
    moves its ``tube``).
    """

    name = "rti-c"

    def __init__(self, model: Any, settings: Any, u_max: float, i_max: float,
                 form: str | None = None, circle: str = "polygon",
                 card: Any = None) -> None:
        # the set-up in its steps: checks, derived values, build, bindings, the library's init
        spec = self._check(model, settings, u_max, i_max, form, circle, card)
        values = self._derive(spec)
        daqp = settings.qp_solver == "daqp"
        cache = Path(settings.codegen_dir) if settings.codegen_dir else _default_cache()
        self.library = build_library(spec, cache)
        self._lib = load_library(self.library) if daqp else load_private(self.library)
        self._bind(check_layout(self._lib, self.nx, self.nu, self.ne, self.N, daqp))
        self._init(values)

    def _check(self, model: Any, settings: Any, u_max: float, i_max: float, form: str | None,
               circle: str, card: Any) -> ControllerSpec:
        """Check the arguments and keep them; the generator's :class:`ControllerSpec`."""
        from icndm_mpc.control.settings import RTISettings

        if not isinstance(settings, RTISettings):
            raise ConfigError(f"settings: expected RTISettings, got {type(settings).__name__}")
        if form is None:
            form = settings.qp_form
        if form not in QP_FORMS:
            raise ConfigError(f"form: expected one of {QP_FORMS}, got {form!r}")
        if circle not in CIRCLES:
            raise ConfigError(f"circle: expected one of {CIRCLES}, got {circle!r}")
        for attr in ("n_states", "n_inputs", "n_exogenous", "jacobians", "discrete"):
            if not hasattr(model, attr):
                raise ConfigError(
                    f"model: expected a PredictionModel with {attr!r}, got {type(model).__name__}"
                )
        self.model, self.settings, self.form, self.circle = model, settings, form, circle
        self._use_applied = getattr(settings, "estimator_voltage", "issued") == "applied"
        self.u_max = positive(u_max, "u_max")
        self.i_max = positive(i_max, "i_max")
        self.nx, self.ne = int(model.n_states), int(model.n_exogenous)
        self.nu = int(model.n_inputs) - self.ne
        self.N = settings.horizon
        self.ts, self.delay_steps = float(settings.ts), int(settings.delay_compensation)
        if self.nu != 2:
            raise ShapeError(
                f"model: the voltage polygon needs 2 manipulated inputs, got {self.nu}"
            )
        for name, n in (("current_weights", self.nx), ("move_weights", self.nu)):
            if len(getattr(settings, name)) != n:
                raise ConfigError(f"{name}: expected {n} entries, got "
                                  f"{len(getattr(settings, name))}")
        return ControllerSpec(model, settings, self.u_max, self.i_max, form, circle, card)

    def _derive(self, spec: ControllerSpec) -> dict[str, Any]:
        """The tube, the monitor's values and the screen's reach: the library's settings by
        field (:func:`~icndm_mpc.control.compiled.build.c_settings`)."""
        settings, model = spec.settings, spec.model
        # ConfigError: current_tightening without a passing certificate
        self.tube, tight = tightening(spec.model_card(), settings, self.i_max, model)
        if settings.model_monitor and not settings.current_tightening:  # (tightening checks)
            from icndm_mpc.control.tube import check_card_binding

            check_card_binding(spec.model_card(), model, require=False)
        mon = monitoring.monitor_values(spec.model_card(), settings, self.nx, self.ne,
                                        self.tube)
        self._monitor_on = bool(mon["model_monitor"])
        self._adaptive = bool(mon["adaptive_tightening"])
        self._derating = REACTIONS[mon["monitor_reaction"]] == "derate"
        reach = plausibility_reach(model, settings, self.u_max, self.i_max)
        return c_settings(settings, reach, tight, self.ne, mon, self.nx)

    def _bind(self, ws_size: int) -> None:
        """This controller's workspace, its buffers and the library's functions' types."""
        lib = self._lib
        # this controller's workspace (8-byte aligned; the C wires pointers into it at init)
        self._ws = (ctypes.c_double * (ws_size // 8 + 1))()
        wsa = ctypes.addressof(self._ws)
        # measurement, reference, exogenous, u, applied; plan of solve_from
        self._bufs = [np.zeros(n) for n in (self.nx, self.nx, self.ne, self.nu, self.nu)]
        self._plan = np.zeros((self.N, self.nu))
        self._info = info_type(self.nx, self.N)()
        step = lib.icndm_rti_step_ctx
        vp = ctypes.c_void_p
        step.argtypes = [vp, vp, vp, vp, ctypes.c_double, vp, vp, vp]
        step.restype = ctypes.c_int
        b0, b1, b2, b3, b4 = (b.ctypes.data for b in self._bufs)
        ia = ctypes.addressof(self._info)
        um = self.u_max
        self._call = lambda: step(wsa, b0, b1, b2, um, None, b3, ia)
        self._call_ctx = lambda u_max, applied: step(wsa, b0, b1, b2, u_max, applied, b3, ia)
        self._applied_addr = b4
        self._wsa = wsa
        lib.icndm_rti_solve_from.argtypes = [vp] * 6 + [ctypes.c_double, vp, vp]
        lib.icndm_rti_solve_from.restype = ctypes.c_int
        self._d = np.ctypeslib.as_array(self._info.disturbance)
        self._x0 = np.ctypeslib.as_array(self._info.x0)
        self._xp = np.ctypeslib.as_array(self._info.x_pred).reshape(self.N, self.nx)
        lib.icndm_rti_fail_next.argtypes = [vp, ctypes.c_int]
        lib.icndm_rti_reset.argtypes = [vp]
        lib.icndm_rti_monitor.argtypes = [vp, vp]
        self._stats = monitoring.stats_type(self.N)()
        lib.icndm_rti_init.argtypes = [vp, vp]
        lib.icndm_rti_init.restype = ctypes.c_int
        self._shapes = ((self.nx,), (self.nx,), (self.ne,))

    def _init(self, values: dict[str, Any]) -> None:
        """``icndm_rti_init`` with these settings; a refusal names the field."""
        cs = settings_table.pack(values, self.nx, self.ne, self.N,
                                 CSettings(self.N, self.ne, self.nx))
        rc = self._lib.icndm_rti_init(self._wsa, ctypes.addressof(cs))
        if rc != 0:
            raise ConfigError(f"settings: the compiled controller refused "
                              f"{settings_table.refusal(rc, values)}")

    def reset(self) -> None:
        """Forget warm starts, the disturbance estimate, past commands and failure counts."""
        self._lib.icndm_rti_reset(self._wsa)

    def fail_next(self, n: int = 1) -> None:
        """Test hook: treat the next ``n`` QPs as failed (the solver is not called).

        The count survives :meth:`reset`; a new call replaces it (``0`` disarms).
        """
        if isinstance(n, bool) or not isinstance(n, int) or n < 0:
            raise ConfigError(f"n: expected an int >= 0, got {n!r}")
        self._lib.icndm_rti_fail_next(self._wsa, n)

    def step(self, measurement: Any, reference: Any, exogenous: Any,
             context: SampleContext | None = None) -> Action:
        """One sample (as :meth:`~icndm_mpc.control.rti.RTIController.step`).

        Parameters
        ----------
        measurement, reference, exogenous
            As the Python RTI's.
        context
            This sample's voltage limit and the last applied voltage (module docstring);
            ``None``: the nominal limit, commands acted as issued.

        Raises
        ------
        ShapeError, NonFiniteError
            On a wrongly shaped or non-finite argument (nothing changes).
        ConfigError
            On a context limit that is not a finite number > 0 (nothing changes).
        SolverError
            On the ``max_failures``-th failed QP or the ``max_implausible``-th measurement out
            of the sensor range in a row.
        """
        t0 = time.perf_counter()
        args = (measurement, reference, exogenous)
        bufs = self._bufs
        f8 = np.float64
        for a, shape in zip(args, self._shapes, strict=False):
            if type(a) is not np.ndarray or a.shape != shape or a.dtype != f8:
                for b, v, nm, sh in zip(bufs, args, _ARGS, self._shapes, strict=False):
                    b[:] = as_array(v, nm, sh)  # raises the Python RTI's errors
                break
        else:
            bufs[0][:] = measurement
            bufs[1][:] = reference
            bufs[2][:] = exogenous
        if context is None:
            rc = self._call()
        else:
            rc = self._call_ctx(*self._context(context))
        return self._action(rc, args, t0)

    def _context(self, context: SampleContext) -> tuple[float, int | None]:
        """``(u_max, address of the applied voltage or None)`` of a sample context."""
        u_max = self.u_max
        if context.u_max is not None:
            u_max = positive(context.u_max, "context.u_max")
        applied = None
        if context.applied is not None and self._use_applied:
            self._bufs[4][:] = as_array(context.applied, "context.applied", (self.nu,))
            applied = self._applied_addr
        return u_max, applied

    def _action(self, rc: int, args: tuple[Any, ...], t0: float) -> Action:
        """The :class:`Action` of the step that returned ``rc``."""
        info = self._info
        if rc < 0:
            self._raise(rc, args)
        (msg, qs, qps, sqp_step, converged, implausible, implausible_total, reanchored,
         reanchor_total, exo, exo_total, iterations, applied_bad, ref_clipped,
         recovered, exo_reanchored) = _INFO(info)
        out: dict[str, Any] = {}
        if msg == _INJECTED:
            out["message"] = INJECTED
        else:
            out["qp_status"] = qs
            out["message"] = "ok" if msg == _OK else self._status(qs)
            if rc == 0:
                out["x_pred"] = self._xp.copy()
            out["qps"] = qps
            out["sqp_step"] = sqp_step
            out["converged"] = bool(converged)
        out["disturbance"] = self._d.copy()
        out["x0"] = self._x0.copy()
        out["implausible"] = bool(implausible)
        out["implausible_total"] = implausible_total
        out["reanchored"] = bool(reanchored)
        out["reanchor_total"] = reanchor_total
        out["exogenous_implausible"] = bool(exo)
        out["exogenous_implausible_total"] = exo_total
        out["exogenous_reanchored"] = bool(exo_reanchored)
        out["applied_implausible"] = bool(applied_bad)
        out["reference_clipped"] = bool(ref_clipped)
        out["recovered"] = bool(recovered)
        if self._monitor_on:  # the Python MPCs' entries (icndm_mpc.control.monitor)
            out.update(monitoring.action_info(info, self._adaptive, self._derating))
        return Action(self._bufs[3].copy(), "ok" if rc == 0 else "fallback", iterations,
                      time.perf_counter() - t0, out)

    def monitor_stats(self) -> dict[str, Any]:
        """The C monitor's statistics (``icndm_rti_monitor``;
        :func:`~icndm_mpc.control.compiled.monitoring.stats`): ``share``, ``bias``, ``peak``,
        ``outside``, ``samples_outside``, ``w_scale``, ``tube_w``, the tube's ``margins``..."""
        if self._lib.icndm_rti_monitor(self._wsa, ctypes.addressof(self._stats)) != 0:
            raise ExportError("compiled controller: icndm_rti_monitor refused its workspace")
        return monitoring.stats(self._stats)

    def solve_from(self, x0: Any, u_prev: Any, exogenous: Any, reference: Any,
                   disturbance: Any, u_max: float | None = None) -> np.ndarray | None:
        """One open-loop solve from given data: the plan (N, nu) in V, or None if it failed.

        Warm-started from the last solution (which it replaces), as the closed loop's solves
        are; the estimator, the commands and the fallback state are left alone. For comparing
        with another solver on recorded ``(x0, u_prev, w, ref, d)`` of its closed loop.
        """
        vals = [as_array(v, nm, (n,)) for v, nm, n in (
            (x0, "x0", self.nx), (u_prev, "u_prev", self.nu), (exogenous, "exogenous", self.ne),
            (reference, "reference", self.nx), (disturbance, "disturbance", self.nx))]
        um = self.u_max if u_max is None else positive(u_max, "u_max")
        rc = self._lib.icndm_rti_solve_from(self._wsa, *(v.ctypes.data for v in vals), um,
                                            self._plan.ctypes.data,
                                            ctypes.addressof(self._info))
        return self._plan.copy() if rc == 0 else None

    def _status(self, qp_status: int) -> str:
        """The message of a failed QP: the solver and its status (OSQP's, as the Python RTI
        words it; DAQP's exit flag and its name)."""
        if self.settings.qp_solver == "daqp":
            name = DAQP_EXIT_FLAGS.get(qp_status, "unknown")
            return f"daqp exit flag {qp_status} ({name})"
        return f"osqp status {qp_status}"

    def _raise(self, rc: int, args: tuple[Any, ...]) -> None:
        if CODES["BAD_EXOGENOUS"] <= rc <= CODES["BAD_MEASUREMENT"]:
            i = -rc - 1
            as_array(args[i], _ARGS[i], self._shapes[i])  # raises NonFiniteError
            raise ShapeError(f"{_ARGS[i]}: expected finite values")  # not reached
        if rc == CODES["SOLVER_ERROR"]:
            info = self._info
            last = INJECTED if info.message == MESSAGES["INJECTED"] else self._status(
                info.qp_status)
            raise SolverError(
                f"{self.name}: expected at most {self.settings.max_failures - 1} failed solves "
                f"in a row, got {info.failures} (last: {last})"
            )
        if rc == IMPLAUSIBLE:
            info = self._info
            pred = (f"predicted {np.ctypeslib.as_array(info.predicted).tolist()} A"
                    if info.have_prediction else "no prediction")
            raise SolverError(
                f"{self.name}: expected at most {self.settings.max_implausible - 1} implausible "
                f"measurements in a row, got {info.implausible_run} (last: "
                f"{self._bufs[0].tolist()} A, {pred})"
            )
        raise SolverError(f"{self.name}: the compiled step returned {rc}")
