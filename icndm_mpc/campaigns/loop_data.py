"""Closed-loop calibration data: the controllers' own transients along the limits.

The open-loop calibration set (the PI excitation, :func:`~icndm_mpc.plants.pmsm.excite`) is
mostly quasi-steady: its voltages stay near steady state. An MPC at its limits visits other
states: voltage steps along the current and voltage limits, reversals, field weakening. This
module records those: ``runs`` closed loops of one controller on the truth plant, each at a
speed held by the dynamometer (uniform in ``[0, 0.95 n_max]``), its references piecewise
constant for 20-80 samples, 60 % on the limit circle ``|i*| = i_max`` at an angle uniform in
0-160 degrees from +q towards -d (reversals and 90 degree steps among them), the others
uniform in the half disc ``i_d <= 0``; one-step delay, the controller's calibrated tube on
(``current_tightening``), no noise, the plant behind the inverter of the model's own training
data (:func:`~icndm_mpc.campaigns.registry.model_inverter`: the one its open-loop calibration
set was simulated behind; an ideal one for data that acted as commanded).

What is recorded is what the model predicts from: the true currents and the voltage that
acted during each sample (``v_applied``: the one-step delay's command) with the speed, as a
:class:`~icndm_mpc.data.Dataset` that ``icndm-mpc calibrate --closed-loop`` reads.

Command line::

    python -m icndm_mpc.campaigns.loop_data --model models/pmsm_icndm --controller icndm-rti-py \\
        --runs 400 --seed 100 --out out/pmsm_loop_rti_py.npz
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from icndm_mpc._core.errors import ConfigError
from icndm_mpc._core.validate import check_int
from icndm_mpc.control.calibration import LOOP_KIND

__all__ = ["GENERATOR_KIND", "STEPS", "loop_references", "simulate_loop", "main"]

#: The generator record's ``kind`` (what ``calibrate --closed-loop`` accepts).
GENERATOR_KIND = LOOP_KIND
#: Samples per run.
STEPS = 400
_ON_LIMIT = 0.6


def loop_references(rng: np.random.Generator, n_steps: int, i_max: float) -> np.ndarray:
    """One run's references (``n_steps``, 2) in A (module docstring)."""
    refs = np.zeros((n_steps, 2))
    k = 0
    while k < n_steps:
        hold = int(rng.integers(20, 80))
        if rng.random() < _ON_LIMIT:
            a, mag = np.radians(rng.uniform(0.0, 160.0)), i_max
        else:
            a, mag = np.radians(rng.uniform(0.0, 180.0)), i_max * np.sqrt(rng.random())
        refs[k:k + hold] = (-mag * np.sin(a), mag * np.cos(a))
        k += hold
    return refs


def simulate_loop(model_dir: str | Path, controller: str, runs: int, seed: int, *,
                  steps: int = STEPS, params: Any = None, progress: bool = True,
                  motor_file: str | None = None, ts: float = 1e-4) -> Any:
    """The closed-loop dataset (module docstring) of ``controller`` (a registry name:
    ``icndm-nmpc``, ``icndm-rti-py``, ``icndm-rti``, ...) on the model in ``model_dir``, the
    plant and limits those of ``params`` (:class:`~icndm_mpc.plants.pmsm.PMSMParams`, default
    the default motor's; ``motor_file``: the file they came from, recorded for the
    regenerating command; ``ts`` the sample time, s).

    Raises
    ------
    ConfigError
        On bad counts, an unknown controller, or a run that ends in a solver error.
    """
    from icndm_mpc.campaigns.registry import build_controller, model_inverter, shipped_model
    from icndm_mpc.campaigns.stress import settings_dir
    from icndm_mpc.closedloop.sim import SimSettings, build_plant, closed_loop
    from icndm_mpc.data import Dataset
    from icndm_mpc.data.simulate import system_meta
    from icndm_mpc.plants.pmsm import PMSMParams, PMSMTruth

    runs, steps = check_int(runs, "runs", 1), check_int(steps, "steps", 30)
    seed = check_int(seed, "seed", 0)
    p = params or PMSMParams()
    rng = np.random.default_rng(seed)
    with tempfile.TemporaryDirectory(prefix="loop-data-") as tmp:
        on = {"current_tightening": True}
        folder = settings_dir({"nmpc.toml": on, "rti.toml": on}, Path(tmp))
        ctrl = build_controller(controller, p, models={"icndm": lambda _: shipped_model(
            model_dir)}, settings_dir=folder, deadtime=False)
    # the model's data plant: a model trained behind an inverter learned it (no feed-forward),
    # one trained on commands that acted is calibrated where they act
    inverter = model_inverter(model_dir)
    plant = PMSMTruth(p, inverter=inverter)
    xs, us, t0 = [], [], time.perf_counter()
    for r in range(runs):
        w = p.rpm_to_omega_e(rng.uniform(0.0, 0.95 * p.n_max))
        refs = loop_references(rng, steps, p.i_max)
        sim = SimSettings(ts=ts, delay_steps=1, seed=seed + r, stop_on_error=False,
                          progress=False)
        ctrl.reset()
        res = closed_loop(build_plant(plant, sim, inverter=inverter), ctrl, refs,
                          np.full(steps, w), sim)
        if res.error is not None:
            raise ConfigError(f"loop data: run {r} of {controller} ended in {res.error}")
        xs.append(res.i_true)
        us.append(np.column_stack([res.v_applied, res.omega_e]))
        if progress and (r + 1) % max(1, runs // 10) == 0:
            print(f"[loop data] {controller}: {r + 1}/{runs} runs "
                  f"({time.perf_counter() - t0:.0f} s)", flush=True)
    meta = {**system_meta(plant, plant.name, seed),
            "generator": {"kind": GENERATOR_KIND, "truth": True, "controller": controller,
                          "runs": runs, "steps": steps, "model": str(model_dir),
                          "current_tightening": True, "delay_steps": 1,
                          **({"motor": str(motor_file)} if motor_file else {}),
                          # recorded where it acts, as the excitation records it
                          **({"inverter": inverter.to_dict()} if inverter is not None
                             and inverter.enabled else {})}}
    return Dataset(np.stack(xs), np.stack(us), ts, meta)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m icndm_mpc.campaigns.loop_data`` (module docstring): errors in one line,
    exit 2."""
    from icndm_mpc._core.errors import OneLineParser, run_reporting

    prog = "python -m icndm_mpc.campaigns.loop_data"
    p = OneLineParser(prog=prog, description=__doc__.split("\n")[0])
    p.add_argument("--model", required=True, help="model folder (the controllers' model)")
    p.add_argument("--controller", required=True, help="registry name (icndm-rti-py, ...)")
    p.add_argument("--runs", type=int, default=100, help="closed-loop runs")
    p.add_argument("--steps", type=int, default=STEPS, help="samples per run")
    p.add_argument("--seed", type=int, default=0, help="seed of speeds and references")
    p.add_argument("--motor", default=None, help="motor file of the plant and the "
                   "controllers' limits (default: the default motor)")
    p.add_argument("--out", required=True, help="dataset to write (.npz + .json)")
    p.add_argument("--quiet", action="store_true", help="no progress")

    def run(args: argparse.Namespace) -> int:
        from icndm_mpc._core.io import check_writable
        from icndm_mpc.data import save_dataset

        check_writable(args.out)
        params, ts = None, 1e-4
        if args.motor is not None:
            from icndm_mpc.plants.motor import load_motor

            motor = load_motor(args.motor)
            params, ts = motor.params, motor.ts
        ds = simulate_loop(args.model, args.controller, args.runs, args.seed,
                           steps=args.steps, params=params, progress=not args.quiet,
                           motor_file=args.motor, ts=ts)
        print(f"wrote {save_dataset(ds, args.out)}: {args.runs} closed-loop runs of "
              f"{args.controller} x {args.steps} samples")
        return 0

    return run_reporting(prog, run, p.parse_args(argv))


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
