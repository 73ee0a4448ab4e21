"""Trajectory datasets: arrays plus metadata, splits by trajectory, normalisation statistics.

On disk a dataset is two files side by side: ``NAME.npz`` (arrays ``x`` and ``u``, float64) and
``NAME.json`` (format tag, version, sample time, array shapes and SHA-256, and the metadata).
Both are written atomically (temporary file + rename); :func:`load_dataset` checks all of it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import tempfile
import zipfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from icndm_mpc._validate import as_array, positive
from icndm_mpc.errors import ConfigError, DataFileError, IcndmError, ShapeError, SolverError

__all__ = [
    "Dataset",
    "Normalization",
    "FORMAT_VERSION",
    "FORMAT_TAG",
    "Excitation",
    "EXCITATIONS",
    "save_dataset",
    "load_dataset",
    "split",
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


def _jsonable(value: Any) -> Any:
    """Metadata made JSON-serialisable (numpy scalars/arrays, tuples); else ConfigError."""
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    if value is None or isinstance(value, bool | int | str):
        return value
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ConfigError(f"dataset meta: expected finite numbers, got {value!r}")
        return value
    raise ConfigError(
        f"dataset meta: expected JSON-serialisable values, got {type(value).__name__}"
    )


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


def _write_atomic(target: Path, write: Any) -> None:
    """Call ``write(file)`` on a temporary file beside ``target``, then rename it over."""
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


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
        arrays; ``exogenous_inputs`` is written as ``[]`` when absent. Metadata must be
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
    meta = {"exogenous_inputs": [], **_jsonable(ds.meta)}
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
    text = json.dumps(header, indent=2, allow_nan=False) + "\n"
    npz.parent.mkdir(parents=True, exist_ok=True)
    _write_atomic(npz, lambda fh: _write_npz(fh, {"x": ds.x, "u": ds.u}))
    _write_atomic(js, lambda fh: fh.write(text.encode()))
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
) -> tuple[Dataset, Dataset, Dataset]:
    """Split by trajectory into disjoint, non-empty training, validation and test sets.

    Trajectories are shuffled with ``seed``; the counts are ``fractions * N`` rounded by
    largest remainder, each at least 1. Each part's ``meta`` records ``split`` (its name),
    ``split_seed`` and ``trajectories`` (indices into ``ds``, sorted).

    Parameters
    ----------
    ds
        The dataset, at least 3 trajectories.
    fractions
        Three positive numbers summing to 1: train, validation, test.
    seed
        Seed of the shuffle.

    Returns
    -------
    tuple of Dataset
        ``(train, val, test)``.

    Raises
    ------
    ConfigError
        On bad fractions, or fewer trajectories than parts.
    """
    fr = np.asarray(as_array(fractions, "split fractions", (3,)))
    if np.any(fr <= 0) or abs(fr.sum() - 1.0) > 1e-9:
        raise ConfigError(
            f"split fractions: expected 3 numbers > 0 summing to 1, got {fr.tolist()}"
        )
    seed = _seed(seed, "split seed")
    n = ds.n_trajectories
    if n < 3:
        raise ConfigError(f"split: expected at least 3 trajectories (one per part), got {n}")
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
    for name, c in zip(("train", "val", "test"), counts, strict=True):
        sub = ds.subset(np.sort(perm[start : start + c]))
        parts.append(Dataset(sub.x, sub.u, sub.ts, {**sub.meta, "split": name, "split_seed": seed}))
        start += c
    return parts[0], parts[1], parts[2]


# --------------------------------------------------------------------------- simulation


@dataclass(frozen=True)
class Excitation:
    """Initial-state box and input family of a simulated dataset.

    Each trajectory starts at ``x0 ~ U[x0_low, x0_high]`` (per state) and is driven by the
    sum of a multi-sine (peak ``ms_amplitude``, ``n_freq`` sines evenly spaced in
    ``[f_min, f_max]`` Hz, random phases) and an APRBS (levels ``U[-aprbs_level, aprbs_level]``,
    held ``min_hold .. max_hold`` samples), drawn independently per trajectory and channel; so
    ``|u| <= ms_amplitude + aprbs_level``.
    """

    x0_low: tuple[float, ...]
    x0_high: tuple[float, ...]
    ms_amplitude: float
    f_min: float
    f_max: float
    aprbs_level: float
    min_hold: int
    max_hold: int
    n_freq: int = 8

    def __post_init__(self) -> None:
        lo = as_array(self.x0_low, "x0_low", (None,))
        hi = as_array(self.x0_high, "x0_high", (lo.shape[0],))
        if np.any(lo > hi):
            raise ConfigError(f"x0_low: expected <= x0_high {hi.tolist()}, got {lo.tolist()}")
        object.__setattr__(self, "x0_low", tuple(lo.tolist()))
        object.__setattr__(self, "x0_high", tuple(hi.tolist()))
        for name in ("ms_amplitude", "aprbs_level"):
            object.__setattr__(self, name, positive(getattr(self, name), name, allow_zero=True))
        object.__setattr__(self, "f_min", positive(self.f_min, "f_min"))
        object.__setattr__(self, "f_max", positive(self.f_max, "f_max"))
        if self.f_max < self.f_min:
            raise ConfigError(f"f_max: expected >= f_min = {self.f_min:g}, got {self.f_max:g}")
        if not 1 <= int(self.min_hold) <= int(self.max_hold) or int(self.n_freq) < 1:
            raise ConfigError(
                f"min_hold, max_hold, n_freq: expected 1 <= min_hold <= max_hold and "
                f"n_freq >= 1, got {self.min_hold}, {self.max_hold}, {self.n_freq}"
            )


#: Documented excitation per plant (the PMSM is excited in closed loop by ``pmsm.excite``).
#: Boxes cover the region the free plant visits; frequencies span the plant's bandwidth.
EXCITATIONS: dict[str, Excitation] = {
    # Hardening spring: natural frequency 1 rad/s (0.16 Hz), stiffer at large |x|.
    "duffing": Excitation((-2.0, -2.0), (2.0, 2.0), 1.0, 0.01, 1.0, 1.0, 10, 60),
    # Double well: small input next to the 0.5 cos(1.2 t) forcing, so chaos is retained.
    "duffing_chaotic": Excitation((-1.5, -1.5), (1.5, 1.5), 0.3, 0.01, 1.0, 0.3, 10, 60),
    # Limit cycle of amplitude 2 at mu = 1, period ~6.7 s.
    "vanderpol": Excitation((-3.0, -3.0), (3.0, 3.0), 1.0, 0.01, 1.0, 1.0, 10, 60),
    # Attractor |x|, |y| < 25, 0 < z < 55; inputs small against rates of ~100 /s.
    "lorenz": Excitation((-15.0, -15.0, 5.0), (15.0, 15.0, 40.0), 5.0, 0.05, 2.0, 5.0, 10, 100),
}

_PMSM = ("pmsm", "pmsm_nominal")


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
    Inputs: :data:`EXCITATIONS` (multi-sine + APRBS, initial states uniform in a box; the
    multi-sine's ``f_max`` is capped at 0.4 / ts). ``"pmsm"`` / ``"pmsm_nominal"`` are excited in
    closed loop by :func:`icndm_mpc.systems.pmsm.excite` (``truth=False`` for the nominal),
    ``"gem"`` (gym-electric-motor, optional extra) by :func:`icndm_mpc.systems.gem.gem_excite`.
    Every trajectory starts at ``t = 0``: all of them see the same Duffing forcing phase and the
    same Lorenz switching schedule (both recorded in ``meta``).

    Raises
    ------
    ConfigError
        On an unknown system, bad counts, seed or sample time, or unknown parameters.
    SolverError
        If the simulation diverges (non-finite states), e.g. for a too large ``ts``.
    """
    from icndm_mpc.systems import SYSTEM_NAMES, get_system
    from icndm_mpc.systems import signals as sig

    if not isinstance(system, str) or system not in SYSTEM_NAMES:
        raise ConfigError(f"unknown system {system!r}; expected one of {list(SYSTEM_NAMES)}")
    n_traj = _count(n_trajectories, "n_trajectories")
    n_steps = _count(n_steps, "n_steps")
    seed = _seed(seed, "seed")
    if system == "lorenz" and "schedule_seed" not in params:
        params = {**params, "schedule_seed": seed}
    plant = get_system(system, **params)
    ts = positive(plant.default_ts if ts is None else ts, "ts")
    meta: dict[str, Any] = {"system": system, "params": plant.params(), "seed": seed}

    if system in _PMSM:
        from icndm_mpc.systems import pmsm

        x, u = pmsm.excite(
            n_traj, n_steps, seed, ts=ts, params=plant.motor_params, truth=system == "pmsm"
        )
        generator: dict[str, Any] = {
            "kind": "closed-loop PI excitation (icndm_mpc.systems.pmsm.excite)",
            "truth": system == "pmsm",
        }
        exogenous = ["omega_e"]
    elif system == "gem":
        from icndm_mpc.systems import gem

        x, u = gem.gem_excite(n_traj, n_steps, seed, ts=ts, params=plant.motor_params)
        generator = {
            "kind": f"closed-loop PI excitation on gym-electric-motor {gem.GEM_ENV_ID} "
                    "(icndm_mpc.systems.gem.gem_excite)",
            "gym_electric_motor": gem.gem_version(),
        }
        exogenous = ["omega_e"]
    else:
        exc = EXCITATIONS[system]
        f_max = min(exc.f_max, 0.4 / ts)
        f_min = min(exc.f_min, f_max)
        rng = np.random.default_rng(seed)
        x0 = rng.uniform(exc.x0_low, exc.x0_high, size=(n_traj, plant.n_states))
        u = np.empty((n_traj, n_steps, plant.n_inputs))
        for i in range(n_traj):
            u[i] = sig.multisine(
                n_steps, ts, plant.n_inputs, rng, exc.ms_amplitude, f_min, f_max, exc.n_freq
            )
            u[i] += sig.aprbs(
                n_steps,
                plant.n_inputs,
                rng,
                -exc.aprbs_level,
                exc.aprbs_level,
                exc.min_hold,
                exc.max_hold,
            )
        with np.errstate(over="ignore", invalid="ignore"):
            x = plant.simulate(x0, u, ts)
        generator = {
            "kind": "multisine+aprbs",
            **dataclasses.asdict(exc),
            "f_min": f_min,
            "f_max": f_max,
        }
        generator["x0_low"], generator["x0_high"] = list(exc.x0_low), list(exc.x0_high)
        exogenous = []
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
        exogenous_inputs=exogenous,
        substeps=int(plant.default_substeps),
        generator=generator,
    )
    if system.startswith("duffing") and plant.p.gamma != 0.0:
        meta["forcing"] = {
            "expression": "gamma * cos(omega * t)",
            "gamma": plant.p.gamma,
            "omega": plant.p.omega,
            "t0": 0.0,
            "note": "time-varying forcing added to the input; not part of u",
        }
    if system == "lorenz":
        meta["schedule"] = plant.schedule(n_steps * ts)
    return Dataset(x, u, ts, meta)
