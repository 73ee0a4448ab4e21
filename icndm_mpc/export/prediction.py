"""The prediction model: a dynamics model as CasADi Functions in physical units.

:class:`PredictionModel` holds the continuous ``f(x, u)`` (and the ICNDM metric) and builds
from it, on demand and cached, the discrete step ``F(x, u)`` (classical RK4 or Euler from
:mod:`icndm_mpc._core.integrate`, the same tableau the torch rollouts use), its Jacobians and
compiled
C code (through :mod:`icndm_mpc.export.codegen`). No torch here: a saved model is loaded and
evaluated with CasADi alone.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from icndm_mpc._core.errors import ConfigError, ExportError, ShapeError
from icndm_mpc._core.integrate import integrate
from icndm_mpc._core.validate import positive
from icndm_mpc.export.codegen import DEFAULT_FLAGS, compile_library
from icndm_mpc.export.files import read_prediction_model, save_prediction_model

__all__ = ["PredictionModel", "GeneratedCode", "load_prediction_model", "METHODS",
           "MAX_SUBSTEPS"]

#: Integration methods of :meth:`PredictionModel.discrete`.
METHODS = ("rk4", "euler")
#: The most integrator steps per sample: the discrete step's expression (and its generated C)
#: grows with them, so the bound keeps export, codegen and the FMU's build bounded.
MAX_SUBSTEPS = 100

Sym = Any  # casadi.SX or casadi.MX expression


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
    if (isinstance(substeps, bool) or not isinstance(substeps, (int, np.integer))
            or not 1 <= substeps <= MAX_SUBSTEPS):
        raise ConfigError(f"substeps: expected an integer in [1, {MAX_SUBSTEPS}], got "
                          f"{substeps!r}")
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
        return integrate(lambda y, _t: f(y, u), x, ts, substeps, method=method)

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

    step = discrete  # the name docs/design.md uses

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
        beside it as ``<path without suffix>.json`` for people and other tools (format:
        :mod:`icndm_mpc.export.files`).

        Returns
        -------
        pathlib.Path
            The file written.
        """
        if ts is not None:
            ts, method, substeps = self._key(ts, method, substeps)
        return save_prediction_model(self, path, ts, substeps, method)

    @classmethod
    def load(cls, path: str | os.PathLike) -> PredictionModel:
        """Read a file written by :meth:`save`.

        Raises
        ------
        ModelFileError
            If the file is missing, truncated, corrupt or not written by :meth:`save`.
        """
        return read_prediction_model(cls, path)

    def cache_discrete(self, fun: ca.Function, ts: float, method: str, substeps: int) -> None:
        """Use ``fun`` as :meth:`discrete` ``(ts, method, substeps)`` (a loaded file's ``F``)."""
        self._cache[("F", *self._key(ts, method, substeps), False)] = fun

    def update_card(self, **entries: Any) -> None:
        """Add or replace JSON-serialisable entries of :attr:`card` (origin, checkpoint, ...)."""
        self._extra.update(entries)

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
        flags: Sequence[str] = DEFAULT_FLAGS,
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
            1.3-2x faster at run time for the 2x32 tanh PMSM network, but slower to build: for
            the shipped flux-form PMSM ICNDM (``models/pmsm_icndm``) ``generate_c`` took 2.3 s
            instead of 0.6 s at one substep and 4.5 s at two (expanding itself: 0.01 s; the
            rest is gcc on the longer C; 2-core machine under load). SX models (plants) always
            give straight-line code.
        compiler, flags
            The C compiler and its flags.

        Raises
        ------
        ExportError
            If the compiler is missing or fails.
        """
        ts, method, substeps = self._key(ts, method, substeps)
        sx = bool(expand) or self.symbolic == "SX"
        key = json.dumps([self.hash, repr(ts), method, substeps, sx, list(flags), ca.__version__])
        memo = (str(Path(directory).resolve()), key, compiler)
        if memo in self._c_cache and self._c_cache[memo].library.exists():
            cached = self._c_cache[memo]
            return GeneratedCode(cached.F, cached.FJ, cached.source, cached.library, False)
        lib = compile_library(
            lambda: [self._build(kind, ts, method, substeps, sx=sx) for kind in ("F", "FJ")],
            directory,
            key=key,
            prefix="icndm",
            compiler=compiler,
            flags=flags,
        )
        code = GeneratedCode(lib.external("F"), lib.external("FJ"), lib.source, lib.library,
                             lib.compiled)
        self._c_cache[memo] = code
        return code


def load_prediction_model(path: str | os.PathLike) -> PredictionModel:
    """Read a file written by :meth:`PredictionModel.save` (same as ``PredictionModel.load``)."""
    return PredictionModel.load(path)

