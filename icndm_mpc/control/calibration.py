"""A calibrated model-error bound: a stated order-statistic rule on data the model never saw.

The contraction certificate proves a rate, a condition number and gains; the one-step error
``w`` of the model it is combined with in the tube (:mod:`icndm_mpc.control.tube`) is not
proved, it is *calibrated*. The rule (the order-statistic argument behind split-conformal
prediction and the scenario approach):

    with ``n`` independent one-step errors ``e_1..e_n`` of a calibration set, drawn as the
    operating data are, and ``k`` the largest integer with ``BinomCDF(k - 1; n, eps) <= delta``,
    the ``k``-th largest error ``e_[k]`` is at least the ``(1 - eps)``-quantile of the error
    with confidence ``1 - delta``: ``P(e > e_[k]) <= eps`` fails with probability at most
    ``delta`` over the draw of the calibration set.

(``e_[k] < q`` means fewer than ``k`` samples reached ``q``, an event of probability
``P(Bin(n, eps) <= k - 1)``.) The samples along one trajectory are correlated, so only every
``stride``-th sample enters (``n`` counts those); the rule holds for data drawn like the
calibration set (its excitation, speeds, currents) and says nothing outside that envelope: the
runtime model monitor (:mod:`icndm_mpc.control.mpc_base`) watches for that.

The calibration set must not be the training data: a dataset whose metadata names the
training dataset's generator seed is refused (:class:`~icndm_mpc._core.errors.ConfigError`).

Command line (``--write`` stores the record as the card's ``model_error_bound``)::

    icndm-mpc simulate pmsm --trajectories 24 --steps 4000 --seed 1 --out out/pmsm_cal.npz
    python -m icndm_mpc.control.calibration models/pmsm_icndm out/pmsm_cal.npz --write
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from icndm_mpc._core.errors import ConfigError
from icndm_mpc._core.validate import check_int, positive

__all__ = ["RULE", "conformal_rank", "calibrate_model_error", "main"]

#: The rule, as the card states it.
RULE = ("k-th largest of n one-step errors, k the largest with BinomCDF(k - 1; n, eps) <= "
        "delta: bounds the (1 - eps)-quantile of the one-step error with confidence 1 - delta "
        "(order statistics, as in split conformal prediction), for data drawn like the "
        "calibration set")


def conformal_rank(n: int, eps: float, delta: float) -> int:
    """The largest ``k`` with ``BinomCDF(k - 1; n, eps) <= delta`` (module docstring).

    Raises
    ------
    ConfigError
        When even ``k = 1`` (the maximum) does not qualify: ``(1 - eps)^n > delta``, too few
        samples for ``eps`` and ``delta``.
    """
    from scipy.stats import binom

    n = check_int(n, "n", 1)
    for name, v in (("eps", eps), ("delta", delta)):
        if not (0.0 < positive(v, name) < 1.0):
            raise ConfigError(f"{name}: expected a value in (0, 1), got {v!r}")
    ks = np.arange(1, n + 1)
    ok = binom.cdf(ks - 1, n, eps) <= delta
    if not ok[0]:
        need = math.ceil(math.log(delta) / math.log1p(-eps))
        raise ConfigError(f"calibration: expected at least {need} samples for eps = {eps:g}, "
                          f"delta = {delta:g}, got n = {n}")
    return int(ks[ok].max())


def calibrate_model_error(model_dir: str | Path, data: str | Path, eps: float = 1e-3,
                          delta: float = 1e-2, stride: int = 10,
                          data_command: str = "") -> dict[str, Any]:
    """The calibrated bound ``w = e_[k]`` of the exported model on a calibration dataset.

    Returns
    -------
    dict
        ``value`` (``e_[k]``, A), ``statistic = "calibrated"``, ``rule``, ``eps``, ``delta``,
        ``n_samples`` (``n``), ``rank`` (``k``), ``stride``, ``max``, ``rms``, the data and
        weights hashes: what :func:`~icndm_mpc.control.tube.write_model_error_bound` stores.

    Raises
    ------
    ConfigError
        On calibration data drawn with the training data's seed, or too few samples.
    """
    from icndm_mpc.data import load_dataset
    from icndm_mpc.data.files import dataset_sha256
    from icndm_mpc.export import to_casadi
    from icndm_mpc.training import load_model
    from icndm_mpc.training.checkpoint import load_checkpoint

    stride = check_int(stride, "stride", 1)
    _, info = load_checkpoint(model_dir)
    train = info.get("dataset_meta") or {}
    ds = load_dataset(data)
    if (ds.meta.get("system") == train.get("system") and "seed" in train
            and ds.meta.get("seed") == train.get("seed")):
        raise ConfigError(f"calibration data: expected data the model was not trained on, got "
                          f"{data} drawn with the training data's seed {train.get('seed')} "
                          f"(simulate it with another --seed)")
    torch_model = load_model(model_dir).double()
    F = to_casadi(torch_model).discrete(ds.ts)
    n, m = ds.n_states, ds.n_inputs
    x = ds.x[:, :-1:stride].reshape(-1, n)
    u = ds.u[:, ::stride].reshape(-1, m)
    nxt = ds.x[:, 1::stride].reshape(-1, n)
    pred = np.asarray(F.map(x.shape[0])(x.T, u.T)).T
    err = np.sort(np.linalg.norm(nxt - pred, axis=1))[::-1]
    k = conformal_rank(err.size, eps, delta)
    return {
        "value": float(err[k - 1]), "statistic": "calibrated", "rule": RULE,
        "eps": float(eps), "delta": float(delta), "n_samples": int(err.size), "rank": k,
        "stride": stride, "max": float(err[0]), "rms": float(np.sqrt(np.mean(err**2))),
        "norm": "Euclidean one-step error |x_{k+1} - F(x_k, u_k)| in A, exported model (float64)",
        "data": str(data), "data_with_meta_sha256": dataset_sha256(data),
        "data_command": data_command, "data_seed": ds.meta.get("seed"),
        "weights_sha256": torch_model.weights_sha256(), "ts": float(ds.ts),
        "command": (f"python -m icndm_mpc.control.calibration {model_dir} {data} --eps {eps:g} "
                    f"--delta {delta:g} --stride {stride} --write"),
    }


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m icndm_mpc.control.calibration MODEL_DIR DATA.npz [--write]``."""
    from icndm_mpc.control.tube import write_model_error_bound

    p = argparse.ArgumentParser(prog="python -m icndm_mpc.control.calibration",
                                description=__doc__.split("\n")[0])
    p.add_argument("model_dir")
    p.add_argument("data")
    p.add_argument("--eps", type=float, default=1e-3, help="quantile level 1 - eps")
    p.add_argument("--delta", type=float, default=1e-2, help="confidence 1 - delta")
    p.add_argument("--stride", type=int, default=10, help="every stride-th sample enters")
    p.add_argument("--data-command", default="", help="the command that regenerated DATA")
    p.add_argument("--write", action="store_true", help="store it as the card's bound")
    args = p.parse_args(argv)
    rec = calibrate_model_error(args.model_dir, args.data, args.eps, args.delta, args.stride,
                                args.data_command)
    print(json.dumps(rec, indent=2))
    if args.write:
        print(f"wrote {write_model_error_bound(args.model_dir, rec)}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
