"""``to_casadi``: a torch dynamics model or a physics plant as a :class:`PredictionModel`.

Torch models export through their own CasADi form, ``casadi_normalized(xn, un)`` (and, for
models with a learned metric, ``casadi_metric_normalized(z)``), written next to
``f_normalized`` in :mod:`icndm_mpc.nn`; the normalisation and ``dx_scale`` are folded in here.
A user model without such a method can register a handler (:func:`register_exporter`). Plants
export through :meth:`~icndm_mpc.plants.base.System.casadi_f`.

torch is imported only when a torch model is translated.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from icndm_mpc._core.errors import ConfigError, ExportError
from icndm_mpc._core.io import jsonable
from icndm_mpc.export.prediction import GeneratedCode, PredictionModel
from icndm_mpc.nn.casadi_layers import Sym

__all__ = [
    "DEFAULT_SYMBOLIC",
    "EXPORTERS",
    "METRIC_EXPORTERS",
    "export_checkpoint",
    "register_exporter",
    "register_metric_exporter",
    "to_casadi",
]

#: Symbolic type of neural exports unless told otherwise. MX (dense products with constant
#: matrices, ~100 VM instructions for the RK4 step Jacobian of the PMSM-size 2x32 tanh network)
#: was measured 1.5-3x faster than SX (~40k scalar instructions) for eval and Jacobian, single and
#: ``Function.map``; see ``benchmarks/export_speed.py``.
DEFAULT_SYMBOLIC = "MX"

#: ``model_type`` -> handler ``(model, xn, un) -> f_normalized(xn, un)`` as a CasADi column, for
#: models without a ``casadi_normalized`` method (a registered handler takes precedence).
EXPORTERS: dict[str, Callable[[Any, Sym, Sym], Sym]] = {}
#: ``model_type`` -> handler ``(model, x) -> M(x)`` (n x n, physical ``x``), likewise.
METRIC_EXPORTERS: dict[str, Callable[[Any, Sym], Sym]] = {}


def register_exporter(model_type: str) -> Callable:
    """Decorator registering the CasADi handler of a torch model type.

    The handler receives the (float64) torch module and the normalised CasADi columns
    ``xn`` (n, 1), ``un`` (m, 1) and returns ``f_normalized(xn, un)`` (n, 1); the
    normalisation and ``dx_scale`` are folded in by :func:`to_casadi`. Raise
    :class:`~icndm_mpc._core.errors.ExportError` for configurations that cannot be exported. The
    package's own models need none: they carry a ``casadi_normalized`` method.

    Examples
    --------
    >>> @register_exporter("residual")                  # doctest: +SKIP
    ... def _residual(model, xn, un):
    ...     return -xn + mlp_to_casadi(model.net, ca.vertcat(xn, un))
    """

    def deco(fn: Callable[[Any, Sym, Sym], Sym]) -> Callable[[Any, Sym, Sym], Sym]:
        EXPORTERS[model_type] = fn
        return fn

    return deco


def register_metric_exporter(model_type: str) -> Callable:
    """Decorator registering the handler ``(model, x) -> M(x)`` of a model's metric."""

    def deco(fn: Callable[[Any, Sym], Sym]) -> Callable[[Any, Sym], Sym]:
        METRIC_EXPORTERS[model_type] = fn
        return fn

    return deco


def _sym_type(symbolic: str | None) -> type:
    symbolic = DEFAULT_SYMBOLIC if symbolic is None else symbolic
    if symbolic not in ("SX", "MX"):
        raise ConfigError(f"symbolic: expected 'SX' or 'MX', got {symbolic!r}")
    return ca.SX if symbolic == "SX" else ca.MX


def _meta_of(model: Any) -> dict[str, Any]:
    """Names/units a loaded model may carry (``card`` or ``meta`` attribute), else empty."""
    for attr in ("card", "meta"):
        meta = getattr(model, attr, None)
        if isinstance(meta, dict):
            return meta
    return {}


def _exogenous(meta: dict[str, Any]) -> int:
    exo = meta.get("n_exogenous", meta.get("exogenous_inputs", 0))
    return len(exo) if isinstance(exo, (list, tuple)) else int(exo or 0)


def _json_or_none(obj: Any) -> Any:
    try:
        return jsonable(obj)
    except TypeError:
        return None


def _check_scales(norm: Any, where: str) -> None:
    """The normalisation's scales are finite and positive, its means finite (a zero scale
    divides an input away: the model silently loses it)."""
    for key in ("x_std", "u_std", "dx_scale", "x_mean", "u_mean"):
        if key not in norm:
            continue
        v = np.asarray(norm[key], dtype=float)
        bad = ~np.isfinite(v) if key.endswith("mean") else ~(np.isfinite(v) & (v > 0))
        if bad.any():
            want = "finite" if key.endswith("mean") else "finite and > 0"
            raise ExportError(f"{where} normalisation {key}: expected {want} entries, got "
                              f"{v.tolist()} (entries {np.flatnonzero(bad).tolist()})")


def _field_and_metric(model: Any, sym: type) -> tuple[ca.Function, ca.Function | None]:
    """``f`` in physical units and the metric ``M(x)`` (or None) of a torch model."""
    from icndm_mpc.nn.base import DynamicsModel

    mtype = type(model).model_type
    has_form = type(model).casadi_normalized is not DynamicsModel.casadi_normalized
    if mtype not in EXPORTERS and not has_form:
        raise ExportError(
            f"model type {mtype!r} ({type(model).__name__}): expected a casadi_normalized "
            f"method or one of {sorted(EXPORTERS)} (registered CasADi exporters)"
        )
    n, m = model.n_states, model.n_inputs
    norm = model.normalization()
    _check_scales(norm, type(model).__name__)
    x, u = sym.sym("x", n), sym.sym("u", m)
    xn = (x - ca.DM(norm["x_mean"])) / ca.DM(norm["x_std"])
    un = (u - ca.DM(norm["u_mean"])) / ca.DM(norm["u_std"])
    fn = EXPORTERS[mtype](model, xn, un) if mtype in EXPORTERS else model.casadi_normalized(xn, un)
    if fn.shape != (n, 1):
        raise ExportError(f"{mtype} exporter: expected f_normalized ({n}, 1), got {fn.shape}")
    f = ca.Function("f", [x, u], [ca.DM(norm["dx_scale"]) * fn], ["x", "u"], ["xdot"])
    xm = sym.sym("x", n)
    if mtype in METRIC_EXPORTERS:
        mexpr = METRIC_EXPORTERS[mtype](model, xm)
    elif type(model).has_metric and hasattr(model, "casadi_metric_normalized"):
        # M(x) on z = (x - x_mean) / x_std, as the torch model's metric(x)
        mexpr = model.casadi_metric_normalized((xm - ca.DM(norm["x_mean"])) / ca.DM(norm["x_std"]))
    else:
        return f, None
    return f, ca.Function("M", [xm], [mexpr], ["x"], ["M"])


def _export_torch(model: Any, symbolic: str | None, names: dict[str, Any]) -> PredictionModel:
    from icndm_mpc.nn.base import DynamicsModel

    if not isinstance(model, DynamicsModel):
        raise ExportError(f"model: expected a DynamicsModel, got {type(model).__name__}")
    f, metric = _field_and_metric(model, _sym_type(symbolic))
    meta = _meta_of(model)
    card: dict[str, Any] = {
        "source": f"torch:{type(model).__name__}",
        "model_type": type(model).model_type,
        # the identity of the weights: a card's certificate and error bound must name it
        "weights_sha256": model.weights_sha256(),
    }
    hparams = _json_or_none(model.hparams())
    if hparams is not None:
        card["hparams"] = hparams
    kw = {
        k: names.get(k) if names.get(k) is not None else meta.get(k)
        for k in ("state_names", "input_names", "state_units", "input_units")
    }
    exo = names.get("n_exogenous")
    return PredictionModel(
        f,
        **kw,
        n_exogenous=_exogenous(meta) if exo is None else exo,
        metric=metric,
        card=card,
    )


def _export_system(system: Any, symbolic: str | None, names: dict[str, Any]) -> PredictionModel:
    cls = type(system).__name__
    # physics is scalar algebra: SX unless told otherwise (MX shines only for dense products)
    sym = _sym_type("SX" if symbolic is None else symbolic)
    x = sym.sym("x", system.n_states)
    u = sym.sym("u", system.n_inputs)
    xdot, info = system.casadi_f(x, u)
    f = ca.Function("f", [x, u], [xdot], ["x", "u"], ["xdot"])
    card = {"source": f"plant:{cls}", "system": system.name,
            "params": _json_or_none(system.params())}
    card.update(info)
    exo = names.get("n_exogenous")
    return PredictionModel(
        f,
        state_names=names.get("state_names") or system.state_names,
        input_names=names.get("input_names") or system.input_names,
        state_units=names.get("state_units") or system.state_units,
        input_units=names.get("input_units") or system.input_units,
        n_exogenous=system.n_exogenous if exo is None else exo,
        card=card,
    )


def to_casadi(
    obj: Any,
    *,
    symbolic: str | None = None,
    state_names: Sequence[str] | None = None,
    input_names: Sequence[str] | None = None,
    state_units: Sequence[str] | None = None,
    input_units: Sequence[str] | None = None,
    n_exogenous: int | None = None,
) -> PredictionModel:
    """Export a torch dynamics model or a physics plant to CasADi.

    Parameters
    ----------
    obj
        A :class:`~icndm_mpc.nn.base.DynamicsModel` with a CasADi form (a
        ``casadi_normalized`` method, or a handler in :data:`EXPORTERS`), or a plant
        (:class:`~icndm_mpc.plants.base.System`) with a :meth:`casadi_f` (``PMSMNominal``,
        ``PMSMTruth`` in current coordinates, ...).
    symbolic
        ``"SX"`` or ``"MX"``; default :data:`DEFAULT_SYMBOLIC` for torch models, ``"SX"`` for
        plants (scalar algebra).
    state_names, input_names, state_units, input_units, n_exogenous
        Override what the object carries (a torch model carries them in a ``card``/``meta``
        dict when loaded from a checkpoint, a plant as class attributes).

    Returns
    -------
    PredictionModel

    Raises
    ------
    ExportError
        For any other object, a model without a CasADi form or an unsupported layer.
    """
    names = {
        "state_names": state_names,
        "input_names": input_names,
        "state_units": state_units,
        "input_units": input_units,
        "n_exogenous": n_exogenous,
    }
    from icndm_mpc.plants.base import System

    if isinstance(obj, System):
        return _export_system(obj, symbolic, names)
    # a torch module can only exist once torch is imported: do not import it to find out
    torch = sys.modules.get("torch")
    if torch is not None and isinstance(obj, torch.nn.Module):
        return _export_torch(obj, symbolic, names)
    raise ExportError(
        f"to_casadi: expected a DynamicsModel (torch) or a System (plant), got "
        f"{type(obj).__name__}"
    )


def export_checkpoint(
    model_dir: str | os.PathLike,
    out: str | os.PathLike,
    ts: float,
    substeps: int = 1,
    *,
    method: str = "rk4",
    c_code: str | os.PathLike | None = None,
) -> tuple[PredictionModel, Path, GeneratedCode | None]:
    """Export a trained checkpoint folder: the discrete step ``F`` to ``out`` plus its card.

    Names, units and exogenous inputs come from the checkpoint's dataset metadata. This is what
    ``icndm-mpc export`` runs; ``casadi.Function.load(out)`` alone gives ``F(x, u)``.

    Parameters
    ----------
    model_dir
        A folder written by :func:`icndm_mpc.training.save_checkpoint`.
    out
        The ``.casadi`` file (the card goes to the ``.json`` beside it).
    ts, substeps, method
        As in :meth:`PredictionModel.discrete`.
    c_code
        Folder for generated and compiled C of ``F`` and ``FJ`` (none when ``None``).

    Returns
    -------
    tuple
        The :class:`PredictionModel`, the file written and the :class:`GeneratedCode` or None.
    """
    from icndm_mpc.training import load_checkpoint

    model, info = load_checkpoint(model_dir)
    meta = info.get("dataset_meta") or {}
    pm = to_casadi(
        model.double(),
        state_names=meta.get("state_names"),
        input_names=meta.get("input_names"),
        state_units=meta.get("state_units"),
        input_units=meta.get("input_units"),
        n_exogenous=_exogenous(meta),
    )
    pm.update_card(checkpoint=str(Path(model_dir)), system=meta.get("system"))
    path = pm.save(out, ts=ts, substeps=substeps, method=method)
    code = None if c_code is None else pm.generate_c(c_code, ts, substeps, method)
    return pm, path, code
