"""Common interface of the true plants: batched numpy vector field and a ZOH simulator."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from icndm_mpc._core.errors import ConfigError, ShapeError
from icndm_mpc._core.integrate import rk4_step
from icndm_mpc._core.validate import as_array, positive

if TYPE_CHECKING:
    from icndm_mpc.plants.excitation import Excitation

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

        def field(x: np.ndarray, t: float, uk: np.ndarray = uk) -> np.ndarray:
            return f(x, uk, t)

        t = t0 + k * ts
        for j in range(substeps):
            x = rk4_step(field, x, h, t + j * h)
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
    #: The default dataset excitation of :meth:`excite` (multi-sine + APRBS from a box of
    #: initial states); ``None`` for a plant that overrides :meth:`excite` or has none.
    excitation: Excitation | None = None
    #: Constructor parameters that :func:`~icndm_mpc.data.simulate_dataset` sets to the
    #: dataset
    #: seed unless given (the Lorenz switching schedule).
    dataset_seed_params: tuple[str, ...] = ()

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
        from icndm_mpc._core.errors import ExportError

        raise ExportError(f"plant {type(self).__name__}: has no CasADi form (casadi_f)")

    def excite(self, n_trajectories: int, n_steps: int, seed: int,
               ts: float) -> tuple[np.ndarray, np.ndarray, dict[str, Any]]:
        """The excitation a dataset of this plant is simulated with.

        Default: :func:`~icndm_mpc.plants.excitation.multisine_aprbs` with
        :attr:`excitation`. Plants excited otherwise (the PMSM in closed loop) override it.

        Parameters
        ----------
        n_trajectories, n_steps
            N trajectories of T samples (validated integers >= 1).
        seed
            Seed of every random draw (validated integer >= 0).
        ts
            Sample time in s.

        Returns
        -------
        tuple
            ``x`` (N, T + 1, n), ``u`` (N, T, m) and ``generator``, the JSON description of
            the excitation recorded in the dataset's ``meta``.

        Raises
        ------
        ConfigError
            For a plant without an excitation.
        """
        if self.excitation is None:
            raise ConfigError(f"plant {type(self).__name__}: has no dataset excitation")
        from icndm_mpc.plants.excitation import multisine_aprbs

        return multisine_aprbs(self, self.excitation, n_trajectories, n_steps, seed, ts)

    def dataset_meta(self, n_steps: int, ts: float) -> dict[str, Any]:
        """Extra dataset metadata for ``n_steps`` samples of ``ts`` from ``t = 0``: what the
        plant depends on besides ``(x, u)`` (Duffing's forcing, Lorenz's schedule). Default
        none."""
        return {}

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
