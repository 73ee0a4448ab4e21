"""Checkpoint folders: :func:`save_checkpoint`, :func:`load_checkpoint`, :func:`load_model`;
the resume state of a run (:func:`read_last`).

Layout (format ``icndm-mpc-model``, version 1)::

    MODEL_DIR/
      model.json    format, format_version, model_type, class, dimensions, hyper-parameters,
                    normalisation, domain, sample time, train config, dataset metadata
      weights.pt    the state dict (``torch.save``; loaded with ``weights_only=True``)
      card.json     training metrics, certificate, the command that regenerates the folder
      last.pt       (while/after training) weights, optimiser, scheduler and torch RNG tensors for
                    resume (loaded with ``weights_only=True``)
      last.json     the rest of the resume state: epoch, history, config, numpy RNG, the data's
                    hash and the sha256 of last.pt

Every file is replaced atomically (:mod:`icndm_mpc._core.io`), so an interrupted write leaves the
previous checkpoint readable. A training run writes into ``OUT.unfinished`` (marked by
``UNFINISHED.json``, refused by every loader here) and replaces ``OUT`` when it has finished
(:mod:`icndm_mpc.training.output`). Non-finite weights are refused naming the tensor.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch

from icndm_mpc._core.errors import ModelFileError, TrainingError
from icndm_mpc._core.io import atomic_write, write_json
from icndm_mpc._core.resources import resolve
from icndm_mpc.contraction import Domain
from icndm_mpc.nn.base import DynamicsModel
from icndm_mpc.training.config import TrainConfig
from icndm_mpc.training.output import check_finished

__all__ = ["CHECKPOINT_FORMAT", "FORMAT_VERSION", "load_checkpoint", "load_model",
           "save_checkpoint", "read_last", "last_number"]

#: Identifies a checkpoint folder written by this module.
CHECKPOINT_FORMAT = "icndm-mpc-model"
#: Version of the checkpoint layout; loading refuses any other.
FORMAT_VERSION = 1


def save_checkpoint(
    model: DynamicsModel,
    path: str | Path,
    *,
    config: TrainConfig | None = None,
    dataset_meta: dict[str, Any] | None = None,
    ts: float | None = None,
    domain: Domain | None = None,
    card: dict[str, Any] | None = None,
) -> Path:
    """Write ``model`` into the checkpoint folder ``path`` (created; files replaced atomically).

    Parameters
    ----------
    model
        The model (its hyper-parameters and normalisation are recorded).
    path
        Folder.
    config
        Training settings.
    dataset_meta
        Metadata of the training dataset.
    ts
        Sample time of the data, s.
    domain
        Operating domain (state and input boxes) for :func:`~icndm_mpc.contraction.certify`.
    card
        Model card (training metrics, certificate, command); ``card.json`` is left as it is
        when omitted.

    Returns
    -------
    pathlib.Path
        The folder.
    """
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    info = {
        "format": CHECKPOINT_FORMAT,
        "format_version": FORMAT_VERSION,
        "model_type": model.model_type,
        "model_class": type(model).__name__,
        "n_states": model.n_states,
        "n_inputs": model.n_inputs,
        "hparams": model.hparams(),
        "normalization": model.normalization(),
        "ts": ts,
        "domain": domain.to_json() if domain is not None else None,
        "train_config": asdict(config) if config is not None else None,
        "dataset_meta": dataset_meta or {},
    }
    state = {k: v.detach().cpu().float() for k, v in model.state_dict().items()}
    atomic_write(path / "weights.pt", lambda fh: torch.save(state, fh))
    write_json(path / "model.json", info)
    if card is not None:
        write_json(path / "card.json", card)
    return path




def _read_info(path: Path) -> tuple[dict[str, Any], type[DynamicsModel]]:
    """``model.json`` of folder ``path`` checked for format, version and model class."""
    from icndm_mpc.nn import MODEL_TYPES  # the registry, looked up at call time

    if not path.is_dir():
        raise ModelFileError(f"{path}: expected a model folder (with model.json), got no folder")
    check_finished(path)
    info_path = path / "model.json"
    if not info_path.is_file():
        raise ModelFileError(f"{path}: not a model folder: expected model.json, found none")
    try:
        info = json.loads(info_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ModelFileError(f"{info_path}: corrupt: not readable JSON ({exc})") from exc
    if not isinstance(info, dict) or info.get("format") != CHECKPOINT_FORMAT:
        got = info.get("format") if isinstance(info, dict) else type(info).__name__
        raise ModelFileError(f"{info_path}: expected format {CHECKPOINT_FORMAT!r}, got {got!r}")
    if info.get("format_version") != FORMAT_VERSION:
        raise ModelFileError(
            f"{info_path}: expected format_version {FORMAT_VERSION}, "
            f"got {info.get('format_version')!r}"
        )
    mtype = info.get("model_type")
    if mtype not in MODEL_TYPES:
        raise ModelFileError(
            f"{info_path}: expected model_type in {sorted(MODEL_TYPES)}, got {mtype!r}"
        )
    cls = MODEL_TYPES[mtype]
    if info.get("model_class") != cls.__name__:
        raise ModelFileError(
            f"{info_path}: model_type {mtype!r} is class {cls.__name__!r}, "
            f"got model_class {info.get('model_class')!r}"
        )
    return info, cls


def _load_weights(model: DynamicsModel, path: Path) -> None:
    """Load ``path/weights.pt`` into ``model`` (strict: every tensor, every shape)."""
    weights = path / "weights.pt"
    if not weights.is_file():
        raise ModelFileError(f"{path}: expected weights.pt, found none")
    try:
        state = torch.load(weights, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types on a damaged file
        # torch's text on a refused pickle is pages long: its first line says what it met
        first = next((ln.strip() for ln in str(exc).splitlines() if ln.strip()),
                     type(exc).__name__)
        kind = ("holds a pickled object other than tensors (refused: loading it would run "
                "code)" if "weights_only" in str(exc) or "Unpickl" in type(exc).__name__
                else "cannot be loaded")
        raise ModelFileError(f"{weights}: corrupt: {kind} ({first[:200]})") from exc
    if not isinstance(state, dict):
        raise ModelFileError(f"{weights}: expected a state dict, got {type(state).__name__}")
    for name, tensor in state.items():
        if not isinstance(tensor, torch.Tensor):
            raise ModelFileError(f"{weights}: expected tensors, got {type(tensor).__name__} "
                                 f"for {name!r}")
        if tensor.is_floating_point() and not bool(torch.isfinite(tensor).all()):
            bad = int((~torch.isfinite(tensor)).sum())
            raise ModelFileError(f"{weights}: tensor {name!r} holds {bad} non-finite value(s) "
                                 f"of {tensor.numel()} (NaN or inf); expected finite weights")
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        first = str(exc).splitlines()[0]
        raise ModelFileError(
            f"{weights}: does not fit {type(model).__name__}: {first} ..."
        ) from exc


def load_checkpoint(path: str | Path) -> tuple[DynamicsModel, dict[str, Any]]:
    """Load a checkpoint folder: the model (float32, eval mode) and its ``model.json`` record.

    Parameters
    ----------
    path
        A folder written by :func:`save_checkpoint`.

    Returns
    -------
    model, info
        The model and the parsed ``model.json``.

    Raises
    ------
    ModelFileError
        When the folder is missing, not a checkpoint, of another format version, of an unknown
        or mismatched model class, or its weights are corrupt or do not fit the model.
    """
    path = resolve(path)
    info, cls = _read_info(path)
    try:
        model = cls(
            int(info["n_states"]), int(info["n_inputs"]), info["normalization"], **info["hparams"]
        )
    except (KeyError, TypeError, ValueError) as exc:
        raise ModelFileError(f"{path / 'model.json'}: cannot rebuild the model: {exc!r}") from exc
    _load_weights(model, path)
    return model.eval(), info


def load_model(path: str | Path) -> DynamicsModel:
    """The torch model of checkpoint folder ``path`` (float32, eval mode; ``.double()`` it).

    ``model(x, u)`` returns ``xdot`` in physical units for ``x`` (B, n) and ``u`` (B, m).
    The dataset metadata (state/input names, units, exogenous inputs) is attached as
    ``model.meta`` so that :func:`icndm_mpc.export.to_casadi` carries it into the export.

    Parameters
    ----------
    path
        A folder written by :func:`save_checkpoint`.

    Returns
    -------
    DynamicsModel
    """
    model, info = load_checkpoint(path)
    model.meta = dict(info.get("dataset_meta") or {})
    return model


def last_number(v: Any) -> float | int:
    """A number of ``last.json`` (``null``: NaN, the JSON policy's non-finite; ints stay)."""
    if v is None:
        return math.nan
    return v if isinstance(v, int) and not isinstance(v, bool) else float(v)


def read_last(out: Path) -> dict[str, Any]:
    """``last.json``, checked against the sha256 of ``last.pt`` it records."""
    pt, js = out / "last.pt", out / "last.json"
    if not pt.is_file() or not js.is_file():
        raise TrainingError(f"resume: expected {pt} and {js} from an earlier run, found "
                            f"{'neither' if not pt.is_file() and not js.is_file() else 'one'}; "
                            "train without --resume")
    try:
        meta = json.loads(js.read_text())
        digest = hashlib.sha256(pt.read_bytes()).hexdigest()
        ok = isinstance(meta, dict) and meta.get("last_pt_sha256") == digest
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        ok = False
    if not ok:
        raise TrainingError(f"resume: {js} is damaged or does not belong to {pt.name} (a run "
                            "killed between the two writes, or an edited file); train without "
                            "--resume")
    return meta
