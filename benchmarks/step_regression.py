"""Does the compiled step through Python keep its speed (issue #25's done-when)?

The ``rti-c`` controller (shipped ICNDM, the shipped ``rti.toml``: DAQP, N = 10) of a base
commit (default ``761e86b``, before #25) and of the current tree, timed in one run: the base
tree is checked out with ``git worktree add --detach`` into a temporary folder, and each tree
runs in its own Python subprocess (that tree on ``PYTHONPATH``, its own compiled library in
its own cache). Both replay the same recorded inputs: the measurements, references and speeds
of one closed loop of the current tree's ``rti-c`` (saturating truth plant, one-step delay,
0.5 A noise, the main scenario's profile of ``--duration`` s). ``--rounds`` rounds alternate
the two (base, current, base, ...), each one reset and then every recorded sample stepped,
timed around ``ctrl.step`` (``time.perf_counter``: the call through Python and ctypes), so
that the machine's load bursts fall on both. Printed and written: median, p90, p99 and max per
tree over all rounds, the per-round medians, and the ratio current / base of the medians
(the done-when: within 10 %, i.e. <= 1.10).

Usage: ``python benchmarks/step_regression.py [--base 761e86b] [--duration 0.15]
[--rounds 5] [--out reports/controller_step]`` (the default ``--out``). Run it on a quiet
machine: it times. A check that it runs (not a measurement): ``--duration 0.012 --rounds 2
--out /tmp/x``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

#: The worker: runs in a tree's own Python (cwd and PYTHONPATH = that tree), builds that
#: tree's rti-c, then answers "round" on stdin with one JSON line of step times (s).
WORKER = r"""
import json, sys, time, dataclasses
import numpy as np
try:  # the layout since #25's merge
    from icndm_mpc.campaigns.registry import MODEL_DIRS, shipped_model
    from icndm_mpc.control.compiled import CompiledRTIController
    from icndm_mpc.control.settings import RTISettings
    from icndm_mpc.control.base import load_settings
    from icndm_mpc.plants.pmsm import PMSMTruth
    from icndm_mpc._core.resources import RESOURCES
    toml = RESOURCES / "controllers" / "rti.toml"
except ImportError:  # 761e86b's
    from icndm_mpc.controllers import MODEL_DIRS, shipped_model
    from icndm_mpc.ccontrol import CompiledRTIController
    from icndm_mpc.control.rti import RTISettings
    from icndm_mpc.control.base import load_settings
    from icndm_mpc.systems.pmsm import PMSMTruth
    toml = "controllers/rti.toml"
inputs, cache = sys.argv[1], sys.argv[2]
rec = np.load(inputs)
ys, refs, ws = rec["y"], rec["ref"], rec["w"]
s = dataclasses.replace(load_settings(RTISettings, toml), codegen_dir=cache)
motor = PMSMTruth()
ctrl = CompiledRTIController(shipped_model(MODEL_DIRS["icndm"]), s, motor.u_max, motor.i_max)
ctrl.step(ys[0], refs[0], ws[0])  # load and warm up
print(json.dumps({"ready": True}), flush=True)
for line in sys.stdin:
    if line.strip() != "round":
        break
    ctrl.reset()
    t = np.empty(len(ys))
    clock = time.perf_counter
    for k in range(len(ys)):
        t0 = clock()
        ctrl.step(ys[k], refs[k], ws[k])
        t[k] = clock() - t0
    print(json.dumps({"times": t.tolist()}), flush=True)
"""


def record_inputs(duration: float, cache: str, path: Path) -> int:
    """The step arguments ``(y, ref, w)`` of one closed loop of this tree's ``rti-c`` into
    ``path`` (npz); returns the number of samples."""
    import dataclasses

    from icndm_mpc._core.resources import RESOURCES
    from icndm_mpc.campaigns.registry import MODEL_DIRS, shipped_model
    from icndm_mpc.campaigns.scenario import reference_profile
    from icndm_mpc.closedloop.sim import SimSettings, closed_loop
    from icndm_mpc.control.base import load_settings
    from icndm_mpc.control.compiled import CompiledRTIController
    from icndm_mpc.control.settings import RTISettings
    from icndm_mpc.plants.pmsm import PMSMParams, PMSMTruth

    s = dataclasses.replace(load_settings(RTISettings, RESOURCES / "controllers" / "rti.toml"),
                            codegen_dir=cache)
    plant = PMSMTruth()
    ctrl = CompiledRTIController(shipped_model(MODEL_DIRS["icndm"]), s, plant.u_max,
                                 plant.i_max)
    refs, speed, _ = reference_profile(duration, s.ts, PMSMParams())
    rec: dict[str, list] = {"y": [], "ref": [], "w": []}
    inner = ctrl.step

    def step(y: Any, ref: Any, w: Any, *args: Any, **kw: Any) -> Any:
        for k, v in (("y", y), ("ref", ref), ("w", w)):
            rec[k].append(np.array(v, dtype=float).ravel())
        return inner(y, ref, w, *args, **kw)

    ctrl.step = step  # type: ignore[method-assign]
    sim = SimSettings(ts=s.ts, delay_steps=1, noise_std=0.5, seed=0, progress=False,
                      stop_on_error=False)
    closed_loop(plant, ctrl, refs, speed, sim)
    np.savez(path, **{k: np.array(v) for k, v in rec.items()})
    return len(rec["y"])


class Worker:
    """One tree's worker process (:data:`WORKER`)."""

    def __init__(self, tree: Path, inputs: Path, cache: Path) -> None:
        env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": "1"}
        self.proc = subprocess.Popen([sys.executable, "-c", WORKER, str(inputs), str(cache)],
                                     cwd=tree, env=env, stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True)
        self._read()  # built and warm

    def _read(self) -> dict[str, Any]:
        line = self.proc.stdout.readline()  # type: ignore[union-attr]
        if not line:
            raise RuntimeError(f"worker exited {self.proc.wait()} (its stderr above)")
        return json.loads(line)

    def round(self) -> np.ndarray:
        self.proc.stdin.write("round\n")  # type: ignore[union-attr]
        self.proc.stdin.flush()  # type: ignore[union-attr]
        return np.array(self._read()["times"])

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.stdin.write("quit\n")  # type: ignore[union-attr]
            self.proc.stdin.close()  # type: ignore[union-attr]
            self.proc.wait(timeout=60)


def stats_us(t: np.ndarray) -> dict[str, float]:
    """Median, p90, p99 and max in microseconds."""
    us = 1e6 * np.asarray(t)
    return {"median": float(np.median(us)), "p90": float(np.percentile(us, 90)),
            "p99": float(np.percentile(us, 99)), "max": float(us.max())}


def _base_tree(base: str, dest: Path) -> Path:
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(dest), base],
                   check=True, capture_output=True, text=True)
    return dest


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Run the comparison, print it and (with ``--out``) write ``step_regression.md``."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", default="761e86b", help="the commit to compare with")
    ap.add_argument("--duration", type=float, default=0.15, help="reference profile (s)")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--out", default=str(ROOT / "reports" / "controller_step"),
                    help="write step_regression.md/.json here ('' : print only)")
    args = ap.parse_args(argv)
    warnings.simplefilter("ignore", RuntimeWarning)  # plant: |v| = 0 on the first sample
    work = Path(tempfile.mkdtemp(prefix="step_regression_"))
    base = work / "base"
    t0 = time.perf_counter()
    n = record_inputs(args.duration, str(work / "cache_head"), work / "inputs.npz")
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"],
                          capture_output=True, text=True).stdout.strip()
    if subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"],
                      capture_output=True, text=True).stdout.strip():
        head += "-dirty"  # the working tree's code, not the commit's
    _base_tree(args.base, base)
    workers: dict[str, Worker] = {}
    try:
        workers[args.base] = Worker(base, work / "inputs.npz", work / "cache_base")
        workers[head] = Worker(ROOT, work / "inputs.npz", work / "cache_head")
        times: dict[str, list[np.ndarray]] = {k: [] for k in workers}
        for _ in range(args.rounds):
            for k, w in workers.items():  # alternating: base, current, base, ...
                times[k].append(w.round())
    finally:
        for w in workers.values():
            w.close()
        subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(base)],
                       capture_output=True)
        shutil.rmtree(work, ignore_errors=True)
    out = {"base": args.base, "head": head, "samples": n, "rounds": args.rounds,
           "load": list(os.getloadavg()), "run_s": time.perf_counter() - t0,
           "trees": {k: {**stats_us(np.concatenate(v)),
                         "round_medians": [float(np.median(1e6 * r)) for r in v]}
                     for k, v in times.items()}}
    out["ratio_median"] = out["trees"][head]["median"] / out["trees"][args.base]["median"]
    out["ratio_p99"] = out["trees"][head]["p99"] / out["trees"][args.base]["p99"]
    md = report(out)
    print(md)
    if args.out:
        from icndm_mpc._core.io import atomic_write_text, write_json

        Path(args.out).mkdir(parents=True, exist_ok=True)
        atomic_write_text(Path(args.out) / "step_regression.md", md)
        write_json(Path(args.out) / "step_regression.json", out)
    return out


def report(out: dict[str, Any]) -> str:
    """The Markdown of :func:`main`'s figures."""
    from icndm_mpc._core.io import markdown_table

    rows = [[k, f"{v['median']:.1f}", f"{v['p90']:.1f}", f"{v['p99']:.1f}", f"{v['max']:.0f}",
             ", ".join(f"{m:.1f}" for m in v["round_medians"])]
            for k, v in out["trees"].items()]
    verdict = "met" if out["ratio_median"] <= 1.10 else "not met"
    return "\n".join([
        "# The compiled step through Python: before and after #25", "",
        f"`python benchmarks/step_regression.py`: `rti-c` (shipped ICNDM, shipped `rti.toml`) "
        f"of {out['base']} (before #25) and of {out['head']}, each in its own process, "
        f"replaying the same {out['samples']} recorded samples, {out['rounds']} alternating "
        f"rounds; time around `ctrl.step` in us. Load averages at the end: "
        f"{', '.join(f'{x:.2f}' for x in out['load'])}.", "",
        markdown_table(["tree", "median", "p90", "p99", "max", "round medians"], rows), "",
        f"Ratio of the medians (current / base): {out['ratio_median']:.3f}; of the p99: "
        f"{out['ratio_p99']:.3f}. The done-when (median within 10 %): {verdict}.", ""])


if __name__ == "__main__":
    main()
