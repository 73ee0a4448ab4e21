"""The controller registry of the closed-loop scenarios: a name -> a ready controller.

A controller name is ``MODEL-ALGORITHM`` (``icndm-nmpc``, ``icndm-rti``, ``nominal-nmpc``,
``nominal-rti``, ``node-nmpc``, ``oracle-nmpc``, ``icndm-rti-py``, ``icndm-sqp``) or ``pi``; the
label ``NAME-noest`` is the same MPC without the offset-free disturbance estimator. Settings
come from ``controllers/*.toml`` (``nmpc.toml``, ``rti.toml``, ``pi.toml``); the prediction
model comes from a *model source* (a callable ``PMSMParams -> PredictionModel``) by its
``MODEL`` prefix:

- ``icndm``, ``node``: the shipped trained models ``models/pmsm_icndm`` and ``models/pmsm_node``
  (loaded with :func:`~icndm_mpc.training.load_model` and exported with
  :func:`~icndm_mpc.export.to_casadi`),
- ``nominal``: the constant-inductance physics model (:class:`PMSMNominal`),
- ``oracle``: the truth plant's own model (:class:`PMSMTruth`, what a perfect model gives).

A scenario with other models (the GEM scenario's exported ICNDM) passes its own sources.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from icndm_mpc._core.errors import ConfigError
from icndm_mpc._core.resources import RESOURCES, shipped_name
from icndm_mpc.control.base import Controller, load_settings
from icndm_mpc.control.compiled.backends import make_rti
from icndm_mpc.control.mpc import NMPC
from icndm_mpc.control.pi import PIController
from icndm_mpc.control.plausibility import for_drive as speed_screen_for
from icndm_mpc.control.settings import NMPCSettings, PISettings, RTISettings
from icndm_mpc.plants.motor import Motor
from icndm_mpc.plants.pmsm import PMSMNominal, PMSMParams, PMSMTruth

__all__ = [
    "CONTROLLERS",
    "CONTROLLER_FILES",
    "MAIN_CONTROLLERS",
    "MODEL_DIRS",
    "NOEST_SUFFIX",
    "ModelSource",
    "available_controllers",
    "build_controller",
    "controller_label",
    "from_settings",
    "model_identity",
    "model_inverter",
    "parse_label",
    "shipped_model",
    "standard_model_sources",
    "user_model",
]

#: Settings files of the controllers (package data).
CONTROLLER_FILES = RESOURCES / "controllers"
#: Folders of the shipped trained models by model prefix.
MODEL_DIRS: dict[str, Path] = {"icndm": RESOURCES / "models" / "pmsm_icndm",
                               "node": RESOURCES / "models" / "pmsm_node"}
#: The controllers of the main scenario (``scenarios/pmsm_tracking.py``), in report order: the
#: compiled RTI solves its QP with DAQP, ``icndm-rti-py`` (the Python reference) with OSQP.
MAIN_CONTROLLERS = ("icndm-nmpc", "icndm-rti", "icndm-rti-py", "nominal-nmpc", "node-nmpc",
                    "pi", "oracle-nmpc")
#: Every controller the registry builds with the standard model sources: the main ones plus
#: ``nominal-rti`` (the RTI on the physics model, useful while no trained model is shipped).
CONTROLLERS = (*MAIN_CONTROLLERS, "nominal-rti", "icndm-sqp", "nominal-sqp")
#: Label suffix of a run without the disturbance estimator.
NOEST_SUFFIX = "-noest"
#: ``rti``: the RTI of ``rti.toml`` (its ``backend``: the compiled sample of
#: icndm_mpc.control.compiled
#: by default); ``rti-py``: the same settings on the Python reference (``backend = "python"``);
#: ``sqp``: the compiled RTI iterated to a tolerance.
_ALGORITHMS = ("nmpc", "rti", "rti-py", "sqp")

#: A prediction model for the controllers, built from the nominal motor parameters.
ModelSource = Callable[[PMSMParams], Any]


def shipped_model(folder: str | Path) -> Any:
    """The trained model in ``folder`` exported to CasADi in float64, with the certificate and
    model-error bound of its card (what ``current_tightening`` needs).

    Raises
    ------
    ConfigError
        When the card's certificate or model-error bound names other weights than the folder's
        (:func:`~icndm_mpc.control.tube.check_card_binding`, both hashes named): a scenario
        never reports a model under another model's card.
    """
    from icndm_mpc.control.tube import attach_card, check_card_binding
    from icndm_mpc.export import to_casadi
    from icndm_mpc.training import load_model  # torch: only when a neural model is asked for

    model = to_casadi(load_model(folder).double())
    if not (Path(folder) / "card.json").is_file():
        return model
    model = attach_card(model, folder)
    check_card_binding(model.card, model, require=False)  # a recorded hash must match
    return model


def model_inverter(folder: str | Path) -> Any:
    """The inverter behind which the model in ``folder`` was trained and calibrated: its
    training data's record (``model.json``'s ``dataset_meta``,
    :func:`~icndm_mpc.plants.pmsm.inverter.recorded_inverter`), ``None`` for data that acted
    as commanded, the typical inverter where the record says nothing. A check of the model's
    own calibration (its tube, its monitor, its closed-loop calibration data) runs the truth
    plant behind it."""
    from icndm_mpc.plants.pmsm.inverter import TYPICAL, recorded_inverter

    info = Path(folder) / "model.json"
    meta = json.loads(info.read_text()).get("dataset_meta") if info.is_file() else None
    return recorded_inverter(meta, default=TYPICAL)


def user_model(path: str | Path) -> Any:
    """A user's model: an exported CasADi file (``icndm-mpc export``, loaded with CasADi only)
    or a checkpoint folder (exported here in float64); ``models/NAME`` names a shipped one
    where no such local path exists."""
    from icndm_mpc._core.resources import resolve

    path = resolve(path)
    if path.is_dir():
        return shipped_model(path)
    if not path.is_file():
        raise ConfigError(f"--model: expected an exported model file (.casadi) or a checkpoint "
                          f"folder, got no such path {path}")
    from icndm_mpc.export import load_prediction_model

    return load_prediction_model(path)


def standard_model_sources(model: str | Path | None = None) -> dict[str, ModelSource]:
    """Model sources of the PMSM scenarios by model prefix (module docstring); ``model`` (a
    path, see :func:`user_model`) replaces the shipped ICNDM of ``icndm-*``."""
    from icndm_mpc.export import to_casadi

    icndm = MODEL_DIRS["icndm"] if model is None else model
    return {
        "icndm": lambda params: user_model(icndm),
        "node": lambda params: shipped_model(MODEL_DIRS["node"]),
        "nominal": lambda params: to_casadi(PMSMNominal(params)),
        "oracle": lambda params: to_casadi(PMSMTruth(params)),
    }


def controller_label(name: str, estimator: bool = True) -> str:
    """The run label: ``name``, or ``NAME-noest`` without the estimator."""
    return name if estimator else f"{name}{NOEST_SUFFIX}"


def parse_label(label: str) -> tuple[str, bool]:
    """``(name, estimator on)`` of a run label (inverse of :func:`controller_label`)."""
    if label.endswith(NOEST_SUFFIX):
        return label[: -len(NOEST_SUFFIX)], False
    return label, True


def _for_drive(settings: Any, motor: Any, name: str) -> Any:
    """``settings`` with the sample time and delay of ``motor`` (a Motor, or ``None``: as is)."""
    if motor is None:
        return settings
    if isinstance(settings, PISettings):
        return dataclasses.replace(settings, ts=motor.ts, delay_steps=motor.delay_steps)
    if motor.delay_steps > 1:
        raise ConfigError(f"controller {name!r}: expected a motor delay_steps of 0 or 1 (the MPC "
                          f"compensates at most one sample), got {motor.delay_steps}")
    return dataclasses.replace(settings, ts=motor.ts, delay_compensation=motor.delay_steps == 1)


def build_controller(
    name: str,
    params: Any,
    estimator: bool = True,
    *,
    known: Sequence[str] = CONTROLLERS,
    models: Mapping[str, ModelSource] | None = None,
    settings_dir: str | Path = CONTROLLER_FILES,
    deadtime: bool = True,
) -> Controller:
    """A controller by name with the settings in ``settings_dir/*.toml``.

    Parameters
    ----------
    name
        One of ``known`` (``pi`` or ``MODEL-ALGORITHM``, module docstring).
    params
        Nominal motor parameters (``PMSMParams``): the limits ``u_max``, ``i_max``, the PI
        design and the physics models; or a :class:`~icndm_mpc.plants.motor.Motor` (a motor file),
        whose ``ts`` and ``delay_steps`` also replace those of the settings files (PI: its
        design sample time and delay; MPC: ``ts`` and ``delay_compensation``).
    estimator
        MPCs only: with the offset-free disturbance estimator (the PI has none).
    known
        The names this scenario offers (default: :data:`CONTROLLERS`).
    models
        Model sources by prefix (default: :func:`standard_model_sources`).
    settings_dir
        Folder of ``nmpc.toml``, ``rti.toml``, ``pi.toml`` (and ``deadtime.toml``).
    deadtime
        Whether physics-model controllers get the dead-time compensation of ``deadtime.toml``
        for the motor's inverter (false for a plant without the motor file's inverter).

    Raises
    ------
    ConfigError
        On a name outside ``known`` or without a model source.
    """
    if name not in known:
        raise ConfigError(f"controller: expected one of {tuple(known)}, got {name!r}")
    settings_dir = Path(settings_dir)
    motor = params if isinstance(params, Motor) else None
    params = motor.params if motor is not None else params
    if not isinstance(params, PMSMParams):
        raise ConfigError(f"controller {name!r}: expected PMSMParams or a Motor, got "
                          f"{type(params).__name__}")
    if name == "pi":
        pi = load_settings(PISettings, settings_dir / "pi.toml")
        return _compensated(PIController(params, _for_drive(pi, motor, name)), name, motor,
                            params, settings_dir, deadtime, None)
    prefix, _, algorithm = name.partition("-")
    sources = standard_model_sources() if models is None else models
    if algorithm not in _ALGORITHMS or prefix not in sources:
        raise ConfigError(f"controller {name!r}: expected MODEL-ALGORITHM with MODEL in "
                          f"{sorted(sources)} and ALGORITHM in {_ALGORITHMS}")
    model = sources[prefix](params)
    if algorithm in ("rti", "rti-py"):
        settings = load_settings(RTISettings, settings_dir / "rti.toml")
        if algorithm == "rti-py":
            settings = dataclasses.replace(settings, backend="python")
    elif algorithm == "sqp":
        from icndm_mpc.control.settings import SQPSettings

        settings = load_settings(SQPSettings, settings_dir / "sqp.toml")
    else:
        settings = load_settings(NMPCSettings, settings_dir / "nmpc.toml")
    ctrl = from_settings(settings, motor if motor is not None else params, model, estimator,
                         name=name)
    return _compensated(ctrl, name, motor, params, settings_dir, deadtime, model)


def from_settings(settings: Any, motor: Any, model: Any = None, estimator: bool | None = None,
                  *, name: str = "controller") -> Controller:
    """The controller of a settings object for a motor: PI (:class:`PISettings`), NMPC
    (:class:`NMPCSettings`), RTI (:class:`RTISettings`, its ``backend``) or converged SQP
    (``SQPSettings``) on ``model``, with the limits ``u_max``, ``i_max`` of the motor and (for a
    :class:`~icndm_mpc.plants.motor.Motor`) its sample time and delay.

    Parameters
    ----------
    settings
        The controller's settings.
    motor
        A :class:`~icndm_mpc.plants.motor.Motor` or ``PMSMParams``.
    model
        The prediction model (``PredictionModel``) of an MPC; unused by the PI.
    estimator
        MPCs: the offset-free disturbance estimator on or off (``None``: as ``settings``).
    name
        The controller's name in messages.

    Raises
    ------
    ConfigError
        On settings of another type, or an MPC without a model.
    """
    from icndm_mpc.control.settings import SQPSettings

    params = motor.params if isinstance(motor, Motor) else motor
    drive = motor if isinstance(motor, Motor) else None
    if isinstance(settings, PISettings):
        return PIController(params, _for_drive(settings, drive, name))
    if isinstance(settings, SQPSettings):
        from icndm_mpc.control.compiled import CompiledSQPController

        cls: Any = CompiledSQPController
    elif isinstance(settings, RTISettings):
        cls = make_rti
    elif isinstance(settings, NMPCSettings):
        cls = NMPC
    else:
        raise ConfigError(f"{name}: expected PISettings, NMPCSettings, RTISettings or "
                          f"SQPSettings, got {type(settings).__name__}")
    if model is None:
        raise ConfigError(f"{name}: expected a prediction model for {type(settings).__name__}, "
                          "got none")
    settings = _for_drive(settings, drive, name)
    if estimator is not None:
        settings = dataclasses.replace(settings, disturbance_estimator=estimator)
    # the speed screen's limit from the motor, its rate bound from the motor file's mechanics
    settings = speed_screen_for(settings, drive if drive is not None else params)
    return cls(model, settings, params.u_max, params.i_max)


#: Model prefixes that get the dead-time compensation (physics models, which hold no
#: inverter; the learned ones learn it from data), besides the PI.
COMPENSATED = ("nominal", "oracle")


def _compensated(ctrl: Controller, name: str, motor: Any, params: PMSMParams,
                 settings_dir: Path, deadtime: bool, model: Any) -> Controller:
    """``ctrl`` with the dead-time compensation of ``settings_dir/deadtime.toml`` where it
    drives an inverter the motor states and its model does not hold one: a physics-model
    controller (:data:`COMPENSATED`, ``pi``), or a learned model whose training data acted as
    commanded (its card's ``data_inverter`` false: simulated behind an ideal inverter; a model
    trained on data through the inverter learned it, one of unknown data is left as it is);
    none without the file or with ``deadtime`` false."""
    from icndm_mpc.control.deadtime import DeadTimeCompensated, DeadTimeSettings
    from icndm_mpc.plants.pmsm.inverter import Inverter

    path = settings_dir / "deadtime.toml"
    inverter = motor.inverter if motor is not None else Inverter()
    card = getattr(model, "card", None)
    ideal_data = isinstance(card, Mapping) and card.get("data_inverter") is False
    if not (deadtime and path.is_file() and inverter.enabled
            and (name == "pi" or name.partition("-")[0] in COMPENSATED or ideal_data)):
        return ctrl
    settings = load_settings(DeadTimeSettings, path)
    if not settings.enabled:
        return ctrl
    return DeadTimeCompensated(ctrl, inverter, params.u_dc, settings)


def available_controllers(names: Sequence[str] = CONTROLLERS) -> list[str]:
    """The ``names`` whose model files exist (``icndm-*`` and ``node-*`` need a shipped
    model with its ``card.json``)."""
    out = []
    for name in names:
        kind = name.split("-")[0]
        if kind in MODEL_DIRS and not (MODEL_DIRS[kind] / "card.json").exists():
            continue
        out.append(name)
    return out


def model_identity(name: str) -> dict[str, Any] | None:
    """Which trained model a controller uses: folder (``models/NAME`` when shipped) and sha256
    of its weights (``None`` for the physics-model and PI controllers)."""
    kind = name.split("-")[0]
    if kind not in MODEL_DIRS:
        return None
    folder = MODEL_DIRS[kind]
    weights = folder / "weights.pt"
    digest = hashlib.sha256(weights.read_bytes()).hexdigest() if weights.exists() else None
    return {"model_dir": shipped_name(folder), "weights_sha256": digest}
