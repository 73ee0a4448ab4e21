"""PMSM current tracking on gym-electric-motor (an independent plant): ICNDM-NMPC against the PI.

The plant is gym-electric-motor's ``Cont-CC-PMSM-v0`` (:class:`icndm_mpc.plants.gem.GEMPlant`:
GEM's constant-inductance PMSM with our default parameters, its B6 bridge and ODE solver,
speed held per sample, one-step computation delay added by the adapter). With ``--retrain``
the scenario first

1. simulates training data on GEM (``icndm_mpc.plants.gem.gem_excite``, 16 trajectories of
   3000 samples, written to ``out/gem.npz``),
2. trains an ICNDM with ``models/gem_icndm/train.toml`` (the PMSM settings scaled down),
3. certifies it (in training, recorded in ``card.json``), evaluates 500-step rollouts on the
   test split and exports it to ``models/gem_icndm/export.casadi``,

and then runs, on GEM, the reference profile of ``scenarios/pmsm_tracking.py`` (low speed,
nominal speed with field weakening, a speed ramp, torque steps, a reference the voltage limit
makes unreachable) with

- ``icndm-nmpc``: NMPC on the exported ICNDM (``models/gem_icndm/export.casadi``),
- ``nominal-nmpc``: NMPC on the constant-inductance model, which is GEM's own motor model (an
  exact-model reference here, not a baseline with model error),
- ``pi``: PI with decoupling and anti-windup,
- opt-in (``--controllers``): ``icndm-rti`` and ``nominal-rti`` (the compiled real-time
  iteration on the same models) and ``icndm-sqp`` (the converged SQP on it),

the fast MPCs also as ``NAME-noest`` (without the offset-free disturbance estimator; ``--noest
all`` adds the ICNDM NMPC), as in ``scenarios/pmsm_tracking.py``. Controller
settings come from ``controllers/*.toml``. Writes ``report.md``, figures and ``metrics.json``
(the schema of ``reports/pmsm_tracking/``) to ``reports/gem_tracking/`` (or ``--out``).

Usage: ``python scenarios/gem_tracking.py [--retrain] [--duration S] [--out DIR]
[--controllers a,b] [--noise STD] [--seed S] [--noest fast|all|none] [--quiet] [--motor FILE]
[--model PATH]``. ``--motor`` runs GEM, the nominal model and the PI for another motor (limits,
sample time, delay, reference profile scaled to it); ``--model`` is that motor's ICNDM (an
exported ``.casadi`` file or a checkpoint folder), see ``docs/your_motor.md``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

from icndm_mpc._core.errors import ConfigError, IcndmError  # noqa: E402
from icndm_mpc._core.io import write_json  # noqa: E402
from icndm_mpc._core.resources import RESOURCES  # noqa: E402
from icndm_mpc.campaigns.registry import build_controller as registry_build  # noqa: E402
from icndm_mpc.campaigns.registry import user_model  # noqa: E402
from icndm_mpc.campaigns.scenario import (  # noqa: E402
    add_tracking_arguments,
    finish,
    motor_sim_settings,
    planned_runs,
    run_controllers,
    scenario_motor,
    segment_notes,
    select_controllers,
)
from icndm_mpc.campaigns.scenario import reference_profile as tracking_profile  # noqa: E402
from icndm_mpc.control.base import Controller  # noqa: E402
from icndm_mpc.export import load_prediction_model, to_casadi  # noqa: E402
from icndm_mpc.plants.pmsm import PMSMNominal, PMSMParams, nominal_flux_linkage  # noqa: E402

__all__ = ["CONTROLLERS", "reference_profile", "build_controller", "retrain", "main"]

#: The controllers this scenario offers: the NMPCs and the PI (the default run,
#: :data:`DEFAULT_CONTROLLERS`), and the real-time path on the same models: the compiled RTI
#: (``icndm-rti``, ``nominal-rti``, ``controllers/rti.toml``) and the converged SQP on it
#: (``icndm-sqp``, ``controllers/sqp.toml``).
CONTROLLERS = ("icndm-nmpc", "nominal-nmpc", "pi", "icndm-rti", "icndm-sqp", "nominal-rti")
DEFAULT_CONTROLLERS = ("icndm-nmpc", "nominal-nmpc", "pi")
#: Controllers on the shipped GEM ICNDM (another motor needs ``--model``).
SHIPPED_MODELS = ("icndm-nmpc", "icndm-rti", "icndm-sqp")
MODEL_DIR = RESOURCES / "models" / "gem_icndm"
TRAIN_CONFIG = MODEL_DIR / "train.toml"
EXPORTED = MODEL_DIR / "export.casadi"  # card beside it: export.json
DATA = ROOT / "out" / "gem.npz"
CONTROLLER_FILES = RESOURCES / "controllers"
DEFAULT_DURATION = 0.1
#: MPCs also run without the disturbance estimator by default: the fast ones (the NMPC on the
#: neural model costs far more per step); ``--noest all`` adds the ICNDM NMPC.
FAST_NOEST = ("nominal-nmpc",)
#: Training data: trajectories, samples each, seed; evaluation horizon (samples).
DATA_SPEC = {"trajectories": 16, "steps": 3000, "seed": 0}
EVAL_HORIZON = 500

def reference_profile(
    duration: float, ts: float, params: PMSMParams
) -> tuple[np.ndarray, np.ndarray, list[dict]]:
    """The profile of ``scenarios/pmsm_tracking.py``, its reachability judged with GEM's model
    (the constant-inductance flux ``psi = (L_d i_d + psi_p, L_q i_q)``)."""
    return tracking_profile(duration, ts, params, flux=nominal_flux_linkage)


def _exported_icndm(params: PMSMParams) -> Any:
    """The exported GEM ICNDM (model source of ``icndm-nmpc``)."""
    if not EXPORTED.is_file():
        raise ConfigError(f"{EXPORTED}: expected the exported GEM ICNDM, found none; run "
                          "python scenarios/gem_tracking.py --retrain")
    return load_prediction_model(EXPORTED)


#: Model sources by prefix: the GEM ICNDM and GEM's own constant-inductance model.
MODEL_SOURCES = {"icndm": _exported_icndm,
                 "nominal": lambda params: to_casadi(PMSMNominal(params))}


def model_sources(model: str | Path | None = None) -> dict[str, Any]:
    """:data:`MODEL_SOURCES`, with ``model`` (``--model``: an exported file or a checkpoint
    folder) as the ICNDM of ``icndm-nmpc`` when given."""
    if model is None:
        return MODEL_SOURCES
    return {**MODEL_SOURCES, "icndm": lambda params: user_model(model)}


def build_controller(name: str, params: Any, estimator: bool = True,
                     model: str | Path | None = None) -> Controller:
    """A controller of :data:`CONTROLLERS` with the settings in ``controllers/*.toml``;
    ``params`` is a ``PMSMParams`` or a :class:`~icndm_mpc.plants.motor.Motor` (its ``ts`` and
    ``delay_steps`` then replace the settings files')."""
    return registry_build(name, params, estimator, known=CONTROLLERS,
                          models=model_sources(model), settings_dir=CONTROLLER_FILES,
                          deadtime=False)  # GEM's inverter is ideal


def retrain(progress: bool = True) -> dict:
    """Simulate GEM data, train, certify, evaluate and export the ICNDM into ``models/gem_icndm``.

    Returns
    -------
    dict
        The model card (also written to ``models/gem_icndm/card.json``).
    """
    import torch

    from icndm_mpc.data import load_dataset, save_dataset, simulate_dataset, split
    from icndm_mpc.export import export_checkpoint
    from icndm_mpc.plants.gem import GEM_ENV_ID, gem_version
    from icndm_mpc.training import build_model, evaluate, fit, load_train_config

    torch.set_num_threads(1)
    spec = DATA_SPEC
    t0 = time.perf_counter()
    ds = simulate_dataset("gem", spec["trajectories"], spec["steps"], seed=spec["seed"])
    save_dataset(ds, DATA)
    t_data = time.perf_counter() - t0
    print(f"[data] {DATA}: {ds.n_trajectories} x {ds.n_steps} samples in {t_data:.0f} s",
          flush=True)
    ds = load_dataset(DATA)
    cfg, hparams = load_train_config(TRAIN_CONFIG)
    train, val, test = split(ds, seed=0)
    rel = lambda p: p.relative_to(ROOT).as_posix()  # noqa: E731
    command = (f"icndm-mpc train {rel(DATA)} --model icndm --out {rel(MODEL_DIR)} "
               f"--config {rel(TRAIN_CONFIG)}")
    model = build_model("icndm", train, seed=cfg.seed, **hparams)
    res = fit(model, train, val, cfg, MODEL_DIR, command=command, progress=progress)
    print(f"[train] best epoch {res.best_epoch}, validation MSE {res.best_val_mse:.4g} "
          f"(initial {res.initial_val_mse:.4g}), {res.seconds:.0f} s", flush=True)
    if res.certificate is not None:
        print(res.certificate.summary(), flush=True)
    ev = evaluate(res.model.double(), test, min(EVAL_HORIZON, test.n_steps))
    print(f"[evaluate] test {ev['horizon']}-step RMSE {ev['rmse_h']} A "
          f"({[f'{100 * r:.3g} %' for r in ev['rmse_h_rel_range']]} of the range)", flush=True)
    _, path, _ = export_checkpoint(MODEL_DIR, EXPORTED, ts=ds.ts)
    print(f"[export] {path}", flush=True)
    for name in ("last.pt", "last.json"):  # resume state: not shipped
        (MODEL_DIR / name).unlink(missing_ok=True)
    card_path = MODEL_DIR / "card.json"
    card = json.loads(card_path.read_text())
    card.update(
        plant=f"gym-electric-motor {gem_version()} {GEM_ENV_ID} (icndm_mpc.plants.gem)",
        data={**spec, "file": rel(DATA), "ts": ds.ts, "seconds": t_data,
              "generator": ds.meta.get("generator")},
        evaluation_test=ev,
        exported=rel(EXPORTED),
        regenerate=[
            f"icndm-mpc simulate gem --trajectories {spec['trajectories']} --steps "
            f"{spec['steps']} --seed {spec['seed']} --out {rel(DATA)}",
            command,
            f"icndm-mpc evaluate {rel(MODEL_DIR)} {rel(DATA)} --horizon {EVAL_HORIZON} "
            "--split test",
            f"icndm-mpc certify {rel(MODEL_DIR)} --samples {cfg.cert_samples} --pairs "
            f"{cfg.cert_pairs} --horizon {cfg.cert_horizon}",
            f"icndm-mpc export {rel(MODEL_DIR)} --ts {ds.ts:g} --out {rel(EXPORTED)}",
        ],
        regenerate_all="python scenarios/gem_tracking.py --retrain",
    )
    write_json(card_path, card)
    return card


def _delay_words(n: int) -> str:
    """``one-step computation delay`` for 1 (the report's wording), else the count."""
    return "one-step computation delay" if n == 1 else f"{n}-step computation delay"


def _model_card(model: str | None) -> dict:
    """The card of the ICNDM in use: ``models/gem_icndm/card.json``, or for ``--model`` the
    checkpoint folder's ``card.json`` (an exported file: the checkpoint its card names)."""
    if model is None:
        return json.loads((MODEL_DIR / "card.json").read_text())
    path = Path(model)
    if path.is_file():
        export_card = json.loads(path.with_suffix(".json").read_text()) \
            if path.with_suffix(".json").is_file() else {}
        folder = (export_card.get("card") or export_card).get("checkpoint")
        path = Path(folder) if folder else path.parent
    card = path / "card.json"
    return json.loads(card.read_text()) if card.is_file() else {}


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_tracking_arguments(p, CONTROLLERS, FAST_NOEST, DEFAULT_DURATION,
                           ROOT / "reports" / "gem_tracking",
                           "simulate GEM data, train, certify and export the ICNDM first")
    p.set_defaults(controllers=",".join(DEFAULT_CONTROLLERS))
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        from icndm_mpc.plants.gem import GEM_ENV_ID, GEMPlant, gem_version

        names = select_controllers(args.controllers, CONTROLLERS)
        motor = scenario_motor(args, SHIPPED_MODELS, names)
        if args.retrain:
            if motor.name != "default" or args.model is not None:
                raise ConfigError("--retrain: expected the shipped motor and no --model (it "
                                  "regenerates models/gem_icndm); for your motor follow "
                                  "docs/your_motor.md")
            retrain(progress=not args.quiet)
        params = motor.params
        sim = motor_sim_settings(motor, args, stop_on_error=False)
        refs, speed, segments = reference_profile(args.duration, sim.ts, params)
        results = run_controllers(
            planned_runs(names, args.noest, FAST_NOEST),
            lambda name, estimator: build_controller(name, motor, estimator, args.model),
            lambda: GEMPlant(params, ts=motor.ts, delay_steps=motor.delay_steps,
                             noise_std=sim.noise_std, offset=sim.offset, seed=sim.seed),
            refs, speed, sim,
        )
        card = _model_card(args.model) if set(names) & set(SHIPPED_MODELS) else {}
        cert = card.get("certificate") or {}
        config = {
            "title": "PMSM current tracking on gym-electric-motor (independent plant)",
            "description": (
                f"Plant: gym-electric-motor {gem_version()} `{GEM_ENV_ID}` through "
                "`icndm_mpc.plants.gem.GEMPlant` (GEM's constant-inductance PMSM with the "
                f"{'default parameters' if motor.name == 'default' else 'motor ' + motor.name}, "
                "B6 bridge with zero-sequence injection, dopri5; speed held "
                f"per sample). {args.duration:g} s of motor time at Ts = {sim.ts:g} s "
                f"({len(refs)} steps), {_delay_words(sim.delay_steps)}, sensor noise std "
                f"{args.noise:g} A, seed {args.seed}. `NAME-noest`: the same MPC without the "
                "offset-free disturbance estimator. `nominal-nmpc` predicts with GEM's own "
                "motor model (exact-model reference)."
            ),
            "duration_s": args.duration,
            "sim": sim.to_dict(),
            "motor": params.to_dict(),
            **({} if motor.name == "default" else {"motor_file": motor.to_dict()}),
            "plant": {"package": "gym-electric-motor", "version": gem_version(),
                      "env_id": GEM_ENV_ID, "adapter": "icndm_mpc.plants.gem.GEMPlant"},
            "model": {"dir": str(args.model or "models/gem_icndm"),
                      "best_epoch": card.get("best_epoch"),
                      "certificate_passed": cert.get("passed"),
                      "violation_fraction": cert.get("violation_fraction"),
                      "evaluation_test": card.get("evaluation_test")} if card else None,
            "segments": segments,
            "notes": segment_notes(segments, params.u_max),
        }
        if card:
            ev = card.get("evaluation_test") or {}
            rmse = " / ".join(f"{r:.0f} A ({100 * q:.0f} % of the range)" for r, q in
                              zip(ev.get("rmse_h", []), ev.get("rmse_h_rel_range", []),
                                  strict=True))
            config["notes"].append(
                f"ICNDM ({args.model or 'models/gem_icndm'}, epoch {card.get('best_epoch')}): "
                "contraction "
                f"certificate {'PASSED' if cert.get('passed') else 'FAILED'} at beta = "
                f"{cert.get('beta')} 1/s (violation fraction {cert.get('violation_fraction')}); "
                f"test {ev.get('horizon')}-step rollout RMSE i_d / i_q {rmse}")
        for label, res in results.items():
            over = np.hypot(*res.i_true.T) > params.i_max + 1e-6
            if over.any():
                config["notes"].append(
                    f"{label}: true current above i_max = {params.i_max:.0f} A at {int(over.sum())}"
                    f" of {res.n_steps + 1} samples (max {np.hypot(*res.i_true.T).max():.0f} A, "
                    f"first at t = {1e3 * res.t[int(np.argmax(over))]:.1f} ms)")
    except IcndmError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return finish(args.out, results, config)


if __name__ == "__main__":
    sys.exit(main())
