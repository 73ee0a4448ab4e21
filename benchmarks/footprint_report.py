"""``reports/controller_step/footprint.md``: the footprint of the codegen library in double and
single precision, with the Cortex-M7 count before and after a change.

Runs ``icndm-mpc codegen models/pmsm_icndm --precision P --footprint --out DIR`` for both
precisions (or takes the folders of such runs: ``--single DIR --double DIR``), copies each
folder's ``footprint.json`` to ``reports/controller_step/footprint_m7_P.json`` (the test's
committed figure: ``tests/test_ctarget.py``) and writes ``footprint.md``: a before/after table
of the Cortex-M7 count (before: ``--before-single`` / ``--before-double``, footprint.json files
of the code before the change) and each run's own ``footprint.md``.

Usage::

    python benchmarks/footprint_report.py [--single DIR --double DIR]
        [--before-single JSON] [--before-double JSON] [--before-label TEXT]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

REPORTS = Path(__file__).resolve().parents[1] / "reports" / "controller_step"


def _row(label: str, d: dict) -> list[str]:
    m7 = d["cortex_m7"]
    if "sequence" not in m7:  # the double library: not counted, run on the board instead
        why = m7.get("not_counted") or f"missing {', '.join(m7.get('missing', []))}"
        return [label, "not counted", "", "", "", "", "", "", "", why]
    s = m7["sequence"]
    return [label, f"{s['median']:,.0f}", f"{s['p99']:,.0f}", f"{s['max']:,}",
            f"{s['soft_float_calls_per_step']:,.1f}",
            f"{s['soft_float_instructions_per_step']:,.0f}", f"{s['workspace']:,} B",
            f"{s['stack']:,} B", f"{s['ram']:,} B",
            "yes" if s["outputs_equal"] else f"no ({len(s['mismatches'])} listed)"]


def main() -> None:
    from icndm_mpc._core.io import atomic_write_text, markdown_table

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--single")
    ap.add_argument("--double")
    ap.add_argument("--before-single")
    ap.add_argument("--before-double")
    ap.add_argument("--before-label", default="",
                    help="what the 'before' rows are (the change they precede)")
    args = ap.parse_args()
    if (args.before_single or args.before_double) and not args.before_label.strip():
        ap.error("--before-label: expected a description of the 'before' rows, got none")
    work = Path(tempfile.mkdtemp(prefix="footprint_"))
    dirs = {}
    for prec in ("single", "double"):
        given = getattr(args, prec)
        if given is None:
            given = work / prec
            cli = Path(sys.executable).parent / "icndm-mpc"
            subprocess.run([str(cli), "codegen", "models/pmsm_icndm",
                            "--precision", prec, "--footprint", "--out", str(given)],
                           check=True)
        dirs[prec] = Path(given)
        shutil.copyfile(dirs[prec] / "footprint.json", REPORTS / f"footprint_m7_{prec}.json")
    rows = []
    for prec in ("single", "double"):
        before = getattr(args, f"before_{prec}")
        if before:
            rows.append(_row(f"{prec}, before", json.loads(Path(before).read_text())))
        rows.append(_row(f"{prec}, after", json.loads((dirs[prec] / "footprint.json")
                                                      .read_text())))
    md = ["# Footprint of the compiled RTI library", "",
          "Written by `python benchmarks/footprint_report.py` (`icndm-mpc codegen "
          "models/pmsm_icndm --precision single|double --footprint --out DIR`: shipped ICNDM, "
          "shipped `controllers/rti.toml`: DAQP, N = 10). The Cortex-M7 figures are counted: "
          "the library cross-compiled with arm-none-eabi-gcc 12.2 (`-O2 -mcpu=cortex-m7 "
          "-mthumb -mfpu=fpv5-sp-d16 -mfloat-abi=hard` in single, `-mfpu=fpv5-d16` in double, "
          "`-ffp-contract=off` so that the host's operations are the target's), newlib's "
          "libm, replayed over the host's recorded closed loop in unicorn configured as a "
          "Cortex-M7 (`icndm_mpc.control.compiled.target`); the x86 callgrind count stays "
          "as a cross-check." + (f" Before: {args.before_label.strip()}"
                                 if args.before_label.strip() else ""), "",
          "Goals (issue: real time on the drive's processor): median <= 30,000 and worst <= "
          "60,000 instructions per step (60,000: one 100 us sample at 600 MHz at one cycle "
          "per instruction), 0 soft-float calls, workspace + stack <= 32,768 B.", "",
          markdown_table(["Cortex-M7, per step", "median", "p99", "max",
                          "soft-float calls", "their instructions", "workspace",
                          "stack high-water", "workspace + stack", "outputs equal host"],
                         rows), ""]
    for prec in ("double", "single"):
        md += [f"## {prec} precision", "", (dirs[prec] / "footprint.md").read_text()
               .split("\n", 1)[1].strip().replace("## Cortex-M7", "### Cortex-M7"), ""]
    atomic_write_text(REPORTS / "footprint.md", "\n".join(md))
    print(REPORTS / "footprint.md")


if __name__ == "__main__":
    main()
