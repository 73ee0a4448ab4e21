"""Permanent-magnet synchronous motor in the rotor (dq) frame: saturating truth, nominal model,
inverter plant and closed-loop excitation for training data.

Split as gym-electric-motor splits its physical systems: :mod:`.params` (motor parameters),
:mod:`.flux` (flux maps, inductances, current derivatives, steady-state voltage),
:mod:`.integration` (Newton solve and RK4 in flux coordinates), :mod:`.models` (the
:class:`~icndm_mpc.plants.base.System` plants), :mod:`.plant` (inverter, delay, noise) and
:mod:`.excitation` (the closed-loop data collection).
"""

from icndm_mpc.plants.pmsm.excitation import excitation_draws, excite
from icndm_mpc.plants.pmsm.flux import (
    current_derivative,
    differential_inductance,
    electromagnetic_torque,
    flux_linkage,
    nominal_current_derivative,
    nominal_flux_linkage,
    steady_state_voltage,
)
from icndm_mpc.plants.pmsm.models import PMSMNominal, PMSMTruth
from icndm_mpc.plants.pmsm.params import PMSMParams
from icndm_mpc.plants.pmsm.plant import PMSMPlant, project_to_circle

__all__ = [
    "PMSMParams",
    "PMSMTruth",
    "PMSMNominal",
    "PMSMPlant",
    "flux_linkage",
    "differential_inductance",
    "current_derivative",
    "nominal_flux_linkage",
    "nominal_current_derivative",
    "project_to_circle",
    "steady_state_voltage",
    "electromagnetic_torque",
    "excite",
    "excitation_draws",
]
