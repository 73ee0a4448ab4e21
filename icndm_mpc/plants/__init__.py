"""True plants: Duffing, Van der Pol, switching Lorenz, PMSM, gym-electric-motor's PMSM; the
registry :func:`get_system`."""

from __future__ import annotations

import importlib
from typing import Any

from icndm_mpc._core.errors import ConfigError
from icndm_mpc.plants.base import System, rk4_zoh

__all__ = ["SYSTEM_NAMES", "get_system", "system_class", "System", "rk4_zoh"]

#: Registry name -> (module, class, fixed constructor keywords). Modules are imported on first
#: use, so that a plant whose module is missing or broken does not break the others.
_REGISTRY: dict[str, tuple[str, str, dict[str, Any]]] = {
    "duffing": ("icndm_mpc.plants.duffing", "Duffing", {"regime": "hardening"}),
    "duffing_chaotic": ("icndm_mpc.plants.duffing", "Duffing", {"regime": "chaotic"}),
    "vanderpol": ("icndm_mpc.plants.vanderpol", "VanDerPol", {}),
    "lorenz": ("icndm_mpc.plants.lorenz", "SwitchingLorenz", {}),
    "pmsm": ("icndm_mpc.plants.pmsm", "PMSMTruth", {}),
    "pmsm_nominal": ("icndm_mpc.plants.pmsm", "PMSMNominal", {}),
    # gym-electric-motor's Cont-CC-PMSM-v0 (optional extra "gem"; imported when stepped)
    "gem": ("icndm_mpc.plants.gem", "GEMSystem", {}),
}

#: Names accepted by :func:`get_system` (and ``icndm-mpc simulate``).
SYSTEM_NAMES: tuple[str, ...] = tuple(_REGISTRY)


def system_class(name: str) -> type[System]:
    """The class registered as ``name`` (imported on first use), without building a plant.

    Raises
    ------
    ConfigError
        If ``name`` is unknown or the plant's module cannot be imported.
    """
    if name not in _REGISTRY:
        raise ConfigError(f"unknown system {name!r}; expected one of {list(SYSTEM_NAMES)}")
    module_name, class_name, _ = _REGISTRY[name]
    try:
        return getattr(importlib.import_module(module_name), class_name)
    except (ImportError, AttributeError) as exc:
        raise ConfigError(
            f"system {name!r}: expected {module_name}.{class_name}, which cannot be loaded ({exc})"
        ) from exc


def get_system(name: str, **params: Any) -> System:
    """The plant registered as ``name``, with parameters overridden by ``params``.

    Parameters
    ----------
    name
        One of :data:`SYSTEM_NAMES`.
    **params
        Parameter overrides passed to the plant's constructor (e.g. ``beta=0.0`` for Duffing,
        ``schedule_seed=3`` for Lorenz); unknown names raise :class:`ConfigError`.

    Returns
    -------
    System
        A new plant instance.

    Raises
    ------
    ConfigError
        If ``name`` is unknown, a parameter is unknown or invalid, or the plant's module cannot
        be imported.
    """
    cls = system_class(name)
    fixed = _REGISTRY[name][2]
    clash = sorted(set(params) & set(fixed))
    if clash:
        raise ConfigError(f"system {name!r}: {clash} are fixed by the name; got {params}")
    try:
        return cls(**fixed, **params)
    except ConfigError:
        raise
    except TypeError as exc:  # an unknown keyword for a constructor without **overrides
        raise ConfigError(f"system {name!r}: invalid parameters {sorted(params)} ({exc})") from exc
