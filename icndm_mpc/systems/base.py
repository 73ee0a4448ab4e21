"""Common interface of the true plants: batched numpy vector field and a ZOH simulator."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import Any

import numpy as np

from icndm_mpc._validate import as_array, positive
from icndm_mpc.errors import ShapeError

__all__ = ["System", "rk4_zoh"]


def rk4_zoh(
    f: Callable[[np.ndarray, np.ndarray, float], np.ndarray],
    x0: np.ndarray,
    u: np.ndarray,
    ts: float,
    substeps: int = 10,
    t0: float = 0.0,
) -> np.ndarray:
    """Integrate ``xdot = f(x, u, t)`` with the input held constant over each sample period.

    Parameters
    ----------
    f
        Batched vector field ``f(x (B, n), u (B, m), t) -> (B, n)``.
    x0
        Initial states, shape (B, n).
    u
        Inputs, shape (B, T, m); ``u[:, k]`` is held on ``[t0 + k ts, t0 + (k + 1) ts)``.
    ts
        Sample time in seconds.
    substeps
        Classical RK4 steps per sample period.
    t0
        Initial time.

    Returns
    -------
    numpy.ndarray
        States at the sample instants, shape (B, T + 1, n).
    """
    h = ts / substeps
    batch, steps, _ = u.shape
    out = np.empty((batch, steps + 1, x0.shape[1]))
    out[:, 0] = x = x0
    for k in range(steps):
        uk = u[:, k]
        t = t0 + k * ts
        for j in range(substeps):
            tj = t + j * h
            k1 = f(x, uk, tj)
            k2 = f(x + 0.5 * h * k1, uk, tj + 0.5 * h)
            k3 = f(x + 0.5 * h * k2, uk, tj + 0.5 * h)
            k4 = f(x + h * k3, uk, tj + h)
            x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        out[:, k + 1] = x
    return out


class System(ABC):
    """A true plant ``xdot = f(x, u, t)`` with named, unit-carrying states and inputs.

    Subclasses set the class attributes and implement :meth:`f`. ``f`` is batched on the
    leading axis: ``x`` (B, n), ``u`` (B, m) -> (B, n), in the physical units of
    ``state_units`` / ``input_units``. Time enters only for explicitly time-varying plants
    (the forcing of the chaotic Duffing, the regime of the switching Lorenz).
    """

    name: str = ""
    state_names: tuple[str, ...] = ()
    state_units: tuple[str, ...] = ()
    input_names: tuple[str, ...] = ()
    input_units: tuple[str, ...] = ()
    default_ts: float = 0.01
    default_substeps: int = 10

    @property
    def n_states(self) -> int:
        return len(self.state_names)

    @property
    def n_inputs(self) -> int:
        return len(self.input_names)

    @abstractmethod
    def f(self, x: np.ndarray, u: np.ndarray, t: float = 0.0) -> np.ndarray:
        """Batched vector field in physical units."""

    #: How many trailing inputs are measured, not decided (the PMSM's speed).
    n_exogenous: int = 0

    def params(self) -> dict:
        """Parameters as a JSON-serialisable dict (stored in dataset metadata)."""
        return {}

    def casadi_f(self, x: Any, u: Any) -> tuple[Any, dict[str, Any]]:
        """The vector field as a CasADi expression, for export as a prediction model.

        Parameters
        ----------
        x, u
            CasADi column symbols of sizes ``n_states`` and ``n_inputs`` (``SX`` or ``MX``).

        Returns
        -------
        tuple
            ``(xdot, info)``: the expression in physical units and extra model-card entries.

        Raises
        ------
        ExportError
            For a plant without a CasADi form (the default).
        """
        from icndm_mpc.errors import ExportError

        raise ExportError(f"plant {type(self).__name__}: has no CasADi form (casadi_f)")

    def simulate(
        self,
        x0: np.ndarray,
        u: np.ndarray,
        ts: float | None = None,
        substeps: int | None = None,
        t0: float = 0.0,
    ) -> np.ndarray:
        """Simulate with zero-order-hold inputs.

        Parameters
        ----------
        x0
            Initial states (B, n) or a single state (n,).
        u
            Inputs (B, T, m) or a single sequence (T, m).
        ts
            Sample time in seconds (default ``default_ts``).
        substeps
            RK4 substeps per sample (default ``default_substeps``).
        t0
            Initial time.

        Returns
        -------
        numpy.ndarray
            States at the sample instants, (B, T + 1, n), or (T + 1, n) for unbatched input.
        """
        ts = positive(self.default_ts if ts is None else ts, "ts")
        substeps = int(self.default_substeps if substeps is None else substeps)
        if substeps < 1:
            raise ShapeError(f"substeps: expected an integer >= 1, got {substeps}")
        single = np.ndim(x0) == 1
        x0 = as_array(np.atleast_2d(x0), "x0", (None, self.n_states))
        u = as_array(u[None] if single and np.ndim(u) == 2 else u, "u", (None, None, self.n_inputs))
        if u.shape[0] != x0.shape[0]:
            raise ShapeError(f"u: expected batch {x0.shape[0]} (as x0), got {u.shape[0]}")
        out = rk4_zoh(self.f, x0, u, ts, substeps, t0)
        return out[0] if single else out
