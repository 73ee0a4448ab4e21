"""Export of dynamics models to CasADi: the prediction-model provider of every controller.

:func:`to_casadi` turns a torch :class:`~icndm_mpc.nn.base.DynamicsModel` (MLP weights become
float64 constant matrices) or a physics plant (:class:`~icndm_mpc.systems.base.System`) into a
:class:`PredictionModel`: the continuous ``f(x, u)``, the discrete RK4 step ``F(x, u)``, its
Jacobians, the ICNDM metric, all in physical units with the normalisation folded in. No torch is
needed at run time: :meth:`PredictionModel.save` writes a file that ``casadi.Function.load`` reads.

Torch models are rebuilt by a handler per ``model_type`` (see :func:`register_exporter`), which
maps the module's submodules with :func:`mlp_to_casadi`; plants by a handler per class name (see
:func:`register_system_exporter`).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from icndm_mpc._validate import positive
from icndm_mpc.errors import ConfigError, ExportError, ModelFileError, ShapeError

__all__ = [
    "PredictionModel",
    "GeneratedCode",
    "to_casadi",
    "mlp_to_casadi",
    "load_prediction_model",
    "export_checkpoint",
    "register_exporter",
    "register_metric_exporter",
    "register_system_exporter",
    "EXPORTERS",
    "METRIC_EXPORTERS",
    "SYSTEM_EXPORTERS",
    "DEFAULT_SYMBOLIC",
    "METHODS",
    "FORMAT_VERSION",
]

#: Symbolic type of neural exports unless told otherwise. MX (dense products with constant
#: matrices, ~100 VM instructions for the RK4 step Jacobian of the PMSM-size 2x32 tanh network)
#: was measured 1.5-3x faster than SX (~40k scalar instructions) for eval and Jacobian, single and
#: ``Function.map``; see ``benchmarks/export_speed.py``.
DEFAULT_SYMBOLIC = "MX"

#: Integration methods of :meth:`PredictionModel.discrete`.
METHODS = ("rk4", "euler")

#: Version of the file written by :meth:`PredictionModel.save`.
FORMAT_VERSION = 1

_MAGIC = "icndm-mpc/prediction-model"

Sym = Any  # casadi.SX or casadi.MX expression

#: ``model_type`` -> handler ``(model, xn, un) -> f_normalized(xn, un)`` as a CasADi column.
EXPORTERS: dict[str, Callable[[Any, Sym, Sym], Sym]] = {}
#: ``model_type`` -> handler ``(model, x) -> M(x)`` (n x n, physical ``x``).
METRIC_EXPORTERS: dict[str, Callable[[Any, Sym], Sym]] = {}
#: plant class name -> handler ``(system, x, u) -> (xdot, info)``; ``info`` may set
#: ``n_exogenous`` and extra card entries.
SYSTEM_EXPORTERS: dict[str, Callable[[Any, Sym, Sym], tuple[Sym, dict[str, Any]]]] = {}


def register_exporter(model_type: str) -> Callable:
    """Decorator registering the CasADi handler of a torch model type.

    The handler receives the (float64) torch module and the normalised CasADi columns
    ``xn`` (n, 1), ``un`` (m, 1) and returns ``f_normalized(xn, un)`` (n, 1); the
    normalisation and ``dx_scale`` are folded in by :func:`to_casadi`. Raise
    :class:`~icndm_mpc.errors.ExportError` for configurations that cannot be exported.

    Examples
    --------
    >>> @register_exporter("node")                      # doctest: +SKIP
    ... def _node(model, xn, un):
    ...     return mlp_to_casadi(model.net, ca.vertcat(xn, un))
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


def register_system_exporter(class_name: str) -> Callable:
    """Decorator registering the handler ``(system, x, u) -> (xdot, info)`` of a plant class."""

    def deco(fn: Callable) -> Callable:
        SYSTEM_EXPORTERS[class_name] = fn
        return fn

    return deco


# --------------------------------------------------------------------------------------------
# MLP -> CasADi
# --------------------------------------------------------------------------------------------


def _np64(t: Any) -> np.ndarray:
    return t.detach().cpu().double().numpy()


def _layer_to_casadi(layer: Any, z: Sym, where: str) -> Sym:
    from torch import nn  # torch only at export time

    if isinstance(layer, nn.Sequential):
        for j, sub in enumerate(layer):
            z = _layer_to_casadi(sub, z, f"{where}.{j}")
        return z
    # exact class checks: a subclass may override forward
    kind = type(layer)
    if kind is nn.Linear:
        w = _np64(layer.weight)
        if z.shape != (w.shape[1], 1):
            raise ShapeError(f"{where} (Linear): expected input ({w.shape[1]}, 1), got {z.shape}")
        out = ca.mtimes(ca.DM(w), z)
        if layer.bias is not None:
            out = out + ca.DM(_np64(layer.bias).reshape(-1, 1))
        return out
    if kind is nn.Tanh:
        return ca.tanh(z)
    if kind is nn.Sigmoid:
        return 1.0 / (1.0 + ca.exp(-z))
    if kind is nn.SiLU:
        return z / (1.0 + ca.exp(-z))
    if kind is nn.ReLU:
        return ca.fmax(z, 0.0)
    if kind is nn.Identity:
        return z
    if kind is nn.Softplus:
        # torch: x where beta * x > threshold, else log1p(exp(beta * x)) / beta
        beta, threshold = float(layer.beta), float(layer.threshold)
        bz = beta * z
        return ca.if_else(bz > threshold, z, ca.log1p(ca.exp(bz)) / beta)
    raise ExportError(
        f"{where}: layer {kind.__name__} cannot be exported to CasADi; expected nn.Linear or one "
        "of the activations of icndm_mpc.nn.mlp.ACTIVATIONS (Tanh, SiLU, Softplus, ReLU, "
        "Sigmoid, Identity)"
    )


def mlp_to_casadi(seq: Any, z: Sym, name: str = "mlp") -> Sym:
    """Evaluate an ``nn.Sequential`` of ``Linear`` + activations on a CasADi column.

    Parameters
    ----------
    seq
        A torch ``nn.Sequential`` as built by :func:`icndm_mpc.nn.mlp.mlp` (nested
        ``Sequential`` allowed). Weights are copied as float64 constant matrices.
    z
        Input column (n_in, 1), ``casadi.SX`` or ``casadi.MX``.
    name
        Name of the network in error messages.

    Returns
    -------
    casadi.SX or casadi.MX
        Output column (n_out, 1), same symbolic type as ``z``.

    Raises
    ------
    ExportError
        On a layer other than ``Linear`` and the activations in ``ACTIVATIONS``, naming it.
    ShapeError
        If ``z`` does not fit the first layer.
    """
    from torch import nn

    if not isinstance(seq, nn.Module):
        raise ExportError(f"{name}: expected a torch nn.Module, got {type(seq).__name__}")
    return _layer_to_casadi(seq, z, name)


# --------------------------------------------------------------------------------------------
# PredictionModel
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GeneratedCode:
    """C code of the discrete step, compiled and loaded (see :meth:`PredictionModel.generate_c`).

    Attributes
    ----------
    F, FJ
        ``casadi.external`` Functions with the signatures of :meth:`PredictionModel.discrete`
        and :meth:`PredictionModel.jacobians`.
    source, library
        The generated C file and the shared library.
    compiled
        True when this call ran the compiler, False when a cached library was reused.
    """

    F: ca.Function
    FJ: ca.Function
    source: Path
    library: Path
    compiled: bool


def _check_names(names: Sequence[str] | None, n: int, what: str, default: str) -> tuple[str, ...]:
    if names is None:
        return tuple(f"{default}{i}" for i in range(n))
    names = tuple(str(s) for s in names)
    if len(names) != n:
        raise ShapeError(f"{what}: expected {n} entries, got {len(names)} ({list(names)})")
    return names


def _check_substeps(substeps: Any) -> int:
    if isinstance(substeps, bool) or not isinstance(substeps, (int, np.integer)) or substeps < 1:
        raise ConfigError(f"substeps: expected an integer >= 1, got {substeps!r}")
    return int(substeps)


class PredictionModel:
    """A dynamics model as CasADi Functions in physical units.

    Parameters
    ----------
    f
        ``casadi.Function('f', [x, u], [xdot])`` with ``x`` (n, 1) and ``u`` (m, 1).
    state_names, input_names
        Names (default ``x0..``, ``u0..``).
    state_units, input_units
        Units (default ``""``).
    n_exogenous
        Number of trailing entries of ``u`` that are measured, not decided (PMSM: 1, omega_e).
    metric
        ``casadi.Function('M', [x], [M])`` (ICNDM) or ``None``.
    card
        JSON-serialisable description (source model, hyper-parameters, ...).

    Notes
    -----
    Discrete steps, Jacobians and compiled C code are cached per ``(ts, method, substeps)``, so
    controllers may ask for them repeatedly at no cost.
    """

    def __init__(
        self,
        f: ca.Function,
        *,
        state_names: Sequence[str] | None = None,
        input_names: Sequence[str] | None = None,
        state_units: Sequence[str] | None = None,
        input_units: Sequence[str] | None = None,
        n_exogenous: int = 0,
        metric: ca.Function | None = None,
        card: dict[str, Any] | None = None,
    ) -> None:
        if not isinstance(f, ca.Function) or f.n_in() != 2 or f.n_out() != 1:
            raise ExportError(f"f: expected a casadi.Function (x, u) -> (xdot,), got {f!r}")
        n, m = f.size1_in(0), f.size1_in(1)
        if f.size2_in(0) != 1 or f.size2_in(1) != 1 or f.size_out(0) != (n, 1):
            raise ShapeError(
                f"f: expected inputs ({n}, 1), ({m}, 1) and output ({n}, 1), got "
                f"{f.size_in(0)}, {f.size_in(1)} -> {f.size_out(0)}"
            )
        if metric is not None and (
            not isinstance(metric, ca.Function)
            or metric.n_in() != 1
            or metric.size_in(0) != (n, 1)
            or metric.size_out(0) != (n, n)
        ):
            raise ShapeError(f"metric: expected a casadi.Function x ({n}, 1) -> ({n}, {n})")
        if isinstance(n_exogenous, bool) or not 0 <= int(n_exogenous) <= m:
            raise ConfigError(f"n_exogenous: expected an integer in [0, {m}], got {n_exogenous!r}")
        self.f = f
        self.metric = metric
        self.n_states = int(n)
        self.n_inputs = int(m)
        self.n_exogenous = int(n_exogenous)
        self.state_names = _check_names(state_names, n, "state_names", "x")
        self.input_names = _check_names(input_names, m, "input_names", "u")
        self.state_units = (
            ("",) * n if state_units is None else _check_names(state_units, n, "state_units", "")
        )
        self.input_units = (
            ("",) * m if input_units is None else _check_names(input_units, m, "input_units", "")
        )
        self._extra = dict(card or {})
        self._cache: dict[Any, ca.Function] = {}
        self._c_cache: dict[tuple, GeneratedCode] = {}
        self._hash: str | None = None

    # -- description ---------------------------------------------------------------------------
    @property
    def symbolic(self) -> str:
        """``"SX"`` or ``"MX"``: the symbolic type of :attr:`f`."""
        return "SX" if self.f.is_a("SXFunction") else "MX"

    @property
    def hash(self) -> str:
        """Hex digest of the serialised ``f`` and metric (identifies the model)."""
        if self._hash is None:
            h = hashlib.sha256(self.f.serialize().encode())
            if self.metric is not None:
                h.update(self.metric.serialize().encode())
            self._hash = h.hexdigest()[:20]
        return self._hash

    @property
    def card(self) -> dict[str, Any]:
        """JSON-serialisable description: names, units, dimensions, origin, hash."""
        card = dict(self._extra)
        card.update(
            state_names=list(self.state_names),
            input_names=list(self.input_names),
            state_units=list(self.state_units),
            input_units=list(self.input_units),
            n_states=self.n_states,
            n_inputs=self.n_inputs,
            n_exogenous=self.n_exogenous,
            has_metric=self.metric is not None,
            symbolic=self.symbolic,
            model_hash=self.hash,
            casadi_version=ca.__version__,
        )
        return card

    def __repr__(self) -> str:
        src = self._extra.get("source", "?")
        return (
            f"PredictionModel({src}: x={list(self.state_names)}, u={list(self.input_names)}, "
            f"n_exogenous={self.n_exogenous}, metric={self.metric is not None})"
        )

    # -- discrete step -------------------------------------------------------------------------
    def _sx_f(self) -> ca.Function:
        """``f`` as an SX Function (MX expanded), for code generation."""
        if "f_sx" not in self._cache:
            self._cache["f_sx"] = self.f if self.symbolic == "SX" else self.f.expand()
        return self._cache["f_sx"]

    @staticmethod
    def _step_expr(
        f: ca.Function, x: Sym, u: Sym, ts: float, method: str, substeps: int
    ) -> Sym:
        h = ts / substeps
        for _ in range(substeps):
            k1 = f(x, u)
            if method == "euler":
                x = x + h * k1
                continue
            k2 = f(x + (0.5 * h) * k1, u)
            k3 = f(x + (0.5 * h) * k2, u)
            k4 = f(x + h * k3, u)
            x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        return x

    def _key(self, ts: float, method: str, substeps: Any) -> tuple[float, str, int]:
        ts = positive(ts, "ts")
        if method not in METHODS:
            raise ConfigError(f"method: expected one of {list(METHODS)}, got {method!r}")
        return ts, method, _check_substeps(substeps)

    def _build(self, kind: str, ts: float, method: str, substeps: int, sx: bool) -> ca.Function:
        """Build (and cache) ``F``, ``FJ``, ``fJ`` in the model's symbolic type or in SX."""
        key = (kind, ts, method, substeps, sx)
        if key in self._cache:
            return self._cache[key]
        f = self._sx_f() if sx else self.f
        sym = ca.SX if sx or self.symbolic == "SX" else ca.MX
        n, m = self.n_states, self.n_inputs
        x, u = sym.sym("x", n), sym.sym("u", m)
        opts = {"cse": True} if sym is ca.SX else {}
        if kind == "F":
            xn = self._step_expr(f, x, u, ts, method, substeps)
            fun = ca.Function("F", [x, u], [xn], ["x", "u"], ["x_next"], opts)
        else:
            # one Jacobian in the stacked [x; u] shares the sweeps between A and B (measured
            # ~1.5-2x faster than two separate jacobian calls)
            z = sym.sym("z", n + m)
            out = f(z[:n], z[n:]) if kind == "fJ" else self._step_expr(
                f, z[:n], z[n:], ts, method, substeps
            )
            jac = ca.jacobian(out, z)
            inner = ca.Function("FJ_z", [z], [out, jac[:, :n], jac[:, n:]], opts)
            names = ["xdot", "A", "B"] if kind == "fJ" else ["x_next", "A", "B"]
            fun = ca.Function(kind, [x, u], inner(ca.vertcat(x, u)), ["x", "u"], names, opts)
        self._cache[key] = fun
        return fun

    def discrete(self, ts: float, method: str = "rk4", substeps: int = 1) -> ca.Function:
        """The discrete step with the input held over one sample.

        Parameters
        ----------
        ts
            Sample time in seconds.
        method
            ``"rk4"`` (classical Runge-Kutta) or ``"euler"``.
        substeps
            Integration steps per sample.

        Returns
        -------
        casadi.Function
            ``F(x (n, 1), u (m, 1)) -> x_next (n, 1)``, inputs named ``x`` and ``u``.
        """
        return self._build("F", *self._key(ts, method, substeps), sx=False)

    step = discrete  # DESIGN.md name of the same thing

    def jacobians(self, ts: float, substeps: int = 1, method: str = "rk4") -> ca.Function:
        """The discrete step and its Jacobians in one Function.

        Returns
        -------
        casadi.Function
            ``FJ(x, u) -> (x_next, A, B)`` with ``A = dx_next/dx`` (n, n) and
            ``B = dx_next/du`` (n, m), all inputs including the exogenous ones.
        """
        return self._build("FJ", *self._key(ts, method, substeps), sx=False)

    def continuous_jacobians(self) -> ca.Function:
        """``fJ(x, u) -> (xdot, A = df/dx, B = df/du)`` of the continuous vector field."""
        return self._build("fJ", 1.0, "rk4", 1, sx=False)

    # -- files ---------------------------------------------------------------------------------
    def save(
        self,
        path: str | os.PathLike,
        ts: float | None = None,
        substeps: int = 1,
        method: str = "rk4",
    ) -> Path:
        """Write the model with CasADi's serialisation plus a JSON card.

        The file's first object is the main Function, so ``casadi.Function.load(path)`` alone
        returns it: the discrete step ``F(x, u)`` when ``ts`` is given, else the continuous
        ``f(x, u)``. The card (names, units, ts, ...) follows inside the file and is also written
        beside it as ``<path without suffix>.json`` for people and other tools.

        Returns
        -------
        pathlib.Path
            The file written.
        """
        path = Path(path)
        card = self.card
        card.update(format=_MAGIC, format_version=FORMAT_VERSION)
        if ts is not None:
            ts, method, substeps = self._key(ts, method, substeps)
            main = self.discrete(ts, method, substeps)
            card.update(main="F", ts=ts, method=method, substeps=substeps)
        else:
            main = self.f
            card.update(main="f")
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        try:
            ser = ca.FileSerializer(str(tmp))
            ser.pack(main)
            ser.pack(json.dumps(card))
            if ts is not None:
                ser.pack(self.f)
            if self.metric is not None:
                ser.pack(self.metric)
            del ser  # flushes and closes the file
            os.replace(tmp, path)
            # the card beside it, also through a temporary file (never half-written)
            side = path.with_suffix(".json")
            tmp = side.with_name(side.name + ".tmp")
            tmp.write_text(json.dumps(card, indent=2) + "\n")
            os.replace(tmp, side)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> PredictionModel:
        """Read a file written by :meth:`save`.

        Raises
        ------
        ModelFileError
            If the file is missing, truncated, corrupt or not written by :meth:`save`.
        """
        path = Path(path)
        if not path.is_file():
            raise ModelFileError(f"{path}: expected an exported model file, found none")
        head = path.read_bytes()[:64]
        if not head.strip():
            raise ModelFileError(f"{path}: expected a CasADi serialised model, got an empty file")
        try:
            des = ca.FileDeserializer(str(path))
            main = des.unpack()
            text = des.unpack()
            if not isinstance(main, ca.Function) or not isinstance(text, str):
                raise ModelFileError(
                    f"{path}: expected a Function and a card, got {type(main).__name__}, "
                    f"{type(text).__name__}"
                )
            card = json.loads(text)
            if not isinstance(card, dict) or card.get("format") != _MAGIC:
                raise ModelFileError(
                    f"{path}: expected format {_MAGIC!r}, got "
                    f"{card.get('format') if isinstance(card, dict) else type(card).__name__!r}"
                )
            if card.get("format_version") != FORMAT_VERSION:
                raise ModelFileError(
                    f"{path}: expected format version {FORMAT_VERSION}, got "
                    f"{card.get('format_version')!r}"
                )
            f = des.unpack() if card["main"] == "F" else main
            metric = des.unpack() if card.get("has_metric") else None
            skip = {
                "state_names", "input_names", "state_units", "input_units", "n_states",
                "n_inputs", "n_exogenous", "has_metric", "symbolic", "model_hash",
                "casadi_version", "format", "format_version", "main", "ts", "method", "substeps",
            }
            model = cls(
                f,
                state_names=card["state_names"],
                input_names=card["input_names"],
                state_units=card["state_units"],
                input_units=card["input_units"],
                n_exogenous=card["n_exogenous"],
                metric=metric,
                card={k: v for k, v in card.items() if k not in skip},
            )
        except ModelFileError:
            raise
        except (RuntimeError, ValueError, KeyError, TypeError, MemoryError) as exc:
            raise ModelFileError(
                f"{path}: expected a file written by PredictionModel.save, could not read it: "
                f"{str(exc).splitlines()[-1] if str(exc) else type(exc).__name__}"
            ) from exc
        if card["main"] == "F" and all(k in card for k in ("ts", "method", "substeps")):
            key = ("F", float(card["ts"]), card["method"], int(card["substeps"]), False)
            model._cache[key] = main
        return model

    # -- C code --------------------------------------------------------------------------------
    def generate_c(
        self,
        directory: str | os.PathLike,
        ts: float,
        substeps: int = 1,
        method: str = "rk4",
        *,
        expand: bool = False,
        compiler: str = "gcc",
        flags: Sequence[str] = ("-O3", "-shared", "-fPIC"),
    ) -> GeneratedCode:
        """Generate C for ``F`` and ``FJ``, compile it and load it with ``casadi.external``.

        The library is named by a hash of the model, ``ts``, ``method``, ``substeps``,
        ``expand``, the flags and the CasADi version; a library already in ``directory`` (or
        built earlier in this process) is reused without recompiling.

        Parameters
        ----------
        directory
            Where the ``.c`` and ``.so`` files go (created if missing).
        ts, substeps, method
            As in :meth:`discrete`.
        expand
            Generate from the SX expansion of an MX model: straight-line code, measured about
            1.3-2x faster at run time for the 2x32 tanh PMSM network but ~40x slower to compile
            (16 s instead of 0.4 s at one substep, growing with ``substeps``). SX models
            (plants) always give straight-line code.
        compiler, flags
            The C compiler and its flags.

        Raises
        ------
        ExportError
            If the compiler is missing or fails.
        """
        ts, method, substeps = self._key(ts, method, substeps)
        directory = Path(directory)
        sx = bool(expand) or self.symbolic == "SX"
        settings = json.dumps(
            [self.hash, repr(ts), method, substeps, sx, list(flags), ca.__version__]
        )
        name = "icndm_" + hashlib.sha256(settings.encode()).hexdigest()[:16]
        key = (str(directory.resolve()), name)
        if key in self._c_cache and self._c_cache[key].library.exists():
            cached = self._c_cache[key]
            return GeneratedCode(cached.F, cached.FJ, cached.source, cached.library, False)
        directory.mkdir(parents=True, exist_ok=True)
        source, library = directory / f"{name}.c", directory / f"{name}.so"
        compiled = False
        if not library.exists():
            if shutil.which(compiler) is None:
                raise ExportError(f"generate_c: expected the C compiler {compiler!r}, not found")
            with tempfile.TemporaryDirectory(dir=directory) as tmp:
                gen = ca.CodeGenerator(f"{name}.c", {"with_header": False})
                gen.add(self._build("F", ts, method, substeps, sx=sx))
                gen.add(self._build("FJ", ts, method, substeps, sx=sx))
                gen.generate(tmp + os.sep)
                tmp_lib = Path(tmp) / f"{name}.so"
                proc = subprocess.run(
                    [compiler, *flags, str(Path(tmp) / f"{name}.c"), "-o", str(tmp_lib), "-lm"],
                    capture_output=True,
                    text=True,
                    timeout=600,
                    check=False,
                )
                if proc.returncode != 0:
                    raise ExportError(
                        f"generate_c: expected {compiler} to compile {name}.c, it failed with "
                        f"code {proc.returncode}: {proc.stderr.strip()[-500:]}"
                    )
                os.replace(Path(tmp) / f"{name}.c", source)
                os.replace(tmp_lib, library)  # atomic: concurrent callers see all or nothing
            compiled = True
        code = GeneratedCode(
            ca.external("F", str(library)),
            ca.external("FJ", str(library)),
            source,
            library,
            compiled,
        )
        self._c_cache[key] = code
        return code


def load_prediction_model(path: str | os.PathLike) -> PredictionModel:
    """Read a file written by :meth:`PredictionModel.save` (same as ``PredictionModel.load``)."""
    return PredictionModel.load(path)


# --------------------------------------------------------------------------------------------
# to_casadi
# --------------------------------------------------------------------------------------------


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


def _export_torch(
    model: Any, symbolic: str | None, names: dict[str, Any]
) -> PredictionModel:
    from icndm_mpc.nn.base import DynamicsModel

    if not isinstance(model, DynamicsModel):
        raise ExportError(f"model: expected a DynamicsModel, got {type(model).__name__}")
    mtype = type(model).model_type
    if mtype not in EXPORTERS:
        raise ExportError(
            f"model type {mtype!r} ({type(model).__name__}): expected one of "
            f"{sorted(EXPORTERS)} (registered CasADi exporters)"
        )
    sym = _sym_type(symbolic)
    n, m = model.n_states, model.n_inputs
    norm = model.normalization()
    x = sym.sym("x", n)
    u = sym.sym("u", m)
    xn = (x - ca.DM(norm["x_mean"])) / ca.DM(norm["x_std"])
    un = (u - ca.DM(norm["u_mean"])) / ca.DM(norm["u_std"])
    fn = EXPORTERS[mtype](model, xn, un)
    if fn.shape != (n, 1):
        raise ExportError(f"{mtype} exporter: expected f_normalized ({n}, 1), got {fn.shape}")
    xdot = ca.DM(norm["dx_scale"]) * fn
    f = ca.Function("f", [x, u], [xdot], ["x", "u"], ["xdot"])
    metric = None
    if mtype in METRIC_EXPORTERS:
        xm = sym.sym("x", n)
        mexpr = METRIC_EXPORTERS[mtype](model, xm)
        metric = ca.Function("M", [xm], [mexpr], ["x"], ["M"])
    meta = _meta_of(model)
    card: dict[str, Any] = {
        "source": f"torch:{type(model).__name__}",
        "model_type": mtype,
    }
    try:
        card["hparams"] = json.loads(json.dumps(model.hparams()))
    except (TypeError, ValueError):
        pass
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
    try:
        params = json.loads(json.dumps(system.params()))
    except (TypeError, ValueError):
        params = None
    card = {"source": f"plant:{cls}", "system": system.name, "params": params}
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
        A :class:`~icndm_mpc.nn.base.DynamicsModel` with a registered ``model_type`` (see
        :data:`EXPORTERS`), or a plant (:class:`~icndm_mpc.systems.base.System`) with a
        registered CasADi form (:data:`SYSTEM_EXPORTERS`: ``PMSMNominal``, ``PMSMTruth`` in
        current coordinates).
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
        For any other object, an unregistered model type or an unsupported layer.
    """
    names = {
        "state_names": state_names,
        "input_names": input_names,
        "state_units": state_units,
        "input_units": input_units,
        "n_exogenous": n_exogenous,
    }
    from icndm_mpc.systems.base import System

    if isinstance(obj, System):
        return _export_system(obj, symbolic, names)
    try:
        from torch import nn
    except ImportError:  # pragma: no cover - torch is a dependency
        nn = None
    if nn is not None and isinstance(obj, nn.Module):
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
    pm._extra.update(checkpoint=str(Path(model_dir)), system=meta.get("system"))
    path = pm.save(out, ts=ts, substeps=substeps, method=method)
    code = None if c_code is None else pm.generate_c(c_code, ts, substeps, method)
    return pm, path, code


# --------------------------------------------------------------------------------------------
# Handlers: torch models
# --------------------------------------------------------------------------------------------


def _row_major(vec: Sym, rows: int, cols: int) -> Sym:
    """torch's ``reshape(rows, cols)`` of a column (CasADi reshapes column-major)."""
    return ca.reshape(vec, cols, rows).T


def _icndm_flux_jacobian(model: Any, xn: Sym) -> tuple[Sym, Sym, Sym]:
    # as ICNDM.flux_jacobian: q, lam = h(q), J = dh/dq
    norm = model.normalization()
    s = float(norm["x_std"].mean())
    q = (ca.DM(norm["x_mean"]) + ca.DM(norm["x_std"]) * xn) / s
    c = _np64(model.flux_c)
    w = _np64(model.flux_w)
    big_q = c @ c.T + float(model.metric_eps) * np.eye(model.n_states)
    th = ca.tanh(ca.mtimes(ca.DM(w), q) + ca.DM(_np64(model.flux_b)))
    lam = ca.mtimes(ca.DM(big_q), q) + ca.mtimes(ca.DM(w.T), th)
    jac = ca.DM(big_q) + ca.mtimes(ca.DM(w.T), ca.mtimes(ca.diag(1 - th**2), ca.DM(w)))
    return q, lam, jac


def _icndm_flux(model: Any, xn: Sym, un: Sym) -> Sym:
    # as ICNDM._flux_field
    q, lam, jac = _icndm_flux_jacobian(model, xn)
    rot = _np64(model.flux_rot)
    skew = rot - np.transpose(rot, (0, 2, 1))
    k = ca.DM(skew[0])
    for j in range(skew.shape[0] - 1):
        k = k + un[j] * ca.DM(skew[j + 1])
    e = ca.vertcat(un, mlp_to_casadi(model.encoder, un, "encoder"))
    rhs = (-_softplus(model.flux_rho) * q + ca.mtimes(k, lam)
           + mlp_to_casadi(model.flux_gain, e, "flux_gain"))
    dq = _spd_solve(jac, rhs)
    norm = model.normalization()
    rate = float(np.max(norm["dx_scale"] / norm["x_std"]))
    return float(norm["x_std"].mean()) * rate * dq / ca.DM(norm["dx_scale"])


def _spd_solve(a: Sym, b: Sym) -> Sym:
    """``a^-1 b`` for a symmetric positive definite ``a`` by an unrolled Cholesky factorisation.

    Plain arithmetic, so the graph expands to SX and generates C (CasADi's linear-solver nodes
    allow one or the other); no pivoting is needed for an SPD matrix.
    """
    n = a.shape[0]
    low = [[None] * n for _ in range(n)]
    for i in range(n):
        for j in range(i + 1):
            acc = a[i, j] - sum((low[i][k] * low[j][k] for k in range(j)), 0)
            low[i][j] = ca.sqrt(acc) if i == j else acc / low[j][j]
    y = []
    for i in range(n):
        y.append((b[i] - sum((low[i][k] * y[k] for k in range(i)), 0)) / low[i][i])
    x = [None] * n
    for i in reversed(range(n)):
        x[i] = (y[i] - sum((low[k][i] * x[k] for k in range(i + 1, n)), 0)) / low[i][i]
    return ca.vertcat(*x)


def _softplus(p: Any) -> float:
    """``softplus`` of a scalar torch parameter, in float64."""
    return float(np.logaddexp(0.0, float(p.detach().double())))


@register_exporter("icndm")
def _icndm(model: Any, xn: Sym, un: Sym) -> Sym:
    if getattr(model, "flux_units", 0):
        return _icndm_flux(model, xn, un)
    e = mlp_to_casadi(model.encoder, un, "encoder")
    if not getattr(model, "bilinear", False):
        return mlp_to_casadi(model.field, ca.vertcat(xn, e), "field")
    # as ICNDM.f_normalized: e = [skip(un), encoder(un)], phi = [xn, tanh(features(xn))],
    # + A0 phi + sum_j e_j W_j phi
    e = ca.vertcat(mlp_to_casadi(model.skip, un, "skip"), e)
    out = mlp_to_casadi(model.field, ca.vertcat(xn, e), "field")
    phi = xn
    if getattr(model, "bilinear_features", 0):
        phi = ca.vertcat(xn, ca.tanh(mlp_to_casadi(model.features, xn, "features")))
    out = out + ca.mtimes(ca.DM(_np64(model.lin)), phi)
    bil = _np64(model.bil)
    for j in range(bil.shape[0]):
        out = out + e[j] * ca.mtimes(ca.DM(bil[j]), phi)
    return out


@register_metric_exporter("icndm")
def _icndm_metric(model: Any, x: Sym) -> Sym:
    # M(x) = L(z) L(z)^T + eps I on z = (x - x_mean) / x_std, as ICNDM.metric
    n = model.n_states
    norm = model.normalization()
    z = (x - ca.DM(norm["x_mean"])) / ca.DM(norm["x_std"])
    if getattr(model, "flux_units", 0):  # the induced metric (J D)^T (J D)
        jd = ca.mtimes(_icndm_flux_jacobian(model, z)[2],
                       ca.diag(ca.DM(norm["x_std"] / norm["x_std"].mean())))
        return ca.mtimes(jd.T, jd)
    vec = mlp_to_casadi(model.metric_net, z, "metric_net")
    rows = model._tril_rows.tolist()
    cols = model._tril_cols.tolist()
    entries = {(r, c): vec[k] for k, (r, c) in enumerate(zip(rows, cols, strict=True))}
    low = ca.vertcat(
        *[ca.horzcat(*[entries.get((r, c), 0) for c in range(n)]) for r in range(n)]
    )
    return ca.mtimes(low, low.T) + float(model.metric_eps) * ca.DM.eye(n)


@register_exporter("node")
def _node(model: Any, xn: Sym, un: Sym) -> Sym:
    return mlp_to_casadi(model.field, ca.vertcat(xn, un), "field")


@register_exporter("icode")
def _icode(model: Any, xn: Sym, un: Sym) -> Sym:
    n, m = model.n_states, model.n_inputs
    gain = _row_major(mlp_to_casadi(model.input_gain, xn, "input_gain"), n, m)
    return mlp_to_casadi(model.drift, xn, "drift") + ca.mtimes(gain, un)


@register_exporter("csode")
def _csode(model: Any, xn: Sym, un: Sym) -> Sym:
    out = mlp_to_casadi(model.linear, xn, "linear") + mlp_to_casadi(model.input_net, un, "input")
    for j, branch in enumerate(model.branches):
        out = out + mlp_to_casadi(branch, xn, f"branches.{j}")
    return out


@register_exporter("dnn")
def _dnn(model: Any, xn: Sym, un: Sym) -> Sym:
    import torch

    with torch.no_grad():
        a = _np64(model.hurwitz_matrix())
    hidden = _layer_to_casadi(model.act, mlp_to_casadi(model.v1, xn, "v1"), "act")
    state = mlp_to_casadi(model.w1, hidden, "w1")
    phi = _layer_to_casadi(model.act, mlp_to_casadi(model.v2, xn, "v2"), "act")
    gated = ca.mtimes(_row_major(phi, model._input_width, model.n_inputs), un)
    return ca.mtimes(ca.DM(a), xn) + state + mlp_to_casadi(model.w2, gated, "w2")


@register_exporter("ncde")
def _ncde(model: Any, xn: Sym, un: Sym) -> Sym:
    raise ExportError(
        "NeuralCDE (model type 'ncde'): expected an ODE xdot = f(x, u), got a controlled "
        "differential equation dz = g(z) dX in a latent state z; with held inputs its step "
        "depends on the latent z, not on x (z is lifted from [x0, u0] only at the start of a "
        "rollout), so no F(x, u) exists to export; use NeuralCDE.rollout instead"
    )
