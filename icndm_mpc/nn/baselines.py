"""The five baseline models of the benchmark, each behind the :class:`DynamicsModel` interface.

Every model is a vector field on normalised coordinates (``f_normalized(xn, un)``) built only from
:func:`icndm_mpc.nn.mlp.mlp` blocks, plain ``nn.Linear`` layers and plain parameters, so that
:mod:`icndm_mpc.export` can mirror it in CasADi. The exception is the Neural CDE, which is not an
ODE in ``x`` at all: it has its own :meth:`NeuralCDE.rollout` and cannot be exported.

All of them are trained with the same loss and budget as the ICNDM (``icndm_mpc.training.fit``);
none has a contraction term. The ``x`` seen by the networks is ``(x - x_mean) / x_std`` and the
output is scaled by ``dx_scale`` (see :class:`~icndm_mpc.nn.base.DynamicsModel`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import nn

from icndm_mpc._core.errors import ConfigError, ExportError, ShapeError
from icndm_mpc._core.validate import positive
from icndm_mpc.nn.base import DynamicsModel
from icndm_mpc.nn.mlp import ACTIVATIONS, mlp

__all__ = ["NeuralODE", "NeuralCDE", "ICODE", "ControlSynthNODE", "DNN", "BASELINES"]


def _widths(hidden: Sequence[int] | int, name: str) -> tuple[int, ...]:
    """Hidden widths as a tuple of positive ints (JSON gives lists, the CLI may give one int)."""
    values = (hidden,) if isinstance(hidden, int) else tuple(hidden)
    try:
        out = tuple(int(h) for h in values)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{name}: expected a sequence of integers, got {hidden!r}") from exc
    if any(h < 1 for h in out) or any(int(h) != h for h in values):
        raise ConfigError(f"{name}: expected integer widths >= 1, got {hidden!r}")
    return out


def _count(value: int, name: str) -> int:
    if isinstance(value, bool) or int(value) != value or int(value) < 1:
        raise ConfigError(f"{name}: expected an integer >= 1, got {value!r}")
    return int(value)


def _activation(name: str, where: str) -> str:
    if name not in ACTIVATIONS:
        raise ConfigError(f"{where}: expected one of {sorted(ACTIVATIONS)}, got {name!r}")
    return name


class NeuralODE(DynamicsModel):
    """Neural ODE with the input concatenated to the state: ``xdot = f([x, u])``.

    Adapted from Chen et al. (2018), "Neural Ordinary Differential Equations": the paper's
    autonomous field ``f(x)`` is given the held input as extra features, the common way to turn it
    into a model of a controlled plant (and the NODE row of the seed paper's Table 1). Nothing
    constrains its stability, so long open-loop rollouts may drift or diverge.

    Parameters
    ----------
    n_states, n_inputs, norm
        See :class:`~icndm_mpc.nn.base.DynamicsModel`.
    hidden
        Hidden widths of ``f``.
    activation
        Activation of ``f`` (a key of :data:`~icndm_mpc.nn.mlp.ACTIVATIONS`).
    """

    model_type = "node"

    def __init__(
        self,
        n_states: int,
        n_inputs: int,
        norm: dict[str, Any] | None = None,
        *,
        hidden: Sequence[int] = (64, 64),
        activation: str = "tanh",
    ) -> None:
        super().__init__(n_states, n_inputs, norm)
        self._hidden = _widths(hidden, "hidden")
        self._activation = _activation(activation, "activation")
        self.field = mlp(n_states + n_inputs, n_states, self._hidden, activation)

    def f_normalized(self, xn: torch.Tensor, un: torch.Tensor) -> torch.Tensor:
        return self.field(torch.cat([xn, un], dim=-1))

    def casadi_normalized(self, xn: Any, un: Any) -> Any:
        """CasADi form of :meth:`f_normalized` on columns ``xn`` (n, 1), ``un`` (m, 1)."""
        import casadi as ca

        from icndm_mpc.nn.casadi_layers import mlp_to_casadi

        return mlp_to_casadi(self.field, ca.vertcat(xn, un), "field")

    def hparams(self) -> dict[str, Any]:
        return {"hidden": list(self._hidden), "activation": self._activation}


class ICODE(DynamicsModel):
    """Input-concomitant, input-affine neural ODE: ``xdot = f0(x) + G(x) u``.

    Adapted from Li, Mei et al. (2024), "Input Concomitant Neural ODEs": ``f0`` is an MLP
    ``R^n -> R^n`` and ``G`` an MLP ``R^n -> R^(n m)`` reshaped row-major to an ``n x m`` matrix,
    so that the input enters affinely as in their control-affine form. The paper's extra
    input-augmentation dynamics are dropped because here the input is an exogenous, measured
    signal (the plant's command), not a latent one to be learned.

    Parameters
    ----------
    n_states, n_inputs, norm
        See :class:`~icndm_mpc.nn.base.DynamicsModel`.
    hidden
        Hidden widths of both ``f0`` and ``G``.
    activation
        Activation of both networks.
    """

    model_type = "icode"

    def __init__(
        self,
        n_states: int,
        n_inputs: int,
        norm: dict[str, Any] | None = None,
        *,
        hidden: Sequence[int] = (64, 64),
        activation: str = "tanh",
    ) -> None:
        super().__init__(n_states, n_inputs, norm)
        self._hidden = _widths(hidden, "hidden")
        self._activation = _activation(activation, "activation")
        self.drift = mlp(n_states, n_states, self._hidden, activation)
        self.input_gain = mlp(n_states, n_states * n_inputs, self._hidden, activation)

    def gain_matrix(self, xn: torch.Tensor) -> torch.Tensor:
        """``G(xn)``, shape (B, n, m) (row ``i`` of ``G`` is outputs ``i m .. i m + m - 1``)."""
        return self.input_gain(xn).reshape(xn.shape[0], self.n_states, self.n_inputs)

    def f_normalized(self, xn: torch.Tensor, un: torch.Tensor) -> torch.Tensor:
        return self.drift(xn) + torch.einsum("bij,bj->bi", self.gain_matrix(xn), un)

    def casadi_normalized(self, xn: Any, un: Any) -> Any:
        """CasADi form of :meth:`f_normalized` (``G`` row-major, as in :meth:`gain_matrix`)."""
        import casadi as ca

        from icndm_mpc.nn.casadi_layers import mlp_to_casadi, row_major

        n, m = self.n_states, self.n_inputs
        gain = row_major(mlp_to_casadi(self.input_gain, xn, "input_gain"), n, m)
        return mlp_to_casadi(self.drift, xn, "drift") + ca.mtimes(gain, un)

    def hparams(self) -> dict[str, Any]:
        return {"hidden": list(self._hidden), "activation": self._activation}


class ControlSynthNODE(DynamicsModel):
    """ControlSynth neural ODE: ``xdot = A0 x + sum_j A_j s_j(W_j x) + g(u)``.

    Adapted from Mei et al. (NeurIPS 2024), "ControlSynth Neural ODEs". The paper's ``u`` is a
    control term synthesised inside the model; here it is the plant's *exogenous* input (the
    recorded command), passed through a learned MLP ``g``, because the benchmark identifies a
    plant driven by known inputs. ``A0`` is a learned linear map (with a bias, which carries the
    operating-point offset); each branch ``A_j s_j(W_j x)`` is a one-hidden-layer MLP with its own
    activation ``s_j`` (the paper's sub-networks of different nonlinearity).

    Parameters
    ----------
    n_states, n_inputs, norm
        See :class:`~icndm_mpc.nn.base.DynamicsModel`.
    width
        Hidden width of every branch ``W_j``.
    activations
        One activation per branch; the number of branches is their count.
    input_hidden
        Hidden widths of the input network ``g`` (empty: ``g`` is affine, as ``B u``).
    input_activation
        Activation of ``g``.
    """

    model_type = "csode"

    def __init__(
        self,
        n_states: int,
        n_inputs: int,
        norm: dict[str, Any] | None = None,
        *,
        width: int = 64,
        activations: Sequence[str] = ("tanh", "sigmoid"),
        input_hidden: Sequence[int] = (32,),
        input_activation: str = "tanh",
    ) -> None:
        super().__init__(n_states, n_inputs, norm)
        self._width = _count(width, "width")
        if isinstance(activations, str) or len(activations) < 1:
            raise ConfigError(f"activations: expected a non-empty list, got {activations!r}")
        self._activations = tuple(_activation(a, "activations") for a in activations)
        self._input_hidden = _widths(input_hidden, "input_hidden") if input_hidden else ()
        self._input_activation = _activation(input_activation, "input_activation")
        self.linear = nn.Linear(n_states, n_states)
        self.branches = nn.ModuleList(
            mlp(n_states, n_states, (self._width,), a) for a in self._activations
        )
        self.input_net = mlp(n_inputs, n_states, self._input_hidden, input_activation)

    def f_normalized(self, xn: torch.Tensor, un: torch.Tensor) -> torch.Tensor:
        out = self.linear(xn) + self.input_net(un)
        for branch in self.branches:
            out = out + branch(xn)
        return out

    def casadi_normalized(self, xn: Any, un: Any) -> Any:
        """CasADi form of :meth:`f_normalized` on columns ``xn`` (n, 1), ``un`` (m, 1)."""
        from icndm_mpc.nn.casadi_layers import mlp_to_casadi

        out = mlp_to_casadi(self.linear, xn, "linear") + mlp_to_casadi(self.input_net, un, "input")
        for j, branch in enumerate(self.branches):
            out = out + mlp_to_casadi(branch, xn, f"branches.{j}")
        return out

    def hparams(self) -> dict[str, Any]:
        return {
            "width": self._width,
            "activations": list(self._activations),
            "input_hidden": list(self._input_hidden),
            "input_activation": self._input_activation,
        }


class DNN(DynamicsModel):
    """Differential neural network (Poznyak form): ``xdot = A x + W1 s(V1 x) + W2 phi(V2 x) u``.

    Adapted from Poznyak, Sanchez and Yu's differential neural networks as used for PMSM
    identification (2024). ``A`` is Hurwitz by construction: ``A = -(B B^T + eps I) + (S - S^T)``
    has symmetric part ``-(B B^T + eps I) < 0``, so every eigenvalue has a negative real part; the
    property survives the diagonal normalisation (``diag(d) A diag(1/s)`` is similar to
    ``diag(d/s) A``, which keeps the Lyapunov function ``x^T diag(s/d) x``). ``s`` is a sigmoid
    layer (``V1``, ``W1``), ``phi(V2 x)`` a ``k x m`` matrix of sigmoids applied to ``u`` and mapped
    by ``W2``. The original adapts ``W1, W2`` online by a Lyapunov-derived law; here all weights
    are trained by gradient on the training segment and frozen for evaluation, as for every other
    model of the benchmark.

    Parameters
    ----------
    n_states, n_inputs, norm
        See :class:`~icndm_mpc.nn.base.DynamicsModel`.
    width
        Number of sigmoid units of ``s(V1 x)``.
    input_width
        ``k``, the row count of ``phi(V2 x)``.
    eps
        Lower bound of the decay rate margin of ``A`` (``A + A^T <= -2 eps I``).
    activation
        The sigmoid-type activation of ``s`` and ``phi``.
    """

    model_type = "dnn"

    def __init__(
        self,
        n_states: int,
        n_inputs: int,
        norm: dict[str, Any] | None = None,
        *,
        width: int = 64,
        input_width: int = 16,
        eps: float = 0.01,
        activation: str = "sigmoid",
    ) -> None:
        super().__init__(n_states, n_inputs, norm)
        self._width = _count(width, "width")
        self._input_width = _count(input_width, "input_width")
        self._eps = positive(eps, "eps")
        self._activation = _activation(activation, "activation")
        n = n_states
        # A starts near -I/2 (a gentle, well-conditioned decay in normalised units).
        self.a_sym = nn.Parameter(torch.eye(n) * (0.5**0.5))
        self.a_skew = nn.Parameter(torch.zeros(n, n))
        self.v1 = nn.Linear(n, self._width)
        self.w1 = nn.Linear(self._width, n, bias=False)
        self.v2 = nn.Linear(n, self._input_width * n_inputs)
        self.w2 = nn.Linear(self._input_width, n, bias=False)
        self.act = ACTIVATIONS[activation]()

    def hurwitz_matrix(self) -> torch.Tensor:
        """``A = -(B B^T + eps I) + (S - S^T)`` on normalised coordinates, shape (n, n)."""
        eye = torch.eye(self.n_states, dtype=self.a_sym.dtype, device=self.a_sym.device)
        return -(self.a_sym @ self.a_sym.T + self._eps * eye) + (self.a_skew - self.a_skew.T)

    def input_matrix(self, xn: torch.Tensor) -> torch.Tensor:
        """``phi(V2 xn)``, shape (B, k, m)."""
        return self.act(self.v2(xn)).reshape(xn.shape[0], self._input_width, self.n_inputs)

    def f_normalized(self, xn: torch.Tensor, un: torch.Tensor) -> torch.Tensor:
        linear = xn @ self.hurwitz_matrix().T
        state = self.w1(self.act(self.v1(xn)))
        gated = torch.einsum("bkj,bj->bk", self.input_matrix(xn), un)
        return linear + state + self.w2(gated)

    def casadi_normalized(self, xn: Any, un: Any) -> Any:
        """CasADi form of :meth:`f_normalized` (``phi`` row-major, as :meth:`input_matrix`)."""
        import casadi as ca

        from icndm_mpc.nn.casadi_layers import (
            as_numpy64,
            layer_to_casadi,
            mlp_to_casadi,
            row_major,
        )

        with torch.no_grad():
            a = as_numpy64(self.hurwitz_matrix())
        hidden = layer_to_casadi(self.act, mlp_to_casadi(self.v1, xn, "v1"), "act")
        state = mlp_to_casadi(self.w1, hidden, "w1")
        phi = layer_to_casadi(self.act, mlp_to_casadi(self.v2, xn, "v2"), "act")
        gated = ca.mtimes(row_major(phi, self._input_width, self.n_inputs), un)
        return ca.mtimes(ca.DM(a), xn) + state + mlp_to_casadi(self.w2, gated, "w2")

    def hparams(self) -> dict[str, Any]:
        return {
            "width": self._width,
            "input_width": self._input_width,
            "eps": self._eps,
            "activation": self._activation,
        }


class _CDEField(nn.Module):
    """``g(z)``: hidden state -> (hidden x channels) matrix, tanh-bounded as in Kidger et al."""

    def __init__(self, hidden: int, channels: int, widths: tuple[int, ...], activation: str):
        super().__init__()
        self.hidden = hidden
        self.channels = channels
        self.net = mlp(hidden, hidden * channels, widths, activation)

    def forward(self, t: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(z)).reshape(*z.shape[:-1], self.hidden, self.channels)


class NeuralCDE(DynamicsModel):
    """Neural controlled differential equation: ``dz = g(z) dX``, ``x = r(z)``.

    Adapted from Kidger et al. (2020), "Neural Controlled Differential Equations for Irregular
    Time Series", using ``torchcde``. The control path is ``X = (t / ts, u)`` (normalised input,
    time counted in samples). The benchmark's inputs are zero-order held, so the path is the
    *rectilinear* (causal) interpolation of ``torchcde``: over each sample period time advances
    with the input held at ``u_k``, then the input jumps to ``u_{k+1}`` at fixed time. The state
    estimate ``x_{k+1}`` is read out at the end of the time segment, before the jump, so it
    depends only on ``u_0 .. u_k`` (no look-ahead). The paper classifies a whole series; here the
    readout ``r`` is applied at every sample to predict the state trajectory, and ``z0`` is lifted
    from the known initial state and input.

    A CDE is not an ODE in ``x``: :meth:`forward` and :meth:`f_normalized` raise, :meth:`rollout`
    is the model, and the model cannot be exported to CasADi. Because time is counted in samples,
    it is tied to the sample time of its training data.

    Parameters
    ----------
    n_states, n_inputs, norm
        See :class:`~icndm_mpc.nn.base.DynamicsModel`.
    latent
        Dimension of ``z``.
    hidden
        Hidden widths of ``g``.
    activation
        Activation of ``g`` (its output always passes a final ``tanh``).
    """

    model_type = "ncde"

    def __init__(
        self,
        n_states: int,
        n_inputs: int,
        norm: dict[str, Any] | None = None,
        *,
        latent: int = 32,
        hidden: Sequence[int] = (64,),
        activation: str = "tanh",
    ) -> None:
        super().__init__(n_states, n_inputs, norm)
        self._latent = _count(latent, "latent")
        self._hidden = _widths(hidden, "hidden")
        self._activation = _activation(activation, "activation")
        self.lift = nn.Linear(n_states + n_inputs, self._latent)
        self.field = _CDEField(self._latent, 1 + n_inputs, self._hidden, activation)
        self.readout = nn.Linear(self._latent, n_states)

    def _not_an_ode(self) -> NotImplementedError:
        return NotImplementedError(
            "NeuralCDE has no vector field f(x, u): it is a CDE in a latent state; "
            "use rollout(x0, u, ts) for predictions (it cannot be exported to CasADi)"
        )

    def f_normalized(self, xn: torch.Tensor, un: torch.Tensor) -> torch.Tensor:
        raise self._not_an_ode()

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        raise self._not_an_ode()

    def casadi_normalized(self, xn: Any, un: Any) -> Any:
        """No CasADi form: raises :class:`~icndm_mpc._core.errors.ExportError` (class doc)."""
        raise ExportError(
            "NeuralCDE (model type 'ncde'): expected an ODE xdot = f(x, u), got a controlled "
            "differential equation dz = g(z) dX in a latent state z; with held inputs its step "
            "depends on the latent z, not on x (z is lifted from [x0, u0] only at the start of a "
            "rollout), so no F(x, u) exists to export; use NeuralCDE.rollout instead"
        )

    def rollout(
        self, x0: torch.Tensor, u: torch.Tensor, ts: float, substeps: int = 1, method: str = "rk4"
    ) -> torch.Tensor:
        """Predict the states driven by zero-order-held inputs.

        Parameters
        ----------
        x0
            Initial states (B, n), physical units.
        u
            Inputs (B, T, m), physical units, ``u[:, k]`` held on ``[t_k, t_{k+1})``.
        ts
            Sample time in seconds (checked; time enters the path in samples).
        substeps
            Solver steps per path segment (each sample period is two segments: time, then jump).
        method
            A fixed-grid torchdiffeq method (``rk4``, ``midpoint``, ``euler``, ...).

        Returns
        -------
        torch.Tensor
            States (B, T + 1, n); entry 0 is ``x0`` itself.
        """
        import torchcde  # local: torchcde imports are slow and only this model needs them

        positive(ts, "ts")
        substeps = _count(substeps, "substeps")
        if x0.ndim != 2 or x0.shape[1] != self.n_states:
            raise ShapeError(f"x0: expected shape (B, {self.n_states}), got {tuple(x0.shape)}")
        if u.ndim != 3 or u.shape[0] != x0.shape[0] or u.shape[2] != self.n_inputs:
            raise ShapeError(
                f"u: expected shape ({x0.shape[0]}, T, {self.n_inputs}), got {tuple(u.shape)}"
            )
        batch, steps, _ = u.shape
        if steps == 0:
            return x0[:, None, :]
        xn0 = (x0 - self.x_mean) / self.x_std
        un = (u - self.u_mean) / self.u_std
        # Knots (k, u_k) for k = 0..T, the last input repeated so that the final segment exists.
        un_ext = torch.cat([un, un[:, -1:]], dim=1)
        time = torch.arange(steps + 1, dtype=un.dtype, device=un.device)
        path = torch.cat([time.expand(batch, -1)[..., None], un_ext], dim=-1)
        coeffs = torchcde.linear_interpolation_coeffs(path, rectilinear=0)
        control = torchcde.LinearInterpolation(coeffs)
        # Rectilinear knot 2k is (k, u_k), knot 2k + 1 is (k + 1, u_k): read x_{k+1} there.
        grid = torch.arange(2 * steps + 1, dtype=un.dtype, device=un.device)
        z0 = self.lift(torch.cat([xn0, un[:, 0]], dim=-1))
        z = torchcde.cdeint(
            X=control,
            func=self.field,
            z0=z0,
            t=grid,
            adjoint=False,
            method=method,
            options={"step_size": 1.0 / substeps},
        )
        xn = self.readout(z[:, 1::2])
        x = self.x_mean + self.x_std * xn
        return torch.cat([x0[:, None, :], x], dim=1)

    def hparams(self) -> dict[str, Any]:
        return {
            "latent": self._latent,
            "hidden": list(self._hidden),
            "activation": self._activation,
        }


#: ``model_type`` -> class, for the registry in :mod:`icndm_mpc.nn`.
BASELINES: dict[str, type[DynamicsModel]] = {
    cls.model_type: cls for cls in (NeuralODE, NeuralCDE, ICODE, ControlSynthNODE, DNN)
}
