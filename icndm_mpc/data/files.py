"""The dataset file: ``NAME.npz`` (arrays ``x`` and ``u``, float64) beside ``NAME.json`` (format
tag, version, sample time, array shapes and SHA-256, and the metadata; a second SHA-256 covers
the sample time and the metadata that give the arrays their meaning: names, units, exogenous
inputs, system, motor, plant parameters).

Both are written atomically (:mod:`icndm_mpc._core.io`); :func:`load_dataset` checks all of it and
rejects truncated, foreign or inconsistent files with a
:class:`~icndm_mpc._core.errors.DataFileError`.
"""

from __future__ import annotations

import errno
import hashlib
import json
import math
import os
import warnings
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from icndm_mpc._core.errors import ConfigError, DataFileError, IcndmError
from icndm_mpc._core.io import dumps_json, finish_interrupted, jsonable, staged_outputs
from icndm_mpc.data.dataset import Dataset

__all__ = ["FORMAT_TAG", "FORMAT_VERSION", "load_dataset", "save_dataset", "dataset_sha256"]

#: Version of the on-disk dataset format (``.npz`` arrays + ``.json`` metadata).
FORMAT_VERSION = 1
#: Tag in every dataset's ``.json``: a file without it was written by something else.
FORMAT_TAG = "icndm-mpc-dataset"

_RESERVED = ("format", "version", "ts", "arrays")
#: Metadata every file carries (written by :func:`save_dataset`, checked by :func:`load_dataset`).
_REQUIRED_META = ("state_names", "input_names", "exogenous_inputs")


def _paths(path: str | os.PathLike) -> tuple[Path, Path]:
    """``(FILE.npz, FILE.json)`` from ``FILE.npz``, ``FILE.json`` or ``FILE``."""
    p = Path(path)
    if p.suffix in (".npz", ".json"):
        p = p.with_suffix("")
    return p.with_name(p.name + ".npz"), p.with_name(p.name + ".json")


def dataset_sha256(path: str | os.PathLike) -> str:
    """SHA-256 of a dataset file *and* its metadata (``NAME.npz`` then ``NAME.json``, bytes):
    what a model card's error bound is bound to (the arrays' own checksum leaves ``ts`` and
    the rest of the metadata out)."""
    npz, js = _paths(path)
    h = hashlib.sha256()
    for f in (npz, js):
        h.update(f.read_bytes())
    return h.hexdigest()


def _digest(x: np.ndarray, u: np.ndarray) -> str:
    """SHA-256 over dtype, shape and little-endian C-order bytes of ``x`` then ``u``."""
    h = hashlib.sha256()
    for name, a in (("x", x), ("u", u)):
        a = np.ascontiguousarray(a, dtype="<f8")
        h.update(f"{name}:{a.dtype.str}:{a.shape};".encode())
        h.update(memoryview(a).cast("B"))  # no copy of the array
    return h.hexdigest()


#: Metadata that changes what the arrays mean: inside the ``meta_sha256`` checksum.
_MEANING_KEYS = ("state_names", "state_units", "input_names", "input_units", "exogenous_inputs",
                 "system", "motor", "params")


def _meta_digest(ts: Any, meta: Mapping[str, Any]) -> str:
    """SHA-256 of the sample time and the metadata that give the arrays their meaning."""
    record = {"ts": ts, **{k: meta.get(k) for k in _MEANING_KEYS}}
    return hashlib.sha256(json.dumps(jsonable(record), sort_keys=True).encode()).hexdigest()


def _jsonable(meta: Mapping[str, Any]) -> dict[str, Any]:
    """Metadata under the package's JSON policy (:func:`icndm_mpc._core.io.jsonable`), except that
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
            "meta_sha256": _meta_digest(ds.ts, meta),
        },
        **meta,
    }
    text = dumps_json(header, indent=2)  # before any write: a bad header writes nothing
    npz.parent.mkdir(parents=True, exist_ok=True)
    with staged_outputs(npz, js) as (tmp_npz, tmp_js):  # the pair: both or neither
        with open(tmp_npz, "wb") as fh:
            _write_npz(fh, {"x": ds.x, "u": ds.u})
        tmp_js.write_text(text)
        try:  # loads back, the shapes as written
            with np.load(tmp_npz) as z:
                same = z["x"].shape == ds.x.shape and z["u"].shape == ds.u.shape
        except (ValueError, EOFError, zipfile.BadZipFile):
            same = False
        if not same:
            raise OSError(errno.EIO, "the written arrays did not load back")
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
        arrays do not match the recorded shapes or checksum, the metadata its checksum, or the
        names do not match the shapes. The message names what was expected and what was found.

    Warns
    -----
    UserWarning
        For a file written before the metadata checksum (``meta_sha256``): loaded, with the
        command that rewrites it.
    """
    npz, js = _paths(path)
    finish_interrupted(npz)  # a killed save of the pair completes first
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
    # files written before the metadata checksum have none (a warning with the command that
    # rewrites them); every file written now has one
    recorded = arrays.get("meta_sha256")
    if recorded is None:
        warnings.warn(
            f"{js}: written before the metadata checksum (no meta_sha256): its sample time and "
            f"metadata are not protected against edits; rewrite it once with: python -c "
            f"\"from icndm_mpc.data import load_dataset, save_dataset; "
            f"save_dataset(load_dataset('{npz}'), '{npz}')\"", UserWarning, stacklevel=2)
    elif recorded != _meta_digest(header.get("ts"), meta):
        raise DataFileError(
            f"{js}: the sample time or metadata ({', '.join(('ts',) + _MEANING_KEYS)}) were "
            f"edited after the file was written: expected meta_sha256 {recorded}, got "
            f"{_meta_digest(header.get('ts'), meta)}")
    try:
        return Dataset(x, u, header.get("ts"), meta)
    except IcndmError as exc:
        raise DataFileError(f"{npz}: {exc}") from None


# --------------------------------------------------------------------------- splits
