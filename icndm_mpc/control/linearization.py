"""How the Python RTI evaluates its per-sample QP data: a strategy per ``linearization`` setting.

Both strategies evaluate the same CasADi Functions: the QP Function of
:func:`icndm_mpc.control.qp.build_qp` (inputs and outputs in the order of
:data:`~icndm_mpc.control.qp.QP_INPUTS` and :data:`~icndm_mpc.control.qp.QP_OUTPUTS`) and the
model step ``F``:

* :class:`CompiledLinearization` (``"c"``): generated C, compiled once and cached by content
  (:class:`icndm_mpc.export.codegen.CompiledFunction`), called through ``ctypes`` on
  preallocated buffers;
* :class:`CasadiLinearization` (``"casadi"``): the CasADi Function itself, no compiler.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Sequence
from pathlib import Path

import casadi as ca
import numpy as np

from icndm_mpc.export.codegen import CompiledFunction, user_cache_dir

__all__ = ["Linearization", "CompiledLinearization", "CasadiLinearization", "make_linearization",
           "expandable", "default_codegen_dir"]

#: -O1: the QP Function holds the model's Jacobians expanded to scalar code (~10^5 operations
#: for a neural model); -O1 halves gcc's time against -O3 at the same run time (measured on
#: the shipped PMSM ICNDM).
EXPANDED_FLAGS: tuple[str, ...] = ("-O1", "-shared", "-fPIC")


def expandable(f: ca.Function) -> bool:
    """Whether ``f.expand()`` succeeds (MX with operations SX cannot represent: no)."""
    try:
        f.expand()
    except RuntimeError:
        return False
    return True


def default_codegen_dir() -> Path:
    """Cache folder of the compiled code when ``codegen_dir`` is empty: the per-user private
    cache (:func:`icndm_mpc.export.codegen.user_cache_dir`), never a shared temp folder."""
    return user_cache_dir()


class Linearization(ABC):
    """Evaluates the RTI's QP data and the model's one-step prediction."""

    @abstractmethod
    def setup(self, qp: ca.Function, F: ca.Function) -> None:
        """Make the QP Function ``qp`` and the model step ``F`` callable (compile, expand)."""

    @abstractmethod
    def qp_data(self, inputs: Sequence[np.ndarray | float]) -> tuple[np.ndarray, ...]:
        """The QP Function's outputs, flat, at ``inputs`` (in the Function's order)."""

    @abstractmethod
    def predict(self, x: np.ndarray, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        """``F(x, [u, w])``, flat."""


class CasadiLinearization(Linearization):
    """The CasADi Functions themselves (``linearization = "casadi"``)."""

    def setup(self, qp: ca.Function, F: ca.Function) -> None:
        self._qp = qp.expand() if expandable(qp) else qp
        self._F = F

    def qp_data(self, inputs: Sequence[np.ndarray | float]) -> tuple[np.ndarray, ...]:
        return tuple(np.asarray(o).ravel() for o in self._qp(*inputs))

    def predict(self, x: np.ndarray, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        return np.asarray(self._F(x, np.concatenate([u, w]))).ravel()


class CompiledLinearization(Linearization):
    """Generated C through ``ctypes`` (``linearization = "c"``).

    Parameters
    ----------
    directory
        Cache folder of the compiled libraries.
    """

    def __init__(self, directory: str | Path) -> None:
        self.directory = Path(directory)

    def setup(self, qp: ca.Function, F: ca.Function) -> None:
        self._cqp = CompiledFunction(qp, self.directory, flags=EXPANDED_FLAGS)
        self._cf = CompiledFunction(F, self.directory)

    def qp_data(self, inputs: Sequence[np.ndarray | float]) -> tuple[np.ndarray, ...]:
        for buf, value in zip(self._cqp.inputs, inputs, strict=True):
            buf[:, 0] = value
        self._cqp()
        return tuple(o[:, 0] for o in self._cqp.outputs)

    def predict(self, x: np.ndarray, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        xin, uin = self._cf.inputs
        nu = u.shape[0]
        xin[:, 0] = x
        uin[:nu, 0] = u
        uin[nu:, 0] = w
        self._cf()
        return self._cf.outputs[0][:, 0].copy()


def make_linearization(name: str, codegen_dir: str) -> Linearization:
    """The strategy of the ``linearization`` setting (``"c"`` or ``"casadi"``)."""
    if name == "c":
        return CompiledLinearization(Path(codegen_dir) if codegen_dir else default_codegen_dir())
    return CasadiLinearization()
