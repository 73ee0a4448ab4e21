"""Closed-loop reports: ``report.md`` (tables), PNG figures and ``metrics.json``.

A report folder holds ``results/NAME.npz|json`` (one
:class:`~icndm_mpc.closedloop.sim.ClosedLoopResult`
per controller) and ``config.json``; :func:`render_report` turns such a folder into the report,
so a report can be rendered again from saved results (``icndm-mpc report DIR``). Every number in
``report.md`` is formatted from ``metrics.json``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from icndm_mpc._core.errors import DataFileError
from icndm_mpc._core.io import atomic_write_text, markdown_table, write_json
from icndm_mpc.closedloop.metrics import (
    excess_over,
    hold_windows,
    sixth_harmonic,
    solver_label,
    steady_state,
    summarize,
    torque_errors,
)
from icndm_mpc.closedloop.sim import ClosedLoopResult

__all__ = [
    "MAIN_COLUMNS",
    "ORACLE",
    "SEGMENT_KEYS",
    "STEADY_KEYS",
    "coverage_cell",
    "coverage_metrics",
    "coverage_section",
    "currents_figure",
    "format_value",
    "load_results",
    "main_table",
    "monitor_table",
    "render_report",
    "segment_table",
    "steady_state_table",
    "write_results",
]

#: Per-segment numbers shown in the segment table.
SEGMENT_KEYS = ("rmse_id", "rmse_iq", "rmse_i")
# (no "|" in labels: it would split a Markdown table cell)
_SEGMENT_LABELS = {"rmse_id": "id", "rmse_iq": "iq", "rmse_i": "‖e‖"}

#: Per-segment steady-state numbers (:func:`~icndm_mpc.closedloop.metrics.steady_state`).
STEADY_KEYS = ("ss_p2p_a", "ss_offset_a")
_STEADY_LABELS = {"ss_p2p_a": "p-p", "ss_offset_a": "offset"}
#: The controller every other one is compared with (``NAME-noest`` runs with
#: ``oracle-nmpc-noest`` when there is one).
ORACLE = "oracle-nmpc"

#: Column name, metrics key, unit scale, format of the main table. It leads with what a drive
#: engineer reads: the solver, the current error (RMSE, and the worst steady offset over the
#: reachable segments; per segment below), the torque produced against the torque requested
#: (worst |error| over the reachable holds, % of rated), the low-speed distortion (the sixth
#: harmonic of the electrical angle in the dq current error, worst hold of the slowest
#: segment), limit violations, the step time and the monitor's and speed screen's flags.
MAIN_COLUMNS = (
    ("solver", "solver", None, "s"),
    ("RMSE ‖e‖ [A]", "rmse_i", 1.0, ".3f"),
    ("steady offset [A]", "ss_offset_a", 1.0, ".1f"),
    ("torque error [% rated]", "torque_error_max_pct", 1.0, ".2f"),
    ("6th harmonic, low speed [A]", "sixth_harmonic_low_speed_a", 1.0, ".2f"),
    ("V viol.", "voltage_violations", 1.0, "d"),
    ("I viol.", "current_violations", 1.0, "d"),
    ("step p99 [us]", "step_time_p99_s", 1e6, ".0f"),
    ("monitor flags", "monitor_flags", 1.0, "d"),
    ("speed-screen flags", "speed_screen_flags", 1.0, "d"),
    ("excess over oracle [A]", "rmse_excess_over_oracle_a", 1.0, ".3f"),
    ("steady p-p [A]", "ss_p2p_a", 1.0, ".1f"),
    ("overshoot i_d [%]", "overshoot_id_pct", 1.0, ".1f"),
    ("overshoot i_q [%]", "overshoot_iq_pct", 1.0, ".1f"),
    ("settling i_d [ms]", "settling_time_id_s", 1e3, ".2f"),
    ("settling i_q [ms]", "settling_time_iq_s", 1e3, ".2f"),
    ("step median [us]", "step_time_median_s", 1e6, ".0f"),
    ("fallbacks", "fallbacks", 1.0, "d"),
)


def format_value(value: Any, scale: float | None = 1.0, fmt: str = ".3g") -> str:
    """Format a metrics value for a Markdown table (``-`` for ``None``/NaN; text as it is)."""
    if isinstance(value, str):
        return value
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    if fmt == "d":
        return str(int(value))
    return format(float(value) * scale, fmt)


def write_results(
    out_dir: str | Path,
    results: Mapping[str, ClosedLoopResult],
    config: Mapping[str, Any],
) -> Path:
    """Save the results and the run configuration into ``out_dir`` (then render with
    :func:`render_report`).

    Parameters
    ----------
    out_dir
        Report folder (created).
    results
        Controller name -> result.
    config
        JSON-serialisable configuration; ``segments`` (list of ``{"name", "t0", "t1"}`` in s)
        adds a per-segment RMSE table.
    """
    out = Path(out_dir)
    (out / "results").mkdir(parents=True, exist_ok=True)
    for name, res in results.items():
        res.save(out / "results" / name)
    order = {"controllers": list(results)}
    write_json(out / "config.json", {**config, **order})
    return out


def load_results(result_dir: str | Path) -> tuple[dict[str, ClosedLoopResult], dict[str, Any]]:
    """Read ``config.json`` and ``results/*`` written by :func:`write_results`.

    Raises
    ------
    DataFileError
        If the folder holds no configuration or a listed result is missing or corrupt.
    """
    root = Path(result_dir)
    try:
        config = json.loads((root / "config.json").read_text())
    except FileNotFoundError as exc:
        raise DataFileError(f"{root}: expected a result folder with config.json, found none") \
            from exc
    except json.JSONDecodeError as exc:
        raise DataFileError(f"{root / 'config.json'}: expected valid JSON, got {exc}") from exc
    names = config.get("controllers")
    if not isinstance(names, list) or not names:
        raise DataFileError(f"{root / 'config.json'}: expected a non-empty 'controllers' list")
    results = {name: ClosedLoopResult.load(root / "results" / name) for name in names}
    return results, config


def _segment_metrics(res: ClosedLoopResult, segments: Sequence[Mapping[str, Any]]) -> dict:
    out = {}
    t_end = res.n_steps * float(res.settings.ts)
    for seg in segments:
        window = (float(seg["t0"]), min(float(seg["t1"]), t_end))
        if window[1] <= window[0]:  # the run ended (SolverError) before this segment
            out[str(seg["name"])] = dict.fromkeys((*SEGMENT_KEYS, *STEADY_KEYS))
            continue
        s = summarize(res, window=window)
        ss = steady_state(res, window=window)
        out[str(seg["name"])] = {**{k: s[k] for k in SEGMENT_KEYS},
                                 **{k: ss[k] for k in STEADY_KEYS}}
    return out


def _worst_steady_state(res: ClosedLoopResult, m: Mapping[str, Any],
                        segments: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """The largest steady-state numbers over the reachable segments (the whole run without a
    segment table); an unreachable reference leaves an offset that no controller can remove."""
    if not segments:
        ss = steady_state(res) if res.n_steps else dict.fromkeys(STEADY_KEYS)
        return {k: ss[k] for k in STEADY_KEYS}
    out: dict[str, Any] = {}
    for k in STEADY_KEYS:
        vals = [m["segments"][str(s["name"])][k] for s in segments if s.get("reachable", True)]
        vals = [v for v in vals if v is not None]
        out[k] = max(vals, default=None)
    return out


def _add_excess_over_oracle(controllers: dict[str, dict[str, Any]]) -> None:
    """``rmse_excess_over_oracle_a`` of every run: its ``rmse_i`` minus the oracle's (the
    oracle without the estimator for ``NAME-noest`` runs, when it ran)."""
    with_est = excess_over(controllers, ORACLE, "rmse_i")
    noest_label = f"{ORACLE}-noest"
    without = excess_over(controllers, noest_label, "rmse_i")
    for name, m in controllers.items():
        use_noest = name.endswith("-noest") and noest_label in controllers
        m["rmse_excess_over_oracle_a"] = without[name] if use_noest else with_est[name]


def _figures(out: Path, results: Mapping[str, ClosedLoopResult]) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names: list[str] = []
    first = next(iter(results.values()))
    t_ms = first.t[:-1] * 1e3
    fig, axes = plt.subplots(3, 1, figsize=(11, 9), sharex=True)
    axes[0].plot(t_ms, first.i_ref[:, 0], "k--", lw=1.2, label="reference")
    axes[1].plot(t_ms, first.i_ref[:, 1], "k--", lw=1.2, label="reference")
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for k, (name, res) in enumerate(results.items()):
        tm = res.t[: res.n_steps] * 1e3
        # More runs than colours: later ones are dashed so that no two lines look alike.
        style = {"lw": 0.9, "label": name, "color": colors[k % len(colors)],
                 "ls": "-" if k < len(colors) else "--"}
        axes[0].plot(tm, res.i_true[: res.n_steps, 0], **style)
        axes[1].plot(tm, res.i_true[: res.n_steps, 1], **style)
        axes[2].plot(tm, np.linalg.norm(res.v_cmd, axis=1), **style)
    axes[2].axhline(first.u_max, color="k", ls=":", label="U_dc/sqrt(3)")
    axes[0].set_ylabel("i_d [A]")
    axes[1].set_ylabel("i_q [A]")
    axes[2].set_ylabel("|v| [V]")
    axes[2].set_xlabel("t [ms]")
    axes[0].legend(ncol=4, fontsize=7, loc="best")
    axes[2].legend(ncol=4, fontsize=7, loc="lower right")
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "currents_all.png", dpi=110)
    plt.close(fig)
    names.append("currents_all.png")

    for name, res in results.items():
        n = res.n_steps
        tm = res.t[:n] * 1e3
        fig, axes = plt.subplots(3, 1, figsize=(10, 7), sharex=True)
        for axis, label in enumerate(("i_d", "i_q")):
            axes[axis].plot(tm, res.i_ref[:, axis], "k--", lw=1.0, label=f"{label} reference")
            axes[axis].plot(tm, res.i_true[:n, axis], lw=1.0, label=f"{label} true")
            axes[axis].set_ylabel(f"{label} [A]")
            axes[axis].legend(fontsize=7)
        axes[2].plot(tm, np.linalg.norm(res.v_cmd, axis=1), lw=1.0, label="|v| commanded")
        axes[2].axhline(res.u_max, color="k", ls=":", label="limit")
        axes[2].set_ylabel("|v| [V]")
        axes[2].set_xlabel("t [ms]")
        axes[2].legend(fontsize=7)
        axes[0].set_title(name)
        for ax in axes:
            ax.grid(alpha=0.3)
        fig.tight_layout()
        fname = f"currents_{name}.png"
        fig.savefig(out / fname, dpi=100)
        plt.close(fig)
        names.append(fname)

    fig, ax = plt.subplots(figsize=(9, 4))
    data = [np.maximum(res.compute_time_s, 1e-7) * 1e6 for res in results.values()]
    ax.boxplot(data, tick_labels=list(results), showfliers=True, whis=(1, 99))
    ax.axhline(first.settings.ts * 1e6, color="r", ls=":", label="sample period")
    ax.set_yscale("log")
    ax.set_ylabel("compute time per step [us]")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, which="both")
    plt.setp(ax.get_xticklabels(), rotation=20, fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "compute_time.png", dpi=110)
    plt.close(fig)
    names.append("compute_time.png")
    return names


def currents_figure(path: str | Path, results: Mapping[str, ClosedLoopResult], title: str,
                    marks: Sequence[int] = ()) -> Path:
    """True ``i_d``, ``i_q`` and ``|i|`` of several runs of one profile against the reference
    and the current limit, one PNG (``marks``: samples drawn as thin vertical lines)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    first = next(iter(results.values()))
    fig, axes = plt.subplots(3, 1, figsize=(11, 8), sharex=True)
    t_ref = first.t[:-1] * 1e3
    axes[0].plot(t_ref, first.i_ref[:, 0], "k--", lw=1.2, label="reference")
    axes[1].plot(t_ref, first.i_ref[:, 1], "k--", lw=1.2, label="reference")
    axes[2].axhline(first.i_max, color="k", ls=":", label="i_max")
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for k, (name, res) in enumerate(results.items()):
        n = res.n_steps
        tm = res.t[: n + 1] * 1e3
        style = {"lw": 0.9, "label": name, "color": colors[k % len(colors)],
                 "ls": "-" if k < len(colors) else "--"}
        axes[0].plot(tm, res.i_true[: n + 1, 0], **style)
        axes[1].plot(tm, res.i_true[: n + 1, 1], **style)
        axes[2].plot(tm, np.linalg.norm(res.i_true[: n + 1], axis=1), **style)
    ts_ms = float(first.settings.ts) * 1e3
    for ax in axes:
        for k in marks:
            ax.axvline(k * ts_ms, color="0.6", lw=0.5)
        ax.grid(alpha=0.3)
    for ax, label in zip(axes, ("i_d [A]", "i_q [A]", "|i| [A]"), strict=True):
        ax.set_ylabel(label)
    axes[0].set_title(title)
    axes[2].set_xlabel("t [ms]")
    axes[0].legend(ncol=4, fontsize=7, loc="best")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def main_table(metrics: Mapping[str, Any]) -> str:
    """The per-controller Markdown table, formatted from ``metrics['controllers']``."""
    rows = [
        [name] + [format_value(m.get(key), scale, fmt) for _, key, scale, fmt in MAIN_COLUMNS]
        for name, m in metrics["controllers"].items()
    ]
    return markdown_table(["controller", *[c[0] for c in MAIN_COLUMNS]], rows)


def monitor_table(metrics: Mapping[str, Any]) -> str | None:
    """The runtime model monitor's verdict per controller that reports one
    (:func:`~icndm_mpc.closedloop.metrics.monitor_summary`), or ``None`` when none does."""
    rows = []
    for name, m in metrics["controllers"].items():
        mon = m.get("model_monitor")
        if mon:
            rows.append([name, mon["verdict"], format_value(mon["first_flag_s"], 1e3, ".1f"),
                         str(mon["samples_flagged"]), str(mon["samples_outside_data"]),
                         str(mon.get("samples_derated", 0)),
                         format_value(mon.get("derate_max_A"), 1.0, ".1f"),
                         str(mon.get("samples_safe_stop", 0))])
    if not rows:
        return None
    return markdown_table(["controller", "model monitor", "first flagged [ms]",
                           "samples flagged", "samples outside the data", "samples derated",
                           "largest derating [A]", "samples in the safe stop"], rows)


def segment_table(metrics: Mapping[str, Any]) -> str | None:
    """RMSE per reference segment, or ``None`` without segments."""
    ctrl = metrics["controllers"]
    segs = metrics["config"].get("segments") or []
    if not segs:
        return None
    header = ["controller"] + [
        f"{s['name']} {_SEGMENT_LABELS[k]} [A]" for s in segs for k in SEGMENT_KEYS
    ]
    rows = [
        [name]
        + [
            format_value(m["segments"][s["name"]][k], 1.0, ".2f")
            for s in segs
            for k in SEGMENT_KEYS
        ]
        for name, m in ctrl.items()
    ]
    return markdown_table(header, rows)


def steady_state_table(metrics: Mapping[str, Any]) -> str | None:
    """Peak-to-peak and mean error after settling per reference segment, or ``None`` without
    segments."""
    ctrl = metrics["controllers"]
    segs = metrics["config"].get("segments") or []
    if not segs:
        return None
    header = ["controller"] + [
        f"{s['name']} {_STEADY_LABELS[k]} [A]" for s in segs for k in STEADY_KEYS
    ]
    rows = [
        [name] + [format_value(m["segments"][s["name"]].get(k), 1.0, ".1f")
                  for s in segs for k in STEADY_KEYS]
        for name, m in ctrl.items()
    ]
    return markdown_table(header, rows)


def coverage_metrics(res: ClosedLoopResult) -> dict[str, Any] | None:
    """The samples of a run outside its model's data-covered region (the true currents and
    the speed at the sample instants against ``meta["data_region"]``, recorded by
    :func:`~icndm_mpc.closedloop.sim.closed_loop`; :func:`icndm_mpc.data.coverage.outside_region`),
    or ``None`` for a controller without a model card's region."""
    from icndm_mpc.data.coverage import outside_region

    region = res.meta.get("data_region")
    if not isinstance(region, Mapping) or len(region) != 3:  # two currents and the speed
        return None
    names = list(region)
    values = {names[0]: res.i_true[:-1, 0], names[1]: res.i_true[:-1, 1], names[2]: res.omega_e}
    return outside_region(values, {k: tuple(v) for k, v in region.items()})


def coverage_cell(cov: Mapping[str, Any] | None) -> str:
    """A table cell of :func:`coverage_metrics`: ``"N of M"`` samples outside the model's
    data-covered region, ``"-"`` where nothing was recorded (no model card's region)."""
    return "-" if not cov else f"{cov['outside']} of {cov['samples']}"


def coverage_section(controllers: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """The report's "Data coverage" section: a warning per controller whose run left its
    model's data-covered region (``metrics["data_coverage"]`` of :func:`coverage_metrics`);
    empty when no controller has a region."""
    checked = {n: m["data_coverage"] for n, m in controllers.items() if m.get("data_coverage")}
    if not checked:
        return []
    lines = ["## Data coverage", "",
             "Samples where the true currents or the speed were outside the box of the model's "
             "training data (its card's `data_region`, the box the model monitor checks): there "
             "the model's accuracy was never seen, whatever its certificate says.", ""]
    for name, cov in checked.items():
        if not cov["outside"]:
            lines.append(f"- `{name}`: all {cov['samples']} samples inside")
            continue
        per = ", ".join(f"{v} {r['outside']} ({100 * r['share']:.3g} %)"
                        for v, r in cov["variables"].items() if r["outside"])
        lines.append(f"- **warning** `{name}` ran outside its model's data-covered region: "
                     f"{cov['outside']} of {cov['samples']} samples "
                     f"({100 * cov['share']:.3g} %); {per}")
    return [*lines, ""]


def drive_metrics(res: ClosedLoopResult, segments: Sequence[Mapping[str, Any]],
                  config: Mapping[str, Any]) -> dict[str, Any]:
    """The torque and low-speed numbers of a run (``None`` where the configuration lacks what
    they need): ``torque`` (per hold, :func:`~icndm_mpc.closedloop.metrics.torque_errors`,
    with ``config["motor"]``'s parameters, ``config["rated_torque_Nm"]`` and
    ``config["torque_flux"]``: ``"truth"`` or ``"nominal"``), ``torque_error_max_pct`` (worst
    |error| over the reachable holds) and ``sixth_harmonic_low_speed_a`` (worst hold of the
    slowest reachable segment)."""
    from icndm_mpc.plants.pmsm import PMSMParams, flux_linkage, nominal_flux_linkage

    out: dict[str, Any] = {"torque": None, "torque_error_max_pct": None,
                           "sixth_harmonic_low_speed_a": None}
    segs = [s for s in segments if "k0" in s and s.get("references_A")]
    if not segs or not res.n_steps:
        return out
    rated, motor = config.get("rated_torque_Nm"), config.get("motor")
    if rated and isinstance(motor, Mapping) and any(s.get("torque_Nm") for s in segs):
        flux = nominal_flux_linkage if config.get("torque_flux") == "nominal" else flux_linkage
        rows = torque_errors(res, segs, PMSMParams(**motor), float(rated), flux)
        out["torque"] = rows
        vals = [abs(r["error_pct_rated"]) for r in rows if r["reachable"]]
        out["torque_error_max_pct"] = max(vals, default=None)
    reach = [s for s in segs if s.get("reachable", True)]
    if reach:
        slow = min(reach, key=lambda s: max(abs(v) for v in s["speed_rpm"]))
        amps = [sixth_harmonic(res, w) for w in hold_windows(slow, float(res.settings.ts))
                if w[1] <= res.n_steps]
        amps = [a for a in amps if a is not None]
        out["sixth_harmonic_low_speed_a"] = max(amps, default=None)
    return out


def render_report(result_dir: str | Path, *, title: str | None = None) -> Path:
    """Compute ``metrics.json`` from the saved results and write ``report.md`` and the figures.

    Parameters
    ----------
    result_dir
        A folder written by :func:`write_results`.
    title
        Heading of ``report.md`` (default: ``config['title']``).

    Returns
    -------
    Path
        The path of ``report.md``.
    """
    out = Path(result_dir)
    results, config = load_results(out)
    segments = config.get("segments") or []
    controllers = {}
    for name, res in results.items():
        m = summarize(res)
        m["segments"] = _segment_metrics(res, segments)
        m.update(_worst_steady_state(res, m, segments))
        m["data_coverage"] = coverage_metrics(res)
        m["solver"] = solver_label(res.meta)
        m.update(drive_metrics(res, segments, config))
        controllers[name] = m
    _add_excess_over_oracle(controllers)
    metrics = {"controllers": controllers, "config": config}
    write_json(out / "metrics.json", metrics)
    figures = _figures(out, results)

    lines = [f"# {title or config.get('title', 'Closed-loop report')}", ""]
    if config.get("description"):
        lines += [str(config["description"]), ""]
    lines += [
        "All figures below are read from `metrics.json` (true currents against references; "
        "limit violations count commanded voltages outside the circle and true currents above "
        "the current limit). `solver`: the RTI's QP solver or the NMPC's NLP solver. `torque "
        "error`: the plant's torque at the settled mean current of each hold against the "
        "torque requested, in % of the rated torque, the worst over the reachable holds. "
        "`6th harmonic, low speed`: amplitude of the sixth harmonic of the electrical angle "
        "in the dq current error (the inverter's dead time), worst hold of the slowest "
        "segment. `monitor flags`: samples the runtime model monitor flagged; `speed-screen "
        "flags`: samples whose measured speed the screen held. `excess over oracle`: RMSE of "
        "the current error minus that of "
        f"`{ORACLE}` (the truth plant's own model in the same MPC). `steady p-p` and `steady "
        "offset`: peak-to-peak and |mean| of the current error over the second half of each "
        "constant reference, the largest over the segments whose references are reachable "
        "(a limit cycle shows in p-p, an offset in offset; the RMSE is dominated by the "
        "voltage-limited step transients that all MPCs share).",
        "",
        "## Per controller",
        "",
        main_table(metrics),
        "",
    ]
    monitor = monitor_table(metrics)
    if monitor:
        lines += ["## Runtime model monitor", "", "Residuals of the one-step prediction "
                  "against the card's calibrated bound (`icndm_mpc/control/monitor.py`); "
                  "`samples outside the data`: state or speed outside the training data's box.",
                  "", monitor, ""]
    seg = segment_table(metrics)
    steady = steady_state_table(metrics)
    if steady:
        lines += ["## Steady state per reference segment", "", steady, ""]
    if seg:
        lines += ["## RMSE per reference segment", "", seg, ""]
    lines += coverage_section(controllers)
    errors = {n: m["error"] for n, m in controllers.items() if m.get("error")}
    if errors:
        lines += ["## Runs that ended early", ""]
        lines += [f"- `{n}`: {e}" for n, e in errors.items()] + [""]
    notes = config.get("notes") or []
    if notes:
        lines += ["## Notes", ""] + [f"- {n}" for n in notes] + [""]
    lines += ["## Figures", ""] + [f"![{f}]({f})" for f in figures] + [""]
    path = out / "report.md"
    atomic_write_text(path, "\n".join(lines))
    return path
