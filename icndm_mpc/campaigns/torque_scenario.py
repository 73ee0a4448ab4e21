"""Torque, not currents: the learned flux map's torque and references against the datasheet's.

The command ``icndm-mpc torque`` and ``scenarios/pmsm_torque.py``.

On the saturating truth plant of the motor file (default: the shipped motor):

1. the torque estimate of each model (learned ICNDM ``models/pmsm_icndm``, datasheet
   ``PMSMNominal``, truth) from its steady-state voltage map (``icndm_mpc.control.torque``)
   against the truth's co-energy torque over the current plane: a table and a figure;
2. current references for torque commands (10-100 % of rated torque at low speed, nominal speed
   and the speed limit, i.e. into field weakening) from each model
   (``icndm_mpc.control.references``): the truth's torque at the references alone;
3. the same commands in closed loop: learned references with the ICNDM RTI, datasheet
   references with the nominal RTI and with the PI, truth references with the RTI on the truth
   (the oracle): per operating point the steady-state torque error in % of rated torque,
   current per N m and voltage margin;
4. on GEM's constant-inductance motor (``models/gem_icndm``), the GEM ICNDM's torque and
   references against the datasheet's, alone and in closed loop on gym-electric-motor with
   the RTI (there the two should tie).

Writes ``report.md``, ``metrics.json`` (with ``learned_worst_torque_error_pct`` and
``datasheet_worst_torque_error_pct`` over the same operating points) and figures to
``reports/pmsm_torque/`` (or ``--out``). ``--quick``: 2 torques x 2 speeds, short holds (the
test's run).

Options: :func:`add_arguments`; :func:`run` runs them.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from icndm_mpc._core.errors import ConfigError
from icndm_mpc._core.io import atomic_write_text, markdown_table, report_dir, write_json
from icndm_mpc._core.resources import RESOURCES
from icndm_mpc._core.validate import in_range
from icndm_mpc.campaigns import torque_runs as tr
from icndm_mpc.campaigns.registry import (
    CONTROLLERS,
    build_controller,
    standard_model_sources,
)
from icndm_mpc.campaigns.torque import (
    load_named_model,
    motor_lut,
    nameplate_torque,
    plot_references,
    plot_torque_error,
)
from icndm_mpc.closedloop.sim import SimSettings, closed_loop
from icndm_mpc.control.references import ReferenceGenerator
from icndm_mpc.control.torque import model_flux_map, torque_accuracy
from icndm_mpc.plants.motor import DEFAULT_MOTOR, load_motor
from icndm_mpc.plants.pmsm import nominal_flux_linkage

__all__ = ["DEFAULT_HOLD", "GEM_MODEL", "MAX_HOLD", "add_arguments", "run"]

DEFAULT_HOLD = 0.02
#: The longest ``--hold`` in s, checked before any work (10,000 samples per operating point
#: at 1e-4 s; the closed loops run that for each point and pairing).
MAX_HOLD = 1.0
GEM_MODEL = RESOURCES / "models" / "gem_icndm" / "export.casadi"


def add_arguments(p: argparse.ArgumentParser,
                  default_out: str | Path | None) -> argparse.ArgumentParser:
    """The options of the torque scenario (``default_out`` ``None``: ``--out`` required)."""
    p.add_argument("--out", default=None if default_out is None else str(default_out),
                   required=default_out is None, help="report folder")
    p.add_argument("--quick", action="store_true", help="2 torques x 2 speeds, 5 ms holds")
    p.add_argument("--hold", type=float, default=None, help=f"seconds per operating point "
                   f"(default {DEFAULT_HOLD:g}, --quick 0.005; at most {MAX_HOLD:g})")
    p.add_argument("--motor", default=None, help="motor file (default motors/default.toml)")
    p.add_argument("--model", default=None, help="the learned model (default the shipped "
                   "models/pmsm_icndm, trained on the shipped motor)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def _accuracy_section(fmaps: dict, params, rated: float) -> tuple[str, dict]:
    acc = {name: torque_accuracy(f, params, rated=rated) for name, f in fmaps.items()}
    rows = []
    for name, table in acc.items():
        for r in table:
            rows.append([name, f"<= {r['band_i_max']:g} i_max", r["points"],
                         f"{r['max_abs_error_Nm']:.2f}", f"{r['rms_error_Nm']:.2f}",
                         f"{r['max_abs_error_pct_rated']:.2f}"])
    text = markdown_table(["model", "currents", "points", "max |error| [N m]",
                           "RMS error [N m]", "max |error| [% rated]"], rows)
    return text, acc


def _closed_loop(motor, gens, points, rated, hold, model, inside, bar) -> tuple[dict, str]:
    params, steps = motor.params, max(20, int(round(hold / motor.ts)))
    sim = SimSettings(ts=motor.ts, delay_steps=motor.delay_steps, progress=False,
                      stop_on_error=False)
    from icndm_mpc.campaigns.scenario import truth_plant

    sources = standard_model_sources(model)
    runs, lines = {}, []
    for label, (ref_model, ctrl) in tr.PAIRINGS.items():
        bar.set_description(f"closed loop: {label}")
        gen = gens[ref_model][0]
        refs, speed, chosen = tr.profile_of(gen, params, points, rated, steps, motor.ts)
        t0 = time.perf_counter()
        c = build_controller(ctrl, motor, known=(*CONTROLLERS, "oracle-rti"), models=sources)
        res = closed_loop(truth_plant(motor, sim), c, refs, speed, sim)
        rows = tr.steady_state_rows(res, points, chosen, params, rated, steps)
        for row, ok in zip(rows, inside, strict=True):
            row["inside_envelope"] = ok
        fallbacks = int((res.status == "fallback").sum())
        runs[label] = {"rows": rows, "fallbacks": fallbacks, "error": res.error,
                       "worst_torque_error_pct": tr.worst_error(
                           rows, lambda r: r["inside_envelope"]),
                       "beyond_envelope_worst_torque_error_pct": tr.worst_error(
                           rows, lambda r: not r["inside_envelope"])}
        bar.write(f"[{label}] {len(refs)} steps in {time.perf_counter() - t0:.1f} s, worst "
                  f"{runs[label]['worst_torque_error_pct']:.2f} % rated inside the envelope")
        bar.update()
    header = ["operating point", *runs]
    table = []
    for k, (pct, rpm) in enumerate(points):
        where = "" if inside[k] else " (beyond the motor's envelope)"
        table.append([f"{pct:g} % at {rpm:.0f} rpm{where}"] + [
            f"{r['rows'][k]['torque_error_pct']:+.2f} % / {r['rows'][k]['current_per_Nm']:.2f} "
            f"A/Nm / {r['rows'][k]['voltage_margin_pct']:.0f} % ({r['rows'][k]['reference_mode']}"
            + (", voltage saturated)" if r["rows"][k]["voltage_margin_pct"] < 0.5 else ")")
            for r in runs.values()])
    lines.append(markdown_table(header, table))
    return runs, "\n".join(lines)


def _gem_section(points_fn, hold: float) -> tuple[str, dict]:
    if not GEM_MODEL.is_file():
        return "No GEM ICNDM shipped (models/gem_icndm/export.casadi): skipped.", {}
    from icndm_mpc.campaigns.torque import datasheet_rated
    from icndm_mpc.control.torque import analytic_flux_map
    from icndm_mpc.export import load_prediction_model
    from icndm_mpc.plants.pmsm import electromagnetic_torque

    motor = load_motor(DEFAULT_MOTOR)
    gem = motor.params
    gem_model = load_prediction_model(GEM_MODEL)
    fm = {"gem icndm": model_flux_map(gem_model, gem),
          "datasheet": analytic_flux_map(gem, nominal_flux_linkage)}
    rated = datasheet_rated(gem)
    acc = {n: torque_accuracy(f, gem, flux=nominal_flux_linkage) for n, f in fm.items()}
    gens = {n: ReferenceGenerator(f, gem) for n, f in fm.items()}
    rows, worst, inside_points = [], {n: 0.0 for n in gens}, []
    for pct, rpm in points_fn(gem):
        cells = [f"{pct:g} % at {rpm:.0f} rpm"]
        # a command beyond the exact model's envelope (with the margins) is no test of a model
        inside = gens["datasheet"].reference(pct / 100 * rated, gem.rpm_to_omega_e(rpm)).reached
        if inside:
            inside_points.append((pct, rpm))
        for n, g in gens.items():
            r = g.reference(pct / 100 * rated, gem.rpm_to_omega_e(rpm))
            e = 100 * (electromagnetic_torque(r.i_d, r.i_q, gem, nominal_flux_linkage)
                       - pct / 100 * rated) / rated
            if inside:
                worst[n] = max(worst[n], abs(float(e)))
            cells.append(f"{e:+.2f} % ({r.mode})" + ("" if inside else " beyond the envelope"))
        rows.append(cells)
    loops = _gem_closed_loop(motor, gem_model, gens, inside_points, rated, hold)
    tie = abs(loops["gem icndm"] - loops["datasheet"])
    acc_rows = [[n, f"<= {r['band_i_max']:g} i_max", f"{r['max_abs_error_pct_rated']:.2f}"]
                for n, a in acc.items() for r in a]
    text = ("GEM's motor has constant inductances (the datasheet model is its exact model), so "
            "the learned model can at best tie the datasheet here. Torque estimate against "
            "GEM's torque (% of rated):\n\n"
            + markdown_table(["model", "currents", "max |error| [% rated]"], acc_rows)
            + "\n\nReferences alone (GEM's torque at each model's reference, % of rated):\n\n"
            + markdown_table(["operating point", *gens], rows)
            + "\n\nWorst over the commands within the exact model's envelope, references "
            "alone: " + ", ".join(f"{n} {w:.2f} %" for n, w in worst.items())
            + f". In closed loop on GEM (GEM ICNDM references + icndm-rti on the GEM ICNDM, "
            f"datasheet references + nominal-rti, {hold * 1e3:g} ms holds): worst "
            f"{loops['gem icndm']:.2f} % vs {loops['datasheet']:.2f} % of rated "
            f"({'a tie within 0.5 %' if tie <= 0.5 else f'{tie:.2f} % apart'}).")
    return text, {"accuracy": acc, "worst_reference_error_pct": worst,
                  "closed_loop_worst_torque_error_pct": loops, "points": inside_points}


def _gem_closed_loop(motor, gem_model, gens, points, rated, hold) -> dict[str, float]:
    """Worst steady-state torque error (% of rated) on GEM per reference model."""
    from icndm_mpc.export import to_casadi
    from icndm_mpc.plants.gem import GEMPlant
    from icndm_mpc.plants.pmsm import PMSMNominal

    params, steps = motor.params, max(20, int(round(hold / motor.ts)))
    sim = SimSettings(ts=motor.ts, delay_steps=motor.delay_steps, progress=False,
                      stop_on_error=False)
    sources = {"icndm": lambda p: gem_model, "nominal": lambda p: to_casadi(PMSMNominal(p))}
    out = {}
    for name, ctrl in (("gem icndm", "icndm-rti"), ("datasheet", "nominal-rti")):
        refs, speed, chosen = tr.profile_of(gens[name], params, points, rated, steps, motor.ts)
        c = build_controller(ctrl, motor, known=(ctrl,), models=sources,
                             deadtime=False)  # GEM's inverter is ideal
        plant = GEMPlant(params, ts=motor.ts, delay_steps=motor.delay_steps)
        try:
            res = closed_loop(plant, c, refs, speed, sim)
        finally:
            plant.env.close()
        rows = tr.steady_state_rows(res, points, chosen, params, rated, steps,
                                    nominal_flux_linkage)
        out[name] = tr.worst_error(rows)
    return out


def run(args: argparse.Namespace) -> int:
    """Run the scenario of :func:`add_arguments`'s options and write its report folder as a
    whole (:func:`~icndm_mpc._core.io.report_dir`: a folder of the user's is refused before any
    work, a previous report replaced only when the new one is complete); returns 0.

    Raises
    ------
    IcndmError, OSError
        On bad options or files, and when the report cannot be written (the callers report
        them in one line, exit 2: :func:`~icndm_mpc._core.errors.run_reporting`).
    """
    motor = load_motor(args.motor)
    shipped = load_motor(DEFAULT_MOTOR)
    # the shipped ICNDM knows the shipped motor's currents at its ts: another [mechanics]
    # (inertia, load) changes no current of the model
    if (motor.params != shipped.params or motor.ts != shipped.ts) and args.model is None:
        raise ConfigError(f"--motor {args.motor}: the shipped ICNDM was trained on the "
                          "shipped motor's [motor], [saturation] and ts; expected --model "
                          "PATH for another motor")
    hold = args.hold if args.hold is not None else (0.005 if args.quick else DEFAULT_HOLD)
    in_range(hold, "--hold", motor.ts, MAX_HOLD, "s")
    out = Path(args.out)
    with report_dir(out, "torque") as stage:
        learned_worst, datasheet_worst = _report(args, motor, hold, stage)
    print(f"learned worst {learned_worst:.2f} % rated, datasheet worst {datasheet_worst:.2f} %; "
          f"report: {out / 'report.md'}")
    return 0


def _report(args: argparse.Namespace, motor: Any, hold: float,
            out: Path) -> tuple[float, float]:
    """The scenario's runs, figures, ``metrics.json`` and ``report.md`` written into ``out``;
    the learned and the datasheet worst torque errors (% rated)."""
    params = motor.params
    torques = (25.0, 100.0) if args.quick else tr.OPERATING_TORQUES
    speeds = (tr.OPERATING_SPEEDS[0], tr.OPERATING_SPEEDS[-1]) if args.quick \
        else tr.OPERATING_SPEEDS
    points = tr.operating_points(params, torques, speeds)
    learned = args.model or "models/pmsm_icndm"
    from tqdm.auto import tqdm

    bar = tqdm(total=3 + 2 + len(tr.PAIRINGS) + 1, unit="stage", disable=args.quiet)
    fmaps, gens = {}, {}
    for name, src in (("icndm", learned), ("nominal", "nominal"), ("truth", "truth")):
        bar.set_description(f"flux map: {name}")
        model = load_named_model(src, params)
        fmaps[name] = model_flux_map(model, params)
        gens[name] = (ReferenceGenerator(fmaps[name], params), model)
        bar.update()
    rated, rated_source = nameplate_torque(motor)
    # the motor's envelope: the commands its own (truth) references reach within the limits
    inside = [gens["truth"][0].reference(pct / 100 * rated, params.rpm_to_omega_e(rpm)
                                         ).reached for pct, rpm in points]
    bar.set_description("torque accuracy")
    acc_text, acc = _accuracy_section(fmaps, params, rated)
    plot_torque_error(fmaps, params, rated, out / "torque_error.png")
    bar.update()
    bar.set_description("learned reference table")
    lut, gen = motor_lut(gens["icndm"][1], params, 13, 9, source=learned, rated=rated)
    lut.save(out / "references_learned.npz")
    plot_references(lut, gen, params, out / "references_learned.png")
    static = tr.static_rows(fmaps, {k: g for k, (g, _) in gens.items()}, params, points,
                            rated)
    bar.update()
    runs, cl_text = _closed_loop(motor, gens, points, rated, hold, args.model, inside, bar)
    bar.set_description("GEM")
    if load_motor(DEFAULT_MOTOR).params == params:
        gem_text, gem = _gem_section(lambda p: tr.operating_points(p, torques, speeds), hold)
    else:  # the shipped GEM ICNDM is the shipped motor's
        gem_text, gem = (f"Skipped: the shipped GEM ICNDM was trained on the shipped motor, "
                         f"not on `{motor.name}`."), {}
    bar.update()
    bar.close()
    learned_worst = runs["learned refs + icndm-rti"]["worst_torque_error_pct"]
    datasheet_worst = runs["datasheet refs + nominal-rti"]["worst_torque_error_pct"]
    metrics = {
        "learned_worst_torque_error_pct": learned_worst,
        "datasheet_worst_torque_error_pct": datasheet_worst,
        "pi_datasheet_worst_torque_error_pct": runs["datasheet refs + pi"]
        ["worst_torque_error_pct"],
        "oracle_worst_torque_error_pct": runs["truth refs + oracle-rti"]["worst_torque_error_pct"],
        "rated_torque_Nm": rated, "rated_torque_source": rated_source,
        "inside_envelope": inside, "hold_s": hold, "quick": args.quick,
        "operating_points": points, "torque_accuracy": acc, "static_reference_errors": static,
        "closed_loop": runs, "gem": gem, "motor": params.to_dict(), "model": learned,
    }
    write_json(out / "metrics.json", metrics)
    static_table = markdown_table(
        ["operating point", "learned", "datasheet", "truth"],
        [[f"{r['torque_pct']:g} % at {r['speed_rpm']:.0f} rpm",
          *(f"{r[k]:+.2f} % ({r[k + ' mode']})" for k in ("icndm", "nominal", "truth"))]
         for r in static])
    plant = "saturating truth plant" if motor.saturated else \
        "simulated truth plant, constant inductances"
    beyond = [f"{pct:g} % at {rpm:.0f} rpm" for (pct, rpm), ok in zip(points, inside,
                                                                      strict=True) if not ok]
    beyond_text = (
        "Beyond the motor's envelope (its own references cannot reach the command within the "
        f"limits; reported apart, not in the headline): {', '.join(beyond)}; worst there: "
        f"learned + ICNDM RTI "
        f"{runs['learned refs + icndm-rti']['beyond_envelope_worst_torque_error_pct']:.2f} %, "
        f"datasheet + nominal RTI "
        f"{runs['datasheet refs + nominal-rti']['beyond_envelope_worst_torque_error_pct']:.2f} "
        "%." if beyond else "Every operating point lies inside the motor's envelope.")
    report = f"""# Torque from the learned flux map ({plant})

Rated torque {rated:.1f} N m ({rated_source}; errors are in % of it). Motor:
`{motor.name}`; learned model `{learned}`. Operating points held {hold * 1e3:g} ms each; steady
state = mean true current over the last 40 % of the hold, torque = the truth's co-energy torque
there. References use 90 % of the voltage circle (ReferenceSettings.voltage_margin).

**Worst steady-state torque error over the operating points inside the motor's envelope:
learned references + ICNDM RTI {learned_worst:.2f} % of rated; datasheet references + nominal
RTI {datasheet_worst:.2f} %.** {beyond_text}

## Torque estimate against the truth's co-energy torque

From each model's steady-state voltage map (flux = slope in speed over the speeds within the
voltage limit; torque = 3/2 p (psi_d i_q - psi_q i_d)); grid 41 x 41 over the current plane.

{acc_text}

![torque error](torque_error.png)

## References alone (truth torque at each model's reference, % of rated; mode)

{static_table}

## Closed loop on the truth plant

Cell: torque error / current per N m / voltage margin (1 - |v applied| / u_max) (reference mode).

{cl_text}

## Learned references (look-up table `references_learned.npz`)

![references](references_learned.png)

## GEM (constant inductances)

{gem_text}
"""
    atomic_write_text(out / "report.md", report)
    return learned_worst, datasheet_worst

