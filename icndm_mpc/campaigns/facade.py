"""A controller for a motor in one call: ``icndm_mpc.make_controller``.

The motor file knows the limits (``u_max = U_dc / sqrt(3)``, ``i_max``), the sample time and the
computation delay; the controller takes them from it. A controller is named as in the
scenarios' registry (:mod:`icndm_mpc.campaigns.registry`: ``pi``, ``nominal-nmpc``,
``icndm-rti``, ...), by its algorithm alone on the given model (``nmpc``, ``rti``, ``sqp``), or
given by its settings object (``controllers/*.toml`` loaded with
:func:`~icndm_mpc.control.base.load_settings`). The RTI is one controller whatever its backend:
``backend="c"`` (the compiled sample) or ``"python"`` (the readable reference).
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any

from icndm_mpc._core.errors import ConfigError

__all__ = ["ALGORITHMS", "BACKENDS", "make_controller"]

#: Names on the given model alone (``icndm-NAME`` in the registry).
ALGORITHMS = ("nmpc", "rti", "sqp")
#: The RTI's backends.
BACKENDS = ("c", "python")


def _motor(motor: Any) -> Any:
    from icndm_mpc.plants.motor import Motor, load_motor

    return motor if isinstance(motor, Motor) else load_motor(motor)


def _model(model: Any) -> Any:
    """A prediction model from a path (exported file or checkpoint folder) or as given."""
    from icndm_mpc.campaigns.registry import user_model

    if model is None or not isinstance(model, (str, os.PathLike)):
        return model
    return user_model(model)


def _registry_name(name: str, backend: str | None) -> str:
    """``name`` in the registry's terms, the RTI's backend folded into its suffix."""
    if name in ALGORITHMS:
        name = f"icndm-{name}"
    if backend is None:
        return name
    if backend not in BACKENDS:
        raise ConfigError(f"backend: expected one of {BACKENDS}, got {backend!r}")
    base = name.removesuffix("-py")
    if not base.endswith("-rti"):
        raise ConfigError(f"backend: only an RTI has one, got it for {name!r}")
    return base + ("-py" if backend == "python" else "")


def make_controller(name_or_settings: Any, motor: Any = None, model: Any = None, *,
                    estimator: bool = True, backend: str | None = None) -> Any:
    """A controller for ``motor`` with the limits, sample time and delay of its motor file.

    Parameters
    ----------
    name_or_settings
        A registry name (``pi``, ``nominal-nmpc``, ``nominal-rti``, ``icndm-rti``, ...), an
        algorithm on ``model`` (``nmpc``, ``rti``, ``sqp``), or a settings object
        (``PISettings``, ``NMPCSettings``, ``RTISettings``, ``SQPSettings``).
    motor
        A :class:`~icndm_mpc.plants.motor.Motor` or a motor file's path (default: the shipped
        motor, ``motors/default.toml``).
    model
        The prediction model of ``icndm-*`` and of a settings object: a ``PredictionModel``,
        an exported ``.casadi`` file or a checkpoint folder (``models/pmsm_icndm`` names the
        shipped one). Without it ``icndm-*`` use the shipped ICNDM, trained on the shipped
        motor and refused for another one.
    estimator
        MPCs: with the offset-free disturbance estimator.
    backend
        RTIs: ``"c"`` (the compiled sample) or ``"python"``; default the settings'.

    Raises
    ------
    ConfigError
        On an unknown name, a backend for a controller that is not an RTI, or the shipped
        ICNDM asked for on another motor.
    """
    from icndm_mpc.campaigns.registry import (
        CONTROLLERS,
        build_controller,
        from_settings,
        standard_model_sources,
    )
    from icndm_mpc.plants.motor import DEFAULT_MOTOR, load_motor

    drive = _motor(motor)
    pm = _model(model)
    if not isinstance(name_or_settings, str):
        settings = name_or_settings
        if backend is not None:
            _registry_name("x-rti", backend)  # the same check of the value
            settings = dataclasses.replace(settings, backend=backend)
        return from_settings(settings, drive, pm, estimator if hasattr(
            settings, "disturbance_estimator") else None, name=type(settings).__name__)
    name = _registry_name(name_or_settings, backend)
    if name.startswith("icndm-") and pm is None and \
            load_motor(DEFAULT_MOTOR).params != drive.params:
        raise ConfigError(f"{name_or_settings}: the shipped ICNDM was trained on the shipped "
                          f"motor, not on {drive.name}; expected model=PATH")
    sources = standard_model_sources()
    if pm is not None:
        sources = {**sources, "icndm": lambda params: pm}
    return build_controller(name, drive, estimator, known=CONTROLLERS, models=sources)
