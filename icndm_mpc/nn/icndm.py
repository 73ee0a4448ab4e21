"""The Input-Contraction Neural Differential Model (ICNDM), docs/design.md section 4.

The model is ``xdot = f_theta(x, E_phi(u))`` with a Riemannian metric ``M_omega(x)`` trained with
it so that the learned system contracts for every admissible input. Everything is computed on
normalised coordinates (``xn = (x - x_mean) / x_std``, ``un = (u - u_mean) / u_std``) and the
output is scaled back by ``dx_scale`` (see :class:`~icndm_mpc.nn.base.DynamicsModel`):

``xdot = dx_scale * field(cat[xn, encoder(un)])``

With ``bilinear=True`` the encoding gains a linear skip and the field an exact bilinear term
(see :class:`ICNDM`), still of the form ``f_theta(x, E_phi(u))``::

    e = cat[skip(un), encoder(un)]
    phi = cat[xn, tanh(features(xn))]              (features: nn.Linear, may be absent)
    xdot = dx_scale * (field(cat[xn, e]) + A0 phi + sum_j e_j W_j phi)

so that input-modulated maps (the PMSM's ``omega_e J psi(i)`` rotation, whose size dwarfs the
plant's contraction margin) are represented as products instead of approximated by tanh units.

With ``flux_units = p > 0`` (not in the paper; for plants with a conserved-flux structure such as
the PMSM) the field is written in learned flux coordinates ``lam = h(q)`` of the scaled state
``q = x / s`` (``s = mean(x_std)``), with ``h = grad Phi`` of a strongly convex potential
``Phi(q) = q^T Q q / 2 + sum_k log cosh(w_k . q + b_k)``::

    J(q) = dh/dq = Q + W^T diag(1 - tanh^2(W q + b)) W          (symmetric, >= Q > 0)
    dlam/dtau = -rho q - grad R(lam) + K(un) lam + G cat[un, encoder(un)]   (tau = t / t_unit)
    K(un) = S_0 + sum_j un_j S_j                                 (S_j skew-symmetric)
    xdot = s / t_unit * J(q)^-1 dlam/dtau

and the metric is the one this structure induces, ``M = (J D)^T (J D)`` with
``D = diag(x_std) / s`` (the identity in flux coordinates), not a separate network. In flux
coordinates the symmetric part of the Jacobian is ``-rho J^-1 - H_R(lam)``: the
input-modulated rotation ``K`` (the PMSM's ``omega_e J psi``) cancels exactly, so the model
contracts at ``2 rho / (t_unit lambda_max(J))`` for *any* weights. The barrier then only has to
keep that rate above ``beta``; the certificate checks it numerically like any other.

``R(lam) = sum_k c_k log cosh(a_k . lam + d_k)`` (``c_k = softplus(.) >= 0``,
``dissipation_units`` of them; none by default) is a convex potential: its gradient is a
monotone state-dependent voltage, as an inverter's dead time and device drop are (a voltage
against the current, steep around its zero crossing, which the linear ``-rho q`` cannot
represent), and its Hessian ``H_R >= 0`` only adds to the contraction. Written in ``q``
instead of ``lam`` it would not: ``H(q) J^-1`` is not symmetric.

``encoder``, ``field`` and ``metric_net`` are plain :func:`~icndm_mpc.nn.mlp.mlp` Sequentials
(``skip`` an ``nn.Linear``) so that the CasADi exporter can re-express them layer by layer. With
``encoder = "identity"`` (the ablation's model without an encoder) ``encoder`` is the empty
Sequential: ``E_phi(un) = un``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np
import torch
from torch import nn

from icndm_mpc._core.errors import ConfigError, ShapeError
from icndm_mpc._core.validate import positive
from icndm_mpc.nn.base import DynamicsModel
from icndm_mpc.nn.mlp import mlp

#: Kinds of input encoder: ``"mlp"`` the learned ``E_phi`` (the paper's), ``"identity"`` none.
ENCODERS = ("mlp", "identity")

__all__ = ["ENCODERS", "ICNDM"]


def _widths(value: Sequence[int], name: str) -> tuple[int, ...]:
    try:
        out = tuple(int(v) for v in value)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{name}: expected a list of layer widths, got {value!r}") from exc
    if any(w < 1 for w in out):
        raise ConfigError(f"{name}: expected widths >= 1, got {list(out)}")
    return out


class ICNDM(DynamicsModel):
    """Input-contraction neural differential model with a learned metric.

    Parameters
    ----------
    n_states, n_inputs
        Dimensions of ``x`` and ``u`` (all inputs, exogenous ones included).
    norm
        Normalisation (see :class:`~icndm_mpc.nn.base.DynamicsModel`).
    latent
        Width ``k`` of the input encoding ``E_phi(u)``.
    hidden
        Hidden widths of the vector field ``f_theta`` (a 2x32 tanh MLP suits the RTI's budget).
    encoder_hidden
        Hidden widths of the encoder (empty: an affine encoder).
    encoder
        ``"mlp"`` (default: the learned encoder) or ``"identity"`` (no encoder:
        ``E_phi(un) = un``; ``latent`` and ``encoder_hidden`` are then unused, the encoding's
        width is ``n_inputs``). :data:`ENCODERS`.
    metric_hidden
        Hidden widths of the metric network.
    activation
        Activation of all three networks (a key of :data:`~icndm_mpc.nn.mlp.ACTIVATIONS`).
    metric_eps
        ``eps`` in ``M = L L^T + eps I``: the floor of the metric's smallest eigenvalue.
    bilinear
        Add an input-modulated linear term. The encoding becomes
        ``e = cat[skip(un), encoder(un)]`` (``skip``: an affine map with ``m`` outputs, so that
        e.g. a speed input reaches the field linearly), of width ``k = m + latent``, and the
        field ``field(cat[xn, e]) + A0 xn + sum_j e_j W_j xn`` with learned ``A0`` (n, n) and
        ``W`` (k, n, n), both initialised to zero (the model starts as the plain one).
        Default ``False``: the paper's plain field.
    bilinear_features
        With ``bilinear``: ``p`` extra tanh state features, ``phi = cat[xn, tanh(P xn + q)]``,
        so that the input-modulated term ``sum_j e_j W_j phi`` (``W``: (k, n, n + p)) can be
        nonlinear in the state (e.g. a saturating flux linkage times the speed). 0: ``phi = xn``.
    flux_units
        ``p > 0``: the flux-form field and induced metric of the module docstring with ``p``
        log-cosh units in the potential (``hidden``, ``metric_hidden`` and ``bilinear`` are
        then unused; ``bilinear`` must be false). Default 0: the paper's field.
    dissipation_units
        With ``flux_units``: the units ``k`` of the dissipation potential ``R`` (module
        docstring). Default 0: none (the flux form without it).

    Notes
    -----
    The metric lives on *normalised* state coordinates ``z = (x - x_mean) / x_std``; see
    :meth:`metric_normalized` for the exact formula that the exporter mirrors.
    """

    has_metric: ClassVar[bool] = True
    model_type = "icndm"

    def __init__(
        self,
        n_states: int,
        n_inputs: int,
        norm: dict[str, Any] | None = None,
        *,
        latent: int = 8,
        hidden: Sequence[int] = (32, 32),
        encoder_hidden: Sequence[int] = (16,),
        encoder: str = "mlp",
        metric_hidden: Sequence[int] = (16,),
        activation: str = "tanh",
        metric_eps: float = 0.1,
        bilinear: bool = False,
        bilinear_features: int = 0,
        flux_units: int = 0,
        dissipation_units: int = 0,
    ) -> None:
        super().__init__(n_states, n_inputs, norm)
        if int(latent) < 1:
            raise ConfigError(f"latent: expected an integer >= 1, got {latent!r}")
        self.latent = int(latent)
        self.hidden = _widths(hidden, "hidden")
        self.encoder_hidden = _widths(encoder_hidden, "encoder_hidden")
        self.metric_hidden = _widths(metric_hidden, "metric_hidden")
        self.activation = str(activation)
        self.metric_eps = positive(metric_eps, "metric_eps")
        if not isinstance(bilinear, bool):
            raise ConfigError(f"bilinear: expected true or false, got {bilinear!r}")
        self.bilinear = bilinear
        if isinstance(bilinear_features, bool) or int(bilinear_features) < 0 or (
            int(bilinear_features) > 0 and not bilinear
        ):
            raise ConfigError(
                "bilinear_features: expected an integer >= 0 (> 0 only with bilinear = true), "
                f"got {bilinear_features!r} with bilinear = {bilinear}"
            )
        self.bilinear_features = int(bilinear_features)
        if isinstance(flux_units, bool) or int(flux_units) < 0 or (int(flux_units) and bilinear):
            raise ConfigError(
                "flux_units: expected an integer >= 0 (> 0 only with bilinear = false), "
                f"got {flux_units!r} with bilinear = {bilinear}"
            )
        self.flux_units = int(flux_units)
        if isinstance(dissipation_units, bool) or int(dissipation_units) < 0 or (
                int(dissipation_units) and not self.flux_units):
            raise ConfigError(
                "dissipation_units: expected an integer >= 0 (> 0 only with flux_units > 0), "
                f"got {dissipation_units!r} with flux_units = {self.flux_units}")
        self.dissipation_units = int(dissipation_units)
        n = self.n_states
        if encoder not in ENCODERS:
            raise ConfigError(f"encoder: expected one of {ENCODERS}, got {encoder!r}")
        self.encoder_kind = encoder
        if encoder == "identity":
            self.latent = self.n_inputs
            self.encoder = nn.Sequential()  # E_phi(un) = un (exports as the identity too)
        else:
            self.encoder = mlp(self.n_inputs, self.latent, self.encoder_hidden, self.activation)
        if self.flux_units:
            self._init_flux()
            return
        k = self.latent + (self.n_inputs if bilinear else 0)
        self.field = mlp(n + k, n, self.hidden, self.activation)
        if bilinear:
            self.skip = nn.Linear(self.n_inputs, self.n_inputs)
            n_phi = n + self.bilinear_features
            if self.bilinear_features:
                self.features = nn.Linear(n, self.bilinear_features)
            self.lin = nn.Parameter(torch.zeros(n, n_phi))
            self.bil = nn.Parameter(torch.zeros(k, n, n_phi))
        self.metric_net = mlp(n, n * (n + 1) // 2, self.metric_hidden, self.activation)
        rows, cols = torch.tril_indices(n, n)
        self.register_buffer("_tril_rows", rows, persistent=False)
        self.register_buffer("_tril_cols", cols, persistent=False)
        # Start from L = I (bias 1 on the diagonal entries): an initial metric near identity.
        with torch.no_grad():
            last = self.metric_net[-1]
            last.bias.zero_()
            last.bias[rows == cols] = 1.0

    def _init_flux(self) -> None:
        """Parameters of the flux form (module docstring); the rotation starts at zero."""
        n, m, p = self.n_states, self.n_inputs, self.flux_units
        self.flux_c = nn.Parameter(torch.eye(n))
        self.flux_w = nn.Parameter(torch.randn(p, n) / n**0.5)
        self.flux_b = nn.Parameter(torch.linspace(-1.0, 1.0, p))
        self.flux_rho = nn.Parameter(torch.tensor(-2.0))  # softplus: 0.13 in q per t_unit
        self.flux_rot = nn.Parameter(torch.zeros(m + 1, n, n))
        self.flux_gain = nn.Linear(m + self.latent, n)
        if self.dissipation_units:
            d = self.dissipation_units
            # steep ridges through the origin (a dead time's zero crossing is a few % of the
            # current's range), weights softplus(-4) = 0.018: the model starts as without them
            self.diss_a = nn.Parameter(4.0 * torch.randn(d, n))
            self.diss_d = nn.Parameter(0.1 * torch.randn(d))
            self.diss_c = nn.Parameter(torch.full((d,), -4.0))

    def flux_jacobian(self, xn: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Flux form: ``(q, lam, J)`` at normalised states ``xn`` (B, n); see the module doc."""
        n = self.n_states
        s = self.x_std.mean()
        q = (self.x_mean + self.x_std * xn) / s
        th = torch.tanh(q @ self.flux_w.T + self.flux_b)
        eye = torch.eye(n, dtype=xn.dtype, device=xn.device)
        big_q = self.flux_c @ self.flux_c.T + self.metric_eps * eye
        lam = q @ big_q + th @ self.flux_w
        jac = big_q + torch.einsum("kn,bk,km->bnm", self.flux_w, 1.0 - th * th, self.flux_w)
        return q, lam, jac

    def _flux_field(self, xn: torch.Tensor, un: torch.Tensor) -> torch.Tensor:
        q, lam, jac = self.flux_jacobian(xn)
        skew = self.flux_rot - self.flux_rot.transpose(-1, -2)
        rot = skew[0] + torch.einsum("bj,jnm->bnm", un, skew[1:])
        e = torch.cat([un, self.encoder(un)], dim=-1)
        rhs = (-torch.nn.functional.softplus(self.flux_rho) * q
               + torch.einsum("bnm,bm->bn", rot, lam) + self.flux_gain(e))
        if self.dissipation_units:  # - grad R(lam)
            th = torch.tanh(lam @ self.diss_a.T + self.diss_d)
            rhs = rhs - (torch.nn.functional.softplus(self.diss_c) * th) @ self.diss_a
        # Cholesky (J is SPD): torch 2.13's vmap(jacfwd(linalg.solve)) returns wrong
        # Jacobians, cholesky_solve's are right (checked against finite differences in tests).
        dq = torch.cholesky_solve(rhs.unsqueeze(-1), torch.linalg.cholesky(jac)).squeeze(-1)
        # xdot = s dq / t_unit, t_unit = 1 / max(dx_scale / x_std); returned / dx_scale
        rate = (self.dx_scale / self.x_std).max()
        return self.x_std.mean() * rate * dq / self.dx_scale

    def hparams(self) -> dict[str, Any]:
        return {
            "latent": self.latent,
            "hidden": list(self.hidden),
            "encoder_hidden": list(self.encoder_hidden),
            "encoder": self.encoder_kind,
            "metric_hidden": list(self.metric_hidden),
            "activation": self.activation,
            "metric_eps": self.metric_eps,
            "bilinear": self.bilinear,
            "bilinear_features": self.bilinear_features,
            "flux_units": self.flux_units,
            "dissipation_units": self.dissipation_units,
        }

    def encode(self, un: torch.Tensor) -> torch.Tensor:
        """``E_phi(un)``: ``encoder(un)``, or ``cat[skip(un), encoder(un)]`` when bilinear."""
        if not self.bilinear:
            return self.encoder(un)
        return torch.cat([self.skip(un), self.encoder(un)], dim=-1)

    def f_normalized(self, xn: torch.Tensor, un: torch.Tensor) -> torch.Tensor:
        """The vector field on normalised coordinates (see the module docstring)."""
        if self.flux_units:
            return self._flux_field(xn, un)
        e = self.encode(un)
        out = self.field(torch.cat([xn, e], dim=-1))
        if self.bilinear:
            phi = xn
            if self.bilinear_features:
                phi = torch.cat([xn, torch.tanh(self.features(xn))], dim=-1)
            out = out + phi @ self.lin.T + torch.einsum("bk,kij,bj->bi", e, self.bil, phi)
        return out

    def metric_normalized(self, z: torch.Tensor) -> torch.Tensor:
        """The metric on normalised states, ``M(z) = L(z) L(z)^T + eps I``.

        ``l = metric_net(z)`` has ``n (n + 1) / 2`` entries that fill the lower triangle of ``L``
        in row-major order: ``(0,0), (1,0), (1,1), (2,0), ...`` (``torch.tril_indices``).

        Parameters
        ----------
        z
            Normalised states ``(x - x_mean) / x_std``, shape (B, n).

        Returns
        -------
        torch.Tensor
            Symmetric positive definite matrices, shape (B, n, n), with ``M >= eps I`` (flux
            form: the induced metric, ``M >= eps^2 min(x_std / s)^2 I``).
        """
        n = self.n_states
        if z.ndim != 2 or z.shape[1] != n:
            raise ShapeError(f"z: expected shape (B, {n}), got {tuple(z.shape)}")
        if self.flux_units:  # the induced metric (J D)^T (J D), D = diag(x_std) / s
            jac = self.flux_jacobian(z)[2] * (self.x_std / self.x_std.mean())
            return jac.transpose(-1, -2) @ jac
        vec = self.metric_net(z)
        low = _fill_tril(vec, self._tril_rows, self._tril_cols, n)
        eye = torch.eye(n, dtype=z.dtype, device=z.device)
        return low @ low.transpose(-1, -2) + self.metric_eps * eye

    # -- CasADi forms: each mirrors the torch method above it, line for line ------------------
    def casadi_flux_jacobian(self, xn: Any) -> tuple[Any, Any, Any]:
        """CasADi form of :meth:`flux_jacobian` on a column ``xn`` (n, 1): ``(q, lam, J)``."""
        import casadi as ca

        from icndm_mpc.nn.casadi_layers import as_numpy64

        norm = self.normalization()
        s = float(norm["x_std"].mean())
        q = (ca.DM(norm["x_mean"]) + ca.DM(norm["x_std"]) * xn) / s
        c = as_numpy64(self.flux_c)
        w = as_numpy64(self.flux_w)
        big_q = c @ c.T + float(self.metric_eps) * np.eye(self.n_states)
        th = ca.tanh(ca.mtimes(ca.DM(w), q) + ca.DM(as_numpy64(self.flux_b)))
        lam = ca.mtimes(ca.DM(big_q), q) + ca.mtimes(ca.DM(w.T), th)
        jac = ca.DM(big_q) + ca.mtimes(ca.DM(w.T), ca.mtimes(ca.diag(1 - th**2), ca.DM(w)))
        return q, lam, jac

    def _casadi_flux_field(self, xn: Any, un: Any) -> Any:
        import casadi as ca

        from icndm_mpc.nn.casadi_layers import as_numpy64, mlp_to_casadi, softplus, spd_solve

        q, lam, jac = self.casadi_flux_jacobian(xn)
        rot = as_numpy64(self.flux_rot)
        skew = rot - np.transpose(rot, (0, 2, 1))
        k = ca.DM(skew[0])
        for j in range(skew.shape[0] - 1):
            k = k + un[j] * ca.DM(skew[j + 1])
        e = ca.vertcat(un, mlp_to_casadi(self.encoder, un, "encoder"))
        rhs = (-softplus(self.flux_rho) * q + ca.mtimes(k, lam)
               + mlp_to_casadi(self.flux_gain, e, "flux_gain"))
        if self.dissipation_units:  # - grad R(lam)
            a = as_numpy64(self.diss_a)
            th = ca.tanh(ca.mtimes(ca.DM(a), lam) + ca.DM(as_numpy64(self.diss_d)))
            c = np.logaddexp(0.0, as_numpy64(self.diss_c))  # softplus of the weights, float64
            rhs = rhs - ca.mtimes(ca.DM(a.T), ca.DM(c) * th)
        dq = spd_solve(jac, rhs)  # unrolled Cholesky: expandable to SX, generates C
        norm = self.normalization()
        rate = float(np.max(norm["dx_scale"] / norm["x_std"]))
        return float(norm["x_std"].mean()) * rate * dq / ca.DM(norm["dx_scale"])

    def casadi_normalized(self, xn: Any, un: Any) -> Any:
        """CasADi form of :meth:`f_normalized` on columns ``xn`` (n, 1), ``un`` (m, 1).

        Weights become float64 constants; the result has the symbolic type of ``xn``.
        """
        import casadi as ca

        from icndm_mpc.nn.casadi_layers import as_numpy64, mlp_to_casadi

        if self.flux_units:
            return self._casadi_flux_field(xn, un)
        e = mlp_to_casadi(self.encoder, un, "encoder")
        if not self.bilinear:
            return mlp_to_casadi(self.field, ca.vertcat(xn, e), "field")
        e = ca.vertcat(mlp_to_casadi(self.skip, un, "skip"), e)
        out = mlp_to_casadi(self.field, ca.vertcat(xn, e), "field")
        phi = xn
        if self.bilinear_features:
            phi = ca.vertcat(xn, ca.tanh(mlp_to_casadi(self.features, xn, "features")))
        out = out + ca.mtimes(ca.DM(as_numpy64(self.lin)), phi)
        bil = as_numpy64(self.bil)
        for j in range(bil.shape[0]):
            out = out + e[j] * ca.mtimes(ca.DM(bil[j]), phi)
        return out

    def casadi_metric_normalized(self, z: Any) -> Any:
        """CasADi form of :meth:`metric_normalized` on a column ``z`` (n, 1): ``M`` (n, n)."""
        import casadi as ca

        from icndm_mpc.nn.casadi_layers import mlp_to_casadi

        n = self.n_states
        if self.flux_units:  # the induced metric (J D)^T (J D)
            norm = self.normalization()
            jd = ca.mtimes(self.casadi_flux_jacobian(z)[2],
                           ca.diag(ca.DM(norm["x_std"] / norm["x_std"].mean())))
            return ca.mtimes(jd.T, jd)
        vec = mlp_to_casadi(self.metric_net, z, "metric_net")
        rows = self._tril_rows.tolist()
        cols = self._tril_cols.tolist()
        entries = {(r, c): vec[k] for k, (r, c) in enumerate(zip(rows, cols, strict=True))}
        low = ca.vertcat(
            *[ca.horzcat(*[entries.get((r, c), 0) for c in range(n)]) for r in range(n)]
        )
        return ca.mtimes(low, low.T) + float(self.metric_eps) * ca.DM.eye(n)

    def metric(self, x: torch.Tensor) -> torch.Tensor:
        """The metric at physical states ``x`` (B, n), on normalised state coordinates."""
        if x.ndim != 2 or x.shape[1] != self.n_states:
            raise ShapeError(f"x: expected shape (B, {self.n_states}), got {tuple(x.shape)}")
        return self.metric_normalized((x - self.x_mean) / self.x_std)


def _fill_tril(vec: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor, n: int) -> torch.Tensor:
    """Scatter ``vec`` (B, n(n+1)/2) into lower-triangular matrices (B, n, n), vmap-safe."""
    flat = rows * n + cols
    out = vec.new_zeros(vec.shape[:-1] + (n * n,))
    out = out.index_copy(-1, flat, vec)
    return out.reshape(vec.shape[:-1] + (n, n))
