"""Splits by trajectory and simulated datasets (:func:`split`, :func:`simulate_dataset`)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from icndm_mpc._core.errors import ConfigError, ShapeError, SolverError
from icndm_mpc._core.validate import as_array, positive
from icndm_mpc.data.dataset import Dataset
from icndm_mpc.plants.excitation import Excitation

__all__ = ["Excitation", "split", "split_fractions", "simulate_dataset"]



def split(
    ds: Dataset, fractions: Sequence[float] = (0.7, 0.15, 0.15), seed: int = 0
) -> tuple[Dataset, ...]:
    """Split by trajectory into disjoint, non-empty training, validation (and test) sets.

    Trajectories are shuffled with ``seed``; the counts are ``fractions * N`` rounded by
    largest remainder, each at least 1. Each part's ``meta`` records ``split`` (its name),
    ``split_seed``, ``split_fractions`` and ``trajectories`` (indices into ``ds``, sorted).

    Parameters
    ----------
    ds
        The dataset, at least one trajectory per part.
    fractions
        Three positive numbers summing to 1 (train, validation, test), or two (train,
        validation: the test set is a separate file).
    seed
        Seed of the shuffle.

    Returns
    -------
    tuple of Dataset
        ``(train, val, test)``, or ``(train, val)`` for two fractions.

    Raises
    ------
    ConfigError
        On bad fractions, or fewer trajectories than parts.
    """
    try:
        fr = np.asarray(as_array(fractions, "split fractions", (None,)))
    except ShapeError as exc:
        raise ConfigError(str(exc)) from None
    if fr.size not in (2, 3) or np.any(fr <= 0) or abs(fr.sum() - 1.0) > 1e-9:
        raise ConfigError(
            f"split fractions: expected 3 (train, val, test) or 2 (train, val) numbers > 0 "
            f"summing to 1, got {fr.tolist()}"
        )
    seed = _seed(seed, "split seed")
    n, k = ds.n_trajectories, fr.size
    if n < k:
        raise ConfigError(f"split: expected at least {k} trajectories (one per part), got {n}")
    raw = fr * n
    counts = np.floor(raw).astype(int)
    for i in np.argsort(-(raw - counts), kind="stable")[: n - counts.sum()]:
        counts[i] += 1
    while np.any(counts == 0):  # take from the largest part
        counts[int(np.argmax(counts))] -= 1
        counts[int(np.argmin(counts))] += 1
    perm = np.random.default_rng(seed).permutation(n)
    parts = []
    start = 0
    extra = {} if k == 3 and np.array_equal(fr, _DEFAULT_SPLIT) else \
        {"split_fractions": fr.tolist()}
    for name, c in zip(("train", "val", "test")[:k], counts, strict=True):
        sub = ds.subset(np.sort(perm[start : start + c]))
        parts.append(Dataset(sub.x, sub.u, sub.ts,
                             {**sub.meta, "split": name, "split_seed": seed, **extra}))
        start += c
    return tuple(parts)


#: The default split fractions (not recorded in the parts' metadata, so that models trained
#: with them keep the metadata they had).
_DEFAULT_SPLIT = np.array([0.7, 0.15, 0.15])


def split_fractions(meta: Mapping[str, Any]) -> tuple[float, ...]:
    """The fractions a part's ``meta`` was split with (default ``(0.7, 0.15, 0.15)``)."""
    return tuple(float(f) for f in meta.get("split_fractions", _DEFAULT_SPLIT.tolist()))


# --------------------------------------------------------------------------- simulation


def _count(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
        raise ConfigError(f"{name}: expected an integer >= 1, got {value!r}")
    return int(value)


def _seed(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 0:
        raise ConfigError(f"{name}: expected an integer >= 0, got {value!r}")
    return int(value)


def simulate_dataset(
    system: str,
    n_trajectories: int,
    n_steps: int,
    seed: int,
    ts: float | None = None,
    **params: Any,
) -> Dataset:
    """Simulate a registered plant from random initial states under random inputs.

    Parameters
    ----------
    system
        A name from :data:`icndm_mpc.plants.SYSTEM_NAMES`.
    n_trajectories, n_steps
        N trajectories of T samples each (integers >= 1).
    seed
        Seed (integer >= 0) of every random draw; the result is a deterministic function of
        the arguments. For ``"lorenz"`` it also seeds the switching schedule unless
        ``schedule_seed`` is given.
    ts
        Sample time in s (default: the plant's ``default_ts``).
    **params
        Plant parameter overrides (see :func:`~icndm_mpc.plants.get_system`).

    Returns
    -------
    Dataset
        ``x`` (N, T + 1, n), ``u`` (N, T, m); ``meta`` holds ``system``, ``params``, ``seed``,
        names, units, ``exogenous_inputs``, ``substeps``, ``generator`` (the excitation), and
        ``forcing`` (Duffing) or ``schedule`` (Lorenz) where the plant depends on time.

    Notes
    -----
    Inputs: the plant's :meth:`~icndm_mpc.plants.base.System.excite`: by default its
    ``excitation`` (:func:`~icndm_mpc.plants.excitation.multisine_aprbs`: multi-sine + APRBS,
    initial states uniform in a box; the multi-sine's ``f_max`` is capped at 0.4 / ts);
    ``"pmsm"`` / ``"pmsm_nominal"`` are excited in closed loop by
    :func:`icndm_mpc.plants.pmsm.excite` (``truth=False`` for the nominal), ``"gem"``
    (gym-electric-motor, optional extra) by :func:`icndm_mpc.plants.gem.gem_excite`.
    Constructor parameters in the plant's ``dataset_seed_params`` default to ``seed``.
    Every trajectory starts at ``t = 0``: all of them see the same Duffing forcing phase and the
    same Lorenz switching schedule (both recorded in ``meta``).

    Raises
    ------
    ConfigError
        On an unknown system, bad counts, seed or sample time, or unknown parameters.
    SolverError
        If the simulation diverges (non-finite states), e.g. for a too large ``ts``.
    """
    from icndm_mpc.plants import SYSTEM_NAMES, get_system, system_class

    if not isinstance(system, str) or system not in SYSTEM_NAMES:
        raise ConfigError(f"unknown system {system!r}; expected one of {list(SYSTEM_NAMES)}")
    n_traj = _count(n_trajectories, "n_trajectories")
    n_steps = _count(n_steps, "n_steps")
    seed = _seed(seed, "seed")
    seeded = {k: seed for k in system_class(system).dataset_seed_params if k not in params}
    plant = get_system(system, **params, **seeded)
    ts = positive(plant.default_ts if ts is None else ts, "ts")
    x, u, generator = plant.excite(n_traj, n_steps, seed, ts)
    if not np.all(np.isfinite(x)):
        raise SolverError(
            f"simulate {system}: expected finite states, got a diverging simulation at "
            f"ts={ts:g} s (try a smaller ts)"
        )
    meta = {**system_meta(plant, system, seed), "generator": generator,
            **plant.dataset_meta(n_steps, ts)}
    return Dataset(x, u, ts, meta)


def system_meta(plant: Any, system: str, seed: int) -> dict[str, Any]:
    """A simulated dataset's metadata of its plant: ``system``, ``params``, ``seed``, the
    states' and inputs' names and units, the exogenous inputs and the RK4 substeps (in this
    order: the order is part of the dataset's hash)."""
    return {"system": system, "params": plant.params(), "seed": seed,
            "state_names": list(plant.state_names), "state_units": list(plant.state_units),
            "input_names": list(plant.input_names), "input_units": list(plant.input_units),
            "exogenous_inputs": list(plant.input_names[plant.n_inputs - plant.n_exogenous:]),
            "substeps": int(plant.default_substeps)}
