"""Constraint tightening of the current limit: a calibrated error bound, kept finite by the
certified contraction (issue #13 item 3, issue #24).

Stage ``k`` of the horizon (``X_k``, ``k = 1..N``) lies ``m = k + delay`` open-loop steps after
the measurement (``delay = 1`` with delay compensation: ``x0`` is itself a one-step
prediction), and its current limit becomes ``i_max - c_m``. The tube ``c_m`` bounds
``|x_m - xhat_m|``, the true state against the prediction from the measured state under the
same inputs, as the sum of a model-error and a measurement-noise term:

    c_m = min(b_m, kappa w sum_{j<m} rho^j) + min(g_m, kappa rho^m) nu

* ``kappa w sum_{j<m} rho^j`` is the *certified propagation* of the one-step bound ``w``:
  with ``x_{j+1} = F(x_j, u_j) + e_j``, ``|e_j| <= w`` and ``F`` contracting in the metric at
  ``rho = exp(-r ts / 2)`` per sample, the metric distance grows by at most ``sqrt(a2) w`` per
  step and shrinks by ``rho``. ``r`` (``pair_test.rate_checked``, 1/s) and ``kappa =
  sqrt(a2 / a1)`` in physical units (``certificate.iss.condition``) are certified; ``w`` is
  not. At ``rho = 0.9986`` per sample and ``kappa = 5.3`` (the shipped ICNDM) this hardly
  contracts over the horizon and ``kappa`` multiplies every term: ``c_2 = 10.6 w``.
* ``b_m`` is the *calibrated* ``m``-step open-loop error and ``g_m`` the calibrated gain
  ``||dF^m/dx||`` (:mod:`icndm_mpc.control.calibration`: order statistics on a calibration
  set that is not the training data; ``w = b_1``; all ``2 M`` bounds jointly with confidence
  ``1 - delta``, a union bound over the ``m``'s); ``kappa rho^m`` is the certified gain of an
  initial-state error; ``nu`` bounds the measurement error (``measurement_noise``).
* Both terms of each ``min`` bound the same ``(1 - eps)`` quantile (the calibrated one with
  the rule's nominal confidence, for data drawn like the calibration set: its samples are
  correlated, :mod:`icndm_mpc.control.calibration`; the certified one wherever ``w`` does; the
  noise term to first order, ``g_m`` being a Jacobian's norm), so their minimum does. Beyond
  the calibrated ``M`` steps (``m > M``: a longer horizon) the propagation alone is used: the
  certificate is what keeps the bound finite there. The bounds are per sample of the
  calibration's ``ts``: another sample time is refused.

The adaptive tube (the runtime monitor's ``w_k = max(w, m_k)``, ``w_scale = w_k / w``) scales
the model-error term (both bounds of its ``min``) by ``w_scale``; the noise term stays.

The bound assumes the measurement error is within ``nu`` and that the disturbance estimate
does not add error (``w`` and ``b_m`` are the model's error without it); it holds where the
calibration does (the data's envelope; the monitor, :mod:`icndm_mpc.control.monitor`, watches
it), which the certificate does not prove; a model without a passing certificate gets no tube
(:class:`~icndm_mpc._core.errors.ConfigError`). A card without ``m_step`` (an older bound,
e.g. ``statistic = "max"``: the largest one-step error on the test split,
:func:`measure_model_error`) gets the propagation alone, ``c_m = kappa (w sum_{j<m} rho^j + nu
rho^m)``.

Why the propagated tube of the test split's maximum (``w = 1.47 A``) gave a 15.6 A shortfall on
the limit: in steady state every stage of the plan rides its own limit (measured in the Python
RTI at 1500 rpm: ``|X_k|`` = 384.5, 376.7, ..., 314.8 A against limits 384.4, 376.6, ...,
314.8 A; the plan ramps the current down along the horizon), and only stage 1 is ever applied:
the plant's current is ``i_max - c_2 = i_max - kappa w (1 + rho)``, the shortfall is ``c_2``,
and ``kappa`` makes it ``10.6 w``. With the calibrated ``b_2 = 4.42 A`` it is 4.42 A (the
open-loop excitation's alone, ``b_2 = 2.29 A``, which steps along the limit exceed).

Command lines (``--write`` stores the record in the card; ``--key`` under another key)::

    icndm-mpc simulate pmsm --trajectories 96 --steps 4000 --seed 1 --inverter ideal \
        --reach earlier --out out/pmsm_cal.npz
    python -m icndm_mpc.control.calibration models/pmsm_icndm out/pmsm_cal.npz --write
    icndm-mpc simulate pmsm --trajectories 24 --steps 4000 --seed 0 --inverter ideal \
        --reach earlier --out out/pmsm.npz
    python -m icndm_mpc.control.tube models/pmsm_icndm out/pmsm.npz --write \
        --key model_error_bound_test_max
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from icndm_mpc._core.errors import ConfigError, ModelFileError
from icndm_mpc._core.io import write_json

__all__ = ["CurrentTube", "current_tube", "sensor_margin", "measure_model_error",
           "write_model_error_bound",
           "attach_card", "check_card_binding", "record_digest", "CARD_KEY", "main"]

#: The key of the model card that holds the model-error bound.
CARD_KEY = "model_error_bound"


@dataclass(frozen=True)
class CurrentTube:
    """Tightened current limits along the horizon.

    Attributes
    ----------
    w
        Model-error bound (A per sample).
    condition
        ``kappa = sqrt(a2 / a1)`` in physical units.
    rate
        Certified rate ``r`` (1/s); the distance decays as ``e^(-r t / 2)``.
    margins
        ``c`` per stage ``k = 1..N`` (A), shape (N,).
    limits
        ``i_max - c`` (A), shape (N,).
    scaled_sq
        ``(limits / i_max)^2``: the scaled bound of the current rows, shape (N,).
    propagated
        The certified propagation of ``w`` alone per stage (A), shape (N,).
    calibrated
        Per stage: whether the calibrated ``m``-step bound was the smaller, shape (N,).
    model_margin, noise_margin
        The margins' two parts per stage (A, shape (N,)): the model-error term at scale 1
        and the measurement-noise and sensor terms, ``margins = w_scale model_margin +
        noise_margin``.
    """

    w: float
    condition: float
    rate: float
    margins: np.ndarray
    limits: np.ndarray
    scaled_sq: np.ndarray
    propagated: np.ndarray | None = None
    calibrated: np.ndarray | None = None
    model_margin: np.ndarray | None = None
    noise_margin: np.ndarray | None = None

    def scale_cap(self, i_max: float) -> float:
        """The largest adaptive scale: the one that keeps 10 % of the last stage's noise-only
        limit, ``max(1, 0.9 (i_max - c0_N) / cw_N)`` (``inf`` without a model-error term)."""
        cw, c0 = float(self.model_margin[-1]), float(self.noise_margin[-1])
        return math.inf if cw <= 0.0 else max(1.0, 0.9 * (float(i_max) - c0) / cw)


def _certificate_terms(card: Mapping[str, Any] | None) -> tuple[float, float, float]:
    """``(w, kappa, r)`` of a card, or a ConfigError naming what is missing."""
    if not isinstance(card, Mapping):
        raise ConfigError(f"current_tightening: expected a model card (mapping), got "
                          f"{type(card).__name__}")
    cert = card.get("certificate")
    if not isinstance(cert, Mapping):
        raise ConfigError("current_tightening: expected a model card with a 'certificate', got "
                          f"keys {sorted(card)} (attach it with "
                          "icndm_mpc.control.tube.attach_card)")
    pair = cert.get("pair_test") or {}
    if not (cert.get("passed") and pair.get("passed")):
        raise ConfigError(
            "current_tightening: expected a model whose contraction certificate passes, got "
            f"passed={cert.get('passed')!r}, pair_test.passed={pair.get('passed')!r} "
            f"({pair.get('reason') or 'no reason recorded'}): no tube"
        )
    bound = card.get(CARD_KEY)
    if not isinstance(bound, Mapping) or not isinstance(bound.get("value"), int | float):
        raise ConfigError(f"current_tightening: expected the card's {CARD_KEY!r} with a numeric "
                          "'value' (python -m icndm_mpc.control.tube MODEL DATA --write), "
                          f"got {bound!r}")
    kappa = (cert.get("iss") or {}).get("condition")
    rate = pair.get("rate_checked", cert.get("max_rate"))
    if not isinstance(kappa, int | float) or not isinstance(rate, int | float):
        raise ConfigError("current_tightening: expected certificate.iss.condition and "
                          f"pair_test.rate_checked, got {kappa!r}, {rate!r}")
    w = float(bound["value"])
    if not (math.isfinite(w) and w >= 0 and math.isfinite(kappa) and kappa >= 1
            and math.isfinite(rate) and rate > 0):
        raise ConfigError(f"current_tightening: expected w >= 0, condition >= 1, rate > 0, got "
                          f"w={w!r}, condition={kappa!r}, rate={rate!r}")
    return w, float(kappa), float(rate)


def check_card_binding(card: Mapping[str, Any] | None, model: Any, require: bool = True) -> None:
    """Refuse a card whose certificate or model-error bound was computed on other weights.

    ``model``'s weights are its card's ``weights_sha256`` (recorded when a torch model is
    exported, :func:`~icndm_mpc.export.to_casadi`); the card's ``certificate`` and
    ``model_error_bound`` each name the weights they were computed on. A card without
    a certificate is left to :func:`current_tube` to refuse. ``require``: a hash that is not
    recorded is refused too (where the card's claims are used: the tightening); without it
    only two recorded hashes that differ are (a card copied onto other weights).

    The numbers of ``model_error_bound`` are bound by its ``record_sha256``
    (:func:`record_digest`): a record that does not match it is refused (with ``require``, one
    without it too).

    Raises
    ------
    ConfigError
        Naming both hashes, when they differ, or (``require``) when either side records none;
        on a model-error record edited after it was written.
    """
    if not isinstance(card, Mapping) or not isinstance(card.get("certificate"), Mapping):
        return
    bound = card.get(CARD_KEY)
    if isinstance(bound, Mapping) and (require or "record_sha256" in bound):
        stored = bound.get("record_sha256")
        if stored != record_digest(bound):
            raise ConfigError(
                f"model card: expected its {CARD_KEY} to match its record_sha256, got "
                f"{'none recorded' if stored is None else 'a record edited after it was written'}"
                f" (value = {bound.get('value')!r}); recompute it with its command: "
                f"{bound.get('command', 'icndm-mpc calibrate MODEL DATA --write')}")
    own = getattr(model, "card", None)
    actual = own.get("weights_sha256") if isinstance(own, Mapping) else None
    for key, part in (("certificate", card.get("certificate")), (CARD_KEY, card.get(CARD_KEY))):
        if not isinstance(part, Mapping):
            continue
        claimed = part.get("weights_sha256")
        if not require and not (actual and claimed):
            continue
        if not actual or not claimed or claimed != actual:
            raise ConfigError(
                f"model card: expected its {key} computed on this model's weights, got "
                f"{key}.weights_sha256 = {claimed or 'none recorded'} for a model with "
                f"weights_sha256 = {actual or 'none recorded'} (recompute it: icndm-mpc "
                f"certify MODEL --json, python -m icndm_mpc.control.tube MODEL DATA --write)")


def _calibrated(bound: Mapping[str, Any], key: str) -> np.ndarray:
    """The card's per-step list ``key`` (``m = 1..M``; empty when it has none)."""
    vals = bound.get(key)
    if vals is None:
        return np.empty(0)
    arr = np.asarray(vals, dtype=float) if isinstance(vals, list) else np.array([np.nan])
    if arr.ndim != 1 or not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise ConfigError(f"current_tightening: expected {CARD_KEY}.{key} as a list of finite "
                          f"values >= 0 (m = 1..M), got {vals!r}")
    return arr


def sensor_margin(settings: Any, i_max: float) -> float:
    """The tube's sensor term (A): ``current_gain_tolerance i_max + current_offset_tolerance``.

    A sensor of gain ``g >= 1 - tol`` and offset within ``+- off`` keeps ``|i| <= (|y| + off)
    / g``: holding the measured current ``tol i_max + off`` inside the limit holds the true one
    inside it to first order in ``tol``. Every stage gets it (each constrains the prediction
    from the measured current).
    """
    return (float(getattr(settings, "current_gain_tolerance", 0.0)) * float(i_max)
            + float(getattr(settings, "current_offset_tolerance", 0.0)))


def current_tube(card: Mapping[str, Any] | None, horizon: int, ts: float, i_max: float,
                 delay_compensation: bool, noise: float = 0.0,
                 w_scale: float = 1.0, sensor: float = 0.0) -> CurrentTube:
    """The tightened limits ``i_max - c_{k + delay}``, ``k = 1..N`` (module docstring).

    ``noise``: the bound ``nu`` (A) of the measurement error; ``w_scale``: the model-error
    term times this (``>= 1``: the runtime monitor's adaptive tightening); ``sensor``: the
    sensor term added to every margin (A, :func:`sensor_margin`).

    Raises
    ------
    ConfigError
        When the card has no passing certificate or no model-error bound, or when the tube
        reaches the limit within the horizon (nothing left to track in).
    """
    w, kappa, rate = _certificate_terms(card)
    if not (isinstance(horizon, int | np.integer) and not isinstance(horizon, bool)
            and horizon >= 1):
        raise ConfigError(f"current_tightening: expected a horizon >= 1, got {horizon!r}")
    for name, v in (("ts", ts), ("i_max", i_max)):
        if not (isinstance(v, int | float | np.floating) and math.isfinite(v) and v > 0):
            raise ConfigError(f"current_tightening: expected a finite {name} > 0, got {v!r}")
    cal_ts = card[CARD_KEY].get("ts")  # type: ignore[index]
    if isinstance(cal_ts, int | float) and not math.isclose(float(cal_ts), float(ts),
                                                            rel_tol=1e-9):
        # the bounds are per sample of the calibration's sample time
        raise ConfigError(f"current_tightening: expected the sample time the card's "
                          f"{CARD_KEY} was measured at, ts = {cal_ts!r} s, got ts = {ts!r} s "
                          "(recompute the bound at this sample time)")
    nu = float(noise)
    if not (math.isfinite(nu) and nu >= 0 and math.isfinite(w_scale) and w_scale >= 1
            and math.isfinite(sensor) and sensor >= 0):
        raise ConfigError(f"current_tightening: expected noise >= 0, w_scale >= 1 and a "
                          f"sensor margin >= 0, got {noise!r}, {w_scale!r}, {sensor!r}")
    bound = card[CARD_KEY]  # type: ignore[index]
    b_cal, g_cal = _calibrated(bound, "m_step"), _calibrated(bound, "sensitivity")
    rho = math.exp(-0.5 * rate * ts)
    steps = np.arange(1, horizon + 1) + (1 if delay_compensation else 0)
    geometric = (1.0 - rho**steps) / (1.0 - rho)  # sum_{j<m} rho^j
    propagated = kappa * w * geometric
    model = propagated.copy()
    cal = steps <= b_cal.size
    model[cal] = np.minimum(propagated[cal], b_cal[steps[cal] - 1])
    gain = kappa * rho**steps
    has_g = steps <= g_cal.size
    gain[has_g] = np.minimum(gain[has_g], g_cal[steps[has_g] - 1])
    noise_margin = nu * gain + float(sensor)  # the parts the adaptive scale leaves alone
    margins = w_scale * model + noise_margin
    limits = i_max - margins
    if limits[-1] <= 0:
        raise ConfigError(
            f"current_tightening: expected a tube inside the limit i_max = {i_max} A over the "
            f"horizon, got c_N = {margins[-1]:.4g} A (w = {w * w_scale:.4g} A, condition = "
            f"{kappa:.4g})")
    return CurrentTube(w * w_scale, kappa, rate, margins, limits, (limits / i_max) ** 2,
                       w_scale * propagated, model < propagated, model, noise_margin)


def measure_model_error(model_dir: str | Path, data: str | Path, split_name: str = "test",
                        quantile: float = 0.999, data_command: str = "") -> dict[str, Any]:
    """One-step prediction errors of the exported model on a part of its training split.

    Parameters
    ----------
    model_dir
        A checkpoint folder (its ``model.json`` records the split seed).
    data
        The training dataset (``.npz``), split as in training.
    split_name
        ``"train"``, ``"val"`` or ``"test"``.
    quantile
        A reported high quantile (the bound itself is the maximum).
    data_command
        The command that regenerates ``data`` (recorded as it is).

    Returns
    -------
    dict
        ``value`` (the maximum, A), ``statistic``, ``quantile``/``quantile_value``, ``rms``,
        ``n_samples``, ``data`` (with its sha256, that of the arrays and the metadata
        ``data_with_meta_sha256``, and ``data_command``), ``weights_sha256`` (the weights the
        bound was measured on), ``split``,
        ``split_seed``, ``trajectories``, ``ts``, ``norm``,
        ``command``: what :func:`write_model_error_bound` stores.
    """
    from icndm_mpc.data import load_dataset, split
    from icndm_mpc.data.files import dataset_sha256
    from icndm_mpc.export import to_casadi
    from icndm_mpc.training import load_model
    from icndm_mpc.training.checkpoint import load_checkpoint

    _, info = load_checkpoint(model_dir)
    meta = info.get("dataset_meta") or {}
    if isinstance(meta, str):  # older records hold the repr
        raise ModelFileError(f"{model_dir}: expected dataset_meta as a mapping, got a string")
    seed = int(meta.get("split_seed", 0))
    parts = dict(zip(("train", "val", "test"), split(load_dataset(data), seed=seed), strict=True))
    if split_name not in parts:
        raise ConfigError(f"split: expected one of {sorted(parts)}, got {split_name!r}")
    ds = parts[split_name]
    torch_model = load_model(model_dir).double()
    pm = to_casadi(torch_model)
    F = pm.discrete(ds.ts)
    n, m = ds.n_states, ds.n_inputs
    x = ds.x[:, :-1].reshape(-1, n)
    u = ds.u.reshape(-1, m)
    pred = np.asarray(F.map(x.shape[0])(x.T, u.T)).T
    err = np.linalg.norm(ds.x[:, 1:].reshape(-1, n) - pred, axis=1)
    return {
        "value": float(err.max()),
        "statistic": "max",
        "quantile": quantile,
        "quantile_value": float(np.quantile(err, quantile)),
        "rms": float(np.sqrt(np.mean(err**2))),
        "n_samples": int(err.size),
        "norm": "Euclidean one-step error |x_{k+1} - F(x_k, u_k)| in A, exported model (float64)",
        "data": str(data),
        "data_sha256": hashlib.sha256(Path(data).read_bytes()).hexdigest(),
        "data_with_meta_sha256": dataset_sha256(data),
        "weights_sha256": torch_model.weights_sha256(),
        "data_command": data_command,
        "split": split_name,
        "split_seed": seed,
        "trajectories": list(ds.meta.get("trajectories", [])),
        "ts": float(ds.ts),
        "command": (f"python -m icndm_mpc.control.tube {model_dir} {data} --split {split_name} "
                    "--write"
                    + (f" --data-command '{data_command}'" if data_command else "")),
    }


def record_digest(record: Mapping[str, Any]) -> str:
    """SHA-256 of a card's record (its canonical strict JSON, ``record_sha256`` left out): the
    hash that binds its numbers, so that an edited bound is refused
    (:func:`check_card_binding`)."""
    import hashlib

    from icndm_mpc._core.io import dumps_json

    body = {k: v for k, v in record.items() if k != "record_sha256"}
    return hashlib.sha256(dumps_json(body, indent=None, sort_keys=True).encode()).hexdigest()


def write_model_error_bound(model_dir: str | Path, record: Mapping[str, Any],
                            key: str = CARD_KEY) -> Path:
    """Add (or replace) ``key`` (default ``model_error_bound``, the one the tube uses) in
    ``model_dir/card.json``, with its :func:`record_digest` as ``record_sha256``; nothing else
    changes."""
    from icndm_mpc._core.resources import resolve

    path = resolve(model_dir) / "card.json"  # models/NAME: the shipped one
    card = json.loads(path.read_text())
    rec = {k: v for k, v in record.items() if k != "record_sha256"}
    card[key] = {**rec, "record_sha256": record_digest(rec)}
    write_json(path, card)
    return path


def attach_card(model: Any, model_dir: str | Path) -> Any:
    """Copy ``certificate`` and ``model_error_bound`` of ``model_dir/card.json`` onto an
    exported model's card (``PredictionModel.update_card``), for ``current_tightening``, and
    the training data's box as ``data_region`` (the model monitor's and the reports'
    data-covered region: ``model.json``'s ``domain`` without the training margin,
    :func:`icndm_mpc.data.coverage.data_region`, as certify and evaluate report it), and
    whether the training data's commands acted through an inverter's dead time as
    ``data_inverter`` (:func:`~icndm_mpc.plants.pmsm.inverter.data_inverter`), and that
    inverter with the data's sample time as ``data_inverter_record``
    (:func:`~icndm_mpc.plants.pmsm.inverter.recorded_inverter`; read by
    :func:`~icndm_mpc.control.torque.model_flux_map`)."""
    from icndm_mpc.data.coverage import data_region
    from icndm_mpc.plants.pmsm.inverter import data_inverter, recorded_inverter

    card = json.loads((Path(model_dir) / "card.json").read_text())
    model.update_card(**{k: card[k] for k in ("certificate", CARD_KEY) if k in card})
    info_file = Path(model_dir) / "model.json"
    if info_file.is_file():  # the training data's box: where the calibration says anything
        info = json.loads(info_file.read_text())
        if isinstance(info.get("domain"), Mapping):
            rng = list(data_region(info).values())
            n = len(info["domain"]["x_low"])
            model.update_card(data_region={
                "x_low": [r[0] for r in rng[:n]], "x_high": [r[1] for r in rng[:n]],
                "u_low": [r[0] for r in rng[n:]], "u_high": [r[1] for r in rng[n:]]})
        model.update_card(data_inverter=data_inverter(info.get("dataset_meta")))
        inv = recorded_inverter(info.get("dataset_meta"))
        if inv is not None and isinstance(info.get("ts"), int | float):
            # what the commands acted through, for reading the model's steady states as
            # terminal voltages (control.torque.model_flux_map)
            model.update_card(data_inverter_record={**inv.to_dict(), "ts": float(info["ts"])})
    return model


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m icndm_mpc.control.tube MODEL_DIR DATA.npz [--split test] [--write]``."""
    p = argparse.ArgumentParser(prog="python -m icndm_mpc.control.tube", description=__doc__.split(
        "\n")[0])
    p.add_argument("model_dir")
    p.add_argument("data")
    p.add_argument("--split", default="test", choices=("train", "val", "test"))
    p.add_argument("--data-command", default="", help="the command that regenerated DATA")
    p.add_argument("--write", action="store_true", help="store the result in card.json")
    p.add_argument("--key", default=CARD_KEY, help=f"the card's key (default {CARD_KEY}, the "
                   "one the tube uses)")
    args = p.parse_args(argv)
    rec = measure_model_error(args.model_dir, args.data, args.split,
                              data_command=args.data_command)
    if args.key != CARD_KEY:
        rec["command"] += f" --key {args.key}"
    print(json.dumps({k: v for k, v in rec.items() if k != "trajectories"}, indent=2))
    if args.write:
        print(f"wrote {write_model_error_bound(args.model_dir, rec, args.key)}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
