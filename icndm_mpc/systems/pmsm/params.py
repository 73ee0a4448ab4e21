"""PMSM motor, inverter and saturation parameters (gym-electric-motor's default PMSM).

Units: currents A, voltages V, flux linkage Wb (V s), inductance H, resistance Ohm, electrical
speed rad/s, mechanical speed rpm.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from icndm_mpc._validate import from_mapping, positive
from icndm_mpc.errors import ConfigError

__all__ = ["PMSMParams", "resolve_params"]


@dataclass(frozen=True)
class PMSMParams:
    """Motor, inverter and saturation parameters (gym-electric-motor default PMSM).

    Attributes
    ----------
    p
        Pole pairs.
    l_d, l_q
        Small-signal (nominal) d/q inductances in H.
    r_s
        Stator resistance in Ohm.
    psi_p
        Permanent-magnet flux linkage in Wb.
    i_max
        Current limit (amplitude of the dq current vector) in A.
    u_dc
        DC-link voltage in V; the linear-modulation limit is ``u_dc / sqrt(3)``.
    n_max
        Speed limit in rpm (mechanical).
    i_nom, n_nom
        Nominal current (A) and speed (rpm).
    l_d_inf, i_sat_d
        d-axis saturated (large-current) differential inductance in H and knee current in A.
    l_q_inf, i_sat_q
        q-axis saturated differential inductance in H and knee current in A. The defaults
        put the incremental ``L_q`` at ``i_q = 240 A`` about 51 % below ``l_q``.
    l_cross, i_cross
        Cross-saturation: peak ``|L_dq|`` in H (reached for ``|i_q| >> i_cross``) and its knee
        current in A. The magnet flux drops by ``l_cross i_cross log cosh(i_q / i_cross)``.
    """

    p: int = 3
    l_d: float = 0.37e-3
    l_q: float = 1.2e-3
    r_s: float = 18e-3
    psi_p: float = 66e-3
    i_max: float = 400.0
    u_dc: float = 300.0
    n_max: float = 4000.0
    i_nom: float = 240.0
    n_nom: float = 3000.0
    l_d_inf: float = 0.30e-3
    i_sat_d: float = 300.0
    l_q_inf: float = 0.36e-3
    i_sat_q: float = 190.0
    l_cross: float = 0.05e-3
    i_cross: float = 200.0

    def __post_init__(self) -> None:
        if isinstance(self.p, bool) or not isinstance(self.p, int | np.integer) or self.p < 1:
            raise ConfigError(f"PMSMParams.p: expected an integer >= 1, got {self.p!r}")
        for name in ("l_d", "l_q", "r_s", "psi_p", "i_max", "u_dc", "n_max", "i_nom", "n_nom",
                     "l_d_inf", "i_sat_d", "l_q_inf", "i_sat_q", "i_cross"):
            object.__setattr__(self, name, positive(getattr(self, name), f"PMSMParams.{name}"))
        object.__setattr__(self, "l_cross",
                           positive(self.l_cross, "PMSMParams.l_cross", allow_zero=True))
        if self.l_d_inf > self.l_d:
            raise ConfigError(f"PMSMParams.l_d_inf: expected <= l_d = {self.l_d}, "
                              f"got {self.l_d_inf}")
        if self.l_q_inf > self.l_q:
            raise ConfigError(f"PMSMParams.l_q_inf: expected <= l_q = {self.l_q}, "
                              f"got {self.l_q_inf}")
        # Sufficient condition for L_diff > 0 on |i| <= 1.5 i_max: L_dd >= l_d_inf,
        # L_qq >= l_q_inf - l_cross i_d / i_cross, |L_dq| <= l_cross.
        lqq_min = self.l_q_inf - self.l_cross * 1.5 * self.i_max / self.i_cross
        if lqq_min <= 0 or self.l_d_inf * lqq_min <= self.l_cross**2:
            raise ConfigError(
                "PMSMParams: cross-saturation too strong: expected l_d_inf * (l_q_inf - "
                f"1.5 l_cross i_max / i_cross) > l_cross^2, got l_d_inf = {self.l_d_inf}, "
                f"l_q_inf - ... = {lqq_min}, l_cross = {self.l_cross}"
            )

    @property
    def u_max(self) -> float:
        """Linear-modulation voltage limit ``u_dc / sqrt(3)`` in V (amplitude of ``v_dq``)."""
        return self.u_dc / np.sqrt(3.0)

    @property
    def omega_e_max(self) -> float:
        """Electrical speed at ``n_max`` in rad/s."""
        return self.rpm_to_omega_e(self.n_max)

    @property
    def omega_e_nom(self) -> float:
        """Electrical speed at ``n_nom`` in rad/s."""
        return self.rpm_to_omega_e(self.n_nom)

    def rpm_to_omega_e(self, n: Any) -> Any:
        """Mechanical speed in rpm -> electrical speed ``p 2 pi n / 60`` in rad/s."""
        n = np.asarray(n, dtype=float) if np.ndim(n) else float(n)
        return n * (2.0 * np.pi * self.p / 60.0)

    def omega_e_to_rpm(self, omega_e: Any) -> Any:
        """Electrical speed in rad/s -> mechanical speed in rpm."""
        w = np.asarray(omega_e, dtype=float) if np.ndim(omega_e) else float(omega_e)
        return w * 60.0 / (2.0 * np.pi * self.p)

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable dict of the fields."""
        d = dataclasses.asdict(self)
        d["p"] = int(d["p"])
        return {k: (v if isinstance(v, int) else float(v)) for k, v in d.items()}


def resolve_params(params: PMSMParams | None, overrides: dict[str, Any]) -> PMSMParams:
    """``params`` (default :class:`PMSMParams`) with the fields in ``overrides`` replaced.

    Raises
    ------
    ConfigError
        For ``params`` of another type, unknown or invalid fields.
    """
    if params is not None and not isinstance(params, PMSMParams):
        raise ConfigError(f"params: expected PMSMParams or None, got {type(params).__name__}")
    base = params if params is not None else PMSMParams()
    if not overrides:
        return base
    merged = {**dataclasses.asdict(base), **overrides}
    return from_mapping(PMSMParams, merged, "PMSM parameters")
