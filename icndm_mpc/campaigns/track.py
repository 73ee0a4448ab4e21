"""The closed-loop tracking campaign: ``icndm-mpc track`` and ``scenarios/pmsm_tracking.py``.

A motor file, a selection of controllers (:mod:`icndm_mpc.campaigns.registry`), a reference
profile scaled to the motor (:func:`~icndm_mpc.campaigns.scenario.reference_profile`), a
prediction model for ``icndm-*`` and a plant: the motor's simulated truth (``truth``, the
default), gym-electric-motor (``gem``, extra ``gem``) or a user's plant by import path
(``module:NAME``, the members of :class:`~icndm_mpc.plants.protocol.Plant`). Each controller
runs on a fresh plant; the results, ``report.md``, figures and ``metrics.json`` go to the
output folder (:func:`~icndm_mpc.campaigns.scenario.finish`).

Without ``--model`` the ``icndm-*`` controllers use the shipped ICNDM, which was trained on the
shipped motor: on another motor they are refused (one line), and the default selection is the
controllers that need no trained model.
"""

from __future__ import annotations

import argparse
import importlib
import inspect
from collections.abc import Callable
from pathlib import Path
from typing import Any

from icndm_mpc._core.errors import ConfigError, IcndmError, one_line
from icndm_mpc._core.io import REPORT_MARKER, owned_dir
from icndm_mpc.campaigns.registry import CONTROLLERS, MAIN_CONTROLLERS
from icndm_mpc.campaigns.scenario import MAIN_DURATION

__all__ = [
    "DEFAULT_DURATION",
    "FAST_NOEST",
    "PLANTS",
    "SHIPPED_MODELS",
    "add_arguments",
    "default_controllers",
    "plant_factory",
    "run",
]

#: The main profile's own length (its physical speed rates), the default ``--duration``.
DEFAULT_DURATION = MAIN_DURATION
#: MPCs also run without the disturbance estimator by default: the fast ones (the NMPC on a
#: neural model costs ~15-40 ms per step); ``--noest all`` adds the neural NMPCs.
FAST_NOEST = ("icndm-rti", "nominal-nmpc", "oracle-nmpc")
#: Controllers whose model was trained on the shipped motor (another motor needs ``--model``
#: for ``icndm-*``; ``node-nmpc`` has no replacement).
SHIPPED_MODELS = ("icndm-nmpc", "icndm-rti", "icndm-rti-py", "icndm-sqp", "node-nmpc")
#: The named plants; anything else of the form ``module:NAME`` is imported.
PLANTS = ("truth", "gem")


def add_arguments(parser: argparse.ArgumentParser, default_out: str | Path | None,
                  retrain_help: str | None = None) -> argparse.ArgumentParser:
    """The options of the tracking campaign (``default_out`` ``None``: ``--out`` required)."""
    from icndm_mpc.campaigns.scenario import add_tracking_arguments

    add_tracking_arguments(parser, CONTROLLERS, FAST_NOEST, DEFAULT_DURATION, default_out,
                           retrain_help)
    parser.set_defaults(controllers=None, duration=None)
    parser.add_argument("--profile", default=None, help="reference profile file ([[segment]] "
                        "tables of speed and torque or currents, see "
                        "icndm_mpc.campaigns.profile; default profiles/main.toml); --duration "
                        "scales it (default: its own length)")
    parser.add_argument("--plant", default="truth", help="the plant: truth (the motor file's "
                        "simulated truth behind its inverter), gem (gym-electric-motor, extra "
                        "gem) or module:NAME, a plant class or factory of yours "
                        "(icndm_mpc.plants.protocol.Plant; called with motor=the Motor when it "
                        "takes a `motor` argument)")
    return parser


def default_controllers(motor: Any, model: str | None) -> tuple[str, ...]:
    """The main scenario's controllers; on another motor than the shipped one without a
    ``model``, those that need no trained model (the datasheet ones, the PI, the oracle)."""
    from icndm_mpc.plants.motor import DEFAULT_MOTOR, load_motor

    if load_motor(DEFAULT_MOTOR).params == motor.params:
        return MAIN_CONTROLLERS
    return tuple(n for n in MAIN_CONTROLLERS if n not in SHIPPED_MODELS
                 or (model is not None and n.startswith("icndm-")))


def _user_plant(spec: str, motor: Any) -> Callable[[], Any]:
    """The factory of ``module:NAME`` (called with ``motor=`` when its signature takes one)."""
    from icndm_mpc.plants.protocol import check_plant_protocol

    module, _, name = spec.partition(":")
    if not module or not name:
        raise ConfigError(f"--plant: expected one of {PLANTS} or module:NAME, got {spec!r}")
    try:
        target = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as exc:
        raise ConfigError(f"--plant {spec}: expected an importable module:NAME, got "
                          f"{type(exc).__name__}: {exc}") from None
    if not callable(target):
        raise ConfigError(f"--plant {spec}: expected a class or factory, got "
                          f"{type(target).__name__}")
    try:
        takes_motor = "motor" in inspect.signature(target).parameters
    except (TypeError, ValueError):
        takes_motor = False
    return lambda: check_plant_protocol(target(motor=motor) if takes_motor else target())


def plant_factory(spec: str, motor: Any, sim: Any) -> tuple[Callable[[], Any], str]:
    """A fresh plant per run for ``--plant spec``, and the report's words for it.

    Raises
    ------
    ConfigError
        On a spec that is neither a named plant nor an importable ``module:NAME``.
    """
    if spec == "truth":
        from icndm_mpc.campaigns.scenario import truth_plant

        kind = "saturating truth plant" if motor.saturated else \
            "simulated truth plant (constant inductances)"
        return (lambda: truth_plant(motor, sim)), kind
    if spec == "gem":
        from icndm_mpc.plants.gem import GEM_ENV_ID, GEMPlant, gem_version

        return (lambda: GEMPlant(motor.params, ts=motor.ts, delay_steps=motor.delay_steps,
                                 noise_std=sim.noise_std, offset=sim.offset, seed=sim.seed),
                f"gym-electric-motor {gem_version()} {GEM_ENV_ID}")
    return _user_plant(spec, motor), f"plant {spec}"


def _delay_words(n: int) -> str:
    """``one-step computation delay`` for 1 (the report's wording), else the count."""
    return "one-step computation delay" if n == 1 else f"{n}-step computation delay"


def _plan(args: argparse.Namespace) -> tuple[list[str], Any]:
    """The controllers and the motor, the shipped models refused on another motor."""
    from icndm_mpc.campaigns.scenario import scenario_motor, select_controllers
    from icndm_mpc.plants.motor import load_motor

    text = args.controllers
    if text is None:
        text = ",".join(default_controllers(load_motor(args.motor), args.model))
    names = select_controllers(text, CONTROLLERS)
    return names, scenario_motor(args, SHIPPED_MODELS, names)


def run(args: argparse.Namespace, before: Callable[[], None] | None = None) -> int:
    """Run the campaign of :func:`add_arguments`'s options and write its report.

    ``before`` runs after the options are checked and before the first run (the scenario's
    retraining). Returns the exit code: 0, or 2 with one line on stderr on a toolkit error.
    """
    import sys

    from icndm_mpc.campaigns.registry import build_controller, standard_model_sources
    from icndm_mpc.campaigns.scenario import (
        drive_config,
        finish,
        motor_sim_settings,
        own_references,
        planned_runs,
        reference_profile,
        run_controllers,
        segment_notes,
    )
    from icndm_mpc.plants.pmsm import flux_linkage, nominal_flux_linkage

    try:
        owned_dir(args.out, REPORT_MARKER, "track")  # a run's minutes never lost on --out
        names, motor = _plan(args)
        sim = motor_sim_settings(motor, args)
        make_plant, kind = plant_factory(args.plant, motor, sim)
        if before is not None:
            before()
        params = motor.params
        # reachability judged with the plant's own flux map where it is known
        flux = nominal_flux_linkage if args.plant == "gem" else flux_linkage
        refs, speed, segments = reference_profile(args.duration, sim.ts, params, flux=flux,
                                                  profile=args.profile)
        duration = len(refs) * sim.ts
        models = standard_model_sources(args.model)
        own, ref_notes = own_references(names, motor, args.duration, models, flux=flux,
                                        profile=args.profile)
        # GEM's inverter is ideal: no dead-time compensation there
        deadtime = args.plant != "gem"
        results = run_controllers(
            planned_runs(names, args.noest, FAST_NOEST),
            lambda name, estimator: build_controller(name, motor, estimator, known=CONTROLLERS,
                                                     models=models, deadtime=deadtime),
            make_plant, refs, speed, sim, references=own,
        )
        config = {
            "title": f"PMSM current tracking on the {kind}",
            "description": (
                f"{duration:g} s of motor time at Ts = {sim.ts:g} s "
                f"({len(refs)} steps), {_delay_words(sim.delay_steps)}, sensor noise std "
                f"{args.noise:g} A, seed {args.seed}. `NAME-noest`: the same MPC without the "
                "offset-free disturbance estimator."
            ),
            "duration_s": duration,
            **({} if args.profile is None else {"profile": str(args.profile)}),
            "sim": sim.to_dict(),
            "motor": params.to_dict(),
            **({} if motor.name == "default" else {"motor_file": motor.to_dict()}),
            **({} if args.model is None else {"icndm_model": str(args.model)}),
            **({} if args.plant == "truth" else {"plant": args.plant}),
            "segments": segments,
            **drive_config(params, own),
            "notes": segment_notes(segments, params.u_max) + ref_notes,
        }
    except (IcndmError, OSError) as exc:
        print(f"error: {one_line(exc)}", file=sys.stderr)
        return 2
    return finish(args.out, results, config)
