"""Closed loop: plant + controller + delay + sensor noise -> a saved, reloadable result record.

The runner is the same for every controller. At each sample ``k``::

    context = SampleContext(u_max=plant.u_dc_measured / sqrt(3),
                            applied=plant.last_applied_voltage)
    action = controller.step(i_meas[k], i_ref[k], [omega_e[k]], context)
    i_meas[k + 1] = plant.step(action.u, omega_e[k])

The plant is any :class:`icndm_mpc.plants.protocol.Plant` (``docs/plants.md``), e.g.
:class:`icndm_mpc.plants.pmsm.PMSMPlant`: it applies the inverter's voltage circle, the delay
(``delay_steps`` samples; one for the computation delay) and the current-sensor noise and
offset; its noise generator is re-seeded from :attr:`SimSettings.seed` at the start of every
run, so a run is deterministic per seed. The plant declares the sample time and the delay;
before the first sample :func:`icndm_mpc.plants.protocol.check_timing` compares them with the
controller's ``ts`` and ``delay_steps`` (a mismatch is a :class:`ConfigError` unless
``SimSettings.allow_timing_mismatch``).
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Mapping
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from icndm_mpc._core.errors import ConfigError, ShapeError, SolverError
from icndm_mpc._core.io import jsonable
from icndm_mpc._core.validate import as_array
from icndm_mpc.closedloop.result import ClosedLoopResult
from icndm_mpc.closedloop.settings import SimSettings
from icndm_mpc.control.base import Controller, SampleContext
from icndm_mpc.plants.protocol import (
    accepts_context,
    check_plant_protocol,
    check_timing,
    default_drive,
)

__all__ = ["SimSettings", "ClosedLoopResult", "closed_loop", "build_plant", "MOTOR_INVERTER"]


#: ``build_plant``'s default inverter: the motor file's for a Motor, else the typical one.
MOTOR_INVERTER: Any = object()


def build_plant(motor: Any, settings: SimSettings, *,
                inverter: Any = MOTOR_INVERTER) -> Any:
    """A :class:`~icndm_mpc.plants.pmsm.PMSMPlant` around ``motor`` configured by ``settings``.

    ``motor``: a :class:`~icndm_mpc.plants.motor.Motor` (a motor file: its parameters, the truth
    model
    when it has saturation data, and its ``[drive]`` ``ts`` and ``delay_steps``) or a
    ``PMSMTruth`` / ``PMSMNominal`` (sample time and delay from the shipped motor file, the
    typical inverter). Set
    ``settings.ts`` / ``delay_steps`` override them; ``inverter=`` (an
    :class:`~icndm_mpc.plants.pmsm.inverter.Inverter`, or ``None`` for the command acting as
    commanded) overrides the motor's inverter.
    """
    from icndm_mpc.plants.motor import Motor
    from icndm_mpc.plants.pmsm import PMSMNominal, PMSMPlant, PMSMTruth

    chosen = {} if inverter is MOTOR_INVERTER else {"inverter": inverter}
    if isinstance(motor, Motor):
        drive = (float(motor.ts), int(motor.delay_steps))
        chosen.setdefault("inverter", motor.inverter)
        motor = PMSMTruth(motor.params) if motor.saturated else PMSMNominal(motor.params)
    else:
        drive = default_drive()
    return PMSMPlant(
        motor,
        ts=drive[0] if settings.ts is None else settings.ts,
        substeps=settings.substeps,
        delay_steps=drive[1] if settings.delay_steps is None else settings.delay_steps,
        noise_std=settings.noise_std,
        offset=settings.offset,
        seed=int(settings.seed),
        **chosen,
    )


def _check_plant(plant: Any, settings: SimSettings) -> None:
    """A ready-made plant must agree with the settings the result will record."""
    checks = [("ts", settings.ts), ("delay_steps", settings.delay_steps),
              ("noise_std", settings.noise_std), ("substeps", settings.substeps)]
    for name, want in checks:
        if want is not None and hasattr(plant, name) and not np.isclose(
                float(getattr(plant, name)), float(want), rtol=1e-12, atol=0.0):
            raise ConfigError(
                f"closed_loop: plant.{name} = {getattr(plant, name)!r} disagrees with "
                f"SimSettings.{name} = {want!r}; expected them equal"
            )
    if hasattr(plant, "offset") and not np.allclose(plant.offset, settings.offset, rtol=1e-12,
                                                    atol=0.0):
        raise ConfigError(
            f"closed_loop: plant.offset = {list(plant.offset)} disagrees with SimSettings.offset "
            f"= {list(settings.offset)}; expected them equal"
        )


def _checked_inputs(
    plant: Any, controller: Controller, references: np.ndarray, speed_profile: np.ndarray,
    settings: SimSettings | None,
) -> tuple[Any, np.ndarray, np.ndarray, SimSettings]:
    """The validated inputs of :func:`closed_loop` (its Raises section, except SolverError)."""
    settings = SimSettings() if settings is None else settings
    if not isinstance(settings, SimSettings):
        raise ConfigError(f"closed_loop settings: expected SimSettings, got {type(settings)}")
    if not isinstance(controller, Controller):
        raise ConfigError(f"closed_loop controller: expected a Controller, got {type(controller)}")
    ref = as_array(references, "closed_loop references", (None, 2))
    n = ref.shape[0]
    if n == 0:
        raise ShapeError("closed_loop references: expected at least one sample, got shape (0, 2)")
    omega = as_array(speed_profile, "closed_loop speed_profile", (None,))
    if omega.shape[0] != n:
        raise ShapeError(f"closed_loop speed_profile: expected shape ({n},), got {omega.shape}")
    if not (hasattr(plant, "step") and hasattr(plant, "reset")):
        plant = build_plant(plant, settings)
    check_plant_protocol(plant)
    _check_plant(plant, settings)
    # the plant is the one source of the sample time and the delay: record its values
    settings = dataclasses.replace(settings, ts=float(plant.ts),
                                   delay_steps=int(plant.delay_steps))
    i_max = float(getattr(plant, "i_max", math.inf))
    ref_norm = np.hypot(ref[:, 0], ref[:, 1])
    k_bad = int(np.argmax(ref_norm))
    if ref_norm[k_bad] > i_max * (1.0 + 1e-12):
        raise ConfigError(
            f"closed_loop references: expected |i_ref| <= the plant's current limit {i_max:g} A, "
            f"got {ref_norm[k_bad]:.6g} A at sample {k_bad}"
        )
    return plant, ref, omega, settings


def _run_meta(controller: Controller, plant: Any) -> dict[str, Any]:
    """The result's ``meta``: controller settings, plant class and motor parameters."""
    meta: dict[str, Any] = {"plant_class": type(plant).__name__}
    ctrl_settings = getattr(controller, "settings", None)
    if dataclasses.is_dataclass(ctrl_settings) and not isinstance(ctrl_settings, type):
        meta["controller_settings"] = jsonable(ctrl_settings)
    motor = getattr(plant, "motor", None)
    if motor is not None:
        meta["plant"] = type(motor).__name__
        if hasattr(motor, "params") and callable(motor.params):
            meta["motor_params"] = jsonable(motor.params())
    region = _coverage_region(controller)
    if region is not None:
        meta["data_region"] = region
    return meta


def _coverage_region(controller: Controller) -> dict[str, list[float]] | None:
    """The data-covered region of the controller's model (its card's ``data_region``, the box
    the model monitor checks) over its states and exogenous inputs, by name; ``None`` without
    one (the report's coverage section, :func:`~icndm_mpc.closedloop.report.coverage_section`)."""
    from icndm_mpc.data.coverage import region_from_box

    while getattr(controller, "model", None) is None and hasattr(controller, "inner"):
        controller = controller.inner  # a wrapper (a sensor fault, the dead-time feed-forward)
    model = getattr(controller, "model", None)
    card = getattr(model, "card", None)
    if not isinstance(card, Mapping) or not isinstance(card.get("data_region"), Mapping):
        return None
    try:
        region = region_from_box(card["data_region"], model.state_names, model.input_names)
    except ConfigError:
        return None  # a box of another model: nothing to check against
    keep = [*model.state_names, *model.input_names[model.n_inputs - model.n_exogenous:]]
    return {k: list(region[k]) for k in keep}


def closed_loop(
    plant: Any,
    controller: Controller,
    references: np.ndarray,
    speed_profile: np.ndarray,
    settings: SimSettings | None = None,
) -> ClosedLoopResult:
    """Run ``controller`` against ``plant`` for ``T`` samples.

    Parameters
    ----------
    plant
        Any :class:`~icndm_mpc.plants.protocol.Plant` (``docs/plants.md``; e.g. a
        :class:`~icndm_mpc.plants.pmsm.PMSMPlant`) whose ``noise_std``, ``offset`` and
        ``substeps`` (where it has them) and ``ts``, ``delay_steps`` agree with the ones set
        in ``settings``, or a motor (:class:`~icndm_mpc.plants.motor.Motor`,
        :class:`~icndm_mpc.plants.pmsm.PMSMTruth` / ``PMSMNominal``) that is wrapped with
        :func:`build_plant`.
    controller
        Any :class:`~icndm_mpc.control.base.Controller`; its ``ts`` and ``delay_steps`` must
        equal the plant's (unless ``settings.allow_timing_mismatch``). Its ``step`` gets a
        :class:`~icndm_mpc.control.base.SampleContext` each sample (a controller whose
        ``step`` has no ``context`` argument is called without, ``meta["context_passed"]``).
    references
        Current references (T, 2) in A.
    speed_profile
        Electrical speed (T,) in rad/s.
    settings
        :class:`SimSettings` (default: ``SimSettings()``).

    Returns
    -------
    ClosedLoopResult
        The run (truncated at the failing step if a ``SolverError`` ended it and
        ``settings.stop_on_error`` is false).

    Raises
    ------
    ShapeError, NonFiniteError
        On badly shaped (or empty) or non-finite references or speeds.
    ConfigError
        If the plant lacks a member of :class:`~icndm_mpc.plants.protocol.Plant`, if a ready-made
        plant
        disagrees with ``settings``, if the controller's ``ts`` or ``delay_steps`` differ
        from the plant's (naming both; see ``allow_timing_mismatch``), or if a reference lies
        beyond the plant's current limit (``|i_ref| > i_max``): such a profile is infeasible
        by definition and is rejected before the first step (the MPCs treat the limit softly
        and the PI not at all, so running it would drive the motor past ``i_max``).
    SolverError
        From the controller, when ``settings.stop_on_error`` (with ``exc.partial_result``).
    """
    plant, ref, omega, settings = _checked_inputs(plant, controller, references, speed_profile,
                                                  settings)
    meta = _run_meta(controller, plant)
    meta["timing"] = check_timing(plant, controller, settings.allow_timing_mismatch)
    name = str(getattr(controller, "name", type(controller).__name__))
    for what in ("ts", "delay_steps"):
        if meta["timing"][f"controller_{what}"] is None:
            warnings.warn(f"closed_loop: controller {name} states no {what}; not compared with "
                          f"the plant's", stacklevel=2)
    meta["context_passed"] = accepts_context(controller)
    rec, error, exc_out = _run(plant, controller, ref, omega, settings, name,
                               meta["context_passed"])
    m = len(rec["status"])
    result = ClosedLoopResult(
        t=np.arange(m + 1) * settings.ts,
        i_meas=rec["i_meas"][: m + 1],
        i_true=rec["i_true"][: m + 1],
        i_ref=ref[:m],
        v_cmd=rec["v_cmd"][:m],
        v_applied=rec["v_applied"][:m],
        omega_e=omega[:m],
        status=np.array(rec["status"], dtype="<U8"),
        iterations=rec["iterations"][:m],
        compute_time_s=rec["compute"][:m],
        controller=name,
        settings=settings,
        u_max=float(plant.u_max),
        i_max=float(plant.i_max),
        error=error,
        meta=meta,
        u_limit=rec["u_limit"][:m],
        clipped=rec["clipped"][:m],
        model_outside=rec["model_outside"][:m] if rec["monitored"] else None,
        outside_data=rec["outside_data"][:m] if rec["monitored"] else None,
        speed_flagged=rec["speed_flagged"][:m] if rec["screened"] else None,
        monitor_derate=rec["monitor_derate"][:m] if rec["monitored"] else None,
        safe_stop=rec["safe_stop"][:m] if rec["monitored"] else None,
    )
    if exc_out is not None and settings.stop_on_error:
        exc_out.partial_result = result  # type: ignore[attr-defined]
        raise exc_out
    return result


def _run(plant: Any, controller: Controller, ref: np.ndarray, omega: np.ndarray,
         settings: SimSettings, name: str, pass_context: bool,
         ) -> tuple[dict[str, Any], str | None, SolverError | None]:
    """The sample loop of :func:`closed_loop`: the recorded arrays, the error, the exception."""
    n = ref.shape[0]
    rec: dict[str, Any] = {
        "i_meas": np.full((n + 1, 2), np.nan), "i_true": np.full((n + 1, 2), np.nan),
        "v_cmd": np.full((n, 2), np.nan), "v_applied": np.full((n, 2), np.nan),
        "status": [], "iterations": np.zeros(n, dtype=np.int64), "compute": np.zeros(n),
        "u_limit": np.full(n, np.nan), "clipped": np.zeros(n, dtype=bool),
        "model_outside": np.zeros(n, dtype=bool), "outside_data": np.zeros(n, dtype=bool),
        "monitored": False, "speed_flagged": np.zeros(n, dtype=bool), "screened": False,
        "monitor_derate": np.zeros(n), "safe_stop": np.zeros(n, dtype=bool)}
    rec["i_meas"][0] = plant.reset(settings.i0, seed=int(settings.seed))
    rec["i_true"][0] = plant.i_true
    controller.reset()
    bar = tqdm(range(n), desc=f"closed loop {name}", disable=not settings.progress,
               mininterval=0.5, leave=False)
    error, exc_out = None, None
    sqrt3 = math.sqrt(3.0)
    for k in bar:
        u_lim = float(plant.u_dc_measured) / sqrt3
        try:
            if pass_context:
                ctx = SampleContext(u_max=u_lim, applied=plant.last_applied_voltage)
                action = controller.step(rec["i_meas"][k], ref[k], omega[k : k + 1], ctx)
            else:
                action = controller.step(rec["i_meas"][k], ref[k], omega[k : k + 1])
        except SolverError as exc:
            error, exc_out = f"step {k}: {exc}", exc
            break
        u = as_array(action.u, f"controller {name} action.u at step {k}", (2,))
        rec["i_meas"][k + 1] = plant.step(u, omega[k])
        rec["i_true"][k + 1] = plant.i_true
        rec["v_cmd"][k], rec["v_applied"][k] = u, plant.last_applied_voltage
        rec["u_limit"][k], rec["clipped"][k] = u_lim, bool(plant.clipped)
        rec["status"].append(action.status)
        rec["iterations"][k] = action.iterations
        rec["compute"][k] = action.compute_time_s
        info = action.info or {}
        if "model_monitor" in info:  # the runtime model monitor's verdict of this sample
            rec["monitored"] = True
            rec["model_outside"][k] = info["model_monitor"] != "ok"
            rec["outside_data"][k] = bool(info.get("outside_data"))
            rec["monitor_derate"][k] = float(info.get("derate", 0.0))
            rec["safe_stop"][k] = bool(info.get("safe_stop"))
        if "exogenous_implausible" in info:  # the speed screen held this sample's speed
            rec["screened"] = True
            rec["speed_flagged"][k] = bool(info["exogenous_implausible"])
    bar.close()
    return rec, error, exc_out
