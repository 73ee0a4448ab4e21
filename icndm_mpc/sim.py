"""Closed loop: plant + controller + delay + sensor noise -> a saved, reloadable result record.

The runner is the same for every controller. At each sample ``k``::

    action = controller.step(i_meas[k], i_ref[k], [omega_e[k]])
    i_meas[k + 1] = plant.step(action.u, omega_e[k])

The plant (:class:`icndm_mpc.systems.pmsm.PMSMPlant`) applies the inverter's voltage circle, the
delay (``delay_steps`` samples; one for the computation delay) and the current-sensor noise and
offset; its noise generator is re-seeded from :attr:`SimSettings.seed` at the start of every
run, so a run is deterministic per seed.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from icndm_mpc._validate import as_array, from_mapping, positive
from icndm_mpc.control.base import STATUSES, Controller
from icndm_mpc.errors import ConfigError, DataFileError, ShapeError, SolverError
from icndm_mpc.io import atomic_write, dumps_json, jsonable

__all__ = ["SimSettings", "ClosedLoopResult", "closed_loop", "build_plant"]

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


@dataclass(frozen=True)
class SimSettings:
    """Settings of one closed-loop run.

    Attributes
    ----------
    ts
        Sample time in s.
    delay_steps
        Delay of the plant in samples, an integer >= 0 (1: the one-step computation delay the
        controllers compensate; the fault campaign runs 2).
    noise_std
        Current-sensor noise (std, A, per axis).
    offset
        Current-sensor offset ``(d, q)`` in A.
    seed
        Seed of the sensor noise (the plant is re-seeded with it at the start of the run).
    substeps
        RK4 substeps of the plant per sample (``None``: the motor's default).
    i0
        Initial true current ``(i_d, i_q)`` in A.
    stop_on_error
        On a :class:`~icndm_mpc.errors.SolverError` from the controller: re-raise it (with the
        steps done so far attached as ``exc.partial_result``) when true; when false, end the run
        there and return the truncated result with ``error`` set.
    progress
        Show a tqdm progress bar.
    """

    ts: float = 1e-4
    delay_steps: int = 1
    noise_std: float = 0.0
    offset: tuple[float, float] = (0.0, 0.0)
    seed: int = 0
    substeps: int | None = None
    i0: tuple[float, float] = (0.0, 0.0)
    stop_on_error: bool = True
    progress: bool = True

    def __post_init__(self) -> None:
        positive(self.ts, "SimSettings.ts")
        delay = self.delay_steps
        if isinstance(delay, bool) or not isinstance(delay, int | np.integer) or delay < 0:
            raise ConfigError(
                f"SimSettings.delay_steps: expected an integer >= 0, got {delay!r}")
        object.__setattr__(self, "delay_steps", int(delay))
        positive(self.noise_std, "SimSettings.noise_std", allow_zero=True)
        for name in ("offset", "i0"):
            arr = as_array(getattr(self, name), f"SimSettings.{name}", (2,))
            object.__setattr__(self, name, (float(arr[0]), float(arr[1])))
        if isinstance(self.seed, bool) or not isinstance(self.seed, int | np.integer):
            raise ConfigError(f"SimSettings.seed: expected an integer, got {self.seed!r}")
        if self.substeps is not None and (
            isinstance(self.substeps, bool)
            or not isinstance(self.substeps, int | np.integer)
            or self.substeps < 1
        ):
            raise ConfigError(
                f"SimSettings.substeps: expected None or an integer >= 1, got {self.substeps!r}"
            )
        for name in ("stop_on_error", "progress"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(
                    f"SimSettings.{name}: expected true or false, got {getattr(self, name)!r}"
                )

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable dict of the fields."""
        d = dataclasses.asdict(self)
        d["offset"], d["i0"] = list(self.offset), list(self.i0)
        d["seed"] = int(self.seed)
        return d


def build_plant(motor: Any, settings: SimSettings) -> Any:
    """A :class:`~icndm_mpc.systems.pmsm.PMSMPlant` around ``motor`` configured by ``settings``."""
    from icndm_mpc.systems.pmsm import PMSMPlant

    return PMSMPlant(
        motor,
        ts=settings.ts,
        substeps=settings.substeps,
        delay_steps=settings.delay_steps,
        noise_std=settings.noise_std,
        offset=settings.offset,
        seed=int(settings.seed),
    )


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
        The plant's voltage (V) and current (A) limits.
    error
        Message of the :class:`~icndm_mpc.errors.SolverError` that ended the run, else ``None``.
    meta
        JSON-serialisable extras (controller settings, plant, ...).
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
            If ``meta`` holds a value outside the package's JSON policy (:mod:`icndm_mpc.io`);
            nothing is written then.
        """
        npz, js = _paths(path)
        npz.parent.mkdir(parents=True, exist_ok=True)
        arrays = {name: getattr(self, name) for name in _ARRAYS}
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
        atomic_write(npz, lambda f: np.savez(f, **arrays))
        atomic_write(js, lambda f: f.write(text.encode()))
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


def _check_plant(plant: Any, settings: SimSettings) -> None:
    """A ready-made plant must agree with the settings the result will record."""
    checks = [("ts", settings.ts), ("delay_steps", settings.delay_steps),
              ("noise_std", settings.noise_std)]
    if settings.substeps is not None:
        checks.append(("substeps", settings.substeps))
    for name, want in checks:
        if hasattr(plant, name) and not np.isclose(float(getattr(plant, name)), float(want),
                                                   rtol=1e-12, atol=0.0):
            raise ConfigError(
                f"closed_loop: plant.{name} = {getattr(plant, name)!r} disagrees with "
                f"SimSettings.{name} = {want!r}; expected them equal"
            )
    if hasattr(plant, "offset") and not np.allclose(plant.offset, settings.offset, rtol=1e-12,
                                                    atol=0.0):
        raise ConfigError(
            f"closed_loop: plant.offset = {list(plant.offset)} disagrees with SimSettings.offset "
            f"= {list(settings.offset)}; expected them equal"
        )


def _checked_inputs(
    plant: Any, controller: Controller, references: np.ndarray, speed_profile: np.ndarray,
    settings: SimSettings | None,
) -> tuple[Any, np.ndarray, np.ndarray, SimSettings]:
    """The validated inputs of :func:`closed_loop` (its Raises section, except SolverError)."""
    settings = SimSettings() if settings is None else settings
    if not isinstance(settings, SimSettings):
        raise ConfigError(f"closed_loop settings: expected SimSettings, got {type(settings)}")
    if not isinstance(controller, Controller):
        raise ConfigError(f"closed_loop controller: expected a Controller, got {type(controller)}")
    ref = as_array(references, "closed_loop references", (None, 2))
    n = ref.shape[0]
    if n == 0:
        raise ShapeError("closed_loop references: expected at least one sample, got shape (0, 2)")
    omega = as_array(speed_profile, "closed_loop speed_profile", (None,))
    if omega.shape[0] != n:
        raise ShapeError(f"closed_loop speed_profile: expected shape ({n},), got {omega.shape}")
    if not (hasattr(plant, "step") and hasattr(plant, "reset")):
        plant = build_plant(plant, settings)
    _check_plant(plant, settings)
    i_max = float(getattr(plant, "i_max", math.inf))
    ref_norm = np.hypot(ref[:, 0], ref[:, 1])
    k_bad = int(np.argmax(ref_norm))
    if ref_norm[k_bad] > i_max * (1.0 + 1e-12):
        raise ConfigError(
            f"closed_loop references: expected |i_ref| <= the plant's current limit {i_max:g} A, "
            f"got {ref_norm[k_bad]:.6g} A at sample {k_bad}"
        )
    return plant, ref, omega, settings


def _run_meta(controller: Controller, plant: Any) -> dict[str, Any]:
    """The result's ``meta``: controller settings, plant class and motor parameters."""
    meta: dict[str, Any] = {}
    ctrl_settings = getattr(controller, "settings", None)
    if dataclasses.is_dataclass(ctrl_settings) and not isinstance(ctrl_settings, type):
        meta["controller_settings"] = jsonable(ctrl_settings)
    motor = getattr(plant, "motor", None)
    if motor is not None:
        meta["plant"] = type(motor).__name__
        if hasattr(motor, "params") and callable(motor.params):
            meta["motor_params"] = jsonable(motor.params())
    return meta


def closed_loop(
    plant: Any,
    controller: Controller,
    references: np.ndarray,
    speed_profile: np.ndarray,
    settings: SimSettings | None = None,
) -> ClosedLoopResult:
    """Run ``controller`` against ``plant`` for ``T`` samples.

    Parameters
    ----------
    plant
        A :class:`~icndm_mpc.systems.pmsm.PMSMPlant` whose ``ts``, ``delay_steps``,
        ``noise_std``, ``offset`` (and ``substeps`` if set) agree with ``settings``, or a motor
        (:class:`~icndm_mpc.systems.pmsm.PMSMTruth` / ``PMSMNominal``) that is wrapped with
        :func:`build_plant`.
    controller
        Any :class:`~icndm_mpc.control.base.Controller`.
    references
        Current references (T, 2) in A.
    speed_profile
        Electrical speed (T,) in rad/s.
    settings
        :class:`SimSettings` (default: ``SimSettings()``).

    Returns
    -------
    ClosedLoopResult
        The run (truncated at the failing step if a ``SolverError`` ended it and
        ``settings.stop_on_error`` is false).

    Raises
    ------
    ShapeError, NonFiniteError
        On badly shaped (or empty) or non-finite references or speeds.
    ConfigError
        If a ready-made plant disagrees with ``settings``, or if a reference lies beyond the
        plant's current limit (``|i_ref| > i_max``): such a profile is infeasible by
        definition and is rejected before the first step (the MPCs treat the limit softly and
        the PI not at all, so running it would drive the motor past ``i_max``).
    SolverError
        From the controller, when ``settings.stop_on_error`` (with ``exc.partial_result``).
    """
    plant, ref, omega, settings = _checked_inputs(plant, controller, references, speed_profile,
                                                  settings)
    n = ref.shape[0]
    i_meas = np.full((n + 1, 2), np.nan)
    i_true = np.full((n + 1, 2), np.nan)
    v_cmd = np.full((n, 2), np.nan)
    v_applied = np.full((n, 2), np.nan)
    status: list[str] = []
    iterations = np.zeros(n, dtype=np.int64)
    compute = np.zeros(n)

    i_meas[0] = plant.reset(settings.i0, seed=int(settings.seed))
    i_true[0] = plant.i_true
    controller.reset()
    error: str | None = None
    name = getattr(controller, "name", type(controller).__name__)
    bar = tqdm(range(n), desc=f"closed loop {name}", disable=not settings.progress,
               mininterval=0.5, leave=False)
    exc_out: SolverError | None = None
    for k in bar:
        try:
            action = controller.step(i_meas[k], ref[k], omega[k : k + 1])
        except SolverError as exc:
            error, exc_out = f"step {k}: {exc}", exc
            break
        u = as_array(action.u, f"controller {name} action.u at step {k}", (2,))
        i_meas[k + 1] = plant.step(u, omega[k])
        i_true[k + 1] = plant.i_true
        v_cmd[k] = u
        v_applied[k] = plant.last_applied_voltage
        status.append(action.status)
        iterations[k] = action.iterations
        compute[k] = action.compute_time_s
    bar.close()

    m = len(status)
    ts = settings.ts
    meta = _run_meta(controller, plant)
    result = ClosedLoopResult(
        t=np.arange(m + 1) * ts,
        i_meas=i_meas[: m + 1],
        i_true=i_true[: m + 1],
        i_ref=ref[:m],
        v_cmd=v_cmd[:m],
        v_applied=v_applied[:m],
        omega_e=omega[:m],
        status=np.array(status, dtype="<U8"),
        iterations=iterations[:m],
        compute_time_s=compute[:m],
        controller=str(name),
        settings=settings,
        u_max=float(plant.u_max),
        i_max=float(plant.i_max),
        error=error,
        meta=meta,
    )
    if exc_out is not None and settings.stop_on_error:
        exc_out.partial_result = result  # type: ignore[attr-defined]
        raise exc_out
    return result
