"""Trajectory datasets: arrays plus metadata, splits by trajectory, normalisation statistics.

On disk a dataset is two files side by side: ``NAME.npz`` (arrays ``x`` and ``u``, float64) and
``NAME.json`` (format tag, version, sample time, array shapes and SHA-256, and the metadata).
Both are written atomically (:func:`icndm_mpc.io.atomic_write`); :func:`load_dataset` checks all
of it.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import zipfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from icndm_mpc._validate import as_array, positive
from icndm_mpc.errors import ConfigError, DataFileError, IcndmError, ShapeError, SolverError
from icndm_mpc.io import atomic_write, atomic_write_text, dumps_json, jsonable
from icndm_mpc.systems.excitation import Excitation

__all__ = [
    "Dataset",
    "Normalization",
    "FORMAT_VERSION",
    "FORMAT_TAG",
    "Excitation",
    "save_dataset",
    "load_dataset",
    "split",
    "split_fractions",
    "simulate_dataset",
]

#: Version of the on-disk dataset format (``.npz`` arrays + ``.json`` metadata).
FORMAT_VERSION = 1
#: Tag in every dataset's ``.json``: a file without it was written by something else.
FORMAT_TAG = "icndm-mpc-dataset"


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
_RESERVED = ("format", "version", "ts", "arrays")
#: Metadata every file carries (written by :func:`save_dataset`, checked by :func:`load_dataset`).
_REQUIRED_META = ("state_names", "input_names", "exogenous_inputs")


def _paths(path: str | os.PathLike) -> tuple[Path, Path]:
    """``(FILE.npz, FILE.json)`` from ``FILE.npz``, ``FILE.json`` or ``FILE``."""
    p = Path(path)
    if p.suffix in (".npz", ".json"):
        p = p.with_suffix("")
    return p.with_name(p.name + ".npz"), p.with_name(p.name + ".json")


def _digest(x: np.ndarray, u: np.ndarray) -> str:
    """SHA-256 over dtype, shape and little-endian C-order bytes of ``x`` then ``u``."""
    h = hashlib.sha256()
    for name, a in (("x", x), ("u", u)):
        a = np.ascontiguousarray(a, dtype="<f8")
        h.update(f"{name}:{a.dtype.str}:{a.shape};".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _jsonable(meta: Mapping[str, Any]) -> dict[str, Any]:
    """Metadata under the package's JSON policy (:func:`icndm_mpc.io.jsonable`), except that
    non-finite numbers are an error (the policy's ``null`` would lose them); else ConfigError."""
    def check(value: Any) -> None:
        if isinstance(value, Mapping):
            value = list(value.values())
        if isinstance(value, list | tuple | np.ndarray):
            for v in value:
                check(v)
        elif isinstance(value, float | np.floating) and not math.isfinite(value):
            raise ConfigError(f"dataset meta: expected finite numbers, got {value!r}")

    check(meta)
    try:
        return jsonable(dict(meta))
    except TypeError as exc:
        raise ConfigError(f"dataset meta: expected JSON-serialisable values ({exc})") from None


def _check_meta(meta: Mapping[str, Any], x_shape: tuple, u_shape: tuple, where: str) -> None:
    """Names, units and exogenous inputs consistent with the array shapes; else DataFileError."""
    missing = [k for k in _REQUIRED_META if k not in meta]
    if missing:
        raise DataFileError(
            f"{where}: expected metadata keys {list(_REQUIRED_META)}, missing {missing}"
        )
    for key, size, what in (
        ("state_names", x_shape[2], "states"),
        ("state_units", x_shape[2], "states"),
        ("input_names", u_shape[2], "inputs"),
        ("input_units", u_shape[2], "inputs"),
    ):
        if key not in meta:
            continue
        val = meta[key]
        if not isinstance(val, list | tuple) or not all(isinstance(v, str) for v in val):
            raise DataFileError(f"{where}: expected {key} a list of strings, got {val!r}")
        if len(val) != size:
            raise DataFileError(
                f"{where}: expected {size} {key} (arrays have {size} {what}), got {len(val)}: "
                f"{list(val)}"
            )
    exo = meta["exogenous_inputs"]
    names = list(meta["input_names"])
    if not isinstance(exo, list | tuple) or list(exo) != names[len(names) - len(exo) :]:
        raise DataFileError(
            f"{where}: expected exogenous_inputs to be trailing input names of {names}, got {exo!r}"
        )


def _write_npz(fh: Any, arrays: Mapping[str, np.ndarray]) -> None:
    """An uncompressed ``.npz`` as ``numpy.savez`` writes, with fixed timestamps."""
    with zipfile.ZipFile(fh, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
        for name, a in arrays.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            with zf.open(info, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.ascontiguousarray(a), allow_pickle=False)


def save_dataset(ds: Dataset, path: str | os.PathLike) -> Path:
    """Write ``ds`` as ``FILE.npz`` (arrays) and ``FILE.json`` (metadata), each atomically.

    The same dataset always gives the same bytes (no timestamps in the archive).

    Parameters
    ----------
    ds
        The dataset. ``ds.meta`` must hold ``state_names`` and ``input_names`` matching the
        arrays and ``exogenous_inputs`` (the trailing input names that are measured, not
        decided; ``[]`` when every input is decided: there is no default). Metadata must be
        JSON-serialisable (numpy values are converted) and must not use the keys
        ``format``, ``version``, ``ts``, ``arrays``.
    path
        ``FILE.npz`` (``FILE`` and ``FILE.json`` name the same pair). Missing parent
        folders are created.

    Returns
    -------
    pathlib.Path
        The path of the ``.npz`` file.

    Raises
    ------
    ConfigError
        If the metadata is incomplete, inconsistent with the arrays or not serialisable.
    """
    if not isinstance(ds, Dataset):
        raise ConfigError(f"save_dataset: expected a Dataset, got {type(ds).__name__}")
    npz, js = _paths(path)
    if [k for k in _REQUIRED_META if k not in ds.meta] == ["exogenous_inputs"]:
        names = ds.meta.get("input_names")
        raise ConfigError(
            "dataset meta: expected key 'exogenous_inputs' (the trailing entries of input_names "
            f"{names} that are measured, not decided, e.g. ['omega_e'] for the PMSM; [] if "
            "none), got no such key"
        )
    meta = _jsonable(ds.meta)
    if "exogenous_inputs" in meta:  # the first key, as it always was (same bytes)
        meta = {"exogenous_inputs": meta.pop("exogenous_inputs"), **meta}
    clash = [k for k in _RESERVED if k in meta]
    if clash:
        raise ConfigError(f"dataset meta: keys {clash} are reserved by the file format")
    try:
        _check_meta(meta, ds.x.shape, ds.u.shape, "dataset meta")
    except DataFileError as exc:  # a bad in-memory dataset is a configuration error
        raise ConfigError(str(exc)) from None
    header = {
        "format": FORMAT_TAG,
        "version": FORMAT_VERSION,
        "ts": ds.ts,
        "arrays": {
            "x": list(ds.x.shape),
            "u": list(ds.u.shape),
            "dtype": "float64",
            "sha256": _digest(ds.x, ds.u),
        },
        **meta,
    }
    text = dumps_json(header, indent=2)  # before any write: a bad header writes nothing
    npz.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(npz, lambda fh: _write_npz(fh, {"x": ds.x, "u": ds.u}))
    atomic_write_text(js, text)
    return npz


def load_dataset(path: str | os.PathLike) -> Dataset:
    """Read and validate a dataset written by :func:`save_dataset` (bit-exact round trip).

    Parameters
    ----------
    path
        ``FILE.npz``, ``FILE.json`` or ``FILE``.

    Returns
    -------
    Dataset
        Arrays as stored, ``ts`` and metadata from the ``.json``.

    Raises
    ------
    DataFileError
        If a file is missing, truncated or corrupt, of another format or version, if the
        arrays do not match the recorded shapes or checksum, or the names do not match the
        shapes. The message names what was expected and what was found.
    """
    npz, js = _paths(path)
    for p in (npz, js):
        if not p.is_file():
            raise DataFileError(
                f"{p}: expected a dataset file (pair {npz.name} + {js.name}), found none"
            )
    try:
        header = json.loads(js.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DataFileError(
            f"{js}: expected JSON dataset metadata, got unreadable text ({exc})"
        ) from None
    if not isinstance(header, dict) or header.get("format") != FORMAT_TAG:
        found = header.get("format") if isinstance(header, dict) else type(header).__name__
        raise DataFileError(f"{js}: expected format {FORMAT_TAG!r}, got {found!r}")
    if header.get("version") != FORMAT_VERSION:
        raise DataFileError(
            f"{js}: expected format version {FORMAT_VERSION}, got {header.get('version')!r}"
        )
    arrays = header.get("arrays")
    if not isinstance(arrays, dict) or not {"x", "u", "sha256"} <= set(arrays):
        raise DataFileError(f"{js}: expected an 'arrays' record with x, u, sha256, got {arrays!r}")
    try:
        with np.load(npz, allow_pickle=False) as z:
            keys = sorted(z.files)
            if keys != ["u", "x"]:
                raise DataFileError(f"{npz}: expected arrays ['u', 'x'], got {keys}")
            x, u = z["x"], z["u"]
    except DataFileError:
        raise
    except (zipfile.BadZipFile, OSError, ValueError, EOFError, KeyError) as exc:
        raise DataFileError(
            f"{npz}: expected a readable .npz archive, got a truncated or "
            f"corrupt file ({type(exc).__name__}: {exc})"
        ) from None
    for name, a in (("x", x), ("u", u)):
        if a.dtype != np.float64:
            raise DataFileError(f"{npz}: expected {name} of dtype float64, got {a.dtype}")
        if list(a.shape) != list(arrays[name]):
            raise DataFileError(
                f"{npz}: expected {name} of shape {tuple(arrays[name])} (from {js.name}), "
                f"got {a.shape}"
            )
    digest = _digest(x, u)
    if digest != arrays["sha256"]:
        raise DataFileError(
            f"{npz}: expected sha256 {arrays['sha256']} (from {js.name}), got {digest}"
        )
    meta = {k: v for k, v in header.items() if k not in _RESERVED}
    _check_meta(meta, x.shape, u.shape, str(js))
    try:
        return Dataset(x, u, header.get("ts"), meta)
    except IcndmError as exc:
        raise DataFileError(f"{npz}: {exc}") from None


# --------------------------------------------------------------------------- splits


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
        A name from :data:`icndm_mpc.systems.SYSTEM_NAMES`.
    n_trajectories, n_steps
        N trajectories of T samples each (integers >= 1).
    seed
        Seed (integer >= 0) of every random draw; the result is a deterministic function of
        the arguments. For ``"lorenz"`` it also seeds the switching schedule unless
        ``schedule_seed`` is given.
    ts
        Sample time in s (default: the plant's ``default_ts``).
    **params
        Plant parameter overrides (see :func:`~icndm_mpc.systems.get_system`).

    Returns
    -------
    Dataset
        ``x`` (N, T + 1, n), ``u`` (N, T, m); ``meta`` holds ``system``, ``params``, ``seed``,
        names, units, ``exogenous_inputs``, ``substeps``, ``generator`` (the excitation), and
        ``forcing`` (Duffing) or ``schedule`` (Lorenz) where the plant depends on time.

    Notes
    -----
    Inputs: the plant's :meth:`~icndm_mpc.systems.base.System.excite`: by default its
    ``excitation`` (:func:`~icndm_mpc.systems.excitation.multisine_aprbs`: multi-sine + APRBS,
    initial states uniform in a box; the multi-sine's ``f_max`` is capped at 0.4 / ts);
    ``"pmsm"`` / ``"pmsm_nominal"`` are excited in closed loop by
    :func:`icndm_mpc.systems.pmsm.excite` (``truth=False`` for the nominal), ``"gem"``
    (gym-electric-motor, optional extra) by :func:`icndm_mpc.systems.gem.gem_excite`.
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
    from icndm_mpc.systems import SYSTEM_NAMES, get_system, system_class

    if not isinstance(system, str) or system not in SYSTEM_NAMES:
        raise ConfigError(f"unknown system {system!r}; expected one of {list(SYSTEM_NAMES)}")
    n_traj = _count(n_trajectories, "n_trajectories")
    n_steps = _count(n_steps, "n_steps")
    seed = _seed(seed, "seed")
    seeded = {k: seed for k in system_class(system).dataset_seed_params if k not in params}
    plant = get_system(system, **params, **seeded)
    ts = positive(plant.default_ts if ts is None else ts, "ts")
    meta: dict[str, Any] = {"system": system, "params": plant.params(), "seed": seed}
    x, u, generator = plant.excite(n_traj, n_steps, seed, ts)
    if not np.all(np.isfinite(x)):
        raise SolverError(
            f"simulate {system}: expected finite states, got a diverging simulation at "
            f"ts={ts:g} s (try a smaller ts)"
        )
    meta.update(
        state_names=list(plant.state_names),
        state_units=list(plant.state_units),
        input_names=list(plant.input_names),
        input_units=list(plant.input_units),
        exogenous_inputs=list(plant.input_names[plant.n_inputs - plant.n_exogenous:]),
        substeps=int(plant.default_substeps),
        generator=generator,
        **plant.dataset_meta(n_steps, ts),
    )
    return Dataset(x, u, ts, meta)
