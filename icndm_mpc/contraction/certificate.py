"""The empirical contraction certificate: barrier on a domain sample, pairs, ISS bound.

The certificate is *empirical*: the barrier is evaluated on a dense quasi-random sample of the
domain with its faces and corners (not a proof over the continuum), and the Theorem 1 and
input-to-state bounds are checked on trajectory pairs drawn over the whole domain
(:mod:`icndm_mpc.contraction.pairs`). It has three verdicts, each in the JSON:

* ``eigenvalue_test``: ``lambda_max(Psi + beta M) <= 0`` on every sample;
* ``pair_test``: Theorem 1 at the certified rate (:class:`~.checks.PairTest`);
* ``iss``: the input-to-state gains in physical units bound the simulated ones
  (:class:`~.checks.IssBound`).
"""

from __future__ import annotations

import copy
import math
import warnings
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch

from icndm_mpc._core.errors import ConfigError, ShapeError
from icndm_mpc._core.io import jsonable
from icndm_mpc._core.validate import check_int, positive
from icndm_mpc.contraction.barrier import psi, spectral_barrier, time_unit
from icndm_mpc.contraction.checks import IssBound, PairTest, iss_check, pair_test
from icndm_mpc.contraction.domain import Domain
from icndm_mpc.contraction.pairs import draw_pairs, input_groups, simulate_in_box
from icndm_mpc.nn.base import DynamicsModel

__all__ = ["COORDINATES", "Certificate", "certify"]

#: How the certificate's numbers are expressed (written into every certificate).
COORDINATES = (
    "normalised states z=(x-x_mean)/x_std and inputs v=(u-u_mean)/u_std (training statistics); "
    "rates in 1/s; Psi evaluated with time in units of t_unit=1/max(dx_scale/x_std); "
    "iss gains in physical units"
)

#: Default length of the pairs, in units of the model's time unit ``t_unit``.
PAIR_TIME_UNITS = 50.0


@dataclass(frozen=True)
class Certificate:
    """Outcome of :func:`certify` (rates in 1/s; see the module docstring).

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
        Number of domain samples of the barrier (corners and faces included).
    max_eig
        Worst ``lambda_max(Psi + beta M)`` over the samples, 1/s (must be <= 0).
    violation_fraction
        Fraction of samples with ``lambda_max(Psi + beta M) > 0``.
    max_rate
        Largest rate certified on the samples: ``min -lambda_max(M^-1/2 Psi M^-1/2)``, 1/s.
    alpha1, alpha2
        Smallest and largest eigenvalue of ``M`` (normalised states) over the samples.
    input_lipschitz
        ``L_u = max ||dz/dt / dv||_2`` over the samples, 1/s (normalised units, box-local).
    eigenvalue_passed
        No violating sample and ``beta > 0``.
    pair_test
        Theorem 1 on pairs over the domain.
    iss
        Input-to-state bound in physical units.
    passed
        All three checks passed.
    domain
        The domain, as :meth:`Domain.to_json`.
    weights_sha256
        :meth:`~icndm_mpc.nn.base.DynamicsModel.weights_sha256` of the certified model (a
        card's certificate is bound to these weights; ``""`` for a model without it).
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
    eigenvalue_passed: bool
    pair_test: PairTest
    iss: IssBound
    passed: bool
    domain: dict[str, list[float]]
    weights_sha256: str = ""

    def iss_gains(self) -> dict[str, float]:
        """``{"iss_gain_<state unit>_per_<input unit>": G}`` per group (``iss_gain_<k>``
        without units); e.g. ``iss_gain_A_per_V`` for the PMSM's voltages."""
        out = {}
        for k, grp in enumerate(self.iss.groups):
            if grp.units:
                key = "iss_gain_" + grp.units.replace("/", "_per_", 1).replace("/", "_")
            else:
                key = f"iss_gain_{k}"
            out[key] = grp.gain
        return out

    def to_json(self) -> dict[str, Any]:
        """JSON-safe dict (NaN becomes ``None``); per-check verdicts under ``eigenvalue_test``,
        ``pair_test`` and ``iss``, and the gains flat as in :meth:`iss_gains`."""
        out = asdict(self)
        out["eigenvalue_test"] = {
            "passed": self.eigenvalue_passed, "max_eig": self.max_eig,
            "violation_fraction": self.violation_fraction, "n_samples": self.n_samples,
        }
        out.update(self.iss_gains())
        return jsonable(out)

    def summary(self) -> str:
        """A few human-readable lines."""

        def mark(ok: bool) -> str:
            return "passed" if ok else "FAILED"

        pt, iss = self.pair_test, self.iss
        lines = [
            f"certificate {'PASSED' if self.passed else 'FAILED'} at beta = {self.beta:g} 1/s "
            f"({self.metric} metric)",
            f"  eigenvalue test {mark(self.eigenvalue_passed)}: worst lambda_max(Psi + beta M) "
            f"= {self.max_eig:.4g} 1/s, violations {100 * self.violation_fraction:.3g} % of "
            f"{self.n_samples} samples; certified rate {self.max_rate:.4g} 1/s",
            f"  alpha1 = {self.alpha1:.4g}, alpha2 = {self.alpha2:.4g}, "
            f"input Lipschitz L_u = {self.input_lipschitz:.4g} 1/s (normalised, box-local)",
            f"  pair test {mark(pt.passed)}: worst distance/bound {pt.ratio:.3g} at "
            f"{pt.rate_checked:.4g} 1/s ({pt.ratio_at_beta:.3g} at beta); {pt.n_pairs} pairs x "
            f"{pt.steps} steps ({pt.duration:.3g} s), coverage {100 * pt.coverage:.3g} %, "
            f"{pt.left_box} left the box, {pt.pairs_apart} moved apart, max growth "
            f"{pt.max_growth:.3g}" + (f" -- {pt.reason}" if pt.reason else ""),
        ]
        for grp in iss.groups:
            lines.append(
                f"  ISS {mark(iss.passed)} {','.join(grp.inputs)}: gain {grp.gain:.4g} "
                f"{grp.units}, observed {grp.observed_gain:.4g} (ratio {grp.ratio:.3g})"
            )
        lines += [f"  ISS bound: {iss.holds_on}", f"  coordinates: {self.coordinates}"]
        return "\n".join(lines)


def _barrier_stats(
    model: DynamicsModel, x: np.ndarray, u: np.ndarray, beta: float, chunk: int,
    groups: tuple[tuple[int, ...], ...],
) -> dict[str, Any]:
    """Barrier, rates, metric bounds (normalised and physical) and ISS input norms."""
    t_unit = time_unit(model)
    s = model.x_std.detach().double()
    ustd = model.u_std.detach().double()
    lam, rate, a1, a2, a1x, a2x, lu = [], [], math.inf, 0.0, math.inf, 0.0, 0.0
    mb = np.zeros(len(groups))
    for i in range(0, x.shape[0], chunk):
        xb = torch.as_tensor(x[i : i + chunk], dtype=torch.float64)
        ub = torch.as_tensor(u[i : i + chunk], dtype=torch.float64)
        with torch.no_grad():
            p, m, b = psi(model, xb, ub)
        lam.append(spectral_barrier(p, m, beta * t_unit))
        chol = torch.linalg.cholesky(m)
        w = torch.linalg.solve_triangular(chol, p, upper=False)
        w = torch.linalg.solve_triangular(chol, w.transpose(-1, -2), upper=False)
        rate.append(-torch.linalg.eigvalsh(0.5 * (w + w.transpose(-1, -2)))[:, -1])
        ev = torch.linalg.eigvalsh(m)
        a1, a2 = min(a1, float(ev[:, 0].min())), max(a2, float(ev[:, -1].max()))
        evx = torch.linalg.eigvalsh(m / (s[:, None] * s[None, :]))
        a1x, a2x = min(a1x, float(evx[:, 0].min())), max(a2x, float(evx[:, -1].max()))
        lu = max(lu, float(torch.linalg.matrix_norm(b, ord=2).max()))
        for k, grp in enumerate(groups):
            bg = b[:, :, list(grp)] / ustd[list(grp)]  # d(dz/dtau)/du, physical inputs
            q = bg.transpose(-1, -2) @ m @ bg
            top = torch.linalg.eigvalsh(0.5 * (q + q.transpose(-1, -2)))[:, -1]
            mb[k] = max(mb[k], math.sqrt(max(float(top.max()), 0.0)) / t_unit)
    return {"lam": torch.cat(lam).numpy() / t_unit, "rate": torch.cat(rate).numpy() / t_unit,
            "a1": a1, "a2": a2, "a1x": a1x, "a2x": a2x, "lu": lu / t_unit, "mb": mb}


def _labels(meta: Mapping[str, Any], groups: tuple[tuple[int, ...], ...], m: int):
    """Input names and ``state unit/input unit`` strings per group, from dataset metadata."""
    names = list(meta.get("input_names") or [str(k) for k in range(m)])
    iu = list(meta.get("input_units") or [])
    su = set(meta.get("state_units") or [])
    out = []
    for grp in groups:
        gu = {iu[k] for k in grp} if len(iu) == m else set()
        units = f"{next(iter(su))}/{next(iter(gu))}" if len(su) == 1 and len(gu) == 1 else ""
        out.append((tuple(names[k] for k in grp), units))
    return tuple(out)


def _check_args(model: DynamicsModel, domain: Domain, n_samples: int, n_pairs: int,
                n_segments: int, min_coverage: float) -> None:
    if domain.n_states != model.n_states or domain.n_inputs != model.n_inputs:
        raise ShapeError(
            f"domain: expected {model.n_states} states and {model.n_inputs} inputs (the model's), "
            f"got {domain.n_states} and {domain.n_inputs}"
        )
    for name, val in (("n_samples", n_samples), ("n_pairs", n_pairs),
                      ("n_segments", n_segments)):
        check_int(val, name, 1)
    if not 0.0 <= min_coverage <= 1.0:
        raise ConfigError(f"min_coverage: expected a fraction in [0, 1], got {min_coverage!r}")


def certify(
    model: DynamicsModel,
    domain: Domain,
    beta: float,
    ts: float,
    *,
    n_samples: int = 20000,
    n_pairs: int = 32,
    horizon: int | None = None,
    duration: float | None = None,
    meta: Mapping[str, Any] | None = None,
    n_segments: int = 1,
    input_perturbation: float = 0.005,
    min_coverage: float = 0.5,
    substeps: int = 1,
    seed: int = 0,
    chunk: int = 4096,
    inputs: np.ndarray | None = None,
    states: np.ndarray | None = None,
) -> Certificate:
    """Empirical contraction certificate of ``model`` on ``domain`` at rate ``beta``.

    Parameters
    ----------
    model
        Any dynamics model; evaluated on a float64 copy (the argument is not changed).
    domain
        State box times input box (physical units); see
        :func:`~icndm_mpc.contraction.domain.domain_from_data` for one covering the rated
        input range.
    beta
        Contraction rate to certify, 1/s (> 0).
    ts
        Sample time of the trajectory-pair simulations, s.
    n_samples
        Samples of the domain for the barrier (corners and faces included).
    n_pairs
        Trajectory pairs (module :mod:`~icndm_mpc.contraction.pairs`).
    horizon, duration
        Length of each pair: ``duration`` seconds when given, else the longer of ``horizon``
        samples and ``PAIR_TIME_UNITS`` time units ``t_unit`` (long enough for a
        non-contracting model's growth to show).
    meta
        Dataset metadata (``exogenous_inputs``, ``input_names``, ``state_units``,
        ``input_units``): which trailing inputs are exogenous (held per pair, stratified,
        their own ISS gain) and the gains' units. Defaults to ``model.meta`` when the model
        has one (:func:`~icndm_mpc.training.load_model`), else no exogenous inputs.
    n_segments
        Piecewise-constant segments of the actuated inputs per pair.
    input_perturbation
        ISS members: input offset as a fraction of each input's range.
    min_coverage
        The pair test fails when fewer (pair, sample) than this fraction stay in the box.
    substeps
        Solver steps per sample.
    seed
        Seed of the samples, pairs and offsets.
    chunk
        Samples per batch of the barrier evaluation.
    inputs, states
        Deprecated and ignored (recorded pairs, in one speed band, did not test the domain).

    Returns
    -------
    Certificate
    """
    beta = positive(beta, "beta")
    ts = positive(ts, "ts")
    _check_args(model, domain, n_samples, n_pairs, n_segments, min_coverage)
    if inputs is not None or states is not None:
        warnings.warn("certify: inputs/states are ignored; pairs are drawn over the domain",
                      DeprecationWarning, stacklevel=2)
    meta = meta if meta is not None else (getattr(model, "meta", None) or {})
    n_exo = len(meta.get("exogenous_inputs") or [])
    if n_exo > model.n_inputs:
        raise ShapeError(f"meta: {n_exo} exogenous inputs for a model of {model.n_inputs}")
    m64 = copy.deepcopy(model).double().eval()
    t_unit = time_unit(m64)
    if duration is not None:
        steps = max(1, math.ceil(positive(duration, "duration") / ts))
    else:
        steps = max(check_int(horizon, "horizon", 1) if horizon is not None else 1,
                    math.ceil(PAIR_TIME_UNITS * t_unit / ts))
    groups = input_groups(model.n_inputs, n_exo)
    xs, us = domain.sample(n_samples, seed)
    st = _barrier_stats(m64, xs, us, beta, chunk, groups)
    max_rate = float(st["rate"].min())
    rng = np.random.default_rng(seed)
    pairs = draw_pairs(m64, domain, int(n_pairs), steps, n_exo, rng, int(n_segments),
                       positive(input_perturbation, "input_perturbation"))
    pairs, members, pulls = simulate_in_box(m64, pairs, domain, ts,
                                            check_int(substeps, "substeps", 1))
    ta, tb, tcs = members[0], members[1], tuple(members[2:])
    std = m64.x_std.detach().numpy()
    pt = pair_test(ta, tb, domain, std, math.sqrt(st["a2"] / st["a1"]), beta, max_rate, ts,
                   min_coverage, pairs.u[..., model.n_inputs - n_exo :], pulls)
    gains = (2.0 * st["mb"] / (max_rate * math.sqrt(st["a1x"])) if max_rate > 0
             else np.full(len(groups), math.nan))
    iss = iss_check(ta, tcs, pairs.u, pairs.offsets, groups, gains,
                    _labels(meta, groups, model.n_inputs), domain, max_rate,
                    math.sqrt(st["a2x"] / st["a1x"]))
    viol = float(np.mean(st["lam"] > 0.0))
    return Certificate(
        beta=beta, coordinates=COORDINATES, time_unit=t_unit,
        metric="learned" if model.has_metric else "identity", n_samples=int(n_samples),
        max_eig=float(st["lam"].max()), violation_fraction=viol, max_rate=max_rate,
        alpha1=st["a1"], alpha2=st["a2"], input_lipschitz=st["lu"],
        eigenvalue_passed=viol == 0.0, pair_test=pt, iss=iss,
        passed=bool(viol == 0.0 and pt.passed and iss.passed), domain=domain.to_json(),
        weights_sha256=model.weights_sha256() if hasattr(model, "weights_sha256") else "",
    )
