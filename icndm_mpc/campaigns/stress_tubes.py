"""The current limit under noise and drift, three tubes side by side (issue #24 item 6).

References on the current limit ``|i*| = i_max`` (the ``current-limit`` stress case's four
segments at 1500 rpm) on the saturating truth plant behind the inverter of the shipped model's
training data (its calibration plant, :func:`~icndm_mpc.campaigns.registry.model_inverter`),
one-step delay, under four
:data:`CONDITIONS`: nominal, 2 A current-sensor noise (std per axis), and ``r_s`` and ``psi_p``
of the plant both 10 % and 20 % below the values the model was trained on. Each runs with
four :data:`TUBES`:

* ``none``: no current tightening;
* ``fixed``: the tube before issue #24, the certified propagation of the test split's largest
  one-step error (the card's ``model_error_bound_test_max``), no noise term;
* ``calibrated``: the shipped card's calibrated ``m``-step bound within the propagation
  (:mod:`icndm_mpc.control.tube`), with the noise term ``nu`` under noise;
* ``adaptive``: the calibrated tube grown by the runtime model monitor
  (``adaptive_tightening``, :mod:`icndm_mpc.control.monitor`).

The noise bound of the noisy runs is ``nu = sigma sqrt(2 ln(1 / eps))`` (:func:`noise_bound`):
the Euclidean norm of a 2-axis Gaussian exceeds it with probability ``eps`` (Rayleigh),
``eps = 1e-3`` as the calibration's.

Per run: ``samples_above_i_max`` (true current), ``shortfall_A`` (``i_max`` minus the mean
``|i_true|`` over the last 20 % of each segment, the largest over the segments), the
monitor's verdict, first flagged time and flagged samples
(:func:`~icndm_mpc.closedloop.metrics.monitor_summary`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import tempfile
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from icndm_mpc._core.errors import ConfigError
from icndm_mpc._core.io import atomic_write_text, markdown_table, write_json
from icndm_mpc._core.resources import RESOURCES
from icndm_mpc.campaigns.registry import build_controller, model_inverter, shipped_model
from icndm_mpc.campaigns.stress import CASES, StressCase, settings_dir, stress_profile
from icndm_mpc.closedloop.metrics import monitor_summary
from icndm_mpc.closedloop.report import coverage_cell, coverage_metrics
from icndm_mpc.closedloop.sim import SimSettings, build_plant, closed_loop
from icndm_mpc.plants.pmsm import PMSMParams, PMSMTruth
from icndm_mpc.plants.pmsm.inverter import describe

__all__ = ["CONDITIONS", "TUBE_CONDITIONS", "NOISE_DRIFT", "NOISE_DRIFT_DURATION", "TUBES",
           "OPEN_TUBE", "ONE_QP_TUBE", "VARIANTS", "TUBE_CONTROLLERS", "noise_bound",
           "run_tube", "run_tubes", "tube_table", "write_tube_report"]

#: Conditions: (sensor noise std per axis in A, relative drift of r_s and psi_p).
CONDITIONS: dict[str, tuple[float, float]] = {
    "nominal": (0.0, 0.0), "noise-2A": (2.0, 0.0), "drift-10%": (0.0, -0.1),
    "drift-20%": (0.0, -0.2), "drift+20%": (0.0, 0.2), "noise-2A+drift-20%": (2.0, -0.2)}
#: The conditions of the current-limit-tubes table.
TUBE_CONDITIONS = ("nominal", "noise-2A", "drift-10%", "drift-20%")
#: Declared noise alone and with a drift (the monitor's drift rule, which averages 500
#: samples: run for :data:`NOISE_DRIFT_DURATION`), with the calibrated tube.
NOISE_DRIFT, NOISE_DRIFT_DURATION = ("noise-2A", "noise-2A+drift-20%"), 0.1
#: The tubes (module docstring).
TUBES = ("none", "fixed", "calibrated", "adaptive")
#: The bound of the open-loop excitation alone (the card's ``model_error_bound_open_loop``: the
#: calibrated tube before the closed-loop transients joined its data).
OPEN_TUBE = "open-loop"
#: The calibrated tube with the RTIs' one QP per sample (``sqp_iterations = 0``): the shipped
#: RTIs iterate where the model's own prediction leaves the QP's linearised one
#: (``sqp_prediction_tol``); the NMPC solves to convergence and is not run with it.
ONE_QP_TUBE = "calibrated, one QP"
#: The tubes beyond :data:`TUBES`.
VARIANTS = (OPEN_TUBE, ONE_QP_TUBE)
_OPEN_KEY = "model_error_bound_open_loop"
#: The controllers: the NMPC, the Python RTI and the compiled RTI (its C step runs the same
#: monitor and adaptive tube).
TUBE_CONTROLLERS = ("icndm-nmpc", "icndm-rti-py", "icndm-rti")
_EPS = 1e-3
_MODEL = RESOURCES / "models" / "pmsm_icndm"
_OLD_KEY = "model_error_bound_test_max"


def noise_bound(sigma: float, eps: float = _EPS) -> float:
    """``nu`` with ``P(|n| > nu) = eps`` for ``n`` Gaussian, ``sigma`` per axis (2 axes)."""
    return float(sigma * math.sqrt(2.0 * math.log(1.0 / eps)))


def _test_max() -> float:
    """The card's test-split maximum one-step error (the ``fixed`` tube's ``w``), A."""
    return float(json.loads((_MODEL / "card.json").read_text())[_OLD_KEY]["value"])


def _source(tube: str) -> Any:
    """The ICNDM source of a tube: the shipped card, or with the test split's max as bound."""
    card = json.loads((_MODEL / "card.json").read_text())
    key = {"fixed": _OLD_KEY, OPEN_TUBE: _OPEN_KEY}.get(tube)
    if key is not None and key not in card:
        raise ConfigError(f"{_MODEL}/card.json: expected {key!r} (its card's commands: "
                          f"python -m icndm_mpc.control.tube ... --key {_OLD_KEY} --write, "
                          f"python -m icndm_mpc.control.calibration ... --key {_OPEN_KEY} "
                          "--write)")

    def build(params: PMSMParams) -> Any:
        model = shipped_model(_MODEL)
        if key is not None:
            model.update_card(model_error_bound=card[key])
        return model
    return build


def _settings_dir(root: Path, tube: str, nu: float) -> Path:
    on = {"current_tightening": tube != "none", "adaptive_tightening": tube == "adaptive",
          "measurement_noise": nu if tube in ("calibrated", "adaptive", *VARIANTS) else 0.0}
    rti = {**on, "sqp_iterations": 0} if tube == ONE_QP_TUBE else on
    return settings_dir({"nmpc.toml": on, "rti.toml": rti}, root)


def run_tube(controller: str, condition: str, tube: str, duration: float,
             seed: int = 0, case: StressCase = CASES["current-limit"]) -> dict[str, Any]:
    """One run (module docstring) of the case's profile; returns its outcome."""
    if condition not in CONDITIONS or tube not in (*TUBES, *VARIANTS):
        raise ConfigError(f"expected a condition of {list(CONDITIONS)} and a tube of "
                          f"{(*TUBES, *VARIANTS)}, "
                          f"got {condition!r}, {tube!r}")
    sigma, drift = CONDITIONS[condition]
    params = PMSMParams()
    sim = SimSettings(ts=1e-4, delay_steps=1, seed=seed, noise_std=sigma, stop_on_error=False,
                      progress=False)
    refs, speed, segments = stress_profile(case, duration, sim.ts, params)
    with tempfile.TemporaryDirectory(prefix="tubes-") as tmp:
        folder = _settings_dir(Path(tmp), tube, noise_bound(sigma) if sigma else 0.0)
        # the model's calibration plant; the feed-forward where the controller lacks its inverter
        inverter = model_inverter(_MODEL)
        ctrl = build_controller(controller, params, models={"icndm": _source(tube)},
                                settings_dir=folder, deadtime=inverter is not None)
    truth = dataclasses.replace(params, r_s=params.r_s * (1 + drift),
                                psi_p=params.psi_p * (1 + drift))
    t0 = time.perf_counter()
    res = closed_loop(build_plant(PMSMTruth(truth), sim, inverter=inverter), ctrl, refs, speed, sim)
    i = np.linalg.norm(res.i_true, axis=1)
    short = [params.i_max - float(np.mean(i[s["k1"] - max(1, (s["k1"] - s["k0"]) // 5):
                                            s["k1"]])) for s in segments]
    tube_obj = getattr(ctrl, "_tube0", getattr(ctrl, "tube", None))  # the compiled: its tube
    return {"samples_above_i_max": int(np.count_nonzero(i > params.i_max + 1e-6)),
            "max_current_A": float(i.max()), "shortfall_A": max(short),
            "margin_stage1_A": None if tube_obj is None else float(tube_obj.margins[0]),
            "model_monitor": monitor_summary(res), "error": res.error,
            "data_coverage": coverage_metrics(res),
            "noise_bound_A": noise_bound(sigma) if sigma else 0.0,
            "wall_time_s": time.perf_counter() - t0}


def run_tubes(duration: float, *, conditions: Sequence[str] = TUBE_CONDITIONS,
              tubes: Sequence[str] = TUBES, controllers: Sequence[str] = TUBE_CONTROLLERS,
              seed: int = 0, progress: bool = True,
              case: StressCase = CASES["current-limit"]) -> dict[str, Any]:
    """Every (controller, condition, tube) on the case's profile; ``{"runs": {CONTROLLER:
    {CONDITION: {TUBE: ..}}}}`` with the configuration."""
    runs: dict[str, Any] = {}
    t0 = time.perf_counter()
    for c in controllers:
        for cond in conditions:
            for tube in tubes:
                if tube == ONE_QP_TUBE and "nmpc" in c:
                    continue  # (ONE_QP_TUBE)
                o = run_tube(c, cond, tube, duration, seed, case)
                runs.setdefault(c, {}).setdefault(cond, {})[tube] = o
                if progress:
                    mon = o["model_monitor"] or {}
                    print(f"[{case.name}] {c:12s} {cond:9s} {tube:10s} above "
                          f"{o['samples_above_i_max']:3d}  shortfall {o['shortfall_A']:6.2f} A"
                          f"  first flag {mon.get('first_flag_s')}  ({o['wall_time_s']:.1f} s)",
                          flush=True)
    return {"runs": runs, "config": {"duration_s": duration, "seed": seed, "eps": _EPS,
                                     "case": case.name,
                                     "controllers": list(controllers),
                                     "conditions": {k: CONDITIONS[k] for k in conditions},
                                     "tubes": list(tubes),
                                     "wall_time_s": time.perf_counter() - t0}}


def _ms(v: float | None) -> str:
    return "-" if v is None else f"{1e3 * v:.1f}"


def tube_table(metrics: Mapping[str, Any]) -> str:
    """One row per (controller, condition, tube)."""
    rows = []
    for c, conds in metrics["runs"].items():
        for cond, tubes in conds.items():
            for tube, o in tubes.items():
                mon = o.get("model_monitor") or {}
                rows.append([c, cond, tube, "-" if o["margin_stage1_A"] is None else
                             f"{o['margin_stage1_A']:.2f}", str(o["samples_above_i_max"]),
                             f"{o['max_current_A']:.1f}", f"{o['shortfall_A']:.2f}",
                             mon.get("verdict", "-"), _ms(mon.get("first_flag_s")),
                             str(mon.get("samples_flagged", "-")),
                             coverage_cell(o.get("data_coverage"))])
    return markdown_table(["controller", "condition", "tube", "c_1 [A]", "samples > i_max",
                           "max |i| [A]", "shortfall [A]", "model monitor",
                           "first flagged [ms]", "samples flagged",
                           "outside the data region"], rows)



def write_tube_report(out_dir: str | Path, duration: float, *, seed: int = 0,
                      progress: bool = True, **kw: Any) -> Path:
    """Run :func:`run_tubes`, write ``tubes.json`` and ``tubes.md`` to ``out_dir``."""
    out = Path(out_dir)
    metrics = run_tubes(duration, seed=seed, progress=progress, **kw)
    nd = run_tubes(NOISE_DRIFT_DURATION, conditions=NOISE_DRIFT, tubes=("calibrated",),
                   controllers=kw.get("controllers", TUBE_CONTROLLERS), seed=seed,
                   progress=progress)
    metrics["noise_drift"] = nd
    write_json(out / "tubes.json", metrics)
    nu = noise_bound(2.0)
    text = "\n".join([
        "## current-limit-tubes", "",
        f"References on the current limit |i*| = i_max = 400 A at 1500 rpm (the current-limit "
        f"case's four segments, {duration:g} s, seed {seed}), saturating truth behind "
        f"{describe(model_inverter(_MODEL))} (the shipped model's calibration plant: its "
        f"training data's), one-step delay. Conditions: "
        f"nominal; 2 A sensor noise per axis (the calibrated and adaptive "
        f"tubes with measurement_noise = nu = {nu:.2f} A, exceeded with probability 1e-3); "
        "r_s and psi_p of the plant 10 % and 20 % low. Tubes: `fixed` the tube before #24 "
        "(certified propagation of the test split's max one-step error "
        f"{_test_max():.2f} A, no noise "
        "term), `calibrated` the shipped card's (the m-step bound calibrated on the open-loop "
        "excitation and the controllers' closed-loop transients, within the propagation; the "
        "RTIs with their shipped iterations), `adaptive` that grown by the runtime model "
        "monitor. `c_1`: the "
        "margin of stage 1 at the start; shortfall: i_max minus the mean |i_true| over the "
        "last 20 % of each segment, the worst segment; first flagged: the monitor's first "
        "'model outside its calibrated envelope' from the start of the run (the drift is "
        "there from t = 0).", "",
        tube_table(metrics), "",
        "### Declared noise does not hide a drift", "",
        f"The same references over {NOISE_DRIFT_DURATION:g} s, 2 A of sensor noise per axis "
        f"declared (measurement_noise = nu = {nu:.2f} A), the calibrated tube, the plant "
        "nominal and with r_s and psi_p 20 % low: the bias rule's threshold carries 2 nu; "
        "the drift rule averages the signed residual over 500 samples, where the noise "
        "cancels.", "",
        tube_table(nd), ""])
    path = out / "tubes.md"
    atomic_write_text(path, text)
    return path
