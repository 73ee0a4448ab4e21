"""A standalone C controller library with a closed-loop harness; the ``codegen`` command.

:func:`write_library` writes into one folder the compiled RTI's C
(:mod:`icndm_mpc.control.compiled.build`: ``icndm_rti.h``, ``icndm_rti.c``,
``icndm_rti_data.c``, ``icndm_rti_model.c``, ``osqp/``, or with ``qp_solver = "daqp"``
``icndm_rti_daqp.c`` and ``daqp/``: DAQP's sources), ``plant_model.c`` (CasADi's C of the
nominal motor's RK4 step with the PMSM parameters of the model's data set, or the default
motor), ``main.c`` (a closed loop of ``icndm_rti_step`` against that plant over a reference
profile, printing as its last line ``median_us=M p99_us=P max_us=X rmse_A=R``, and before it
``yardstick_rmse_A``: the same loop with the controller of ``yardstick/``, whose prediction
model is the exact constant-inductance model) and
``build.sh`` (plain ``cc``, builds ``./closed_loop``). Nothing in the folder needs Python or
CasADi at run time.

Command line (``icndm-mpc codegen``: the CLI's parser, then :func:`run`)::

    icndm-mpc codegen MODEL_DIR --controller controllers/rti.toml --out DIR [--form F] [--sqp]
        [--motor FILE] [--footprint] [--precision double|single] [--prefix NAME]

``--motor FILE``: the harness's plant and limits from a motor file
(:func:`~icndm_mpc.plants.motor.load_motor`), its references scaled to that motor
(:func:`reachable_steps`). ``--footprint``: also measure the library's footprint
(:func:`~icndm_mpc.control.compiled.footprint.report`: flash, RAM, stack per installed
toolchain, instructions per step) and the Cortex-M7 count
(:func:`~icndm_mpc.control.compiled.target.report`) into ``footprint.md`` and
``footprint.json``.
``--prefix NAME``: the library as ``libNAME.o`` with its symbols renamed ``NAME_...``
(``NAME.h``), so that two libraries link into one program. ``--precision single``: every
real of the library in ``float`` (``icndm_rti_real``; DAQP with ``DAQP_SINGLE_PRECISION``,
CasADi's ``casadi_real``), the harness's plant in double.

A ``card.json`` in ``MODEL_DIR`` whose certificate or model-error bound names other weights
is refused (:func:`~icndm_mpc.control.tube.check_card_binding`: exit 2, both hashes named).
``--sqp`` writes the converged SQP (:mod:`~icndm_mpc.control.compiled.sqp`: its defaults for the SQP
and OSQP keys over the file's, the linearised circle, the condensed form).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import re
import shutil
import stat
import tempfile
from importlib import resources
from pathlib import Path
from typing import Any

import casadi as ca

from icndm_mpc._core.errors import ConfigError, ModelFileError
from icndm_mpc._core.io import owned_dir, staged_dir
from icndm_mpc.control.compiled.build import (
    FLAGS,
    ControllerSpec,
    uses_daqp,
    write_sources,
)
from icndm_mpc.control.compiled.controller import DEFAULT_FORM
from icndm_mpc.control.compiled.daqp_source import DAQP_CORE
from icndm_mpc.control.compiled.footprint import SINGLE_FLAGS

__all__ = ["REFERENCE_STEPS", "NATIVE_CFLAGS", "RESERVED_PREFIXES", "MARKER", "write_library",
           "motor_params", "run", "reachable_steps", "check_out", "drive_settings",
           "plant_function"]

#: Prefixes the library's own names and the harness's use (``yard``: the yardstick's library,
#: ``plant``: the harness's plant): refused as ``--prefix``.
RESERVED_PREFIXES = ("icndm_rti", "icr_", "daqp", "osqp", "yard", "plant", "casadi")
#: The file that marks a folder as written by ``codegen`` (so a later run may replace it).
MARKER = ".icndm-codegen"

#: Current references (A) of the harness, 200 samples each, at the nominal speed (the steps
#: of ``benchmarks/controller_step.py``: feasible and field-weakening points).
REFERENCE_STEPS = ((-50.0, 100.0), (-100.0, 200.0), (0.0, -150.0), (-150.0, 100.0),
                   (-30.0, 50.0))

#: ``CFLAGS`` for build.sh that compile the harness as the Python path's library is compiled
#: (:data:`icndm_mpc.control.compiled.build.FLAGS` less the shared-library ones), for this machine's
#: CPU.
#: build.sh's own default is the portable ``-O2``; the benchmarks time both paths with these.
NATIVE_CFLAGS = " ".join(f for f in FLAGS if f not in ("-fPIC", "-shared"))

BUILD_SH = """#!/bin/sh
# Builds ./closed_loop from the generated sources (plain cc; CC=... to choose the compiler).
set -e
cd "$(dirname "$0")"
@YARD_PRE@${CC:-cc} ${CFLAGS:--O2} @INCLUDES@@YARD_INC@ \\
    main.c plant_model.c icndm_rti_model.c @LIBRARY@@YARD_LINK@ -o closed_loop -lm
"""
#: build.sh of a single-precision library: its files with the single flags (float constants:
#: :data:`~icndm_mpc.control.compiled.footprint.SINGLE_FLAGS`), the harness's double plant and
#: main.c without them.
SINGLE_SH = """#!/bin/sh
# Builds ./closed_loop from the generated sources (plain cc; CC=... to choose the compiler):
# the single-precision library with its own flags, then the harness (double) against it.
set -e
cd "$(dirname "$0")"
@YARD_PRE@rm -rf obj && mkdir obj
for f in icndm_rti_model.c @LIBRARY@; do
    ${CC:-cc} ${CFLAGS:--O2} @INCLUDES@ -c "$f" -o "obj/$(echo "$f" | tr / _).o"
done
${CC:-cc} ${CFLAGS:--O2} -I.@YARD_INC@ main.c plant_model.c obj/*.o@YARD_LINK@ -o closed_loop -lm
"""
PREFIXED_SH = """#!/bin/sh
# Builds lib@P@.o: the library with every global symbol renamed @P@_... (icndm_rti_step is
# @P@_step; declared in @P@.h), so that libraries of other prefixes link into the same program;
# then ./closed_loop against it. CC, CFLAGS, NM and OBJCOPY choose the tools.
set -e
cd "$(dirname "$0")"
CC=${CC:-cc}
case $CC in *gcc) T=${CC%gcc} ;; *) T= ;; esac  # aarch64-linux-gnu-gcc: aarch64-linux-gnu-nm
@YARD_PRE@rm -rf obj && mkdir obj
for f in icndm_rti_model.c @LIBRARY@; do
    $CC ${CFLAGS:--O2} @INCLUDES@ -c "$f" -o "obj/$(echo "$f" | tr / _).o"
done
$CC -r -nostdlib -o whole.o obj/*.o
${NM:-${T}nm} -g --defined-only whole.o |
    awk '{ t = $3; sub(/^icndm_rti_/, "", t); print $3 " @P@_" t }' > obj/rename.txt
${OBJCOPY:-${T}objcopy} --redefine-syms=obj/rename.txt whole.o lib@P@.o
rm -f whole.o
$CC ${CFLAGS:--O2} -I.@YARD_INC@ main.c plant_model.c lib@P@.o@YARD_LINK@ -o closed_loop -lm
"""
#: The library's C files and -I flags in the output folder, by QP solver.
LIBRARY_FILES = {
    True: ("icndm_rti.c icndm_rti_data.c icndm_rti_monitor.c icndm_rti_daqp.c "
           + " ".join(f"daqp/src/{f}" for f in DAQP_CORE), "-I. -Idaqp/include"),
    False: ("icndm_rti.c icndm_rti_data.c icndm_rti_monitor.c osqp/icr_workspace.c "
            "osqp/src/*.c",
            "-I. -Iosqp -Iosqp/inc/public -Iosqp/inc/private"),
}


def motor_params(model_dir: str | os.PathLike | None) -> Any:
    """The PMSM parameters of a model folder's data set (``model.json``), else the default."""
    from icndm_mpc.plants.pmsm import PMSMParams
    from icndm_mpc.plants.pmsm.params import resolve_params

    if model_dir is None:
        return PMSMParams()
    meta_file = Path(model_dir) / "model.json"
    if not meta_file.is_file():
        return PMSMParams()
    try:
        meta = json.loads(meta_file.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ModelFileError(f"{meta_file}: expected JSON, got {exc}") from exc
    params = (meta.get("dataset_meta") or {}).get("params") or {}
    return resolve_params(None, params)


def reachable_steps(params: Any, margin: float = 0.9) -> tuple[tuple[float, float], ...]:
    """:data:`REFERENCE_STEPS` for another motor: scaled by its ``i_max`` / 400 A, then each
    shrunk (by 10 % at a time) until the constant-inductance steady state at the nominal speed,
    ``v = (R i_d - w L_q i_q, R i_q + w (L_d i_d + psi))``, is within ``margin`` of the
    voltage circle: references the motor can reach."""
    w, r, u_max = float(params.omega_e_nom), float(params.r_s), float(params.u_max)
    out = []
    for d, q in REFERENCE_STEPS:
        d, q = d * params.i_max / 400.0, q * params.i_max / 400.0
        for _ in range(60):
            vd = r * d - w * params.l_q * q
            vq = r * q + w * (params.l_d * d + params.psi_p)
            if (vd * vd + vq * vq) ** 0.5 <= margin * u_max:
                break
            d, q = 0.9 * d, 0.9 * q
        out.append((round(d, 6), round(q, 6)))
    return tuple(out)


#: libm's functions that CasADi's C may call, each with a float variant (``NAMEf``).
_LIBM = ("sqrt", "exp", "expm1", "log", "log1p", "log10", "pow", "tanh", "sinh", "cosh",
         "sin", "cos", "tan", "asin", "acos", "atan", "atan2", "asinh", "acosh", "atanh",
         "fabs", "fmin", "fmax", "floor", "ceil", "fmod", "erf", "erfc", "copysign", "round",
         "trunc", "hypot", "cbrt")


def _generate(functions: list[ca.Function], name: str, directory: Path,
              real: str = "double") -> None:
    gen = ca.CodeGenerator(name, {"with_header": False, "casadi_real": real})
    for f in functions:
        gen.add(f)
    gen.generate(str(directory) + os.sep)
    if real == "float":
        # CasADi names libm's double functions (tanh): in a float build they are the float
        # ones (tanhf), defined after <math.h> (newlib's <tgmath.h> does not compile with
        # arm-none-eabi-gcc 12; measured: the single library spent 9 % of its instructions
        # in double tanh and its expm1)
        path = Path(directory) / name
        text = path.read_text()
        if "#include <math.h>" not in text:
            raise ConfigError(f"{path}: expected CasADi's #include <math.h>, found none")
        used = [f for f in _LIBM if re.search(rf"\b{f}\(", text)]
        floats = "".join(f"#define {f} {f}f\n" for f in used)
        path.write_text(text.replace("#include <math.h>", "#include <math.h>\n/* float "
                                     "build: libm's float functions */\n" + floats, 1))


def plant_function(model: Any, ts: float, substeps: int = 1) -> ca.Function:
    """``plant_F(x, u) -> x_next``: the harness's plant step, one RK4 sample of ``model`` (a
    :class:`~icndm_mpc.export.PredictionModel`; the harness's is the nominal motor's) as
    scalar code (the C of ``plant_model.c``, and of the FMUs' plant)."""
    plant = model.discrete(ts, substeps=substeps).expand()
    x, u = plant.sx_in()
    return ca.Function("plant_F", [x, u], [plant(x, u)], {"cse": True})


def harness_template(name: str) -> str:
    """The template ``name`` of a harness (``main.c``, ``target_main.c``) with the plant
    sample they share inlined (``templates/plant_sample.h`` at ``@PLANT_SAMPLE@``)."""
    files = resources.files("icndm_mpc.control.compiled").joinpath("templates")
    sample = files.joinpath("plant_sample.h").read_text()
    body = sample[sample.index("*/\n") + 3:]  # without the file's own comment
    return files.joinpath(name).read_text().replace("@PLANT_SAMPLE@\n", body)


def write_library(model: Any, settings: Any, out: str | os.PathLike, *, params: Any = None,
                  form: str | None = None, circle: str = "polygon",
                  refs: Any = None, precision: str = "double",
                  prefix: str | None = None, yardstick: bool = True) -> Path:
    """Write the standalone controller library and its closed-loop harness into ``out``.

    Parameters
    ----------
    model
        :class:`~icndm_mpc.export.PredictionModel` of the currents.
    settings
        :class:`~icndm_mpc.control.rti.RTISettings`.
    out
        Folder (created; files in it are replaced).
    params
        :class:`~icndm_mpc.plants.pmsm.PMSMParams` of the harness's motor and of the limits
        (default: the default motor), or a :class:`~icndm_mpc.plants.motor.Motor`; the speed
        screen's bounds as the registry's
        (:func:`~icndm_mpc.control.plausibility.for_drive`: ``omega_e_max`` where
        ``settings.speed_max = 0``, a Motor's mechanics the rate bound).
    form
        QP form (:data:`~icndm_mpc.control.qp.QP_FORMS`; ``None``: the settings'
        ``qp_form``).
    circle
        ``"polygon"`` (the RTI) or ``"linearized"`` (the SQP of
        :mod:`~icndm_mpc.control.compiled.sqp`, with its settings).
    refs
        The harness's current references (A), 200 samples each (default
        :data:`REFERENCE_STEPS`).
    precision
        ``"double"`` or ``"single"``: the library's real type, the model's C included (the
        harness's plant stays double).
    prefix
        ``None``, or a C identifier (lower case): build.sh then builds ``lib<prefix>.o``, the
        library with every global symbol renamed ``<prefix>_...`` (:data:`PREFIXED_SH`),
        declared in ``<prefix>.h`` (``icndm_rti_`` names as ``<prefix>_``, ``ICNDM_RTI_`` and
        ``ICR_`` macros as ``<PREFIX>_``, ``<PREFIX>_ICR_``): libraries of two prefixes link
        into one program, OSQP builds included (whose generated solver is static: one
        controller per prefix).
    yardstick
        Also write ``yardstick/``: the same controller with the exact constant-inductance
        model of ``params`` as its prediction model (prefix ``yard``), which the harness runs
        after its own closed loop and prints as ``yardstick_rmse_A``: a yardstick for
        ``rmse_A`` on any motor.

    Returns
    -------
    pathlib.Path
        ``out``.
    """
    from icndm_mpc.export import to_casadi
    from icndm_mpc.plants.pmsm import PMSMNominal, PMSMParams

    # the yardstick's own library is the one writer of the prefix `yard`
    reserved = RESERVED_PREFIXES if yardstick else tuple(p for p in RESERVED_PREFIXES
                                                          if p != "yard")
    if prefix is not None and (not re.fullmatch(r"[a-z][a-z0-9_]{0,30}", prefix)
                               or prefix.startswith(reserved)):
        raise ConfigError(f"prefix: expected a lower-case C identifier not starting with "
                          f"{', '.join(RESERVED_PREFIXES)}, got {prefix!r}")
    if precision == "single" and not uses_daqp(settings):
        raise ConfigError("precision: 'single' expects qp_solver = 'daqp' (OSQP's generated "
                          "solver is double only); got qp_solver = 'osqp'")
    from icndm_mpc.control.plausibility import for_drive

    drive = params if params is not None else PMSMParams()
    params = getattr(drive, "params", drive)
    settings = for_drive(settings, drive)  # the speed screen's bounds (as the registry's)
    motor = PMSMNominal(params=params)
    out = Path(out)
    form = getattr(settings, "qp_form", DEFAULT_FORM) if form is None else form
    spec = ControllerSpec(model, settings, motor.u_max, motor.i_max, form, circle,
                          precision=precision)
    _, funs = write_sources(spec, out)
    _generate(funs, "icndm_rti_model.c", out, "float" if precision == "single" else "double")
    pf = plant_function(to_casadi(motor), settings.ts)
    _generate([pf], "plant_model.c", out)
    steps = REFERENCE_STEPS if refs is None else tuple(tuple(map(float, r)) for r in refs)
    refs = ", ".join(f"{{{a!r}, {b!r}}}" for a, b in steps)
    main = harness_template("main.c")
    for k, v in {"PLANT_SZ_IW": pf.sz_iw(), "PLANT_SZ_W": pf.sz_w(),
                 "OMEGA_E": repr(float(params.omega_e_nom)), "N_REF": len(steps),
                 "REFS": refs, "YARDSTICK": int(yardstick)}.items():
        main = main.replace(f"@{k}@", str(v))
    sh = out / "build.sh"
    files, includes = LIBRARY_FILES[uses_daqp(settings)]
    script = BUILD_SH
    if precision == "single":
        includes += " " + " ".join(SINGLE_FLAGS)  # DAQP's c_float is float; float constants
        script = SINGLE_SH
    yard = {"@YARD_PRE@": "", "@YARD_INC@": "", "@YARD_LINK@": ""}
    if yardstick:
        # the exact model has no card: no tube, no monitor (the controller is otherwise the same)
        plain = dataclasses.replace(settings, current_tightening=False,
                                    adaptive_tightening=False, model_monitor=False)
        write_library(to_casadi(motor), plain, out / "yardstick", params=params, form=form,
                      circle=circle, refs=steps, precision=precision, prefix="yard",
                      yardstick=False)
        yard = {"@YARD_PRE@": "sh yardstick/build.sh\n", "@YARD_INC@": " -Iyardstick",
                "@YARD_LINK@": " yardstick/libyard.o"}
    if prefix is not None:
        (out / f"{prefix}.h").write_text(_prefixed((out / "icndm_rti.h").read_text(), prefix))
        main = _prefixed(main, prefix).replace('"icndm_rti.h"', f'"{prefix}.h"')
        script = PREFIXED_SH.replace("@P@", prefix)
    (out / "main.c").write_text(main)
    for k, v in {"@INCLUDES@": includes, "@LIBRARY@": files, **yard}.items():
        script = script.replace(k, v)
    sh.write_text(script)
    sh.chmod(sh.stat().st_mode | stat.S_IXUSR | stat.S_IXGRP | stat.S_IXOTH)
    return out


def _prefixed(text: str, prefix: str) -> str:
    """The public names of ``text`` under ``prefix`` (:func:`write_library`)."""
    up = prefix.upper()
    return (text.replace("icndm_rti_", f"{prefix}_").replace("ICNDM_RTI_", f"{up}_")
            .replace("ICR_", f"{up}_ICR_"))


def check_out(out: Path, force: bool = False) -> bool:
    """Whether ``codegen --out`` may replace ``out`` as a whole (absent, empty or marked as a
    previous output of codegen, :data:`MARKER`); ``False`` for a user's non-empty folder taken
    with ``force`` (then only the entries codegen writes are replaced, the rest is kept).
    :func:`~icndm_mpc._core.io.owned_dir`: its errors, checked before anything is built.
    """
    return owned_dir(out, MARKER, "codegen", bool(force))


def _swap_in(stage: Path, out: Path, whole: bool) -> None:
    """The finished ``stage`` in the place of ``out``: as a whole, or (a user's folder taken
    with ``--force``) entry by entry, each written entry replacing the one of its name."""
    from icndm_mpc._core.io import replace_dir

    if whole:
        replace_dir(stage, out)
        return
    for item in sorted(stage.iterdir()):
        target = out / item.name
        if target.is_dir() and not target.is_symlink() and item.is_dir():
            replace_dir(item, target)
        else:
            if target.is_dir() and not target.is_symlink():
                shutil.rmtree(target)
            os.replace(item, target)


def _model_ts(model_dir: Path) -> float | None:
    """The sample time the model was trained at (``model.json``'s ``ts``), if recorded."""
    try:
        ts = json.loads((Path(model_dir) / "model.json").read_text()).get("ts")
    except (OSError, ValueError):
        return None
    return float(ts) if isinstance(ts, int | float) and not isinstance(ts, bool) else None


def drive_settings(settings: Any, motor: Any, model_ts: float | None) -> Any:
    """``settings`` for the drive of a motor file: its ``ts`` and its delay
    (``delay_compensation`` for ``delay_steps = 1``), as the registry's controllers take them.

    Raises
    ------
    ConfigError
        When the motor's ``ts`` is not the model's (the model and its calibration are per
        sample time) or its ``delay_steps`` is not 1 (the harness's plant and the library's
        delay compensation model one sample of computation delay).
    """
    if model_ts is not None and not math.isclose(motor.ts, model_ts, rel_tol=1e-9):
        raise ConfigError(f"--motor {motor.name}: expected ts = {model_ts:g} s (the model's "
                          f"sample time: the model and its calibration are per ts), got "
                          f"ts = {motor.ts:g} s")
    if motor.delay_steps != 1:
        raise ConfigError(f"--motor {motor.name}: expected delay_steps = 1 (the harness and the "
                          f"library's delay compensation model one sample), got "
                          f"{motor.delay_steps}")
    return dataclasses.replace(settings, ts=motor.ts, delay_compensation=True)


def run(args: argparse.Namespace) -> int:
    """Run the ``codegen`` command; returns the exit code (errors raise IcndmError)."""
    from icndm_mpc._core.resources import resolve
    from icndm_mpc.control.base import load_settings
    from icndm_mpc.control.settings import RTISettings
    from icndm_mpc.export import to_casadi
    from icndm_mpc.training import load_model

    args.model_dir = resolve(args.model_dir)  # a shipped name (models/NAME) from any folder
    if not Path(args.model_dir).is_dir():
        raise ConfigError(f"{args.model_dir}: expected a model folder, found none")
    settings = load_settings(RTISettings, args.controller)
    circle = "polygon"
    if getattr(args, "sqp", False):
        from icndm_mpc.control.settings import sqp_settings

        settings, circle = sqp_settings(settings), "linearized"
    model = to_casadi(load_model(args.model_dir).double())
    if (Path(args.model_dir) / "card.json").is_file():
        from icndm_mpc.control.tube import attach_card, check_card_binding

        # never a card of other weights; an unbound card (no hashes recorded) only where the
        # library carries its claims (the tube)
        check_card_binding(attach_card(model, args.model_dir).card, model,
                           require=settings.current_tightening)
    from icndm_mpc.plants.motor import load_motor

    params, refs = motor_params(args.model_dir), None
    default = load_motor()
    if getattr(args, "motor", None):
        params = load_motor(args.motor)  # a Motor: its mechanics bound the speed's rate
        refs = reachable_steps(params.params)
        settings = drive_settings(settings, params, _model_ts(args.model_dir))
    elif default.params == params:  # the model's motor is the default motor file's:
        params = default  # its mechanics bound the speed's rate, as the registry's
    final = Path(args.out)
    ours = check_out(final, force=getattr(args, "force", False))
    # everything is written into a folder beside --out and swapped in when complete
    with staged_dir(final, lambda stage, out: _swap_in(stage, out, whole=ours)) as stage:
        write_library(model, settings, stage, params=params, form=args.form,
                      circle=circle, refs=refs, precision=getattr(args, "precision", "double"),
                      prefix=getattr(args, "prefix", None))
        if getattr(args, "footprint", False):
            from icndm_mpc._core.io import atomic_write_text, write_json
            from icndm_mpc.control.compiled import target
            from icndm_mpc.control.compiled.footprint import report

            with tempfile.TemporaryDirectory() as work:
                md, data = report(stage, work)
                # the Cortex-M7 count (the x86 callgrind count above stays as a cross-check)
                tmd, data["cortex_m7"] = target.report(
                    stage, Path(work) / "target",
                    target.target_refs(getattr(params, "params", params), refs))
            md += "\n" + tmd
            atomic_write_text(stage / "footprint.md", md)
            write_json(stage / "footprint.json", data)
            print(md)
        if ours:  # a user's folder taken with --force stays the user's
            (stage / MARKER).write_text("written by icndm-mpc codegen: a later codegen --out "
                                        "replaces this folder as a whole\n")
    out = final
    print(f"wrote {out} (build: sh {out / 'build.sh'}; run: {out / 'closed_loop'} [STEPS])")
    return 0
