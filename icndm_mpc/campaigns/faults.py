"""The PMSM fault campaign: fault definitions, the faulted runs and their outcome.

Each fault is a separate closed-loop run on the saturating truth plant. The fault acts on the
PLANT only: the controllers are built once from the nominal motor parameters
(:class:`~icndm_mpc.plants.pmsm.PMSMParams`) and keep their models, limits and settings. The
faults are listed in :data:`FAULTS` (``scenarios/pmsm_faults.py`` is the command line and the
report).

The plant reports its DC-link voltage every sample and the closed loop hands the circle
``U_dc(k) / sqrt(3)`` to the controllers (``SampleContext.u_max``). ``voltage_violations`` counts
commanded voltages outside the circle the PLANT had at that sample (tolerance 1e-6 V);
``clipped_samples`` the samples in which the inverter cut the voltage that acted (under
``udc-20`` a command given just before the sag acts after it); ``voltage_violations_own_limit``
counts the commands outside the controllers' nominal circle.

``recovered``: for every reference segment whose references are reachable in steady state on
the faulted plant, the mean of ``|i_true - i_ref|`` (A, vector norm, true currents) over the last
20 % of the segment (at least 10 samples) is at most :data:`RECOVERY_BAND_A`; and the run was not
ended by a solver error. Fault events (bursts, speed changes) happen mid-segment, so the segment
end is "after the fault".
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from icndm_mpc._core.errors import ConfigError, DataFileError, IcndmError
from icndm_mpc._core.validate import positive
from icndm_mpc.campaigns.fault_outcome import RECOVERY_BAND_A, evaluate_run, failure_reasons
from icndm_mpc.campaigns.profile import Segment, build_profile
from icndm_mpc.campaigns.registry import CONTROLLERS, build_controller, model_identity
from icndm_mpc.closedloop.sim import SimSettings, build_plant, closed_loop
from icndm_mpc.control.base import Action, Controller, ControllerWrapper, SampleContext
from icndm_mpc.control.inject import can_inject, fail_next_solves
from icndm_mpc.plants.pmsm import PMSMParams, PMSMTruth, steady_state_voltage
from icndm_mpc.plants.protocol import default_drive

__all__ = [
    "CURRENTS",
    "DEFAULT_DURATION",
    "FAULTS",
    "RECOVERY_BAND_A",
    "SPEED_RPM",
    "SPIKE_CURRENT",
    "FailureBurst",
    "Fault",
    "evaluate_run",
    "failure_reasons",
    "fault_profile",
    "faulted_plant",
    "merge_campaigns",
    "run_campaign",
]

DEFAULT_DURATION = 0.05
SPEED_RPM = 1500.0
#: Reference segments (i_d*, i_q*) in A, equal length; all reachable at 1500 rpm even with
#: U_dc -20 % (checked per run on the faulted plant and recorded).
CURRENTS = ((0.0, 100.0), (-40.0, 200.0), (-40.0, -120.0), (0.0, 150.0))
#: The reference of the spike fault (A), held for the whole run.
SPIKE_CURRENT = (-40.0, 150.0)


@dataclass(frozen=True)
class Fault:
    """One fault of the campaign (acts on the plant only).

    Attributes
    ----------
    name
        Identifier (``metrics.json`` key).
    description
        One line for the report.
    scale
        Multiplicative changes of :class:`PMSMParams` fields of the plant.
    noise_std
        Sensor noise std in A.
    offset
        Sensor offset ``(d, q)`` in A.
    extra_delay
        Extra samples of transport delay on top of the plant's one-step computation delay.
    speed_events
        Use the speed profile with steps and a reversal.
    bursts
        Number of forced-failure bursts for the MPCs (spread over the run).
    burst_length
        Consecutive forced failures per burst.
    u_dc_sag
        DC-link voltage after the sag as a fraction of the nominal ``u_dc`` (1: no sag); the
        plant's DC-link schedule (:meth:`PMSMPlant.set_u_dc`) steps to it at ``sag_at_s``.
    sag_at_s
        Time of the sag in s.
    spike_A
        Amplitude (A) of single-sample spikes added to the measured current (0: none), one
        every ``spike_period_s`` (the first at ``spike_period_s``), turning by 90 degrees from
        spike to spike (+d, +q, -d, -q, ...).
    spike_period_s
        Time between spikes in s.
    currents
        Reference segments (A) of this fault (``None``: :data:`CURRENTS`).
    """

    name: str
    description: str
    scale: dict[str, float] = field(default_factory=dict)
    noise_std: float = 0.0
    offset: tuple[float, float] = (0.0, 0.0)
    extra_delay: int = 0
    speed_events: bool = False
    bursts: int = 0
    burst_length: int = 3
    u_dc_sag: float = 1.0
    sag_at_s: float = 0.0
    spike_A: float = 0.0
    spike_period_s: float = 5e-3
    currents: tuple[tuple[float, float], ...] | None = None

    def __post_init__(self) -> None:
        names = {f.name for f in dataclasses.fields(PMSMParams)}
        unknown = sorted(set(self.scale) - names)
        if unknown:
            raise ConfigError(f"Fault {self.name}: unknown PMSMParams field(s) {unknown}; "
                              f"expected a subset of {sorted(names)}")
        for key, value in self.scale.items():
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ConfigError(f"Fault {self.name}: scale of {key}: expected a finite "
                                  f"number > 0, got {value!r}")
        for key in ("extra_delay", "bursts", "burst_length"):
            v = getattr(self, key)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ConfigError(f"Fault {self.name}: {key}: expected an integer >= 0, got {v!r}")
        for key, zero_ok in (("u_dc_sag", False), ("sag_at_s", True), ("spike_A", True),
                             ("spike_period_s", False)):
            positive(getattr(self, key), f"Fault {self.name}: {key}", allow_zero=zero_ok)

    def plant_params(self, base: PMSMParams) -> PMSMParams:
        """The faulted plant's parameters."""
        return dataclasses.replace(
            base, **{k: getattr(base, k) * v for k, v in self.scale.items()})

    def u_dc_schedule(self, params: PMSMParams, ts: float) -> Any:
        """The plant's DC-link voltage ``k -> V`` (``None`` without a sag)."""
        if self.u_dc_sag == 1.0:
            return None
        k_sag, low, nominal = int(round(self.sag_at_s / ts)), self.u_dc_sag * params.u_dc, \
            params.u_dc
        return lambda k: nominal if k < k_sag else low

    def spike_fault(self, ts: float) -> Any:
        """The sensor fault ``(k, y) -> y`` of the spikes (``None`` without spikes)."""
        if not self.spike_A:
            return None
        period, amp = max(1, int(round(self.spike_period_s / ts))), float(self.spike_A)
        turns = ((1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0))

        def spike(k: int, y: np.ndarray) -> np.ndarray:
            if k == 0 or k % period:
                return y
            return y + amp * np.asarray(turns[(k // period - 1) % 4])
        return spike


_INDUCTANCES = ("l_d", "l_q", "l_d_inf", "l_q_inf", "l_cross")
#: The faults of the campaign by name.
FAULTS: dict[str, Fault] = {f.name: f for f in (
    Fault("none", "no fault (reference run)"),
    Fault("rs+20", "stator resistance R_s +20 %", scale={"r_s": 1.2}),
    Fault("rs-20", "stator resistance R_s -20 %", scale={"r_s": 0.8}),
    Fault("psi+20", "magnet flux psi_p +20 %", scale={"psi_p": 1.2}),
    Fault("psi-20", "magnet flux psi_p -20 %", scale={"psi_p": 0.8}),
    Fault("l-15", "all inductances -15 % (L_d, L_q, saturated L_d/L_q, cross-saturation)",
          scale={k: 0.85 for k in _INDUCTANCES}),
    Fault("noise", "current-sensor noise, 2 A std per axis", noise_std=2.0),
    Fault("offset", "current-sensor offset (5, 5) A", offset=(5.0, 5.0)),
    Fault("delay+1", "one extra sample of delay (2 in all; controllers assume 1)", extra_delay=1),
    Fault("speed", "speed steps 1500 -> 3000 rpm, reversal 3000 -> -1500 rpm in 2 ms, "
          "step -1500 -> -500 rpm", speed_events=True),
    Fault("udc-20", "DC-link voltage sags -20 % at 5 ms (plant circle 173.2 -> 138.6 V; the "
          "drive measures it every sample)", u_dc_sag=0.8, sag_at_s=5e-3),
    Fault("solver-burst", "MPC solver forced to fail 3 steps in a row, 3 times (PI: no solver)",
          bursts=3, burst_length=3),
    Fault("spike", "1500 A single-sample spikes on the measured current every 5 ms (+d, +q, -d, "
          "-q, ...), reference (-40, 150) A held", spike_A=1500.0, currents=(SPIKE_CURRENT,)),
)}


class FailureBurst(ControllerWrapper):
    """Wraps an MPC and forces ``length`` consecutive solver failures from each sample of
    ``starts`` (counted from the last :meth:`reset`) with
    :func:`~icndm_mpc.control.inject.fail_next_solves`.

    Controllers without a solver (the PI, :func:`~icndm_mpc.control.inject.can_inject` false)
    run unchanged.
    """

    def __init__(self, inner: Controller, starts: Sequence[int], length: int) -> None:
        super().__init__(inner)
        self.starts = frozenset(int(k) for k in starts)
        self.length = int(length)
        self._k = 0

    def reset(self) -> None:
        super().reset()
        self._k = 0

    def step(self, measurement: np.ndarray, reference: np.ndarray, exogenous: np.ndarray,
             context: SampleContext | None = None) -> Action:
        if self._k in self.starts and can_inject(self.inner):
            fail_next_solves(self.inner, self.length)
        self._k += 1
        return super().step(measurement, reference, exogenous, context)


def faulted_plant(fault: Fault, params: PMSMParams, sim: SimSettings) -> tuple[Any, SimSettings]:
    """The faulted plant (``params``: :meth:`Fault.plant_params`) and the settings of its run.

    An extra delay lengthens the plant's delay line (``delay_steps`` = the drive's
    (``sim.delay_steps``, else the motor file's) + ``extra_delay``) and allows the timing
    mismatch: the controllers keep compensating the drive's delay. A sag sets the plant's
    DC-link schedule, spikes its sensor fault.
    """
    ts, delay = default_drive()
    ts = ts if sim.ts is None else sim.ts
    delay = delay if sim.delay_steps is None else sim.delay_steps
    sim = dataclasses.replace(sim, ts=ts, noise_std=fault.noise_std, offset=fault.offset,
                              delay_steps=delay + fault.extra_delay,
                              allow_timing_mismatch=fault.extra_delay > 0)
    plant = build_plant(PMSMTruth(params), sim)
    plant.set_u_dc(fault.u_dc_schedule(params, ts))
    plant.sensor_fault = fault.spike_fault(ts)
    return plant, sim


# --- profile -----------------------------------------------------------------------------------


def fault_profile(duration: float, ts: float, speed_events: bool, params: PMSMParams,
                  currents: Sequence[tuple[float, float]] = CURRENTS,
                  u_dc: Any = None) -> tuple[np.ndarray, np.ndarray, list[dict]]:
    """References (T, 2) in A, electrical speed (T,) in rad/s and the segment table.

    Segments hold the references of ``currents`` (default :data:`CURRENTS`) for equal parts of
    ``duration``; with ``speed_events`` (four segments) the speed steps/reverses in the middle
    of segments 2, 3 and 4. Each segment records its largest steady-state voltage on ``params``
    (the plant's) and whether it fits the plant's circle in every sample (``u_dc``: the plant's
    DC-link schedule ``k -> V``, default ``params.u_dc``).

    Raises
    ------
    ConfigError
        If the duration gives fewer than 40 samples per segment, or speed events are asked for
        with other than four segments.
    """
    n = int(round(duration / ts))
    if n < 40 * len(currents):
        raise ConfigError(f"duration: expected at least {40 * len(currents) * ts:g} s "
                          f"(40 samples per segment), got {duration:g} s")
    if speed_events and len(currents) != 4:
        raise ConfigError(f"speed_events: expected 4 reference segments, got {len(currents)}")
    parts = np.array_split(np.arange(n), len(currents))
    # (first sample, speed at its start and end in rpm) of each piece of constant reference and
    # linear speed: a step to 3000 rpm half-way through segment 2, a reversal to -1500 rpm in
    # 2 ms half-way through segment 3, a step to -500 rpm half-way through segment 4
    pieces = [[(int(p[0]), SPEED_RPM, SPEED_RPM)] for p in parts]
    if speed_events:
        mid = [int(p[len(p) // 2]) for p in parts]
        ramp = max(2, int(round(2e-3 / ts)))
        if mid[2] + ramp > parts[3][0]:
            raise ConfigError(f"duration: expected segment 3 to hold the 2 ms speed reversal "
                              f"after its middle, got {len(parts[2])} samples")
        pieces[1].append((mid[1], 3000.0, 3000.0))
        pieces[2] = [(int(parts[2][0]), 3000.0, 3000.0), (mid[2], 3000.0, -1500.0),
                     (mid[2] + ramp, -1500.0, -1500.0)]
        pieces[3] = [(int(parts[3][0]), -1500.0, -1500.0), (mid[3], -500.0, -500.0)]
    ends = [k for p in pieces for k, *_ in p][1:] + [n]
    starts = [(ref, k, s0, s1) for p, ref in zip(pieces, currents, strict=True)
              for k, s0, s1 in p]
    segs = [Segment(f"segment at sample {k}", (k1 - k) * ts, (s0, s1), currents=(ref,))
            for (ref, k, s0, s1), k1 in zip(starts, ends, strict=True)]
    refs, w, _ = build_profile(segs, ts, params)
    v_ss = np.hypot(*steady_state_voltage(refs[:, 0], refs[:, 1], w, params))
    u_lim = np.array([params.u_dc if u_dc is None else u_dc(k) for k in range(n)]) / np.sqrt(3.0)
    segments = []
    for idx, ref in zip(parts, currents, strict=True):
        segments.append({
            "k0": int(idx[0]), "k1": int(idx[-1]) + 1, "t0": idx[0] * ts,
            "t1": (idx[-1] + 1) * ts, "references_A": list(ref),
            "max_steady_state_voltage_V": float(v_ss[idx].max()),
            "reachable": bool(np.all(v_ss[idx] <= u_lim[idx])),
        })
    return refs, w, segments


# --- campaign ----------------------------------------------------------------------------------


def _check_names(controllers: Sequence[str], faults: Sequence[str]) -> None:
    bad_c = sorted(set(controllers) - set(CONTROLLERS))
    bad_f = sorted(set(faults) - set(FAULTS))
    if bad_c or not controllers:
        raise ConfigError(f"controllers: expected a non-empty subset of {CONTROLLERS}, "
                          f"got unknown {bad_c}")
    if bad_f or not faults:
        raise ConfigError(f"faults: expected a non-empty subset of {list(FAULTS)}, "
                          f"got unknown {bad_f}")


def _build_all(controllers: Sequence[str], params: PMSMParams, skip_unbuildable: bool,
               ) -> tuple[dict[str, Controller], dict[str, str], dict[str, Any]]:
    """The controllers that could be built, the skipped ones with their error, model ids."""
    built, skipped, models = {}, {}, {}
    for name in controllers:
        t0 = time.perf_counter()
        try:
            models[name] = model_identity(name)
            built[name] = build_controller(name, params)
        except IcndmError as exc:
            if not skip_unbuildable:
                raise
            skipped[name] = str(exc)
            print(f"[build] {name} skipped: {exc}", flush=True)
            continue
        print(f"[build] {name} in {time.perf_counter() - t0:.1f} s", flush=True)
    if not built:
        raise ConfigError(f"controllers: none of {list(controllers)} could be built: {skipped}")
    return built, skipped, {k: v for k, v in models.items() if k in built and v}


def _fault_info(fault: Fault, params: PMSMParams, starts: list[int],
                segments: list[dict], delay: int) -> dict[str, Any]:
    return {
        "description": fault.description,
        "plant_params": params.to_dict(),
        "noise_std_A": fault.noise_std,
        "offset_A": list(fault.offset),
        "total_delay_steps": delay + fault.extra_delay,
        "burst_starts": starts,
        "burst_length": fault.burst_length if fault.bursts else 0,
        "u_dc_V": [params.u_dc, fault.u_dc_sag * params.u_dc],
        "sag_at_s": fault.sag_at_s if fault.u_dc_sag != 1.0 else None,
        "spike_A": fault.spike_A,
        "spike_period_s": fault.spike_period_s if fault.spike_A else None,
        "segments": segments,
    }


def _campaign_config(duration: float, ts: float, seed: int, controllers: Sequence[str],
                     base: PMSMParams) -> dict[str, Any]:
    return {
        "duration_s": duration, "ts": ts, "n_steps": int(round(duration / ts)),
        "seed": seed, "speed_rpm": SPEED_RPM, "references_A": [list(c) for c in CURRENTS],
        "recovery_band_A": RECOVERY_BAND_A, "controllers": list(controllers),
        "controller_params": base.to_dict(), "controller_u_max_V": base.u_max,
        "definitions": {
            "max_current_A": "max |i_true| over the run (A)",
            "voltage_violations": ("commanded voltages with |v| > the circle the PLANT had at "
                                   "that sample (measured U_dc / sqrt(3)) + 1e-6 V"),
            "clipped_samples": "samples in which the plant's inverter clipped the voltage that "
                               "acted",
            "voltage_violations_own_limit": "the same against the controllers' (nominal) u_max",
            "rmse_iq": "RMSE of i_q,true - i_q* over the run (A)",
            "recovered": (f"at the end of every reachable reference segment (last 20 %, >= 10 "
                          f"samples) mean |i_true - i_ref| <= {RECOVERY_BAND_A:g} A, and no "
                          f"solver error ended the run"),
            "fallbacks": "steps flagged 'fallback' (shifted previous plan applied)",
        },
    }


def run_campaign(
    controllers: Sequence[str],
    faults: Sequence[str],
    duration: float = DEFAULT_DURATION,
    seed: int = 0,
    progress: bool = True,
    skip_unbuildable: bool = False,
) -> dict[str, Any]:
    """Run every fault with every controller; returns the ``metrics.json`` dict.

    With ``skip_unbuildable``, a controller whose construction raises an
    :class:`~icndm_mpc._core.errors.IcndmError` (e.g. a model file of another format) is left out
    and
    listed under ``"skipped"``; otherwise the error propagates.

    Raises
    ------
    ConfigError
        On an unknown controller or fault name, or a too-short duration.
    """
    _check_names(controllers, faults)
    base = PMSMParams()
    ts, delay = default_drive()  # the drive's (shipped motor file's) sample time and delay
    sim0 = SimSettings(ts=ts, delay_steps=delay, seed=seed, stop_on_error=False,
                       progress=progress)
    built, skipped, models = _build_all(controllers, base, skip_unbuildable)
    out: dict[str, Any] = {"faults": {}, "fault_info": {}, "wall_time_s": {}, "skipped": skipped,
                           "models": models}
    total = len(faults) * len(built)
    done = 0
    for fname in faults:
        fault = FAULTS[fname]
        params = fault.plant_params(base)
        refs, speed, segments = fault_profile(duration, ts, fault.speed_events, params,
                                              fault.currents or CURRENTS,
                                              fault.u_dc_schedule(params, ts))
        # Bursts 2 samples after the reference steps into segments 2, 3, ...: the fallback then
        # replays a plan made for the previous reference (harder than in steady state).
        starts = [segments[1 + j % (len(segments) - 1)]["k0"] + 2 for j in range(fault.bursts)]
        out["fault_info"][fname] = _fault_info(fault, params, starts, segments, delay)
        out["faults"][fname] = {}
        for cname, ctrl in built.items():
            done += 1
            t0 = time.perf_counter()
            c = FailureBurst(ctrl, starts, fault.burst_length) if fault.bursts else ctrl
            plant, sim = faulted_plant(fault, params, sim0)
            res = closed_loop(plant, c, refs, speed, sim)
            res_out = evaluate_run(res, segments, base.u_max)
            res_out["applicable"] = not (fault.bursts and not can_inject(ctrl))
            out["faults"][fname][cname] = res_out
            wall = time.perf_counter() - t0
            out["wall_time_s"][f"{fname}/{cname}"] = wall
            print(f"[{done}/{total}] {fname:12s} {cname:14s} rmse_iq "
                  f"{res_out['rmse_iq'] or float('nan'):7.2f} A  max|i| "
                  f"{res_out['max_current_A']:6.1f} A  Vviol {res_out['voltage_violations']:4d}"
                  f"  clipped {res_out['clipped_samples']:4d}"
                  f"  fallbacks {res_out['fallbacks']:3d}  recovered {res_out['recovered']}"
                  f"  ({wall:.1f} s)", flush=True)
    out["config"] = _campaign_config(duration, ts, seed, list(built), base)
    return out


def merge_campaigns(old: dict[str, Any], new: dict[str, Any]) -> dict[str, Any]:
    """``old`` with ``new``'s controllers replaced or added (same duration and seed; faults
    that ``old`` lacks are added with their ``fault_info``).

    Raises
    ------
    DataFileError
        If ``old`` is not a fault-campaign metrics dict.
    ConfigError
        If the duration, seed or faults differ.
    """
    try:
        same = (old["config"]["duration_s"] == new["config"]["duration_s"]
                and old["config"]["seed"] == new["config"]["seed"])
        old_faults = old["faults"]
    except (KeyError, TypeError) as exc:
        raise DataFileError(f"--merge: expected a fault-campaign metrics.json, got: {exc}") \
            from exc
    if not same:
        raise ConfigError("--merge: expected the same duration and seed as the existing "
                          f"metrics.json (duration {old['config'].get('duration_s')} s, seed "
                          f"{old['config'].get('seed')})")
    for fname, per in new["faults"].items():
        old_faults.setdefault(fname, {}).update(per)
        old["fault_info"][fname] = new["fault_info"][fname]
    old["wall_time_s"].update(new["wall_time_s"])
    old["config"]["definitions"] = new["config"]["definitions"]
    old.setdefault("models", {}).update(new.get("models", {}))
    old["config"]["controllers"] = list(dict.fromkeys(
        [*old["config"]["controllers"], *new["config"]["controllers"]]))
    return old
