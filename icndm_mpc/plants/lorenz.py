"""Input-driven Lorenz system whose parameters switch between regimes at random times."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from icndm_mpc._core.errors import ConfigError, ShapeError
from icndm_mpc._core.validate import as_array, from_mapping, positive
from icndm_mpc.plants.base import System, rk4_zoh
from icndm_mpc.plants.excitation import Excitation

__all__ = ["LorenzParams", "SwitchingLorenz", "LORENZ_REGIMES"]

#: Default regimes ``(sigma, rho, beta)``: the classic chaotic attractor (rho = 28), a
#: sub-critical regime whose two non-trivial equilibria are stable (rho = 15 < 24.74), and a more
#: strongly chaotic one (rho = 35).
LORENZ_REGIMES: tuple[tuple[float, float, float], ...] = (
    (10.0, 28.0, 8.0 / 3.0),
    (10.0, 15.0, 8.0 / 3.0),
    (10.0, 35.0, 8.0 / 3.0),
)


@dataclass(frozen=True)
class LorenzParams:
    """Settings of :class:`SwitchingLorenz` (nondimensional; time in s).

    Attributes
    ----------
    regimes
        Parameter triples ``(sigma, rho, beta)``, each entry finite, ``sigma, beta > 0``.
    min_dwell, max_dwell
        Bounds of the dwell time in one regime, in s; dwell times are drawn uniformly between.
    horizon
        Length in s of the drawn schedule; after it the last regime holds.
    schedule_seed
        Seed of the schedule (first regime, dwell times, next regimes).
    input_gain
        ``b`` in the input matrix ``B = b I_3`` (the input is additive on each state).
    """

    regimes: tuple[tuple[float, float, float], ...] = LORENZ_REGIMES
    min_dwell: float = 0.5
    max_dwell: float = 3.0
    horizon: float = 1000.0
    schedule_seed: int = 0
    input_gain: float = 1.0

    def __post_init__(self) -> None:
        try:
            reg = np.asarray(self.regimes, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ConfigError(
                f"lorenz regimes: expected a list of (sigma, rho, beta), got {self.regimes!r}"
            ) from exc
        if reg.ndim != 2 or reg.shape[1] != 3 or reg.shape[0] < 1:
            raise ConfigError(
                f"lorenz regimes: expected shape (K >= 1, 3) of (sigma, rho, beta), got {reg.shape}"
            )
        if not np.all(np.isfinite(reg)) or np.any(reg[:, [0, 2]] <= 0):
            raise ConfigError(
                f"lorenz regimes: expected finite values with sigma, beta > 0, got {reg.tolist()}"
            )
        # JSON gives nested lists: store plain tuples so that the dataclass stays hashable.
        object.__setattr__(self, "regimes", tuple(tuple(float(v) for v in r) for r in reg))
        object.__setattr__(self, "min_dwell", positive(self.min_dwell, "lorenz min_dwell"))
        object.__setattr__(self, "max_dwell", positive(self.max_dwell, "lorenz max_dwell"))
        if self.max_dwell < self.min_dwell:
            raise ConfigError(
                f"lorenz max_dwell: expected >= min_dwell = {self.min_dwell:g}, "
                f"got {self.max_dwell:g}"
            )
        object.__setattr__(self, "horizon", positive(self.horizon, "lorenz horizon"))
        seed = self.schedule_seed
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise ConfigError(f"lorenz schedule_seed: expected an integer >= 0, got {seed!r}")
        object.__setattr__(self, "schedule_seed", int(seed))
        gain = self.input_gain
        if isinstance(gain, bool) or not np.isfinite(gain):
            raise ConfigError(f"lorenz input_gain: expected a finite number, got {gain!r}")
        object.__setattr__(self, "input_gain", float(gain))


class SwitchingLorenz(System):
    """Lorenz system with additive input and piecewise-constant switching parameters.

    ``x' = sigma (y - x) + b u_1``, ``y' = x (rho - z) - y + b u_2``,
    ``z' = x y - beta z + b u_3``, with ``(sigma, rho, beta)`` the regime active at time ``t``.

    The switching schedule belongs to the plant instance: it is drawn once from
    ``schedule_seed`` on construction (switch instants ``switch_times`` starting at 0, regime
    indices ``regime_sequence``; each new regime differs from the previous one) and is a
    function of absolute time, unknown to a model that sees only ``(x, u)``. Before 0 the first
    regime holds, after ``horizon`` the last one.

    :meth:`simulate` integrates each regime separately and splits a sample period at a switch
    instant inside it, so the RK4 accuracy does not degrade at the discontinuities.

    Parameters
    ----------
    params
        Settings (default :class:`LorenzParams`).
    **overrides
        Individual settings replacing those of ``params``.
    """

    name = "lorenz"
    state_names = ("x", "y", "z")
    state_units = ("1", "1", "1")
    input_names = ("u_x", "u_y", "u_z")
    input_units = ("1/s", "1/s", "1/s")
    default_ts = 0.01
    # h = 0.5 ms: ~6e-9 absolute error after 2 s on the attractor (|x| ~ 40), against ~9e-8
    # with 10 substeps (checked against solve_ivp in the tests).
    default_substeps = 20
    # Attractor |x|, |y| < 25, 0 < z < 55; inputs small against rates of ~100 /s.
    excitation = Excitation((-15.0, -15.0, 5.0), (15.0, 15.0, 40.0), 5.0, 0.05, 2.0, 5.0, 10, 100)
    #: A dataset's schedule is drawn from its seed unless ``schedule_seed`` is given.
    dataset_seed_params = ("schedule_seed",)

    def __init__(self, params: LorenzParams | None = None, **overrides: Any) -> None:
        base = LorenzParams() if params is None else params
        if not isinstance(base, LorenzParams):
            raise ConfigError(f"lorenz params: expected LorenzParams, got {type(base).__name__}")
        self.p = from_mapping(
            LorenzParams, {**dataclasses.asdict(base), **overrides}, "lorenz parameters"
        )
        self._regimes = np.asarray(self.p.regimes, dtype=np.float64)
        self.switch_times, self.regime_sequence = self._draw_schedule()

    def _draw_schedule(self) -> tuple[np.ndarray, np.ndarray]:
        p = self.p
        rng = np.random.default_rng(p.schedule_seed)
        n_reg = len(p.regimes)
        times = [0.0]
        seq = [int(rng.integers(0, n_reg))]
        while True:
            t_next = times[-1] + rng.uniform(p.min_dwell, p.max_dwell)
            if t_next >= p.horizon:
                break
            times.append(t_next)
            if n_reg > 1:  # uniform among the other regimes
                step = int(rng.integers(1, n_reg))
                seq.append((seq[-1] + step) % n_reg)
            else:
                seq.append(seq[-1])
        return np.asarray(times), np.asarray(seq, dtype=int)

    def regime_index(self, t: float | np.ndarray) -> np.ndarray:
        """Index into ``params.regimes`` of the regime active at ``t`` (right-continuous)."""
        pos = np.searchsorted(self.switch_times, t, side="right") - 1
        return self.regime_sequence[np.maximum(pos, 0)]

    def schedule(self, t_end: float) -> dict[str, list]:
        """Switch instants in ``[0, t_end]`` and the regimes from them on (for metadata)."""
        keep = self.switch_times <= t_end
        return {
            "switch_times": self.switch_times[keep].tolist(),
            "regimes": self.regime_sequence[keep].tolist(),
        }

    def dataset_meta(self, n_steps: int, ts: float) -> dict[str, Any]:
        """The switching schedule over the dataset's span (``meta["schedule"]``)."""
        return {"schedule": self.schedule(n_steps * ts)}

    def _field(self, x: np.ndarray, u: np.ndarray, sigma: Any, rho: Any, beta: Any) -> np.ndarray:
        a, b, c = x[..., 0], x[..., 1], x[..., 2]
        g = self.p.input_gain
        return np.stack(
            [
                sigma * (b - a) + g * u[..., 0],
                a * (rho - c) - b + g * u[..., 1],
                a * b - beta * c + g * u[..., 2],
            ],
            axis=-1,
        )

    def f(self, x: np.ndarray, u: np.ndarray, t: float | np.ndarray = 0.0) -> np.ndarray:
        """Batched vector field, ``x`` (B, 3), ``u`` (B, 3), ``t`` scalar or (B,) -> (B, 3)."""
        sigma, rho, beta = self._regimes[self.regime_index(t)].T
        return self._field(x, u, sigma, rho, beta)

    def params(self) -> dict:
        """The settings as a JSON-serialisable dict (regimes as nested lists)."""
        d = dataclasses.asdict(self.p)
        d["regimes"] = [list(r) for r in self.p.regimes]
        return d

    def simulate(
        self,
        x0: np.ndarray,
        u: np.ndarray,
        ts: float | None = None,
        substeps: int | None = None,
        t0: float = 0.0,
    ) -> np.ndarray:
        """Simulate with zero-order-hold inputs, splitting sample periods at switch instants.

        Same arguments and result as :meth:`System.simulate`. Each sample period without a
        switch inside takes ``substeps`` RK4 steps; one with switches takes ``substeps`` steps
        on each piece between them.
        """
        ts = positive(self.default_ts if ts is None else ts, "ts")
        substeps = int(self.default_substeps if substeps is None else substeps)
        if substeps < 1:
            raise ShapeError(f"substeps: expected an integer >= 1, got {substeps}")
        t0 = float(as_array(t0, "t0", ()))
        single = np.ndim(x0) == 1
        x0 = as_array(np.atleast_2d(x0), "x0", (None, self.n_states))
        u = as_array(u[None] if single and np.ndim(u) == 2 else u, "u", (None, None, self.n_inputs))
        if u.shape[0] != x0.shape[0]:
            raise ShapeError(f"u: expected batch {x0.shape[0]} (as x0), got {u.shape[0]}")
        n_samples = u.shape[1]
        edges = t0 + ts * np.arange(n_samples + 1)
        # A switch closer than tol to a sample instant counts as at that instant.
        tol = 1e-9 * ts
        first = np.searchsorted(self.switch_times, edges[:-1] + tol, side="right")
        last = np.searchsorted(self.switch_times, edges[1:] - tol, side="left")
        inside = last - first
        mid_regime = self.regime_index(0.5 * (edges[:-1] + edges[1:]))

        out = np.empty((x0.shape[0], n_samples + 1, self.n_states))
        out[:, 0] = x = x0
        k = 0
        while k < n_samples:
            if inside[k] == 0:
                j = k + 1
                while j < n_samples and inside[j] == 0 and mid_regime[j] == mid_regime[k]:
                    j += 1
                seg = rk4_zoh(self._fixed(mid_regime[k]), x, u[:, k:j], ts, substeps, edges[k])
                out[:, k + 1 : j + 1] = seg[:, 1:]
                x = seg[:, -1]
                k = j
                continue
            cuts = np.concatenate(
                [[edges[k]], self.switch_times[first[k] : last[k]], [edges[k + 1]]]
            )
            for a, b in zip(cuts[:-1], cuts[1:], strict=True):
                r = self.regime_index(0.5 * (a + b))
                x = rk4_zoh(self._fixed(r), x, u[:, k : k + 1], b - a, substeps, a)[:, -1]
            out[:, k + 1] = x
            k += 1
        return out[0] if single else out

    def _fixed(self, regime: int | np.integer):
        """The vector field with the regime frozen (time ignored)."""
        sigma, rho, beta = self._regimes[int(regime)]

        def field(x: np.ndarray, u: np.ndarray, t: float) -> np.ndarray:
            return self._field(x, u, sigma, rho, beta)

        return field
