"""Per-call speed of the CasADi export against the torch model (docs/design.md section 10).

Model: a random-weight ICNDM of the PMSM size (2 states, 3 inputs, 2x32 tanh vector field, the
default encoder and metric) with PMSM-like normalisation; the discrete step is RK4 at
Ts = 100 us. For each case the script times, side by side in one run:

- torch (float64): the batched RK4 step under ``no_grad``, and its Jacobians ``(A, B)`` by
  ``torch.func.jacrev`` (``vmap``-ed for batches);
- CasADi SX and MX exports: ``F`` and ``FJ`` called from Python, batches through ``Function.map``;
- the CasADi-generated C of the default (MX) export, compiled with ``gcc -O3``, from the MX
  graph (``C``, the default of ``generate_c``) and from its SX expansion (``C-SX``,
  ``generate_c(expand=True)``), with their compile times.

Times are medians over repeats of a timed loop, per call (a batched call counts once).
Usage: ``python benchmarks/export_speed.py [--repeats 7] [--substeps 1] [--quick]``.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from collections.abc import Callable

import casadi as ca
import numpy as np
import torch

from icndm_mpc.export import DEFAULT_SYMBOLIC, to_casadi
from icndm_mpc.nn import ICNDM

__all__ = ["main"]


def _time(fn: Callable[[], object], repeats: int, budget_s: float = 0.05) -> float:
    """Median seconds per call of ``fn`` over ``repeats`` loops of about ``budget_s`` each."""
    fn()
    t0 = time.perf_counter()
    fn()
    once = max(time.perf_counter() - t0, 1e-7)
    loops = max(1, int(budget_s / once))
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(loops):
            fn()
        samples.append((time.perf_counter() - t0) / loops)
    return statistics.median(samples)


def _model(seed: int) -> ICNDM:
    rng = np.random.default_rng(seed)
    torch.manual_seed(seed)
    norm = {
        "x_mean": rng.normal(0.0, 20.0, 2),
        "x_std": np.array([120.0, 150.0]),
        "u_mean": np.zeros(3),
        "u_std": np.array([60.0, 60.0, 600.0]),
        "dx_scale": np.array([2.0e5, 1.0e5]),
    }
    return ICNDM(2, 3, norm, hidden=(32, 32)).double().eval()


def _torch_step(model: ICNDM, ts: float, substeps: int) -> Callable:
    h = ts / substeps

    def step(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        for _ in range(substeps):
            k1 = model(x, u)
            k2 = model(x + 0.5 * h * k1, u)
            k3 = model(x + 0.5 * h * k2, u)
            k4 = model(x + h * k3, u)
            x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        return x

    return step


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--substeps", type=int, default=1)
    parser.add_argument("--ts", type=float, default=1e-4)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true", help="short loops (smoke run)")
    parser.add_argument("--model", default=None,
                        help="a trained checkpoint folder (e.g. models/pmsm_icndm) instead of "
                             "the random-weight ICNDM")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    budget = 0.01 if args.quick else 0.05
    if args.model:
        from icndm_mpc.training import load_model

        model = load_model(args.model).double().eval()
        print(f"model: {args.model} ({type(model).__name__}, {model.hparams()})")
    else:
        model = _model(args.seed)
    ts, k = args.ts, args.substeps
    step = _torch_step(model, ts, k)

    def step1(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return step(x[None], u[None])[0]

    jac1 = torch.func.jacrev(step1, argnums=(0, 1))
    jac_b = torch.func.vmap(jac1)
    exports = {s: to_casadi(model, symbolic=s) for s in ("SX", "MX")}
    rng = np.random.default_rng(args.seed + 1)
    with tempfile.TemporaryDirectory() as tmp:
        pm = exports[DEFAULT_SYMBOLIC]
        t0 = time.perf_counter()
        code = pm.generate_c(tmp, ts, k)
        t_c = time.perf_counter() - t0
        t0 = time.perf_counter()
        code_sx = pm.generate_c(tmp, ts, k, expand=True)
        t_csx = time.perf_counter() - t0
        rows = []
        for batch in (1, 10, 100):
            x = rng.normal(0.0, 100.0, (batch, 2))
            u = np.c_[rng.normal(0.0, 50.0, (batch, 2)), rng.uniform(-1200.0, 1200.0, batch)]
            xt, ut = torch.tensor(x), torch.tensor(u)
            xc, uc = np.ascontiguousarray(x.T), np.ascontiguousarray(u.T)
            for what in ("eval", "jacobian"):
                res: dict[str, float] = {}
                if what == "eval":
                    def t_fn(xt=xt, ut=ut) -> object:
                        with torch.no_grad():
                            return step(xt, ut)
                elif batch == 1:
                    def t_fn(xt=xt, ut=ut) -> object:
                        return jac1(xt[0], ut[0])
                else:
                    def t_fn(xt=xt, ut=ut) -> object:
                        return jac_b(xt, ut)
                res["torch"] = _time(t_fn, args.repeats, budget)
                cands = {s: (e.discrete(ts, substeps=k), e.jacobians(ts, k)) for s, e in
                         exports.items()}
                cands["C"] = (code.F, code.FJ)
                cands["C-SX"] = (code_sx.F, code_sx.FJ)
                for name, (fd, fj) in cands.items():
                    fun = fd if what == "eval" else fj
                    if batch > 1:
                        fun = fun.map(batch)
                    a, b = (x[0], u[0]) if batch == 1 else (xc, uc)
                    res[name] = _time(lambda fun=fun, a=a, b=b: fun(a, b), args.repeats, budget)
                rows.append((what, batch, res))
    _check_parity(exports, {"C": code, "C-SX": code_sx}, model, step1, ts, k)
    _print(rows, ts, k)
    print(f"compile time (gcc -O3): C {t_c:.1f} s, C-SX {t_csx:.1f} s")


def _check_parity(exports: dict, codes: dict, model: ICNDM, step1: Callable, ts: float,
                  k: int) -> None:
    """Sanity check that every timed variant computes the same numbers (else timing is moot)."""
    x, u = np.array([35.0, -80.0]), np.array([12.0, -30.0, 900.0])
    a, b = torch.func.jacrev(step1, argnums=(0, 1))(torch.tensor(x), torch.tensor(u))
    ref = np.concatenate([a.detach().numpy().ravel(), b.detach().numpy().ravel()])
    funs = {**{s: e.jacobians(ts, k) for s, e in exports.items()},
            **{s: c.FJ for s, c in codes.items()}}
    for name, fj in funs.items():
        _, ga, gb = fj(x, u)
        got = np.concatenate([np.array(ga).ravel(), np.array(gb).ravel()])
        err = np.max(np.abs(got - ref)) / np.max(np.abs(ref))
        if err > 1e-12:
            raise SystemExit(f"parity check failed for {name}: relative error {err:.2e}")


def _print(rows: list, ts: float, k: int) -> None:
    us = 1e6
    cols = ["torch", "SX", "MX", "C", "C-SX"]
    print(f"ICNDM 2 states x 3 inputs, field 2x32 tanh; RK4 Ts={ts:g} s, substeps={k}; "
          f"casadi {ca.__version__}, torch {torch.__version__} (1 thread); "
          "time per call in us (median); ratios = torch time / CasADi time")
    head = ("| what     |   N | " + " | ".join(f"{c:>8}" for c in cols) + " | "
            + " | ".join(f"{'t/' + c:>7}" for c in cols[1:]) + " |  MX/SX |")
    print(head)
    print("|" + "|".join("-" * len(c) for c in head.split("|")[1:-1]) + "|")
    for what, batch, r in rows:
        print(f"| {what:8} | {batch:>3} | " + " | ".join(f"{r[c] * us:8.1f}" for c in cols)
              + " | " + " | ".join(f"{r['torch'] / r[c]:7.1f}" for c in cols[1:])
              + f" | {r['MX'] / r['SX']:6.2f} |")
    jac = [(b, r) for w, b, r in rows if w == "jacobian"]
    mx_wins = sum(r["MX"] < r["SX"] for _, _, r in rows)
    print(f"default symbolic: {DEFAULT_SYMBOLIC}; MX faster than SX in {mx_wins}/{len(rows)} rows")
    for c in ("MX", "C", "C-SX"):
        ratios = ", ".join(f"N={b}: {r['torch'] / r[c]:.1f}x" for b, r in jac)
        print(f"Jacobian speed-up over torch, {c}: {ratios} (target >= 5x)")


if __name__ == "__main__":
    main()
