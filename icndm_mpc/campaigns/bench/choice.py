"""Model choice on the PMSM (issue #16): the shipped data set and the shipped ICNDM's training
budget for every candidate model, so that the shipped choice is compared on equal terms.

One cell (:class:`ChoiceSpec`, :func:`run_choice_cell`) trains one model on the one data set
(``icndm-mpc simulate pmsm --trajectories 24 --steps 4000 --seed 0 --inverter ideal --reach
earlier``, split as ``icndm-mpc train`` splits it) with one training seed, then measures on the
test split: 200- and 500-step rollout errors (normalised MSE, RMSE in amperes and in % of the
test split's range), the contraction certificate
(:func:`~icndm_mpc.training.certify_checkpoint`, the same for every model), the cost of the
exported step (RK4 ``F`` and ``FJ`` with its Jacobians, CasADi virtual machine, float64) and the
closed loop of the main scenario (NMPC and RTI on the model, with and without the disturbance
estimator). Cells are cached and resumed by :func:`~icndm_mpc.campaigns.bench.grid.run_cells`
like any grid's."""

from __future__ import annotations

import hashlib
import time
import traceback
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from icndm_mpc._core.errors import ConfigError
from icndm_mpc._core.validate import from_mapping
from icndm_mpc.campaigns.bench.cell import finite
from icndm_mpc.campaigns.bench.spec import CellSpec

__all__ = ["CHOICE_MODELS", "ChoiceSpec", "choice_cells", "dataset_digest", "run_choice_cell",
           "shipped_reference"]

#: Candidate name -> (model type, constructor arguments). ``icndm-flux`` and ``node`` are the
#: shipped models' architectures (``models/pmsm_icndm.toml``, ``models/pmsm_node.toml``);
#: ``icndm-paper`` is the same ICNDM without the flux form (the paper's MLP field); ``icode``
#: the baseline's defaults, as in the paper grid.
CHOICE_MODELS: dict[str, tuple[str, dict[str, Any]]] = {
    "icndm-flux": ("icndm", {"latent": 8, "encoder_hidden": [16], "activation": "tanh",
                             "metric_eps": 0.1, "flux_units": 16}),
    "icode": ("icode", {}),
    "node": ("node", {"hidden": [32, 32], "activation": "tanh"}),
    "icndm-paper": ("icndm", {"latent": 8, "encoder_hidden": [16], "activation": "tanh",
                              "metric_eps": 0.1}),
}

#: The closed-loop runs of a cell: (algorithm, estimator on).
LOOP_RUNS = (("nmpc", True), ("rti", True), ("nmpc", False), ("rti", False))


@dataclass(frozen=True)
class ChoiceSpec(CellSpec):
    """A :class:`CellSpec` with the closed-loop settings (``loop``) and the candidate's name.

    ``data`` holds ``file`` (the data set, relative to the working directory), ``sha256``
    (:func:`dataset_digest`), ``split_seed`` and ``fractions``; ``seed`` is the training seed
    only (the data set is the same for every seed).
    """

    candidate: str = ""
    loop: dict[str, Any] = field(default_factory=dict)

    @property
    def label(self) -> str:
        """``<candidate>-s<seed>``."""
        return f"{self.system}-{self.candidate}-s{self.seed}"

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> ChoiceSpec:
        """The cell of a :meth:`to_json` mapping."""
        base = CellSpec.from_json({k: v for k, v in data.items()
                                   if k not in ("candidate", "loop")})
        return cls(**{**asdict(base), "horizons": base.horizons,
                      "noise_sigmas": base.noise_sigmas, "trace": base.trace},
                   candidate=data["candidate"], loop=dict(data["loop"]))


def dataset_digest(ds: Any) -> str:
    """sha256 of a data set's arrays and sample time (what the cells' key records)."""
    h = hashlib.sha256()
    for a in (ds.x, ds.u, np.asarray([ds.ts])):
        h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    return h.hexdigest()[:16]


def choice_cells(
    data_file: str, digest: str, train: Mapping[str, Any], seeds: Sequence[int],
    candidates: Sequence[str] = tuple(CHOICE_MODELS), *, duration: float = 0.1,
    horizons: tuple[int, ...] = (200, 500), split_seed: int = 0,
) -> list[ChoiceSpec]:
    """The cells in run order: every candidate for the first seed, then the next seed.

    Parameters
    ----------
    data_file, digest
        The data set (path relative to the working directory) and its :func:`dataset_digest`.
    train
        ``TrainConfig`` fields (the shipped ICNDM's budget); ``seed`` is set per cell.
    seeds
        Training seeds.
    candidates
        Keys of :data:`CHOICE_MODELS`.
    duration
        Closed-loop duration in s of motor time (the main scenario's 0.1 s by default).
    horizons
        Rollout horizons (the trace is the longest one).
    split_seed
        Seed of the trajectory split (0: as the shipped model was trained).
    """
    unknown = [c for c in candidates if c not in CHOICE_MODELS]
    if unknown:
        raise ConfigError(f"candidates: expected some of {list(CHOICE_MODELS)}, got {unknown}")
    train = {k: v for k, v in dict(train).items() if k not in ("seed", "threads")}
    out = []
    for seed in seeds:
        for cand in candidates:
            model, hparams = CHOICE_MODELS[cand]
            out.append(ChoiceSpec(
                system="pmsm", model=model, seed=int(seed),
                data={"file": str(data_file), "sha256": digest, "split_seed": int(split_seed),
                      "fractions": [0.7, 0.15, 0.15]},
                train=train, hparams=dict(hparams), horizons=tuple(horizons),
                noise_sigmas=(), noise_horizon=max(horizons),
                trace=("i_q", max(horizons)), candidate=cand,
                loop={"duration_s": float(duration), "ts": 1e-4, "delay_steps": 1,
                      "runs": [[a, e] for a, e in LOOP_RUNS]},
            ))
    return out


def run_choice_cell(spec: ChoiceSpec | Mapping[str, Any]) -> dict[str, Any]:
    """Run one model-choice cell; never raises for an error inside the cell (see
    :func:`~icndm_mpc.campaigns.bench.cell.run_cell`)."""
    if not isinstance(spec, ChoiceSpec):
        spec = ChoiceSpec.from_json(spec)
    record: dict[str, Any] = {"system": spec.system, "model": spec.model, "seed": spec.seed,
                              "candidate": spec.candidate, "key": spec.key,
                              "spec": spec.to_json()}
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        record.update(_compute(spec))
        record["status"] = "ok"
    except Exception as exc:  # a failed cell is a result
        record.update(status="failed", error=f"{type(exc).__name__}: {exc}",
                      traceback=traceback.format_exc(limit=8))
    record["wall_s"] = time.perf_counter() - t0
    record["cpu_s"] = time.process_time() - c0
    return record


def _compute(spec: ChoiceSpec) -> dict[str, Any]:
    import tempfile

    import torch

    from icndm_mpc.data import load_dataset, split

    torch.set_num_threads(1)
    ds = load_dataset(spec.data["file"])
    if dataset_digest(ds) != spec.data["sha256"]:
        raise ConfigError(f"{spec.data['file']}: expected data set {spec.data['sha256']}, "
                          f"found {dataset_digest(ds)}")
    train, val, test = split(ds, tuple(spec.data["fractions"]), seed=spec.data["split_seed"])
    out: dict[str, Any] = {"n_train_val_test": [train.n_trajectories, val.n_trajectories,
                                                test.n_trajectories]}
    with tempfile.TemporaryDirectory() as tmp:
        from icndm_mpc.training import load_model

        cfg = _fit(spec, train, val, Path(tmp) / "model", out)
        out["certificate"] = _certificate(Path(tmp) / "model", cfg, spec)
        # the kept checkpoint, with the data set's names and exogenous inputs (as shipped)
        model = load_model(Path(tmp) / "model").double().eval()
    out["rollout"] = _rollout_errors(spec, model, test)
    for h, e in out["rollout"].items():  # flat copies for the grid's progress line
        out["mse_1step"], out[f"mse_{h}"] = e["mse_1step"], e["mse"]
    out["trace"] = _trace(spec, model, test)
    out["export"] = _export_cost(model, test, float(spec.loop["ts"]))
    out["closed_loop"] = _closed_loop(spec, model)
    return out


def _fit(spec: ChoiceSpec, train: Any, val: Any, folder: Path, out: dict[str, Any]) -> Any:
    from icndm_mpc.training import TrainConfig, build_model, fit

    model = build_model(spec.model, train, seed=spec.seed, **spec.hparams)
    out["n_params"] = int(sum(p.numel() for p in model.parameters()))
    cfg = from_mapping(TrainConfig, {**spec.train, "seed": spec.seed, "cert_samples": 0},
                       "train")
    res = fit(model, train, val, cfg, folder, progress=False)
    out["train_s"] = float(res.seconds)
    out["train"] = {"best_epoch": res.best_epoch, "best_val_mse": finite(res.best_val_mse),
                    "epochs": cfg.epochs, "steps": cfg.epochs * cfg.steps_per_epoch}
    return cfg


def _certificate(folder: Path, cfg: Any, spec: ChoiceSpec) -> dict[str, Any] | None:
    """The certificate every candidate gets, with the budget's ``cert_*`` settings (the
    shipped ICNDM's), in short; ``None`` when ``cert_samples`` is 0."""
    from icndm_mpc.training import certify_checkpoint

    n = int(spec.train.get("cert_samples", 0))
    if n == 0:
        return None
    t = time.perf_counter()
    cert = certify_checkpoint(folder, beta=cfg.beta, n_samples=n, n_pairs=cfg.cert_pairs,
                              horizon=cfg.cert_horizon, seed=spec.seed).to_json()
    keep = ("passed", "eigenvalue_passed", "metric", "beta", "violation_fraction", "max_rate",
            "max_eig", "n_samples", "iss_gain_A_per_V", "iss_gain_A_per_rad_s")
    short = {k: cert.get(k) for k in keep}
    pair = cert.get("pair_test") or {}
    short["pair_passed"] = pair.get("passed") if isinstance(pair, Mapping) else None
    short["seconds"] = time.perf_counter() - t
    return short


def _rollout_errors(spec: ChoiceSpec, model: Any, test: Any) -> dict[str, Any]:
    from icndm_mpc.training import evaluate

    out: dict[str, Any] = {}
    for h in spec.horizons:
        e = evaluate(model, test, h)
        out[str(h)] = {"mse_1step": finite(e["mse_1step"]), "mse": finite(e["mse_h"]),
                       "rmse_A": [finite(v) for v in e["rmse_h"]],
                       "rmse_pct_range": [finite(100 * v) for v in e["rmse_h_rel_range"]],
                       "n_windows": e["n_windows"]}
    return out


def _trace(spec: ChoiceSpec, model: Any, test: Any) -> dict[str, Any]:
    """Both states' rollout over the start of test trajectory 0 (the report's figure)."""
    from icndm_mpc.training import rollout

    steps = int(spec.trace[1])
    pred = rollout(model, test.x[:1, 0], test.u[:1, :steps], test.ts)
    return {"states": list(test.meta.get("state_names", [])),
            "t": (np.arange(steps + 1) * test.ts).tolist(),
            "true": test.x[0, : steps + 1].tolist(),
            "pred": [[finite(v) for v in row] for row in pred[0]]}


def _export_cost(model: Any, test: Any, ts: float, calls: int = 400,
                 repeats: int = 5) -> dict[str, Any]:
    """Median time per call of the exported ``F`` and ``FJ`` (CasADi VM, float64)."""
    from icndm_mpc.export import to_casadi

    t = time.perf_counter()
    pm = to_casadi(model)
    out: dict[str, Any] = {"export_s": time.perf_counter() - t}
    x, u = test.x[0, 10], test.u[0, 10]
    for name, fn in (("F", pm.discrete(ts)), ("FJ", pm.jacobians(ts))):
        fn(x, u)
        per_call = []
        for _ in range(repeats):
            t = time.perf_counter()
            for _ in range(calls):
                fn(x, u)
            per_call.append((time.perf_counter() - t) / calls)
        out[f"{name}_us"] = 1e6 * float(np.median(per_call))
    return out


def _closed_loop(spec: ChoiceSpec, model: Any) -> dict[str, Any]:
    """The main scenario's profile for ``spec.loop['duration_s']`` on the truth plant."""
    from icndm_mpc.campaigns.registry import build_controller
    from icndm_mpc.campaigns.scenario import reference_profile, run_controllers
    from icndm_mpc.closedloop.metrics import summarize
    from icndm_mpc.closedloop.sim import SimSettings
    from icndm_mpc.export import to_casadi
    from icndm_mpc.plants.pmsm import PMSMParams, PMSMTruth

    loop = spec.loop
    params = PMSMParams()
    sim = SimSettings(ts=float(loop["ts"]), delay_steps=int(loop["delay_steps"]), seed=0,
                      progress=False)
    refs, speed, segments = reference_profile(float(loop["duration_s"]), sim.ts, params)
    pm = to_casadi(model)
    names = [f"model-{a}" for a in ("nmpc", "rti")]
    runs = [(f"model-{a}", bool(e)) for a, e in loop["runs"]]
    results = run_controllers(
        runs,
        lambda name, est: build_controller(name, params, est, known=names,
                                           models={"model": lambda p: pm}),
        lambda: PMSMTruth(params), refs, speed, sim)
    keep = ("rmse_i", "rmse_id", "rmse_iq", "voltage_violations", "current_violations",
            "step_time_median_s", "step_time_p99_s", "fallbacks", "failed_steps", "n_steps",
            "error")
    out = {}
    for label, res in results.items():
        s = summarize(res)
        row = {k: s.get(k) for k in keep}
        row["segments_rmse_i"] = {seg["name"]: _segment_rmse(res, seg) for seg in segments}
        out[label.replace("model-", "")] = row
    return out


def _segment_rmse(res: Any, seg: Mapping[str, Any]) -> float | None:
    """RMSE of |i - i*| over one segment; ``None`` where a run that ended early (a solver
    error) has no sample in it."""
    from icndm_mpc.closedloop.metrics import summarize

    try:
        return summarize(res, window=(seg["t0"], seg["t1"])).get("rmse_i")
    except ConfigError:
        return None


def shipped_reference(data_file: str, folders: Mapping[str, str | Path],
                      horizons: Sequence[int] = (200, 500), split_seed: int = 0) -> dict:
    """The shipped checkpoints' rollout errors on the same test split (no training): the
    reference that the candidate trained with the same budget and seed 0 should reproduce.

    Parameters
    ----------
    data_file
        The data set.
    folders
        ``name -> checkpoint folder``.
    horizons
        Rollout horizons.
    split_seed
        Seed of the trajectory split.

    Returns
    -------
    dict
        ``name -> {horizon -> errors}`` (as a cell's ``rollout``), or ``{"error": ...}``.
    """
    from icndm_mpc._core.errors import IcndmError
    from icndm_mpc.data import load_dataset, split
    from icndm_mpc.training import load_model

    test = split(load_dataset(data_file), seed=split_seed)[2]
    spec = ChoiceSpec(system="pmsm", model="-", seed=0, data={}, train={}, hparams={},
                      horizons=tuple(horizons), noise_sigmas=(), noise_horizon=max(horizons))
    out: dict[str, Any] = {}
    for name, folder in folders.items():
        try:
            model = load_model(folder).double().eval()
            out[name] = _rollout_errors(spec, model, test)
        except (IcndmError, OSError) as exc:
            out[name] = {"error": f"{type(exc).__name__}: {exc}"}
    return out
