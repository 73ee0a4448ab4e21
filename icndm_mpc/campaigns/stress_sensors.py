"""Current-sensor faults on the current limit: the declared tolerance and the monitor's reaction.

References on the current limit ``|i*| = i_max`` (the ``current-limit`` stress case's four
segments at 1500 rpm), the shipped ICNDM's NMPC, Python RTI and compiled RTI with the
calibrated tube (``current_tightening``), one-step delay, the motor behind the inverter of the
model's training data (its calibration plant,
:func:`~icndm_mpc.campaigns.registry.model_inverter`). :data:`VARIANTS`:

* ``gain-1%``, ``undeclared`` / ``declared``: a current sensor reading 1 % low, the
  controllers without and with ``current_gain_tolerance = 0.01`` (a motor file's
  ``[sensors] current_gain_tol``: the tube's sensor term ``0.01 i_max``);
* ``gain-5%`` and ``gain-10%``, ``none`` / ``derate``: a sensor 5 % or 10 % low, beyond that
  declared 1 %, with the monitor's reaction ``none`` and ``derate``
  (:mod:`icndm_mpc.control.monitor`);
* ``offset-8A``, ``undeclared`` / ``declared``: the q current read 8 A low (more than the tube's
  model-error margin covers), without and with ``current_offset_tolerance = 8`` A (a motor
  file's ``current_offset_tol``: the tube's sensor term).

:func:`run_encoder`: a healthy 1024-line encoder differenced over 1 ms over a speed sweep from
standstill (100 rpm held) to ``n_max`` (:func:`encoder_sweep`), the motor behind its inverter
(the dead-time feed-forward where the controller's model lacks it), ``i* = (-20, 60)`` A, the
speed sensor declared in the motor file's ``[sensors]`` or not: the speed screen's and the
monitor's flags. The speed faults (stuck, sign flip) are the ``speed-glitch`` case's and the
fault-ending report's.

Per run: ``samples_above_i_max`` (true current), ``max_current_A``, the monitor's first flag,
``last_above_after_flag_ms`` (from the first flag to the last sample above ``i_max``; 0 when
none is above after it), the samples derated and the largest derating
(:func:`~icndm_mpc.closedloop.metrics.monitor_summary`).
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from icndm_mpc._core.errors import ConfigError
from icndm_mpc._core.io import atomic_write_text, markdown_table, write_json
from icndm_mpc.campaigns.registry import MODEL_DIRS, build_controller, model_inverter
from icndm_mpc.campaigns.stress import CASES, settings_dir, stress_profile
from icndm_mpc.closedloop.metrics import monitor_summary
from icndm_mpc.closedloop.report import coverage_cell, coverage_metrics
from icndm_mpc.closedloop.sim import SimSettings, closed_loop
from icndm_mpc.plants.drive import CurrentSensor
from icndm_mpc.plants.pmsm import PMSMParams, PMSMPlant, PMSMTruth
from icndm_mpc.plants.pmsm.inverter import describe

__all__ = ["VARIANTS", "SENSOR_CONTROLLERS", "ENCODER", "run_sensor", "run_sensors",
           "sensor_table", "encoder_sweep", "run_encoder", "encoder_table",
           "write_sensor_report"]

#: ``(condition, variant)``: (sensor gain, q-axis offset in A, declared gain tolerance,
#: declared offset tolerance in A, monitor reaction).
VARIANTS: dict[tuple[str, str], tuple[float, float, float, float, str]] = {
    ("gain-1%", "undeclared"): (0.99, 0.0, 0.0, 0.0, "none"),
    ("gain-1%", "declared"): (0.99, 0.0, 0.01, 0.0, "none"),
    ("gain-5%", "none"): (0.95, 0.0, 0.01, 0.0, "none"),
    ("gain-5%", "derate"): (0.95, 0.0, 0.01, 0.0, "derate"),
    ("gain-10%", "none"): (0.90, 0.0, 0.01, 0.0, "none"),
    ("gain-10%", "derate"): (0.90, 0.0, 0.01, 0.0, "derate"),
    ("offset-8A", "undeclared"): (1.0, -8.0, 0.0, 0.0, "none"),
    ("offset-8A", "declared"): (1.0, -8.0, 0.0, 8.0, "none"),
}
#: The encoder sweep's speed sensor (a motor file's ``[sensors]`` table).
ENCODER = "\n[sensors]\nencoder_lines = 1024\nspeed_filter = 1e-3\n"
#: The NMPC, the Python RTI and the compiled RTI.
SENSOR_CONTROLLERS = ("icndm-nmpc", "icndm-rti-py", "icndm-rti")


def run_sensor(controller: str, condition: str, variant: str, duration: float,
               seed: int = 0) -> dict[str, Any]:
    """One run (module docstring); returns its outcome."""
    if (condition, variant) not in VARIANTS:
        raise ConfigError(f"expected a (condition, variant) of {list(VARIANTS)}, got "
                          f"{(condition, variant)!r}")
    gain, offset, tol, offset_tol, reaction = VARIANTS[(condition, variant)]
    params = PMSMParams()
    sim = SimSettings(ts=1e-4, delay_steps=1, seed=seed, stop_on_error=False, progress=False,
                      offset=(0.0, offset))
    refs, speed, _ = stress_profile(CASES["current-limit"], duration, sim.ts, params)
    keys = {"current_tightening": True, "current_gain_tolerance": tol,
            "current_offset_tolerance": offset_tol, "monitor_reaction": reaction}
    with tempfile.TemporaryDirectory(prefix="sensors-") as tmp:
        folder = settings_dir({"nmpc.toml": keys, "rti.toml": keys}, Path(tmp))
        # the model's calibration plant; the feed-forward where the controller lacks its inverter
        inverter = model_inverter(MODEL_DIRS["icndm"])
        ctrl = build_controller(controller, params, settings_dir=folder,
                                deadtime=inverter is not None)
    plant = PMSMPlant(PMSMTruth(params), delay_steps=1, seed=seed, inverter=inverter)
    plant.sensor = CurrentSensor(0.0, (0.0, offset), seed, gain)
    t0 = time.perf_counter()
    res = closed_loop(plant, ctrl, refs, speed, sim)
    i = np.linalg.norm(res.i_true[1:], axis=1)  # after each sample's command
    above = np.flatnonzero(i > params.i_max + 1e-6)
    mon = monitor_summary(res) or {}
    first = mon.get("first_flag_s")
    after = None
    if first is not None:
        late = above[above >= round(first / sim.ts)]
        after = 0.0 if late.size == 0 else float((late[-1] + 1) * sim.ts - first) * 1e3
    return {"gain": gain, "offset_A": offset, "declared_tolerance": tol,
            "declared_offset_tolerance_A": offset_tol, "reaction": reaction,
            "samples_above_i_max": int(above.size), "max_current_A": float(i.max()),
            "last_above_after_flag_ms": after, "model_monitor": mon or None,
            "data_coverage": coverage_metrics(res),
            "error": res.error, "wall_time_s": time.perf_counter() - t0}


def run_sensors(duration: float, *, variants: Sequence[tuple[str, str]] = tuple(VARIANTS),
                controllers: Sequence[str] = SENSOR_CONTROLLERS, seed: int = 0,
                progress: bool = True) -> dict[str, Any]:
    """Every (controller, variant); ``{"runs": {CONTROLLER: {CONDITION: {VARIANT: ..}}}}``
    with the configuration."""
    runs: dict[str, Any] = {}
    t0 = time.perf_counter()
    for c in controllers:
        for cond, var in variants:
            o = run_sensor(c, cond, var, duration, seed)
            runs.setdefault(c, {}).setdefault(cond, {})[var] = o
            if progress:
                print(f"[sensors] {c:12s} {cond:8s} {var:10s} above "
                      f"{o['samples_above_i_max']:3d}  max {o['max_current_A']:6.1f} A  "
                      f"after flag {o['last_above_after_flag_ms']} ms  "
                      f"({o['wall_time_s']:.1f} s)", flush=True)
    return {"runs": runs, "config": {"duration_s": duration, "seed": seed,
                                     "controllers": list(controllers),
                                     "variants": [list(v) for v in variants],
                                     "wall_time_s": time.perf_counter() - t0}}


def encoder_sweep(motor: Any) -> np.ndarray:
    """The true electrical speed of the sweep (module docstring): 20 samples at standstill,
    100 rpm for 300, then up to ``n_max`` at 72 % of the mechanics' rate, ``n_max`` for 60."""
    p = motor.params
    w100 = p.rpm_to_omega_e(100.0)
    ramp = np.arange(w100, p.omega_e_max, 0.72 * motor.speed_rate())
    return np.concatenate([np.zeros(20), np.full(300, w100), ramp, np.full(60, p.omega_e_max)])


def run_encoder(controller: str, declared: bool) -> dict[str, Any]:
    """The encoder sweep (module docstring) of one controller, the speed sensor declared or
    not; the speed screen's and the monitor's flagged samples."""
    from icndm_mpc._core.resources import RESOURCES
    from icndm_mpc.campaigns.speed_glitch import SpeedSensorFault
    from icndm_mpc.closedloop.sim import build_plant
    from icndm_mpc.plants.motor import load_motor

    with tempfile.TemporaryDirectory(prefix="encoder-") as tmp:
        path = Path(tmp) / "encoder.toml"
        path.write_text((RESOURCES / "motors" / "default.toml").read_text() + ENCODER)
        sensed = load_motor(path)
    motor = sensed if declared else load_motor()
    speed = encoder_sweep(sensed)
    measured = sensed.sensors.measure_speed(speed, sensed.ts, sensed.params.p)
    refs = np.tile([-20.0, 60.0], (speed.size, 1))
    sim = SimSettings(ts=sensed.ts, delay_steps=1, progress=False, stop_on_error=False)
    ctrl = SpeedSensorFault(build_controller(controller, motor, known=(controller,)),
                            dict(enumerate(measured)))
    t0 = time.perf_counter()
    res = closed_loop(build_plant(sensed, sim), ctrl, refs, speed, sim)
    return {"declared": declared, "samples": int(speed.size),
            "speed_flagged": int(sum(ctrl.flags["exogenous_implausible"])),
            "monitor_flagged": int(np.sum(res.model_outside)),
            "outside_data": int(np.sum(res.outside_data)),
            "max_speed_error": float(np.abs(measured - speed).max()),
            "speed_quantum": float(sensed.sensors.speed_quantum(sensed.params.p)),
            "error": res.error, "wall_time_s": time.perf_counter() - t0}


def encoder_table(runs: Mapping[str, Any]) -> str:
    """One row per (controller, declared)."""
    rows = [[c, "declared" if o["declared"] else "undeclared", str(o["speed_flagged"]),
             str(o["monitor_flagged"]), f"{o['outside_data']} of {o['samples']}",
             o["error"] or "-"]
            for c, by in runs.items() for o in by.values()]
    return markdown_table(["controller", "speed sensor", "speed-screen flags", "monitor flags",
                           "outside the data region", "error"], rows)


def _cell(v: float | None, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def sensor_table(metrics: Mapping[str, Any]) -> str:
    """One row per (controller, condition, variant)."""
    rows = []
    for c, conds in metrics["runs"].items():
        for cond, variants in conds.items():
            for var, o in variants.items():
                mon = o.get("model_monitor") or {}
                first = mon.get("first_flag_s")
                rows.append([c, cond, var, str(o["samples_above_i_max"]),
                             f"{o['max_current_A']:.1f}",
                             "-" if first is None else f"{1e3 * first:.1f}",
                             _cell(o["last_above_after_flag_ms"], ".1f"),
                             str(mon.get("samples_derated", "-")),
                             _cell(mon.get("derate_max_A"), ".1f"),
                             coverage_cell(o.get("data_coverage"))])
    return markdown_table(["controller", "sensor", "variant", "samples > i_max", "max |i| [A]",
                           "first flagged [ms]", "last > i_max after the flag [ms]",
                           "samples derated", "largest derating [A]",
                           "outside the data region"], rows)


def write_sensor_report(out_dir: str | Path, duration: float, *, seed: int = 0,
                        progress: bool = True, **kw: Any) -> Path:
    """Run :func:`run_sensors`, write ``sensors.json`` and ``sensors.md`` to ``out_dir``."""
    out = Path(out_dir)
    metrics = run_sensors(duration, seed=seed, progress=progress, **kw)
    enc: dict[str, Any] = {}
    for c in kw.get("controllers", SENSOR_CONTROLLERS):
        for declared in (True, False):
            o = run_encoder(c, declared)
            enc.setdefault(c, {})["declared" if declared else "undeclared"] = o
            if progress:
                print(f"[encoder] {c:12s} declared={declared!s:5s} speed flags "
                      f"{o['speed_flagged']:3d}  monitor flags {o['monitor_flagged']:3d}  "
                      f"({o['wall_time_s']:.1f} s)", flush=True)
    metrics["encoder"] = enc
    write_json(out / "sensors.json", metrics)
    text = "\n".join([
        "## sensor-faults", "",
        f"References on the current limit |i*| = i_max = 400 A at 1500 rpm (the current-limit "
        f"case's four segments, {duration:g} s, seed {seed}), the calibrated tube, one-step "
        f"delay, the motor behind {describe(model_inverter(MODEL_DIRS['icndm']))} (the "
        "shipped model's calibration plant: its training data's). "
        "`gain-1%`: the current sensor reads 1 % low, the tolerance `undeclared` or "
        "`declared` (current_gain_tolerance = 0.01: the tube's margin grows by 0.01 i_max); "
        "`gain-5%` and `gain-10%`: 5 % and 10 % low, beyond the declared 1 %, with the "
        "monitor's reaction `none` or `derate` (the limit lowered by (1 - g) i_max, g the gain "
        "the residual implies, held until every monitor statistic is below half its "
        "threshold). "
        "`offset-8A`: the q current read 8 A low, the tolerance `undeclared` or `declared` "
        "(current_offset_tolerance = 8 A: the tube's margin grows by 8 A). "
        "Last > i_max after the flag: from the first flag to the last sample of the run above "
        "i_max (0: none after the flag).", "",
        sensor_table(metrics), "",
        "### A healthy encoder", "",
        "A 1024-line encoder differenced over 1 ms (a count is "
        f"{next(iter(next(iter(enc.values())).values()))['speed_quantum']:.2f} rad/s "
        "electrical) over a sweep from standstill (100 rpm held) to "
        "n_max at 72 % of the mechanics' rate, the motor behind its inverter (the dead-time "
        "feed-forward for a controller whose model lacks it), i* = (-20, 60) A; the speed "
        "sensor declared in the motor file's [sensors] (the speed screen's rate bound widened "
        "by two counts, the monitor's residual shortened by what two counts explain) or "
        "not.", "",
        encoder_table(enc), ""])
    path = out / "sensors.md"
    atomic_write_text(path, text)
    return path
