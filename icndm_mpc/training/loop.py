"""The training loop :func:`fit`: ``L_pred + lambda_c L_c + lambda_u L_u`` (docs/design.md 4).

``fit`` is generic over :class:`~icndm_mpc.nn.base.DynamicsModel`: the contraction terms
``L_c`` and ``L_u`` are added only for models with a learned metric (``model.has_metric``).
Its steps are named functions over two small records: :class:`_Run` (what one call works
with, fixed for the call) and :class:`_Best` (the kept checkpoint, replaced when an epoch
beats it).
"""

from __future__ import annotations

import contextlib
import copy
import hashlib
import io
import json
import math
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch

from icndm_mpc._core.errors import ConfigError, ShapeError, TrainingError
from icndm_mpc._core.io import atomic_write, jsonable, write_json
from icndm_mpc.contraction import Certificate, Domain, certify, contraction_loss, rated_domain
from icndm_mpc.data import Dataset
from icndm_mpc.nn.base import DynamicsModel
from icndm_mpc.training.checkpoint import last_number, read_last, save_checkpoint
from icndm_mpc.training.config import TrainConfig
from icndm_mpc.training.evaluation import (
    check_dataset,
    evaluate,
    rollout_windows,
    val_mse,
    violation_fraction,
)
from icndm_mpc.training.output import begin, output_lock, promote
from icndm_mpc.training.sampling import Sampler

__all__ = ["TrainResult", "data_hash", "fit"]


@dataclass(frozen=True)
class TrainResult:
    """Outcome of :func:`fit`.

    Attributes
    ----------
    model
        The model with the best checkpoint's weights loaded (eval mode).
    history
        One dict per epoch: ``epoch``, ``loss``, ``l_pred``, ``l_c``, ``l_u``, ``val_mse``,
        ``violation_fraction``, ``seconds``.
    best_epoch, best_val_mse
        The kept checkpoint (epoch -1: the initial weights).
    initial_val_mse
        Validation error of the model before training (of the resumed run's start, for resume).
    certificate
        Certificate of the best model; ``None`` when ``cert_samples`` is 0 or the model has no
        metric (call :func:`~icndm_mpc.contraction.certify` on a baseline explicitly).
    out_dir
        Checkpoint folder, or ``None``.
    seconds
        Wall-clock training time (this call).
    """

    model: DynamicsModel
    history: tuple[dict[str, float], ...]
    best_epoch: int
    best_val_mse: float
    initial_val_mse: float
    certificate: Certificate | None
    out_dir: Path | None
    seconds: float


@dataclass(frozen=True, slots=True)
class _Best:
    """The kept checkpoint: the lowest ``key = (violates?, val_mse)`` so far."""

    key: tuple[float, float]
    epoch: int
    val: float
    state: dict[str, torch.Tensor]


@dataclass(frozen=True, slots=True)
class _Run:
    """What one call of :func:`fit` works with (the optimiser and RNG mutate, the rest not)."""

    model: DynamicsModel
    train: Dataset
    val: Dataset
    cfg: TrainConfig
    out: Path | None  # the staging folder (training.output), not --out itself
    command: str | None
    data_hash: str  # of the training and validation data, checked on resume
    domain: Domain
    contracting: bool
    sampler: Sampler
    xv: np.ndarray  # validation windows
    uv: np.ndarray
    xm: torch.Tensor  # monitor samples of the per-epoch violation fraction
    um: torch.Tensor
    opt: torch.optim.Optimizer
    sched: torch.optim.lr_scheduler.LRScheduler
    rng: np.random.Generator


def data_hash(train: Dataset, val: Dataset) -> str:
    """SHA-256 over the arrays, sample time and metadata of ``train`` and ``val``."""
    h = hashlib.sha256()
    for ds in (train, val):
        for a in (ds.x, ds.u):
            a = np.ascontiguousarray(a, dtype="<f8")
            h.update(f"{a.shape};".encode())
            h.update(memoryview(a).cast("B"))  # no copy of the array
        h.update(json.dumps(jsonable({"ts": ds.ts, "meta": ds.meta}), sort_keys=True).encode())
    return h.hexdigest()


def _setup(model: DynamicsModel, train: Dataset, val: Dataset, cfg: TrainConfig,
           out: Path | None, command: str | None) -> _Run:
    """Seed, draw the fixed samples, build the optimiser (this order fixes the RNG streams)."""
    domain = Domain.from_data(train.x, train.u, cfg.margin, cfg.input_margin)
    contracting = bool(model.has_metric)
    if contracting and cfg.metric_warmup and not hasattr(model, "metric_net"):
        raise ConfigError(
            "metric_warmup: expected 0 for a model whose metric has no network of its own "
            f"(e.g. the ICNDM's flux form), got {cfg.metric_warmup}"
        )
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    sampler = Sampler(train, cfg, domain)
    xv, uv = rollout_windows(val, min(cfg.val_horizon, val.n_steps), cfg.val_windows)
    # the monitor keeps the interior Sobol sample it always had (training stays reproducible)
    xm, um = domain.sample(cfg.monitor_samples, cfg.seed + 1, faces=False)
    model.float().train()
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(
        opt, T_max=cfg.epochs * cfg.steps_per_epoch, eta_min=cfg.lr_min
    )
    return _Run(model=model, train=train, val=val, cfg=cfg, out=out, command=command,
                data_hash=data_hash(train, val), domain=domain, contracting=contracting,
                sampler=sampler, xv=xv, uv=uv,
                xm=torch.as_tensor(xm, dtype=torch.float32),
                um=torch.as_tensor(um, dtype=torch.float32), opt=opt, sched=sched, rng=rng)


def _monitor(run: _Run) -> tuple[float, float]:
    """``(val_mse, violation_fraction)`` of the current weights."""
    v = val_mse(run.model, run.xv, run.uv, run.train.ts, run.cfg)
    viol = violation_fraction(run.model, run.xm, run.um, run.cfg.beta) if run.contracting else 0.0
    return v, viol


def _save_best(run: _Run, best: _Best, record: dict[str, float]) -> None:
    """Write the current weights as the kept checkpoint (certificate: at the end)."""
    if run.out is None:
        return
    card = {
        "model_type": run.model.model_type,
        "best_epoch": best.epoch,
        "metrics": record,
        "certificate": None,
        "command": run.command,
    }
    save_checkpoint(run.model, run.out, config=run.cfg, dataset_meta=run.train.meta,
                    ts=run.train.ts, domain=run.domain, card=card)


def _start(run: _Run) -> _Best:
    """Epoch -1: the initial model is the first "last good checkpoint"."""
    v0, viol0 = _monitor(run)
    best = _Best(key=(float(viol0 > 0), v0), epoch=-1, val=v0,
                 state=copy.deepcopy(run.model.state_dict()))
    _save_best(run, best, {"epoch": -1, "val_mse": v0, "violation_fraction": viol0})
    return best


def _resume(run: _Run) -> tuple[_Best, list[dict[str, float]], int, float]:
    """Restore ``last.pt`` and ``last.json``: ``(best, history, first epoch, initial val_mse)``.

    The tensors (weights, optimiser, scheduler, torch RNG) are read with ``weights_only=True``
    (no pickle of the output folder is executed); everything else is JSON.
    """
    out, cfg = run.out, run.cfg
    meta = read_last(out)
    if meta.get("data_hash") != run.data_hash:
        raise TrainingError(
            f"resume: expected the dataset of the run in {out} (sha256 "
            f"{str(meta.get('data_hash'))[:16]}...), got another one (sha256 "
            f"{run.data_hash[:16]}...); train without --resume, or pass the run's dataset")
    if meta.get("config") != jsonable(asdict(cfg)):
        was = meta.get("config") or {}
        now = jsonable(asdict(cfg))
        diff = ", ".join(f"{k} (run: {was.get(k)!r}, now: {now.get(k)!r})"
                         for k in sorted(set(was) | set(now)) if was.get(k) != now.get(k))
        raise TrainingError(f"resume: the settings differ from the run in {out}/last.json in "
                            f"{diff}; resume with the run's settings, or train without --resume")
    try:
        st = torch.load(out / "last.pt", map_location="cpu", weights_only=True)
        run.model.load_state_dict(st["model"])
        run.opt.load_state_dict(st["optimizer"])
        run.sched.load_state_dict(st["scheduler"])
        torch.set_rng_state(st["torch_rng"])
        best_state = st["best_state"]
    except Exception as exc:  # torch raises many types on a damaged file
        raise TrainingError(f"resume: {out}/last.pt is damaged ({type(exc).__name__}: "
                            f"{str(exc).splitlines()[0] if str(exc) else ''}); train without "
                            "--resume") from None
    run.rng.bit_generator.state = meta["rng"]
    best = _Best(key=tuple(last_number(v) for v in meta["best_key"]), epoch=int(meta["best_epoch"]),
                 val=last_number(meta["best_val"]), state=best_state)
    history = [{k: last_number(v) for k, v in h.items()} for h in meta["history"]]
    return best, history, int(meta["epoch"]) + 1, last_number(meta.get("initial_val"))


def _save_last(run: _Run, epoch: int, history: list[dict[str, float]], best: _Best,
               initial_val: float) -> None:
    """Write ``last.pt`` (tensors) and ``last.json`` (the rest): what :func:`_resume` needs."""
    if run.out is None:
        return
    st = {"model": run.model.state_dict(), "optimizer": run.opt.state_dict(),
          "scheduler": run.sched.state_dict(), "torch_rng": torch.get_rng_state(),
          "best_state": best.state}
    buf = io.BytesIO()
    torch.save(st, buf)
    data = buf.getvalue()
    atomic_write(run.out / "last.pt", lambda fh: fh.write(data))
    write_json(run.out / "last.json", {
        "last_pt_sha256": hashlib.sha256(data).hexdigest(), "epoch": epoch,
        "data_hash": run.data_hash, "config": asdict(run.cfg), "history": history,
        "rng": run.rng.bit_generator.state, "best_key": list(best.key),
        "best_epoch": best.epoch, "best_val": best.val, "initial_val": initial_val})


def _losses(run: _Run, epoch: int) -> tuple[torch.Tensor, list[float]]:
    """The loss of one random batch and its terms ``[L, L_pred, L_c, L_u]``."""
    model, cfg, sampler = run.model, run.cfg, run.sampler
    x0, u, xt = sampler.windows(run.rng)
    pred = model.rollout(x0, u, run.train.ts, cfg.substeps, cfg.method)
    l_pred = ((pred[:, 1:] - xt[:, 1:]) / model.x_std).square().mean()
    warm = epoch < cfg.contraction_warmup
    if run.contracting and not warm and (cfg.lambda_c > 0 or cfg.lambda_u > 0):
        xc, uc = sampler.contraction(run.rng)
        l_c, l_u = contraction_loss(model, xc, uc, cfg.beta * cfg.train_beta_factor,
                                    cfg.barrier == "normalized")
    else:
        l_c = l_u = torch.zeros((), dtype=l_pred.dtype)
    loss = l_pred + cfg.lambda_c * l_c + cfg.lambda_u * l_u
    return loss, [t.detach().item() for t in (loss, l_pred, l_c, l_u)]


def _stop_if_not_finite(run: _Run, terms: list[float], epoch: int, step: int,
                        best: _Best) -> None:
    """Restore the last good weights and raise :class:`TrainingError` on a non-finite loss."""
    if all(math.isfinite(v) for v in terms):
        return
    run.model.load_state_dict(best.state)
    where = (f"the last good checkpoint (epoch {best.epoch}) is in "
             f"{run.out.with_name(run.out.name.removesuffix('.unfinished'))}"
             if run.out is not None else "the model holds the last good weights "
             f"(epoch {best.epoch})")
    msg = (f"non-finite loss at epoch {epoch} step {step}: L = {terms[0]}, "
           f"L_pred = {terms[1]}, L_c = {terms[2]}, L_u = {terms[3]}")
    if run.out is not None and (run.out / "card.json").is_file():
        card = json.loads((run.out / "card.json").read_text())
        write_json(run.out / "card.json", {**card, "stopped": msg})
    raise TrainingError(f"{msg}; {where}")


def _optimizer_step(run: _Run, loss: torch.Tensor, epoch: int) -> None:
    """Backward, metric-only warm-up masking, clipping, AdamW and scheduler steps."""
    model, cfg = run.model, run.cfg
    run.opt.zero_grad(set_to_none=True)
    loss.backward()
    warm = epoch < cfg.contraction_warmup
    if run.contracting and not warm and epoch < cfg.contraction_warmup + cfg.metric_warmup:
        metric_ids = {id(q) for q in model.metric_net.parameters()}
        for q in model.parameters():
            if id(q) not in metric_ids:
                q.grad = None  # AdamW skips parameters without a gradient
    if cfg.grad_clip > 0:
        torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
    run.opt.step()
    run.sched.step()


def _train_epoch(run: _Run, epoch: int, best: _Best, bar: Any) -> np.ndarray:
    """The optimiser steps of one epoch; the mean of ``[L, L_pred, L_c, L_u]``."""
    run.model.train()
    sums = np.zeros(4)
    for step in range(run.cfg.steps_per_epoch):
        loss, terms = _losses(run, epoch)
        _stop_if_not_finite(run, terms, epoch, step, best)
        _optimizer_step(run, loss, epoch)
        sums += terms
        bar.update(1)
        bar.set_postfix(L_pred=f"{terms[1]:.3g}", L_c=f"{terms[2]:.3g}", L_u=f"{terms[3]:.3g}")
    return sums / run.cfg.steps_per_epoch


def _end_epoch(run: _Run, epoch: int, mean: np.ndarray, seconds_start: float,
               history: list[dict[str, float]], best: _Best) -> tuple[_Best, dict[str, float]]:
    """Validate, record the epoch in ``history``, keep it if it beats ``best``."""
    run.model.eval()
    v, viol = _monitor(run)
    rec = {"epoch": epoch, "loss": mean[0], "l_pred": mean[1], "l_c": mean[2],
           "l_u": mean[3], "val_mse": v, "violation_fraction": viol,
           "lr": run.sched.get_last_lr()[0], "seconds": time.perf_counter() - seconds_start}
    history.append(rec)
    key = (float(viol > 0), v)
    if math.isfinite(v) and key < best.key:
        best = replace(best, key=key, epoch=epoch, val=v,
                       state=copy.deepcopy(run.model.state_dict()))
        _save_best(run, best, rec)
    return best, rec


def _finish(run: _Run, best: _Best, history: list[dict[str, float]], initial_val: float,
            t_start: float) -> TrainResult:
    """Load the kept weights, certify them, write the final checkpoint."""
    model, cfg = run.model, run.cfg
    model.load_state_dict(best.state)
    model.eval()
    cert = None
    if cfg.cert_samples > 0 and run.contracting:
        # certified where the model is used: the data box, inputs over the rated range
        domain = rated_domain(run.domain, run.train.meta, cfg.input_margin)
        cert = certify(model, domain, cfg.beta, run.train.ts, n_samples=cfg.cert_samples,
                       n_pairs=cfg.cert_pairs, horizon=cfg.cert_horizon, meta=run.train.meta,
                       substeps=cfg.substeps, seed=cfg.seed)
    seconds = time.perf_counter() - t_start
    if run.out is not None:
        card = {
            "model_type": model.model_type,
            "best_epoch": best.epoch,
            "metrics": next((h for h in history if h["epoch"] == best.epoch), {}),
            "train_seconds": seconds,
            "torch_threads": torch.get_num_threads(),
            "certificate": cert.to_json() if cert is not None else None,
            "command": run.command,
            "history": history,
        }
        save_checkpoint(model, run.out, config=cfg, dataset_meta=run.train.meta,
                        ts=run.train.ts, domain=run.domain, card=card)
    return TrainResult(model=model, history=tuple(history), best_epoch=int(best.epoch),
                       best_val_mse=float(best.val), initial_val_mse=float(initial_val),
                       certificate=cert, out_dir=run.out, seconds=seconds)


def _epochs(run: _Run, best: _Best, history: list[dict[str, float]], first: int,
            initial_val: float, progress: bool) -> _Best:
    """Epochs ``first .. epochs - 1`` with a tqdm bar; the kept checkpoint at the end."""
    from tqdm.auto import tqdm

    cfg = run.cfg
    bar = tqdm(total=cfg.epochs * cfg.steps_per_epoch, initial=first * cfg.steps_per_epoch,
               disable=not progress, desc="train", dynamic_ncols=True, leave=False)
    for epoch in range(first, cfg.epochs):
        t_ep = time.perf_counter()
        mean = _train_epoch(run, epoch, best, bar)
        best, rec = _end_epoch(run, epoch, mean, t_ep, history, best)
        _save_last(run, epoch, history, best, initial_val)
        if progress:
            bar.write(f"epoch {epoch}: L_pred {mean[1]:.4g}  L_c {mean[2]:.3g}  "
                      f"L_u {mean[3]:.3g}  val_mse {rec['val_mse']:.4g}  "
                      f"violations {100 * rec['violation_fraction']:.3g} %")
    bar.close()
    return best


def _evaluate_test(model: DynamicsModel, test: Dataset, cfg: TrainConfig, stage: Path,
                   name: Any) -> None:
    """``evaluation_test`` (and ``test_data``) of the kept model into the staged card."""
    ev = evaluate(model, test, min(cfg.val_horizon, test.n_steps))
    extra = {"test_data": str(name)} if name is not None else {}
    card = json.loads((stage / "card.json").read_text())
    write_json(stage / "card.json", {**card, **extra, "evaluation_test": ev})


def fit(
    model: DynamicsModel,
    train: Dataset,
    val: Dataset,
    config: TrainConfig | None = None,
    out_dir: str | Path | None = None,
    *,
    resume: bool = False,
    command: str | None = None,
    progress: bool = True,
    test: Dataset | None = None,
) -> TrainResult:
    """Train ``model`` on ``train`` with ``L_pred + lambda_c L_c + lambda_u L_u``.

    Parameters
    ----------
    model
        A :class:`~icndm_mpc.nn.base.DynamicsModel` whose normalisation comes from ``train``
        (see :func:`~icndm_mpc.training.build_model`); trained in float32, in place.
    train, val
        Training and validation trajectories (split by trajectory).
    config
        Settings (defaults when omitted).
    out_dir
        Checkpoint folder: the best checkpoint (``weights.pt``, ``model.json``, ``card.json``) and
        ``last.pt`` + ``last.json`` (for ``resume``). The run writes into the sibling
        ``OUT.unfinished`` and replaces ``out_dir`` with it only when it has finished (or stopped
        on a non-finite loss, with its last good checkpoint), under an exclusive lock
        (:mod:`icndm_mpc.training.output`). ``None`` trains in memory.
    resume
        Continue from ``OUT.unfinished`` (or a finished ``out_dir``) with the same config and
        data (checked by hash) up to ``config.epochs``.
    command
        The command line that regenerates the folder, recorded in ``card.json``.
    progress
        Show a tqdm bar with the three loss terms.
    test
        A separate test set: ``evaluate`` of the kept model on it (at ``min(val_horizon,
        test.n_steps)``) enters the card as ``evaluation_test`` (``train.meta["test_data"]``
        as ``test_data``) before the swap, under the lock.

    Returns
    -------
    TrainResult

    Raises
    ------
    TrainingError
        On a non-finite loss (the last good checkpoint stays on disk and in the model), when
        ``resume`` finds nothing to resume or another dataset or config, or when another process
        trains into ``out_dir``.
    ShapeError
        When the datasets do not match the model or are shorter than the windows.
    """
    cfg = config or TrainConfig()
    check_dataset(model, train, "train")
    check_dataset(model, val, "val")
    if test is not None:
        check_dataset(model, test, "test")
    if train.n_steps < cfg.window:
        raise ShapeError(f"train: expected >= {cfg.window} steps (window), got {train.n_steps}")
    out = Path(out_dir).resolve() if out_dir is not None else None
    old_threads = torch.get_num_threads()
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    t_start = time.perf_counter()
    try:
        with output_lock(out) if out is not None else contextlib.nullcontext():
            stage = None
            if out is not None:
                again = (f"{command} --resume" if command else
                         f"fit(..., out_dir={str(out)!r}, resume=True)")
                stage = begin(out, resume=resume, resume_command=again)
            run = _setup(model, train, val, cfg, stage, command)
            if resume:
                best, history, first, initial_val = _resume(run)
            else:
                best = _start(run)
                history, first, initial_val = [], 0, best.val
            try:
                best = _epochs(run, best, history, first, initial_val, progress)
            except TrainingError:  # non-finite loss: the run ends with its last good checkpoint
                if stage is not None:
                    promote(stage, out)
                raise
            result = _finish(run, best, history, initial_val, t_start)
            if stage is not None:
                if test is not None:
                    _evaluate_test(result.model, test, cfg, stage, train.meta.get("test_data"))
                promote(stage, out)
            return replace(result, out_dir=out)
    except OSError as exc:  # a full disk or a read-only folder: --out is untouched
        if out is None:
            raise
        from icndm_mpc._core.errors import OutputError, one_line

        cause = exc.__cause__ if isinstance(exc, OutputError) else exc
        reason = getattr(cause, "strerror", None) or one_line(exc)
        kept = "the previous model folder left as it was" if out.exists() else "nothing written"
        raise OutputError(f"train --out {out}: could not write it ({reason}); {kept} (the run "
                          f"so far is in {out.name}.unfinished: --resume continues it)") from exc
    finally:
        torch.set_num_threads(old_threads)
