"""How much of a learned dq model's one-step error the inverter leaves to it, and how much it
cannot learn.

A model of the currents in dq with inputs ``(v_d, v_q, omega_e)`` sees neither the rotor angle
nor the phase currents' signs. Behind an inverter (:mod:`icndm_mpc.plants.pmsm.inverter`) the
voltage that acts differs from the command by the PWM's rotation (a function of the command and
the speed: learnable), the dead time's mean over the electrical angle (a function of the dq
current: learnable) and the dead time's sixth harmonic (a function of the angle: not). On a
dataset simulated behind the inverter (its generator's record; the angle is the one the
excitation integrates, from 0 at each trajectory's start) this script steps the truth plant from
every recorded state three ways:

* under the terminal voltage: the recorded next state (checked);
* under the command rotated and moved by the angle-mean dead-time error: the best a model
  without the angle can know; its distance to the recorded state is the **floor**;
* under the command alone: what ignoring the inverter costs.

With ``--model`` it also prints the model's own one-step error on the same samples (exported
model, float64), so the share of it that the floor explains is read off one run.

Usage::

    python benchmarks/inverter_floor.py out/pmsm_cal.npz [--model models/pmsm_icndm]
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

import numpy as np

from icndm_mpc._core.errors import ConfigError, run_reporting


def _stats(e: np.ndarray) -> str:
    return (f"rms {np.sqrt(np.mean(e ** 2)):.3f} A, 0.999-quantile {np.quantile(e, 0.999):.3f} A, "
            f"max {e.max():.3f} A")


def floor(data: str, model: str | None = None) -> dict[str, np.ndarray]:
    """The per-sample one-step distances (A) of the module docstring: ``floor``, ``ignored``
    and, with ``model``, ``model``."""
    from icndm_mpc.data import load_dataset
    from icndm_mpc.plants.pmsm import PMSMParams, PMSMTruth
    from icndm_mpc.plants.pmsm.inverter import (
        mean_dead_time_error,
        pwm_rotation,
        recorded_inverter,
        terminal_voltage,
    )
    from icndm_mpc.plants.pmsm.models import motor_state

    ds = load_dataset(data)
    inv = recorded_inverter(ds.meta)
    if inv is None:
        raise ConfigError(f"{data}: expected data simulated behind an inverter (its generator's "
                          "record), got data that acted as commanded or say nothing")
    p = PMSMParams(**ds.meta["params"])
    truth = PMSMTruth(p, inverter=None)
    ts = ds.ts
    x, u = ds.x[:, :-1].reshape(-1, 2), ds.u.reshape(-1, 3)
    th = np.concatenate([np.zeros((ds.x.shape[0], 1)),
                         np.cumsum(ds.u[:, :-1, 2] * ts, axis=1)], axis=1).reshape(-1)
    w = u[:, 2]

    def step(v_d: np.ndarray, v_q: np.ndarray) -> np.ndarray:
        return truth.advance(motor_state(truth, x), x, np.column_stack([v_d, v_q, w]), ts,
                             truth.default_substeps)[1]

    nxt = ds.x[:, 1:].reshape(-1, 2)
    acted = step(*terminal_voltage(u[:, 0], u[:, 1], x[:, 0], x[:, 1], th, w, p.u_dc, ts, inv))
    if np.abs(acted - nxt).max() > 1e-6:
        raise ConfigError(f"{data}: the truth under the terminal voltage does not reproduce the "
                          f"recorded states (by {np.abs(acted - nxt).max():.3g} A): another plant")
    vd, vq = pwm_rotation(u[:, 0], u[:, 1], w, ts) if inv.rotation else (u[:, 0], u[:, 1])
    md, mq = mean_dead_time_error(x[:, 0], x[:, 1], inv.phase_voltage(p.u_dc, ts), inv.i_zero)
    known = step(vd + md, vq + mq)
    out = {"floor": np.linalg.norm(nxt - known, axis=1),
           "ignored": np.linalg.norm(nxt - step(u[:, 0], u[:, 1]), axis=1)}
    if model is not None:
        from icndm_mpc.export import to_casadi
        from icndm_mpc.training import load_model

        F = to_casadi(load_model(model).double()).discrete(ts)
        pred = np.asarray(F.map(x.shape[0])(x.T, u.T)).T
        out["model"] = np.linalg.norm(nxt - pred, axis=1)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """Print the module docstring's three distributions (and the model's)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", help="dataset simulated behind an inverter (.npz)")
    ap.add_argument("--model", default=None, help="a model folder: its one-step error too")

    def run(args: argparse.Namespace) -> int:
        res = floor(args.data, args.model)
        n = res["floor"].size
        print(f"{args.data}: {n} one-step samples")
        print(f"  floor (the dead time's sixth harmonic, unknowable without the angle): "
              f"{_stats(res['floor'])}")
        print(f"  the inverter ignored (the command taken as acting):                    "
              f"{_stats(res['ignored'])}")
        if "model" in res:
            print(f"  {args.model}:{' ' * max(1, 52 - len(args.model))}{_stats(res['model'])}")
        return 0

    return run_reporting("inverter_floor.py", run, ap.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
