"""Stress cases: where a model's behaviour outside its data reaches the controller (issue #13).

Each case is a short closed-loop run on the saturating truth plant (one-step delay) that pushes
the prediction model off its training data, for the MPCs on the shipped ICNDM (contracting),
the shipped Neural ODE (not contracting), the constant-inductance physics model and the truth
plant's own model (the oracle), and the PI where it applies:

- ``sensor-glitch``: single-sample spikes of several hundred amperes on the phase-a current
  sensor, seen in dq as ``2/3 delta (cos theta, -sin theta)``; the true current is untouched.
- ``sensor-glitch-unscreened``: the same with the MPCs' implausible-measurement screen off.
- ``sensor-stuck``: the measurement frozen for a few samples right after each reference step.
- ``speed-beyond``: electrical speeds 1.2 and 1.4 times the highest training speed
  (``max |omega_e|`` of the shipped ICNDM's domain), references the voltage limit permits.
- ``scarce-data``: the ICNDM and the NODE trained on 3 training trajectories instead of 17
  (``models/pmsm_icndm_small``, ``models/pmsm_node_small``, same configs otherwise).
- ``long-horizon``: every MPC with N = 40 instead of 10 (prediction drift over 4 ms).
- ``current-limit``: references on the current limit ``|i*| = i_max``; the ``-tight`` runs
  add the controllers' current tube (``current_tightening``: certified contraction, calibrated
  error bound).

Outcome per run (``metrics.json``): ``max_current_A``, ``current_limit_violations`` (samples of
``|i_true| > i_max``), ``rmse_A`` (RMS of ``|i_true - i_ref|``), ``rmse_excess_over_oracle_A``
(``rmse_A`` minus that of the case's ``oracle-nmpc``, with its estimator, for every run),
``recovered`` (:func:`icndm_mpc.campaigns.fault_outcome.evaluate_run`: at the end of every reachable
segment the mean error is within :data:`~icndm_mpc.campaigns.fault_outcome.RECOVERY_BAND_A`, no
solver
error), ``fallbacks`` and ``solver_errors`` (1 when a :class:`~icndm_mpc._core.errors.SolverError`
ended the run).
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import shutil
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from icndm_mpc._core.errors import ConfigError
from icndm_mpc._core.resources import RESOURCES, shipped_name
from icndm_mpc.campaigns.fault_outcome import evaluate_run
from icndm_mpc.campaigns.profile import Segment, build_profile
from icndm_mpc.campaigns.registry import (
    CONTROLLER_FILES,
    MODEL_DIRS,
    build_controller,
    shipped_model,
    standard_model_sources,
)
from icndm_mpc.campaigns.stress_report import verdicts
from icndm_mpc.closedloop.metrics import excess_over, summarize
from icndm_mpc.closedloop.sim import ClosedLoopResult, SimSettings, build_plant, closed_loop
from icndm_mpc.control.settings import MPC_TABLES
from icndm_mpc.plants.pmsm import PMSMParams, PMSMTruth

__all__ = [
    "CASES",
    "CASE_CONTROLLERS",
    "SensorFault",
    "StressCase",
    "rotor_angle",
    "run_case",
    "stress_profile",
    "training_speed",
]

#: The controllers of every case (``pi`` joins where :attr:`StressCase.pi` says so).
CASE_CONTROLLERS = ("icndm-nmpc", "icndm-rti", "node-nmpc", "nominal-nmpc", "oracle-nmpc")
#: Model folders of the scarce-data case by model prefix.
SMALL_MODEL_DIRS = {"icndm": RESOURCES / "models" / "pmsm_icndm_small",
                    "node": RESOURCES / "models" / "pmsm_node_small"}
_I_MAX = PMSMParams().i_max


def _on_limit(i_d: float, sign: float = 1.0) -> tuple[float, float]:
    """A reference with ``|i*| = i_max`` exactly."""
    return (i_d, sign * math.sqrt(_I_MAX**2 - i_d**2))


@dataclass(frozen=True)
class StressCase:
    """One stress case (module docstring).

    Attributes
    ----------
    name, description
        Identifier (``metrics.json`` key) and one line for the report.
    segments
        ``(speed, (i_d*, i_q*))`` per equal-length segment; the speed in rpm, or as a multiple
        of the highest training speed when ``speed_factor``.
    speed_factor
        Speeds are multiples of :func:`training_speed`.
    glitches_A
        Phase-a spikes (A) put at 40 % and 60 % of every segment, in turn.
    stuck_samples
        Samples the measurement stays frozen from the second sample of every segment.
    models
        ``"shipped"`` or ``"small"`` (the scarce-data models for ``icndm`` and ``node``).
    overrides
        Settings changes ``{file: {key: value}}`` (``nmpc.toml``, ``rti.toml``) of every MPC.
    tight
        Also run ``icndm-nmpc-tight`` and ``icndm-rti-tight`` with ``current_tightening``.
    pi
        The PI runs too.
    noest
        Controllers that also run without the disturbance estimator (``NAME-noest``).
    """

    name: str
    description: str
    segments: tuple[tuple[float, tuple[float, float]], ...]
    speed_factor: bool = False
    glitches_A: tuple[float, ...] = ()
    stuck_samples: int = 0
    models: str = "shipped"
    overrides: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    tight: bool = False
    pi: bool = False
    noest: tuple[str, ...] = ()


_STEPS = ((1500.0, (0.0, 100.0)), (1500.0, (-40.0, 250.0)), (1500.0, (-40.0, -120.0)),
          (3000.0, (-80.0, 120.0)))
# The RTI at N = 40 in the sparse form (OSQP's; DAQP is for the condensed one): the condensed
# QP's O(N^3) assembly is the slower form there (reports/controller_step, scaling) and its
# generated C compiles for minutes.
_N40 = {"nmpc.toml": {"horizon": 40},
        "rti.toml": {"horizon": 40, "qp_form": "sparse", "qp_solver": "osqp"}}
_UNSCREENED = {"nmpc.toml": {"plausibility_check": False},
               "rti.toml": {"plausibility_check": False}}
#: The cases by name.
CASES: dict[str, StressCase] = {c.name: c for c in (
    StressCase("sensor-glitch", "single-sample spikes of 400-600 A on the phase-a current "
               "sensor (two per segment, in dq through the rotor angle)", _STEPS,
               glitches_A=(500.0, -600.0, 400.0, -500.0), pi=True),
    StressCase("sensor-glitch-unscreened", "the same spikes with the MPCs' implausible-"
               "measurement screen off (plausibility_check = false): the spike reaches the "
               "model as an initial state outside its data", _STEPS,
               glitches_A=(500.0, -600.0, 400.0, -500.0), overrides=_UNSCREENED),
    StressCase("sensor-stuck", "current measurement frozen for 5 samples right after each "
               "reference step", _STEPS, stuck_samples=5, pi=True),
    StressCase("speed-beyond", "speed 1.2 and 1.4 times the highest training speed, "
               "field-weakening references within the voltage limit",
               ((1.2, (-100.0, 60.0)), (1.2, (-200.0, 50.0)), (1.4, (-250.0, 60.0)),
                (1.4, (-120.0, -60.0))), speed_factor=True, pi=True),
    StressCase("scarce-data", "ICNDM and NODE trained on 3 training trajectories (of 17 for "
               "the shipped models), same configs; the MPCs also without the disturbance "
               "estimator (`-noest`), which otherwise hides model error", _STEPS,
               models="small", noest=CASE_CONTROLLERS[:4]),
    StressCase("long-horizon", "every MPC with N = 40 prediction steps (10 in the shipped "
               "settings)", _STEPS, overrides=_N40),
    StressCase("current-limit", "references on the current limit |i*| = i_max = 400 A at "
               "1500 rpm, with and without the current tube (calibrated error bound, certified "
               "contraction)",
               ((1500.0, _on_limit(-150.0)), (1500.0, _on_limit(-250.0)),
                (1500.0, _on_limit(-100.0)), (1500.0, _on_limit(-200.0))),
               tight=True, pi=True),
)}


def training_speed(folder: str | Path = RESOURCES / "models" / "pmsm_icndm") -> float:
    """The highest training speed ``max |omega_e|`` (rad/s) of a model's stored domain."""
    info = json.loads((Path(folder) / "model.json").read_text())
    try:
        return float(max(abs(info["domain"]["u_low"][-1]), abs(info["domain"]["u_high"][-1])))
    except (KeyError, IndexError, TypeError) as exc:
        raise ConfigError(f"{folder}/model.json: expected a domain with the speed as the last "
                          f"input, got: {exc}") from exc


def stress_profile(case: StressCase, duration: float, ts: float,
                   params: PMSMParams) -> tuple[np.ndarray, np.ndarray, list[dict]]:
    """References (T, 2) in A, electrical speed (T,) in rad/s and segments (``k0``, ``k1``,
    ``t0``, ``t1``, speed, references, steady-state voltage, ``reachable``) of a case.

    Raises
    ------
    ConfigError
        With fewer than 30 samples per segment.
    """
    n = int(round(duration / ts))
    if n < 30 * len(case.segments):
        raise ConfigError(f"duration: expected at least {30 * len(case.segments) * ts:g} s "
                          f"(30 samples per segment), got {duration:g} s")
    w_train = training_speed() if case.speed_factor else None
    per_rpm = params.rpm_to_omega_e(1.0)
    parts = np.array_split(np.arange(n), len(case.segments))
    segs = []
    for i, (idx, (s, ref)) in enumerate(zip(parts, case.segments, strict=True)):
        rpm = s * w_train / per_rpm if w_train is not None else s
        segs.append(Segment(f"{case.name} {i + 1}", len(idx) * ts, (rpm, rpm),
                            currents=(ref,)))
    refs, speed, table = build_profile(segs, ts, params)
    segments = [{"k0": t["k0"], "k1": t["k1"], "t0": t["t0"], "t1": t["t1"],
                 "speed_rpm": float(speed[t["k0"]] / per_rpm),
                 "speed_over_training": abs(speed[t["k0"]]) / (w_train or training_speed()),
                 "references_A": list(ref),
                 "max_steady_state_voltage_V": t["max_steady_state_voltage_V"],
                 "reachable": t["reachable"]} for t, (_, ref) in zip(table, case.segments,
                                                                        strict=True)]
    return refs, speed, segments


class SensorFault:
    """Misreadings of the current sensor, as the plant's ``sensor_fault`` hook ``(k, y) -> y``
    (:class:`~icndm_mpc.plants.pmsm.PMSMPlant`; the true current is untouched).

    Parameters
    ----------
    glitches
        Sample -> phase-a spike (A): the measurement of that sample gets
        ``2/3 delta (cos theta_k, -sin theta_k)`` (amplitude-invariant Clarke and Park).
    stuck
        ``(first sample, count)`` ranges over which the measurement repeats the last good one.
    theta
        Electrical angle (rad) at each sample instant, shape (T + 1,).
    """

    def __init__(self, glitches: Mapping[int, float], stuck: Sequence[tuple[int, int]],
                 theta: np.ndarray) -> None:
        self.glitches = {int(k): float(v) for k, v in glitches.items()}
        self.frozen = {k for k0, c in stuck for k in range(int(k0), int(k0) + int(c))}
        self.theta = np.asarray(theta, dtype=float)
        self._good = np.zeros(2)

    def __call__(self, k: int, y: np.ndarray) -> np.ndarray:
        if k in self.frozen and k > 0:
            return self._good.copy()
        self._good = np.array(y, dtype=float)
        delta = self.glitches.get(int(k))
        if delta is None:
            return self._good.copy()
        th = float(self.theta[k])
        return self._good + (2.0 / 3.0) * delta * np.array([math.cos(th), -math.sin(th)])


def rotor_angle(speed: np.ndarray, ts: float, theta0: float) -> np.ndarray:
    """Electrical angle (T + 1,) at the sample instants of a speed profile (T,) in rad/s."""
    return theta0 + np.concatenate([[0.0], np.cumsum(np.asarray(speed, dtype=float) * ts)])


def _sensor_events(case: StressCase, segments: Sequence[dict]) -> tuple[dict, list]:
    glitches: dict[int, float] = {}
    j = 0
    for s in segments:
        for share in (0.4, 0.6) if case.glitches_A else ():
            glitches[s["k0"] + int(share * (s["k1"] - s["k0"]))] = \
                case.glitches_A[j % len(case.glitches_A)]
            j += 1
    stuck = [(s["k0"] + 1, case.stuck_samples) for s in segments] if case.stuck_samples else []
    return glitches, stuck


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    raise ConfigError(f"settings override: expected a bool, number or string, got {value!r}")


def settings_dir(overrides: Mapping[str, Mapping[str, Any]], root: Path) -> Path:
    """A copy of ``controllers/`` in ``root`` with keys of its TOML files replaced (an absent
    key added into its table of :data:`~icndm_mpc.control.settings.MPC_TABLES`, else at the
    top), so that :func:`~icndm_mpc.campaigns.registry.build_controller`
    builds the changed controllers with everything else as shipped."""
    out = root / "controllers"
    shutil.copytree(CONTROLLER_FILES, out, dirs_exist_ok=True)
    for fname, keys in overrides.items():
        path = out / fname
        text = path.read_text()
        for key, value in keys.items():
            pat = re.compile(rf"^{re.escape(key)}\s*=[^#\n]*", re.MULTILINE)
            line = f"{key} = {_toml_value(value)} "
            if pat.search(text):
                text = pat.sub(line, text, count=1)
                continue
            table = next((t for t, ks in MPC_TABLES.items() if key in ks), None)
            head = re.compile(rf"^\[{table}\][^\n]*\n", re.MULTILINE) if table else None
            m = head.search(text) if head else None
            # an absent key goes into its table (the settings' nesting), else at the top
            text = (text[:m.end()] + f"{line}\n" + text[m.end():]) if m else f"{line}\n{text}"
        path.write_text(text)
    return out


def _model_sources(models: str) -> dict[str, Callable[[PMSMParams], Any]]:
    """The standard sources; the learned models carry their card's certificate and model-error
    bound (:func:`~icndm_mpc.control.tube.attach_card`, for ``current_tightening``)."""
    from icndm_mpc.control.tube import attach_card

    sources = standard_model_sources()
    dirs = SMALL_MODEL_DIRS if models == "small" else MODEL_DIRS
    for prefix, folder in dirs.items():
        sources[prefix] = lambda params, f=folder: attach_card(shipped_model(f), f)
    return sources


def _tightening_available() -> bool:
    from icndm_mpc.control.settings import NMPCSettings, RTISettings

    return all("current_tightening" in {f.name for f in dataclasses.fields(cls)}
               for cls in (NMPCSettings, RTISettings))


def planned(case: StressCase, controllers: Sequence[str] = CASE_CONTROLLERS
            ) -> list[tuple[str, str, dict[str, dict[str, Any]], bool]]:
    """``(label, controller name, settings overrides, estimator on)`` of a case's runs."""
    names = [*controllers, "pi"] if case.pi else list(controllers)
    over = {k: dict(v) for k, v in case.overrides.items()}
    runs = [(n, n, over, True) for n in names]
    if case.tight:
        on = {"current_tightening": True}
        runs += [(f"{n}-tight", n, {"nmpc.toml": on, "rti.toml": on}, True)
                 for n in ("icndm-nmpc", "icndm-rti") if n in controllers]
    runs += [(f"{n}-noest", n, over, False) for n in case.noest if n in controllers]
    return runs


def _outcome(res: ClosedLoopResult, segments: Sequence[dict], u_max: float) -> dict[str, Any]:
    ev = evaluate_run(res, segments, u_max)
    m = summarize(res)
    return {"max_current_A": ev["max_current_A"],
            "current_limit_violations": ev["current_violations"],
            "rmse_A": m["rmse_i"], "recovered": ev["recovered"], "fallbacks": ev["fallbacks"],
            "solver_errors": int(res.error is not None), "final_error_A":
            [s["final_error_A"] for s in ev["segments"]], "step_time_median_s":
            m["step_time_median_s"],
            "n_steps": res.n_steps, "error": res.error}


def run_case(case: StressCase, duration: float, *, seed: int = 0, out: Path | None = None,
             progress: bool = False, controllers: Sequence[str] = CASE_CONTROLLERS,
             ) -> tuple[dict[str, Any], dict[str, Any]]:
    """Run every controller of ``case``; returns (outcomes by label, case info).

    The results are saved to ``out/LABEL`` when ``out`` is given. The ``-tight`` runs are
    left out, and listed in ``info["pending"]``, while the controllers have no
    ``current_tightening`` setting.
    """
    params = PMSMParams()
    sim = SimSettings(ts=1e-4, delay_steps=1, seed=seed, stop_on_error=False,
                      progress=progress)
    refs, speed, segments = stress_profile(case, duration, sim.ts, params)
    glitches, stuck = _sensor_events(case, segments)
    theta0 = float(np.random.default_rng(seed).uniform(0.0, 2 * math.pi))
    theta = rotor_angle(speed, sim.ts, theta0)
    info = {"description": case.description, "segments": segments, "duration_s": duration,
            "glitch_samples": glitches, "stuck": stuck, "theta0_rad": theta0,
            "models": {k: shipped_name(v) for k, v in
                       SMALL_MODEL_DIRS.items()} if case.models == "small" else "shipped",
            "overrides": case.overrides, "pending": [], "wall_time_s": {}}
    outcomes: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="stress-") as tmp:
        for label, name, overrides, estimator in planned(case, controllers):
            if label.endswith("-tight") and not _tightening_available():
                info["pending"].append(label)
                continue
            t0 = time.perf_counter()
            folder = settings_dir(overrides, Path(tmp) / label)
            ctrl = build_controller(name, params, estimator, models=_model_sources(case.models),
                                    settings_dir=folder)
            plant = build_plant(PMSMTruth(params), sim)
            plant.sensor_fault = SensorFault(glitches, stuck, theta)
            res = closed_loop(plant, ctrl, refs, speed, sim)
            if out is not None:
                res.save(Path(out) / label)
            outcomes[label] = _outcome(res, segments, params.u_max)
            info["wall_time_s"][label] = time.perf_counter() - t0
            o = outcomes[label]
            print(f"[{case.name}] {label:18s} rmse {o['rmse_A'] or math.nan:7.2f} A  max|i| "
                  f"{o['max_current_A']:7.1f} A  I viol {o['current_limit_violations']:3d}  "
                  f"fallbacks {o['fallbacks']:3d}  recovered {o['recovered']}  "
                  f"({info['wall_time_s'][label]:.1f} s)", flush=True)
    excess = excess_over(outcomes, "oracle-nmpc", "rmse_A")
    for label, o in outcomes.items():
        o["rmse_excess_over_oracle_A"] = excess[label]
    return outcomes, info


def run_stress(cases: Sequence[str], duration: float, out_dir: str | Path, *, seed: int = 0,
               progress: bool = False, command: str = "") -> dict[str, Any]:
    """Run ``cases`` for ``duration`` s each, write ``metrics.json`` and the results in
    ``out_dir`` (render with :func:`~icndm_mpc.campaigns.stress_report.render`); returns the
    metrics."""
    from icndm_mpc._core.io import write_json

    unknown = sorted(set(cases) - set(CASES))
    if unknown or not cases:
        raise ConfigError(f"cases: expected a non-empty subset of {list(CASES)}, got {unknown}")
    out = Path(out_dir)
    t0 = time.perf_counter()
    metrics: dict[str, Any] = {"cases": {}, "case_info": {}, "verdicts": {}}
    for name in cases:
        outcomes, info = run_case(CASES[name], duration, seed=seed, progress=progress,
                                  out=out / "results" / name)
        metrics["cases"][name], metrics["case_info"][name] = outcomes, info
        metrics["verdicts"][name] = verdicts(outcomes)
    metrics["config"] = {
        "title": "PMSM stress cases: where a model's behaviour outside its data reaches the loop",
        "description": (f"{duration:g} s of motor time per case (Ts = 100 us, "
                        f"{int(round(duration / 1e-4))} steps, four equal segments), saturating "
                        f"truth plant, one-step delay, no sensor noise, seed {seed}. Recovered: "
                        "mean |i_true - i_ref| within 10 A over the last 20 % of every reachable "
                        "segment and no solver error. Current-limit violations: samples of "
                        "|i_true| above i_max = 400 A."),
        "duration_s": duration, "seed": seed, "command": command,
        "wall_time_s": time.perf_counter() - t0, "highest_training_speed_rad_s":
        training_speed(), "controllers": list(CASE_CONTROLLERS)}
    write_json(out / "metrics.json", metrics)
    return metrics
