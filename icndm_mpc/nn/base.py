"""Base class of every learned dynamics model: normalisation folded in, physical units out."""

from __future__ import annotations

from abc import abstractmethod
from typing import Any, ClassVar

import numpy as np
import torch
from torch import nn

from icndm_mpc._core.errors import ExportError, ShapeError
from icndm_mpc._core.integrate import METHODS, integrate

__all__ = ["DynamicsModel"]


class DynamicsModel(nn.Module):
    """A learned ``xdot = f(x, u)`` that takes and returns physical units.

    Subclasses implement :meth:`f_normalized`, the vector field on normalised coordinates
    ``xn = (x - x_mean) / x_std``, ``un = (u - u_mean) / u_std``, whose output is scaled back
    by ``dx_scale`` (per-state typical rate, from the training data):
    ``xdot = dx_scale * f_normalized(xn, un)``. Export to CasADi reproduces exactly this chain.

    Parameters
    ----------
    n_states, n_inputs
        Dimensions of ``x`` and ``u``.
    norm
        Mapping with ``x_mean``, ``x_std``, ``u_mean``, ``u_std``, ``dx_scale`` (arrays); identity
        normalisation when omitted.
    """

    #: Registry key written into checkpoints (``--model`` name on the CLI).
    model_type: ClassVar[str] = ""
    #: Whether the model carries a learned Riemannian metric (``metric_normalized``); only
    #: such models get the contraction losses and a learned-metric certificate.
    has_metric: ClassVar[bool] = False

    def __init__(self, n_states: int, n_inputs: int, norm: dict[str, Any] | None = None) -> None:
        super().__init__()
        self.n_states = int(n_states)
        self.n_inputs = int(n_inputs)
        norm = norm or {}
        shapes = {
            "x_mean": (n_states, 0.0),
            "x_std": (n_states, 1.0),
            "u_mean": (n_inputs, 0.0),
            "u_std": (n_inputs, 1.0),
            "dx_scale": (n_states, 1.0),
        }
        for key, (size, default) in shapes.items():
            value = np.asarray(norm.get(key, np.full(size, default)), dtype=np.float64)
            if value.shape != (size,):
                raise ShapeError(f"norm[{key!r}]: expected shape ({size},), got {value.shape}")
            self.register_buffer(key, torch.as_tensor(value, dtype=torch.float32))

    @abstractmethod
    def f_normalized(self, xn: torch.Tensor, un: torch.Tensor) -> torch.Tensor:
        """Vector field on normalised coordinates, (B, n) x (B, m) -> (B, n)."""

    def hparams(self) -> dict[str, Any]:
        """Constructor keyword arguments other than dimensions and normalisation."""
        return {}

    def weights_sha256(self) -> str:
        """SHA-256 of every tensor of the state dict (name, shape, values as float64): the
        same for the float32 model and its ``.double()`` copy; what model cards are bound to
        (:func:`icndm_mpc.control.tube.check_card_binding`)."""
        import hashlib

        h = hashlib.sha256()
        for name, v in sorted(self.state_dict().items()):
            a = v.detach().cpu().double().contiguous().numpy()
            h.update(f"{name}:{a.shape};".encode())
            h.update(a.tobytes())
        return h.hexdigest()

    def normalization(self) -> dict[str, np.ndarray]:
        """The folded-in normalisation as float64 numpy arrays."""
        keys = ("x_mean", "x_std", "u_mean", "u_std", "dx_scale")
        return {k: getattr(self, k).detach().cpu().double().numpy() for k in keys}

    def casadi_normalized(self, xn: Any, un: Any) -> Any:
        """CasADi form of :meth:`f_normalized` on columns ``xn`` (n, 1), ``un`` (m, 1).

        Subclasses that can be exported override it next to :meth:`f_normalized` (so the two
        forms cannot drift); :func:`icndm_mpc.export.to_casadi` folds in the normalisation.
        Models without one can still be exported through
        :func:`icndm_mpc.export.register_exporter`.

        Raises
        ------
        ExportError
            Here, in the base class: the model has no CasADi form.
        """
        raise ExportError(
            f"model type {self.model_type!r} ({type(self).__name__}): expected a "
            "casadi_normalized method or a registered CasADi exporter, found neither"
        )

    def forward(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``xdot`` in physical units for batched ``x`` (B, n) and ``u`` (B, m)."""
        if x.ndim != 2 or x.shape[1] != self.n_states:
            raise ShapeError(f"x: expected shape (B, {self.n_states}), got {tuple(x.shape)}")
        if u.ndim != 2 or u.shape[1] != self.n_inputs or u.shape[0] != x.shape[0]:
            raise ShapeError(
                f"u: expected shape ({x.shape[0]}, {self.n_inputs}), got {tuple(u.shape)}"
            )
        xn = (x - self.x_mean) / self.x_std
        un = (u - self.u_mean) / self.u_std
        return self.dx_scale * self.f_normalized(xn, un)

    def rollout(
        self, x0: torch.Tensor, u: torch.Tensor, ts: float, substeps: int = 1, method: str = "rk4"
    ) -> torch.Tensor:
        """Open-loop simulation with zero-order-hold inputs on a fixed grid.

        Each sample period is integrated on its own with the input held, in ``substeps`` equal
        steps, so that no solver stage ever sees the next input. ``rk4`` and ``euler`` step
        with :mod:`icndm_mpc._core.integrate` (the classical tableau the CasADi export uses, so the
        exported step is the map trained on); other methods go to torchdiffeq's fixed grid
        ``linspace(0, ts, substeps + 1)`` (its own ``rk4`` is the 3/8 rule, not used here).

        Parameters
        ----------
        x0
            Initial states, shape (B, n), physical units.
        u
            Inputs, shape (B, T, m); ``u[:, k]`` is held on ``[k ts, (k + 1) ts)``.
        ts
            Sample time in seconds.
        substeps
            Solver steps per sample period.
        method
            ``rk4`` (classical), ``euler`` or another fixed-grid torchdiffeq method
            (``midpoint``, ...).

        Returns
        -------
        torch.Tensor
            States at the sample instants, shape (B, T + 1, n).
        """

        if x0.ndim != 2 or x0.shape[1] != self.n_states:
            raise ShapeError(f"x0: expected shape (B, {self.n_states}), got {tuple(x0.shape)}")
        if u.ndim != 3 or u.shape[0] != x0.shape[0] or u.shape[2] != self.n_inputs:
            raise ShapeError(
                f"u: expected shape ({x0.shape[0]}, T, {self.n_inputs}), got {tuple(u.shape)}"
            )
        if int(substeps) < 1:
            raise ShapeError(f"substeps: expected an integer >= 1, got {substeps}")
        states = [x0]
        x = x0
        if method in METHODS:
            for k in range(u.shape[1]):
                uk = u[:, k]
                x = integrate(lambda y, _t, uk=uk: self(y, uk), x, float(ts), int(substeps),
                              method=method)
                states.append(x)
            return torch.stack(states, dim=1)
        from torchdiffeq import odeint

        grid = torch.linspace(0.0, float(ts), int(substeps) + 1, dtype=x0.dtype, device=x0.device)
        for k in range(u.shape[1]):
            uk = u[:, k]
            x = odeint(lambda _t, y, uk=uk: self(y, uk), x, grid, method=method)[-1]
            states.append(x)
        return torch.stack(states, dim=1)
