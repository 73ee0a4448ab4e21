"""The record of one closed-loop run: time series, settings, limits; saved and reloaded.

:func:`icndm_mpc.closedloop.sim.closed_loop` returns a :class:`ClosedLoopResult`; ``save`` writes
``PREFIX.npz`` (arrays) and ``PREFIX.json`` (everything else) atomically through
:mod:`icndm_mpc._core.io`, ``load`` reads them back (results written before ``u_limit`` and
``clipped`` were recorded load with those rebuilt, see the class docstring).
"""

from __future__ import annotations

import dataclasses
import json
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from icndm_mpc._core.errors import ConfigError, DataFileError, ShapeError
from icndm_mpc._core.io import atomic_write_npz, atomic_write_text, dumps_json
from icndm_mpc._core.validate import as_array, from_mapping
from icndm_mpc.closedloop.settings import SimSettings
from icndm_mpc.control.base import STATUSES
from icndm_mpc.plants.pmsm.plant import CLIP_RTOL

__all__ = ["ClosedLoopResult"]

_FORMAT = "icndm-mpc closed-loop result"
_VERSION = 1
_ARRAYS = (
    "t",
    "i_meas",
    "i_true",
    "i_ref",
    "v_cmd",
    "v_applied",
    "omega_e",
    "status",
    "iterations",
    "compute_time_s",
)
#: Arrays that results written before the measured DC link lack (rebuilt on load).
_OPTIONAL = ("u_limit", "clipped")
#: The runtime model monitor's and the speed screen's flags per sample (``None``: the
#: controller reports none).
_MONITOR = ("model_outside", "outside_data", "speed_flagged", "safe_stop")
#: The monitor's reaction per sample in A (``None``: the controller reports no monitor).
_REACTION = ("monitor_derate",)


@dataclass(frozen=True, eq=False)
class ClosedLoopResult:
    """Time series of one closed-loop run (``T`` completed steps).

    Attributes
    ----------
    t
        Sample instants (T + 1,) in s.
    i_meas, i_true
        Measured and true currents (T + 1, 2) in A at the sample instants.
    i_ref
        References (T, 2) in A given at samples 0..T-1.
    v_cmd
        Commanded voltages (T, 2) in V (the controllers' outputs).
    v_applied
        Voltages (T, 2) in V that acted during ``[t_k, t_{k+1})`` (after the circle and delay).
    omega_e
        Electrical speed (T,) in rad/s.
    status
        Controller status per step (T,), one of :data:`~icndm_mpc.control.base.STATUSES`.
    iterations
        Solver iterations per step (T,).
    compute_time_s
        Controller compute time per step (T,) in s.
    controller
        Name of the controller.
    settings
        The :class:`SimSettings` of the run.
    u_max, i_max
        The plant's nominal voltage (V) and current (A) limits.
    error
        Message of the :class:`~icndm_mpc._core.errors.SolverError` that ended the run, else
        ``None``.
    meta
        JSON-serialisable extras (controller settings, plant, ``timing``, ...).
    u_limit
        Voltage-circle radius (T,) in V the plant had at each sample (its measured DC link /
        sqrt(3)), the ``u_max`` handed to the controller; default (and for results written
        before it was recorded): ``u_max`` at every sample.
    clipped
        Whether the inverter clipped the voltage that acted during each sample (T,); default:
        rebuilt from the commands, the delay and ``u_limit`` (exact for a constant circle).
    model_outside, outside_data
        The runtime model monitor's flags per sample (T,) bool
        (:mod:`icndm_mpc.control.monitor`: "model outside its calibrated envelope"; a state or
        speed outside the card's data-covered box); ``None`` when the controller reports no
        monitor (``Action.info["model_monitor"]`` absent).
    speed_flagged
        Whether the MPC's speed screen held the measured speed as implausible (T,) bool
        (``Action.info["exogenous_implausible"]``); ``None`` for a controller without a screen.
    monitor_derate, safe_stop
        The monitor's reaction per sample (``monitor_reaction``): the derating of the current
        limit (T,) in A (``Action.info["derate"]``, 0 without it) and whether the safe stop
        held the current at zero (T,) bool; ``None`` without a monitor.
    """

    t: np.ndarray
    i_meas: np.ndarray
    i_true: np.ndarray
    i_ref: np.ndarray
    v_cmd: np.ndarray
    v_applied: np.ndarray
    omega_e: np.ndarray
    status: np.ndarray
    iterations: np.ndarray
    compute_time_s: np.ndarray
    controller: str
    settings: SimSettings
    u_max: float
    i_max: float
    error: str | None = None
    meta: dict[str, Any] = field(default_factory=dict)
    u_limit: np.ndarray | None = None
    clipped: np.ndarray | None = None
    model_outside: np.ndarray | None = None
    outside_data: np.ndarray | None = None
    speed_flagged: np.ndarray | None = None
    monitor_derate: np.ndarray | None = None
    safe_stop: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = len(self.status)
        want = {
            "t": (n + 1,),
            "i_meas": (n + 1, 2),
            "i_true": (n + 1, 2),
            "i_ref": (n, 2),
            "v_cmd": (n, 2),
            "v_applied": (n, 2),
            "omega_e": (n,),
            "iterations": (n,),
            "compute_time_s": (n,),
        }
        for name, shape in want.items():
            dtype = np.int64 if name == "iterations" else np.float64
            arr = as_array(getattr(self, name), f"ClosedLoopResult.{name}", shape, finite=False,
                           dtype=dtype)
            object.__setattr__(self, name, arr)
        status = np.asarray(self.status, dtype=str)
        bad = sorted(set(status.tolist()) - set(STATUSES))
        if bad:
            raise ConfigError(f"ClosedLoopResult.status: expected values in {STATUSES}, got {bad}")
        object.__setattr__(self, "status", status)
        if self.settings.ts is None:  # a hand-built result: the sample time of its own t
            if n < 1:
                raise ConfigError("ClosedLoopResult.settings.ts: expected a sample time, got "
                                  "None and no samples to take it from")
            object.__setattr__(self, "settings", dataclasses.replace(
                self.settings, ts=float(self.t[1] - self.t[0])))
        self._limit_arrays(n)
        # the monitor's per-sample flags (bool) and reaction (float64), each optional
        for names, dtype in ((_MONITOR, np.bool_), (_REACTION, np.float64)):
            for name in names:
                values = getattr(self, name)
                if values is None:
                    continue
                values = np.asarray(values)
                if values.shape != (n,) or values.dtype != dtype:
                    raise ShapeError(f"ClosedLoopResult.{name}: expected a "
                                     f"{np.dtype(dtype).name} array of shape ({n},), got "
                                     f"{values.dtype} {values.shape}")
                object.__setattr__(self, name, values)

    def _limit_arrays(self, n: int) -> None:
        """Validate ``u_limit`` and ``clipped``, or fill them in (see the class docstring)."""
        if self.u_limit is None:
            object.__setattr__(self, "u_limit", np.full(n, float(self.u_max)))
        object.__setattr__(self, "u_limit", as_array(self.u_limit, "ClosedLoopResult.u_limit",
                                                     (n,)))
        if self.clipped is None:
            d = int(self.settings.delay_steps or 0)
            acted = np.zeros((n, 2))
            acted[d:] = self.v_cmd[: max(n - d, 0)]
            rebuilt = np.linalg.norm(acted, axis=1) > self.u_limit * (1.0 + CLIP_RTOL)
            object.__setattr__(self, "clipped", rebuilt)
        clipped = np.asarray(self.clipped)
        if clipped.shape != (n,) or clipped.dtype != np.bool_:
            raise ShapeError(f"ClosedLoopResult.clipped: expected a bool array of shape ({n},), "
                             f"got {clipped.dtype} {clipped.shape}")
        object.__setattr__(self, "clipped", clipped)

    @property
    def n_steps(self) -> int:
        """Number of completed steps ``T``."""
        return len(self.status)

    @property
    def completed(self) -> bool:
        """True when the run was not ended by a solver error."""
        return self.error is None

    def save(self, path: str | Path) -> tuple[Path, Path]:
        """Write ``PREFIX.npz`` (arrays) and ``PREFIX.json`` (everything else), atomically.

        Parameters
        ----------
        path
            A directory (existing, or ending in a path separator; files ``result.npz`` /
            ``result.json`` inside) or a prefix (``runs/pi`` -> ``runs/pi.npz``, ``runs/pi.json``;
            a ``.npz`` / ``.json`` suffix is dropped).

        Returns
        -------
        tuple of Path
            The ``.npz`` and ``.json`` paths.

        Raises
        ------
        TypeError
            If ``meta`` holds a value outside the package's JSON policy (:mod:`icndm_mpc._core.io`);
            nothing is written then.
        """
        npz, js = _paths(path)
        npz.parent.mkdir(parents=True, exist_ok=True)
        arrays = {name: getattr(self, name) for name in (*_ARRAYS, *_OPTIONAL)}
        arrays.update({n: getattr(self, n) for n in (*_MONITOR, *_REACTION)
                       if getattr(self, n) is not None})
        meta = {
            "format": _FORMAT,
            "version": _VERSION,
            "controller": self.controller,
            "n_steps": self.n_steps,
            "settings": self.settings.to_dict(),
            "u_max": float(self.u_max),
            "i_max": float(self.i_max),
            "error": self.error,
            "meta": self.meta,
        }
        text = dumps_json(meta)  # before any file is touched: a bad meta leaves nothing behind
        atomic_write_npz(npz, **arrays)
        atomic_write_text(js, text)
        return npz, js

    @classmethod
    def load(cls, path: str | Path) -> ClosedLoopResult:
        """Read a result written by :meth:`save` (same ``path`` convention).

        Raises
        ------
        DataFileError
            If a file is missing, corrupt or not a closed-loop result of this version.
        """
        npz, js = _paths(path)
        try:
            meta = json.loads(js.read_text())
        except FileNotFoundError as exc:
            raise DataFileError(f"{js}: expected a closed-loop result (.json), found nothing") \
                from exc
        except json.JSONDecodeError as exc:
            raise DataFileError(f"{js}: expected valid JSON, got {exc}") from exc
        if not isinstance(meta, dict) or meta.get("format") != _FORMAT:
            got = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
            raise DataFileError(f"{js}: expected format {_FORMAT!r}, got {got!r}")
        if meta.get("version") != _VERSION:
            raise DataFileError(f"{js}: expected version {_VERSION}, got {meta.get('version')!r}")
        try:
            with np.load(npz, allow_pickle=False) as data:
                arrays = {name: data[name] for name in _ARRAYS}
                arrays.update({name: data[name] for name in (*_OPTIONAL, *_MONITOR, *_REACTION)
                               if name in data})
        except FileNotFoundError as exc:
            raise DataFileError(f"{npz}: expected the result arrays (.npz), found nothing") \
                from exc
        except (KeyError, ValueError, OSError, EOFError, zipfile.BadZipFile) as exc:
            raise DataFileError(f"{npz}: expected arrays {list(_ARRAYS)}, got: {exc}") from exc
        if len(arrays["status"]) != meta.get("n_steps"):
            raise DataFileError(
                f"{npz}: expected {meta.get('n_steps')} steps (from the .json), "
                f"got {len(arrays['status'])}"
            )
        try:
            settings = from_mapping(SimSettings, meta["settings"], f"{js} settings")
            return cls(
                **arrays,
                controller=str(meta["controller"]),
                settings=settings,
                u_max=float(meta["u_max"]),
                i_max=float(meta["i_max"]),
                error=meta.get("error"),
                meta=meta.get("meta") or {},
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise DataFileError(f"{js}: expected a consistent closed-loop result, got: {exc}") \
                from exc


def _paths(path: str | Path) -> tuple[Path, Path]:
    s = str(path)
    p = Path(path)
    if p.is_dir() or s.endswith(("/", os.sep)):
        p = p / "result"
    elif p.suffix in (".npz", ".json"):
        p = p.with_suffix("")
    return p.with_name(p.name + ".npz"), p.with_name(p.name + ".json")
