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
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
from pathlib import Path

#: name -> settings keys changed from the shipped file
DESIGNS = {
    "shipped": {},
    "horizon 5": {"horizon": 5},
    "polygon 8 sides": {"polygon_sides": 8},
    "1 linearisation point": {"linearization_points": 1},
    "daqp_max_iter 10 (budget)": {"daqp_max_iter": 10},
}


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
          f"plant), a proxy, not the main scenario's. Goals: median <= 30,000, worst <= "
          f"60,000 (one 100 us sample at 600 MHz, one cycle per instruction), 0 soft-float "
          f"calls, workspace + stack <= 32,768 B.", "",
          markdown_table(["design", "median", "p99", "max", "soft-float calls / step",
                          "workspace + stack", "rmse_A (A)", "fallbacks",
                          "outputs equal host"], rows), ""]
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
    rows, data = [], {}
    for name in args.designs:
        s = dataclasses.replace(base, **DESIGNS[name])
        with tempfile.TemporaryDirectory() as work:
            out = write_library(model, s, Path(work) / "lib", params=motor, precision="single",
                                yardstick=False)
            try:
                m = target.measure(out, Path(work) / "m7", refs, args.hold, steps)
            except ExportError as exc:  # e.g. the closed loop's max_failures-th failed QP
                data[name] = {"changes": DESIGNS[name], "error": str(exc)}
                rows.append([name, "failed: " + str(exc)[:80], "", "", "", "", "", "", ""])
                _write(Path(args.out), rows, data, args.hold, steps, len(refs))
                continue
        m.pop("per_step")
        data[name] = {"changes": DESIGNS[name], **m}
        rows.append([name, f"{m['median']:,.0f}", f"{m['p99']:,.0f}", f"{m['max']:,}",
                     f"{m['soft_float_calls_per_step']:.0f}", f"{m['ram']:,} B",
                     f"{m['rmse_A']:.3f}", str(m["fallbacks"]),
                     "yes" if m["outputs_equal"] else "no"])
        print(rows[-1], flush=True)
        _write(Path(args.out), rows, data, args.hold, steps, len(refs))  # after each design
    print(json.dumps({k: v.get("median") for k, v in data.items()}))


if __name__ == "__main__":
    main()
