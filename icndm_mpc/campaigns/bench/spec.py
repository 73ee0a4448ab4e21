"""What a benchmark grid is: :class:`BenchConfig` (systems x models x seeds, one training
budget), :class:`DataSpec`, and the cells it expands to (:class:`CellSpec`, :func:`cells_of`)
with their cache keys."""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

from icndm_mpc._core.errors import ConfigError
from icndm_mpc._core.validate import from_mapping, positive

__all__ = ["CODE_VERSION", "DATA_VERSIONS", "BenchConfig", "CellSpec", "DataSpec", "cells_of",
           "train_budget"]

#: Bumped whenever a change alters what a cell computes; part of every cache key.
CODE_VERSION = 1

#: Per system, the version of the data its generator simulates (``simulate_dataset``):
#: bumped where a plant's simulation or excitation changes those data, so that a rerun does
#: not reuse cells computed on the old ones. Part of the key of the cells that simulate their
#: data where it is above 0 (0, absent: the key as before this table); cells that name their
#: data set by its digest (``data["sha256"]``) are keyed by that instead. ``pmsm`` 1: its
#: excitation reaches the rated region (references to i_max, speeds to n_max).
DATA_VERSIONS: dict[str, int] = {"pmsm": 1}


def _int_tuple(values: Any, name: str, minimum: int) -> tuple[int, ...]:
    seq = (values,) if isinstance(values, int) else tuple(values)
    if not seq or any(isinstance(v, bool) or int(v) != v or int(v) < minimum for v in seq):
        raise ConfigError(
            f"{name}: expected a non-empty list of integers >= {minimum}, got {values!r}"
        )
    return tuple(int(v) for v in seq)


@dataclass(frozen=True)
class DataSpec:
    """How a cell generates and splits its data.

    Attributes
    ----------
    n_trajectories
        Simulated trajectories (split by trajectory, never inside one).
    n_steps
        Samples per trajectory; must cover the longest rollout horizon.
    fractions
        Train / validation / test fractions of the trajectories.
    """

    n_trajectories: int = 12
    n_steps: int = 400
    fractions: tuple[float, float, float] = (0.6, 0.2, 0.2)

    def __post_init__(self) -> None:
        _int_tuple(self.n_trajectories, "n_trajectories", 3)
        _int_tuple(self.n_steps, "n_steps", 2)
        fr = tuple(float(f) for f in self.fractions)
        if len(fr) != 3 or min(fr) <= 0 or not math.isclose(sum(fr), 1.0):
            raise ConfigError(
                f"fractions: expected three positive numbers summing to 1, got {self.fractions!r}"
            )
        object.__setattr__(self, "fractions", fr)


@dataclass(frozen=True, eq=False)
class BenchConfig:
    """A benchmark grid: every system x every model x every seed, one training budget.

    Attributes
    ----------
    name
        Label of the grid (report title).
    systems
        Plant names of :func:`icndm_mpc.plants.get_system`.
    models
        Keys of :data:`icndm_mpc.nn.MODEL_TYPES`.
    seeds
        One cell per seed: the seed drives the data, the split, the initialisation, the noise.
    data
        ``system -> DataSpec``; systems not listed use ``DataSpec()``.
    train
        Keyword arguments of :class:`icndm_mpc.training.TrainConfig`, the same for every model
        (this *is* the common budget); its ``seed`` is replaced by each cell's seed.
    model_hparams
        ``model -> constructor keyword arguments`` (architecture only).
    horizons
        Rollout horizons (samples) evaluated on every system.
    extra_horizons
        ``system -> further horizons`` (the PMSM's 500 steps).
    noise_sigmas
        Input-noise standard deviations, in units of the training split's per-channel input std.
    noise_horizon
        Rollout horizon of the noise sweep.
    trace
        ``system -> (state name, steps)``: store this state's rollout of test trajectory 0 for a
        figure (the PMSM's 500-step ``i_q``).
    """

    name: str
    systems: tuple[str, ...]
    models: tuple[str, ...]
    seeds: tuple[int, ...] = (0, 1, 2)
    data: Mapping[str, DataSpec] = field(default_factory=dict)
    train: Mapping[str, Any] = field(default_factory=dict)
    model_hparams: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    horizons: tuple[int, ...] = (200,)
    extra_horizons: Mapping[str, tuple[int, ...]] = field(default_factory=dict)
    noise_sigmas: tuple[float, ...] = (0.0, 0.05, 0.1, 0.2, 0.5)
    noise_horizon: int = 200
    trace: Mapping[str, tuple[str, int]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for attr in ("systems", "models"):
            vals = getattr(self, attr)
            if isinstance(vals, str) or not vals or not all(isinstance(v, str) for v in vals):
                raise ConfigError(f"{attr}: expected a non-empty list of names, got {vals!r}")
            if len(set(vals)) != len(vals):
                raise ConfigError(f"{attr}: expected distinct names, got {list(vals)}")
            object.__setattr__(self, attr, tuple(vals))
        object.__setattr__(self, "seeds", _int_tuple(self.seeds, "seeds", 0))
        object.__setattr__(self, "horizons", _int_tuple(self.horizons, "horizons", 1))
        object.__setattr__(
            self, "noise_horizon", _int_tuple(self.noise_horizon, "noise_horizon", 1)[0]
        )
        sig = tuple(positive(s, "noise_sigmas", allow_zero=True) for s in self.noise_sigmas)
        object.__setattr__(self, "noise_sigmas", sig)
        data = {}
        for k, v in dict(self.data).items():
            data[k] = v if isinstance(v, DataSpec) else from_mapping(DataSpec, v, f"data[{k!r}]")
        object.__setattr__(self, "data", data)
        extra = {
            k: _int_tuple(v, f"extra_horizons[{k!r}]", 1)
            for k, v in dict(self.extra_horizons).items()
        }
        object.__setattr__(self, "extra_horizons", extra)
        trace = {}
        for k, v in dict(self.trace).items():
            if len(v) != 2 or not isinstance(v[0], str):
                raise ConfigError(f"trace[{k!r}]: expected (state name, steps), got {v!r}")
            trace[k] = (v[0], _int_tuple(v[1], f"trace[{k!r}] steps", 1)[0])
        object.__setattr__(self, "trace", trace)
        object.__setattr__(self, "train", dict(self.train))
        object.__setattr__(
            self, "model_hparams", {k: dict(v) for k, v in dict(self.model_hparams).items()}
        )
        unknown = sorted(set(self.model_hparams) - set(self.models))
        if unknown:
            raise ConfigError(
                f"model_hparams: unknown model(s) {unknown}; expected a subset of "
                f"{list(self.models)}"
            )
        for name in set(self.data) | set(self.extra_horizons) | set(self.trace):
            if name not in self.systems:
                raise ConfigError(
                    f"per-system setting for {name!r}: expected one of {list(self.systems)}"
                )
        for s in self.systems:
            trace_steps = (self.trace[s][1],) if s in self.trace else ()
            need = max(
                self.horizons + self.extra_horizons.get(s, ()) + (self.noise_horizon,) + trace_steps
            )
            have = self.data_for(s).n_steps
            if have < need:
                raise ConfigError(
                    f"data[{s!r}].n_steps: expected >= {need} (longest horizon), got {have}"
                )

    def data_for(self, system: str) -> DataSpec:
        """The data of ``system`` (``DataSpec()`` where none is given)."""
        return self.data.get(system, DataSpec())

    def to_json(self) -> dict[str, Any]:
        """Plain-JSON form (stored in ``results.json``; compared on resume)."""
        return {
            "name": self.name,
            "systems": list(self.systems),
            "models": list(self.models),
            "seeds": list(self.seeds),
            "data": {s: asdict(self.data_for(s)) for s in self.systems},
            "train": self.train,
            "model_hparams": self.model_hparams,
            "horizons": list(self.horizons),
            "extra_horizons": {k: list(v) for k, v in self.extra_horizons.items()},
            "noise_sigmas": list(self.noise_sigmas),
            "noise_horizon": self.noise_horizon,
            "trace": {k: list(v) for k, v in self.trace.items()},
            "code_version": CODE_VERSION,
        }


@dataclass(frozen=True)
class CellSpec:
    """Everything one cell needs; plain data, so that it pickles to any worker."""

    system: str
    model: str
    seed: int
    data: dict[str, Any]
    train: dict[str, Any]
    hparams: dict[str, Any]
    horizons: tuple[int, ...]
    noise_sigmas: tuple[float, ...]
    noise_horizon: int
    trace: tuple[str, int] | None = None

    def to_json(self) -> dict[str, Any]:
        """Plain-JSON form (part of the cache key: its layout must not change)."""
        d = asdict(self)
        d["horizons"] = list(self.horizons)
        d["noise_sigmas"] = list(self.noise_sigmas)
        d["trace"] = list(self.trace) if self.trace else None
        d["data"] = {k: list(v) if isinstance(v, tuple) else v for k, v in self.data.items()}
        return d

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> CellSpec:
        """The cell of a :meth:`to_json` mapping."""
        return cls(
            **{
                **data,
                "horizons": tuple(data["horizons"]),
                "noise_sigmas": tuple(data["noise_sigmas"]),
                "trace": tuple(data["trace"]) if data.get("trace") else None,
            }
        )

    @property
    def key(self) -> str:
        """Hash of the configuration, the resolved ``TrainConfig`` (so that a change of its
        defaults invalidates the cache), :data:`CODE_VERSION` and the system's
        :data:`DATA_VERSIONS` entry: the cache key."""
        # Plain json.dumps (not icndm_mpc._core.io): these exact bytes are hashed, and the cached
        # cells of committed reports are found by them.
        parts = {"spec": self.to_json(), "train": train_budget(self.train), "code": CODE_VERSION}
        version = DATA_VERSIONS.get(self.system, 0)
        if version and "sha256" not in self.data:
            parts["data_version"] = version
        blob = json.dumps(parts, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    @property
    def label(self) -> str:
        """``system-model-s<seed>``, the start of the cache file's name."""
        return f"{self.system}-{self.model}-s{self.seed}"


def cells_of(config: BenchConfig) -> list[CellSpec]:
    """The cells of a grid, in system, model, seed order."""
    out = []
    for s in config.systems:
        horizons = tuple(sorted(set(config.horizons + config.extra_horizons.get(s, ()))))
        for m in config.models:
            for seed in config.seeds:
                out.append(
                    CellSpec(
                        system=s,
                        model=m,
                        seed=seed,
                        data=asdict(config.data_for(s)),
                        train=dict(config.train),
                        hparams=dict(config.model_hparams.get(m, {})),
                        horizons=horizons,
                        noise_sigmas=config.noise_sigmas,
                        noise_horizon=config.noise_horizon,
                        trace=config.trace.get(s),
                    )
                )
    return out


def train_budget(train: Mapping[str, Any]) -> dict[str, Any]:
    """The full training settings (defaults filled in), as every cell ran them.

    Parameters
    ----------
    train
        Keyword arguments of :class:`~icndm_mpc.training.TrainConfig`.

    Returns
    -------
    dict
        Every ``TrainConfig`` field but ``seed`` (per cell); ``train`` as given when it is
        not a valid config (the cell then fails and says why).
    """
    from icndm_mpc.training import TrainConfig  # lazy: torch is imported by workers only

    try:
        full = asdict(from_mapping(TrainConfig, dict(train), "train"))
    except ConfigError:
        return dict(train)
    full.pop("seed", None)  # per cell: the cell's seed
    return full
