"""Trajectory pairs over the whole certified domain: the Theorem 1 and input-to-state checks.

Each pair is one *common* input sequence and two well separated initial states:

* the exogenous inputs (the trailing ``n_exogenous``, e.g. the PMSM's speed) are held constant
  per pair and stratified over their whole range (pair 0 at the upper bound, pair 1 at the
  lower one, the rest one per band);
* the actuated inputs are piecewise constant over ``n_segments`` segments; in each segment they
  are the inputs that make a random state of the box an equilibrium of the model
  (Gauss-Newton, :func:`steady_inputs`), clipped to the input box, so that a contracting model
  stays in the domain while a non-contracting one shows its growth;
* the first member starts anywhere in the box, the second at the farthest of a few random
  points (well separated, in normalised units).

Extra members for the input-to-state check start at the first member's state and run under the
same inputs plus a constant offset in one input group (all actuated inputs, or one exogenous
input), clipped to the box. Every check uses a member pair only up to the first sample at
which either member leaves the state box; those exits are recorded.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from icndm_mpc.contraction.barrier import jacobians
from icndm_mpc.contraction.domain import Domain
from icndm_mpc.nn.base import DynamicsModel

__all__ = ["Pairs", "draw_pairs", "exit_mask", "input_groups", "pull_in", "simulate_in_box",
           "simulate_members",
           "steady_inputs"]


@dataclass(frozen=True)
class Pairs:
    """Initial states and inputs of the pair members (physical units).

    Attributes
    ----------
    x1, x2
        Initial states of the first and second member, (P, n).
    u
        Common inputs, (P, T, m), inside the input box.
    offsets
        One input sequence per input group for the input-to-state members, each (P, T, m),
        inside the input box; the member starts at ``x1``.
    groups
        Input indices of each group (the first holds the actuated inputs when there are any).
    targets
        The state each pair's first segment makes an equilibrium (P, n) (the box centre
        without actuated inputs): :func:`pull_in` moves the initial states towards it.
    """

    x1: np.ndarray
    x2: np.ndarray
    u: np.ndarray
    offsets: tuple[np.ndarray, ...]
    groups: tuple[tuple[int, ...], ...]
    targets: np.ndarray


def input_groups(n_inputs: int, n_exogenous: int) -> tuple[tuple[int, ...], ...]:
    """The actuated inputs as one group (when any), then each exogenous input on its own."""
    n_act = n_inputs - n_exogenous
    groups = [tuple(range(n_act))] if n_act > 0 else []
    return tuple(groups + [(k,) for k in range(n_act, n_inputs)])


def steady_inputs(
    model: DynamicsModel,
    x: np.ndarray,
    u: np.ndarray,
    n_actuated: int,
    domain: Domain,
    iters: int = 8,
) -> np.ndarray:
    """Actuated inputs that make ``x`` an equilibrium of ``model``, within the input box.

    Gauss-Newton on ``dz/dtau(x, u) = 0`` over the first ``n_actuated`` inputs (least-squares
    steps in normalised inputs, clipped to the box after each); the exogenous inputs stay as
    given. Where no equilibrium exists in the box the result is the clipped iterate: any input
    of the box is a valid input for the pair checks, this one only keeps trajectories near
    ``x``.

    Parameters
    ----------
    model
        A float64 model.
    x, u
        Target states (K, n) and starting inputs (K, m), physical units.
    n_actuated
        Number of leading inputs to solve for.
    domain
        Its input box bounds the result.
    iters
        Gauss-Newton iterations.

    Returns
    -------
    numpy.ndarray
        Inputs (K, m).
    """
    u = domain.clip_input(np.array(u, dtype=np.float64))
    if n_actuated == 0 or u.shape[0] == 0:
        return u
    ustd = model.u_std.detach().double().numpy()[:n_actuated]
    xt = torch.as_tensor(x, dtype=torch.float64)
    for _ in range(int(iters)):
        with torch.no_grad():
            g, _, b = jacobians(model, xt, torch.as_tensor(u, dtype=torch.float64))
        step = torch.linalg.lstsq(b[:, :, :n_actuated], -g[..., None]).solution[..., 0]
        step = np.nan_to_num(step.numpy(), nan=0.0, posinf=0.0, neginf=0.0)
        u[:, :n_actuated] += step * ustd
        u = domain.clip_input(u)
    return u


def _strata(lo: float, hi: float, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` values of ``[lo, hi]``: the two bounds first, then one per band, shuffled."""
    if n == 1:
        return np.array([hi])
    inner = (np.arange(n - 2) + rng.uniform(size=n - 2)) / max(n - 2, 1)
    return lo + (hi - lo) * np.concatenate([[1.0, 0.0], rng.permutation(inner)])


def _separated(x1: np.ndarray, lo: np.ndarray, hi: np.ndarray, rng: np.random.Generator,
               candidates: int = 8) -> np.ndarray:
    """For each row of ``x1`` the farthest (in box-normalised units) of a few uniform points."""
    cand = rng.uniform(lo, hi, (candidates,) + x1.shape)
    dist = np.linalg.norm((cand - x1[None]) / (hi - lo), axis=-1)
    return cand[np.argmax(dist, axis=0), np.arange(x1.shape[0])]


def draw_pairs(
    model: DynamicsModel,
    domain: Domain,
    n_pairs: int,
    steps: int,
    n_exogenous: int,
    rng: np.random.Generator,
    n_segments: int = 1,
    offset: float = 0.005,
) -> Pairs:
    """Pairs over the whole domain (module docstring).

    Parameters
    ----------
    model
        Float64 model (the steady inputs are its own equilibria).
    domain
        Certified domain.
    n_pairs, steps
        Number of pairs and samples per pair.
    n_exogenous
        Trailing inputs that are held per pair and stratified (not solved for).
    rng
        Random generator.
    n_segments
        Actuated-input segments per pair (equal lengths).
    offset
        Input-to-state members: offset of each input of a group, as a fraction of its range
        (random sign per input and pair).

    Returns
    -------
    Pairs
    """
    n, m = domain.n_states, domain.n_inputs
    n_act = m - n_exogenous
    xl, xh = np.array(domain.x_low), np.array(domain.x_high)
    ul, uh = np.array(domain.u_low), np.array(domain.u_high)
    x1 = rng.uniform(xl, xh, (n_pairs, n))
    x2 = _separated(x1, xl, xh, rng)
    seg = np.minimum(np.arange(steps) * n_segments // max(steps, 1), n_segments - 1)
    start = np.tile(0.5 * (ul + uh), (n_pairs, n_segments, 1))
    for k in range(n_act, m):
        start[:, :, k] = _strata(ul[k], uh[k], n_pairs, rng)[:, None]
    targets = np.tile(0.5 * (xl + xh), (n_pairs, n_segments, 1))
    if n_act > 0:
        targets, start = _feasible_targets(model, domain, start.reshape(-1, m), n_act, rng)
        targets = targets.reshape(n_pairs, n_segments, n)
        start = start.reshape(n_pairs, n_segments, m)
    u = start[:, seg]
    groups = input_groups(m, n_exogenous)
    offsets = []
    for grp in groups:
        du = np.zeros((n_pairs, 1, m))
        idx = list(grp)
        du[:, 0, idx] = offset * (uh - ul)[idx] * rng.choice([-1.0, 1.0], (n_pairs, len(idx)))
        # Where the offset would leave the box, offset the other way.
        flip = ~domain.contains_input(u + du)
        du = np.where(flip[..., None], -du, du)
        offsets.append(domain.clip_input(u + du))
    return Pairs(x1, x2, u, tuple(offsets), groups, targets[:, 0])


def _feasible_targets(
    model: DynamicsModel, domain: Domain, u0: np.ndarray, n_act: int, rng: np.random.Generator,
    candidates: int = 4,
) -> tuple[np.ndarray, np.ndarray]:
    """Per row of ``u0`` (its exogenous inputs fixed), the best of a few random target states:
    the one whose steady input (clipped to the box) leaves the smallest residual ``|dz/dtau|``.
    """
    k, n = u0.shape[0], domain.n_states
    xt = rng.uniform(domain.x_low, domain.x_high, (candidates * k, n))
    us = steady_inputs(model, xt, np.tile(u0, (candidates, 1)), n_act, domain)
    with torch.no_grad():
        g, _, _ = jacobians(model, torch.as_tensor(xt), torch.as_tensor(us))
    res = np.nan_to_num(g.norm(dim=-1).numpy(), nan=np.inf).reshape(candidates, k)
    best = np.argmin(res, axis=0)
    pick = best * k + np.arange(k)
    return xt[pick], us[pick]


def pull_in(pairs: Pairs, mask: np.ndarray, factor: float = 0.5) -> Pairs:
    """``pairs`` with the initial states of the ``mask`` pairs moved towards their target
    (``x <- target + factor (x - target)``), the inputs unchanged."""
    m = np.asarray(mask, dtype=bool)[:, None]
    x1 = np.where(m, pairs.targets + factor * (pairs.x1 - pairs.targets), pairs.x1)
    x2 = np.where(m, pairs.targets + factor * (pairs.x2 - pairs.targets), pairs.x2)
    return Pairs(x1, x2, pairs.u, pairs.offsets, pairs.groups, pairs.targets)


def simulate_members(
    model: DynamicsModel, pairs: Pairs, ts: float, substeps: int
) -> tuple[np.ndarray, np.ndarray, tuple[np.ndarray, ...]]:
    """Trajectories (P, T + 1, n) of the first, second and each input-to-state member."""
    p = pairs.x1.shape[0]
    x0 = np.concatenate([pairs.x1, pairs.x2] + [pairs.x1] * len(pairs.offsets))
    u = np.concatenate([pairs.u, pairs.u, *pairs.offsets])
    traj = _rollout(model, x0, u, ts, substeps)
    parts = [traj[k * p : (k + 1) * p] for k in range(2 + len(pairs.offsets))]
    return parts[0], parts[1], tuple(parts[2:])


def _rollout(model: DynamicsModel, x0: np.ndarray, u: np.ndarray, ts: float,
             substeps: int) -> np.ndarray:
    """``model.rollout`` (B, T + 1, n) in float64; a member whose rollout overflows (the
    model raises on non-finite states, e.g. the flux form's Cholesky factor) is NaN from the
    sample it overflowed at: a failed pair (:func:`~.checks.pair_test`), not a traceback."""

    def run(x: np.ndarray, v: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return model.rollout(torch.as_tensor(x, dtype=torch.float64),
                                 torch.as_tensor(v, dtype=torch.float64), ts,
                                 substeps=substeps).numpy()

    try:
        return run(x0, u)
    except (torch.linalg.LinAlgError, OverflowError, FloatingPointError):
        pass
    # after an overflow: all members sample by sample, a failing sample member by member;
    # a member stops (NaN onwards) at its first non-finite or failing sample
    errors = (torch.linalg.LinAlgError, OverflowError, FloatingPointError)
    out = np.full((x0.shape[0], u.shape[1] + 1, x0.shape[1]), np.nan)
    out[:, 0] = x0
    x = np.array(x0, dtype=float)
    alive = np.ones(x0.shape[0], dtype=bool)
    for k in range(u.shape[1]):
        idx = np.flatnonzero(alive)
        if idx.size == 0:
            break
        try:
            nxt = run(x[idx], u[idx, k : k + 1])[:, -1]
        except errors:
            nxt = np.full((idx.size, x0.shape[1]), np.nan)
            for j, i in enumerate(idx):
                try:
                    nxt[j] = run(x[i : i + 1], u[i : i + 1, k : k + 1])[0, -1]
                except errors:
                    pass
        ok = np.all(np.isfinite(nxt), axis=1)
        out[idx[ok], k + 1] = x[idx[ok]] = nxt[ok]
        alive[idx[~ok]] = False
    return out


def exit_mask(domain: Domain, *trajectories: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Samples checked and first exits: every member in the state box (and finite) so far.

    Returns
    -------
    checked
        (P, T + 1) boolean, true up to (not including) the first sample at which any member
        is outside the box.
    exits
        (P,) first exit sample, -1 where the members never left.
    """
    inside = np.ones(trajectories[0].shape[:2], dtype=bool)
    for tr in trajectories:
        inside &= domain.contains(tr) & np.all(np.isfinite(tr), axis=-1)
    checked = np.cumprod(inside, axis=1).astype(bool)
    exits = np.where(checked.all(axis=1), -1, np.argmin(checked, axis=1))
    return checked, exits


def _take(pairs: Pairs, idx: np.ndarray) -> Pairs:
    return Pairs(pairs.x1[idx], pairs.x2[idx], pairs.u[idx],
                 tuple(o[idx] for o in pairs.offsets), pairs.groups, pairs.targets[idx])


def simulate_in_box(
    model: DynamicsModel, pairs: Pairs, domain: Domain, ts: float, substeps: int,
    rounds: int = 4,
) -> tuple[Pairs, list[np.ndarray], np.ndarray]:
    """Simulate every member; pairs with a member leaving the box are pulled in and rerun.

    Up to ``rounds`` times, the pairs of which some member left the state box get their
    initial states halved towards their target (:func:`pull_in`) and are simulated again:
    the pairs start as far apart as the domain lets them stay inside.

    Returns
    -------
    pairs
        The pairs finally simulated.
    members
        ``[first, second, *iss_members]`` trajectories, each (P, T + 1, n).
    pulls
        (P,) how many times each pair was pulled in.
    """
    members = list(_flat(simulate_members(model, pairs, ts, substeps)))
    pulls = np.zeros(pairs.x1.shape[0], dtype=int)
    for _ in range(int(rounds)):
        _, exits = exit_mask(domain, *members)
        redo = np.flatnonzero(exits >= 0)
        if redo.size == 0:
            break
        mask = np.zeros(pairs.x1.shape[0], dtype=bool)
        mask[redo] = True
        pairs = pull_in(pairs, mask)
        pulls[redo] += 1
        again = _flat(simulate_members(model, _take(pairs, redo), ts, substeps))
        for k, tr in enumerate(again):
            members[k][redo] = tr
    return pairs, members, pulls


def _flat(parts: tuple[np.ndarray, np.ndarray, tuple[np.ndarray, ...]]) -> list[np.ndarray]:
    return [parts[0], parts[1], *parts[2]]
