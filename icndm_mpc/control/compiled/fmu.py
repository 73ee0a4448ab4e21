"""The compiled RTI and a PMSM current model as FMI 2.0 co-simulation FMUs; the ``fmu`` command.

Command line (``icndm-mpc fmu``: the CLI's parser, then :func:`run`)::

    icndm-mpc fmu MODEL --out controller.fmu [--controller FILE] [--motor FILE]
        [--precision double|single]
    icndm-mpc fmu MODEL --plant --out motor.fmu [--motor FILE] [--substeps N]

``MODEL`` is a model folder (``models/pmsm_icndm``) or ``nominal`` (the motor file's
datasheet model, constant inductances).

* :func:`write_controller_fmu`: the library of ``icndm-mpc codegen``
  (:func:`~icndm_mpc.control.compiled.build.write_sources`, DAQP only: OSQP's generated solver
  is static, one instance per process) behind the FMI 2.0 wrapper
  (``templates/fmu/icndm_fmu_controller.c``): inputs ``i_d, i_q, omega_e, i_d_ref, i_q_ref,
  u_dc``, outputs ``v_d, v_q``, the step's ``status``, the monitor's flags, the disturbance
  estimate; the settings that ``icndm_rti_init`` takes as fixed parameters (start values:
  the controller file's, as the library's ``icndm_rti_defaults``).
* :func:`write_plant_fmu`: one sample of the drive as the harness of ``codegen`` steps it
  (``templates/fmu/icndm_fmu_plant.c``): the inverter's circle, ``delay_steps`` of
  computation delay and the model's RK4 step (:func:`~icndm_mpc.control.compiled.standalone
  .plant_function`: for ``nominal`` the harness's own plant, for a learned model its
  exported step).

Both have the fixed step ``ts`` of the model (a motor file or controller file of another
``ts`` is refused) and carry their C sources (``sources/``, ``<SourceFiles>``,
``sources/build.sh``) beside the linux64 binary; :mod:`~icndm_mpc.control.compiled
.fmu_package` writes the archive atomically. ``docs/fmu.md`` is the user's page.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import tempfile
from pathlib import Path
from typing import Any

from icndm_mpc._core.errors import ConfigError, ModelFileError, ShapeError
from icndm_mpc.control.compiled import daqp_source, settings_table
from icndm_mpc.control.compiled.build import (
    ControllerSpec,
    c_settings,
    plausibility_reach,
    source_files,
    tightening,
    uses_daqp,
    write_sources,
)
from icndm_mpc.control.compiled.fmu_package import Variable, template, write_fmu
from icndm_mpc.control.compiled.monitoring import monitor_values
from icndm_mpc.control.compiled.standalone import _generate, plant_function

__all__ = ["RANGE", "controller_variables", "plant_variables", "write_controller_fmu",
           "write_plant_fmu", "run", "CONTROLLER_ID", "PLANT_ID"]

#: Inputs are declared within RANGE times the drive's limits (the speed screen's default
#: ``speed_range``): beyond, a step is fmi2Warning with ``out_of_range`` set.
RANGE = 1.5
#: The FMUs' model identifiers (the binaries' names).
CONTROLLER_ID = "icndm_controller"
PLANT_ID = "icndm_plant"

#: The settings of ``icndm_rti_settings`` that are FMU parameters: (field, FMU name, type,
#: low, high, description). The others (the model's reach, the card's tube and monitor
#: bounds, OSQP's) are computed when the FMU is generated.
_PARAMETERS = (
    ("delay_compensation", "delay_compensation", "Boolean", None, None,
     "start the horizon at the one-step prediction (the plant's one-sample delay)"),
    ("disturbance_estimator", "disturbance_estimator", "Boolean", None, None,
     "offset-free estimate of an additive disturbance"),
    ("disturbance_gain", "disturbance_gain", "Real", 0.0, 1.0,
     "the estimator's filter constant in (0, 1]"),
    ("max_failures", "max_failures", "Integer", 1, None,
     "the max_failures-th failed QP in a row is status -4"),
    ("sqp_iterations", "sqp_iterations", "Integer", 0, None, "extra SQP iterations per sample"),
    ("daqp_max_iter", "daqp_max_iter", "Integer", 1, None, "DAQP iterations per QP"),
    ("plausibility_check", "plausibility_check", "Boolean", None, None,
     "screen the measured currents and speed"),
    ("plausibility_factor", "plausibility_factor", "Real", 1.0, None,
     "inflation of the reachable set (>= 1)"),
    ("plausibility_margin", "plausibility_margin", "Real", 0.0, None,
     "noise and model-error margin, per unit of i_max"),
    ("sensor_range", "sensor_range", "Real", 0.0, None,
     "largest plausible current, per unit of i_max (0: none)"),
    ("max_implausible", "max_implausible", "Integer", 1, None,
     "the max_implausible-th implausible current in a row is accepted (or status -8)"),
    ("exogenous_max[0]", "speed_limit", "Real", 0.0, None,
     "largest plausible |omega_e| (rad/s, 0: none)"),
    ("exogenous_step[0]", "speed_step_limit", "Real", 0.0, None,
     "largest plausible speed change per sample (rad/s, 0: none)"),
    ("model_monitor", "model_monitor", "Boolean", None, None,
     "the runtime model monitor (needs the card's error bound)"),
    ("monitor_window", "monitor_window", "Integer", 1, None, "samples of the monitor's averages"),
    ("monitor_alarm", "monitor_alarm", "Real", 0.0, 1.0,
     "exceedance share that means outside the envelope"),
)


def _version() -> str:
    from importlib import metadata

    try:
        return metadata.version("icndm-mpc")
    except metadata.PackageNotFoundError:
        return "0"


def controller_variables(values: dict[str, Any], params: Any) -> list[Variable]:
    """The controller FMU's variables: ``values`` are the library's default settings by
    field (``exogenous_max[0]`` for an array's entry), ``params`` the drive's
    :class:`~icndm_mpc.plants.pmsm.PMSMParams` (the ranges)."""
    i_max, w_max, u_dc = float(params.i_max), float(params.omega_e_max), float(params.u_dc)
    cur = {"unit": "A", "low": -RANGE * i_max, "high": RANGE * i_max}
    out = [
        Variable("i_d", "Real", "input", "measured d-axis current", 0.0, **cur),
        Variable("i_q", "Real", "input", "measured q-axis current", 0.0, **cur),
        Variable("omega_e", "Real", "input", "measured electrical speed", 0.0, "rad/s",
                 -RANGE * w_max, RANGE * w_max),
        Variable("i_d_ref", "Real", "input", "d-axis current reference", 0.0, **cur),
        Variable("i_q_ref", "Real", "input", "q-axis current reference", 0.0, **cur),
        Variable("u_dc", "Real", "input", "measured DC link (the voltage circle is "
                 "u_dc / sqrt(3))", u_dc, "V", 0.0, RANGE * u_dc),
        Variable("v_d", "Real", "output", "d-axis voltage command", unit="V"),
        Variable("v_q", "Real", "output", "q-axis voltage command", unit="V"),
        Variable("disturbance_d", "Real", "output", "disturbance estimate, d axis", unit="A"),
        Variable("disturbance_q", "Real", "output", "disturbance estimate, q axis", unit="A"),
        Variable("status", "Integer", "output", "the step's status: 0 solved, 1 fallback, < 0 "
                 "refused (icndm_rti.h; the command holds)"),
        Variable("monitor_flags", "Integer", "output", "the monitor's bits: 4 outside the "
                 "envelope, 8 outside the data, 16 tube at its limit"),
        Variable("iterations", "Integer", "output", "DAQP iterations of this sample"),
        Variable("outside_envelope", "Boolean", "output",
                 "the model is outside its calibrated envelope"),
        Variable("outside_data", "Boolean", "output",
                 "currents or speed outside the training data's box"),
        Variable("tube_at_limit", "Boolean", "output", "the adaptive tube is at its limit"),
        Variable("implausible", "Boolean", "output", "the measured current was implausible"),
        Variable("speed_implausible", "Boolean", "output",
                 "the measured speed was implausible"),
        Variable("out_of_range", "Boolean", "output",
                 "an input was outside its declared min..max"),
    ]
    for field, name, typ, low, high, what in _PARAMETERS:
        v = values[field]
        start = bool(v) if typ == "Boolean" else int(v) if typ == "Integer" else float(v)
        unit = "rad/s" if name.startswith("speed") else ""
        out.append(Variable(name, typ, "parameter", what, start, unit, low, high, field))
    return out


def plant_variables(params: Any, delay_steps: int) -> list[Variable]:
    """The plant FMU's variables (ranges from the drive's ``params``)."""
    i_max, w_max, u_dc = float(params.i_max), float(params.omega_e_max), float(params.u_dc)
    u_max = float(params.u_max)
    cur = {"unit": "A", "low": -RANGE * i_max, "high": RANGE * i_max}
    volt = {"unit": "V", "low": -RANGE * u_max, "high": RANGE * u_max}
    return [
        Variable("v_d", "Real", "input", "d-axis voltage command", 0.0, **volt),
        Variable("v_q", "Real", "input", "q-axis voltage command", 0.0, **volt),
        Variable("omega_e", "Real", "input", "electrical speed", 0.0, "rad/s", -RANGE * w_max,
                 RANGE * w_max),
        Variable("u_dc", "Real", "input", "DC link (the voltage circle is u_dc / sqrt(3))",
                 u_dc, "V", 0.0, RANGE * u_dc),
        Variable("i_d", "Real", "output", "d-axis current", unit="A"),
        Variable("i_q", "Real", "output", "q-axis current", unit="A"),
        Variable("v_d_applied", "Real", "output", "d-axis voltage applied during the step",
                 unit="V"),
        Variable("v_q_applied", "Real", "output", "q-axis voltage applied during the step",
                 unit="V"),
        Variable("status", "Integer", "output", "0, or -1 non-finite input, -6 u_dc not > 0, "
                 "-9 non-finite model step (the currents hold)"),
        Variable("clipped", "Boolean", "output", "the command was outside the circle"),
        Variable("out_of_range", "Boolean", "output",
                 "an input was outside its declared min..max"),
        Variable("i_d0", "Real", "parameter", "initial d-axis current", 0.0, **cur),
        Variable("i_q0", "Real", "parameter", "initial q-axis current", 0.0, **cur),
        Variable("delay_steps", "Integer", "parameter", "samples of computation delay (0 or 1; "
                 "1: a master that steps the controller first, as the harness)",
                 int(delay_steps), low=0, high=1),
    ]


def _settings_values(spec: ControllerSpec) -> dict[str, Any]:
    """The library's default settings (``icndm_rti_defaults``) by field, computed as
    :func:`~icndm_mpc.control.compiled.build.write_sources` computes them."""
    s, model = spec.settings, spec.model
    nx, ne = int(model.n_states), int(model.n_exogenous)
    reach = plausibility_reach(model, s, spec.u_max, spec.i_max)
    tube, tight = tightening(spec.model_card(), s, spec.i_max, model)
    mon = monitor_values(spec.model_card(), s, nx, ne, tube)
    return settings_table.flat_values(c_settings(s, reach, tight, ne, mon, nx))


def _flat_sources(lib: Path, dest: Path, single: bool) -> list[str]:
    """Copy the library in ``lib`` (``write_sources``' folder) flat into ``dest``; its C
    files' names. DAQP's headers and core lie beside the library's (FMI 2.0 sources have no
    include paths); a single build defines ``DAQP_SINGLE_PRECISION`` in DAQP's ``types.h``
    (the flag codegen's build.sh passes)."""
    c_files = source_files(lib, True) + [lib / "icndm_rti_model.c"]
    headers = sorted(lib.glob("*.h")) + sorted((lib / "daqp" / "include").glob("*.h"))
    names = [f.name for f in c_files + headers]
    if len(set(names)) != len(names):
        raise ConfigError(f"fmu: expected distinct source names to lay flat, got {names}")
    for f in c_files + headers:
        text = f.read_text()
        if single and f.name == "types.h" and f.parent.name == "include":
            text = "#define DAQP_SINGLE_PRECISION /* the FMU's float build */\n" + text
        (dest / f.name).write_text(text)
    (dest / "DAQP_LICENSE").write_text((lib / "daqp" / "LICENSE").read_text())
    return [f.name for f in c_files]


def write_controller_fmu(model: Any, settings: Any, out: str | Path, *, drive: Any = None,
                         precision: str = "double") -> Path:
    """Write the compiled RTI as an FMI 2.0 co-simulation FMU.

    Parameters
    ----------
    model
        :class:`~icndm_mpc.export.PredictionModel` of the currents (its card: the tube and
        the monitor, as the library's).
    settings
        :class:`~icndm_mpc.control.settings.RTISettings` with ``qp_solver = "daqp"``.
    out
        The ``.fmu`` file (replaced atomically).
    drive
        :class:`~icndm_mpc.plants.pmsm.PMSMParams` or a
        :class:`~icndm_mpc.plants.motor.Motor`: the limits compiled in, the speed screen
        (as :func:`~icndm_mpc.control.compiled.standalone.write_library`), the inputs'
        ranges; default: the default motor's parameters.
    precision
        ``"double"`` or ``"single"``: the library's real type (the FMU's variables stay
        double).

    Returns
    -------
    pathlib.Path
        ``out``.

    Raises
    ------
    ConfigError
        With ``qp_solver = "osqp"`` (a static solver: one instance per process).
    """
    from icndm_mpc.control.plausibility import for_drive
    from icndm_mpc.plants.pmsm import PMSMNominal, PMSMParams

    if not uses_daqp(settings):
        raise ConfigError(f"qp_solver: expected 'daqp' for an FMU (OSQP's generated solver is "
                          f"static: one instance per process), got {settings.qp_solver!r}")
    drive = drive if drive is not None else PMSMParams()
    params = getattr(drive, "params", drive)
    settings = for_drive(settings, drive)
    motor = PMSMNominal(params=params)
    spec = ControllerSpec(model, settings, motor.u_max, motor.i_max, "condensed",
                          precision=precision)
    values = _settings_values(spec)
    with tempfile.TemporaryDirectory() as work:
        lib, src = Path(work) / "lib", Path(work) / "sources"
        src.mkdir()
        funs = write_sources(spec, lib)[1]
        _generate(funs, "icndm_rti_model.c", lib, "float" if precision == "single" else "double")
        files = _flat_sources(lib, src, precision == "single")
        (src / "icndm_fmu_controller.c").write_text(template("icndm_fmu_controller.c"))
        return write_fmu(
            out, sources=src, files=[*files, "icndm_fmu_controller.c"],
            variables=controller_variables(values, params), identifier=CONTROLLER_ID,
            model_name="icndm_mpc compiled RTI",
            description=(f"RTI current controller (DAQP, {precision}, N = {settings.horizon}, "
                         f"ts = {settings.ts:g} s, u_max = {motor.u_max:.6g} V, i_max = "
                         f"{motor.i_max:g} A)"),
            ts=float(settings.ts), version=_version(),
            documentation={"licenses/DAQP_LICENSE": (lib / "daqp" / "LICENSE").read_text(),
                           "README.txt": _readme("controller", daqp_source.DAQP_VERSION)})


def write_plant_fmu(model: Any, out: str | Path, *, params: Any, ts: float,
                    delay_steps: int = 1, substeps: int = 1, name: str = "model") -> Path:
    """Write a PMSM current model as an FMI 2.0 co-simulation FMU (module docstring).

    Parameters
    ----------
    model
        :class:`~icndm_mpc.export.PredictionModel` with states ``i_d, i_q`` and inputs
        ``v_d, v_q, omega_e`` (the datasheet model: ``to_casadi(PMSMNominal(params))``, the
        harness's plant).
    out
        The ``.fmu`` file (replaced atomically).
    params
        :class:`~icndm_mpc.plants.pmsm.PMSMParams` of the drive (the inputs' ranges, the
        default DC link).
    ts
        The fixed step (s).
    delay_steps
        The default of the parameter ``delay_steps`` (0 or 1).
    substeps
        RK4 substeps of the model per sample.
    name
        What the model is (the FMU's description).
    """
    if int(model.n_states) != 2 or int(model.n_inputs) != 3 or int(model.n_exogenous) != 1:
        raise ShapeError(f"model: expected 2 states (i_d, i_q) and inputs (v_d, v_q, omega_e), "
                         f"got {model.n_states} states, {model.n_inputs} inputs "
                         f"({model.n_exogenous} exogenous)")
    if delay_steps not in (0, 1):
        raise ConfigError(f"delay_steps: expected 0 or 1, got {delay_steps!r}")
    pf = plant_function(model, ts, substeps)
    with tempfile.TemporaryDirectory() as work:
        src = Path(work)
        _generate([pf], "icndm_fmu_plant_model.c", src)
        (src / "icndm_fmu_plant.c").write_text(template("icndm_fmu_plant.c"))
        return write_fmu(
            out, sources=src, files=["icndm_fmu_plant_model.c", "icndm_fmu_plant.c"],
            variables=plant_variables(params, delay_steps), identifier=PLANT_ID,
            model_name=f"icndm_mpc PMSM currents ({name})",
            description=(f"PMSM currents, {name}: RK4 ({substeps} substeps) per ts = {ts:g} s "
                         f"behind the inverter's circle and delay_steps of delay"),
            ts=float(ts), version=_version(),
            defines={"ICF_PLANT_SZ_IW": pf.sz_iw(), "ICF_PLANT_SZ_W": pf.sz_w()},
            documentation={"README.txt": _readme("plant", "")})


def _readme(kind: str, daqp_version: str) -> str:
    what = ("the compiled RTI current controller of icndm-mpc (DAQP " + daqp_version + ", "
            "MIT: licenses/DAQP_LICENSE)" if kind == "controller"
            else "a PMSM current model of icndm-mpc")
    return (f"FMI 2.0 co-simulation FMU: {what}.\nFixed step: the DefaultExperiment's stepSize "
            f"(another is refused with fmi2Error). Rebuild the binary: sh sources/build.sh.\n"
            f"See docs/fmu.md of icndm-mpc.\n")


def _model_ts(model_dir: Path) -> float:
    """The sample time of a model folder's training data (``model.json``)."""
    meta = model_dir / "model.json"
    try:
        ts = json.loads(meta.read_text())["ts"]
    except (OSError, json.JSONDecodeError, KeyError, TypeError) as exc:
        raise ModelFileError(f"{meta}: expected JSON with the model's ts, got {exc!r}") from exc
    return float(ts)


def _same_ts(ts: float, model_ts: float, what: str, whose: str) -> None:
    if not math.isclose(ts, model_ts, rel_tol=1e-9):
        raise ConfigError(f"{what}: expected ts = {model_ts:g} s (the model's, {whose}), got "
                          f"ts = {ts:g} s")


def run(args: argparse.Namespace) -> int:
    """Run the ``fmu`` command; returns the exit code (errors raise IcndmError)."""
    from icndm_mpc._core.io import check_writable
    from icndm_mpc._core.resources import resolve
    from icndm_mpc._core.validate import check_size
    from icndm_mpc.control.base import load_settings
    from icndm_mpc.control.compiled.standalone import motor_params
    from icndm_mpc.control.settings import RTISettings
    from icndm_mpc.export import to_casadi
    from icndm_mpc.export.prediction import MAX_SUBSTEPS
    from icndm_mpc.plants.motor import load_motor
    from icndm_mpc.plants.pmsm import PMSMNominal

    if not str(args.out).endswith(".fmu"):
        raise ConfigError(f"--out: expected a file NAME.fmu, got {args.out}")
    if Path(args.out).is_dir():
        raise ConfigError(f"--out {args.out}: expected a file NAME.fmu, got a folder")
    check_writable(args.out)  # before anything is built
    check_size(getattr(args, "substeps", 1), "--substeps", 1, MAX_SUBSTEPS)
    motor = load_motor(args.motor) if args.motor else None
    default = load_motor()
    settings = None if args.plant else load_settings(RTISettings, args.controller)
    if settings is not None and not uses_daqp(settings):  # before anything loads
        raise ConfigError(f"--controller {args.controller}: expected qp_solver = 'daqp' for an "
                          f"FMU (OSQP's generated solver is static: one instance per "
                          f"process), got {settings.qp_solver!r}")

    def check_ts(model_ts: float, whose: str) -> None:
        if motor is not None:
            _same_ts(motor.ts, model_ts, f"--motor {args.motor}", whose)
        if settings is not None:
            _same_ts(settings.ts, model_ts, f"--controller {args.controller}", whose)

    if args.model == "nominal":
        drive = motor or default
        model, model_ts, whose = to_casadi(PMSMNominal(drive.params)), drive.ts, "the motor file"
        check_ts(model_ts, whose)
        name = f"datasheet model of {drive.name}"
    else:
        model_dir = resolve(args.model)
        if not Path(model_dir).is_dir():
            raise ConfigError(f"MODEL: expected a model folder or 'nominal', got {args.model}")
        from icndm_mpc.training import load_model

        model_ts = _model_ts(Path(model_dir))
        check_ts(model_ts, f"{model_dir}/model.json")  # before the model loads
        model = to_casadi(load_model(model_dir).double())
        params = motor_params(model_dir)
        drive = motor or (default if default.params == params else params)
        name = f"learned model {Path(model_dir).name}"
        if (Path(model_dir) / "card.json").is_file():
            from icndm_mpc.control.tube import attach_card, check_card_binding

            model = attach_card(model, model_dir)
            # never a card of other weights (as codegen)
            check_card_binding(model.card, model, require=bool(
                settings is not None and settings.current_tightening))
    delay = int(getattr(drive, "delay_steps", 1))
    if delay not in (0, 1):
        raise ConfigError(f"--motor: expected delay_steps 0 or 1 (the controller compensates "
                          f"at most one sample), got {delay}")
    params = getattr(drive, "params", drive)
    if args.plant:
        out = write_plant_fmu(model, args.out, params=params, ts=model_ts, delay_steps=delay,
                              substeps=args.substeps, name=name)
        print(f"wrote {out} (plant: {name}, ts = {model_ts:g} s, delay_steps = {delay})")
        return 0
    if motor is not None:
        settings = dataclasses.replace(settings, delay_compensation=delay == 1)
    out = write_controller_fmu(model, settings, args.out, drive=drive,
                               precision=args.precision)
    print(f"wrote {out} (controller: {name}, DAQP, {args.precision}, ts = {settings.ts:g} s)")
    return 0
