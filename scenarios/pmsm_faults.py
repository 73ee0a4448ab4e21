"""PMSM fault campaign: every controller against plant drift, sensor faults, delay, speed
transients, supply sag and solver failures.

Each fault is a separate closed-loop run on the saturating truth plant. The fault acts on the
PLANT only: the controllers are built once from the nominal motor parameters
(:class:`~icndm_mpc.systems.pmsm.PMSMParams`) and keep their models, limits and settings.

Faults (``--faults``, default all):

- ``none``: no fault (the reference run);
- ``rs+20``, ``rs-20``: stator resistance ``R_s`` +-20 %;
- ``psi+20``, ``psi-20``: magnet flux ``psi_p`` +-20 %;
- ``l-15``: every inductance -15 % (``l_d``, ``l_q``, ``l_d_inf``, ``l_q_inf``, ``l_cross``,
  so the saturation curves scale consistently);
- ``noise``: current-sensor noise, 2 A std per axis;
- ``offset``: current-sensor offset (5, 5) A;
- ``delay+1``: one extra sample of transport delay (two in all, the controllers assume one);
- ``speed``: speed steps and a reversal in the middle of the reference segments;
- ``udc-20``: DC-link voltage -20 % (the plant's voltage circle shrinks to 138.6 V; the
  controllers are not told and keep 173.2 V);
- ``solver-burst``: every MPC is forced to fail 3 solves in a row (``fail_next``), three times,
  2 samples after the reference steps into segments 2, 3 and 4 (below ``max_failures`` = 5);
  the PI has no solver, its run equals ``none``.

Outcome per controller (``reports/pmsm_faults/metrics.json``)::

    {"faults": {FAULT: {CONTROLLER: {"max_current_A", "voltage_violations", "rmse_iq",
                                     "recovered", "fallbacks", ...}}}}

``voltage_violations`` counts commanded voltages outside the PLANT's actual circle
(``U_dc,plant / sqrt(3)``, tolerance 1e-6 V); under ``udc-20`` the controllers' own circle is
larger, so their commands are counted against the limit the inverter really has (the count
against the controllers' own limit is ``voltage_violations_own_limit``).

``recovered``: for every reference segment whose references are reachable in steady state on
the faulted plant, the mean of ``|i_true - i_ref|`` (A, vector norm, true currents) over the last
20 % of the segment (at least 10 samples) is at most :data:`RECOVERY_BAND_A`; and the run was not
ended by a solver error. Fault events (bursts, speed changes) happen mid-segment, so the segment
end is "after the fault".

Usage: ``python scenarios/pmsm_faults.py [--controllers a,b] [--faults f,g] [--duration S]
[--out DIR] [--seed S] [--quiet]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import importlib.util
import json
import math
import os
import sys
import tempfile
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from icndm_mpc.control.base import Action, Controller, load_settings  # noqa: E402
from icndm_mpc.control.rti import RTIController, RTISettings  # noqa: E402
from icndm_mpc.errors import ConfigError, DataFileError, IcndmError  # noqa: E402
from icndm_mpc.export import to_casadi  # noqa: E402
from icndm_mpc.metrics import limit_violations, summarize  # noqa: E402
from icndm_mpc.sim import ClosedLoopResult, SimSettings, build_plant, closed_loop  # noqa: E402
from icndm_mpc.systems.pmsm import PMSMNominal, PMSMParams, PMSMTruth, flux_linkage  # noqa: E402

__all__ = [
    "FAULTS",
    "RECOVERY_BAND_A",
    "Fault",
    "FailureBurst",
    "ExtraDelayPlant",
    "available_controllers",
    "make_controller",
    "fault_profile",
    "evaluate_run",
    "run_campaign",
    "render_markdown",
    "write_json_atomic",
    "main",
]


def _load_tracking() -> Any:
    """The main scenario module (``scenarios/pmsm_tracking.py``), for ``build_controller``."""
    name = "_pmsm_tracking_scenario"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, ROOT / "scenarios" / "pmsm_tracking.py")
    mod = importlib.util.module_from_spec(spec)  # type: ignore[arg-type]
    sys.modules[name] = mod
    spec.loader.exec_module(mod)  # type: ignore[union-attr]
    return mod


TRACKING = _load_tracking()
#: Controllers of the main scenario plus ``nominal-rti`` (the RTI on the physics model, useful
#: while no trained model is shipped).
CONTROLLERS = (*TRACKING.CONTROLLERS, "nominal-rti")
#: Tracking band of the recovery check in A (2.5 % of the 400 A current limit).
RECOVERY_BAND_A = 10.0
DEFAULT_DURATION = 0.05
SPEED_RPM = 1500.0
# Reference segments (i_d*, i_q*) in A, equal length; all reachable at 1500 rpm even with
# U_dc -20 % (checked per run on the faulted plant and recorded).
CURRENTS = ((0.0, 100.0), (-40.0, 200.0), (-40.0, -120.0), (0.0, 150.0))


@dataclass(frozen=True)
class Fault:
    """One fault of the campaign (acts on the plant only).

    Attributes
    ----------
    name
        Identifier (``metrics.json`` key).
    description
        One line for the report.
    scale
        Multiplicative changes of :class:`PMSMParams` fields of the plant.
    noise_std
        Sensor noise std in A.
    offset
        Sensor offset ``(d, q)`` in A.
    extra_delay
        Extra samples of transport delay on top of the plant's one-step computation delay.
    speed_events
        Use the speed profile with steps and a reversal.
    bursts
        Number of forced-failure bursts for the MPCs (spread over the run).
    burst_length
        Consecutive forced failures per burst.
    """

    name: str
    description: str
    scale: dict[str, float] = field(default_factory=dict)
    noise_std: float = 0.0
    offset: tuple[float, float] = (0.0, 0.0)
    extra_delay: int = 0
    speed_events: bool = False
    bursts: int = 0
    burst_length: int = 3

    def __post_init__(self) -> None:
        names = {f.name for f in dataclasses.fields(PMSMParams)}
        unknown = sorted(set(self.scale) - names)
        if unknown:
            raise ConfigError(f"Fault {self.name}: unknown PMSMParams field(s) {unknown}; "
                              f"expected a subset of {sorted(names)}")
        for key, value in self.scale.items():
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ConfigError(f"Fault {self.name}: scale of {key}: expected a finite "
                                  f"number > 0, got {value!r}")
        for key in ("extra_delay", "bursts", "burst_length"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ConfigError(f"Fault {self.name}: {key}: expected an integer >= 0, got {v!r}")

    def plant_params(self, base: PMSMParams) -> PMSMParams:
        """The faulted plant's parameters."""
        return dataclasses.replace(
            base, **{k: getattr(base, k) * v for k, v in self.scale.items()})


_INDUCTANCES = ("l_d", "l_q", "l_d_inf", "l_q_inf", "l_cross")
FAULTS: dict[str, Fault] = {f.name: f for f in (
    Fault("none", "no fault (reference run)"),
    Fault("rs+20", "stator resistance R_s +20 %", scale={"r_s": 1.2}),
    Fault("rs-20", "stator resistance R_s -20 %", scale={"r_s": 0.8}),
    Fault("psi+20", "magnet flux psi_p +20 %", scale={"psi_p": 1.2}),
    Fault("psi-20", "magnet flux psi_p -20 %", scale={"psi_p": 0.8}),
    Fault("l-15", "all inductances -15 % (L_d, L_q, saturated L_d/L_q, cross-saturation)",
          scale={k: 0.85 for k in _INDUCTANCES}),
    Fault("noise", "current-sensor noise, 2 A std per axis", noise_std=2.0),
    Fault("offset", "current-sensor offset (5, 5) A", offset=(5.0, 5.0)),
    Fault("delay+1", "one extra sample of delay (2 in all; controllers assume 1)", extra_delay=1),
    Fault("speed", "speed steps 1500 -> 3000 rpm, reversal 3000 -> -1500 rpm in 2 ms, "
          "step -1500 -> -500 rpm", speed_events=True),
    Fault("udc-20", "DC-link voltage -20 % (plant circle 138.6 V; controllers assume 173.2 V)",
          scale={"u_dc": 0.8}),
    Fault("solver-burst", "MPC solver forced to fail 3 steps in a row, 3 times (PI: no solver)",
          bursts=3, burst_length=3),
)}


class FailureBurst(Controller):
    """Wraps an MPC and arms ``fail_next(length)`` at given samples of each run.

    Controllers without ``fail_next`` (the PI) run unchanged.
    """

    def __init__(self, inner: Controller, starts: Sequence[int], length: int) -> None:
        self.inner = inner
        self.name = getattr(inner, "name", type(inner).__name__)
        self.settings = getattr(inner, "settings", None)
        self.starts = frozenset(int(k) for k in starts)
        self.length = int(length)
        self._k = 0

    def reset(self) -> None:
        self.inner.reset()
        self._k = 0

    def step(self, measurement: np.ndarray, reference: np.ndarray,
             exogenous: np.ndarray) -> Action:
        if self._k in self.starts and hasattr(self.inner, "fail_next"):
            self.inner.fail_next(self.length)
        self._k += 1
        return self.inner.step(measurement, reference, exogenous)


class ExtraDelayPlant:
    """A :class:`~icndm_mpc.systems.pmsm.PMSMPlant` behind ``extra`` more samples of transport
    delay on the command path (``PMSMPlant`` itself models 0 or 1).

    ``delay_steps`` stays the inner plant's (what ``SimSettings`` records and the controllers
    assume); ``total_delay_steps`` is the real delay.
    """

    def __init__(self, plant: Any, extra: int) -> None:
        self.inner = plant
        self.extra = int(extra)
        self._queue: deque[np.ndarray] = deque()

    def __getattr__(self, name: str) -> Any:  # ts, substeps, noise_std, offset, limits, motor
        return getattr(self.inner, name)

    @property
    def total_delay_steps(self) -> int:
        return int(self.inner.delay_steps) + self.extra

    @property
    def i_true(self) -> np.ndarray:
        return self.inner.i_true

    @property
    def last_applied_voltage(self) -> np.ndarray:
        return self.inner.last_applied_voltage

    def reset(self, i0: Any = (0.0, 0.0), v0: Any = (0.0, 0.0),
              seed: int | None = None) -> np.ndarray:
        self._queue = deque(np.zeros(2) for _ in range(self.extra))
        return self.inner.reset(i0, v0, seed=seed)

    def step(self, v_cmd: Any, omega_e: float) -> np.ndarray:
        self._queue.append(np.array(v_cmd, dtype=np.float64))
        return self.inner.step(self._queue.popleft(), omega_e)


# --- controllers -------------------------------------------------------------------------------


def available_controllers() -> list[str]:
    """Controllers whose model files exist (``icndm-*`` and ``node-*`` need a shipped model)."""
    out = []
    for name in CONTROLLERS:
        kind = name.split("-")[0]
        if kind in TRACKING.MODELS and not (TRACKING.MODELS[kind] / "card.json").exists():
            continue
        out.append(name)
    return out


def model_identity(name: str) -> dict[str, Any] | None:
    """Which trained model a controller uses: folder and sha256 of its weights (``None`` for
    the physics-model and PI controllers)."""
    kind = name.split("-")[0]
    if kind not in TRACKING.MODELS:
        return None
    folder = TRACKING.MODELS[kind]
    weights = folder / "weights.pt"
    digest = hashlib.sha256(weights.read_bytes()).hexdigest() if weights.exists() else None
    return {"model_dir": str(folder.relative_to(ROOT)), "weights_sha256": digest}


def make_controller(name: str, params: PMSMParams, estimator: bool = True) -> Controller:
    """``build_controller`` of the main scenario, plus ``nominal-rti``."""
    if name == "nominal-rti":
        settings = dataclasses.replace(
            load_settings(RTISettings, TRACKING.CONTROLLER_FILES / "rti.toml"),
            disturbance_estimator=estimator)
        return RTIController(to_casadi(PMSMNominal(params)), settings, params.u_max,
                             params.i_max)
    if name not in CONTROLLERS:
        raise ConfigError(f"controller: expected one of {CONTROLLERS}, got {name!r}")
    return TRACKING.build_controller(name, params, estimator)


# --- profile -----------------------------------------------------------------------------------


def fault_profile(duration: float, ts: float, speed_events: bool,
                  params: PMSMParams) -> tuple[np.ndarray, np.ndarray, list[dict]]:
    """References (T, 2) in A, electrical speed (T,) in rad/s and the segment table.

    Segments hold the references of :data:`CURRENTS` for equal parts of ``duration``; with
    ``speed_events`` the speed steps/reverses in the middle of segments 2, 3 and 4. Each segment
    records its largest steady-state voltage on ``params`` (the plant's) and whether it fits the
    plant's circle.
    """
    n = int(round(duration / ts))
    if n < 40 * len(CURRENTS):
        raise ConfigError(f"duration: expected at least {40 * len(CURRENTS) * ts:g} s "
                          f"(40 samples per segment), got {duration:g} s")
    parts = np.array_split(np.arange(n), len(CURRENTS))
    refs = np.empty((n, 2))
    rpm = np.full(n, SPEED_RPM)
    for idx, ref in zip(parts, CURRENTS, strict=True):
        refs[idx] = ref
    if speed_events:
        mid = [int(p[len(p) // 2]) for p in parts]
        rpm[mid[1]:] = 3000.0
        ramp = max(2, int(round(2e-3 / ts)))  # reversal in 2 ms
        rpm[mid[2]:mid[2] + ramp] = np.linspace(3000.0, -1500.0, ramp)
        rpm[mid[2] + ramp:] = -1500.0
        rpm[mid[3]:] = -500.0
    w = params.rpm_to_omega_e(rpm)
    psi_d, psi_q = flux_linkage(refs[:, 0], refs[:, 1], params)
    v_ss = np.hypot(params.r_s * refs[:, 0] - w * psi_q, params.r_s * refs[:, 1] + w * psi_d)
    segments = []
    for idx, ref in zip(parts, CURRENTS, strict=True):
        segments.append({
            "k0": int(idx[0]), "k1": int(idx[-1]) + 1, "t0": idx[0] * ts,
            "t1": (idx[-1] + 1) * ts, "references_A": list(ref),
            "max_steady_state_voltage_V": float(v_ss[idx].max()),
            "reachable": bool(v_ss[idx].max() <= params.u_max),
        })
    return refs, w, segments


# --- outcome -----------------------------------------------------------------------------------


def evaluate_run(result: ClosedLoopResult, segments: Sequence[dict], controller_u_max: float,
                 band: float = RECOVERY_BAND_A) -> dict[str, Any]:
    """The outcome of one faulted run (see the module docstring for ``recovered``)."""
    m = summarize(result)  # limits: the result's own, i.e. the (faulted) plant's
    n = result.n_steps
    err = np.linalg.norm(result.i_true[:n] - result.i_ref, axis=1)
    v_norm = np.linalg.norm(result.v_applied, axis=1)
    seg_out = []
    for s in segments:
        k0, k1 = s["k0"], min(s["k1"], n)
        if k1 - k0 < 10:  # run ended before this segment settled
            seg_out.append({"final_error_A": None, "recovered": False, "saturated_share": None,
                            "reachable": s["reachable"]})
            continue
        w = max(10, int(round(0.2 * (k1 - k0))))
        final = float(np.mean(err[k1 - w:k1]))
        sat = float(np.mean(v_norm[k1 - w:k1] >= result.u_max * (1 - 1e-9)))
        seg_out.append({"final_error_A": final, "recovered": final <= band,
                        "saturated_share": sat, "reachable": s["reachable"]})
    checked = [s for s in seg_out if s["reachable"]]
    recovered = result.error is None and all(s["recovered"] for s in checked)
    return {
        "max_current_A": m["max_current_a"],
        "voltage_violations": m["voltage_violations"],
        "rmse_iq": m["rmse_iq"],
        "recovered": bool(recovered),
        "fallbacks": m["fallbacks"],
        "rmse_id": m["rmse_id"],
        "current_violations": m["current_violations"],
        "voltage_violations_own_limit": (limit_violations(result.v_cmd, controller_u_max)
                                         if n else 0),
        "max_voltage_V": m["max_voltage_v"],
        "plant_u_max_V": float(result.u_max),
        "segments": seg_out,
        "segments_recovered": f"{sum(s['recovered'] for s in checked)}/{len(checked)}",
        "step_time_median_s": m["step_time_median_s"],
        "step_time_p99_s": m["step_time_p99_s"],
        "n_steps": n,
        "error": result.error,
    }


def _reasons(out: dict[str, Any], fault: Fault, i_max: float) -> list[str]:
    """Why a controller lost tracking or violated a limit (from its numbers)."""
    why = []
    if out["error"]:
        why.append(f"run ended by a solver error ({out['error']})")
    if out["voltage_violations"]:
        own = out["voltage_violations_own_limit"]
        why.append(
            f"{out['voltage_violations']} commands outside the plant's {out['plant_u_max_V']:.1f}"
            f" V circle (the inverter clipped them); {own} outside the controller's own circle"
            + (": it was not told of the sag" if fault.scale.get("u_dc") else ""))
    if out["current_violations"]:
        why.append(f"current above {i_max:g} A in {out['current_violations']} samples "
                   f"(max {out['max_current_A']:.0f} A)")
    if not out["recovered"] and not out["error"]:
        for j, s in enumerate(out["segments"]):
            if s["reachable"] and not s["recovered"]:
                cause = ("the voltage limit binds" if (s["saturated_share"] or 0) > 0.5 else
                         "still settling, offset or oscillating (voltage not at the limit)")
                why.append(f"segment {j + 1}: final error {s['final_error_A']:.1f} A > "
                           f"{RECOVERY_BAND_A:g} A band; {cause}")
    return why


def run_campaign(
    controllers: Sequence[str],
    faults: Sequence[str],
    duration: float = DEFAULT_DURATION,
    seed: int = 0,
    progress: bool = True,
    skip_unbuildable: bool = False,
) -> dict[str, Any]:
    """Run every fault with every controller; returns the ``metrics.json`` dict.

    With ``skip_unbuildable``, a controller whose construction raises an
    :class:`~icndm_mpc.errors.IcndmError` (e.g. a model file of another format) is left out and
    listed under ``"skipped"``; otherwise the error propagates.

    Raises
    ------
    ConfigError
        On an unknown controller or fault name, or a too-short duration.
    """
    bad_c = sorted(set(controllers) - set(CONTROLLERS))
    bad_f = sorted(set(faults) - set(FAULTS))
    if bad_c or not controllers:
        raise ConfigError(f"controllers: expected a non-empty subset of {CONTROLLERS}, "
                          f"got unknown {bad_c}")
    if bad_f or not faults:
        raise ConfigError(f"faults: expected a non-empty subset of {list(FAULTS)}, "
                          f"got unknown {bad_f}")
    base = PMSMParams()
    sim0 = SimSettings(ts=1e-4, delay_steps=1, seed=seed, stop_on_error=False,
                       progress=progress)
    built, skipped, models = {}, {}, {}
    for name in controllers:
        t0 = time.perf_counter()
        try:
            models[name] = model_identity(name)
            built[name] = make_controller(name, base)
        except IcndmError as exc:
            if not skip_unbuildable:
                raise
            skipped[name] = str(exc)
            print(f"[build] {name} skipped: {exc}", flush=True)
            continue
        print(f"[build] {name} in {time.perf_counter() - t0:.1f} s", flush=True)
    if not built:
        raise ConfigError(f"controllers: none of {list(controllers)} could be built: {skipped}")
    controllers = list(built)
    out: dict[str, Any] = {"faults": {}, "fault_info": {}, "wall_time_s": {}, "skipped": skipped,
                           "models": {k: v for k, v in models.items() if k in built and v}}
    total = len(faults) * len(controllers)
    done = 0
    for fname in faults:
        fault = FAULTS[fname]
        params = fault.plant_params(base)
        refs, speed, segments = fault_profile(duration, sim0.ts, fault.speed_events, params)
        sim = dataclasses.replace(sim0, noise_std=fault.noise_std, offset=fault.offset)
        # Bursts 2 samples after the reference steps into segments 2, 3, ...: the fallback then
        # replays a plan made for the previous reference (harder than in steady state).
        starts = [segments[1 + j % (len(segments) - 1)]["k0"] + 2 for j in range(fault.bursts)]
        out["fault_info"][fname] = {
            "description": fault.description,
            "plant_params": params.to_dict(),
            "noise_std_A": fault.noise_std,
            "offset_A": list(fault.offset),
            "total_delay_steps": 1 + fault.extra_delay,
            "burst_starts": starts,
            "burst_length": fault.burst_length if fault.bursts else 0,
            "segments": segments,
        }
        out["faults"][fname] = {}
        for cname, ctrl in built.items():
            done += 1
            t0 = time.perf_counter()
            plant = build_plant(PMSMTruth(params), sim)
            if fault.extra_delay:
                plant = ExtraDelayPlant(plant, fault.extra_delay)
            c = FailureBurst(ctrl, starts, fault.burst_length) if fault.bursts else ctrl
            res = closed_loop(plant, c, refs, speed, sim)
            res_out = evaluate_run(res, segments, base.u_max)
            res_out["applicable"] = not (fault.bursts and not hasattr(ctrl, "fail_next"))
            out["faults"][fname][cname] = res_out
            wall = time.perf_counter() - t0
            out["wall_time_s"][f"{fname}/{cname}"] = wall
            print(f"[{done}/{total}] {fname:12s} {cname:14s} rmse_iq "
                  f"{res_out['rmse_iq'] or float('nan'):7.2f} A  max|i| "
                  f"{res_out['max_current_A']:6.1f} A  Vviol {res_out['voltage_violations']:4d}"
                  f"  fallbacks {res_out['fallbacks']:3d}  recovered {res_out['recovered']}"
                  f"  ({wall:.1f} s)", flush=True)
    out["config"] = {
        "duration_s": duration, "ts": sim0.ts, "n_steps": int(round(duration / sim0.ts)),
        "seed": seed, "speed_rpm": SPEED_RPM, "references_A": [list(c) for c in CURRENTS],
        "recovery_band_A": RECOVERY_BAND_A, "controllers": list(controllers),
        "controller_params": base.to_dict(), "controller_u_max_V": base.u_max,
        "definitions": {
            "max_current_A": "max |i_true| over the run (A)",
            "voltage_violations": "commanded voltages with |v| > the PLANT's u_max + 1e-6 V",
            "voltage_violations_own_limit": "the same against the controllers' (nominal) u_max",
            "rmse_iq": "RMSE of i_q,true - i_q* over the run (A)",
            "recovered": (f"at the end of every reachable reference segment (last 20 %, >= 10 "
                          f"samples) mean |i_true - i_ref| <= {RECOVERY_BAND_A:g} A, and no "
                          f"solver error ended the run"),
            "fallbacks": "steps flagged 'fallback' (shifted previous plan applied)",
        },
    }
    return out


# --- report ------------------------------------------------------------------------------------


def _fmt(v: Any, fmt: str) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return format(v, fmt)


def render_markdown(metrics: dict[str, Any]) -> str:
    """``report.md`` text from the campaign's metrics dict."""
    cfg = metrics["config"]
    lines = [
        "# PMSM fault campaign",
        "",
        f"Each fault is one closed-loop run of {cfg['duration_s']:g} s ({cfg['n_steps']} steps "
        f"at Ts = {cfg['ts']:g} s) on the saturating truth plant at {cfg['speed_rpm']:g} rpm "
        f"(unless the fault changes the speed), references {cfg['references_A']} A held for "
        "equal parts of the run. The fault acts on the plant only; the controllers keep the "
        "nominal models, limits and settings. Sensor-noise seed "
        f"{cfg['seed']}.",
        "",
        "Columns: **max |i|** the largest true current (limit "
        f"{cfg['controller_params']['i_max']:g} A); **V viol.** commands outside the PLANT's "
        "actual voltage circle (under `udc-20` that circle is 138.6 V while the controllers "
        f"assume {cfg['controller_u_max_V']:.1f} V; the inverter clips such commands); **own** "
        "the same against the controllers' circle; **RMSE i_q** over the run (A, true current); "
        f"**recovered**: {cfg['definitions']['recovered']}; **seg.** reachable segments "
        "recovered; **fallbacks** steps on the shifted previous plan.",
        "",
        "| fault | controller | max \\|i\\| [A] | V viol. | own | RMSE i_q [A] | RMSE i_d [A] "
        "| recovered | seg. | fallbacks |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    findings = []
    for fname, per in metrics["faults"].items():
        for cname, m in per.items():
            rec = "yes" if m["recovered"] else "**no**"
            if not m.get("applicable", True):
                rec += " (n/a)"
            lines.append(
                f"| {fname} | {cname} | {_fmt(m['max_current_A'], '.1f')} | "
                f"{m['voltage_violations']} | {m['voltage_violations_own_limit']} | "
                f"{_fmt(m['rmse_iq'], '.2f')} | {_fmt(m['rmse_id'], '.2f')} | {rec} | "
                f"{m['segments_recovered']} | {m['fallbacks']} |")
            why = _reasons(m, FAULTS[fname], cfg["controller_params"]["i_max"])
            if why:
                findings.append(f"- **{cname}** under `{fname}`: " + "; ".join(why))
    for cname, ident in metrics.get("models", {}).items():
        sha = (ident.get("weights_sha256") or "-")[:12]
        lines.append(f"\n`{cname}` used `{ident['model_dir']}` (weights sha256 {sha}...).")
    lines += ["", "## Faults", ""]
    for fname, info in metrics["fault_info"].items():
        unreach = [j + 1 for j, s in enumerate(info["segments"]) if not s["reachable"]]
        extra = f" (segments {unreach} unreachable on this plant, not checked)" if unreach else ""
        lines.append(f"- `{fname}`: {info['description']}{extra}")
    lines += ["", "## Controllers that lost tracking or violated a limit", ""]
    lines += findings or ["- none"]
    for cname, why in metrics.get("skipped", {}).items():
        lines.append(f"- **{cname}** not run: {why}")
    seg_ms = cfg["duration_s"] / len(cfg["references_A"]) * 1e3
    lines += [
        "",
        "## Notes",
        "",
        f"- Recovery is judged at the end of each {seg_ms:g} ms reference segment: a controller "
        "that settles more slowly than that fails it even if it would settle later (rerun with "
        "a longer `--duration` to tell slow settling from lost tracking).",
        "- Under `offset` the controllers track the offset measurement: the true current is off "
        "by the offset, which no controller can see.",
        "- Under `udc-20` commands beyond the plant's circle are clipped by the inverter; the "
        "violation count is against the plant's limit.",
        "",
        "Generated by `scenarios/pmsm_faults.py`; numbers from `metrics.json`.",
        "",
    ]
    return "\n".join(lines)


def write_json_atomic(path: Path, obj: Any) -> None:
    """Write JSON through a temporary file in the same folder, then rename it over ``path``."""
    _write_text_atomic(path, json.dumps(obj, indent=2, allow_nan=False))


def _write_text_atomic(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _merge(old: dict[str, Any], new: dict[str, Any]) -> dict[str, Any]:
    """``old`` with ``new``'s controllers replaced or added (same faults and duration)."""
    try:
        same = (old["config"]["duration_s"] == new["config"]["duration_s"]
                and old["config"]["seed"] == new["config"]["seed"]
                and set(new["faults"]) <= set(old["faults"]))
    except (KeyError, TypeError) as exc:
        raise DataFileError(f"--merge: expected a fault-campaign metrics.json, got: {exc}") \
            from exc
    if not same:
        raise ConfigError("--merge: expected the same duration, seed and faults as the existing "
                          f"metrics.json (duration {old['config'].get('duration_s')} s, seed "
                          f"{old['config'].get('seed')}, faults {list(old['faults'])})")
    for fname, per in new["faults"].items():
        old["faults"][fname].update(per)
    old["wall_time_s"].update(new["wall_time_s"])
    old.setdefault("models", {}).update(new.get("models", {}))
    old["config"]["controllers"] = list(dict.fromkeys(
        [*old["config"]["controllers"], *new["config"]["controllers"]]))
    return old


def _names(arg: str | None, default: Sequence[str], what: str, allowed: Sequence[str]) -> list:
    if arg is None:
        return list(default)
    names = [c.strip() for c in arg.split(",") if c.strip()]
    unknown = sorted(set(names) - set(allowed))
    if unknown or not names:
        raise ConfigError(f"--{what}: expected a comma-separated subset of {','.join(allowed)}, "
                          f"got {unknown or arg!r}")
    return names


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--controllers", default=None,
                   help=f"comma-separated subset of {','.join(CONTROLLERS)} "
                        "(default: the main scenario's controllers whose models exist)")
    p.add_argument("--faults", default=None, help=f"subset of {','.join(FAULTS)} (default all)")
    p.add_argument("--duration", type=float, default=DEFAULT_DURATION,
                   help="seconds of motor time per run")
    p.add_argument("--out", default=str(ROOT / "reports" / "pmsm_faults"), help="report folder")
    p.add_argument("--seed", type=int, default=0, help="seed of the sensor noise")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--merge", action="store_true",
                   help="keep the other controllers' results of an existing OUT/metrics.json "
                        "(same faults and duration)")
    p.add_argument("--render-only", action="store_true",
                   help="only rewrite OUT/report.md from an existing OUT/metrics.json")
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    if args.render_only:
        out = Path(args.out)
        try:
            metrics = json.loads((out / "metrics.json").read_text())
            report = render_markdown(metrics)
        except (OSError, ValueError, KeyError, TypeError) as exc:
            print(f"error: {out / 'metrics.json'}: expected a fault-campaign metrics file, got "
                  f"{type(exc).__name__}: {exc}", file=sys.stderr)
            return 2
        _write_text_atomic(out / "report.md", report)
        print(report)
        return 0
    try:
        default = [c for c in available_controllers() if c in TRACKING.CONTROLLERS]
        controllers = _names(args.controllers, default, "controllers", CONTROLLERS)
        faults = _names(args.faults, list(FAULTS), "faults", list(FAULTS))
        missing = sorted(set(controllers) - set(available_controllers()))
        if missing:
            raise ConfigError(f"--controllers: {missing} need a trained model in models/ "
                              "(expected models/pmsm_icndm or models/pmsm_node with card.json)")
        if not math.isfinite(args.duration) or args.duration <= 0:
            raise ConfigError(f"--duration: expected a finite number > 0, got {args.duration}")
        t0 = time.perf_counter()
        metrics = run_campaign(controllers, faults, args.duration, args.seed,
                               progress=not args.quiet,
                               skip_unbuildable=args.controllers is None)
        metrics["config"]["campaign_wall_time_s"] = time.perf_counter() - t0
        out = Path(args.out)
        if args.merge and (out / "metrics.json").exists():
            metrics = _merge(json.loads((out / "metrics.json").read_text()), metrics)
        write_json_atomic(out / "metrics.json", metrics)
        report = render_markdown(metrics)
        _write_text_atomic(out / "report.md", report)
    except IcndmError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(report)
    print(f"report: {out / 'report.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
