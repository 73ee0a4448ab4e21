"""PMSM current tracking with an exported prediction model in a plain ``casadi.Opti`` problem.

The exported discrete step ``F(x, u)`` (``x = [i_d, i_q]``, ``u = [v_d, v_q, omega_e]``) is the
multiple-shooting constraint of a small NMPC: quadratic current error and input moves, the
inverter's voltage circle ``|v| <= U_dc / sqrt(3)`` as a constraint. Nothing but CasADi (and
IPOPT, which ships with it) is needed at run time.

Usage::

    python examples/opti_tracking.py                       # nominal physics model
    python examples/opti_tracking.py --model model.casadi  # a file from `icndm-mpc export`
"""

from __future__ import annotations

import argparse

import casadi as ca
import numpy as np

__all__ = ["solve_tracking", "main"]


def solve_tracking(
    F: ca.Function,
    x0: np.ndarray,
    i_ref: np.ndarray,
    omega_e: float,
    *,
    n_horizon: int = 10,
    u_max: float = 300.0 / np.sqrt(3.0),
    i_scale: float = 400.0,
    move_weight: float = 1e-2,
    u_prev: np.ndarray | None = None,
) -> dict:
    """Solve one tracking NMPC problem over ``n_horizon`` steps of ``F``.

    Parameters
    ----------
    F
        Discrete step ``F(x (2, 1), u (3, 1)) -> x_next`` in physical units.
    x0
        Measured currents (A).
    i_ref
        Current reference (A), held over the horizon.
    omega_e
        Electrical speed (rad/s), the exogenous input, held over the horizon.
    n_horizon
        Prediction steps.
    u_max
        Radius of the voltage circle (V).
    i_scale, move_weight
        Cost scaling: ``sum |(x_k - i_ref) / i_scale|^2 + move_weight |(v_k - v_{k-1}) / u_max|^2``.
    u_prev
        The voltage applied last (V), for the first move penalty (zero when omitted).

    Returns
    -------
    dict
        ``u`` (2, N) voltages, ``x`` (2, N + 1) predicted currents, ``status`` (IPOPT's
        return status), ``cost``.
    """
    n = F.size1_in(0)
    opti = ca.Opti()
    X = opti.variable(n, n_horizon + 1)
    U = opti.variable(2, n_horizon)
    opti.subject_to(X[:, 0] == ca.DM(x0))
    v_last = ca.DM.zeros(2) if u_prev is None else ca.DM(u_prev)
    cost = 0
    for k in range(n_horizon):
        opti.subject_to(X[:, k + 1] == F(X[:, k], ca.vertcat(U[:, k], omega_e)))
        opti.subject_to(ca.sumsqr(U[:, k]) <= u_max**2)
        cost += ca.sumsqr((X[:, k + 1] - ca.DM(i_ref)) / i_scale)
        cost += move_weight * ca.sumsqr((U[:, k] - v_last) / u_max)
        v_last = U[:, k]
    opti.minimize(cost)
    opti.set_initial(X, ca.repmat(ca.DM(x0), 1, n_horizon + 1))
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes"})
    sol = opti.solve()
    return {
        "u": np.array(sol.value(U)).reshape(2, n_horizon),
        "x": np.array(sol.value(X)).reshape(n, n_horizon + 1),
        "status": sol.stats()["return_status"],
        "cost": float(sol.value(cost)),
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", help="a .casadi file from `icndm-mpc export` (F(x, u))")
    parser.add_argument("--ts", type=float, default=1e-4)
    args = parser.parse_args(argv)
    if args.model:
        F = ca.Function.load(args.model)
    else:
        from icndm_mpc.export import to_casadi
        from icndm_mpc.plants.pmsm import PMSMNominal

        F = to_casadi(PMSMNominal()).discrete(args.ts, substeps=2)
    res = solve_tracking(F, np.zeros(2), np.array([-50.0, 150.0]), 600.0)
    print(f"status {res['status']}, cost {res['cost']:.4g}")
    print("i_d, i_q over the horizon (A):")
    print(np.array2string(res["x"].T, precision=1, suppress_small=True))
    print(f"first voltage (V): {res['u'][:, 0].round(2)}")


if __name__ == "__main__":
    main()
