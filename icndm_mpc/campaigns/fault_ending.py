"""Faults that end cleanly: a speed sensor fault during a ramp, and a fuzz of every input.

Two checks of what an MPC is left with once a fault has passed:

* **Speed faults during a ramp** (:func:`run_speed_fault`): while the speed ramps up along a
  reference near the current limit, the speed the controller is told is stuck at its value
  when the fault began (:data:`STUCK_MS`) or has its sign flipped (:data:`FLIP_MS`); the plant
  is untouched. Each run is paired with the fault-free run of the same controller and judged
  after the fault ends: the samples whose true current exceeds ``i_max``, and the RMS of
  ``|i_true - i_ref|`` over 5-15 ms after the end (:data:`WINDOW_MS`) against the fault-free
  run's over the same window.
* **A fuzz** (:func:`fuzz`): bursts of NaN, inf and huge measurements, references, speeds and
  applied voltages (:data:`FUZZ_KINDS`) between stretches of clean inputs of a steady
  operating point, stepped directly (no plant); after every burst, how many clean samples
  until the step returns ``"ok"`` again, without a call to ``reset``. A step that raises
  (a non-finite argument, the ``max_failures``-th failed solve) counts as not ok.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from icndm_mpc._core.errors import IcndmError
from icndm_mpc.control.base import Action, Controller, ControllerWrapper, SampleContext

__all__ = ["STUCK_MS", "FLIP_MS", "WINDOW_MS", "FAULT_START_MS", "FUZZ_KINDS", "SpeedFault",
           "ramp_profile", "run_speed_fault", "fuzz", "recovery_summary", "FAULT_CONTROLLERS",
           "VARIANTS", "run_fault_ending", "render", "write_report"]

#: Length of the stuck-speed fault (ms).
STUCK_MS = 50.0
#: Length of the sign-flip fault (ms).
FLIP_MS = 20.0
#: The judged window after the fault ends (ms).
WINDOW_MS = (5.0, 15.0)
#: When the fault begins (ms after the start).
FAULT_START_MS = 30.0
#: Fault kinds of the fuzz: which input, and how.
FUZZ_KINDS = ("measurement-nan", "measurement-inf", "measurement-huge", "reference-nan",
              "reference-huge", "speed-nan", "speed-huge", "applied-nan", "applied-huge",
              "limit-huge")


class SpeedFault(ControllerWrapper):
    """The controller told a faulted speed on samples ``[k0, k1)``: ``"stuck"`` (the speed
    measured at ``k0`` throughout) or ``"flip"`` (the measured speed's negative)."""

    def __init__(self, inner: Controller, kind: str, k0: int, k1: int) -> None:
        super().__init__(inner)
        if kind not in ("stuck", "flip", "none"):
            raise ValueError(f"kind: expected 'stuck', 'flip' or 'none', got {kind!r}")
        self.kind, self.k0, self.k1 = kind, int(k0), int(k1)
        self.k = 0
        self._held: np.ndarray | None = None

    def reset(self) -> None:
        self.k = 0
        self._held = None
        super().reset()

    def step(self, measurement: np.ndarray, reference: np.ndarray, exogenous: np.ndarray,
             context: SampleContext | None = None) -> Action:
        w = np.asarray(exogenous, dtype=float)
        if self.kind != "none" and self.k0 <= self.k < self.k1:
            if self._held is None:
                self._held = w.copy()
            w = self._held.copy() if self.kind == "stuck" else -w
        self.k += 1
        return super().step(measurement, reference, w, context)


def ramp_profile(params: Any, ts: float, duration: float = 0.12,
                 torque: float = 1.2) -> tuple[np.ndarray, np.ndarray]:
    """References (T, 2) and electrical speed (T,): a ramp from ``n_nom / 3`` to ``n_nom``
    under the reference generator's currents for ``torque`` times the rated torque at the
    top speed, scaled onto the current limit (``|i*| = i_max``: any overshoot crosses it),
    as one :class:`~icndm_mpc.campaigns.profile.Segment` of given currents."""
    from icndm_mpc.campaigns.profile import Segment, build_profile, profile_references
    from icndm_mpc.control.torque import rated_torque
    from icndm_mpc.plants.pmsm import nominal_flux_linkage

    gen = profile_references(params)
    w_top = params.rpm_to_omega_e(params.n_nom)
    ref = gen.reference(torque * rated_torque(params, nominal_flux_linkage), w_top)
    i_ref = np.array([ref.i_d, ref.i_q]) * (params.i_max / math.hypot(ref.i_d, ref.i_q))
    ramp = Segment("ramp on the current limit", duration, (params.n_nom / 3, params.n_nom),
                   currents=((float(i_ref[0]), float(i_ref[1])),))
    refs, speed, _ = build_profile([ramp], ts, params)
    return refs, speed


def run_speed_fault(ctrl: Controller, kind: str, motor: Any, seed: int = 0,
                    noise_std: float = 0.0) -> dict[str, Any]:
    """One speed fault of ``kind`` (``"stuck"``: :data:`STUCK_MS`, ``"flip"``: :data:`FLIP_MS`)
    and its fault-free twin: samples above ``i_max`` after the end, the window's RMSEs (A)."""
    from icndm_mpc.closedloop.sim import SimSettings, build_plant, closed_loop

    params = motor.params
    ts = float(ctrl.ts)
    length = STUCK_MS if kind == "stuck" else FLIP_MS
    k0 = int(round(FAULT_START_MS * 1e-3 / ts))
    k1 = k0 + int(round(length * 1e-3 / ts))
    w0, w1 = (k1 + int(round(t * 1e-3 / ts)) for t in WINDOW_MS)
    refs, speed = ramp_profile(params, ts)
    sim = SimSettings(ts=ts, delay_steps=int(ctrl.delay_steps), seed=seed, noise_std=noise_std,
                      stop_on_error=False, progress=False)
    out: dict[str, Any] = {"kind": kind, "length_ms": length, "fault_samples": [k0, k1]}
    for tag, fk in (("free", "none"), ("fault", kind)):
        res = closed_loop(build_plant(motor, sim), SpeedFault(ctrl, fk, k0, k1), refs, speed,
                          sim)
        ok = res.error is None and len(res.i_ref) == len(refs)
        i_true = res.i_true[1:]
        err = np.linalg.norm(i_true - res.i_ref, axis=1)
        mag = np.linalg.norm(i_true, axis=1)
        out[f"error_{tag}"] = res.error
        out[f"rmse_{tag}_A"] = float(np.sqrt(np.mean(err[w0:w1] ** 2))) if ok else None
        out[f"above_i_max_after_{tag}"] = int(np.sum(mag[k1:] > params.i_max)) if ok else None
        out[f"peak_after_{tag}_A"] = float(mag[k1:].max()) if ok else None
        out[f"above_i_max_during_{tag}"] = int(np.sum(mag[k0:k1] > params.i_max)) if ok else None
    r, r0 = out["rmse_fault_A"], out["rmse_free_A"]
    out["rmse_excess_A"] = None if r is None or r0 is None else r - r0
    out["done"] = bool(out["above_i_max_after_fault"] == 0 and out["rmse_excess_A"] is not None
                       and abs(out["rmse_excess_A"]) <= 1.0)
    return out


def _burst(kind: str, rng: np.random.Generator, y: np.ndarray, ref: np.ndarray,
           w: np.ndarray, u_max: float) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                SampleContext]:
    """One faulted sample's arguments of ``kind``."""
    y, ref, w = y.copy(), ref.copy(), w.copy()
    applied, limit = None, u_max
    huge = float(10.0 ** rng.uniform(3, 300))
    sign = float(rng.choice([-1.0, 1.0]))
    what, how = kind.split("-")
    val = {"nan": math.nan, "inf": sign * math.inf, "huge": sign * huge}[how]
    j = int(rng.integers(0, 2))
    if what == "measurement":
        y[j] = val
    elif what == "reference":
        ref[j] = val
    elif what == "speed":
        w[0] = val
    elif what == "applied":
        applied = np.zeros(2)
        applied[j] = val
    else:  # limit: a reported voltage limit far above the controller's
        limit = huge
    return y, ref, w, SampleContext(u_max=limit, applied=applied)


def fuzz(ctrl: Controller, steps: int, seed: int = 0, burst: tuple[int, int] = (1, 30),
         clean: int = 40, y: Sequence[float] = (-40.0, 150.0),
         ref: Sequence[float] = (-40.0, 150.0), w: float = 500.0,
         u_max: float | None = None) -> list[dict[str, Any]]:
    """Step ``ctrl`` ``steps`` times: bursts of random faults (lengths drawn from ``burst``,
    kinds from :data:`FUZZ_KINDS`) each followed by ``clean`` samples of clean inputs; returns
    one record per burst: its kinds, and ``recovered_after`` (clean samples until the step
    returned ``"ok"``; ``None``: not within ``clean``). The clean inputs are a steady
    operating point (``y``, ``ref`` in A, ``w`` in rad/s) and report the applied voltage as
    the last command."""
    rng = np.random.default_rng(seed)
    y0, r0, w0 = np.array(y, float), np.array(ref, float), np.array([float(w)])
    um = float(getattr(ctrl, "u_max", 1.0) if u_max is None else u_max)
    ctrl.reset()
    u_last = np.zeros(2)
    out: list[dict[str, Any]] = []
    k = 0
    while k < steps:
        n = int(rng.integers(burst[0], burst[1] + 1))
        kinds = [str(rng.choice(FUZZ_KINDS)) for _ in range(n)]
        for kind in kinds:
            args = _burst(kind, rng, y0, r0, w0, um)
            try:
                a = ctrl.step(*args)
                u_last = a.u
            except (IcndmError, ValueError):
                pass
            k += 1
        rec: dict[str, Any] = {"kinds": kinds, "recovered_after": None}
        for c in range(clean):
            ctx = SampleContext(u_max=um, applied=u_last.copy())
            yk = y0 + rng.normal(0.0, 0.5, 2)
            try:
                a = ctrl.step(yk, r0, w0, ctx)
                u_last = a.u
                ok = a.status == "ok"
            except IcndmError:
                ok = False
            k += 1
            if ok and rec["recovered_after"] is None:
                rec["recovered_after"] = c + 1
            elif not ok:
                rec["recovered_after"] = None  # ok must hold from then on
        out.append(rec)
    return out


def recovery_summary(records: Sequence[dict[str, Any]], within: int = 10) -> dict[str, Any]:
    """Bursts, how many recovered within ``within`` clean samples, the worst recovery."""
    rec = [r["recovered_after"] for r in records]
    worst = None if any(r is None for r in rec) else max(rec, default=0)
    return {"bursts": len(rec), "recovered_within": sum(r is not None and r <= within
                                                       for r in rec),
            "never": sum(r is None for r in rec), "worst": worst}


#: Controllers of the campaign (the registry's).
FAULT_CONTROLLERS = ("icndm-nmpc", "icndm-rti-py", "icndm-rti")
#: Settings variants: as shipped, and with the calibrated tube (``current_tightening``).
VARIANTS = {"shipped": {}, "tube": {"current_tightening": True}}


def _build(name: str, motor: Any, overrides: dict[str, Any], root: Any) -> Controller:
    from icndm_mpc.campaigns.registry import build_controller
    from icndm_mpc.campaigns.stress import settings_dir

    if not overrides:
        return build_controller(name, motor)
    folder = settings_dir({"nmpc.toml": overrides, "rti.toml": overrides}, root)
    return build_controller(name, motor, settings_dir=folder)


def run_fault_ending(controllers: Sequence[str] = FAULT_CONTROLLERS, fuzz_steps: int = 20000,
                     seed: int = 0, progress: bool = False) -> dict[str, Any]:
    """Both speed faults for every controller and variant (:data:`VARIANTS`), and the fuzz
    of ``fuzz_steps`` for the RTIs (``estimator_voltage = "applied"``: the applied voltage
    is used, and so fuzzed); the default motor file."""
    import tempfile
    from pathlib import Path

    from icndm_mpc.plants.motor import load_motor

    motor = load_motor()
    out: dict[str, Any] = {"speed_faults": {}, "fuzz": {}, "seed": seed,
                           "fuzz_steps": fuzz_steps}
    with tempfile.TemporaryDirectory(prefix="fault-ending-") as tmp:
        for variant, over in VARIANTS.items():
            root = Path(tmp) / variant
            root.mkdir()
            for name in controllers:
                ctrl = _build(name, motor, over, root)
                for kind in ("stuck", "flip"):
                    r = run_speed_fault(ctrl, kind, motor, seed=seed)
                    out["speed_faults"].setdefault(variant, {}).setdefault(name, {})[kind] = r
                    if progress:
                        print(f"[fault-ending] {variant:7s} {name:13s} {kind:5s} above i_max "
                              f"after: {r['above_i_max_after_fault']} (peak "
                              f"{r['peak_after_fault_A']} A), RMSE {r['rmse_fault_A']} vs "
                              f"{r['rmse_free_A']} A", flush=True)
        root = Path(tmp) / "applied"
        root.mkdir()
        for name in controllers:
            if name.endswith("nmpc") or fuzz_steps <= 0:
                continue
            ctrl = _build(name, motor, {"estimator_voltage": "applied"}, root)
            recs = fuzz(ctrl, fuzz_steps, seed=seed)
            out["fuzz"][name] = recovery_summary(recs)
            if progress:
                print(f"[fault-ending] fuzz {name}: {out['fuzz'][name]}", flush=True)
    return out


def render(results: dict[str, Any]) -> str:
    """The Markdown section of :func:`run_fault_ending`."""
    from icndm_mpc._core.io import markdown_table

    def num(v: Any) -> str:
        return "-" if v is None else f"{v:.3f}" if isinstance(v, float) else str(v)

    rows = [[variant, name, kind, num(r["above_i_max_after_fault"]),
             num(r["peak_after_fault_A"]), num(r["rmse_fault_A"]), num(r["rmse_free_A"]),
             "yes" if r["done"] else "no"]
            for variant, by in results["speed_faults"].items() for name, kinds in by.items()
            for kind, r in kinds.items()]
    fz = [[name, str(s["bursts"]), str(s["recovered_within"]), str(s["never"]),
           num(s["worst"])] for name, s in results["fuzz"].items()]
    lo, hi = WINDOW_MS
    lines = [
        "## fault-ending", "",
        f"The speed the controller is told is stuck for {STUCK_MS:g} ms, or has its sign "
        f"flipped for {FLIP_MS:g} ms, from {FAULT_START_MS:g} ms into a ramp from n_nom / 3 "
        "to n_nom with the reference on the current limit (|i*| = i_max; saturating truth of "
        f"the default motor file, one-step delay, no noise, seed {results['seed']}). Judged "
        f"after the fault ends: samples of the true current above i_max, and the RMSE over "
        f"{lo:g}-{hi:g} ms after the end against the fault-free run's over the same window "
        "(target: 0 samples, within 1 A). `shipped`: the settings files as shipped; `tube`: "
        "with `current_tightening = true`.", "",
        markdown_table(["settings", "controller", "fault", "samples above i_max after",
                        "peak after [A]", "RMSE window [A]", "fault-free [A]", "met"], rows),
        ""]
    if fz:
        lines += [
            f"Fuzz: {results['fuzz_steps']} steps of bursts (1-30 samples of NaN, inf or huge "
            "measurements, references, speeds, applied voltages, voltage limits) each followed "
            "by 40 clean samples of a steady operating point, no reset "
            "(`estimator_voltage = \"applied\"`); target: ok again within 10 clean samples "
            "after every burst.", "",
            markdown_table(["controller", "bursts", "ok within 10", "never ok",
                            "worst [samples]"], fz), ""]
    return "\n".join(lines)


def write_report(out_dir: Any, controllers: Sequence[str] = FAULT_CONTROLLERS,
                 fuzz_steps: int = 20000, seed: int = 0, progress: bool = False) -> Any:
    """Run :func:`run_fault_ending`; write ``fault_ending.json`` and ``fault_ending.md`` into
    ``out_dir``; returns the Markdown file."""
    from pathlib import Path

    from icndm_mpc._core.io import atomic_write_text, write_json

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    results = run_fault_ending(controllers, fuzz_steps, seed, progress)
    write_json(out / "fault_ending.json", results)
    path = out / "fault_ending.md"
    atomic_write_text(path, render(results))
    return path
