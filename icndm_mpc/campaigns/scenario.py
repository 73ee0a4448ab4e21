"""Pieces shared by the closed-loop tracking scenarios (``scenarios/*_tracking.py``).

The reference profile (low speed, nominal speed with field weakening, a speed ramp, torque
steps, a reference the voltage limit makes unreachable; currents from torque commands through
the motor file's datasheet model and the reference generator), the common command-line options and
the loop that runs each controller on a fresh plant.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from icndm_mpc._core.errors import ConfigError, IcndmError
from icndm_mpc.closedloop.report import main_table, render_report, write_results
from icndm_mpc.closedloop.sim import ClosedLoopResult, SimSettings, closed_loop
from icndm_mpc.control.base import Controller
from icndm_mpc.plants.pmsm import PMSMParams, flux_linkage, steady_state_voltage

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
    "run_controllers",
    "segment_notes",
    "select_controllers",
    "select_names",
]

#: (segment, share of the duration, speed at start and end, torque commands held for equal
#: parts of the segment, how the currents are chosen). Speeds are ``(fraction, "n_nom" or
#: "n_max")`` of the motor file's speeds, torques fractions of its rated torque (the datasheet
#: model's MTPA torque at ``i_nom``). ``"generator"``: the current references of the datasheet
#: model's :class:`~icndm_mpc.control.references.ReferenceGenerator` (MTPA, field weakening
#: within 90 % of the voltage circle, MTPV) at the segment's highest speed, so they are
#: reachable on any motor; ``"no field weakening"``: its zero-speed (MTPA) currents, which a
#: table without the voltage limit would give, held at a speed where they need more voltage
#: than the inverter has (the segment meant to be unreachable). On the shipped motor the
#: torques are those of the earlier current references of each segment (rounded).
PROFILE = (
    ("low speed", 0.2, (1 / 6, "n_nom"), (1 / 6, "n_nom"), (0.25, 0.8, 0.125), "generator"),
    ("nominal speed, field weakening", 0.2, (1.0, "n_nom"), (1.0, "n_nom"), (0.5, 0.8, 0.3),
     "generator"),
    ("speed ramp", 0.2, (1 / 3, "n_nom"), (1.0, "n_nom"), (0.45,), "generator"),
    ("torque steps", 0.2, (2 / 3, "n_nom"), (2 / 3, "n_nom"), (0.5, -0.5, 0.6), "generator"),
    ("unreachable (voltage limit)", 0.2, (1.0, "n_max"), (1.0, "n_max"), (0.75, 1.0),
     "no field weakening"),
)


def profile_references(params: PMSMParams) -> Any:
    """The reference generator of :func:`reference_profile`: the datasheet (constant-
    inductance) model of ``params`` with the default margins and a coarser search grid."""
    from icndm_mpc.control.references import ReferenceGenerator
    from icndm_mpc.control.settings import ReferenceSettings
    from icndm_mpc.control.torque import analytic_flux_map
    from icndm_mpc.plants.pmsm import nominal_flux_linkage

    fmap = analytic_flux_map(params, nominal_flux_linkage, points=41)
    return ReferenceGenerator(fmap, params, ReferenceSettings(angles=721, radii=201))


def _speed(spec: tuple[float, str], params: PMSMParams) -> float:
    return float(spec[0] * getattr(params, spec[1]))


def reference_profile(
    duration: float,
    ts: float,
    params: PMSMParams,
    flux: Callable[[np.ndarray, np.ndarray, PMSMParams], tuple[Any, Any]] = flux_linkage,
    generator: Any = None,
) -> tuple[np.ndarray, np.ndarray, list[dict]]:
    """The reference currents (T, 2), electrical speed (T,) and segment table for ``duration``.

    The currents come from :data:`PROFILE`'s torque commands through ``generator`` (default
    :func:`profile_references`, the motor file's datasheet model). Each segment records
    whether its references are reachable in steady state on the plant whose flux map is
    ``flux`` (``|v_ss| <= U_dc / sqrt(3)`` with ``v_ss = R i + omega J psi(i)``; default: the
    saturating truth).

    Raises
    ------
    ConfigError
        If the duration gives fewer than 10 samples per reference.
    """
    from icndm_mpc.control.torque import rated_torque
    from icndm_mpc.plants.pmsm import nominal_flux_linkage

    n_total = int(round(duration / ts))
    n_refs = sum(len(seg[4]) for seg in PROFILE)
    if n_total < 10 * n_refs:
        raise ConfigError(
            f"duration: expected at least {10 * n_refs * ts:g} s (10 samples per reference), "
            f"got {duration:g} s"
        )
    gen = profile_references(params) if generator is None else generator
    rated = rated_torque(params, nominal_flux_linkage)
    refs, speed, segments = [], [], []
    k0 = 0
    for i, (name, share, s0, s1, torques, how) in enumerate(PROFILE):
        n0, n1 = _speed(s0, params), _speed(s1, params)
        w_ref = 0.0 if how == "no field weakening" else params.rpm_to_omega_e(max(n0, n1))
        currents = [gen.reference(t * rated, w_ref) for t in torques]
        n = n_total - k0 if i == len(PROFILE) - 1 else int(round(share * n_total))
        w = params.rpm_to_omega_e(np.linspace(n0, n1, n))
        r = np.empty((n, 2))
        for idx, ref in zip(np.array_split(np.arange(n), len(currents)), currents, strict=True):
            r[idx] = (ref.i_d, ref.i_q)
        v_ss = np.hypot(*steady_state_voltage(r[:, 0], r[:, 1], w, params, flux=flux))
        segments.append(
            {
                "name": name,
                "t0": k0 * ts,
                "t1": (k0 + n) * ts,
                "speed_rpm": [n0, n1],
                "torque_Nm": [t * rated for t in torques],
                "references_A": [[c.i_d, c.i_q] for c in currents],
                "reference_modes": [c.mode for c in currents],
                "max_steady_state_voltage_V": float(v_ss.max()),
                "reachable": bool(v_ss.max() <= params.u_max),
            }
        )
        refs.append(r)
        speed.append(w)
        k0 += n
    return np.concatenate(refs), np.concatenate(speed), segments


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
    ``ts`` and ``delay_steps`` from the motor file)."""
    from icndm_mpc.plants.pmsm import PMSMPlant, PMSMTruth

    return PMSMPlant(PMSMTruth(motor.params), ts=motor.ts, delay_steps=motor.delay_steps,
                     noise_std=sim.noise_std, offset=sim.offset, seed=int(sim.seed),
                     substeps=sim.substeps)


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
) -> dict[str, ClosedLoopResult]:
    """Run each planned controller on a fresh plant; ``NAME-noest`` labels the runs without
    the estimator. A run that ends on a :class:`~icndm_mpc._core.errors.SolverError` is kept,
    truncated, with its error (``stop_on_error`` is forced off)."""
    sim = dataclasses.replace(sim, stop_on_error=False)
    results = {}
    for name, estimator in runs:
        label = name if estimator else f"{name}-noest"
        t0 = time.perf_counter()
        ctrl = build(name, estimator)
        plant = make_plant()
        print(f"[{label}] running {len(refs)} steps", flush=True)
        try:
            results[label] = closed_loop(plant, ctrl, refs, speed, sim)
        finally:
            close = getattr(getattr(plant, "env", None), "close", None)
            if close is not None:
                close()
        print(f"[{label}] done in {time.perf_counter() - t0:.1f} s", flush=True)
    return results


def finish(out_dir: str | Path, results: dict[str, ClosedLoopResult],
           config: dict[str, Any]) -> int:
    """The tracking scenarios' last step: results and report written, the main table printed.

    Returns
    -------
    int
        The exit code: 0, or 2 with one line on stderr if the results cannot be written.
    """
    try:
        out = write_results(out_dir, results, config)
        report = render_report(out)
    except IcndmError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(main_table(json.loads((out / "metrics.json").read_text())))
    print(f"report: {report}")
    return 0
