"""The data-covered region of a model and what lies outside it (issue #24 item 4).

A model is accurate only where its training data are; its contraction is certified on a wider
domain (the data's state box widened by the training margin, the inputs over the motor's rated
range). This module names the *data region*, the box of the training data per variable
(:func:`data_region`, from a checkpoint's ``model.json``), compares it with the certified
domain (:func:`compare_regions`: per variable the certified range, the data range, the parts
certified but never seen in the data and the parts seen but not certified) and counts samples
that run outside it (:func:`outside_region`: ``evaluate`` and the closed-loop reports).

numpy only, so that a report can use it without torch.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from icndm_mpc._core.errors import ConfigError, ShapeError

__all__ = ["GAP_TOLERANCE", "Region", "compare_regions", "data_region", "outside_lines",
           "outside_region", "region_from_box", "render_comparison"]

#: Name -> ``(low, high)`` of each variable of a region.
Region = dict[str, tuple[float, float]]

_BOX_KEYS = ("x_low", "x_high", "u_low", "u_high")


def region_from_box(box: Mapping[str, Sequence[float]], state_names: Sequence[str],
                    input_names: Sequence[str]) -> Region:
    """A region by variable name from a box ``{x_low, x_high, u_low, u_high}`` (a
    :class:`~icndm_mpc.contraction.Domain`'s JSON).

    Raises
    ------
    ConfigError
        When a key is missing or the names do not match the box's sizes.
    """
    if not isinstance(box, Mapping) or any(k not in box for k in _BOX_KEYS):
        raise ConfigError(f"region: expected a box with keys {list(_BOX_KEYS)}, got "
                          f"{sorted(box) if isinstance(box, Mapping) else type(box).__name__}")
    xl, xh, ul, uh = (np.asarray(box[k], dtype=float).reshape(-1) for k in _BOX_KEYS)
    if len(state_names) != xl.size or len(input_names) != ul.size:
        raise ConfigError(f"region: expected {xl.size} state and {ul.size} input names, got "
                          f"{list(state_names)} and {list(input_names)}")
    out = {n: (float(lo), float(hi)) for n, lo, hi in zip(state_names, xl, xh, strict=True)}
    out.update({n: (float(lo), float(hi)) for n, lo, hi in zip(input_names, ul, uh, strict=True)})
    return out


def _names(info: Mapping[str, Any]) -> tuple[list[str], list[str]]:
    """State and input names of a ``model.json`` record (``x0..``, ``u0..`` where unnamed)."""
    meta = info.get("dataset_meta") or {}
    n, m = int(info.get("n_states", 0)), int(info.get("n_inputs", 0))
    states = list(meta.get("state_names") or [f"x{k}" for k in range(n)])
    inputs = list(meta.get("input_names") or [f"u{k}" for k in range(m)])
    return states, inputs


def data_region(info: Mapping[str, Any]) -> Region:
    """The training data's box per variable, from a checkpoint's ``model.json`` record.

    ``model.json``'s ``domain`` is the data's box widened on each side by ``margin`` (states)
    and ``input_margin`` (inputs) times its range
    (:meth:`~icndm_mpc.contraction.Domain.from_data`, the training config's values); the
    widening is undone here (range ``R = r (1 + 2 m)``), so that the region is what the data
    themselves cover.

    Raises
    ------
    ConfigError
        When the record has no domain.
    """
    box = info.get("domain")
    if not isinstance(box, Mapping):
        raise ConfigError("data region: expected model.json with a 'domain' (the training data's "
                          "box), got none")
    cfg = info.get("train_config") or {}
    raw = {}
    for lo_key, hi_key, margin in (("x_low", "x_high", float(cfg.get("margin", 0.0))),
                                   ("u_low", "u_high", float(cfg.get("input_margin", 0.0)))):
        lo, hi = np.asarray(box[lo_key], dtype=float), np.asarray(box[hi_key], dtype=float)
        r = (hi - lo) / (1.0 + 2.0 * margin)
        raw[lo_key], raw[hi_key] = (lo + margin * r).tolist(), (hi - margin * r).tolist()
    return region_from_box(raw, *_names(info))


#: Parts narrower than this share of a variable's certified range are not reported (the data
#: reach the inverter's voltage limit to rounding, not exactly).
GAP_TOLERANCE = 0.01


def _minus(a: Sequence[float], b: Sequence[float], tol: float) -> list[list[float]]:
    """The parts of interval ``a`` outside interval ``b`` wider than ``tol``."""
    out = []
    if min(b[0], a[1]) - a[0] > tol:
        out.append([a[0], min(b[0], a[1])])
    if a[1] - max(b[1], a[0]) > tol:
        out.append([max(b[1], a[0]), a[1]])
    return out


def compare_regions(certified: Region, data: Region,
                    units: Mapping[str, str] | None = None) -> dict[str, Any]:
    """Where the certified domain and the data region differ, per variable (parts narrower
    than :data:`GAP_TOLERANCE` of the certified range left out).

    Returns
    -------
    dict
        ``variables``: one record per variable of ``certified`` with ``name``, ``unit``,
        ``certified`` and ``data`` (``[low, high]``), ``certified_not_seen`` (the intervals
        certified but never seen in the data) and ``seen_not_certified`` (seen in the data but
        outside the certified domain); ``differs``: whether any such interval exists.
    """
    rows = []
    for name, cert in certified.items():
        if name not in data:
            raise ConfigError(f"compare_regions: expected {name!r} in the data region, got "
                              f"{sorted(data)}")
        seen = data[name]
        tol = GAP_TOLERANCE * (cert[1] - cert[0])
        rows.append({"name": name, "unit": (units or {}).get(name, ""),
                     "certified": list(cert), "data": list(seen),
                     "certified_not_seen": _minus(cert, seen, tol),
                     "seen_not_certified": _minus(seen, cert, tol)})
    differs = any(r["certified_not_seen"] or r["seen_not_certified"] for r in rows)
    return {"variables": rows, "differs": differs}


def _interval(iv: Sequence[float]) -> str:
    return f"[{iv[0]:.4g}, {iv[1]:.4g}]"


def render_comparison(cmp: Mapping[str, Any]) -> list[str]:
    """Lines of :func:`compare_regions`: the two ranges per variable and where they differ
    (one line saying why for a record ``{"unavailable": reason}``)."""
    if "unavailable" in cmp:
        return [f"data coverage: not available ({cmp['unavailable']})"]
    lines = ["data coverage (the training data's box) against the certified domain:"]
    for r in cmp["variables"]:
        unit = f" {r['unit']}" if r["unit"] else ""
        gaps = [f"{what} {' and '.join(_interval(iv) for iv in r[key])}"
                for what, key in (("certified but never seen in data", "certified_not_seen"),
                                  ("seen but not certified", "seen_not_certified")) if r[key]]
        lines.append(f"  {r['name']}: certified {_interval(r['certified'])}{unit}, data "
                     f"{_interval(r['data'])}{unit}" + (f"; {'; '.join(gaps)}" if gaps else
                                                        "; the same"))
    if cmp["differs"]:
        lines.append("  the model is accurate only where its data are: contraction certified "
                     "outside the data says nothing about the model's error there")
    return lines


def outside_region(values: Mapping[str, np.ndarray], region: Region) -> dict[str, Any]:
    """Samples outside ``region``, per variable and together.

    Parameters
    ----------
    values
        Variable name -> samples (any shape, the same number of samples for each); variables
        not in ``region`` are left out.
    region
        The data region (:func:`data_region`).

    Returns
    -------
    dict
        ``samples`` (per variable), ``outside`` (samples with any variable outside),
        ``share`` (of the samples), ``variables``: name -> ``{"outside", "share", "below",
        "above", "min", "max", "region"}`` for every checked variable.
    """
    checked = {n: np.asarray(v, dtype=float).reshape(-1) for n, v in values.items()
               if n in region}
    if not checked:
        raise ConfigError(f"outside_region: expected values of some of {sorted(region)}, got "
                          f"{sorted(values)}")
    sizes = {v.size for v in checked.values()}
    if len(sizes) != 1:
        raise ShapeError(f"outside_region: expected as many samples of each variable, got "
                         f"{ {n: v.size for n, v in checked.items()} }")
    n = sizes.pop()
    any_out = np.zeros(n, dtype=bool)
    per = {}
    for name, v in checked.items():
        lo, hi = region[name]
        tol = 1e-9 * max(hi - lo, abs(lo), abs(hi))  # the region's rounding (data_region)
        below, above = v < lo - tol, v > hi + tol
        out = below | above
        any_out |= out
        per[name] = {"outside": int(out.sum()), "share": float(out.mean()) if n else 0.0,
                     "below": int(below.sum()), "above": int(above.sum()),
                     "min": float(np.nanmin(v)) if n else None,
                     "max": float(np.nanmax(v)) if n else None, "region": [lo, hi]}
    return {"samples": int(n), "outside": int(any_out.sum()),
            "share": float(any_out.mean()) if n else 0.0, "variables": per}


def outside_lines(res: Mapping[str, Any], what: str) -> list[str]:
    """Warnings of :func:`outside_region` (none when every sample is inside)."""
    if not res["outside"]:
        return []
    lines = [f"warning: {what}: {res['outside']} of {res['samples']} samples "
             f"({100 * res['share']:.3g} %) outside the model's data-covered region"]
    for name, r in res["variables"].items():
        if r["outside"]:
            lines.append(f"warning:   {name}: {r['outside']} samples ({100 * r['share']:.3g} %) "
                         f"outside the data's {_interval(r['region'])} ({r['below']} below, "
                         f"{r['above']} above; seen {r['min']:.4g} to {r['max']:.4g})")
    return lines
