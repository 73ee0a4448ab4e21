"""Pieces shared by the closed-loop tracking scenarios (``scenarios/*_tracking.py``).

The main reference profile (``profiles/main.toml``: low speed, a speed ramp, nominal speed with
field weakening, a reference the voltage limit makes unreachable, a deceleration and torque
steps, the speed changing no faster than the motor's mechanics allow; currents from torque
commands through the motor file's datasheet model and the reference generator, built by
:func:`~icndm_mpc.campaigns.profile.build_profile`), the common command-line options and the
loop that runs each controller on a fresh plant.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from icndm_mpc._core.errors import ConfigError, IcndmError, one_line
from icndm_mpc._core.io import report_dir
from icndm_mpc.campaigns.profile import (
    MAIN_PROFILE,
    build_profile,
    load_profile,
    profile_references,
    scaled,
    total_duration,
)
from icndm_mpc.closedloop.report import main_table, render_report, write_results
from icndm_mpc.closedloop.sim import ClosedLoopResult, SimSettings, closed_loop
from icndm_mpc.control.base import Controller
from icndm_mpc.plants.pmsm import PMSMParams, flux_linkage

__all__ = [
    "finish",
    "PROFILE",
    "profile_references",
    "add_tracking_arguments",
    "motor_sim_settings",
    "scenario_motor",
    "truth_plant",
    "planned_runs",
    "reference_profile",
    "MAIN_DURATION",
    "MAX_PROFILE_STEPS",
    "reference_model",
    "own_references",
    "drive_config",
    "run_controllers",
    "segment_notes",
    "select_controllers",
    "select_names",
]

#: The main scenario's profile file (``profiles/main.toml``): low speed, a speed ramp, nominal
#: speed with field weakening, a reference the voltage limit makes unreachable, a deceleration
#: and torque steps, at the rates the shipped motor's mechanics allow (speeds in % of the
#: motor's ``n_nom``, torques in % of its datasheet rated torque: it scales to any motor).
PROFILE = MAIN_PROFILE
#: Its length in s (0.123): the tracking scenario's default ``--duration``.
MAIN_DURATION = total_duration(PROFILE)
#: The most samples a profile may have (``--duration`` / ``ts``; 100 s at 1e-4 s), checked
#: before any work: each controller's run is that many steps (a progress bar shows them).
MAX_PROFILE_STEPS = 1_000_000


def reference_profile(
    duration: float | None,
    ts: float,
    params: PMSMParams,
    flux: Callable[[np.ndarray, np.ndarray, PMSMParams], tuple[Any, Any]] = flux_linkage,
    generator: Any = None,
    profile: str | Path | None = None,
) -> tuple[np.ndarray, np.ndarray, list[dict]]:
    """The main profile's reference currents (T, 2), electrical speed (T,) and segment table.

    :data:`PROFILE` (or the profile file ``profile``) loaded for ``params`` and built by
    :func:`~icndm_mpc.campaigns.profile.build_profile` (``generator``, ``flux``: see there),
    its segments scaled to ``duration`` s in all (``None``: the file's own length, the one at
    which its speed changes are physical).

    Raises
    ------
    ConfigError
        If the duration gives fewer than 10 samples per reference, or more than
        :data:`MAX_PROFILE_STEPS` samples in all.
    """
    segments = load_profile(PROFILE if profile is None else profile, params)
    if duration is not None:
        segments = scaled(segments, duration)
    n_refs = sum(s.commands for s in segments)
    total = total_duration(segments)
    if not total / ts <= MAX_PROFILE_STEPS:  # before anything is built (and NaN refused)
        raise ConfigError(f"duration: expected at most {MAX_PROFILE_STEPS * ts:g} s "
                          f"({MAX_PROFILE_STEPS:,} samples of {ts:g} s), got {total:g} s")
    if int(round(total / ts)) < 10 * n_refs:
        raise ConfigError(
            f"duration: expected at least {10 * n_refs * ts:g} s (10 samples per reference), "
            f"got {total:g} s"
        )
    return build_profile(segments, ts, params, generator=generator, flux=flux)


def reference_model(name: str) -> str:
    """The model whose references controller ``name`` follows: its own prediction model's
    (``icndm``, ``node``, ``nominal``, ``oracle``: the truth); the PI the datasheet model's."""
    base = name[: -len("-noest")] if name.endswith("-noest") else name
    return "nominal" if base == "pi" else base.partition("-")[0]


def own_references(
    names: Sequence[str],
    motor: Any,
    duration: float | None,
    models: Mapping[str, Callable[[PMSMParams], Any]],
    flux: Callable[[np.ndarray, np.ndarray, PMSMParams], tuple[Any, Any]] = flux_linkage,
    profile: str | Path | None = None,
) -> tuple[dict[str, tuple[np.ndarray, np.ndarray, list[dict]]], list[str]]:
    """The main profile for each controller with its own model's references
    (:func:`reference_model`): torque commands through the reference generator on that model's
    flux map (:func:`~icndm_mpc.control.torque.model_flux_map` of a learned model from its
    steady-state voltages, the truth's or the datasheet's analytic map), so that the torque it
    produces shows what its model knows. Returns ``name -> (refs, omega_e, segments)`` and
    notes: a model whose flux map cannot be read falls back to the datasheet's references,
    named in a note. ``flux`` (the plant's flux map, for reachability and the oracle) and
    ``profile`` as in :func:`reference_profile`.
    """
    from icndm_mpc.control.references import ReferenceGenerator
    from icndm_mpc.control.settings import ReferenceSettings
    from icndm_mpc.control.torque import analytic_flux_map, model_flux_map

    params, ts = motor.params, motor.ts
    settings = ReferenceSettings(angles=721, radii=201)
    by_model: dict[str, Any] = {}
    notes = []
    for name in names:
        key = reference_model(name)
        if key in by_model:
            continue
        gen = None
        if key == "oracle":
            gen = ReferenceGenerator(analytic_flux_map(params, flux, points=41), params,
                                     settings)
        elif key != "nominal" and key in models:
            try:
                fmap = model_flux_map(models[key](params), params, points=41)
                gen = ReferenceGenerator(fmap, params, settings)
            except IcndmError as exc:
                notes.append(f"`{key}` model: no flux map ({exc}); its controllers follow "
                             "the datasheet model's references")
        by_model[key] = reference_profile(duration, ts, params, flux=flux, generator=gen,
                                          profile=profile)
    return {n: by_model[reference_model(n)] for n in names}, notes


def drive_config(params: PMSMParams, references: Mapping[str, Any] | None = None
                 ) -> dict[str, Any]:
    """What the report's torque columns need (``rated_torque_Nm``: the datasheet model's MTPA
    torque at ``i_nom``; ``torque_flux``: the plant's flux map) and, with ``references``, which
    model's references each controller followed."""
    from icndm_mpc.control.torque import rated_torque
    from icndm_mpc.plants.pmsm import nominal_flux_linkage

    out: dict[str, Any] = {"rated_torque_Nm": rated_torque(params, nominal_flux_linkage),
                           "torque_flux": "truth"}
    if references is not None:
        out["reference_models"] = {n: reference_model(n) for n in references}
        out["references_by_controller"] = {n: r[2] for n, r in references.items()}
    return out


def segment_notes(segments: Sequence[dict], u_max: float) -> list[str]:
    """One report note per segment: its steady-state voltage against the limit."""
    return [
        f"segment '{s['name']}': max steady-state |v| of its references "
        f"{s['max_steady_state_voltage_V']:.0f} V vs limit {u_max:.0f} V "
        f"({'reachable' if s['reachable'] else 'unreachable'})"
        for s in segments
    ]


def add_tracking_arguments(
    parser: argparse.ArgumentParser,
    controllers: Sequence[str],
    fast_noest: Sequence[str],
    default_duration: float,
    default_out: str | Path | None,
    retrain_help: str | None,
) -> argparse.ArgumentParser:
    """The options every tracking scenario takes (``--out`` required where ``default_out`` is
    ``None``; ``--retrain`` only with a ``retrain_help``)."""
    parser.add_argument("--controllers", default=",".join(controllers),
                        help=f"comma-separated subset of {','.join(controllers)}")
    parser.add_argument("--duration", type=float, default=default_duration,
                        help="seconds of motor time; the reference profile is scaled to it")
    parser.add_argument("--out", default=None if default_out is None else str(default_out),
                        required=default_out is None, help="report folder")
    parser.add_argument("--noise", type=float, default=0.0, help="current-sensor noise std in A")
    parser.add_argument("--seed", type=int, default=0, help="seed of the sensor noise")
    if retrain_help is not None:
        parser.add_argument("--retrain", action="store_true", help=retrain_help)
    parser.add_argument("--noest", choices=("fast", "all", "none"), default="fast",
                        help="which MPCs also run without the disturbance estimator "
                             f"(fast: {','.join(fast_noest)})")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.add_argument("--motor", default=None, help="motor file (motors/*.toml; default: "
                        "motors/default.toml): the plant, the nominal model, the PI, the "
                        "limits, the sample time and the delay")
    parser.add_argument("--model", default=None, help="the ICNDM of icndm-*: an exported "
                        "model (.casadi) or a checkpoint folder (default: the shipped one, "
                        "trained on the shipped motor)")
    return parser


def scenario_motor(args: argparse.Namespace, shipped_models: Sequence[str],
                   names: Sequence[str]) -> Any:
    """The :class:`~icndm_mpc.plants.motor.Motor` of ``--motor`` (default: the shipped motor).

    Raises
    ------
    ConfigError
        When another motor than the shipped one is asked for with a controller in
        ``shipped_models`` (a model trained on the shipped motor) and no ``--model``.
    """
    from icndm_mpc.plants.motor import DEFAULT_MOTOR, load_motor

    motor = load_motor(args.motor)
    if load_motor(DEFAULT_MOTOR).params != motor.params:
        stale = [n for n in names if n in shipped_models and
                 (getattr(args, "model", None) is None or not n.startswith("icndm-"))]
        if stale:
            raise ConfigError(f"--motor {args.motor}: the models of {stale} were trained on the "
                              f"shipped motor; expected --model PATH (for icndm-*) or "
                              f"--controllers without them")
    return motor


def motor_sim_settings(motor: Any, args: argparse.Namespace, **extra: Any) -> SimSettings:
    """Closed-loop settings with the motor's ``ts`` and ``delay_steps`` and the options'
    noise, seed and progress."""
    return SimSettings(ts=motor.ts, delay_steps=motor.delay_steps, noise_std=args.noise,
                       seed=args.seed, progress=not args.quiet, **extra)


def truth_plant(motor: Any, sim: SimSettings) -> Any:
    """The saturating truth plant of ``motor`` behind its inverter, delay and sensors (its
    ``ts``, ``delay_steps`` and ``[inverter]`` from the motor file)."""
    from icndm_mpc.plants.pmsm import PMSMPlant, PMSMTruth

    return PMSMPlant(PMSMTruth(motor.params), ts=motor.ts, delay_steps=motor.delay_steps,
                     noise_std=sim.noise_std, offset=sim.offset, seed=int(sim.seed),
                     substeps=sim.substeps, inverter=motor.inverter)


def select_controllers(text: str, known: Sequence[str]) -> list[str]:
    """The comma-separated controller names of ``text``, each one of ``known``.

    Raises
    ------
    ConfigError
        On an empty selection or an unknown name.
    """
    names = [c.strip() for c in text.split(",") if c.strip()]
    unknown = sorted(set(names) - set(known))
    if unknown or not names:
        raise ConfigError(
            f"--controllers: expected a non-empty subset of {','.join(known)}, got {unknown}"
        )
    return names


def select_names(arg: str | None, default: Sequence[str], what: str,
                 allowed: Sequence[str]) -> list[str]:
    """The comma-separated names of option ``--what`` (``default`` when it was not given).

    Raises
    ------
    ConfigError
        On an empty selection or a name outside ``allowed``.
    """
    if arg is None:
        return list(default)
    names = [c.strip() for c in arg.split(",") if c.strip()]
    unknown = sorted(set(names) - set(allowed))
    if unknown or not names:
        raise ConfigError(f"--{what}: expected a comma-separated subset of {','.join(allowed)}, "
                          f"got {unknown or arg!r}")
    return names


def planned_runs(
    names: Sequence[str], noest: str, fast_noest: Sequence[str]
) -> list[tuple[str, bool]]:
    """``(controller, estimator on)`` pairs: every name with the estimator, then the MPCs
    without it (``noest``: ``fast`` only those in ``fast_noest``, ``all``, ``none``)."""
    runs = [(n, True) for n in names]
    if noest != "none":
        runs += [(n, False) for n in names
                 if n != "pi" and (noest == "all" or n in fast_noest)]
    return runs


def run_controllers(
    runs: Sequence[tuple[str, bool]],
    build: Callable[[str, bool], Controller],
    make_plant: Callable[[], Any],
    refs: np.ndarray,
    speed: np.ndarray,
    sim: SimSettings,
    references: Mapping[str, tuple[np.ndarray, np.ndarray, Any]] | None = None,
) -> dict[str, ClosedLoopResult]:
    """Run each planned controller on a fresh plant; ``NAME-noest`` labels the runs without
    the estimator. ``references`` (controller name -> ``(refs, omega_e, ...)``, e.g.
    :func:`own_references`) replaces ``refs`` and ``speed`` for the names it holds. A run that
    ends on a :class:`~icndm_mpc._core.errors.SolverError` is kept, truncated, with its error
    (``stop_on_error`` is forced off)."""
    sim = dataclasses.replace(sim, stop_on_error=False)
    results = {}
    for name, estimator in runs:
        label = name if estimator else f"{name}-noest"
        t0 = time.perf_counter()
        ctrl = build(name, estimator)
        plant = make_plant()
        print(f"[{label}] running {len(refs)} steps", flush=True)
        r, w = (refs, speed) if references is None or name not in references \
            else references[name][:2]
        try:
            results[label] = closed_loop(plant, ctrl, r, w, sim)
        finally:
            close = getattr(getattr(plant, "env", None), "close", None)
            if close is not None:
                close()
        print(f"[{label}] done in {time.perf_counter() - t0:.1f} s", flush=True)
    return results


def finish(out_dir: str | Path, results: dict[str, ClosedLoopResult],
           config: dict[str, Any]) -> int:
    """The tracking scenarios' last step: results and report written into ``out_dir`` as a
    whole (:func:`~icndm_mpc._core.io.report_dir`: a folder of the user's is refused, a
    previous report replaced), the main table printed.

    Returns
    -------
    int
        The exit code: 0, or 2 with one line on stderr if the results cannot be written.
    """
    out = Path(out_dir)
    try:  # the folder as a whole: a full disk or a kill leaves the previous report
        with report_dir(out, "track") as stage:
            write_results(stage, results, config)
            render_report(stage)
    except (IcndmError, OSError) as exc:
        print(f"error: {one_line(exc)}", file=sys.stderr)
        return 2
    print(main_table(json.loads((out / "metrics.json").read_text())))
    print(f"report: {out / 'report.md'}")
    return 0
