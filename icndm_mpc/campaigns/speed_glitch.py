"""Speed glitches (issue #24): one bad speed sample must not disable an MPC.

The measured speed the controller is told is corrupted for a few samples (the plant's speed is
untouched): a single sample of 1e6 or 1e5 rad/s, 3e4 rad/s ten times, 1e4 rad/s a hundred
times (:data:`GLITCHES`). Before the speed screen
(:class:`~icndm_mpc.control.plausibility.ExogenousScreen`) such a glitch ran the prediction to
1e8-1e28 A and every good current sample after it was flagged implausible, until the MPCs
raised. Each run here is paired with the glitch-free run of the same controller, and judged on
the :data:`GOOD` samples after the glitch: how many the controller flagged (``implausible``,
``exogenous_implausible``), and the RMS of ``|i_true - i_ref|`` there against the glitch-free
run's.

The controllers are the registry's (:func:`~icndm_mpc.campaigns.registry.build_controller`
for the default motor file: the speed screen's ``speed_max`` and, from the file's
``[mechanics]``, its rate bound) plus ``c-library``: the standalone C library of
``icndm-mpc codegen`` (:func:`~icndm_mpc.control.compiled.standalone.write_library`) compiled as
a shared library and stepped with its compiled-in default settings (:class:`LibraryStepper`).
"""

from __future__ import annotations

import ctypes
import math
import subprocess
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from icndm_mpc._core.errors import ExportError
from icndm_mpc.campaigns.profile import Segment, build_profile
from icndm_mpc.campaigns.registry import build_controller, shipped_model
from icndm_mpc.closedloop.report import coverage_cell, coverage_metrics
from icndm_mpc.closedloop.sim import MOTOR_INVERTER, SimSettings, build_plant, closed_loop
from icndm_mpc.control.base import Action, Controller, ControllerWrapper, SampleContext
from icndm_mpc.plants.pmsm import PMSMParams, PMSMTruth

__all__ = ["GLITCHES", "GOOD", "GLITCH_CONTROLLERS", "SpeedSensorFault", "LibraryStepper",
           "glitch_profile", "run_glitch", "run_glitches", "glitch_table", "write_glitch_report"]

#: The glitches: (measured speed in rad/s, samples in a row).
GLITCHES = ((1e6, 1), (1e5, 1), (3e4, 10), (1e4, 100))
#: Good samples after a glitch that are judged.
GOOD = 200
#: Controllers of the campaign (``c-library``: :class:`LibraryStepper`).
GLITCH_CONTROLLERS = ("icndm-rti", "icndm-rti-py", "icndm-nmpc", "c-library")
TS = 1e-4  # s, the sample time of the glitch runs
_K0 = 50  # first glitch sample (after the first reference step has settled)
_FLAGS = ("implausible", "exogenous_implausible", "reanchored")


class SpeedSensorFault(ControllerWrapper):
    """The controller told ``glitches[k]`` instead of the measured speed at sample ``k``; it
    records the flags of every :class:`Action` (``flags[name]``, one bool per sample)."""

    def __init__(self, inner: Controller, glitches: Mapping[int, float]) -> None:
        super().__init__(inner)
        self.glitches = {int(k): float(v) for k, v in glitches.items()}
        self.reset_counts()

    def reset_counts(self) -> None:
        self.k = 0
        self.flags: dict[str, list[bool]] = {f: [] for f in _FLAGS}

    def reset(self) -> None:
        self.reset_counts()
        super().reset()

    def step(self, measurement: np.ndarray, reference: np.ndarray, exogenous: np.ndarray,
             context: SampleContext | None = None) -> Action:
        w = exogenous
        if self.k in self.glitches:
            w = np.full(np.shape(exogenous), self.glitches[self.k])
        self.k += 1
        a = super().step(measurement, reference, w, context)
        for f in _FLAGS:
            self.flags[f].append(bool(a.info.get(f, False)))
        return a


class LibraryStepper(Controller):
    """The standalone C library (``icndm-mpc codegen``) as a controller: its own default
    settings (``icndm_rti_defaults``, the speed screen's limits included), one
    ``icndm_rti_step`` per sample through ``ctypes``."""

    name = "c-library"

    def __init__(self, model: Any, settings: Any, params: Any, folder: Path) -> None:
        from icndm_mpc.control.compiled.abi import check_layout, info_type
        from icndm_mpc.control.compiled.build import include_flags, source_files, uses_daqp
        from icndm_mpc.control.compiled.standalone import write_library

        write_library(model, settings, folder, params=params)
        lib = folder / "libicndm_rti.so"
        daqp = uses_daqp(settings)
        src = [str(f.relative_to(folder)) for f in source_files(folder, daqp)]
        cmd = ["cc", "-O2", "-fPIC", "-shared", *include_flags(folder, daqp), *src,
               "icndm_rti_model.c", "-o", lib.name, "-lm"]
        proc = subprocess.run(cmd, cwd=folder, capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            raise ExportError(f"c-library: expected the library to compile, got: "
                              f"{proc.stderr[-2000:]}")
        self._lib = ctypes.CDLL(str(lib))
        nx, ne = int(model.n_states), int(model.n_exogenous)
        size = check_layout(self._lib, nx, int(model.n_inputs) - ne, ne, int(settings.horizon),
                            daqp)
        self._ws = (ctypes.c_double * (size // 8 + 1))()  # its state: the library's defaults
        vp = ctypes.c_void_p
        self._lib.icndm_rti_step.argtypes = [vp] * 6
        self._lib.icndm_rti_step.restype = ctypes.c_int
        self._lib.icndm_rti_reset.argtypes = [vp]
        self.ts, self.delay_steps = float(settings.ts), int(settings.delay_compensation)
        self.settings = settings
        self._info = info_type(nx, int(settings.horizon))()
        self._u = np.zeros(2)

    def reset(self) -> None:
        self._lib.icndm_rti_reset(ctypes.addressof(self._ws))

    def step(self, measurement: np.ndarray, reference: np.ndarray, exogenous: np.ndarray,
             context: SampleContext | None = None) -> Action:
        bufs = [np.ascontiguousarray(v, dtype=float) for v in (measurement, reference,
                                                                exogenous)]
        rc = self._lib.icndm_rti_step(ctypes.addressof(self._ws),
                                      *(b.ctypes.data for b in bufs), self._u.ctypes.data,
                                      ctypes.addressof(self._info))
        info = {f: bool(getattr(self._info, f)) for f in _FLAGS}
        return Action(self._u.copy(), "ok" if rc == 0 else f"rc {rc}", self._info.iterations,
                      0.0, info)


def glitch_profile(count: int, params: PMSMParams) -> tuple[np.ndarray, np.ndarray, slice]:
    """References (T, 2) in A (a step half-way through the glitch), the electrical speed (T,)
    at 1500 rpm and the judged samples of a glitch of ``count`` samples at sample 50."""
    T = _K0 + count + GOOD
    k = _K0 + count // 2
    segments = (Segment("before the step", k * TS, (1500.0, 1500.0), currents=((-40.0, 150.0),)),
                Segment("after the step", (T - k) * TS, (1500.0, 1500.0),
                        currents=((-60.0, 220.0),)))
    refs, speed, _ = build_profile(segments, TS, params)
    return refs, speed, slice(_K0 + count, T)


def _controller(name: str, motor: Any, tmp: Path) -> Controller:
    if name != "c-library":
        return build_controller(name, motor)
    from icndm_mpc._core.resources import RESOURCES
    from icndm_mpc.control.base import load_settings
    from icndm_mpc.control.settings import RTISettings

    settings = load_settings(RTISettings, RESOURCES / "controllers" / "rti.toml")
    model = shipped_model(RESOURCES / "models" / "pmsm_icndm")
    return LibraryStepper(model, settings, motor, tmp / "c-library")


def run_glitch(ctrl: Controller, value: float, count: int, params: PMSMParams,
               seed: int = 0, inverter: Any = MOTOR_INVERTER) -> dict[str, Any]:
    """One glitch and its glitch-free twin for ``ctrl``: flagged good samples, RMSEs (A).
    ``inverter``: the plant's (:func:`~icndm_mpc.closedloop.sim.build_plant`; ``None``: ideal)."""
    refs, speed, good = glitch_profile(count, params)
    sim = SimSettings(ts=TS, delay_steps=1, seed=seed, stop_on_error=False, progress=False)
    out: dict[str, Any] = {"value_rad_s": value, "count": count}
    for tag, glitches in (("free", {}), ("glitch", {_K0 + j: value for j in range(count)})):
        wrapped = SpeedSensorFault(ctrl, glitches)
        plant = build_plant(PMSMTruth(params), sim, inverter=inverter)
        res = closed_loop(plant, wrapped, refs, speed, sim)
        err = np.linalg.norm(res.i_true[1:] - res.i_ref, axis=1)
        n = len(res.i_ref)
        ok = res.error is None and n == len(refs)
        out[f"rmse_{tag}_A"] = float(np.sqrt(np.mean(err[good] ** 2))) if ok else None
        out[f"error_{tag}"] = res.error
        if tag == "glitch":
            fl = wrapped.flags
            out["flagged_good"] = (sum(a or b for a, b in zip(fl["implausible"][good],
                                                               fl["exogenous_implausible"][good],
                                                               strict=True)) if ok else None)
            out["speed_flagged_in_glitch"] = sum(fl["exogenous_implausible"][_K0:_K0 + count])
            out["reanchored"] = sum(fl["reanchored"])
            out["data_coverage"] = coverage_metrics(res)  # None: no model card's region
    r, r0 = out["rmse_glitch_A"], out["rmse_free_A"]
    out["rmse_excess_A"] = None if r is None or r0 is None else r - r0
    out["done"] = bool(out["flagged_good"] is not None and out["flagged_good"] <= 5
                       and out["rmse_excess_A"] is not None and abs(out["rmse_excess_A"]) <= 1.0)
    return out


def run_glitches(controllers: Sequence[str] = GLITCH_CONTROLLERS, seed: int = 0,
                 progress: bool = False) -> dict[str, list[dict[str, Any]]]:
    """Every glitch of :data:`GLITCHES` for every controller: ``{name: [run_glitch, ...]}``.

    The controllers are built for the default motor file (:func:`~icndm_mpc.plants.motor.
    load_motor`): the speed screen's rate bound from its mechanics, as a drive gets it."""
    from icndm_mpc.plants.motor import load_motor

    motor = load_motor()
    params = motor.params
    out: dict[str, list[dict[str, Any]]] = {}
    with tempfile.TemporaryDirectory(prefix="speed-glitch-") as tmp:
        for name in controllers:
            ctrl = _controller(name, motor, Path(tmp))
            out[name] = []
            for value, count in GLITCHES:
                r = run_glitch(ctrl, value, count, params, seed)
                out[name].append(r)
                if progress:
                    print(f"[speed-glitch] {name:13s} {value:8.0e} x{count:<3d} flagged "
                          f"{r['flagged_good']} of {GOOD}, rmse {r['rmse_glitch_A']} vs "
                          f"{r['rmse_free_A']} A", flush=True)
    return out


def glitch_table(results: Mapping[str, Sequence[Mapping[str, Any]]]) -> tuple[list[str],
                                                                             list[list[Any]]]:
    """Header and rows of the report's table of :func:`run_glitches`."""
    def num(v: Any) -> str:
        return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.2f}"

    rows = [[name, f"{r['value_rad_s']:.0e} x {r['count']}", str(r["speed_flagged_in_glitch"]),
             str(r["flagged_good"]), num(r["rmse_glitch_A"]), num(r["rmse_free_A"]),
             "yes" if r["done"] else "no", coverage_cell(r.get("data_coverage"))]
            for name, runs in results.items() for r in runs]
    return (["controller", "glitch", "speed flagged in it", f"flagged of the {GOOD} after",
             "RMSE after [A]", "glitch-free [A]", "within 5 flags and 1 A",
             "outside the data region"], rows)


def write_glitch_report(out_dir: str | Path, controllers: Sequence[str] = GLITCH_CONTROLLERS,
                        seed: int = 0, progress: bool = False) -> Path:
    """Run :func:`run_glitches`; write ``speed_glitch.json`` and ``speed_glitch.md`` (the
    stress report includes the latter) into ``out_dir``; returns the Markdown file."""
    from icndm_mpc._core.io import atomic_write_text, markdown_table, write_json

    out = Path(out_dir)
    results = run_glitches(controllers, seed=seed, progress=progress)
    write_json(out / "speed_glitch.json", {"glitches": GLITCHES, "good_samples": GOOD,
                                           "seed": seed, "results": results})
    head, rows = glitch_table(results)
    said = ", ".join(f"{v:.0e} rad/s x {n}" for v, n in GLITCHES)
    from icndm_mpc.plants.motor import load_motor

    motor = load_motor()
    rate = motor.speed_rate()
    bound = ("no [mechanics]: the fallback bound" if rate is None else
             f"its [mechanics] give at most {rate:.3g} rad/s per sample")
    text = "\n".join([
        "## speed-glitch", "",
        f"The speed the controller is told is {said} from sample {_K0} (the plant turns at "
        f"1500 rpm throughout; saturating truth, one-step delay, no noise, seed {seed}); each "
        f"run is judged on the {GOOD} samples after the glitch against the same controller's "
        "glitch-free run (target: at most 5 flagged, RMSE within 1 A). The controllers are "
        f"built for the default motor file ({bound}; the screens' defaults).", "",
        markdown_table(head, rows), ""])
    path = out / "speed_glitch.md"
    atomic_write_text(path, text)
    return path
