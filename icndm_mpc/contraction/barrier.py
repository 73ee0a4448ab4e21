"""Psi, the spectral barrier and the contraction losses, in contraction coordinates.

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
rates in 1/s. A model without a learned metric (``has_metric`` false) is analysed in the
identity metric on ``z``.
"""

from __future__ import annotations

import torch
from torch.func import jacfwd, jvp, vmap

from icndm_mpc._core.errors import ShapeError
from icndm_mpc._core.validate import positive
from icndm_mpc.nn.base import DynamicsModel

__all__ = [
    "contraction_loss",
    "input_jacobian_loss",
    "jacobians",
    "metric_derivative",
    "psi",
    "spectral_barrier",
    "time_unit",
]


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
    """``M(z)`` (B, n, n): the learned metric, or the identity when ``model.has_metric`` is
    false."""
    if not model.has_metric:
        eye = torch.eye(z.shape[-1], dtype=z.dtype, device=z.device)
        return eye.expand(z.shape[0], -1, -1).clone()
    return model.metric_normalized(z)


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
        A model; with ``has_metric`` its ``metric_normalized`` is used (the identity metric
        otherwise, derivative zero).
    z
        Normalised states (B, n).
    direction
        Tangent vectors (B, n), e.g. ``dz/dtau`` for ``Mdot``.

    Returns
    -------
    M, Mdot
        Both (B, n, n).
    """
    if not model.has_metric:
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
