"""The runtime model monitor of the compiled RTI (``templates/icndm_rti_monitor.c``): its
settings from the model card, its ctypes mirrors and its ``Action.info`` entries.

The C monitor runs :class:`~icndm_mpc.control.monitor.ModelMonitor`'s rules and
:meth:`~icndm_mpc.control.mpc_base.MPCBase._monitor`'s adaptive tube on the same residual
(the screen's ``|y - F(y_prev, u_a)|``). Its settings are computed here the way the Python
MPCs get theirs: :meth:`ModelMonitor.from_card` of the controller's card (the calibrated bound
``w`` and its RMS, the data-covered region) with ``measurement_noise``, ``monitor_window`` and
``monitor_alarm``, the bias factor :data:`~icndm_mpc.control.monitor.BIAS_FACTOR`; the
adaptive tube's margins ``c_k(s) = c0_k + s cw_k`` are the tube's own parts (its noise and
model-error terms, :class:`~icndm_mpc.control.tube.CurrentTube`), as in Python's at-limit rule.
"""

from __future__ import annotations

import ctypes
import operator
from collections.abc import Mapping
from typing import Any

import numpy as np

from icndm_mpc._core.errors import ConfigError
from icndm_mpc.control.monitor import OUTSIDE

__all__ = ["FLAGS", "monitor_values", "off_values", "tube_parts",
           "info_fields", "stats_type", "action_info", "stats", "monitor_reals"]

#: Bits of ``icndm_rti_info.monitor_flags`` (``ICNDM_RTI_MSG_*``; checked on load).
FLAGS = {"OUTSIDE_ENVELOPE": 4, "OUTSIDE_DATA": 8, "TUBE_AT_LIMIT": 16}
_OUTSIDE, _DATA, _AT_LIMIT = (FLAGS["OUTSIDE_ENVELOPE"], FLAGS["OUTSIDE_DATA"],
                              FLAGS["TUBE_AT_LIMIT"])


def tube_parts(horizon: int, tube: Any) -> tuple[np.ndarray, np.ndarray]:
    """``(c0, cw)``: the tube's margins ``c_k(s) = c0_k + s cw_k`` (A, per stage; its noise
    and model-error parts, :class:`~icndm_mpc.control.tube.CurrentTube`), zeros over the
    ``horizon`` without a tube."""
    if tube is None:
        return np.zeros(int(horizon)), np.zeros(int(horizon))
    return (np.maximum(np.asarray(tube.noise_margin, dtype=float), 0.0),
            np.maximum(np.asarray(tube.model_margin, dtype=float), 0.0))


def off_values(nx: int, ne: int, horizon: int) -> dict[str, Any]:
    """The monitor's fields of ``icndm_rti_settings`` with the monitor off, by name."""
    z = (0.0,)
    return {"model_monitor": 0, "adaptive_tightening": 0, "monitor_window": 1,
            "monitor_alarm": 0.5, "monitor_w": 0.0, "monitor_noise": 0.0, "monitor_rms": 0.0,
            "monitor_bias_factor": 0.0, "monitor_drift_windows": 1, "monitor_drift_level": 0.0,
            "speed_tolerance": 0.0,
            "monitor_region": 0,
            "region_x_low": z * nx, "region_x_high": z * nx, "region_w_low": z * ne,
            "region_w_high": z * ne, "tube_margin0": z * horizon, "tube_margin_w": z * horizon,
            "monitor_reaction": 0}


def monitor_values(card: Mapping[str, Any] | None, s: Any, nx: int, ne: int,
                   tube: Any) -> dict[str, Any]:
    """The monitor's fields of ``icndm_rti_settings`` (``icndm_rti.h``), by name.

    ``card``: the controller's model card; ``tube``: its tube (``None`` without
    ``current_tightening``). The monitor is off (``model_monitor = 0``) where the Python MPCs
    have none: ``model_monitor`` false or a card without a numeric ``model_error_bound``.
    """
    from icndm_mpc.control.monitor import BIAS_FACTOR, DRIFT_WINDOWS, REACTIONS, ModelMonitor

    mon = (ModelMonitor.from_card(card, nx, ne, s.measurement_noise, s.monitor_window,
                                  s.monitor_alarm, s.monitor_reaction)
           if s.model_monitor else None)
    if mon is None:
        if s.monitor_reaction != "none":
            raise ConfigError(f"monitor_reaction: expected 'none' without the model monitor "
                              f"(model_monitor = true and a card with a numeric "
                              f"model_error_bound), got {s.monitor_reaction!r}")
        return off_values(nx, ne, int(s.horizon))
    c0, cw = tube_parts(s.horizon, tube)
    adaptive = int(bool(s.adaptive_tightening) and tube is not None)
    if mon.region is None:
        region: tuple[tuple[float, ...], ...] = ((0.0,) * nx,) * 2 + ((0.0,) * ne,) * 2
    else:
        region = tuple(tuple(float(v) for v in a) for a in mon.region)
    lows_highs = dict(zip(("region_x_low", "region_x_high", "region_w_low", "region_w_high"),
                          region, strict=True))
    return {"model_monitor": 1, "adaptive_tightening": adaptive,
            "monitor_window": int(mon.window), "monitor_alarm": float(mon.alarm),
            "monitor_w": float(mon.w), "monitor_noise": float(mon.noise),
            "monitor_rms": float(mon.rms), "monitor_bias_factor": float(BIAS_FACTOR),
            "monitor_drift_windows": int(DRIFT_WINDOWS),
            "monitor_drift_level": float(mon.drift_level()),
            "speed_tolerance": float(s.speed_tolerance),
            "monitor_region": int(mon.region is not None), **lows_highs,
            "tube_margin0": tuple(map(float, c0)), "tube_margin_w": tuple(map(float, cw)),
            "monitor_reaction": REACTIONS.index(mon.reaction)}


def info_fields() -> list[tuple[str, Any]]:
    """The monitor's ctypes fields of ``icndm_rti_info`` (after
    ``exogenous_implausible_total``)."""
    d, i = ctypes.c_double, ctypes.c_int
    return [("monitor_flags", i), ("have_residual", i), ("monitor_residual", d),
            ("monitor_share", d), ("monitor_bias", d), ("monitor_drift", d), ("tube_w", d),
            ("derate", d),
            ("sensor_gain", d), ("safe_stop", i)]


def stats_type(horizon: int) -> type[ctypes.Structure]:
    """``icndm_rti_monitor_stats`` of ``icndm_rti.h`` for this horizon."""
    d, i = ctypes.c_double, ctypes.c_int

    class CMonitorStats(ctypes.Structure):
        _fields_ = [("active", i), ("adaptive", i), ("flags", i), ("samples_outside", i),
                    ("share", d), ("bias", d), ("drift", d), ("peak", d), ("w_scale", d),
                    ("tube_w", d),
                    ("margins", d * horizon)]

    return CMonitorStats


#: The monitor's fields of ``icndm_rti_info``, read in one call (a step's hot path).
_INFO = operator.attrgetter("monitor_flags", "monitor_share", "monitor_bias", "monitor_drift",
                            "monitor_residual", "have_residual", "tube_w", "derate",
                            "sensor_gain", "safe_stop")


def action_info(info: Any, adaptive: bool, derating: bool = False) -> dict[str, Any]:
    """The monitor's ``Action.info`` entries of a step's ``icndm_rti_info``: those of the
    Python MPCs (``model_monitor``, ``monitor_share``, ``monitor_bias``, ``monitor_residual``,
    ``outside_data``, ``safe_stop``; with the adaptive tube ``tube_w``, ``tube_at_limit``;
    with the derate reaction ``derate``, ``sensor_gain``)."""
    f, share, bias, drift, residual, have, tube_w, derate, gain, stop = _INFO(info)
    out = {"model_monitor": OUTSIDE if f & _OUTSIDE else "ok", "monitor_share": share,
           "monitor_bias": bias, "monitor_drift": drift,
           "monitor_residual": residual if have else None,
           "outside_data": bool(f & _DATA)}
    if adaptive:
        out["tube_w"] = tube_w
        out["tube_at_limit"] = bool(f & _AT_LIMIT)
    if derating:
        out["derate"] = derate
        out["sensor_gain"] = gain
    out["safe_stop"] = bool(stop)
    return out


def stats(st: Any) -> dict[str, Any]:
    """An ``icndm_rti_monitor_stats`` as a dict (``margins`` an array, ``flags`` decoded)."""
    f = int(st.flags)
    return {"active": bool(st.active), "adaptive": bool(st.adaptive),
            "outside": bool(f & FLAGS["OUTSIDE_ENVELOPE"]),
            "outside_data": bool(f & FLAGS["OUTSIDE_DATA"]),
            "tube_at_limit": bool(f & FLAGS["TUBE_AT_LIMIT"]),
            "samples_outside": int(st.samples_outside), "share": float(st.share),
            "bias": float(st.bias), "drift": float(st.drift), "peak": float(st.peak),
            "w_scale": float(st.w_scale),
            "tube_w": float(st.tube_w), "margins": np.ctypeslib.as_array(st.margins).copy()}


def monitor_reals(nx: int, ne: int, horizon: int) -> int:
    """Reals the monitor adds to ``icr_state``: its settings (twice the box, two margin
    arrays, nine scalars) and its state (ten scalars, the drift vector, the margins in use);
    ints counted as reals (a bound)."""
    return 3 * nx + 2 * ne + 3 * horizon + 28
