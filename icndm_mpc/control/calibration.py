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
``P(Bin(n, eps) <= k - 1)``.) Only every ``stride``-th sample enters (``n`` counts those), but
that does not make them independent: on the shipped ICNDM's simulated data the one-step
error's autocorrelation is 0.26-0.71 at lag 10 and 0.12-0.47 at lag 50 (four trajectories), so
``1 - delta`` is the rule's *nominal* confidence, not a proven one; the trajectories are
independent, and a trajectory-level statistic would be the rigorous version. The rule is
meant for data drawn like the calibration set (its excitation, speeds, currents) and says
nothing outside that envelope: the runtime model monitor (:mod:`icndm_mpc.control.mpc_base`)
watches for that.

What is calibrated (:func:`calibrate_model_error`), for ``m = 1..M`` open-loop steps
(``M = steps``, default :data:`STEPS`) from every ``stride``-th sample of the calibration set,
under the recorded inputs:

* ``b_m``: the ``k``-th largest open-loop error ``|x_{s+m} - F^m(x_s; u_s..u_{s+m-1})|``
  (``b_1 = w``, the one-step bound, the card's ``value``);
* ``g_m``: the ``k``-th largest gain ``||dF^m/dx_s||_2`` (the sensitivity of the prediction
  to its initial state: what a measurement error of the state it starts from becomes after
  ``m`` steps, to first order).

Each of the ``2 M`` bounds takes ``k`` for ``delta / (2 M)``, so that all of them hold together
with confidence ``1 - delta`` (a union bound over the ``m``'s); the tube
(:mod:`icndm_mpc.control.tube`) takes the smaller of each and the certified propagation.

The calibration set must not be the training data: a dataset whose metadata names the
training dataset's generator seed is refused (:class:`~icndm_mpc._core.errors.ConfigError`).

Command line (``--write`` stores the record as the card's ``model_error_bound``)::

    icndm-mpc simulate pmsm --trajectories 96 --steps 4000 --seed 1 --inverter ideal \
        --reach earlier --out out/pmsm_cal.npz
    python -m icndm_mpc.control.calibration models/pmsm_icndm out/pmsm_cal.npz --write

(``icndm-mpc calibrate`` is the same command.) The data are checked first
(:func:`check_calibration_data`: excitation, coverage of the model's data region, units), and
``--write`` refuses a bound more than :data:`SHRINK_MAX` times below the card's unless
``--force`` (:func:`check_shrink`).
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

__all__ = ["RULE", "CLOSED_LOOP_RULE", "STEPS", "STRIDE", "LOOP_STRIDE", "MAX_STEPS",
           "DRIFT_WINDOW", "drift_maximum",
           "COVERAGE_MIN", "UNIT_FACTOR", "SHRINK_MAX", "HELD_OUT_GOAL", "REGIONS", "LOOP_KIND",
           "conformal_rank", "calibrate_model_error", "check_calibration_data", "check_shrink",
           "held_out_exceedance", "loop_command", "add_arguments", "run", "main"]

#: Open-loop steps calibrated by default: N + 1 of the shipped settings (N = 10 with delay
#: compensation).
STEPS = 11
#: Every this-many-th sample starts a rollout by default (starts 10 apart are less correlated).
STRIDE = 10

#: The generator ``kind`` of closed-loop calibration data (:mod:`icndm_mpc.campaigns.loop_data`).
LOOP_KIND = "closed-loop transients (icndm_mpc.campaigns.loop_data)"
#: Every this-many-th sample of a closed-loop set starts a rollout by default.
LOOP_STRIDE = 5
#: The held-out exceedance the closed-loop calibration aims at, in units of eps.
HELD_OUT_GOAL = 2.0
#: Regions of :func:`held_out_exceedance`: (speed share of the top speed, current share of
#: i_max) intervals.
REGIONS = tuple(((w_lo, w_hi), (i_lo, i_hi))
                for w_lo, w_hi in ((0.0, 1 / 3), (1 / 3, 2 / 3), (2 / 3, 1.01))
                for i_lo, i_hi in ((0.0, 0.9), (0.9, 2.0)))
#: How closed-loop data join the bound.
CLOSED_LOOP_RULE = ("the open-loop and the closed-loop sets each at delta / 2 (delta / (4 M) "
                    "per bound, union bound), every b_m and g_m the larger of the two: it "
                    "bounds the (1 - eps)-quantile of either set's distribution of starts")

#: The rule, as the card states it.
RULE = ("k-th largest of n one-step errors, k the largest with BinomCDF(k - 1; n, eps) <= "
        "delta: bounds the (1 - eps)-quantile of the one-step error with confidence 1 - delta "
        "(order statistics, as in split conformal prediction), for data drawn like the "
        "calibration set")


def _check_levels(eps: float, delta: float) -> None:
    for name, v in (("eps", eps), ("delta", delta)):
        if not (0.0 < positive(v, name) < 1.0):
            raise ConfigError(f"{name}: expected a value in (0, 1), got {v!r}")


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
    _check_levels(eps, delta)
    ks = np.arange(1, n + 1)
    ok = binom.cdf(ks - 1, n, eps) <= delta
    if not ok[0]:
        need = math.ceil(math.log(delta) / math.log1p(-eps))
        raise ConfigError(f"calibration: expected at least {need} samples for eps = {eps:g}, "
                          f"delta = {delta:g}, got n = {n}")
    return int(ks[ok].max())


def _rollout_errors(F: Any, FJ: Any, ds: Any, steps: int, stride: int
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Open-loop errors ``|x_{s+m} - F^m(x_s; u_s..u_{s+m-1})|`` and gains
    ``||dF^m/dx_s||_2`` (the largest singular value, the chain of the one-step Jacobians along
    the prediction), ``m = 1..steps``, each (steps, n) over the starts ``s`` (every
    ``stride``-th sample with ``s + steps`` in the trajectory)."""
    n, m = ds.n_states, ds.n_inputs
    starts = np.arange(0, ds.u.shape[1] - steps + 1, stride)
    if starts.size == 0:
        raise ConfigError(f"calibration data: expected trajectories of at least {steps} steps "
                          f"(the calibrated horizon), got {ds.u.shape[1]}")
    x = ds.x[:, starts].reshape(-1, n)
    b = x.shape[0]
    Fb, FJb = F.map(b), FJ.map(b)
    jac = np.broadcast_to(np.eye(n), (b, n, n)).copy()
    err, gain = np.empty((steps, b)), np.empty((steps, b))
    for j in range(steps):
        u = ds.u[:, starts + j].reshape(-1, m)
        _, a, _ = FJb(x.T, u.T)
        a = np.asarray(a).reshape(n, b, n).transpose(1, 0, 2)  # [A_1 | A_2 ...]: (b, n, n)
        jac = a @ jac
        x = np.asarray(Fb(x.T, u.T)).T
        err[j] = np.linalg.norm(ds.x[:, starts + j + 1].reshape(-1, n) - x, axis=1)
        gain[j] = np.linalg.norm(jac, ord=2, axis=(1, 2))
    return err, gain


#: The least share of the model's data region (per state and input) the calibration data
#: must span: a bound calibrated on a corner of the region says nothing about the rest.
COVERAGE_MIN = 0.5
#: The most the calibration data may exceed the region's extent (per variable, as a factor of
#: its largest magnitude): beyond it the data are in another unit (mA for A, ...).
UNIT_FACTOR = 10.0
#: The most a new bound may shrink the card's previous one without ``--force``.
SHRINK_MAX = 2.0


#: The monitor window the drift rule's level is calibrated at (the shipped controllers'
#: ``monitor_window``): its average runs over ``DRIFT_WINDOWS`` such windows.
DRIFT_WINDOW = 50


def drift_maximum(F: Any, sets: Sequence[Any], samples: int) -> float:
    """The largest norm the monitor's drift statistic reaches on ``sets``: the exponentially
    weighted mean of the *signed* one-step error ``x_{k+1} - F(x_k, u_k)``, weight
    ``1 / samples``, along each trajectory from its first sample (as the monitor starts), A.

    The drift rule compares its statistic with this level (:mod:`icndm_mpc.control.monitor`):
    a zero-mean error the model cannot predict (an inverter's sixth harmonic of the rotor
    angle) averages out of it where it inflates the per-sample RMS."""
    from scipy.signal import lfilter

    a = 1.0 / float(samples)
    top = 0.0
    for ds in sets:
        n_tr, t = ds.u.shape[:2]
        x, u = ds.x[:, :-1].reshape(-1, ds.n_states), ds.u.reshape(-1, ds.n_inputs)
        e = ds.x[:, 1:].reshape(-1, ds.n_states) - np.asarray(F.map(x.shape[0])(x.T, u.T)).T
        d = lfilter([a], [1.0, -(1.0 - a)], e.reshape(n_tr, t, -1), axis=1)
        top = max(top, float(np.linalg.norm(d, axis=-1).max()))
    return top


def check_calibration_data(info: dict[str, Any], ds: Any, where: str,
                           coverage: float = COVERAGE_MIN) -> None:
    """Refuse calibration data that cannot calibrate the model of ``info`` (its
    ``model.json``): other names, ts or dimensions; not finite; a variable that is not excited
    (constant, e.g. all-zero data); data spanning less than ``coverage`` (default
    :data:`COVERAGE_MIN`) of the model's data region on any variable; or values beyond
    :data:`UNIT_FACTOR` times the region's magnitude (another unit).

    Raises
    ------
    ConfigError
        Naming the variable, what was expected and what the data hold.
    """
    from icndm_mpc.data.coverage import data_region
    from icndm_mpc.training.evaluation import check_same_data

    check_same_data(info, ds, f"calibration data {where}")
    n, m = int(info.get("n_states", ds.n_states)), int(info.get("n_inputs", ds.n_inputs))
    if (ds.n_states, ds.n_inputs) != (n, m):
        raise ConfigError(f"calibration data {where}: expected {n} states and {m} inputs (the "
                          f"model's), got {ds.n_states} and {ds.n_inputs}")
    if not (np.all(np.isfinite(ds.x)) and np.all(np.isfinite(ds.u))):
        raise ConfigError(f"calibration data {where}: expected finite values, got NaN or inf")
    values = [ds.x[..., i] for i in range(n)] + [ds.u[..., j] for j in range(m)]
    try:
        region = data_region(info)
    except ConfigError:
        region = {}
    names = list(region) or [f"x{i}" for i in range(n)] + [f"u{j}" for j in range(m)]
    for name, v in zip(names, values, strict=False):
        lo, hi = float(v.min()), float(v.max())
        if not hi > lo:
            raise ConfigError(f"calibration data {where}: expected {name} excited (varying), "
                              f"got the constant {lo:g}")
        if name not in region:
            continue
        r_lo, r_hi = region[name]
        scale = max(abs(r_lo), abs(r_hi))
        if max(abs(lo), abs(hi)) > UNIT_FACTOR * scale > 0:
            raise ConfigError(f"calibration data {where}: expected {name} within "
                              f"{UNIT_FACTOR:g} x the model's data region [{r_lo:.4g}, "
                              f"{r_hi:.4g}], got [{lo:.4g}, {hi:.4g}] (another unit?)")
        width = r_hi - r_lo
        span = (min(hi, r_hi) - max(lo, r_lo)) / width if width > 0 else 1.0
        if span < coverage:
            raise ConfigError(f"calibration data {where}: expected {name} to span at least "
                              f"{coverage:.0%} of the model's data region [{r_lo:.4g}, "
                              f"{r_hi:.4g}], got [{lo:.4g}, {hi:.4g}] ({max(span, 0):.0%})")


def check_shrink(model_dir: str | Path, record: dict[str, Any], force: bool = False) -> None:
    """Refuse a new bound smaller than the card's previous one by more than
    :data:`SHRINK_MAX` unless ``force`` (a bound that falls that far is more likely data that
    miss the errors than a better model).

    Raises
    ------
    ConfigError
        Naming both values.
    """
    from icndm_mpc._core.resources import resolve
    from icndm_mpc.control.tube import CARD_KEY

    try:
        card = json.loads((resolve(model_dir) / "card.json").read_text())
        old = float(card[CARD_KEY]["value"])
    except (OSError, ValueError, KeyError, TypeError):
        return
    new = float(record["value"])
    if not force and old > 0 and new * SHRINK_MAX < old:
        raise ConfigError(f"calibration: the new bound {new:.4g} A is below the card's "
                          f"{old:.4g} A / {SHRINK_MAX:g}; expected at most a {SHRINK_MAX:g}x "
                          f"shrink (check the data's excitation and coverage), or --force")


def _stride(stride: int | None, ds: Any, steps: int, eps: float, delta_each: float) -> int:
    """``stride``, or for ``None`` the largest of :data:`STRIDE` .. 1 whose starts are enough
    samples for the rule (a small calibration set takes every sample rather than failing).

    Raises
    ------
    ConfigError
        When even every sample is too few, naming the samples needed and the set's size.
    """
    def starts(k: int) -> int:
        return ds.x.shape[0] * len(range(0, ds.u.shape[1] - steps + 1, k))

    if stride is not None:
        return check_int(stride, "stride", 1)
    need = math.ceil(math.log(delta_each) / math.log1p(-eps))
    for k in range(STRIDE, 0, -1):
        if starts(k) >= need:
            return k
    raise ConfigError(f"calibration: expected at least {need} rollout starts for eps = {eps:g}, "
                      f"delta = {2 * steps * delta_each:g} over {steps} steps, got "
                      f"{starts(1)} even from every sample ({ds.x.shape[0]} trajectories of "
                      f"{ds.u.shape[1]} steps): a larger calibration set, or a larger --eps")


def calibrate_model_error(model_dir: str | Path, data: str | Path, eps: float = 1e-3,
                          delta: float = 1e-2, stride: int | None = STRIDE,
                          data_command: str = "",
                          steps: int = STEPS, coverage: float = COVERAGE_MIN,
                          closed_loop: Sequence[str | Path] = (),
                          held_out: Sequence[str | Path] = (),
                          loop_stride: int = LOOP_STRIDE) -> dict[str, Any]:
    """The calibrated bounds of the exported model on a calibration dataset (module docstring).

    Parameters
    ----------
    model_dir, data
        A checkpoint folder and a dataset it was not trained on.
    eps, delta
        Every bound is the ``k``-th largest of its ``n`` samples, ``k`` for
        ``(eps, delta / (2 steps))``: jointly, all ``2 steps`` bounds hold with confidence
        ``1 - delta`` (union bound).
    stride
        Every ``stride``-th sample starts a rollout; ``None``: :data:`STRIDE`, or less where
        the set is too small for it.
    data_command
        The command that regenerated ``data`` (recorded as it is).
    steps
        ``M``: the open-loop steps calibrated (the tube uses the certified propagation beyond).
    coverage
        The least share of the model's data region the data must span per variable
        (:func:`check_calibration_data`; recorded).
    closed_loop
        Closed-loop datasets (:mod:`icndm_mpc.campaigns.loop_data`: the controllers' own
        transients), calibrated beside ``data``: each family then at ``delta / 2`` (``delta /
        (4 steps)`` per bound), and every ``b_m``, ``g_m`` the larger of the two
        (:data:`CLOSED_LOOP_RULE`); every ``loop_stride``-th sample of them starts a rollout.
    held_out
        Closed-loop datasets the calibration does not see: the exceedance of the bounds on
        every start of them, overall and per region (:func:`held_out_exceedance`; recorded).

    Returns
    -------
    dict
        ``value`` (``w = b_1``, A), ``m_step`` (``b_1..b_M``, A), ``sensitivity``
        (``g_1..g_M``), ``statistic = "calibrated"``, ``rule``, ``eps``, ``delta``,
        ``delta_each``, ``n_samples`` (``n``), ``rank`` (``k``), ``stride``, ``max``
        (one-step), ``rms`` (one-step), the data and weights hashes: what
        :func:`~icndm_mpc.control.tube.write_model_error_bound` stores.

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

    if stride is not None:
        check_int(stride, "stride", 1)  # before any work
    steps = check_int(steps, "steps", 1)
    _check_levels(eps, delta)
    _, info = load_checkpoint(model_dir)
    train = info.get("dataset_meta") or {}
    ds = load_dataset(data)
    if (ds.meta.get("system") == train.get("system") and "seed" in train
            and ds.meta.get("seed") == train.get("seed")):
        raise ConfigError(f"calibration data: expected data the model was not trained on, got "
                          f"{data} drawn with the training data's seed {train.get('seed')} "
                          f"(simulate it with another --seed)")
    check_calibration_data(info, ds, str(data), coverage)
    families = 2 if closed_loop else 1
    delta_each = float(delta) / (2 * steps * families)
    stride = _stride(stride, ds, steps, eps, delta_each)
    # the open-loop set covers the model's region; the closed-loop ones add what the loop
    # visits (i_d <= 0 only, e.g.), checked for all but coverage
    loops = [_loop_set(f, info, train) for f in closed_loop]
    held = [_loop_set(f, info, train) for f in held_out]
    _check_held_out(loops, held)
    torch_model = load_model(model_dir).double()
    pm = to_casadi(torch_model)
    F, FJ = pm.discrete(ds.ts), pm.jacobians(ds.ts)
    err, gain = _rollout_errors(F, FJ, ds, steps, stride)
    k = conformal_rank(err.shape[1], eps, delta_each)
    b = np.sort(err, axis=1)[:, ::-1][:, k - 1]
    g = np.sort(gain, axis=1)[:, ::-1][:, k - 1]
    extra: dict[str, Any] = {}
    from icndm_mpc.control.monitor import DRIFT_WINDOWS

    drift_samples = DRIFT_WINDOW * DRIFT_WINDOWS
    drift = drift_maximum(F, [ds, *(d for _, d in loops)], drift_samples)
    if loops:
        check_int(loop_stride, "loop_stride", 1)
        parts = [_rollout_errors(F, FJ, d, steps, loop_stride) for _, d in loops]
        e_cl = np.concatenate([e for e, _ in parts], axis=1)
        g_cl = np.concatenate([gg for _, gg in parts], axis=1)
        k_cl = conformal_rank(e_cl.shape[1], eps, delta_each)
        b_cl = np.sort(e_cl, axis=1)[:, ::-1][:, k_cl - 1]
        gb_cl = np.sort(g_cl, axis=1)[:, ::-1][:, k_cl - 1]
        extra["open_loop"] = {"m_step": [float(v) for v in b],
                              "sensitivity": [float(v) for v in g],
                              "n_samples": int(err.shape[1]), "rank": k,
                              "max": float(err[0].max())}
        extra["closed_loop"] = {
            "m_step": [float(v) for v in b_cl], "sensitivity": [float(v) for v in gb_cl],
            "n_samples": int(e_cl.shape[1]), "rank": k_cl, "stride": int(loop_stride),
            "max": float(e_cl[0].max()), "data": [str(f) for f in closed_loop],
            "data_with_meta_sha256": [dataset_sha256(f) for f in closed_loop],
            "controllers": [d.meta.get("generator", {}).get("controller") for _, d in loops],
            "data_commands": [loop_command(f, d.meta) for f, d in loops],
            "rule": CLOSED_LOOP_RULE}
        b, g = np.maximum(b, b_cl), np.maximum(g, gb_cl)
    if held:
        b_alone = np.array(extra["open_loop"]["m_step"]) if loops else None
        extra["held_out"] = held_out_exceedance(F, FJ, [d for _, d in held], b, eps, b_alone)
        extra["held_out"]["data"] = [str(f) for f in held_out]
        extra["held_out"]["data_commands"] = [loop_command(f, d.meta) for f, d in held]
        extra["held_out"]["data_with_meta_sha256"] = [dataset_sha256(f) for f in held_out]
    return {
        "value": float(b[0]), "m_step": [float(v) for v in b],
        "sensitivity": [float(v) for v in g], "statistic": "calibrated", "rule": RULE,
        "eps": float(eps), "delta": float(delta), "delta_each": delta_each,
        "n_samples": int(err.shape[1]), "rank": k, "stride": stride, "steps": steps,
        **({} if coverage == COVERAGE_MIN else {"coverage_min": float(coverage)}),
        # max: the largest one-step error of every set calibrated; rms: the open-loop set's
        # (the monitor's bias rule compares the mean residual with it)
        "max": float(max(err[0].max(), extra.get("closed_loop", {}).get("max", 0.0))),
        "rms": float(np.sqrt(np.mean(err[0] ** 2))),
        # the drift rule's level: its statistic's largest norm on every set calibrated
        "drift_max": drift, "drift_samples": drift_samples,
        "norm": ("Euclidean open-loop error |x_{s+m} - F^m(x_s, u_s..u_{s+m-1})| in A, m = "
                 "1..steps (value: m = 1), exported model (float64); sensitivity: the largest "
                 "singular value of dF^m/dx_s"),
        "data": str(data), "data_with_meta_sha256": dataset_sha256(data),
        "data_command": data_command, "data_seed": ds.meta.get("seed"),
        "weights_sha256": torch_model.weights_sha256(), "ts": float(ds.ts),
        **extra,
        "command": (f"python -m icndm_mpc.control.calibration {model_dir} {data} --eps {eps:g} "
                    f"--delta {delta:g} --stride {stride} --steps {steps} --write"
                    + (f" --data-command '{data_command}'" if data_command else "")
                    + (f" --closed-loop {','.join(map(str, closed_loop))} --loop-stride "
                       f"{loop_stride}" if closed_loop else "")
                    + (f" --held-out {','.join(map(str, held_out))}" if held_out else "")),
    }


def loop_command(path: str | Path, meta: dict[str, Any]) -> str:
    """The command that regenerates a closed-loop dataset, from its metadata."""
    g = meta.get("generator") or {}
    return (f"python -m icndm_mpc.campaigns.loop_data --model {g.get('model')} --controller "
            f"{g.get('controller')} --runs {g.get('runs')} --steps {g.get('steps')} --seed "
            f"{meta.get('seed')}" + (f" --motor {g['motor']}" if g.get("motor") else "")
            + f" --out {path}")


def _check_held_out(loops: Sequence[tuple[Path, Any]], held: Sequence[tuple[Path, Any]]) -> None:
    """Refuse a held-out set that the calibration saw: the same file, or the same controller
    and seed (the same runs)."""
    def key(d: Any) -> tuple[Any, Any]:
        return (d.meta.get("generator", {}).get("controller"), d.meta.get("seed"))

    seen = {p.resolve(): key(d) for p, d in loops}
    for p, d in held:
        if p.resolve() in seen or key(d) in seen.values():
            raise ConfigError(f"held-out data {p}: expected runs the calibration does not see, "
                              f"got the controller and seed {key(d)} of a --closed-loop set")


def _loop_set(path: str | Path, info: dict[str, Any], train: dict[str, Any]
              ) -> tuple[Path, Any]:
    """A closed-loop dataset, checked as the open-loop one but for its coverage (not the
    training seed's)."""
    from icndm_mpc.data import load_dataset

    ds = load_dataset(path)
    gen = ds.meta.get("generator") or {}
    if gen.get("kind") != LOOP_KIND:
        raise ConfigError(f"closed-loop data {path}: expected a dataset of "
                          f"icndm_mpc.campaigns.loop_data, got generator {gen.get('kind')!r}")
    if "seed" in train and ds.meta.get("seed") == train.get("seed"):
        raise ConfigError(f"closed-loop data {path}: expected another seed than the training "
                          f"data's {train.get('seed')}")
    check_calibration_data(info, ds, str(path), 0.0)
    return Path(path), ds


def held_out_exceedance(F: Any, FJ: Any, sets: Sequence[Any], b: np.ndarray,
                        eps: float, b_open: np.ndarray | None = None) -> dict[str, Any]:
    """The share of starts (every sample of ``sets``) whose ``m``-step error exceeds ``b_m``,
    in units of ``eps``, for ``b_1``, ``b_2`` and ``b_M``: overall and per region of the start
    (:data:`REGIONS`: its speed as a share of the motor's top speed ``n_max``, its current as a
    share of ``i_max``, both from each set's metadata); with ``b_open`` (the open-loop
    family's bounds alone) also theirs overall, what the closed-loop data change."""
    steps = len(b)
    errs, feats = [], []
    for d in sets:
        e, _ = _rollout_errors(F, FJ, d, steps, 1)
        starts = np.arange(0, d.u.shape[1] - steps + 1)
        x0 = d.x[:, starts].reshape(-1, d.n_states)
        w0 = np.abs(d.u[:, starts, -1].reshape(-1))
        p = d.meta.get("params") or {}
        i_max = float(p.get("i_max", np.linalg.norm(d.x, axis=-1).max()))
        w_max = float(p["n_max"]) * float(p["p"]) * 2 * np.pi / 60 if "n_max" in p else w0.max()
        errs.append(e)
        feats.append(np.column_stack([w0 / w_max, np.linalg.norm(x0, axis=1) / i_max]))
    e, f = np.concatenate(errs, axis=1), np.concatenate(feats)
    ms = sorted({0, 1, steps - 1})

    def share(sel: np.ndarray) -> dict[str, float]:
        return {f"b_{m + 1}": float(np.mean(e[m, sel] > b[m]) / eps) for m in ms}

    def count(sel: np.ndarray) -> dict[str, int]:
        return {f"b_{m + 1}": int(np.count_nonzero(e[m, sel] > b[m])) for m in ms}

    # counts beside the shares: in a region of 1,500 starts one exceedance is 0.67 eps, and
    # neighbouring starts of a run are correlated
    regions = []
    for (w_lo, w_hi), (i_lo, i_hi) in REGIONS:
        sel = (f[:, 0] >= w_lo) & (f[:, 0] < w_hi) & (f[:, 1] >= i_lo) & (f[:, 1] < i_hi)
        if sel.any():
            regions.append({"speed_share": [w_lo, w_hi], "current_share": [i_lo, i_hi],
                            "starts": int(sel.sum()), "exceedance_eps": share(sel),
                            "exceeded": count(sel)})
    every = np.ones(e.shape[1], bool)
    out = {"starts": int(e.shape[1]), "exceedance_eps": share(every), "exceeded": count(every),
           "regions": regions, "goal_eps": HELD_OUT_GOAL}
    if b_open is not None:
        out["exceedance_eps_open_loop_bound"] = {f"b_{m + 1}": float(np.mean(e[m] > b_open[m])
                                                                      / eps) for m in ms}
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The arguments of ``icndm-mpc calibrate`` (and of ``python -m`` this module)."""
    p.add_argument("model_dir", help="model folder (checkpoint with card.json)")
    p.add_argument("data", help="calibration dataset (.npz) the model was not trained on")
    p.add_argument("--eps", type=float, default=1e-3, help="quantile level 1 - eps")
    p.add_argument("--delta", type=float, default=1e-2, help="confidence 1 - delta")
    p.add_argument("--stride", type=int, default=None, help=f"every stride-th sample enters "
                   f"(default {STRIDE}, or less where the set is too small for it)")
    p.add_argument("--steps", type=int, default=STEPS,
                   help=f"open-loop steps M calibrated (1..{MAX_STEPS})")
    p.add_argument("--data-command", default="", help="the command that regenerated DATA")
    p.add_argument("--closed-loop", default="", help="closed-loop datasets (comma-"
                   "separated; python -m icndm_mpc.campaigns.loop_data) calibrated beside DATA")
    p.add_argument("--loop-stride", type=int, default=LOOP_STRIDE,
                   help=f"every n-th closed-loop sample starts a rollout (default {LOOP_STRIDE})")
    p.add_argument("--held-out", default="", help="closed-loop datasets (comma-separated) the "
                   "calibration does not see: the bound's exceedance on them is recorded")
    p.add_argument("--key", default="model_error_bound",
                   help="card key to write (default model_error_bound, the one the tube uses)")
    p.add_argument("--write", action="store_true", help="store it as the card's bound")
    p.add_argument("--force", action="store_true", help=f"with --write: accept a bound more "
                   f"than {SHRINK_MAX:g}x below the card's")


#: The most open-loop steps calibrated (the tube's horizon plus the delay, with room).
MAX_STEPS = 200


def run(args: argparse.Namespace) -> int:
    """Calibrate (and with ``--write`` store) the bound of ``args``; returns the exit code."""
    from icndm_mpc._core.io import check_writable
    from icndm_mpc._core.validate import check_size
    from icndm_mpc.control.tube import write_model_error_bound

    check_size(args.steps, "--steps", 1, MAX_STEPS)
    if args.write:  # a read-only or full model folder refused before the calibration's work
        check_writable(Path(args.model_dir) / "card.json")
    def files(text: str) -> list[str]:
        return [f.strip() for f in text.split(",") if f.strip()]

    rec = calibrate_model_error(args.model_dir, args.data, args.eps, args.delta, args.stride,
                                args.data_command, args.steps,
                                closed_loop=files(args.closed_loop),
                                held_out=files(args.held_out), loop_stride=args.loop_stride)
    if args.key != "model_error_bound":
        rec["command"] += f" --key {args.key}"
    elif args.write:
        check_shrink(args.model_dir, rec, args.force)
    print(json.dumps(rec, indent=2))
    if args.write:
        print(f"wrote {write_model_error_bound(args.model_dir, rec, args.key)}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m icndm_mpc.control.calibration MODEL_DIR DATA.npz [--write]`` (the same as
    ``icndm-mpc calibrate``): errors in one line, exit 2."""
    from icndm_mpc._core.errors import OneLineParser, run_reporting

    prog = "python -m icndm_mpc.control.calibration"
    p = OneLineParser(prog=prog, description=__doc__.split("\n")[0])
    add_arguments(p)
    return run_reporting(prog, run, p.parse_args(argv))


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
