"""The runtime model monitor: is the model still inside its calibrated envelope?

The tube (:mod:`icndm_mpc.control.tube`) holds while the one-step error stays within the
card's calibrated bound ``w``. Each sample the MPC's screen already predicts the measurement,
``p_k = F(x_{k-1}, u_{k-1}, w_{k-1})`` (no disturbance estimate); the monitor takes the residual
``r_k = |y_k - p_k|`` and compares it with ``w + 2 nu`` (``nu`` the measurement-noise bound:
the noise of ``y_k`` and of the state ``p_k`` starts from). The rules:

* *exceedance*: ``s_k = (1 - a) s_{k-1} + a [r_k > w + 2 nu]``, ``a = 1 / window``, an
  exponentially weighted share of the recent samples above the bound; calibrated at
  ``(1 - eps)``, it is about ``eps`` in the envelope;
* *bias*: ``b_k = (1 - a) b_{k-1} + a r_k``, the recent mean residual, against
  ``BIAS_FACTOR`` times the card's calibration RMS plus ``2 nu``: a drift that the bound ``w``
  still covers (a -20 % flux and resistance drift gives 1.0 A at 1500 rpm on the limit, within
  the shipped calibrated ``w = 2.16 A``) is a model that moved from its calibration all the same
  (where the model's unpredictable error is small against its RMS: the shipped model's residual
  carries the inverter's sixth harmonic, which this mean of ``|r_k|`` does not average out);
* *drift*: ``d_k = (1 - a_d) d_{k-1} + a_d (y_k - p_k)``, the mean of the *signed* residual over
  ``DRIFT_WINDOWS`` windows (``a_d = a / DRIFT_WINDOWS``), against the drift level plus ``4 a_d
  nu``. The level is ``DRIFT_MARGIN`` times the largest ``|d_k|`` on the calibration data (the
  card's ``drift_max``, :func:`~icndm_mpc.control.calibration.drift_maximum`; ``BIAS_FACTOR``
  times the calibration RMS for a card without it): an error the model cannot predict but that
  averages to zero (an inverter's sixth harmonic of the rotor angle, which a dq model does not
  see) inflates the RMS, not ``d_k``. Declared zero-mean noise averages out of it where it
  inflates ``b_k`` (whose threshold carries ``2 nu``: with 2 A of noise declared a -20 % drift
  never reaches it): the residual's noise is ``n_k - A n_{k-1}`` (``A`` the model's Jacobian in
  the state, near the identity at 10 kHz), whose sample-to-sample difference ``n_k - n_{k-1}``
  averages to at most ``2 a_d nu`` (it telescopes), and the rest, ``(I - A) n_{k-1}``, averages
  down as ``sqrt(a_d)``; the second ``2 a_d nu`` is its allowance;
* *outside the envelope* while ``s_k > alarm`` (default 0.2 of the last ``window`` samples)
  or the bias or the drift rule fires: the controller reports ``"model outside its calibrated
  envelope"`` (``Action.info["model_monitor"]``);
* *adaptive tightening* (``adaptive_tightening``): the residual peak ``m_k = max(r_k - 2 nu,
  lam m_{k-1})``, ``lam = exp(-1 / (10 window))``, replaces ``w`` in the tube while it is above
  it and the model is outside its envelope: ``w_k = max(w, m_k)`` (the tube's margins scale
  with ``w_k / w``; where that would take the last stage's limit below 10 % of its
  noise-only value, the largest scale that keeps it, ``Action.info["tube_at_limit"]``); back
  inside its envelope the tube is ``w``'s again.

It also flags a state or speed outside the data-covered box of the card (``data_region``:
the training data's state and input box, model.json's ``domain``), where the calibration says
nothing.

The *reaction* (``monitor_reaction``) is what the controller does while the model is outside
its envelope:

* ``"none"`` (the default): it reports the verdict and changes nothing. A reaction trades
  torque for trust on a verdict whose false-alarm rate is calibrated only inside the envelope,
  and the monitor still flags a healthy encoder's quantised speed at low speed: derating or
  stopping by default would derate or stop healthy drives.
* ``"derate"``: the current limit is lowered by the current error the residual implies. A
  current sensor of gain ``g`` (``y = g i``) under a model ``F`` that is affine in the state
  (``F(x) = A x + b``) leaves the residual ``r_k = y_k - p_k = (g - 1) b`` and, with the secant
  ``v_k = ((1 + h) F(y_{k-1} / (1 + h)) - F(y_{k-1})) / h = b`` (``h`` = :data:`GAIN_STEP`, the
  same inputs), the estimate ``g_hat = 1 + E[r . v] / E[v . v]`` (averages over ``window``
  samples, the weighting of ``b_k``). Keeping ``|y| <= L`` keeps ``|i| <= L / g``: the limit
  drops by ``delta = (1 - g_hat) i_max`` (0 for a sensor that reads high), the largest
  ``delta`` since the flag is held, at most ``0.9`` of the last stage's limit (10 % is kept,
  as with the adaptive tube), until every rule's statistic is back below
  :data:`DERATE_RELEASE` of its threshold. The all-clear alone would not do: a derated
  current shrinks the residual a gain error leaves, so a fault that only just crosses a
  threshold would cross back at once and the limit would return with the fault (a drop-out
  ratio below 1, as a protection relay has).
* ``"safe"``: a defined stop: from the first flagged sample on, the current reference is zero
  and held there until :meth:`reset` (the all-clear does not release it: a drive stopped for an
  untrusted model or sensor restarts on the operator's reset, not on its own).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from icndm_mpc._core.errors import ConfigError

__all__ = ["ModelMonitor", "OUTSIDE", "BIAS_FACTOR", "DRIFT_MARGIN", "DRIFT_WINDOWS", "REACTIONS",
           "GAIN_STEP",
           "DERATE_KEEP", "DERATE_RELEASE"]

#: The bias rule's threshold, in units of the calibration RMS: the ICNDM trained behind an ideal
#: inverter had a closed-loop residual of 1.6 RMS at nominal parameters (median, 1500 rpm on the
#: limit) and 10.7 RMS at a -20 % drift of r_s and psi_p (against its test split's RMS 0.096 A).
BIAS_FACTOR = 5.0

#: The drift rule's level, in units of the drift statistic's largest norm on the calibration
#: data (module docstring): room above what the calibrated model did there.
DRIFT_MARGIN = 1.5

#: The drift rule's averaging, in monitor windows: long enough that declared noise averages
#: out of the signed residual (module docstring), short enough to flag a drift within tens of
#: milliseconds (500 samples at the default window of 50).
DRIFT_WINDOWS = 10

#: The message of a model outside its calibrated envelope.
OUTSIDE = "model outside its calibrated envelope"

#: What the controller does while the model is outside its envelope (module docstring); the
#: compiled step's ``monitor_reaction`` is the index.
REACTIONS = ("none", "derate", "safe")

#: The secant's relative step ``h`` of the sensor-gain estimate: the size of the gain errors
#: it is for, so that a model that is only nearly affine is sampled where they act.
GAIN_STEP = 0.05

#: Share of the last stage's limit that a derating keeps.
DERATE_KEEP = 0.1

#: A derating is released where every rule's statistic is below this share of its threshold
#: (module docstring); the compiled step's ``ICNDM_RTI_DERATE_RELEASE``.
DERATE_RELEASE = 0.5


@dataclass
class ModelMonitor:
    """The monitor's rules (module docstring) and state.

    Attributes
    ----------
    w
        The card's calibrated one-step bound (A).
    noise
        Measurement-noise bound ``nu`` (A).
    window
        Samples of the exceedance average (``a = 1 / window``).
    alarm
        Share of exceeding samples above which the model is outside its envelope.
    region
        ``(x_low, x_high, w_low, w_high)``: the data-covered state box and exogenous-input
        range, or ``None``.
    rms
        The calibration's one-step RMS (A; 0: no bias or drift rule).
    reaction
        What the controller does outside the envelope (:data:`REACTIONS`).
    drift_max
        The drift statistic's largest norm on the calibration data (A; 0: not calibrated, the
        drift level is then ``BIAS_FACTOR rms``; :meth:`from_card` takes the card's only where
        its ``drift_samples`` are this monitor's ``DRIFT_WINDOWS * window``).
    """

    w: float
    noise: float = 0.0
    window: int = 50
    alarm: float = 0.2
    region: tuple[np.ndarray, ...] | None = None
    rms: float = 0.0
    reaction: str = "none"
    drift_max: float = 0.0
    share: float = field(default=0.0, init=False)
    bias: float = field(default=0.0, init=False)
    drift: np.ndarray | None = field(default=None, init=False)
    peak: float = field(default=0.0, init=False)
    outside: bool = field(default=False, init=False)
    samples_outside: int = field(default=0, init=False)
    rv: float = field(default=0.0, init=False)
    vv: float = field(default=0.0, init=False)
    derating: float = field(default=0.0, init=False)
    stopped: bool = field(default=False, init=False)

    def __post_init__(self) -> None:
        if self.reaction not in REACTIONS:
            raise ConfigError(f"monitor_reaction: expected one of {REACTIONS}, got "
                              f"{self.reaction!r}")

    @classmethod
    def from_card(cls, card: Mapping[str, Any] | None, n_states: int, n_exogenous: int,
                  noise: float, window: int, alarm: float,
                  reaction: str = "none") -> ModelMonitor | None:
        """The monitor of a model card (``None`` without a numeric ``model_error_bound``)."""
        if not isinstance(card, Mapping):
            return None
        bound = card.get("model_error_bound")
        if not isinstance(bound, Mapping) or not isinstance(bound.get("value"), int | float):
            return None
        region = None
        reg = card.get("data_region")
        keys = ("x_low", "x_high", "u_low", "u_high")
        if isinstance(reg, Mapping) and all(k in reg for k in keys) and n_exogenous > 0:
            xl, xh, ul, uh = (np.asarray(reg[k], dtype=float) for k in keys)
            region = (xl[:n_states], xh[:n_states], ul[-n_exogenous:], uh[-n_exogenous:])
        def number(key: str) -> float:
            v = bound.get(key)
            return float(v) if isinstance(v, int | float) and math.isfinite(v) and v > 0 else 0.0

        # drift_max holds for the averaging it was calibrated at: another monitor window
        # averages over other samples (a shorter one reaches higher on the same data), so the
        # level falls back to the uncalibrated BIAS_FACTOR rms
        samples = bound.get("drift_samples")
        calibrated = (not isinstance(samples, int | float)
                      or int(samples) == DRIFT_WINDOWS * int(window))
        return cls(float(bound["value"]), float(noise), int(window), float(alarm), region,
                   number("rms"), reaction, number("drift_max") if calibrated else 0.0)

    def reset(self) -> None:
        """Forget the statistics."""
        self.share, self.peak, self.outside, self.samples_outside = 0.0, 0.0, False, 0
        self.bias = self.rv = self.vv = self.derating = 0.0
        self.drift = None
        self.stopped = False

    def drift_norm(self) -> float:
        """``|d_k|``: the norm of the drift rule's mean signed residual (A)."""
        return 0.0 if self.drift is None else float(np.sqrt(self.drift @ self.drift))

    def drift_level(self) -> float:
        """The drift rule's level without noise: ``DRIFT_MARGIN drift_max``, or
        ``BIAS_FACTOR rms`` where the card calibrated none (A)."""
        return DRIFT_MARGIN * self.drift_max if self.drift_max > 0 else BIAS_FACTOR * self.rms

    def bias_threshold(self) -> float:
        """The bias rule's threshold: ``BIAS_FACTOR rms + 2 nu`` (A)."""
        return BIAS_FACTOR * self.rms + 2 * self.noise

    def released(self) -> bool:
        """Every rule's statistic below :data:`DERATE_RELEASE` of its threshold: where a
        derating ends."""
        return self.share <= DERATE_RELEASE * self.alarm and (
            self.rms <= 0 or (self.bias <= DERATE_RELEASE * self.bias_threshold()
                              and self.drift_norm() <= DERATE_RELEASE * self.drift_threshold()))

    def drift_threshold(self) -> float:
        """The drift rule's threshold: the level plus ``4 a_d nu`` (A)."""
        return self.drift_level() + 4.0 * self.noise / (DRIFT_WINDOWS * self.window)

    def update(self, residual: np.ndarray | None, x: np.ndarray, w_exo: np.ndarray,
               gain_terms: tuple[float, float] | None = None) -> dict[str, Any]:
        """One sample: the residual vector ``y_k - p_k`` (``None``: no prediction, e.g. a
        flagged measurement; a number: its norm alone, which does not feed the drift rule), the
        state and exogenous inputs used and, for ``"derate"``, ``(r . v, v . v)`` of the
        sensor-gain estimate (``None``: not computed); returns the diagnostics of
        ``Action.info``."""
        a = 1.0 / self.window
        vec = None if residual is None else np.asarray(residual, dtype=float)
        if vec is not None and vec.ndim == 0:
            residual, vec = float(vec), None
        elif vec is not None:
            residual = math.sqrt(float(vec @ vec))
        if residual is not None and math.isfinite(residual):
            if vec is not None:
                ad = a / DRIFT_WINDOWS
                self.drift = ad * vec if self.drift is None else (1 - ad) * self.drift + ad * vec
            self.share = (1 - a) * self.share + a * float(residual > self.w + 2 * self.noise)
            lam = math.exp(-1.0 / (10 * self.window))
            self.peak = max(residual - 2 * self.noise, lam * self.peak)
            self.bias = (1 - a) * self.bias + a * float(residual)
            if gain_terms is not None and all(map(math.isfinite, gain_terms)):
                self.rv = (1 - a) * self.rv + a * float(gain_terms[0])
                self.vv = (1 - a) * self.vv + a * float(gain_terms[1])
        biased = self.rms > 0 and self.bias > self.bias_threshold()
        drifted = self.rms > 0 and self.drift_norm() > self.drift_threshold()
        self.outside = self.share > self.alarm or biased or drifted
        self.samples_outside += int(self.outside)
        if self.reaction == "safe" and self.outside:
            self.stopped = True
        if self.reaction == "derate":
            if self.outside:
                self.derating = max(self.derating, 1.0 - self.gain())
            elif self.released():
                self.derating = 0.0
        off_data = False
        if self.region is not None:
            xl, xh, wl, wh = self.region
            off_data = bool(np.any(x < xl) or np.any(x > xh) or np.any(w_exo < wl)
                            or np.any(w_exo > wh))
        return {"model_monitor": OUTSIDE if self.outside else "ok",
                "monitor_share": self.share, "monitor_bias": self.bias,
                "monitor_drift": self.drift_norm(),
                "monitor_residual": residual,
                "outside_data": off_data}

    def gain(self) -> float:
        """The sensor-gain estimate ``g_hat`` (1 before any excitation)."""
        return 1.0 + self.rv / self.vv if self.vv > 0 else 1.0

    def derate(self, i_max: float, last_limit: float) -> float:
        """The derating ``delta`` of the current limit (A): the held ``(1 - g_hat) i_max``,
        at most ``(1 - DERATE_KEEP)`` of ``last_limit``, the last stage's limit without it."""
        return min(self.derating * i_max, (1.0 - DERATE_KEEP) * last_limit)

    def w_scale(self) -> float:
        """``w_k / w`` of the adaptive tube (1 inside the envelope)."""
        if not self.outside or self.w <= 0:
            return 1.0
        return max(1.0, self.peak / self.w)
