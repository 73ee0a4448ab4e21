"""Results of the certificate's trajectory checks: the Theorem 1 pair test and the ISS bound.

Rates follow the barrier's convention: ``Psi <= -rate M`` makes ``dx^T M dx`` decay at
``rate``, so distances decay at ``rate / 2`` and Theorem 1 reads
``|dx(t)| <= sqrt(a2 / a1) exp(-rate t / 2) |dx(0)|``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from icndm_mpc.contraction.domain import Domain
from icndm_mpc.contraction.pairs import exit_mask

__all__ = ["IssBound", "IssGroup", "PairTest", "iss_check", "pair_test"]

#: Pair distances below this (normalised states) are at the resolution of float64 rounding of
#: trajectories that met: they are not checked against the (then smaller) bound.
DISTANCE_FLOOR = 1e-9

#: Where the input-to-state bound is claimed (written into every certificate).
ISS_HOLDS_ON = (
    "box-local: for trajectories (and the family of trajectories between them) that stay in "
    "the certified state box under inputs in the input box; |dx| Euclidean in state units, "
    "dv the largest Euclidean input difference of the group over time"
)


@dataclass(frozen=True)
class PairTest:
    """Theorem 1 on trajectory pairs driven by common inputs over the whole domain.

    Attributes
    ----------
    passed
        Enough coverage and ``ratio <= 1``.
    reason
        Why it failed ("" when it passed).
    rate_checked
        The rate of the bound, 1/s: the certified rate when it exceeds ``beta``, else ``beta``.
    ratio, ratio_at_beta
        Worst ``|dz(t)| / (sqrt(a2/a1) exp(-rate t / 2) |dz(0)|)`` over the checked samples
        at ``rate_checked`` and at ``beta`` (normalised states ``z``); NaN when none.
    condition
        ``sqrt(a2 / a1)`` of the metric in normalised states.
    n_pairs, steps, duration
        Pairs, samples per pair and their length in seconds.
    coverage
        Fraction of (pair, sample) checked (both members in the state box so far).
    min_coverage
        Coverage below which the test fails (too little evidence).
    left_box
        Pairs of which a member left the state box.
    exit_steps
        Per pair, the first sample outside the box (-1: never left).
    pairs_apart
        Pairs whose distance at their last checked sample exceeds the initial one.
    max_growth
        Largest ``|dz(t)| / |dz(0)|`` over the checked samples.
    exogenous_ranges
        ``[min, max]`` of each exogenous input over the pairs.
    initial_separation
        Median ``|dz(0)|`` of the pairs (normalised states).
    pulled_in
        Pairs whose initial states were moved towards their target to stay in the box.
    overflowed
        Pairs a member of which became non-finite (the rollout overflowed): each one fails
        the test.
    """

    passed: bool
    reason: str
    rate_checked: float
    ratio: float
    ratio_at_beta: float
    condition: float
    n_pairs: int
    steps: int
    duration: float
    coverage: float
    min_coverage: float
    left_box: int
    exit_steps: tuple[int, ...]
    pairs_apart: int
    max_growth: float
    exogenous_ranges: tuple[tuple[float, float], ...]
    initial_separation: float
    pulled_in: int
    overflowed: int = 0


def pair_test(
    ta: np.ndarray,
    tb: np.ndarray,
    domain: Domain,
    x_std: np.ndarray,
    condition: float,
    beta: float,
    rate: float,
    ts: float,
    min_coverage: float,
    exogenous: np.ndarray,
    pulls: np.ndarray,
) -> PairTest:
    """Theorem 1 on member trajectories ``ta``, ``tb`` (P, T + 1, n), physical units.

    ``rate`` is the certified rate (NaN or below ``beta`` when the barrier failed: the bound
    is then checked at ``beta``); ``exogenous`` (P, T, n_exo) are the pairs' exogenous inputs and
    ``pulls`` (P,) how often each pair was pulled in.
    """
    checked, exits = exit_mask(domain, ta, tb)
    t = np.arange(ta.shape[1]) * ts
    with np.errstate(over="ignore", invalid="ignore"):  # overflowed pairs: inf / NaN
        dist = np.linalg.norm((ta - tb) / x_std, axis=-1)
    d0 = np.maximum(dist[:, :1], 1e-300)
    growth = dist / d0
    rate_checked = rate if math.isfinite(rate) and rate > beta else beta

    def worst(r: float) -> float:
        ratio = growth / (condition * np.exp(-0.5 * r * t))[None]
        use = checked & ((dist > DISTANCE_FLOOR) | (np.arange(dist.shape[1]) == 0))
        return float(ratio[use].max()) if use.any() else math.nan

    ratio, ratio_beta = worst(rate_checked), worst(beta)
    last = np.maximum(checked.sum(axis=1) - 1, 0)
    apart = int(np.sum(growth[np.arange(ta.shape[0]), last] > 1.0))
    coverage = float(checked[:, 1:].mean()) if ta.shape[1] > 1 else 0.0
    overflowed = int(np.sum(~(np.isfinite(ta).all(axis=(1, 2)) & np.isfinite(tb).all(axis=(1, 2)))))
    reason = ""
    if overflowed:
        reason = (f"{overflowed} of {ta.shape[0]} pairs overflowed (a member's rollout became "
                  "non-finite)")
    elif coverage < min_coverage:
        reason = (f"coverage {coverage:.3g} < {min_coverage:g}: pairs left the state box "
                  f"({int(np.sum(exits >= 0))} of {ta.shape[0]})")
    elif not ratio <= 1.0:
        reason = f"pair distance exceeds the Theorem 1 bound at {rate_checked:.4g} 1/s"
    ranges = tuple((float(exogenous[..., k].min()), float(exogenous[..., k].max()))
                   for k in range(exogenous.shape[-1]))
    return PairTest(
        passed=not reason, reason=reason, rate_checked=float(rate_checked), ratio=ratio,
        ratio_at_beta=ratio_beta, condition=float(condition), n_pairs=int(ta.shape[0]),
        steps=int(ta.shape[1] - 1), duration=float(t[-1]), coverage=coverage,
        min_coverage=float(min_coverage), left_box=int(np.sum(exits >= 0)),
        exit_steps=tuple(int(e) for e in exits), pairs_apart=apart,
        max_growth=float(growth[checked].max()) if checked.any() else math.nan,
        exogenous_ranges=ranges, initial_separation=float(np.median(dist[:, 0])),
        pulled_in=int(np.sum(pulls > 0)), overflowed=overflowed,
    )


@dataclass(frozen=True)
class IssGroup:
    """The input-to-state gain of one input group.

    Attributes
    ----------
    inputs
        Names (or indices) of the group's inputs.
    units
        ``"<state unit>/<input unit>"`` where known, else ``""``.
    gain
        The bound ``G = 2 max ||M_x^(1/2) B_g|| / (rate sqrt(a1_x))`` (state units per input
        unit; NaN without a positive certified rate).
    observed_gain
        Worst ``|x_a(t) - x_c(t)| / dv`` over the input-to-state members (same initial state,
        inputs differing by ``dv`` in this group only); NaN when none was checked.
    ratio
        ``observed_gain / gain`` (<= 1 when the bound holds).
    offset
        Largest ``dv`` of the members.
    """

    inputs: tuple[str, ...]
    units: str
    gain: float
    observed_gain: float
    ratio: float
    offset: float


@dataclass(frozen=True)
class IssBound:
    """Input-to-state bound ``|dx(t)| <= cond exp(-rate t / 2) |dx(0)| + sum_g G_g dv_g``.

    Attributes
    ----------
    passed
        Every gain finite and no observed gain above it.
    rate
        The certified rate the gains use, 1/s.
    condition
        ``sqrt(a2_x / a1_x)`` of the metric in physical state units.
    groups
        One :class:`IssGroup` per input group.
    holds_on
        Where the bound is claimed (:data:`ISS_HOLDS_ON`).
    """

    passed: bool
    rate: float
    condition: float
    groups: tuple[IssGroup, ...]
    holds_on: str = ISS_HOLDS_ON


def iss_check(
    ta: np.ndarray,
    members: tuple[np.ndarray, ...],
    u: np.ndarray,
    offsets: tuple[np.ndarray, ...],
    groups: tuple[tuple[int, ...], ...],
    gains: np.ndarray,
    labels: tuple[tuple[tuple[str, ...], str], ...],
    domain: Domain,
    rate: float,
    condition: float,
) -> IssBound:
    """Observed input-to-state gains of the offset members against the bound ``gains``."""
    out = []
    for tc, uc, grp, gain, (names, units) in zip(members, offsets, groups, gains, labels,
                                                  strict=True):
        checked, _ = exit_mask(domain, ta, tc)
        dv = np.linalg.norm(uc[..., list(grp)] - u[..., list(grp)], axis=-1).max(axis=1)
        use = checked & (dv[:, None] > 0)
        with np.errstate(over="ignore", invalid="ignore"):  # overflowed members: unchecked
            dx = np.linalg.norm(tc - ta, axis=-1)
        obs = float((dx / np.maximum(dv, 1e-300)[:, None])[use].max()) if use.any() else math.nan
        out.append(IssGroup(inputs=names, units=units, gain=float(gain), observed_gain=obs,
                            ratio=obs / gain if math.isfinite(gain) else math.nan,
                            offset=float(dv.max()) if dv.size else 0.0))
    passed = bool(out) and all(math.isfinite(g.gain) and not g.ratio > 1.0 for g in out)
    return IssBound(passed=passed, rate=float(rate), condition=float(condition),
                    groups=tuple(out))
