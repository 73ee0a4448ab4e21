"""The ``icndm-mpc`` command line.

Each sub-command is a pair ``_add_NAME(subparsers)`` / ``_run_NAME(args) -> int`` registered in
:data:`COMMANDS`. Errors of the toolkit (:class:`~icndm_mpc._core.errors.IcndmError`), OS
errors (read-only, full, missing paths) and bad arguments end with exit code 2 and a one-line
message, never a traceback (:func:`~icndm_mpc._core.errors.run_reporting`).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from typing import Any

from icndm_mpc._core.errors import ConfigError, IcndmError, run_reporting

__all__ = ["main", "build_parser"]


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, exit 2, as for toolkit errors
        self.exit(2, f"{self.prog}: error: {message}\n")


def _add_simulate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("simulate", help="simulate a true plant and write a dataset (.npz + .json)")
    p.add_argument("system", help="plant name (see `icndm-mpc simulate --list`)", nargs="?")
    p.add_argument("--trajectories", type=int, default=8, help="number of trajectories")
    p.add_argument("--steps", type=int, default=1000, help="samples per trajectory")
    p.add_argument("--seed", type=int, default=0, help="random seed")
    p.add_argument("--ts", type=float, default=None,
                   help="sample time in s (default: the motor file's, else the plant's)")
    p.add_argument("--motor", default=None, help="motor file (motors/*.toml) of a PMSM plant "
                   f"({', '.join(_MOTOR_SYSTEMS)}); default: the plant's own parameters")
    p.add_argument("--inverter", choices=("motor", "ideal"), default="motor",
                   help="pmsm: the truth behind the motor file's (or the default) inverter, or "
                        "behind an ideal one (the command acts; the shipped models' data)")
    p.add_argument("--reach", choices=("rated", "earlier"), default="rated",
                   help="pmsm, pmsm_nominal: references up to i_max and speeds at n_max, or "
                        "the earlier reach the shipped models' data were simulated with")
    p.add_argument("--out", help="output file (.npz; metadata goes to the .json beside it)")
    p.add_argument("--csv", default=None, help="also (or only) write the trajectories as one "
                   "measurement CSV (columns traj, t, states, inputs), as a test bench would")
    p.add_argument("--list", action="store_true", help="list the plants and exit")


#: Upper bounds of ``simulate``'s sizes (checked before any work: the largest is a few GiB).
SIMULATE_BOUNDS = {"trajectories": 10_000, "steps": 1_000_000, "samples": 50_000_000}

#: The plants a motor file describes.
_MOTOR_SYSTEMS = ("pmsm", "pmsm_nominal", "gem")


def _run_simulate(args: argparse.Namespace) -> int:
    from icndm_mpc.data import Dataset, save_dataset, simulate_dataset
    from icndm_mpc.plants import SYSTEM_NAMES

    if args.list:
        print("\n".join(SYSTEM_NAMES))
        return 0
    if args.system is None or (args.out is None and args.csv is None):
        raise _UsageError("simulate needs SYSTEM and --out FILE.npz (or --csv FILE.csv)")
    for name in ("trajectories", "steps"):  # (the lower bounds: simulate_dataset's)
        if getattr(args, name) > SIMULATE_BOUNDS[name]:
            raise _UsageError(f"--{name}: expected at most {SIMULATE_BOUNDS[name]:,}, got "
                              f"{getattr(args, name):,}")
    if args.trajectories * args.steps > SIMULATE_BOUNDS["samples"]:
        raise _UsageError(f"--trajectories x --steps: expected at most "
                          f"{SIMULATE_BOUNDS['samples']:,} samples, got "
                          f"{args.trajectories * args.steps:,}")
    ts, params, extra = args.ts, {}, {}
    if args.motor is not None:
        from icndm_mpc.plants.motor import load_motor

        if args.system not in _MOTOR_SYSTEMS:
            raise _UsageError(f"--motor: expected a PMSM plant {list(_MOTOR_SYSTEMS)}, got "
                              f"{args.system!r}")
        motor = load_motor(args.motor)
        ts = motor.ts if ts is None else ts
        params, extra = {"params": motor.params}, {"motor": motor.to_dict()}
        if args.system == "pmsm":  # the truth behind the motor file's inverter
            params["inverter"] = motor.inverter
    if args.inverter == "ideal":
        if args.system != "pmsm":
            raise _UsageError(f"--inverter ideal: expected the plant pmsm (the others have "
                              f"no inverter), got {args.system!r}")
        params["inverter"] = None
    if args.reach != "rated":
        if args.system not in ("pmsm", "pmsm_nominal"):
            raise _UsageError(f"--reach {args.reach}: expected the plant pmsm or pmsm_nominal, "
                              f"got {args.system!r}")
        params["reach"] = args.reach
    ds = simulate_dataset(args.system, args.trajectories, args.steps, seed=args.seed, ts=ts,
                          **params)
    if extra:
        ds = Dataset(ds.x, ds.u, ds.ts, {**ds.meta, **extra})
    what = (f"{ds.n_trajectories} trajectories x {ds.n_steps} steps, states "
            f"{ds.meta['state_names']}, inputs {ds.meta['input_names']}, ts={ds.ts:g} s")
    if args.out is not None:
        print(f"wrote {save_dataset(ds, args.out)}: {what}")
    if args.csv is not None:
        from icndm_mpc.data.measurements import write_csv

        print(f"wrote {write_csv(ds, args.csv)}: {what} (measurement CSV: one row per sample, "
              "trajectory column 'traj', time column 't')")
    return 0


def _names(text: str, what: str, allow_none: bool = False) -> tuple[str, ...]:
    """Comma-separated column names (``none``: an empty tuple where ``allow_none``)."""
    if allow_none and text.strip().lower() == "none":
        return ()
    names = tuple(c.strip() for c in text.split(","))
    if not all(names):
        raise _UsageError(f"--{what}: expected comma-separated column names"
                          f"{' or none' if allow_none else ''}, got {text!r}")
    return names


def _add_import(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("import", help="measured CSV / column .npz files into a dataset, checked "
                       "(jitter, gaps, NaN, clipping, unit ranges, length)")
    p.add_argument("files", nargs="+", help="measurement files (.csv or column .npz)")
    p.add_argument("--ts", type=float, default=None,
                   help="sample time in s (default: the motor file's; one of them is needed)")
    p.add_argument("--states", required=True, help="state columns, comma-separated (i_d,i_q)")
    p.add_argument("--inputs", required=True,
                   help="input columns in model order, comma-separated (v_d,v_q,omega_e)")
    p.add_argument("--exogenous", required=True, help="the trailing inputs that are measured, "
                   "not decided (omega_e), or `none`; no default: a wrong guess fails only later "
                   "in the controller")
    p.add_argument("--trajectory-column", default=None,
                   help="column numbering the trajectories in a file (default: one per file)")
    p.add_argument("--time-column", default="t", help="time column in s, checked when present")
    p.add_argument("--min-steps", type=int, default=10, help="fewest samples per trajectory")
    p.add_argument("--motor", default=None, help="motor file: unit-range checks of the PMSM "
                   "columns, and the motor in the metadata (rated domain, controllers)")
    p.add_argument("--out", required=True, help="dataset to write (.npz + .json)")


def _run_import(args: argparse.Namespace) -> int:
    from icndm_mpc.data import save_dataset
    from icndm_mpc.data.measurements import ImportSettings, import_for_motor

    motor = None
    if args.motor is not None:
        from icndm_mpc.plants.motor import load_motor

        motor = load_motor(args.motor)
    ts = args.ts if args.ts is not None else (motor.ts if motor is not None else None)
    if ts is None:
        raise _UsageError("import needs --ts SECONDS (or --motor FILE, whose ts is used)")
    settings = ImportSettings(
        ts=ts, states=_names(args.states, "states"), inputs=_names(args.inputs, "inputs"),
        exogenous=_names(args.exogenous, "exogenous", allow_none=True),
        trajectory_column=args.trajectory_column, time_column=args.time_column,
        min_steps=args.min_steps)
    ds, report = import_for_motor(args.files, settings, motor)
    path = save_dataset(ds, args.out)
    print(f"wrote {path}: {report.summary()}")
    print(f"{len(report.warnings)} warning(s); states {list(settings.states)}, inputs "
          f"{list(settings.inputs)}, exogenous {list(settings.exogenous)}, ts={ds.ts:g} s"
          + (f", motor {motor.name}" if motor is not None else ""))
    return 0


def _add_bench(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="run a benchmark grid (system x model x seed) and report")
    p.add_argument("suite", choices=["paper"], help="the grid: `paper` (the seed paper's)")
    p.add_argument("--quick", action="store_true", help="the 10-minute configuration")
    p.add_argument("--scheduler", default=None, help="Dask scheduler tcp://HOST:PORT (default: "
                   "a local process pool)")
    p.add_argument("--workers", type=int, default=2, help="local worker processes")
    p.add_argument("--out", required=True, help="report folder (cells cached in OUT/cells)")


def _run_bench(args: argparse.Namespace) -> int:
    from icndm_mpc.campaigns.bench import run_paper

    path = run_paper(args.out, quick=args.quick, scheduler=args.scheduler, n_workers=args.workers)
    print(f"wrote {path}")
    return 0


def _add_report(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("report", help="render a closed-loop report again from saved results")
    p.add_argument("result_dir", help="folder with config.json and results/ (a scenario's --out)")


def _run_report(args: argparse.Namespace) -> int:
    from icndm_mpc.closedloop.report import render_report

    path = render_report(args.result_dir)
    print(f"wrote {path}")
    return 0


def _add_export(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="export a trained model to CasADi (discrete step F(x, u))")
    p.add_argument("model_dir", help="checkpoint folder (models/NAME)")
    p.add_argument("--ts", type=float, required=True, help="sample time in s")
    p.add_argument("--substeps", type=int, default=1, help="RK4 steps per sample")
    p.add_argument("--out", required=True, help="output file (.casadi; card in the .json beside)")
    p.add_argument("--c-code", default=None, help="folder for generated and compiled C of F, FJ")


def _run_export(args: argparse.Namespace) -> int:
    from icndm_mpc.export import export_checkpoint

    pm, path, code = export_checkpoint(
        args.model_dir, args.out, args.ts, args.substeps, c_code=args.c_code
    )
    print(
        f"wrote {path} (+ {path.with_suffix('.json').name}): F(x, u), x={list(pm.state_names)}, "
        f"u={list(pm.input_names)}, ts={args.ts:g} s, substeps={args.substeps}"
    )
    if code is not None:
        print(f"wrote {code.library} ({'compiled' if code.compiled else 'cached'})")
    return 0


def _add_train(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="train a dynamics model on a dataset (writes a model folder)")
    p.add_argument("data", help="dataset (.npz), split by trajectory into train/val(/test)")
    p.add_argument("--model", default="icndm", help="model type (see icndm_mpc.nn.MODEL_TYPES)")
    p.add_argument("--out", required=True, help="model folder to write (models/NAME)")
    p.add_argument("--config", default=None, help="training config (.toml or .json)")
    p.add_argument("--epochs", type=int, default=None, help="override the config's epochs")
    p.add_argument("--seed", type=int, default=None, help="override the config's seed")
    p.add_argument("--split", default=None, help="trajectory fractions train,val,test (default "
                   "0.7,0.15,0.15), or train,val with --test (default 0.85,0.15)")
    p.add_argument("--split-seed", type=int, default=0, help="seed of the trajectory split")
    p.add_argument("--test", default=None, help="a separate test dataset (.npz): DATA is split "
                   "into train,val only; the test set is evaluated after training, recorded in "
                   "the card and used by `evaluate MODEL --split test`")
    p.add_argument("--resume", action="store_true", help="continue the killed run of --out "
                   "(OUT.unfinished; same config and dataset, checked)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def _fractions(text: str | None, n: int) -> tuple[float, ...]:
    """``--split`` as ``n`` numbers (default: 0.7,0.15,0.15 or 0.85,0.15)."""
    if text is None:
        return (0.7, 0.15, 0.15) if n == 3 else (0.85, 0.15)
    try:
        fr = tuple(float(f) for f in text.split(","))
    except ValueError:
        raise _UsageError(f"--split: expected {n} comma-separated numbers, got {text!r}") from None
    if len(fr) != n:
        what = "train,val (the test set is --test)" if n == 2 else "train,val,test"
        raise _UsageError(f"--split: expected {n} numbers {what}, got {len(fr)}: {text!r}")
    return fr


def _check_compatible(test: Any, train: Any, where: str) -> None:
    """The test set has the names and sample time of the training data; else ConfigError."""
    from icndm_mpc._core.errors import ConfigError

    for key in ("state_names", "input_names", "exogenous_inputs"):
        if list(test.meta.get(key, [])) != list(train.meta.get(key, [])):
            raise ConfigError(f"{where}: expected {key} {train.meta.get(key)} (as the training "
                              f"data), got {test.meta.get(key)}")
    if test.ts != train.ts:
        raise ConfigError(f"{where}: expected ts = {train.ts:g} s (as the training data), got "
                          f"{test.ts:g} s")


def _train_command(args: argparse.Namespace) -> str:
    """The command line recorded in the card."""
    command = f"icndm-mpc train {args.data} --model {args.model} --out {args.out}"
    for flag, value in (("--config", args.config), ("--epochs", args.epochs),
                        ("--seed", args.seed), ("--split", args.split),
                        ("--split-seed", args.split_seed or None), ("--test", args.test)):
        if value is not None:
            command += f" {flag} {value}"
    return command


def _run_train(args: argparse.Namespace) -> int:
    import dataclasses
    import json
    from pathlib import Path

    from icndm_mpc.data import Dataset, load_dataset, split
    from icndm_mpc.training import TrainConfig, build_model, fit, load_train_config

    cfg, hparams = load_train_config(args.config) if args.config else (TrainConfig(), {})
    over = {k: v for k, v in (("epochs", args.epochs), ("seed", args.seed)) if v is not None}
    cfg = dataclasses.replace(cfg, **over)
    ds = load_dataset(args.data)
    test = None
    if args.test is not None:
        test = load_dataset(args.test)
        _check_compatible(test, ds, f"--test {args.test}")
        train, val = split(ds, _fractions(args.split, 2), seed=args.split_seed)
        train = Dataset(train.x, train.u, train.ts,
                        {**train.meta, "test_data": str(Path(args.test))})
    else:
        train, val, _ = split(ds, _fractions(args.split, 3), seed=args.split_seed)
    model = build_model(args.model, train, seed=cfg.seed, **hparams)
    # the test evaluation enters the card before the swap, under the run's lock
    res = fit(model, train, val, cfg, args.out, resume=args.resume, command=_train_command(args),
              progress=not args.quiet, test=test)
    print(f"wrote {args.out}: best epoch {res.best_epoch}, validation rollout MSE "
          f"{res.best_val_mse:.4g} (initial {res.initial_val_mse:.4g}), {res.seconds:.0f} s")
    if res.certificate is not None:
        print(res.certificate.summary())
    if test is not None:
        ev = json.loads((Path(args.out) / "card.json").read_text())["evaluation_test"]
        print(f"test set {args.test}: {test.n_trajectories} trajectories, "
              f"{_evaluation_line(ev)}")
    return 0


def _evaluation_line(res: dict) -> str:
    return (f"H = {res['horizon']}: 1-step MSE {res['mse_1step']:.4g}, {res['horizon']}-step MSE "
            f"{res['mse_h']:.4g} (normalised); RMSE {[f'{r:.4g}' for r in res['rmse_h']]} = "
            f"{[f'{100 * r:.3g} %' for r in res['rmse_h_rel_range']]} of the range")


def _add_certify(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("certify", help="contraction certificate of a model (exit 1 if it fails)")
    p.add_argument("model_dir", help="model folder")
    p.add_argument("--beta", type=float, default=None, help="rate in 1/s (default: training's)")
    p.add_argument("--samples", type=int, default=20000, help="domain samples of the barrier")
    p.add_argument("--pairs", type=int, default=32, help="trajectory pairs (Theorems 1, 2)")
    p.add_argument("--horizon", type=int, default=None, help="steps per pair")
    p.add_argument("--seed", type=int, default=0, help="random seed")
    p.add_argument("--json", action="store_true", help="print the certificate as JSON")


def _run_certify(args: argparse.Namespace) -> int:
    import json

    from icndm_mpc.data.coverage import render_comparison
    from icndm_mpc.training import certify_checkpoint
    from icndm_mpc.training.evaluation import certificate_coverage

    cert = certify_checkpoint(args.model_dir, beta=args.beta, n_samples=args.samples,
                              n_pairs=args.pairs, horizon=args.horizon, seed=args.seed)
    cov = certificate_coverage(args.model_dir, cert)  # the data beside the certified domain
    print(json.dumps({**cert.to_json(), "data_coverage": cov}, indent=2) if args.json else
          "\n".join([cert.summary(), *render_comparison(cov)]))
    return 0 if cert.passed else 1


def _add_evaluate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("evaluate", help="1-step and H-step rollout MSE on normalised states")
    p.add_argument("model_dir", help="model folder")
    p.add_argument("data", nargs="?", default=None, help="dataset (.npz); may be left out with "
                   "--split test for a model trained with `train --test` (its test set)")
    p.add_argument("--horizon", type=int, required=True, help="open-loop horizon H (samples)")
    p.add_argument("--split", choices=("all", "train", "val", "test"), default="all",
                   help="evaluate one part of the training split (same seed and fractions) "
                        "instead of all; `test` of a model trained with --test: its test set")
    p.add_argument("--json", action="store_true", help="print the metrics as JSON")
    p.add_argument("--allow-other-data", action="store_true", help="evaluate on data of another "
                   "sample time, motor or names than the model's training data (refused "
                   "otherwise)")


def _evaluation_data(args: argparse.Namespace, meta: dict) -> tuple[Any, str]:
    """The dataset ``evaluate`` runs on and what it is."""
    from pathlib import Path

    from icndm_mpc.data import load_dataset, split, split_fractions

    test_file = meta.get("test_data")
    if args.split == "test" and test_file is not None:
        if args.data is not None and Path(args.data).resolve() != Path(test_file).resolve():
            raise _UsageError(f"evaluate: the model was trained with the separate test set "
                              f"{test_file}: leave DATA out, or evaluate {args.data} with "
                              f"--split all")
        return load_dataset(test_file), f"test set {test_file}"
    if args.data is None:
        raise _UsageError("evaluate needs DATA (or --split test for a model trained with --test)")
    ds = load_dataset(args.data)
    if args.split == "all":
        return ds, "all"
    fractions = split_fractions(meta)
    if args.split == "test" and len(fractions) == 2:
        raise _UsageError("evaluate --split test: the model's split has no test part")
    parts = split(ds, fractions, seed=int(meta.get("split_seed", 0)))
    return dict(zip(("train", "val", "test"), parts, strict=False))[args.split], args.split


def _run_evaluate(args: argparse.Namespace) -> int:
    import json

    from icndm_mpc.data.coverage import outside_lines
    from icndm_mpc.training import evaluate, load_checkpoint
    from icndm_mpc.training.evaluation import check_same_data, data_coverage

    model, info = load_checkpoint(args.model_dir)
    ds, what = _evaluation_data(args, dict(info.get("dataset_meta") or {}))
    if not args.allow_other_data:
        try:
            check_same_data(info, ds, f"evaluate {args.data or what}")
        except IcndmError as exc:
            raise _UsageError(f"{exc}; pass --allow-other-data to evaluate anyway") from None
    res = evaluate(model, ds, args.horizon)
    try:
        res["data_coverage"] = data_coverage(info, ds)  # warned on stderr: stdout stays JSON
    except ConfigError as exc:  # a checkpoint saved without its data's domain
        res["data_coverage"] = {"unavailable": str(exc)}
    cov = res["data_coverage"]
    lines = ([f"note: evaluate: no data coverage ({cov['unavailable']})"]
             if "unavailable" in cov else outside_lines(cov, f"evaluate {args.data or what}"))
    for line in lines:
        print(line, file=sys.stderr)
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        print(f"{ds.n_trajectories} trajectories ({what}), {_evaluation_line(res)}")
    return 0


def _add_codegen(sub: argparse._SubParsersAction) -> None:
    # the parser is written here so that `icndm-mpc --help` does not import CasADi and OSQP
    p = sub.add_parser("codegen", help="write the compiled RTI as a standalone C library with a "
                       "closed-loop harness (main.c, build.sh)")
    p.add_argument("model_dir", help="trained model folder (checkpoint)")
    p.add_argument("--controller", default="controllers/rti.toml",
                   help="RTI settings (TOML, RTISettings)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--form", choices=("sparse", "condensed"), default=None,
                   help="QP form (default: the compiled controller's default)")
    p.add_argument("--sqp", action="store_true",
                   help="the SQP iterated to a tolerance (sqp-c) instead of the RTI")
    p.add_argument("--motor", default=None,
                   help="motor file of the harness (plant, limits; references scaled to it)")
    p.add_argument("--footprint", action="store_true",
                   help="measure flash, RAM, stack, instructions per step (footprint.md)")
    p.add_argument("--precision", choices=("double", "single"), default="double",
                   help="the library's real type (default double)")
    p.add_argument("--prefix", default=None,
                   help="rename the library's symbols PREFIX_... (lib<PREFIX>.o, <PREFIX>.h)")
    p.add_argument("--force", action="store_true", help="write into a non-empty --out that is "
                   "not a previous codegen output (only the files codegen writes are replaced)")


def _run_codegen(args: argparse.Namespace) -> int:
    from icndm_mpc.control.compiled.controller import DEFAULT_FORM
    from icndm_mpc.control.compiled.standalone import run

    if args.form is None:
        args.form = DEFAULT_FORM
    return run(args)


def _add_fmu(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fmu", help="the compiled RTI (or, with --plant, the model) as an FMI 2.0 "
                       "co-simulation FMU (docs/fmu.md)")
    p.add_argument("model", help="model folder (e.g. models/pmsm_icndm) or nominal (the motor "
                   "file's datasheet model)")
    p.add_argument("--out", required=True, help="the FMU file (NAME.fmu)")
    p.add_argument("--plant", action="store_true", help="the model as a plant FMU instead")
    p.add_argument("--controller", default="controllers/rti.toml",
                   help="RTI settings file (qp_solver = 'daqp')")
    p.add_argument("--motor", default=None, help="motor file (limits, ts, delay)")
    p.add_argument("--precision", choices=("double", "single"), default="double",
                   help="the controller library's real type (default double)")
    p.add_argument("--substeps", type=int, default=1, help="RK4 substeps of the plant per "
                   "sample (--plant)")


def _run_fmu(args: argparse.Namespace) -> int:
    from icndm_mpc.control.compiled.fmu import run

    return run(args)


def _add_references(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("references", help="current references (MTPA, field weakening, MTPV) "
                       "for torque commands from a model, as a look-up table (.npz) and a plot")
    p.add_argument("model", help="nominal (the motor file's datasheet model), truth, or a "
                   "model: exported .casadi file or checkpoint folder (e.g. models/pmsm_icndm)")
    p.add_argument("--motor", default=None, help="motor file (limits, pole pairs; default "
                   "motors/default.toml)")
    p.add_argument("--out", required=True, help="look-up table (.npz); the plot goes beside it")
    p.add_argument("--torques", type=int, default=21, help="torque commands over the axis "
                   f"(2..{REFERENCE_BOUNDS['torques']})")
    p.add_argument("--speeds", type=int, default=17,
                   help=f"speeds over the axis (2..{REFERENCE_BOUNDS['speeds']})")
    p.add_argument("--max-torque", default="150%", help="the torque axis' top (the axis is "
                   "symmetric): N m, or P%% of the motor file's rated torque t_nom")
    p.add_argument("--max-speed", type=float, default=None, help="the speed axis' top in rpm "
                   "(default and at most the motor's n_max)")
    p.add_argument("--voltage-margin", type=float, default=0.9,
                   help="share of U_dc/sqrt(3) a reference may use in steady state")
    p.add_argument("--grid", type=int, default=61, help="points per axis of the flux map the "
                   f"model's torque is read from (over +-i_max; 5..{REFERENCE_BOUNDS['grid']})")


#: Upper bounds of the reference table's sizes, checked before any work (the table is
#: torques x speeds solves; the flux map grid^2 model evaluations; a few minutes at most).
REFERENCE_BOUNDS = {"torques": 201, "speeds": 201, "grid": 401}


def _run_references(args: argparse.Namespace) -> int:
    from icndm_mpc._core.validate import check_size
    from icndm_mpc.campaigns.torque import write_references
    from icndm_mpc.plants.motor import load_motor

    for name, low in (("torques", 2), ("speeds", 2), ("grid", 5)):
        check_size(getattr(args, name), f"--{name}", low, REFERENCE_BOUNDS[name])
    motor = load_motor(args.motor)
    print(write_references(args.model, motor, args.out, args.torques, args.speeds,
                           args.grid, args.voltage_margin, args.max_torque, args.max_speed))
    return 0


def _add_track(sub: argparse._SubParsersAction) -> None:
    from icndm_mpc.campaigns import track

    track.add_arguments(sub.add_parser("track", help="closed-loop current tracking of "
                                       "controllers on a motor's plant, with its report"), None)


def _run_track(args: argparse.Namespace) -> int:
    from icndm_mpc.campaigns import track

    return track.run(args)


def _add_torque(sub: argparse._SubParsersAction) -> None:
    from icndm_mpc.campaigns import torque_scenario

    torque_scenario.add_arguments(sub.add_parser("torque", help="torque estimate and references "
                                                 "of a learned model against the datasheet's, "
                                                 "with its report"), None)


def _run_torque(args: argparse.Namespace) -> int:
    from icndm_mpc.campaigns import torque_scenario

    return torque_scenario.run(args)


def _add_calibrate(sub: argparse._SubParsersAction) -> None:
    from icndm_mpc.control.calibration import add_arguments

    add_arguments(sub.add_parser("calibrate", help="calibrate a model's one-step error bound on "
                                 "data it never saw (the tube's w; --write stores it)"))


def _run_calibrate(args: argparse.Namespace) -> int:
    from icndm_mpc.control.calibration import run

    return run(args)


class _UsageError(IcndmError, ValueError):
    """A missing or contradictory command-line argument."""


#: name -> (add parser, run). Order is the order in ``--help``.
COMMANDS: dict[str, tuple[Callable, Callable[[argparse.Namespace], int]]] = {
    "simulate": (_add_simulate, _run_simulate),
    "import": (_add_import, _run_import),
    "train": (_add_train, _run_train),
    "certify": (_add_certify, _run_certify),
    "evaluate": (_add_evaluate, _run_evaluate),
    "export": (_add_export, _run_export),
    "codegen": (_add_codegen, _run_codegen),
    "fmu": (_add_fmu, _run_fmu),
    "bench": (_add_bench, _run_bench),
    "report": (_add_report, _run_report),
    "references": (_add_references, _run_references),
    "track": (_add_track, _run_track),
    "torque": (_add_torque, _run_torque),
    "calibrate": (_add_calibrate, _run_calibrate),
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The argument parser with every registered sub-command; with ``command`` (one of
    :data:`COMMANDS`) only that one's options are built, the others named bare: a sub-command's
    options may import what it runs (the closed-loop commands import the controllers), which
    the other commands should not pay for in time and memory."""
    parser = _Parser(prog="icndm-mpc", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name, (add, _) in COMMANDS.items():
        if command is None or name == command:
            add(sub)
        else:
            sub.add_parser(name)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``icndm-mpc`` console script; returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    first = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(first if first in COMMANDS else None)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    return run_reporting(f"icndm-mpc {args.command}", COMMANDS[args.command][1], args)


if __name__ == "__main__":
    sys.exit(main())
