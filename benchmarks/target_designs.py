"""Instructions per step on a Cortex-M7 against tracking, one point per design of the step.

Each design is the shipped ``controllers/rti.toml`` with a few keys changed, generated as
``icndm-mpc codegen models/pmsm_icndm --precision single`` writes it; its closed loop against
the harness's plant (:mod:`icndm_mpc.control.compiled.target`: the harness's references and one
beyond the current limit, each held ``--hold`` samples) is recorded on the host and replayed
on the target (unicorn as a Cortex-M7): median, p99 and max instructions per step, whether
the target's outputs equal the host's, and the loop's ``rmse_A``. The harness's rmse_A is a
tracking proxy on the nominal plant, not the main scenario's (no design here becomes the
default on it).

Usage::

    python benchmarks/target_designs.py [--hold 50] [--out reports/controller_step]
        [--designs NAME ...]  (the other designs keep their points of the same --hold)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import tempfile
from pathlib import Path

#: name -> settings keys changed from the shipped file
DESIGNS = {
    "shipped": {},
    "horizon 5": {"horizon": 5},
    "polygon 8 sides": {"polygon_sides": 8},
    "1 linearisation point": {"linearization_points": 1},
    "daqp_max_iter 20 (budget)": {"daqp_max_iter": 20},
    "daqp_max_iter 10 (budget)": {"daqp_max_iter": 10},
    "horizon 5, polygon 8, 1 point": {"horizon": 5, "polygon_sides": 8,
                                      "linearization_points": 1},
    "horizon 5, polygon 8, 1 point, daqp_max_iter 5": {
        "horizon": 5, "polygon_sides": 8, "linearization_points": 1, "daqp_max_iter": 5},
}
#: The goals: median and worst instructions per step, workspace + stack (B).
GOALS = {"median": 30_000, "max": 60_000, "ram": 32_768}


def meets(m: dict) -> bool:
    """Whether a design's figures meet :data:`GOALS` (and 0 soft-float calls)."""
    return (m["median"] <= GOALS["median"] and m["max"] <= GOALS["max"]
            and m["ram"] <= GOALS["ram"] and m["soft_float_calls_per_step"] == 0)


def _verdict(data: dict) -> str:
    """Which point is the default and why, from the measured points."""
    ok = [n for n, m in data.items() if "median" in m and meets(m)]
    if ok:
        return (f"Designs meeting the goals: {', '.join(ok)}. The default changes only after "
                f"the main scenario's tracking is measured on them (this loop is a proxy).")
    done = {n: m for n, m in data.items() if "median" in m}
    best = min(done, key=lambda n: done[n]["median"]) if done else None
    far = ""
    if best is not None:
        b = done[best]
        far = (f" The cheapest point measured, {best}, needs {b['median']:,.0f} instructions at "
               f"the median ({b['median'] / GOALS['median']:.1f} x the goal) and "
               f"{b['max']:,} at the worst ({b['max'] / GOALS['max']:.1f} x)")
        if "shipped" in done:
            far += (f", at {b['rmse_A'] - done['shipped']['rmse_A']:+.1f} A of this loop's "
                    f"rmse_A against the shipped design's")
        far += "."
    return ("No design meets the goals: the default stays `shipped` (`controllers/rti.toml` "
            "unchanged), whose tracking is the one measured on the main scenario; the other "
            "points change the controller, most of them losing tracking, without reaching "
            "the goals." + far)


def _row(name: str, m: dict) -> list[str]:
    """The table's row of one design's figures."""
    if "error" in m:  # the program's name without its temporary folder
        why = re.sub(r"\S*/([\w.-]+) exited", r"\1 exited", m["error"])
        return [name, "failed: " + why[:200], *[""] * 8]
    return [name, f"{m['median']:,.0f}", f"{m['p99']:,.0f}", f"{m['max']:,}",
            f"{m['soft_float_calls_per_step']:.0f}", f"{m['ram']:,} B", f"{m['rmse_A']:.3f}",
            str(m["qp_iterations_max"]), str(m["fallbacks"]),
            "yes" if m["outputs_equal"] else f"no (from {m['mismatches'][0]})"]


def _write(dest: Path, rows: list, data: dict, hold: int, steps: int, nref: int) -> None:
    from icndm_mpc._core.io import atomic_write_text, markdown_table, write_json
    from icndm_mpc.control.compiled import target

    md = ["# Cortex-M7 instructions per step against tracking, one point per design", "",
          f"Written by `python benchmarks/target_designs.py --hold {hold}`: shipped "
          f"ICNDM, `controllers/rti.toml` with the keys named, single precision, "
          f"`arm-none-eabi-gcc {' '.join(target.M7_FLAGS['single'])}"
          f" -ffp-contract=off`; the harness's closed loop ({steps} steps, {nref} "
          f"references held {hold} samples, one beyond the current limit) recorded on "
          f"the host and counted in unicorn as a Cortex-M7. rmse_A: that loop's (nominal "
          f"plant), a proxy, not the main scenario's. Fallbacks: failed QPs (at a "
          f"budget point, each a spent budget: the shifted plan, flagged, and the next "
          f"sample goes on from the working set reached); QP iterations: DAQP's counter, "
          f"which reads the budget + 1 when the budget is spent. Goals: median <= 30,000, worst <= "
          f"60,000 (one 100 us sample at 600 MHz, one cycle per instruction), 0 soft-float "
          f"calls, workspace + stack <= 32,768 B.", "",
          markdown_table(["design", "median", "p99", "max", "soft-float calls / step",
                          "workspace + stack", "rmse_A (A)", "QP iterations, max",
                          "fallbacks (failed QPs)", "outputs equal host"], rows), "",
          _verdict(data), ""]
    if any(m.get("mismatches") for m in data.values()):
        md[-1:-1] = ["Where a point's outputs part from the host's (in the segment beyond the "
                     "current limit), its count is of slightly other work from there on; the "
                     "cause is not established (newlib's single-precision libm against "
                     "glibc's last bits is the suspect).", ""]
    atomic_write_text(dest / "target_designs.md", "\n".join(md))
    write_json(dest / "target_designs.json", data)


def main() -> None:
    from icndm_mpc._core.errors import ExportError
    from icndm_mpc._core.resources import RESOURCES
    from icndm_mpc.control.base import load_settings
    from icndm_mpc.control.compiled import target
    from icndm_mpc.control.compiled.standalone import write_library
    from icndm_mpc.control.settings import RTISettings
    from icndm_mpc.export import to_casadi
    from icndm_mpc.plants.motor import load_motor
    from icndm_mpc.training import load_model

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hold", type=int, default=50)
    ap.add_argument("--out", default="reports/controller_step")
    ap.add_argument("--designs", nargs="*", default=list(DESIGNS))
    args = ap.parse_args()
    model = to_casadi(load_model(RESOURCES / "models" / "pmsm_icndm").double())
    base = load_settings(RTISettings, RESOURCES / "controllers" / "rti.toml")
    motor = load_motor()
    refs = target.target_refs(motor.params)
    steps = args.hold * len(refs)
    dest = Path(args.out)
    old = dest / "target_designs.json"
    # the designs not measured in this run keep their measured points (same --hold only)
    data = json.loads(old.read_text()) if old.is_file() else {}
    data = {n: m for n, m in data.items() if n in DESIGNS and m.get("hold") == args.hold}
    for name in args.designs:
        s = dataclasses.replace(base, **DESIGNS[name])
        with tempfile.TemporaryDirectory() as work:
            out = write_library(model, s, Path(work) / "lib", params=motor, precision="single",
                                yardstick=False)
            try:
                m = target.measure(out, Path(work) / "m7", refs, args.hold, steps)
                m.pop("per_step")
            except ExportError as exc:  # e.g. the closed loop's max_failures-th failed QP
                m = {"error": str(exc), "hold": args.hold}
        data[name] = {"changes": DESIGNS[name], **m}
        data = {n: data[n] for n in DESIGNS if n in data}
        print(name, _row(name, data[name]), flush=True)
        _write(dest, [_row(n, v) for n, v in data.items()], data, args.hold, steps, len(refs))
    print(json.dumps({k: v.get("median") for k, v in data.items()}))


if __name__ == "__main__":
    main()
