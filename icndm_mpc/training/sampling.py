"""Random training data of :func:`~icndm_mpc.training.fit`: prediction windows and the
contraction loss's state/input samples, all drawn from one seeded ``numpy`` Generator."""

from __future__ import annotations

import numpy as np
import torch

from icndm_mpc.contraction import Domain
from icndm_mpc.data import Dataset
from icndm_mpc.training.config import TrainConfig

__all__ = ["Sampler"]


class Sampler:
    """Random training windows and contraction samples of one training split.

    Parameters
    ----------
    train
        The training split.
    cfg
        ``window``, ``batch_size``, ``n_contraction``, ``margin``, ``input_margin`` and
        ``sample_widening`` are used.
    domain
        The certified domain (data box widened by the margins).
    """

    def __init__(self, train: Dataset, cfg: TrainConfig, domain: Domain) -> None:
        self.train, self.cfg, self.domain = train, cfg, domain
        self.states = train.x.reshape(-1, train.n_states)
        wide = Domain.from_data(train.x, train.u, cfg.margin + cfg.sample_widening,
                                cfg.input_margin + cfg.sample_widening)
        self.x_lo, self.x_hi = np.array(wide.x_low), np.array(wide.x_high)
        self.u_lo, self.u_hi = np.array(wide.u_low), np.array(wide.u_high)
        xr = np.array(domain.x_high) - np.array(domain.x_low)
        self.jitter = cfg.margin * xr / (1.0 + 2.0 * cfg.margin)  # margin * data range

    def windows(self, rng: np.random.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``batch_size`` random windows of ``window`` samples: ``x0`` (B, n), ``u``, ``x``.

        Parameters
        ----------
        rng
            The training run's Generator.

        Returns
        -------
        x0, u, x
            float32 tensors (B, n), (B, window, m) and (B, window + 1, n).
        """
        ds, w = self.train, self.cfg.window
        i = rng.integers(0, ds.n_trajectories, self.cfg.batch_size)
        s = rng.integers(0, ds.n_steps - w + 1, self.cfg.batch_size)
        steps = s[:, None] + np.arange(w + 1)[None]
        x = ds.x[i[:, None], steps]
        u = ds.u[i[:, None], steps[:, :-1]]
        return (torch.as_tensor(x[:, 0], dtype=torch.float32),
                torch.as_tensor(u, dtype=torch.float32),
                torch.as_tensor(x, dtype=torch.float32))

    def contraction(self, rng: np.random.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """``n_contraction`` state/input samples of the contraction loss.

        Half are data states jittered by ``margin`` (clipped to the domain) with inputs uniform
        in the domain's input box; half are uniform in the widened boxes, so that the domain's
        faces are interior points of the trained region.

        Parameters
        ----------
        rng
            The training run's Generator.

        Returns
        -------
        x, u
            float32 tensors (n_contraction, n) and (n_contraction, m).
        """
        n = self.cfg.n_contraction
        half = n // 2
        lo, hi = np.array(self.domain.x_low), np.array(self.domain.x_high)
        xd = self.states[rng.integers(0, self.states.shape[0], half)]
        xd = np.clip(xd + rng.uniform(-1.0, 1.0, xd.shape) * self.jitter, lo, hi)
        xb = rng.uniform(self.x_lo, self.x_hi, (n - half, lo.size))
        ud = rng.uniform(np.array(self.domain.u_low), np.array(self.domain.u_high),
                         (half, self.domain.n_inputs))
        ub = rng.uniform(self.u_lo, self.u_hi, (n - half, self.domain.n_inputs))
        u = np.concatenate([ud, ub])
        return (torch.as_tensor(np.concatenate([xd, xb]), dtype=torch.float32),
                torch.as_tensor(u, dtype=torch.float32))
