"""PMSM current tracking in do-mpc with an exported prediction model as the model's RHS.

do-mpc (``pip install -e ".[mpc-tools]"``) builds the NMPC; the exported discrete step
``F(x, u)`` (``x = [i_d, i_q]``, ``u = [v_d, v_q, omega_e]``) is the right-hand side of a
*discrete* do-mpc model. The speed ``omega_e`` and the current reference are time-varying
parameters (measured, not decided); the voltage circle is a nonlinear constraint.

Usage::

    python examples/do_mpc_tracking.py                       # nominal physics model
    python examples/do_mpc_tracking.py --model model.casadi  # a file from `icndm-mpc export`
"""

from __future__ import annotations

import argparse
import contextlib
import warnings
from collections.abc import Iterator

import casadi as ca
import numpy as np

__all__ = ["build", "closed_loop", "main"]


def _do_mpc():
    with warnings.catch_warnings():  # do-mpc warns about optional features (ONNX, OPC UA)
        warnings.simplefilter("ignore")
        import do_mpc
    return do_mpc


@contextlib.contextmanager
def _quiet() -> Iterator[None]:
    """Silence casadi 3.8's FutureWarning about numpy calls on DM values inside do-mpc 5.1."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="(?s).*numpy function was called on a casadi",
                                category=FutureWarning)
        yield


def build(
    F: ca.Function,
    ts: float,
    i_ref: np.ndarray,
    omega_e: float,
    *,
    n_horizon: int = 10,
    u_max: float = 300.0 / np.sqrt(3.0),
    i_scale: float = 400.0,
    move_weight: float = 1e-2,
):
    """The do-mpc model, MPC and simulator around the discrete step ``F``.

    Returns
    -------
    tuple
        ``(model, mpc, simulator)``, set up; the simulator integrates the same ``F``.
    """
    do_mpc = _do_mpc()
    model = do_mpc.model.Model("discrete", "SX")
    i = model.set_variable("_x", "i", (2, 1))
    v = model.set_variable("_u", "v", (2, 1))
    w = model.set_variable("_tvp", "omega_e")
    ref = model.set_variable("_tvp", "i_ref", (2, 1))
    model.set_rhs("i", F(i, ca.vertcat(v, w)))
    model.setup()

    mpc = do_mpc.controller.MPC(model)
    mpc.settings.n_horizon = n_horizon
    mpc.settings.t_step = ts
    mpc.settings.store_full_solution = False
    mpc.settings.nlpsol_opts = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": 0}
    err = ca.sumsqr((i - ref) / i_scale)
    mpc.set_objective(lterm=err, mterm=err)
    mpc.set_rterm(v=move_weight / u_max**2)
    mpc.set_nl_cons("voltage_circle", ca.sumsqr(v), ub=u_max**2)
    mpc.bounds["lower", "_u", "v"] = -u_max
    mpc.bounds["upper", "_u", "v"] = u_max
    tvp = mpc.get_tvp_template()

    def tvp_fun(t_now: float):
        for k in range(n_horizon + 1):
            tvp["_tvp", k, "omega_e"] = omega_e
            tvp["_tvp", k, "i_ref"] = np.asarray(i_ref, dtype=float).reshape(2, 1)
        return tvp

    mpc.set_tvp_fun(tvp_fun)
    with _quiet():
        mpc.setup()

    sim = do_mpc.simulator.Simulator(model)
    sim.set_param(t_step=ts)
    sim_tvp = sim.get_tvp_template()

    def sim_tvp_fun(t_now: float):
        sim_tvp["omega_e"] = omega_e
        sim_tvp["i_ref"] = np.asarray(i_ref, dtype=float).reshape(2, 1)
        return sim_tvp

    sim.set_tvp_fun(sim_tvp_fun)
    sim.setup()
    return model, mpc, sim


def closed_loop(F: ca.Function, ts: float, x0: np.ndarray, i_ref: np.ndarray, omega_e: float,
                steps: int, **kwargs) -> dict:
    """Run ``steps`` samples of MPC + simulator; returns ``x`` (steps + 1, 2), ``u`` (steps, 2)."""
    _, mpc, sim = build(F, ts, i_ref, omega_e, **kwargs)
    x = np.asarray(x0, dtype=float).reshape(2, 1)
    mpc.x0 = x
    sim.x0 = x
    mpc.set_initial_guess()
    xs, us = [x.ravel()], []
    with _quiet():
        for _ in range(steps):
            u = mpc.make_step(x)
            x = sim.make_step(u)
            us.append(np.asarray(u).ravel())
            xs.append(np.asarray(x).ravel())
    return {"x": np.array(xs), "u": np.array(us)}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", help="a .casadi file from `icndm-mpc export` (F(x, u))")
    parser.add_argument("--ts", type=float, default=1e-4)
    parser.add_argument("--steps", type=int, default=20)
    args = parser.parse_args(argv)
    if args.model:
        F = ca.Function.load(args.model)
    else:
        from icndm_mpc.export import to_casadi
        from icndm_mpc.plants.pmsm import PMSMNominal

        F = to_casadi(PMSMNominal()).discrete(args.ts, substeps=2)
    res = closed_loop(F, args.ts, np.zeros(2), np.array([-50.0, 150.0]), 600.0, args.steps)
    print("k, i_d, i_q (A), v_d, v_q (V)")
    for k in range(args.steps):
        print(k, res["x"][k + 1].round(1), res["u"][k].round(1))


if __name__ == "__main__":
    main()
