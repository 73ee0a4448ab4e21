"""Measured trajectories from a test bench (CSV or column ``.npz``) into a toolkit dataset.

A measurement file has one column per signal, one row per sample. Row ``k`` holds the states
measured at ``t_k`` and the inputs applied from ``t_k`` to ``t_{k+1}`` (zero-order hold), so a
trajectory of ``T + 1`` rows gives ``T + 1`` states and ``T`` inputs: the inputs of the last row
are not used. Trajectories come one per file, or several in one file told apart by a trajectory
column (rows of one trajectory contiguous and in time order). An optional time column is checked
against the sample time.

Every check either raises :class:`~icndm_mpc._core.errors.DataFileError` naming the file, column and
rows, or, for things a user may accept (clipped sensor samples), records a warning with counts in
:attr:`ImportReport.warnings`.
"""

from __future__ import annotations

import csv
import io
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from icndm_mpc._core.errors import ConfigError, DataFileError
from icndm_mpc._core.io import atomic_write_text
from icndm_mpc._core.validate import positive
from icndm_mpc.data import Dataset
from icndm_mpc.data.columns import read_columns

__all__ = ["ImportSettings", "ImportReport", "import_measurements", "import_for_motor",
           "motor_ranges", "read_columns", "write_csv", "pmsm_coverage"]


@dataclass(frozen=True)
class ImportSettings:
    """What the columns mean and how strict the checks are.

    Attributes
    ----------
    ts
        Sample time in s.
    states, inputs
        Column names of the states and of the inputs, in model order.
    exogenous
        Input columns that are measured, not decided (trailing entries of ``inputs``, e.g.
        ``("omega_e",)``); ``()`` when every input is decided. There is no default: a wrong
        guess here only shows up later, in the controller.
    trajectory_column
        Column that numbers the trajectories inside one file (``None``: one per file).
    time_column
        Column of sample instants in s, checked against ``ts`` when present in the file.
    min_steps
        Fewest samples a trajectory may have.
    jitter_tol
        Largest accepted ``|t_{k+1} - t_k - ts| / ts``; a step above ``1.5 ts`` is a gap.
    clip_run
        A run of at least this many equal samples at a channel's extreme counts as clipped
        (states and decided inputs; exogenous inputs are held on plateaus by design).
    units
        Optional ``{column: (low, high)}`` plausibility ranges (for example from a motor file);
        a sample outside is an error that points to a unit mix-up.
    """

    ts: float
    states: tuple[str, ...]
    inputs: tuple[str, ...]
    exogenous: tuple[str, ...]
    trajectory_column: str | None = None
    time_column: str = "t"
    min_steps: int = 10
    jitter_tol: float = 0.01
    clip_run: int = 3
    units: Mapping[str, tuple[float, float]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        object.__setattr__(self, "ts", positive(self.ts, "ts"))
        for name in ("states", "inputs", "exogenous"):
            value = getattr(self, name)
            if isinstance(value, str) or not all(isinstance(v, str) and v for v in value):
                raise ConfigError(f"{name}: expected a sequence of column names, got {value!r}")
            object.__setattr__(self, name, tuple(value))
        if not self.states or not self.inputs:
            raise ConfigError(f"states/inputs: expected at least one column each, got "
                              f"{self.states} / {self.inputs}")
        dup = sorted({c for c in self.states + self.inputs
                      if (self.states + self.inputs).count(c) > 1})
        if dup:
            raise ConfigError(f"columns: expected each column once, got {dup} repeated")
        k = len(self.exogenous)
        if k and tuple(self.inputs[-k:]) != self.exogenous:
            raise ConfigError(f"exogenous: expected the trailing inputs of {self.inputs}, got "
                              f"{self.exogenous}")
        if isinstance(self.min_steps, bool) or int(self.min_steps) != self.min_steps or \
                self.min_steps < 1:
            raise ConfigError(f"min_steps: expected an integer >= 1, got {self.min_steps!r}")
        positive(self.jitter_tol, "jitter_tol")


@dataclass
class ImportReport:
    """What the import found: trajectory lengths per source and the warnings."""

    sources: list[str] = field(default_factory=list)
    lengths: list[int] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    coverage: str = ""

    def summary(self) -> str:
        lines = [f"{len(self.lengths)} trajectories, {sum(self.lengths)} samples "
                 f"(shortest {min(self.lengths)}, longest {max(self.lengths)})"]
        lines += [self.coverage] if self.coverage else []
        lines += [f"warning: {w}" for w in self.warnings]
        return "\n".join(lines)


def _split_trajectories(cols: dict[str, np.ndarray], s: ImportSettings,
                        where: str) -> list[tuple[str, dict[str, np.ndarray], int]]:
    """``(where, columns, index of the first row)`` of each trajectory of one file."""
    if s.trajectory_column is None:
        return [(where, cols, 0)]
    if s.trajectory_column not in cols:
        raise DataFileError(f"{where}: expected a trajectory column {s.trajectory_column!r}, got "
                            f"columns {sorted(cols)}")
    tid = cols[s.trajectory_column]
    if tid.size == 0:
        raise DataFileError(f"{where}: expected data rows, got none")
    if not np.all(np.isfinite(tid)):
        raise DataFileError(f"{where}: column {s.trajectory_column!r}: expected a number on "
                            f"every row, got {int(np.sum(~np.isfinite(tid)))} empty")
    frac = np.flatnonzero(tid != np.round(tid))
    if frac.size:
        raise DataFileError(f"{where}: column {s.trajectory_column!r}: trajectory ids must be "
                            f"integers, got {float(tid[frac[0]]):g} ({frac.size} rows, first at "
                            f"{_row(where, frac[0])})")
    starts = np.flatnonzero(np.r_[True, tid[1:] != tid[:-1]])
    ids = tid[starts]
    if len(set(ids.tolist())) != len(ids):
        raise DataFileError(f"{where}: column {s.trajectory_column!r}: expected the rows of each "
                            f"trajectory to be contiguous, got ids that come back later")
    ends = np.r_[starts[1:], tid.size]
    return [(f"{where} [{s.trajectory_column}={ids[j]:g}]",
             {k: v[a:b] for k, v in cols.items()}, int(a)) for j, (a, b) in
            enumerate(zip(starts, ends, strict=True))]


def _row(where: str, k: int) -> str:
    """Sample ``k`` (from 0) of a file as the user sees it: CSV row (header = row 1)."""
    return f"row {k + 2}" if ".csv" in where.lower() else f"sample {k}"


def _check_time(t: np.ndarray, s: ImportSettings, where: str, first: int = 0) -> None:
    if not np.all(np.isfinite(t)):
        raise DataFileError(f"{where}: column {s.time_column!r}: expected finite times, got "
                            f"{int(np.sum(~np.isfinite(t)))} empty or non-finite")
    dt = np.diff(t)
    back = np.flatnonzero(dt < 0)
    if back.size:
        k = int(back[0]) + 1
        raise DataFileError(f"{where}: column {s.time_column!r}: time decreases at "
                            f"{_row(where, first + k)} (t = {t[k - 1]:g} s, then {t[k]:g} s; "
                            f"{back.size} times in all); expected increasing times")
    same = np.flatnonzero(dt == 0)
    if same.size:
        k = int(same[0]) + 1
        raise DataFileError(f"{where}: column {s.time_column!r}: duplicated time at t = "
                            f"{t[k]:g} s ({_row(where, first + k)}; {same.size} in all); "
                            "expected one row per sample")
    gaps = np.flatnonzero(dt > 1.5 * s.ts)
    if gaps.size:
        raise DataFileError(f"{where}: expected samples every ts = {s.ts:g} s, got {gaps.size} "
                            f"gaps (first after t = {t[gaps[0]]:g} s, {dt[gaps[0]]:g} s long)")
    jitter = np.abs(dt - s.ts) / s.ts
    if jitter.size and jitter.max() > s.jitter_tol:
        k = int(np.argmax(jitter))
        raise DataFileError(f"{where}: sample-time jitter: expected |dt - ts| / ts <= "
                            f"{s.jitter_tol:g}, got {jitter.max():.3g} at t = {t[k]:g} s "
                            f"({int(np.sum(jitter > s.jitter_tol))} samples over); "
                            f"check --ts")


def _clipped(v: np.ndarray, run: int) -> int:
    """Samples in runs of ``>= run`` equal values at the channel's min or max."""
    count = 0
    for extreme in (v.max(), v.min()):
        at = np.r_[False, v == extreme, False]
        edges = np.flatnonzero(np.diff(at.astype(np.int8)))
        lengths = edges[1::2] - edges[::2]
        count += int(lengths[lengths >= run].sum())
    return count


def _trajectory(cols: dict[str, np.ndarray], s: ImportSettings, where: str,
                report: ImportReport, first: int = 0) -> tuple[np.ndarray, np.ndarray]:
    missing = [c for c in s.states + s.inputs if c not in cols]
    if missing:
        raise DataFileError(f"{where}: expected columns {list(s.states + s.inputs)}, missing "
                            f"{missing} (file has {sorted(cols)})")
    n = next(iter(cols.values())).size
    if n < s.min_steps + 1:
        raise DataFileError(f"{where}: too short: expected at least {s.min_steps + 1} samples "
                            f"(min_steps = {s.min_steps}), got {n}")
    if s.time_column in cols:
        _check_time(cols[s.time_column], s, where, first)
    x = np.stack([cols[c] for c in s.states], axis=1)
    # the inputs of the last row act after the last state: not part of the trajectory
    u = np.stack([cols[c] for c in s.inputs], axis=1)[:-1]
    for name, arr in zip(s.states + s.inputs, list(x.T) + list(u.T), strict=True):
        bad = np.flatnonzero(~np.isfinite(arr))
        if bad.size:
            raise DataFileError(f"{where}: column {name!r}: expected finite numbers, got "
                                f"{bad.size} empty or NaN/inf samples (first at sample "
                                f"{bad[0]})")
        if name in s.units:
            lo, hi = s.units[name]
            out = np.flatnonzero((arr < lo) | (arr > hi))
            if out.size:
                raise DataFileError(
                    f"{where}: column {name!r}: expected values in [{lo:g}, {hi:g}] (from the "
                    f"motor's limits), got {out.size} samples outside, up to "
                    f"{arr[out].min():g} .. {arr[out].max():g}: wrong units or wrong motor file?")
        # exogenous inputs (a speed held by a load machine) sit on plateaus by design
        clipped = _clipped(arr, s.clip_run) if np.ptp(arr) > 0 and name not in s.exogenous \
            else 0
        if clipped:
            report.warnings.append(f"{where}: column {name!r}: {clipped} samples look clipped "
                                   f"(runs of >= {s.clip_run} equal values at the extreme)")
    return x, u


def import_measurements(
    paths: Sequence[str | os.PathLike], settings: ImportSettings,
    meta: Mapping[str, Any] | None = None,
) -> tuple[Dataset, ImportReport]:
    """Read measurement files into one :class:`~icndm_mpc.data.Dataset`.

    Trajectories of different lengths are cut to the shortest (a dataset is rectangular);
    the cut is reported as a warning with the samples dropped.

    Parameters
    ----------
    paths
        CSV or column ``.npz`` files.
    settings
        Column meaning and checks.
    meta
        Extra metadata (``system``, ``params`` of the motor, units, ...).

    Returns
    -------
    tuple
        ``(dataset, report)``.
    """
    if isinstance(paths, str | os.PathLike) or not paths:
        raise ConfigError(f"paths: expected a non-empty list of files, got {paths!r}")
    report = ImportReport()
    xs, us = [], []
    for path in paths:
        for x, u in _file_trajectories(path, settings, report):
            xs.append(x)
            us.append(u)
    t = min(report.lengths)
    dropped = sum(report.lengths) - t * len(report.lengths)
    if dropped:
        report.warnings.append(f"trajectories cut to the shortest ({t} steps): {dropped} "
                               f"samples dropped")
    units = dict(meta or {}).pop("units", None)
    info = {
        "system": "measured",
        "source": "import",
        "files": [os.fspath(p) for p in paths],
        "state_names": list(settings.states),
        "input_names": list(settings.inputs),
        "exogenous_inputs": list(settings.exogenous),
        **dict(meta or {}),
    }
    if units is not None:
        info["units"] = units
    ds = Dataset(*_stack(xs, us, t), settings.ts, info)
    return ds, report


def _file_trajectories(path: str | os.PathLike, s: ImportSettings,
                       report: ImportReport) -> list[tuple[np.ndarray, np.ndarray]]:
    """``(x, u)`` of each trajectory of one file (its columns are freed on return)."""
    out = []
    for where, cols, first in _split_trajectories(read_columns(path), s, str(path)):
        out.append(_trajectory(cols, s, where, report, first))
        report.sources.append(where)
        report.lengths.append(int(out[-1][1].shape[0]))
    return out


def _stack(xs: list[np.ndarray], us: list[np.ndarray], t: int) -> tuple[np.ndarray, np.ndarray]:
    """The trajectories cut to ``t`` steps in two arrays, each freed once copied (the import's
    peak memory stays near one copy of the data)."""
    x = np.empty((len(xs), t + 1, xs[0].shape[1]))
    u = np.empty((len(us), t, us[0].shape[1]))
    for i in range(len(xs)):
        x[i], u[i] = xs[i][: t + 1], us[i][:t]
        xs[i] = us[i] = None
    return x, u


def write_csv(ds: Dataset, path: str | os.PathLike, trajectory_column: str = "traj",
              time_column: str = "t") -> Path:
    """Write a dataset as one measurement CSV (the format :func:`import_measurements` reads).

    Row ``k`` of a trajectory holds ``x[k]`` and ``u[k]``; the last row repeats the last input
    (it is not read back). Used to stand in for a test bench in the tutorial.
    """
    names = list(ds.meta.get("state_names", [f"x{i}" for i in range(ds.n_states)]))
    names += list(ds.meta.get("input_names", [f"u{i}" for i in range(ds.n_inputs)]))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow([trajectory_column, time_column, *names])
    for i in range(ds.n_trajectories):
        u = np.vstack([ds.u[i], ds.u[i, -1:]])
        for k in range(ds.n_steps + 1):
            w.writerow([i, repr(k * ds.ts), *(repr(float(v)) for v in ds.x[i, k]),
                        *(repr(float(v)) for v in u[k])])
    atomic_write_text(path, buf.getvalue())
    return path


def motor_ranges(params: Any, factor: float = 2.0) -> dict[str, tuple[float, float]]:
    """Plausibility ranges of the PMSM columns from a motor's limits (``factor`` x the limit)."""
    i = factor * params.i_max
    v = factor * params.u_dc
    w = factor * params.omega_e_max
    if not all(math.isfinite(z) for z in (i, v, w)):
        raise ConfigError("motor_ranges: expected finite motor limits")
    return {"i_d": (-i, i), "i_q": (-i, i), "v_d": (-v, v), "v_q": (-v, v),
            "omega_e": (-w, w)}



#: Units of the PMSM's columns by name.
_PMSM_UNITS = {"i_d": "A", "i_q": "A", "v_d": "V", "v_q": "V", "omega_e": "rad/s"}


def import_for_motor(
    paths: Sequence[str | os.PathLike], settings: ImportSettings, motor: Any = None,
) -> tuple[Dataset, ImportReport]:
    """:func:`import_measurements` of a PMSM: with ``motor``
    (a :class:`~icndm_mpc.plants.motor.Motor`)
    the columns named as the PMSM's (``i_d``, ``i_q``, ``v_d``, ``v_q``, ``omega_e``) are
    checked against :func:`motor_ranges` (unless ``settings.units`` names them already) and the
    dataset's metadata carries the motor (:func:`icndm_mpc.plants.motor.motor_meta`: ``system``
    ``pmsm``,
    ``params``, ``motor``), so that the certificate's rated domain and the controllers use its
    limits. A sample time that disagrees with the motor's ``ts`` is an error."""
    if motor is None:
        return import_measurements(paths, settings)
    from dataclasses import replace

    from icndm_mpc.plants.motor import motor_meta

    if not math.isclose(settings.ts, motor.ts, rel_tol=1e-9):
        raise ConfigError(f"ts: expected the motor file's ts = {motor.ts:g} s, got "
                          f"{settings.ts:g} s")
    columns = set(settings.states + settings.inputs)
    ranges = {k: v for k, v in motor_ranges(motor.params).items() if k in columns}
    settings = replace(settings, units={**ranges, **dict(settings.units)})
    units = [_PMSM_UNITS.get(c) for c in settings.states + settings.inputs]
    meta = motor_meta(motor)
    if all(units):  # the PMSM's own columns: their units are known
        k = len(settings.states)
        meta.update(state_units=units[:k], input_units=units[k:])
    ds, report = import_measurements(paths, settings, meta=meta)
    if {"i_d", "i_q", "omega_e"} <= columns:
        cov = pmsm_coverage(ds, settings, motor.params)
        report.warnings += cov.pop("warnings")
        report.coverage = cov.pop("summary")
        ds.meta["coverage"] = cov  # what the data cover (the dataset carries it)
    if not ranges:
        names = sorted(motor_ranges(motor.params))
        report.warnings.append(f"no column named as the PMSM's ({names}): the motor's unit "
                               f"ranges were not checked")
    return ds, report


def pmsm_coverage(ds: Dataset, settings: ImportSettings, params: Any) -> dict[str, Any]:
    """What a PMSM dataset covers against the motor: the speed range (and its sign) as a share
    of ``omega_e_max``, the largest ``|i|`` as a share of ``i_max``, the samples above
    ``i_max`` (counted; a warning)
    and a one-line ``summary`` (the import prints it)."""
    names = list(settings.states) + list(settings.inputs)
    x, u = ds.x, ds.u
    col = {n: (x[..., settings.states.index(n)] if n in settings.states
               else u[..., settings.inputs.index(n)]) for n in ("i_d", "i_q", "omega_e")
           if n in names}
    w = col["omega_e"] / params.omega_e_max
    i = np.hypot(col["i_d"], col["i_q"])
    above = int(np.sum(i > params.i_max))
    out: dict[str, Any] = {
        "speed_range_per_max": [float(w.min()), float(w.max())],
        "current_max_per_i_max": float(i.max() / params.i_max),
        "samples_above_i_max": above, "samples": int(i.size), "warnings": []}
    if above:
        out["warnings"].append(f"{above} of {i.size} current samples above i_max = "
                               f"{params.i_max:g} A (largest {i.max():.4g} A, "
                               f"{i.max() / params.i_max:.3g} i_max)")
    lo, hi = out["speed_range_per_max"]
    sign = "both signs" if lo < 0 < hi else "positive only" if lo >= 0 else "negative only"
    out["summary"] = (f"coverage: speed {lo:.2f} to {hi:.2f} of n_max ({sign}), |i| up to "
                      f"{out['current_max_per_i_max']:.2f} i_max; a model is accurate only where "
                      f"its data are, whatever domain its contraction is certified on")
    return out
