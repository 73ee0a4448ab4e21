"""Contraction analysis of learned models: Psi, the spectral barrier, and the certificate.

Coordinates
-----------
All contraction quantities are computed in *contraction coordinates*: normalised states
``z = (x - x_mean) / x_std``, normalised inputs ``v = (u - u_mean) / u_std`` (the model's own
training statistics) and the time ``tau = t / t_unit`` with

``t_unit = 1 / max_i(dx_scale_i / x_std_i)`` seconds

(:func:`time_unit`), so that ``dz/dtau = t_unit * f(x, u) / x_std`` has entries of order one and
the barrier is well conditioned whatever the plant's time scale (the PMSM's states move by
thousands of amperes per second). In these coordinates ``A = d(dz/dtau)/dz``,
``B = d(dz/dtau)/dv``, ``Mdot = dM/dz . (dz/dtau)`` and ``Psi = A^T M + M A + Mdot``. A physical
rate ``beta`` (1/s) becomes ``beta * t_unit`` per unit of ``tau``; the condition
``Psi <= -beta M`` does not depend on the time unit, and the public functions take and report
rates in 1/s. A model without a learned metric is analysed in the identity metric on ``z``.

The certificate is *empirical*: the barrier is evaluated on a dense quasi-random sample of the
domain (not a proof over the continuum), and the Theorem 1 / 2 bounds are checked on simulated
trajectory pairs.
"""

from __future__ import annotations

import copy
import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from torch.func import jacfwd, jvp, vmap

from icndm_mpc._validate import as_array, positive
from icndm_mpc.errors import ConfigError, ShapeError
from icndm_mpc.nn.base import DynamicsModel

__all__ = [
    "COORDINATES",
    "Certificate",
    "Domain",
    "certify",
    "contraction_loss",
    "input_jacobian_loss",
    "jacobians",
    "metric_derivative",
    "psi",
    "spectral_barrier",
    "time_unit",
]

#: How the certificate's numbers are expressed (written into every certificate).
COORDINATES = (
    "normalised states z=(x-x_mean)/x_std and inputs v=(u-u_mean)/u_std (training statistics); "
    "rates in 1/s; Psi evaluated with time in units of t_unit=1/max(dx_scale/x_std)"
)


def _floats(value: Any, name: str) -> tuple[float, ...]:
    arr = as_array(value, name, (None,))
    return tuple(float(v) for v in arr)


@dataclass(frozen=True)
class Domain:
    """A state box times an input box, in physical units.

    Attributes
    ----------
    x_low, x_high
        State bounds, length n, ``x_low < x_high``.
    u_low, u_high
        Input bounds, length m, ``u_low <= u_high`` (equal bounds fix an input).
    """

    x_low: tuple[float, ...]
    x_high: tuple[float, ...]
    u_low: tuple[float, ...]
    u_high: tuple[float, ...]

    def __post_init__(self) -> None:
        for key in ("x_low", "x_high", "u_low", "u_high"):
            object.__setattr__(self, key, _floats(getattr(self, key), f"Domain.{key}"))
        for lo, hi, strict in (("x_low", "x_high", True), ("u_low", "u_high", False)):
            a, b = np.array(getattr(self, lo)), np.array(getattr(self, hi))
            if a.shape != b.shape:
                raise ShapeError(f"Domain.{hi}: expected length {a.size} (as {lo}), got {b.size}")
            bad = a >= b if strict else a > b
            if np.any(bad):
                rel = "<" if strict else "<="
                raise ConfigError(
                    f"Domain: expected {lo} {rel} {hi} everywhere, got {list(a)} and {list(b)}"
                )

    @property
    def n_states(self) -> int:
        return len(self.x_low)

    @property
    def n_inputs(self) -> int:
        return len(self.u_low)

    @classmethod
    def from_data(
        cls, x: np.ndarray, u: np.ndarray, margin: float = 0.1, input_margin: float = 0.0
    ) -> Domain:
        """The bounding box of data states and inputs, widened by a fraction of its range.

        Parameters
        ----------
        x
            States, any shape ``(..., n)``.
        u
            Inputs, any shape ``(..., m)``.
        margin, input_margin
            Widening on each side as a fraction of the range (states, inputs).
        """
        margin = positive(margin, "margin", allow_zero=True)
        input_margin = positive(input_margin, "input_margin", allow_zero=True)
        x = as_array(x, "x").reshape(-1, np.shape(x)[-1])
        u = as_array(u, "u").reshape(-1, np.shape(u)[-1])
        xl, xh = x.min(0), x.max(0)
        ul, uh = u.min(0), u.max(0)
        xr = np.maximum(xh - xl, 1e-9)
        ur = uh - ul
        return cls(
            tuple(xl - margin * xr), tuple(xh + margin * xr),
            tuple(ul - input_margin * ur), tuple(uh + input_margin * ur),
        )

    def sample(self, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """``n`` scrambled-Sobol points of the joint box: states (n, n_x), inputs (n, n_u)."""
        dim = self.n_states + self.n_inputs
        engine = torch.quasirandom.SobolEngine(dim, scramble=True, seed=int(seed))
        s = engine.draw(int(n), dtype=torch.float64).numpy()
        lo = np.array(self.x_low + self.u_low)
        hi = np.array(self.x_high + self.u_high)
        pts = lo + s * (hi - lo)
        return pts[:, : self.n_states], pts[:, self.n_states :]

    def contains(self, x: np.ndarray) -> np.ndarray:
        """Boolean mask of states ``(..., n)`` inside the state box."""
        return np.all((x >= np.array(self.x_low)) & (x <= np.array(self.x_high)), axis=-1)

    def to_json(self) -> dict[str, list[float]]:
        return {k: list(v) for k, v in asdict(self).items()}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> Domain:
        from icndm_mpc._validate import from_mapping

        return from_mapping(cls, data, "domain")


# -- contraction coordinates -------------------------------------------------------------------


def time_unit(model: DynamicsModel) -> float:
    """``t_unit = 1 / max(dx_scale / x_std)`` in seconds: the time unit in which Psi is built."""
    rate = (model.dx_scale / model.x_std).detach().double()
    return float(1.0 / rate.max())


def _to_coords(model: DynamicsModel, x: torch.Tensor, u: torch.Tensor):
    return (x - model.x_mean) / model.x_std, (u - model.u_mean) / model.u_std


def _field(model: DynamicsModel, t_unit: float):
    """``g(z, v) = dz/dtau`` for one sample (unbatched), as torch.func wants it."""

    def g(z: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        x = model.x_mean + model.x_std * z
        u = model.u_mean + model.u_std * v
        out = t_unit * model(x[None], u[None])[0] / model.x_std
        return out, out

    return g


def _metric(model: DynamicsModel, z: torch.Tensor) -> torch.Tensor:
    fn = getattr(model, "metric_normalized", None)
    if fn is None:
        eye = torch.eye(z.shape[-1], dtype=z.dtype, device=z.device)
        return eye.expand(z.shape[0], -1, -1).clone()
    return fn(z)


def _check_batch(model: DynamicsModel, x: torch.Tensor, u: torch.Tensor) -> None:
    if x.ndim != 2 or x.shape[1] != model.n_states:
        raise ShapeError(f"x: expected shape (B, {model.n_states}), got {tuple(x.shape)}")
    if u.ndim != 2 or u.shape != (x.shape[0], model.n_inputs):
        raise ShapeError(
            f"u: expected shape ({x.shape[0]}, {model.n_inputs}), got {tuple(u.shape)}"
        )


def jacobians(
    model: DynamicsModel, x: torch.Tensor, u: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Field and Jacobians in contraction coordinates, batched with ``vmap(jacfwd)``.

    Parameters
    ----------
    model
        Any :class:`~icndm_mpc.nn.base.DynamicsModel`.
    x, u
        Physical states (B, n) and inputs (B, m).

    Returns
    -------
    g, A, B
        ``g = dz/dtau`` (B, n), ``A = dg/dz`` (B, n, n), ``B = dg/dv`` (B, n, m); differentiable
        with respect to the model's parameters.
    """
    _check_batch(model, x, u)
    z, v = _to_coords(model, x, u)
    jac = vmap(jacfwd(_field(model, time_unit(model)), argnums=(0, 1), has_aux=True))
    (a, b), g = jac(z, v)
    return g, a, b


def metric_derivative(
    model: DynamicsModel, z: torch.Tensor, direction: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """``M(z)`` and its directional derivative ``sum_j dM/dz_j direction_j`` (a jvp).

    Parameters
    ----------
    model
        A model with ``metric_normalized`` (identity metric otherwise, derivative zero).
    z
        Normalised states (B, n).
    direction
        Tangent vectors (B, n), e.g. ``dz/dtau`` for ``Mdot``.

    Returns
    -------
    M, Mdot
        Both (B, n, n).
    """
    if getattr(model, "metric_normalized", None) is None:
        m = _metric(model, z)
        return m, torch.zeros_like(m)
    return jvp(model.metric_normalized, (z,), (direction,))


def psi(
    model: DynamicsModel, x: torch.Tensor, u: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``Psi = A^T M + M A + Mdot`` in contraction coordinates (time unit ``t_unit``).

    Returns
    -------
    Psi, M, B
        ``Psi`` and ``M`` (B, n, n), the input Jacobian ``B = dg/dv`` (B, n, m).
    """
    g, a, b = jacobians(model, x, u)
    z, _ = _to_coords(model, x, u)
    m, mdot = metric_derivative(model, z, g)
    ma = m @ a
    return ma.transpose(-1, -2) + ma + mdot, m, b


def spectral_barrier(
    p: torch.Tensor, m: torch.Tensor, beta_tau: float, normalized: bool = False
) -> torch.Tensor:
    """``lambda_max(Psi + beta M)`` per sample (B,), symmetrised first; ``beta`` per ``tau``.

    With ``normalized``, ``lambda_max(C^-1 Psi C^-T) + beta`` where ``M = C C^T`` (Cholesky):
    the same sign, hence the same feasible set ``Psi <= -beta M``, but invariant to the scale
    of ``M``. (``lambda_max(Psi + beta M)`` is linear in ``M``: its square can always be made
    smaller by shrinking ``L`` towards the ``eps I`` floor, which pulls the learned metric
    towards the identity.)
    """
    if normalized:
        chol = torch.linalg.cholesky(m)
        w = torch.linalg.solve_triangular(chol, p, upper=False)
        w = torch.linalg.solve_triangular(chol, w.transpose(-1, -2), upper=False)
        return torch.linalg.eigvalsh(0.5 * (w + w.transpose(-1, -2)))[:, -1] + beta_tau
    q = p + beta_tau * m
    return torch.linalg.eigvalsh(0.5 * (q + q.transpose(-1, -2)))[:, -1]


def contraction_loss(
    model: DynamicsModel, x: torch.Tensor, u: torch.Tensor, beta: float, normalized: bool = False
) -> tuple[torch.Tensor, torch.Tensor]:
    """Soft spectral barrier ``mean(relu(lambda_max(Psi + beta M))^2)`` and ``L_u``.

    Parameters
    ----------
    model
        The model.
    x, u
        Physical sample states (B, n) and inputs (B, m).
    beta
        Contraction rate in 1/s (converted to ``tau`` units inside).
    normalized
        Use the scale-invariant barrier (see :func:`spectral_barrier`).

    Returns
    -------
    L_c, L_u
        Scalars (``L_u = mean ||B||_F^2`` from the same Jacobian pass), both differentiable.
    """
    beta = positive(beta, "beta", allow_zero=True)
    p, m, b = psi(model, x, u)
    lam = spectral_barrier(p, m, beta * time_unit(model), normalized)
    return torch.relu(lam).square().mean(), b.square().sum((-1, -2)).mean()


def input_jacobian_loss(model: DynamicsModel, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """``L_u = mean ||dg/dv||_F^2`` in contraction coordinates."""
    _, _, b = jacobians(model, x, u)
    return b.square().sum((-1, -2)).mean()


# -- certificate -------------------------------------------------------------------------------


@dataclass(frozen=True)
class Certificate:
    """Outcome of :func:`certify` (all rates in 1/s, states/inputs normalised; see module doc).

    Attributes
    ----------
    beta
        The rate that was checked, 1/s.
    coordinates
        How the numbers are expressed (:data:`COORDINATES`).
    time_unit
        ``t_unit`` in seconds.
    metric
        ``"learned"`` or ``"identity"`` (models without a metric).
    n_samples
        Number of domain samples of the barrier.
    max_eig
        Worst ``lambda_max(Psi + beta M)`` over the samples, 1/s (must be <= 0).
    violation_fraction
        Fraction of samples with ``lambda_max(Psi + beta M) > 0``.
    max_rate
        Largest rate certified on the samples: ``min -lambda_max(M^-1/2 Psi M^-1/2)``, 1/s.
    alpha1, alpha2
        Smallest and largest eigenvalue of ``M`` over the samples.
    input_lipschitz
        ``L_u = max ||dz/dt / dv||_2`` over the samples, 1/s.
    theorem1_ratio, theorem2_ratio
        Worst observed / bound over the trajectory pairs (<= 1 when the bound holds);
        NaN when no pair stayed in the domain.
    n_pairs, pairs_used, horizon
        Pairs simulated, pairs checked (each up to its first exit from the state box: the
        bounds are claimed on the domain only), steps per pair.
    passed
        No violating sample, ``beta > 0``, at least one pair checked, both ratios <= 1.
    domain
        The domain, as :meth:`Domain.to_json`.
    """

    beta: float
    coordinates: str
    time_unit: float
    metric: str
    n_samples: int
    max_eig: float
    violation_fraction: float
    max_rate: float
    alpha1: float
    alpha2: float
    input_lipschitz: float
    theorem1_ratio: float
    theorem2_ratio: float
    n_pairs: int
    pairs_used: int
    horizon: int
    passed: bool
    domain: dict[str, list[float]]

    def to_json(self) -> dict[str, Any]:
        """JSON-safe dict (NaN becomes ``None``)."""
        out = asdict(self)
        for k, v in out.items():
            if isinstance(v, float) and not math.isfinite(v):
                out[k] = None
        return out

    def summary(self) -> str:
        """A few human-readable lines."""
        verdict = "PASSED" if self.passed else "FAILED"
        return "\n".join(
            [
                f"certificate {verdict} at beta = {self.beta:g} 1/s ({self.metric} metric)",
                f"  worst lambda_max(Psi + beta M) = {self.max_eig:.4g} 1/s, "
                f"violations {100 * self.violation_fraction:.3g} % of {self.n_samples} samples",
                f"  certified rate on the samples = {self.max_rate:.4g} 1/s",
                f"  alpha1 = {self.alpha1:.4g}, alpha2 = {self.alpha2:.4g}, "
                f"input Lipschitz L_u = {self.input_lipschitz:.4g} 1/s",
                f"  Theorem 1 worst observed/bound = {self.theorem1_ratio:.3g}, "
                f"Theorem 2 = {self.theorem2_ratio:.3g} "
                f"({self.pairs_used}/{self.n_pairs} pairs in the domain, {self.horizon} steps)",
                f"  coordinates: {self.coordinates}",
            ]
        )


def _barrier_stats(model: DynamicsModel, x: np.ndarray, u: np.ndarray, beta: float, chunk: int):
    t_unit = time_unit(model)
    lam_all, rate_all, a1, a2, lu = [], [], math.inf, 0.0, 0.0
    for i in range(0, x.shape[0], chunk):
        xb = torch.as_tensor(x[i : i + chunk], dtype=torch.float64)
        ub = torch.as_tensor(u[i : i + chunk], dtype=torch.float64)
        with torch.no_grad():
            p, m, b = psi(model, xb, ub)
        lam_all.append(spectral_barrier(p, m, beta * t_unit))
        chol = torch.linalg.cholesky(m)
        w = torch.linalg.solve_triangular(chol, p, upper=False)
        w = torch.linalg.solve_triangular(chol, w.transpose(-1, -2), upper=False)
        rate_all.append(-torch.linalg.eigvalsh(0.5 * (w + w.transpose(-1, -2)))[:, -1])
        ev = torch.linalg.eigvalsh(m)
        a1 = min(a1, float(ev[:, 0].min()))
        a2 = max(a2, float(ev[:, -1].max()))
        lu = max(lu, float(torch.linalg.matrix_norm(b, ord=2).max()))
    lam = torch.cat(lam_all).numpy() / t_unit
    rate = torch.cat(rate_all).numpy() / t_unit
    return lam, rate, a1, a2, lu / t_unit


def _pair_ratios(
    model: DynamicsModel,
    domain: Domain,
    beta: float,
    a1: float,
    a2: float,
    lu: float,
    ts: float,
    horizon: int,
    n_pairs: int,
    u_seq: np.ndarray | None,
    x_start: np.ndarray | None,
    rng: np.random.Generator,
    input_perturbation: float,
    state_perturbation: float,
    substeps: int,
) -> tuple[float, float, int]:
    n, m = domain.n_states, domain.n_inputs
    xl, xh = np.array(domain.x_low), np.array(domain.x_high)
    ul, uh = np.array(domain.u_low), np.array(domain.u_high)
    if u_seq is None:
        # Piecewise-constant random inputs in the box, held for 10-50 samples.
        u_seq = np.empty((n_pairs, horizon, m))
        for i in range(n_pairs):
            k = 0
            while k < horizon:
                hold = int(rng.integers(10, 51))
                u_seq[i, k : k + hold] = rng.uniform(ul, uh)
                k += hold
    if x_start is None:
        x1 = rng.uniform(xl, xh, (n_pairs, n))
        x2 = rng.uniform(xl, xh, (n_pairs, n))
    else:
        x1 = x_start
        x2 = np.clip(x1 + state_perturbation * (xh - xl) * rng.uniform(-1, 1, x1.shape), xl, xh)
    du = input_perturbation * (uh - ul) * rng.uniform(-1.0, 1.0, (n_pairs, 1, m))
    u2 = np.clip(u_seq + du, ul, uh)
    x0 = torch.as_tensor(np.concatenate([x1, x2, x2]), dtype=torch.float64)
    uu = torch.as_tensor(np.concatenate([u_seq, u_seq, u2]), dtype=torch.float64)
    with torch.no_grad():
        traj = model.rollout(x0, uu, ts, substeps=substeps).numpy()
    ta, tb, tc = traj[:n_pairs], traj[n_pairs : 2 * n_pairs], traj[2 * n_pairs :]
    # The bounds hold while the pair is in the domain: check each pair up to its first exit.
    inside = domain.contains(ta) & domain.contains(tb) & domain.contains(tc)
    inside = np.cumprod(inside, axis=1).astype(bool)
    inside[:, 0] = inside[:, 0] & inside[:, 1]
    if not inside[:, 1:].any():
        return math.nan, math.nan, 0
    std = model.x_std.detach().double().numpy()
    ustd = model.u_std.detach().double().numpy()
    t = np.arange(horizon + 1) * ts
    decay = math.sqrt(a2 / a1) * np.exp(-0.5 * beta * t)
    d0 = np.linalg.norm((ta[:, 0] - tb[:, 0]) / std, axis=-1)
    d1 = np.linalg.norm((ta - tb) / std, axis=-1)
    d2 = np.linalg.norm((ta - tc) / std, axis=-1)
    dv = np.linalg.norm((u_seq - u2) / ustd, axis=-1).max(1)
    bound1 = decay[None] * d0[:, None]
    bound2 = bound1 + (2.0 * a2 * lu / (a1 * beta)) * dv[:, None]
    r1 = float(np.max((d1 / np.maximum(bound1, 1e-300))[inside]))
    r2 = float(np.max((d2 / np.maximum(bound2, 1e-300))[inside]))
    return r1, r2, int(inside[:, 1].sum())


def certify(
    model: DynamicsModel,
    domain: Domain,
    beta: float,
    ts: float,
    *,
    n_samples: int = 20000,
    n_pairs: int = 32,
    horizon: int = 200,
    inputs: np.ndarray | None = None,
    states: np.ndarray | None = None,
    input_perturbation: float = 0.05,
    state_perturbation: float = 0.05,
    substeps: int = 1,
    seed: int = 0,
    chunk: int = 4096,
) -> Certificate:
    """Empirical contraction certificate of ``model`` on ``domain`` at rate ``beta``.

    Parameters
    ----------
    model
        Any dynamics model; evaluated on a float64 copy (the argument is not changed).
    domain
        State box times input box (physical units).
    beta
        Contraction rate to certify, 1/s (> 0).
    ts
        Sample time of the trajectory-pair simulations, s.
    n_samples
        Sobol samples of the domain for the barrier (box corners are not special-cased).
    n_pairs, horizon
        Trajectory pairs and their length in samples for the Theorem 1 / 2 checks.
    inputs
        Input sequences (>= n_pairs, >= horizon, m) to drive the pairs (e.g. recorded data, so
        that the pairs stay in the operating range); random piecewise-constant inputs in the
        box when omitted.
    states
        Recorded states (same N, T + 1) belonging to ``inputs``: the first member of each pair
        starts at the recorded state of its window, the second within ``state_perturbation``
        of it. Without them both start uniformly in the box.
    input_perturbation
        Theorem 2: a constant offset up to this fraction of the input range is added to the
        second pair member's inputs (clipped to the box).
    state_perturbation
        With ``states``: offset of the second initial state, fraction of the state range.
    substeps
        Solver steps per sample.
    seed
        Seed of the samples, initial states and perturbations.
    chunk
        Samples per batch of the barrier evaluation.

    Returns
    -------
    Certificate
    """
    beta = positive(beta, "beta")
    ts = positive(ts, "ts")
    if domain.n_states != model.n_states or domain.n_inputs != model.n_inputs:
        raise ShapeError(
            f"domain: expected {model.n_states} states and {model.n_inputs} inputs (the model's), "
            f"got {domain.n_states} and {domain.n_inputs}"
        )
    for name, val in (("n_samples", n_samples), ("n_pairs", n_pairs), ("horizon", horizon)):
        if int(val) < 1:
            raise ConfigError(f"{name}: expected an integer >= 1, got {val!r}")
    m64 = copy.deepcopy(model).double().eval()
    rng = np.random.default_rng(seed)
    xs, us = domain.sample(n_samples, seed)
    lam, rate, a1, a2, lu = _barrier_stats(m64, xs, us, beta, chunk)
    u_seq = x_start = None
    if states is not None and inputs is None:
        raise ConfigError("states: expected together with inputs, got states alone")
    if inputs is not None:
        inputs = as_array(inputs, "inputs", (None, None, model.n_inputs))
        if inputs.shape[1] < horizon:
            raise ShapeError(f"inputs: expected >= {horizon} steps, got {inputs.shape[1]}")
        idx = rng.integers(0, inputs.shape[0], n_pairs)
        starts = rng.integers(0, inputs.shape[1] - horizon + 1, n_pairs)
        u_seq = np.stack([inputs[i, s : s + horizon] for i, s in zip(idx, starts, strict=True)])
        if states is not None:
            states = as_array(states, "states", (inputs.shape[0], inputs.shape[1] + 1,
                                                 model.n_states))
            x_start = states[idx, starts]
    r1, r2, used = _pair_ratios(
        m64, domain, beta, a1, a2, lu, ts, int(horizon), int(n_pairs), u_seq, x_start, rng,
        float(input_perturbation), float(state_perturbation), int(substeps),
    )
    viol = float(np.mean(lam > 0.0))
    passed = bool(viol == 0.0 and used > 0 and r1 <= 1.0 and r2 <= 1.0)
    return Certificate(
        beta=beta,
        coordinates=COORDINATES,
        time_unit=time_unit(m64),
        metric="learned" if getattr(model, "metric_normalized", None) is not None else "identity",
        n_samples=int(n_samples),
        max_eig=float(lam.max()),
        violation_fraction=viol,
        max_rate=float(rate.min()),
        alpha1=a1,
        alpha2=a2,
        input_lipschitz=lu,
        theorem1_ratio=r1,
        theorem2_ratio=r2,
        n_pairs=int(n_pairs),
        pairs_used=used,
        horizon=int(horizon),
        passed=passed,
        domain=domain.to_json(),
    )
