"""An FMI 2.0 co-simulation FMU from C sources: its variables, ``modelDescription.xml``, the
linux64 binary and the atomic ``.fmu`` (a zip).

One table of :class:`Variable` is the FMU's interface: :func:`model_description` writes it as
``modelDescription.xml`` and :func:`variables_c` as ``icndm_fmu_vars.h`` / ``icndm_fmu_vars.c``
(value references, start values, ranges, names), which the wrapper of this package
(``templates/fmu/icndm_fmi2.c``: the fmi2 functions, written from the published FMI 2.0
specification) and one model's C (``icndm_fmu_controller.c``, ``icndm_fmu_plant.c``) read.
Value references count from 0 within each type (Real, Integer, Boolean): the index into the
instance's arrays of that type.

:func:`write_fmu` compiles the sources (``cc``, no ``-march=native``: the binary runs on any
x86-64 Linux), zips ``modelDescription.xml``, ``binaries/linux64/ID.so``, ``sources/`` (every
file the binary was built from, listed in ``<SourceFiles>``, and ``build.sh``) and
``documentation/``, checks the archive (it unzips, its ``modelDescription.xml`` parses and
names the binary) and only then renames it over the target.
"""

from __future__ import annotations

import hashlib
import math
import os
import shutil
import subprocess
import tempfile
import xml.etree.ElementTree as ET
import zipfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from icndm_mpc._core.errors import ConfigError, ExportError
from icndm_mpc._core.io import atomic_write

__all__ = ["Variable", "FMU_TEMPLATES", "CFLAGS", "guid", "model_description", "variables_c",
           "template", "compile_binary", "write_fmu", "check_fmu", "UNITS"]

#: The wrapper's C (``templates/fmu/``), in every FMU.
FMU_TEMPLATES = ("icndm_fmi2.h", "icndm_fmi2.c")
#: Flags of the FMU's binary: portable (no ``-march=native``), no FMA contraction (the
#: Python-loaded library's rule, so that both compute the same), only the fmi2 names exported.
CFLAGS = ("-O2", "-ffp-contract=off", "-fPIC", "-shared", "-fvisibility=hidden")
#: SI base units of the units the FMUs use (``<UnitDefinitions>``).
UNITS = {"A": {"A": 1}, "V": {"kg": 1, "m": 2, "s": -3, "A": -1}, "rad/s": {"rad": 1, "s": -1},
         "s": {"s": 1}}
_TYPES = ("Real", "Integer", "Boolean")
_KINDS = {"parameter": "ICF_PARAMETER", "input": "ICF_INPUT", "output": "ICF_OUTPUT"}


@dataclass(frozen=True)
class Variable:
    """One scalar variable of an FMU.

    Attributes
    ----------
    name
        Its name (a C identifier: its value reference is ``ICF_<TYPE>_<NAME>`` in C).
    type
        ``"Real"``, ``"Integer"`` or ``"Boolean"``.
    causality
        ``"parameter"`` (fixed: set before ``fmi2ExitInitializationMode``), ``"input"`` or
        ``"output"``.
    description
        What it is.
    start
        Start value (parameters and inputs; outputs are calculated).
    unit
        A key of :data:`UNITS`, or ``""``.
    low, high
        The declared range (``min``/``max``; ``None``: none).
    setting
        C of the ``icndm_rti_settings`` field a parameter sets (``"disturbance_gain"``,
        ``"exogenous_max[0]"``); ``""``: none.
    """

    name: str
    type: str
    causality: str
    description: str
    start: float | int | bool | None = None
    unit: str = ""
    low: float | None = None
    high: float | None = None
    setting: str = ""

    def __post_init__(self) -> None:
        if self.type not in _TYPES:
            raise ConfigError(f"{self.name}: expected a type of {_TYPES}, got {self.type!r}")
        if self.causality not in _KINDS:
            raise ConfigError(f"{self.name}: expected a causality of {tuple(_KINDS)}, got "
                              f"{self.causality!r}")
        if (self.start is None) != (self.causality == "output"):
            raise ConfigError(f"{self.name}: expected a start value exactly for parameters and "
                              f"inputs, got {self.start!r} for a {self.causality}")
        if self.unit and self.unit not in UNITS:
            raise ConfigError(f"{self.name}: expected a unit of {tuple(UNITS)}, got "
                              f"{self.unit!r}")
        for v in (self.start, self.low, self.high):
            if isinstance(v, float) and not math.isfinite(v):
                raise ConfigError(f"{self.name}: expected finite start and range, got {v!r}")


def _by_type(variables: Sequence[Variable]) -> dict[str, list[Variable]]:
    out: dict[str, list[Variable]] = {t: [] for t in _TYPES}
    for v in variables:
        out[v.type].append(v)
    names = [v.name for v in variables]
    if len(set(names)) != len(names):
        raise ConfigError(f"variables: expected unique names, got {names}")
    return out


def _num(v: float | int | bool) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    return f"{float(v):.17g}"


def guid(parts: Sequence[str | bytes]) -> str:
    """A GUID (``{8-4-4-4-12}`` hex) that names these contents: the sha256 of ``parts``."""
    h = hashlib.sha256()
    for p in parts:
        h.update(p.encode() if isinstance(p, str) else p)
    d = h.hexdigest()
    return f"{{{d[:8]}-{d[8:12]}-{d[12:16]}-{d[16:20]}-{d[20:32]}}}"


def template(name: str) -> str:
    """The text of ``templates/fmu/NAME``."""
    return (resources.files("icndm_mpc.control.compiled")
            .joinpath("templates", "fmu", name).read_text())


def variables_c(variables: Sequence[Variable], guid_: str, ts: float,
                defines: Mapping[str, str | int | float] | None = None) -> tuple[str, str]:
    """``(icndm_fmu_vars.h, icndm_fmu_vars.c)`` of the variable table.

    The header defines ``ICF_GUID``, ``ICF_TS``, the counts ``ICF_NR/NI/NB``, the value
    references ``ICF_R_NAME`` / ``ICF_I_NAME`` / ``ICF_B_NAME``, ``ICF_SETTINGS(s, c)`` (the
    parameters with a :attr:`Variable.setting` into ``icndm_rti_settings s``) and ``defines``;
    the C file the start values, ranges, causalities and names by type.
    """
    groups = _by_type(variables)
    h = ["/* icndm_fmu_vars.h -- the FMU's variables (generated by "
         "icndm_mpc.control.compiled.fmu_package, as modelDescription.xml) */",
         "#ifndef ICNDM_FMU_VARS_H", "#define ICNDM_FMU_VARS_H", "",
         f'#define ICF_GUID "{guid_}"', f"#define ICF_TS {float(ts):.17g}"]
    h += [f"#define {k} {v}" for k, v in (defines or {}).items()]
    c = ["/* icndm_fmu_vars.c -- the FMU's variables (generated by "
         "icndm_mpc.control.compiled.fmu_package, as modelDescription.xml) */",
         '#include "icndm_fmi2.h"', ""]
    settings = []
    for t, tag, ctype in (("Real", "R", "double"), ("Integer", "I", "int"),
                          ("Boolean", "B", "int")):
        vs, low = groups[t], tag.lower()
        h.append(f"#define ICF_N{tag} {len(vs)}")
        for k, v in enumerate(vs):
            h.append(f"#define ICF_{tag}_{v.name.upper()} {k} /* {v.description} */")
            if v.setting:
                cast = "(icndm_rti_real)" if t == "Real" else ""
                settings.append(f"(s).{v.setting} = {cast}(c)->{low}[ICF_{tag}_{v.name.upper()}];")
        big = {"R": ("-1e300", "1e300"), "I": ("-2147483647", "2147483647"), "B": ("0", "1")}[tag]

        def arr(name: str, vals: list[str], ctype: str = ctype, low: str = low,
                tag: str = tag) -> str:
            return (f"const {ctype} icf_{low}_{name}[ICF_ALLOC(ICF_N{tag})] = "
                    f"{{{', '.join(vals) or '0'}}};")

        start = [("1" if v.start else "0") if t == "Boolean" else
                 _num(v.start if v.start is not None else (0.0 if t == "Real" else 0))
                 for v in vs]
        c.append(arr("start", start))
        if t != "Boolean":
            c.append(arr("min", [_num(v.low) if v.low is not None else big[0] for v in vs]))
            c.append(arr("max", [_num(v.high) if v.high is not None else big[1] for v in vs]))
        c.append(arr("kind", [_KINDS[v.causality] for v in vs], "int"))
        c.append(arr("name", [f'"{v.name}"' for v in vs], "char *const"))
        h.append(f"extern const {ctype} icf_{low}_start[];")
        if t != "Boolean":
            h.append(f"extern const {ctype} icf_{low}_min[], icf_{low}_max[];")
        h.append(f"extern const int icf_{low}_kind[];")
        h.append(f"extern const char *const icf_{low}_name[];")
    h.append("#define ICF_SETTINGS(s, c) do { " + " ".join(settings) + " } while (0)")
    h += ["", "#endif", ""]
    return "\n".join(h), "\n".join(c) + "\n"


def model_description(variables: Sequence[Variable], *, model_name: str, identifier: str,
                      guid_: str, description: str, ts: float, sources: Sequence[str],
                      version: str) -> str:
    """``modelDescription.xml`` (FMI 2.0, co-simulation, fixed step ``ts``) of the table."""
    root = ET.Element("fmiModelDescription", {
        "fmiVersion": "2.0", "modelName": model_name, "guid": guid_,
        "description": description, "generationTool": f"icndm-mpc {version}",
        "variableNamingConvention": "flat", "numberOfEventIndicators": "0"})
    cs = ET.SubElement(root, "CoSimulation", {
        "modelIdentifier": identifier, "needsExecutionTool": "false",
        "canHandleVariableCommunicationStepSize": "false", "canInterpolateInputs": "false",
        "maxOutputDerivativeOrder": "0", "canRunAsynchronuously": "false",
        "canBeInstantiatedOnlyOncePerProcess": "false",
        "canNotUseMemoryManagementFunctions": "false", "canGetAndSetFMUstate": "false",
        "canSerializeFMUstate": "false", "providesDirectionalDerivative": "false"})
    files = ET.SubElement(cs, "SourceFiles")
    for s in sources:
        ET.SubElement(files, "File", {"name": s})
    units = ET.SubElement(root, "UnitDefinitions")
    used = sorted({v.unit for v in variables if v.unit})
    for u in used:
        ET.SubElement(ET.SubElement(units, "Unit", {"name": u}), "BaseUnit",
                      {k: str(e) for k, e in UNITS[u].items()})
    cats = ET.SubElement(root, "LogCategories")
    for name, what in (("logStatusWarning", "a step's warning (its status output)"),
                       ("logStatusError", "a refused call"), ("logAll", "debug messages")):
        ET.SubElement(cats, "Category", {"name": name, "description": what})
    ET.SubElement(root, "DefaultExperiment", {"startTime": "0", "stepSize": _num(float(ts))})
    mv = ET.SubElement(root, "ModelVariables")
    refs = {t: 0 for t in _TYPES}
    outputs = []
    for index, v in enumerate(variables, start=1):
        discrete = v.type != "Real" or v.causality == "output"
        attrs = {"name": v.name, "valueReference": str(refs[v.type]),
                 "causality": v.causality, "description": v.description,
                 "variability": "fixed" if v.causality == "parameter" else
                 "discrete" if discrete else "continuous"}
        refs[v.type] += 1
        if v.causality == "parameter":
            attrs["initial"] = "exact"
        sv = ET.SubElement(mv, "ScalarVariable", attrs)
        tattrs = {}
        if v.start is not None:
            tattrs["start"] = _num(v.start)
        if v.unit:
            tattrs["unit"] = v.unit
        if v.low is not None:
            tattrs["min"] = _num(v.low)
        if v.high is not None:
            tattrs["max"] = _num(v.high)
        ET.SubElement(sv, v.type, tattrs)
        if v.causality == "output":
            outputs.append(index)
    ms = ET.SubElement(root, "ModelStructure")
    out = ET.SubElement(ms, "Outputs")
    init = ET.SubElement(ms, "InitialUnknowns")
    for i in outputs:
        # no direct feedthrough: an output at a communication point is the last step's
        ET.SubElement(out, "Unknown", {"index": str(i), "dependencies": ""})
        ET.SubElement(init, "Unknown", {"index": str(i)})
    ET.indent(root)
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, "unicode") + "\n"


def compile_binary(sources: Path, files: Sequence[str], target: Path,
                   cc: str | None = None) -> None:
    """Compile ``files`` (in ``sources``) into the shared library ``target``.

    Raises
    ------
    ExportError
        If the compiler is missing or fails (its output in the message).
    """
    cc = cc or os.environ.get("CC", "cc")
    cmd = [cc, *CFLAGS, f"-I{sources}", *(str(sources / f) for f in files), "-o", str(target),
           "-lm"]
    try:
        res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    except OSError as exc:
        raise ExportError(f"fmu: expected a C compiler ({cc}), got {exc}") from exc
    if res.returncode != 0:
        raise ExportError(f"fmu: expected the FMU's sources to compile, got:\n"
                          f"{res.stderr[-4000:]}")


BUILD_SH = """#!/bin/sh
# Rebuilds binaries/linux64/@ID@.so from these sources (the FMU unzipped; CC=... picks the
# compiler). The files are modelDescription.xml's <SourceFiles>; any C99 compiler builds them
# into a shared library that exports the fmi2 functions (on Windows: binaries/win64/@ID@.dll).
set -e
cd "$(dirname "$0")"
mkdir -p ../binaries/linux64
${CC:-cc} ${CFLAGS:-@FLAGS@} -I. @FILES@ -o ../binaries/linux64/@ID@.so -lm
"""


def write_fmu(out: str | os.PathLike, *, sources: Path, files: Sequence[str],
              variables: Sequence[Variable], identifier: str, model_name: str,
              description: str, ts: float, version: str,
              defines: Mapping[str, str | int | float] | None = None,
              documentation: Mapping[str, str] | None = None) -> Path:
    """Write the FMU ``out`` from the C in ``sources`` (the model's files ``files`` and
    everything they include; the wrapper and the variables are added here).

    The ``.fmu`` is built in a temporary folder beside ``out`` and, once :func:`check_fmu`
    accepts it, written over ``out`` by :func:`~icndm_mpc._core.io.atomic_write`: a failure
    leaves ``out`` as it was and nothing beside it.

    Returns
    -------
    pathlib.Path
        ``out``.
    """
    out = Path(out)
    if not out.parent.is_dir():
        raise ConfigError(f"--out: expected a file in an existing folder, got {out}")
    for name in FMU_TEMPLATES:
        (sources / name).write_text(template(name))
    own = [*files, "icndm_fmi2.c", "icndm_fmu_vars.c"]
    # the GUID names the sources and the variables (not the vars file, which holds it)
    digest = [f.name + f.read_text() for f in sorted(sources.iterdir()) if f.is_file()]
    digest += [repr(variables), repr(float(ts)), identifier, repr(dict(defines or {}))]
    gid = guid(digest)
    header, body = variables_c(variables, gid, ts, defines)
    (sources / "icndm_fmu_vars.h").write_text(header)
    (sources / "icndm_fmu_vars.c").write_text(body)
    sh = BUILD_SH.replace("@ID@", identifier).replace("@FLAGS@", " ".join(
        f for f in CFLAGS)).replace("@FILES@", " ".join(own))
    (sources / "build.sh").write_text(sh)
    xml = model_description(variables, model_name=model_name, identifier=identifier,
                            guid_=gid, description=description, ts=ts, sources=own,
                            version=version)
    with tempfile.TemporaryDirectory(dir=out.parent, prefix=f".{out.name}.") as work:
        binary = Path(work) / f"{identifier}.so"
        compile_binary(sources, own, binary)
        tmp = Path(work) / out.name
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as z:
            z.writestr("modelDescription.xml", xml)
            z.write(binary, f"binaries/linux64/{identifier}.so")
            for f in sorted(sources.iterdir()):
                if f.is_file():
                    z.write(f, f"sources/{f.name}")
            for name, text in (documentation or {}).items():
                z.writestr(f"documentation/{name}", text)
        check_fmu(tmp, identifier)
        with open(tmp, "rb") as fh:  # the checked archive, renamed over out
            atomic_write(out, lambda dst: shutil.copyfileobj(fh, dst))
    return out


def check_fmu(path: str | os.PathLike, identifier: str) -> None:
    """Refuse an FMU that does not unzip, whose ``modelDescription.xml`` does not parse or
    does not name ``identifier``, or that lacks its binary or a listed source file.

    Raises
    ------
    ExportError
        Naming what is wrong.
    """
    try:
        with zipfile.ZipFile(path) as z:
            bad = z.testzip()
            if bad is not None:
                raise ExportError(f"{path}: expected an intact zip, got a bad member {bad}")
            names = set(z.namelist())
            root = ET.fromstring(z.read("modelDescription.xml"))
    except (zipfile.BadZipFile, KeyError, ET.ParseError) as exc:
        raise ExportError(f"{path}: expected an FMU with modelDescription.xml, got {exc}") from exc
    cs = root.find("CoSimulation")
    if cs is None or cs.get("modelIdentifier") != identifier:
        raise ExportError(f"{path}: expected a co-simulation FMU {identifier!r}, got "
                          f"{None if cs is None else cs.get('modelIdentifier')!r}")
    need = {f"binaries/linux64/{identifier}.so",
            *(f"sources/{f.get('name')}" for f in cs.iter("File"))}
    missing = sorted(need - names)
    if missing:
        raise ExportError(f"{path}: expected {missing} in the FMU, found none")

