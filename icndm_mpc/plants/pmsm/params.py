"""PMSM motor, inverter and saturation parameters (gym-electric-motor's default PMSM).

Units: currents A, voltages V, flux linkage Wb (V s), inductance H, resistance Ohm, electrical
speed rad/s, mechanical speed rpm.

Saturation is *relative* to the motor by default: a saturation field left out (``None``) is the
shipped motor's ratio applied to this motor's own ``l_d``, ``l_q`` and ``i_max``
(:data:`SATURATION_RATIOS`), so that any motor's data are accepted. For the shipped motor this
reproduces its absolute values bit for bit. A motor without saturation data is
``PMSMParams(..., **no_saturation(l_d, l_q, i_max))`` (what a motor file without a
``[saturation]`` table gives).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np

from icndm_mpc._core.errors import ConfigError
from icndm_mpc._core.validate import from_mapping, positive

__all__ = ["PMSMParams", "resolve_params", "no_saturation", "scaled_default",
           "SATURATION_FIELDS", "SATURATION_RATIOS", "SHIPPED"]

#: The shipped motor (``motors/default.toml``): motor fields and absolute saturation values.
SHIPPED: dict[str, float] = {
    "p": 3, "l_d": 0.37e-3, "l_q": 1.2e-3, "r_s": 18e-3, "psi_p": 66e-3, "i_max": 400.0,
    "u_dc": 300.0, "n_max": 4000.0, "i_nom": 240.0, "n_nom": 3000.0,
    "l_d_inf": 0.30e-3, "i_sat_d": 300.0, "l_q_inf": 0.36e-3, "i_sat_q": 190.0,
    "l_cross": 0.05e-3, "i_cross": 200.0,
}
#: Saturation field -> the motor field it is relative to.
SATURATION_FIELDS: dict[str, str] = {
    "l_d_inf": "l_d", "i_sat_d": "i_max", "l_q_inf": "l_q", "i_sat_q": "i_max",
    "l_cross": "l_q", "i_cross": "i_max",
}


def scaled_default(value: float, reference: float, shipped_reference: float) -> float:
    """``value * (reference / shipped_reference)``: a shipped absolute ``value`` scaled to a
    motor whose ``reference`` (``l_d``, ``u_max``, ...) is ``shipped_reference`` on the shipped
    motor.

    Written in this order (not ``reference * ratio``), the shipped motor gets ``value`` bit for
    bit: ``reference / shipped_reference`` is exactly 1.0 there, while a float64 ratio
    ``r`` with ``shipped_reference * r == value`` need not exist.
    """
    return value * (reference / shipped_reference)


#: Saturation field -> its ratio to :data:`SATURATION_FIELDS`' motor field on the shipped
#: motor (for reading; the defaults are computed by :func:`scaled_default`).
SATURATION_RATIOS: dict[str, float] = {
    k: SHIPPED[k] / SHIPPED[base] for k, base in SATURATION_FIELDS.items()
}


def _default(name: str, base_value: float) -> float:
    """The relative default of saturation field ``name`` for a motor field value."""
    return scaled_default(SHIPPED[name], base_value, SHIPPED[SATURATION_FIELDS[name]])


def no_saturation(l_d: float, l_q: float, i_max: float) -> dict[str, float]:
    """Saturation fields of a motor with constant inductances (no saturation).

    ``l_d_inf = l_d``, ``l_q_inf = l_q`` and ``l_cross = 0`` make the log-cosh and cross terms
    of the co-energy vanish; the knee currents are then irrelevant and set to ``i_max``.
    """
    return {"l_d_inf": l_d, "l_q_inf": l_q, "l_cross": 0.0,
            "i_sat_d": i_max, "i_sat_q": i_max, "i_cross": i_max}


def _problems(p: PMSMParams, bad: set[str]) -> list[str]:
    """The relations between the fields of ``p`` that fail, among the fields not in ``bad``."""
    out = []
    pairs = (("l_d_inf", "l_d"), ("l_q_inf", "l_q"), ("i_nom", "i_max"), ("n_nom", "n_max"))
    for name, limit in pairs:
        v, b = getattr(p, name), getattr(p, limit)
        if not {name, limit} & bad and v > b:
            out.append(f"{name}: expected <= {limit} = {b:g}, got {v:g}")
    if not out and not bad & {*SATURATION_FIELDS, "i_max"}:
        # Sufficient condition for L_diff > 0 on |i| <= 1.5 i_max: L_dd >= l_d_inf,
        # L_qq >= l_q_inf - l_cross i_d / i_cross, |L_dq| <= l_cross.
        lqq_min = p.l_q_inf - p.l_cross * 1.5 * p.i_max / p.i_cross
        if lqq_min <= 0 or p.l_d_inf * lqq_min <= p.l_cross**2:
            out.append("cross-saturation too strong: expected l_d_inf * (l_q_inf - "
                       f"1.5 l_cross i_max / i_cross) > l_cross^2, got l_d_inf = {p.l_d_inf:g}, "
                       f"l_q_inf - ... = {lqq_min:g}, l_cross = {p.l_cross:g}")
    return out


@dataclass(frozen=True)
class PMSMParams:
    """Motor, inverter and saturation parameters (default: gym-electric-motor's default PMSM).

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
        Nominal current (A, ``<= i_max``) and speed (rpm, ``<= n_max``).
    l_d_inf, i_sat_d
        d-axis saturated (large-current) differential inductance in H (``<= l_d``) and knee
        current in A.
    l_q_inf, i_sat_q
        q-axis saturated differential inductance in H (``<= l_q``) and knee current in A. The
        shipped values put the incremental ``L_q`` at ``i_q = 240 A`` about 51 % below ``l_q``.
    l_cross, i_cross
        Cross-saturation: peak ``|L_dq|`` in H (reached for ``|i_q| >> i_cross``) and its knee
        current in A. The magnet flux drops by ``l_cross i_cross log cosh(i_q / i_cross)``.

    Notes
    -----
    A saturation field left at ``None`` becomes the shipped motor's value scaled by this motor's
    ``l_d``, ``l_q`` or ``i_max`` (:data:`SATURATION_FIELDS`, :func:`scaled_default`): the
    shipped ratio ``SATURATION_RATIOS[name]`` applied to this motor. Every problem of the fields is
    reported in one :class:`~icndm_mpc._core.errors.ConfigError`.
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
    l_d_inf: float | None = None
    i_sat_d: float | None = None
    l_q_inf: float | None = None
    i_sat_q: float | None = None
    l_cross: float | None = None
    i_cross: float | None = None

    def __post_init__(self) -> None:
        errors: dict[str, str] = {}  # field -> its problem
        if isinstance(self.p, bool) or not isinstance(self.p, int | np.integer) or self.p < 1:
            errors["p"] = f"p: expected an integer >= 1, got {self.p!r}"
        for name in ("l_d", "l_q", "r_s", "psi_p", "i_max", "u_dc", "n_max", "i_nom", "n_nom"):
            self._set_positive(name, errors)
        for name, base in SATURATION_FIELDS.items():
            if getattr(self, name) is not None:
                self._set_positive(name, errors, allow_zero=name == "l_cross")
            elif base not in errors:  # the shipped ratio applied to this motor's value
                object.__setattr__(self, name, _default(name, getattr(self, base)))
            else:  # no default from an invalid base (its own message says why)
                errors[name] = ""
        errors = [e for e in errors.values() if e] + _problems(self, set(errors))
        if errors:
            raise ConfigError(f"PMSMParams: {len(errors)} problem(s): " + "; ".join(errors))

    def _set_positive(self, name: str, errors: dict[str, str], allow_zero: bool = False) -> None:
        """Convert field ``name`` with :func:`positive`; its message into ``errors`` if bad."""
        try:
            object.__setattr__(self, name, positive(getattr(self, name), name,
                                                    allow_zero=allow_zero))
        except ConfigError as exc:
            errors[name] = str(exc)

    @property
    def u_max(self) -> float:
        """Linear-modulation voltage limit ``u_dc / sqrt(3)`` in V (amplitude of ``v_dq``)."""
        return self.u_dc / np.sqrt(3.0)

    @property
    def saturated(self) -> bool:
        """Whether the flux map saturates (``l_cross > 0`` or an inductance falls with current)."""
        return bool(self.l_cross > 0 or self.l_d_inf < self.l_d or self.l_q_inf < self.l_q)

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
        """JSON-serialisable dict of the fields (saturation resolved to absolute values)."""
        d = dataclasses.asdict(self)
        d["p"] = int(d["p"])
        return {k: (v if isinstance(v, int) else float(v)) for k, v in d.items()}


def resolve_params(params: PMSMParams | None, overrides: dict[str, Any]) -> PMSMParams:
    """``params`` (default :class:`PMSMParams`) with the fields in ``overrides`` replaced.

    A saturation field that ``params`` holds at its relative default stays relative: when an
    override changes ``l_d``, ``l_q`` or ``i_max``, it is derived again from the new value
    (``resolve_params(None, {"l_d": 107e-6})`` is a valid motor).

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
    for name, ref in SATURATION_FIELDS.items():
        relative = getattr(base, name) == _default(name, getattr(base, ref))
        if name not in overrides and ref in overrides and relative:
            merged[name] = None
    return from_mapping(PMSMParams, merged, "PMSM parameters")
