"""Multilayer perceptrons built only from layers that :mod:`icndm_mpc.export` can map to CasADi."""

from __future__ import annotations

from collections.abc import Sequence

from torch import nn

from icndm_mpc._core.errors import ConfigError

__all__ = ["ACTIVATIONS", "mlp"]

#: Activation name -> torch module class. Export maps each one to the same CasADi function.
ACTIVATIONS: dict[str, type[nn.Module]] = {
    "tanh": nn.Tanh,
    "silu": nn.SiLU,
    "softplus": nn.Softplus,
    "relu": nn.ReLU,
    "sigmoid": nn.Sigmoid,
    "identity": nn.Identity,
}


def mlp(n_in: int, n_out: int, hidden: Sequence[int], activation: str = "tanh") -> nn.Sequential:
    """Build ``Linear -> act -> ... -> Linear`` as an ``nn.Sequential``.

    Parameters
    ----------
    n_in, n_out
        Input and output widths.
    hidden
        Widths of the hidden layers (may be empty: a single affine map).
    activation
        A key of :data:`ACTIVATIONS`.

    Raises
    ------
    ConfigError
        On an unknown activation or a non-positive width.
    """
    if activation not in ACTIVATIONS:
        raise ConfigError(f"activation: expected one of {sorted(ACTIVATIONS)}, got {activation!r}")
    widths = [int(n_in), *[int(h) for h in hidden], int(n_out)]
    if min(widths) < 1:
        raise ConfigError(f"layer widths: expected all >= 1, got {widths}")
    layers: list[nn.Module] = []
    for i in range(len(widths) - 1):
        layers.append(nn.Linear(widths[i], widths[i + 1]))
        if i < len(widths) - 2:
            layers.append(ACTIVATIONS[activation]())
    return nn.Sequential(*layers)
