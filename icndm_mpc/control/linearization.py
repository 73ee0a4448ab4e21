"""How the RTI evaluates its per-sample QP data: a strategy per ``linearization`` setting.

Both strategies evaluate the same CasADi Functions (``qpdata`` of
:func:`icndm_mpc.control.rti_qp.qpdata_function` and the model step ``F``):

* :class:`CompiledLinearization` (``"c"``): generated C, compiled once and cached by content
  (:class:`icndm_mpc.export.codegen.CompiledFunction`), called through ``ctypes`` on
  preallocated buffers; a neural (MX) model's Jacobian is expanded to scalar code first;
* :class:`CasadiLinearization` (``"casadi"``): the CasADi Function itself, no compiler.
"""

from __future__ import annotations

import tempfile
from abc import ABC, abstractmethod
from pathlib import Path

import casadi as ca
import numpy as np

from icndm_mpc.export.codegen import DEFAULT_FLAGS, CompiledFunction

__all__ = ["Linearization", "CompiledLinearization", "CasadiLinearization", "LINEARIZATIONS",
           "make_linearization", "expandable", "default_codegen_dir"]

#: -O1: for an expanded neural model (~10^5 scalar operations) it halves gcc's time against
#: -O3 at the same run time (measured on the shipped PMSM ICNDM).
EXPANDED_FLAGS: tuple[str, ...] = ("-O1", "-shared", "-fPIC")


def expandable(f: ca.Function) -> bool:
    """Whether ``f.expand()`` succeeds (MX with operations SX cannot represent: no)."""
    try:
        f.expand()
    except RuntimeError:
        return False
    return True


def default_codegen_dir() -> Path:
    """Cache folder of the compiled code when ``codegen_dir`` is empty: the system temp dir."""
    return Path(tempfile.gettempdir()) / "icndm_mpc_codegen"


class Linearization(ABC):
    """Evaluates the RTI's QP data and the model's one-step prediction."""

    def prepare_jacobian(self, fj: ca.Function) -> ca.Function:
        """The Jacobian Function to batch with ``map`` (default: as it is)."""
        return fj

    @abstractmethod
    def setup(self, qpdata: ca.Function, F: ca.Function) -> None:
        """Make ``qpdata`` and ``F`` callable (compile, expand)."""

    @abstractmethod
    def qp_data(
        self, x0: np.ndarray, z_prev: np.ndarray | None, y_prev: np.ndarray | None,
        w: np.ndarray, d: np.ndarray, ref: np.ndarray, u_prev: np.ndarray, mode: int,
    ) -> tuple[np.ndarray, ...]:
        """``qpdata`` at these values: scaled ``(Ax, l, u, q, z_ws, y_ws)``, flat."""

    @abstractmethod
    def predict(self, x: np.ndarray, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        """``F(x, [u, w])``, flat."""


class CasadiLinearization(Linearization):
    """The CasADi Functions themselves (``linearization = "casadi"``)."""

    def setup(self, qpdata: ca.Function, F: ca.Function) -> None:
        self._qpd = qpdata.expand() if expandable(qpdata) else qpdata
        self._F = F
        self._n_z = qpdata.size1_in(1)
        self._n_con = qpdata.size1_in(2)

    def qp_data(
        self, x0: np.ndarray, z_prev: np.ndarray | None, y_prev: np.ndarray | None,
        w: np.ndarray, d: np.ndarray, ref: np.ndarray, u_prev: np.ndarray, mode: int,
    ) -> tuple[np.ndarray, ...]:
        zp = np.zeros(self._n_z) if z_prev is None else z_prev
        yp = np.zeros(self._n_con) if y_prev is None else y_prev
        out = self._qpd(x0, zp, yp, w, d, ref, u_prev, float(mode))
        return tuple(np.asarray(o).ravel() for o in out)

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
        self.expanded = False

    def prepare_jacobian(self, fj: ca.Function) -> ca.Function:
        """Expand an MX Jacobian to scalar code when possible.

        Scalar code for one point, called K times by the map's loop: ~1.6x faster than the C
        of the MX graph for the 2x32 ICNDM (dense matrix products become scalar operations;
        benchmarks/export_speed.py, "C-SX").
        """
        self.expanded = not fj.is_a("SXFunction") and expandable(fj)
        return fj.expand() if self.expanded else fj

    def setup(self, qpdata: ca.Function, F: ca.Function) -> None:
        flags = EXPANDED_FLAGS if self.expanded else DEFAULT_FLAGS
        self._cqp = CompiledFunction(qpdata, self.directory, flags=flags)
        self._cf = CompiledFunction(F, self.directory)

    def qp_data(
        self, x0: np.ndarray, z_prev: np.ndarray | None, y_prev: np.ndarray | None,
        w: np.ndarray, d: np.ndarray, ref: np.ndarray, u_prev: np.ndarray, mode: int,
    ) -> tuple[np.ndarray, ...]:
        ins = self._cqp.inputs
        ins[0][:, 0] = x0
        if z_prev is not None:  # mode 0 ignores z_prev and y_prev (if_else)
            ins[1][:, 0] = z_prev
            ins[2][:, 0] = y_prev
        ins[3][:, 0] = w
        ins[4][:, 0] = d
        ins[5][:, 0] = ref
        ins[6][:, 0] = u_prev
        ins[7][0, 0] = mode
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


#: ``linearization`` setting -> strategy.
LINEARIZATIONS = ("c", "casadi")


def make_linearization(name: str, codegen_dir: str) -> Linearization:
    """The strategy of the ``linearization`` setting (``"c"`` or ``"casadi"``)."""
    if name == "c":
        return CompiledLinearization(Path(codegen_dir) if codegen_dir else default_codegen_dir())
    return CasadiLinearization()
