"""The certified domain: a state box times an input box, its sample, and its rated input range.

The input box of a certificate must cover the inputs the plant is rated for, not only those a
finite dataset happened to visit: :func:`rated_input_box` reads the rated ranges from a
dataset's metadata (for the PMSM ``+-u_dc / sqrt(3)`` for ``v_d``, ``v_q`` and ``+-n_max`` in
electrical rad/s for ``omega_e``) and :func:`rated_domain` / :func:`domain_from_data` widen a
data box to them.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch

from icndm_mpc._core.errors import ConfigError, ShapeError
from icndm_mpc._core.validate import as_array, positive

__all__ = ["Domain", "domain_from_data", "rated_domain", "rated_input_box"]

#: Largest box dimension whose 2^d corners are all part of :meth:`Domain.sample`.
MAX_CORNER_DIM = 10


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
        """Number of states ``n``."""
        return len(self.x_low)

    @property
    def n_inputs(self) -> int:
        """Number of inputs ``m``."""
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

    def sample(self, n: int, seed: int = 0, faces: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """``n`` points of the joint box: states (n, n_x), inputs (n, n_u).

        With ``faces`` the sample holds, in this order, every corner of the joint box (when
        its dimension is at most :data:`MAX_CORNER_DIM` and the corners are at most a quarter
        of ``n``), about a tenth of ``n`` scrambled-Sobol points spread over the ``2 d`` faces
        (one coordinate at a bound), and scrambled-Sobol points of the interior for the rest.
        Without, all ``n`` are interior Sobol points.
        """
        n = int(n)
        lo = np.array(self.x_low + self.u_low)
        hi = np.array(self.x_high + self.u_high)
        dim = lo.size
        parts = []
        if faces:
            if dim <= MAX_CORNER_DIM and 4 * 2**dim <= n:
                parts.append(np.array(list(itertools.product((0.0, 1.0), repeat=dim))))
            per_face = (n // 10) // (2 * dim)
            if per_face > 0:
                face = _sobol(dim, 2 * dim * per_face, seed + 1)
                for k in range(2 * dim):
                    face[k * per_face : (k + 1) * per_face, k // 2] = float(k % 2)
                parts.append(face)
        used = sum(p.shape[0] for p in parts)
        parts.append(_sobol(dim, n - used, seed))
        pts = lo + np.concatenate(parts)[:n] * (hi - lo)
        return pts[:, : self.n_states], pts[:, self.n_states :]

    def contains(self, x: np.ndarray) -> np.ndarray:
        """Boolean mask of states ``(..., n)`` inside the state box."""
        return np.all((x >= np.array(self.x_low)) & (x <= np.array(self.x_high)), axis=-1)

    def contains_input(self, u: np.ndarray) -> np.ndarray:
        """Boolean mask of inputs ``(..., m)`` inside the input box."""
        return np.all((u >= np.array(self.u_low)) & (u <= np.array(self.u_high)), axis=-1)

    def clip_input(self, u: np.ndarray) -> np.ndarray:
        """Inputs ``(..., m)`` clipped into the input box."""
        return np.clip(u, np.array(self.u_low), np.array(self.u_high))

    def to_json(self) -> dict[str, list[float]]:
        """The bounds as lists (inverse of :meth:`from_json`)."""
        return {k: list(v) for k, v in asdict(self).items()}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> Domain:
        """A domain from :meth:`to_json`'s dict (unknown keys are rejected)."""
        from icndm_mpc._core.validate import from_mapping

        return from_mapping(cls, data, "domain")


def _sobol(dim: int, n: int, seed: int) -> np.ndarray:
    if n <= 0:
        return np.empty((0, dim))
    engine = torch.quasirandom.SobolEngine(dim, scramble=True, seed=int(seed))
    return engine.draw(int(n), dtype=torch.float64).numpy()


def rated_input_box(meta: Mapping[str, Any]) -> dict[str, tuple[float, float]]:
    """Rated range of each input the plant's parameters fix, by input name.

    Parameters
    ----------
    meta
        Dataset metadata (``system``, ``params``, ``input_names``).

    Returns
    -------
    dict
        For a PMSM dataset (``system`` in :data:`RATED_SYSTEMS`: motor params in the meta):
        ``v_d`` and ``v_q`` in ``+-u_dc / sqrt(3)`` V and
        ``omega_e`` in ``+-n_max`` converted to electrical rad/s (``2 pi p n_max / 60``);
        empty for other systems (their data box stands).

    Raises
    ------
    ConfigError
        When the PMSM parameters are not valid :class:`~icndm_mpc.plants.pmsm.PMSMParams`.
    """
    if meta.get("system") not in RATED_SYSTEMS:
        return {}
    from icndm_mpc.plants.pmsm import PMSMParams

    try:
        p = PMSMParams(**dict(meta.get("params") or {}))
    except TypeError as exc:
        raise ConfigError(f"meta['params']: expected PMSMParams fields, got {exc}") from exc
    u_max, w_max = float(p.u_max), float(p.omega_e_max)
    return {"v_d": (-u_max, u_max), "v_q": (-u_max, u_max), "omega_e": (-w_max, w_max)}


#: Dataset ``system`` tags whose ``params`` are PMSMParams fields (the rated box applies).
RATED_SYSTEMS = ("pmsm", "pmsm_nominal", "gem")


def rated_domain(domain: Domain, meta: Mapping[str, Any], margin: float = 0.0) -> Domain:
    """``domain`` with each input box widened to cover the rated range (plus ``margin``).

    Parameters
    ----------
    domain
        A domain (e.g. :meth:`Domain.from_data` of the training data).
    meta
        Dataset metadata naming the inputs (``input_names``) and the plant (see
        :func:`rated_input_box`).
    margin
        The rated range ``[lo, hi]`` is widened to ``[lo - margin r, hi + margin r]`` with
        ``r = (hi - lo) / 2`` before the union with the domain's own bounds.

    Returns
    -------
    Domain
        Same state box; inputs ``[min(u_low, rated_lo), max(u_high, rated_hi)]``.
    """
    margin = positive(margin, "margin", allow_zero=True)
    names = list(meta.get("input_names") or [])
    rated = rated_input_box(meta)
    if rated and len(names) != domain.n_inputs:
        raise ShapeError(f"meta['input_names']: expected {domain.n_inputs} names, got {names}")
    u_low, u_high = list(domain.u_low), list(domain.u_high)
    for k, name in enumerate(names):
        if name in rated:
            lo, hi = rated[name]
            half = 0.5 * (hi - lo)
            u_low[k] = min(u_low[k], lo - margin * half)
            u_high[k] = max(u_high[k], hi + margin * half)
    return Domain(domain.x_low, domain.x_high, tuple(u_low), tuple(u_high))


def domain_from_data(
    x: np.ndarray,
    u: np.ndarray,
    meta: Mapping[str, Any],
    margin: float = 0.1,
    input_margin: float = 0.0,
) -> Domain:
    """The certified domain of a dataset: its data box, inputs widened to the rated range.

    ``rated_domain(Domain.from_data(x, u, margin, input_margin), meta, input_margin)``: the
    state box is the data's widened by ``margin``; each input spans the union of the data range
    and the rated range, both widened by ``input_margin``.
    """
    return rated_domain(Domain.from_data(x, u, margin, input_margin), meta, input_margin)
