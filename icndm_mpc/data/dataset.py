"""The in-memory dataset: :class:`Dataset` (trajectories with zero-order-hold inputs and their
metadata) and :class:`Normalization` (per-channel statistics of a training split)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from icndm_mpc._core.errors import ConfigError, ShapeError
from icndm_mpc._core.validate import as_array, positive

__all__ = ["Dataset", "Normalization"]


@dataclass(frozen=True, eq=False)
class Dataset:
    """Sampled trajectories of a controlled plant with zero-order-hold inputs.

    Attributes
    ----------
    x
        States at the sample instants, shape (N, T + 1, n), physical units.
    u
        Inputs, shape (N, T, m); ``u[i, k]`` is held on ``[t_k, t_{k+1})``.
    ts
        Sample time in seconds.
    meta
        JSON-serialisable metadata: at least ``system``, ``params``, ``seed``,
        ``state_names``, ``input_names``; units where known.
    """

    x: np.ndarray
    u: np.ndarray
    ts: float
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        x = as_array(self.x, "dataset x", (None, None, None))
        u = as_array(self.u, "dataset u", (None, None, None))
        if x.shape[0] == 0 or x.shape[1] < 2 or x.shape[2] == 0:
            raise ShapeError(
                f"dataset x: expected at least 1 trajectory of at least 1 step with at least 1 "
                f"state, i.e. shape (N >= 1, T + 1 >= 2, n >= 1), got {x.shape}"
            )
        if u.shape[0] != x.shape[0] or u.shape[1] != x.shape[1] - 1:
            raise ShapeError(
                f"dataset u: expected shape ({x.shape[0]}, {x.shape[1] - 1}, m) to match "
                f"x {x.shape}, got {u.shape}"
            )
        object.__setattr__(self, "x", x)
        object.__setattr__(self, "u", u)
        object.__setattr__(self, "ts", positive(self.ts, "dataset ts"))

    @property
    def n_trajectories(self) -> int:
        return int(self.x.shape[0])

    @property
    def n_steps(self) -> int:
        return int(self.u.shape[1])

    @property
    def n_states(self) -> int:
        return int(self.x.shape[2])

    @property
    def n_inputs(self) -> int:
        return int(self.u.shape[2])

    @property
    def t(self) -> np.ndarray:
        """Sample instants ``0, ts, ..., T ts`` (shared by all trajectories)."""
        return np.arange(self.n_steps + 1) * self.ts

    def subset(self, index: np.ndarray | list[int]) -> Dataset:
        """The trajectories at ``index`` (same metadata, ``meta['trajectories']`` records them)."""
        idx = np.asarray(index)
        # A boolean mask selects where True; cast only integer-like indices.
        idx = np.flatnonzero(idx) if idx.dtype == bool else idx.astype(int)
        meta = dict(self.meta)
        parent = meta.get("trajectories")
        meta["trajectories"] = (np.asarray(parent)[idx] if parent is not None else idx).tolist()
        return Dataset(self.x[idx], self.u[idx], self.ts, meta)


@dataclass(frozen=True, eq=False)
class Normalization:
    """Per-channel statistics, always computed from the training split only.

    ``dx_scale`` is the standard deviation of the finite-difference rate
    ``(x_{k+1} - x_k) / ts``: the unit in which models output ``xdot``.
    """

    x_mean: np.ndarray
    x_std: np.ndarray
    u_mean: np.ndarray
    u_std: np.ndarray
    dx_scale: np.ndarray

    @classmethod
    def from_dataset(cls, train: Dataset, floor: float = 1e-8) -> Normalization:
        """Statistics of ``train``; standard deviations are floored to avoid division by zero."""
        if not isinstance(train, Dataset):
            raise ConfigError(
                f"Normalization.from_dataset: expected a Dataset, got {type(train).__name__}"
            )
        x = train.x.reshape(-1, train.n_states)
        u = train.u.reshape(-1, train.n_inputs)
        rate = (np.diff(train.x, axis=1) / train.ts).reshape(-1, train.n_states)
        return cls(
            x_mean=x.mean(0),
            x_std=np.maximum(x.std(0), floor),
            u_mean=u.mean(0),
            u_std=np.maximum(u.std(0), floor),
            dx_scale=np.maximum(rate.std(0), floor),
        )

    def as_dict(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(getattr(self, k)) for k in self.__dataclass_fields__}

    def to_json(self) -> dict[str, list[float]]:
        return {k: np.asarray(v).tolist() for k, v in self.as_dict().items()}


# --------------------------------------------------------------------------- files

#: Keys of the ``.json`` that belong to the file format, not to ``Dataset.meta``.
