"""The file of a :class:`~icndm_mpc.export.prediction.PredictionModel`: CasADi serialisation + card.

Format (version :data:`FORMAT_VERSION`), one ``casadi.FileSerializer`` stream:

1. the main Function: the discrete step ``F(x, u)`` when saved with ``ts``, else ``f(x, u)``,
   so that ``casadi.Function.load(path)`` alone returns it;
2. the card as JSON text (names, units, dimensions, ``format``, ``format_version``, ``main``,
   ``ts``/``method``/``substeps``, origin);
3. ``f`` (only when the main Function is ``F``);
4. the metric ``M(x)`` (only when the card says ``has_metric``).

The card is also written beside the file as ``<path without suffix>.json``.
"""

from __future__ import annotations

import errno
import json
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import casadi as ca

from icndm_mpc._core.errors import ModelFileError
from icndm_mpc._core.io import dumps_json, finish_interrupted, staged_outputs
from icndm_mpc._core.resources import resolve

if TYPE_CHECKING:
    from icndm_mpc.export.prediction import PredictionModel

__all__ = ["FORMAT_VERSION", "MAGIC", "save_prediction_model", "read_prediction_model"]

#: Version of the file written by :func:`save_prediction_model`.
FORMAT_VERSION = 1
#: The card's ``format`` entry.
MAGIC = "icndm-mpc/prediction-model"

# card entries that describe the file or are recomputed by PredictionModel, not stored in it
_DERIVED = {
    "state_names", "input_names", "state_units", "input_units", "n_states", "n_inputs",
    "n_exogenous", "has_metric", "symbolic", "model_hash", "casadi_version", "format",
    "format_version", "main", "ts", "method", "substeps",
}


def save_prediction_model(
    pm: PredictionModel, path: str | os.PathLike, ts: float | None, substeps: int, method: str
) -> Path:
    """Write ``pm`` to ``path`` (see :meth:`PredictionModel.save`); returns the path."""
    path = Path(path)
    card = pm.card
    card.update(format=MAGIC, format_version=FORMAT_VERSION)
    if ts is not None:
        main = pm.discrete(ts, method, substeps)
        card.update(main="F", ts=ts, method=method, substeps=substeps)
    else:
        main = pm.f
        card.update(main="f")
    path.parent.mkdir(parents=True, exist_ok=True)
    card_text = dumps_json(card)
    # the model and its card are one pair: both replaced or neither (staged_outputs)
    with staged_outputs(path, path.with_suffix(".json")) as (tmp, tmp_card):
        ser = ca.FileSerializer(str(tmp))
        ser.pack(main)
        ser.pack(dumps_json(card, indent=None))
        if ts is not None:
            ser.pack(pm.f)
        if pm.metric is not None:
            ser.pack(pm.metric)
        del ser  # flushes and closes the file
        tmp_card.write_text(card_text)
        _check_written(tmp, card)
    return path


def _check_written(tmp: Path, card: dict[str, Any]) -> None:
    """The file just written loads back with its card (CasADi's serialiser reports no write
    error: a full disk leaves a truncated file that only reading finds)."""
    try:
        _, got, _, _ = _unpack(tmp)
    except (RuntimeError, ValueError, ModelFileError) as exc:
        raise OSError(errno.EIO, f"the written model did not load back ({type(exc).__name__}; "
                      f"{tmp.stat().st_size} bytes): disk full?") from exc
    if got.get("model_hash", card.get("model_hash")) != card.get("model_hash"):
        raise OSError(errno.EIO, "the written model loaded back with another model_hash")


def _unpack(path: Path) -> tuple[ca.Function, dict[str, Any], ca.Function, ca.Function | None]:
    """``(main, card, f, metric)`` of a file, with the card's format checked."""
    des = ca.FileDeserializer(str(path))
    main = des.unpack()
    text = des.unpack()
    if not isinstance(main, ca.Function) or not isinstance(text, str):
        raise ModelFileError(
            f"{path}: expected a Function and a card, got {type(main).__name__}, "
            f"{type(text).__name__}"
        )
    card = json.loads(text)
    if not isinstance(card, dict) or card.get("format") != MAGIC:
        raise ModelFileError(
            f"{path}: expected format {MAGIC!r}, got "
            f"{card.get('format') if isinstance(card, dict) else type(card).__name__!r}"
        )
    if card.get("format_version") != FORMAT_VERSION:
        raise ModelFileError(
            f"{path}: expected format version {FORMAT_VERSION}, got "
            f"{card.get('format_version')!r}"
        )
    f = des.unpack() if card["main"] == "F" else main
    metric = des.unpack() if card.get("has_metric") else None
    return main, card, f, metric


def read_prediction_model(cls: type[PredictionModel], path: str | os.PathLike) -> PredictionModel:
    """Read a file written by :func:`save_prediction_model` as an instance of ``cls``.

    Raises
    ------
    ModelFileError
        If the file is missing, truncated, corrupt or not written by :meth:`save`.
    """
    path = resolve(path)
    finish_interrupted(path)  # a killed save of the pair completes first
    if not path.is_file():
        raise ModelFileError(f"{path}: expected an exported model file, found none")
    head = path.read_bytes()[:64]
    if not head.strip():
        raise ModelFileError(f"{path}: expected a CasADi serialised model, got an empty file")
    try:
        main, card, f, metric = _unpack(path)
        model = cls(
            f,
            state_names=card["state_names"],
            input_names=card["input_names"],
            state_units=card["state_units"],
            input_units=card["input_units"],
            n_exogenous=card["n_exogenous"],
            metric=metric,
            card={k: v for k, v in card.items() if k not in _DERIVED},
        )
    except ModelFileError:
        raise
    except (RuntimeError, ValueError, KeyError, TypeError, MemoryError) as exc:
        raise ModelFileError(
            f"{path}: expected a file written by PredictionModel.save, could not read it: "
            f"{str(exc).splitlines()[-1] if str(exc) else type(exc).__name__}"
        ) from exc
    if card["main"] == "F" and all(k in card for k in ("ts", "method", "substeps")):
        model.cache_discrete(main, float(card["ts"]), card["method"], int(card["substeps"]))
    return model
