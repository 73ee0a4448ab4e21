"""What the standalone library needs and occupies: its symbols and sections, per target.

The library is the folder of :func:`~icndm_mpc.control.compiled.standalone.write_library`
without the harness (``main.c``, ``plant_model.c``): the step, its data, the model's C and the
QP solver. :func:`compile_objects` compiles it to object files with a given compiler (the
host's ``cc``, ``aarch64-linux-gnu-gcc``, ``arm-none-eabi-gcc``), :func:`undefined_symbols`
lists what it takes from outside (no heap and no operating system: :data:`HEAP`), and
:func:`section_sizes` reads flash (text + rodata + data) and static RAM (data + bss) with the
toolchain's ``size``.
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

from icndm_mpc._core.errors import ExportError
from icndm_mpc.control.compiled.build import source_files

__all__ = ["HEAP", "library_sources", "compile_objects", "undefined_symbols",
           "section_sizes"]

#: The C library's heap functions: none may be referenced.
HEAP = frozenset({"malloc", "calloc", "realloc", "free", "aligned_alloc", "posix_memalign"})


def library_sources(out: str | os.PathLike) -> list[Path]:
    """The library's C files in a folder written by ``write_library`` (no harness)."""
    out = Path(out)
    daqp = (out / "icndm_rti_daqp.c").is_file()
    return [*source_files(out, daqp), out / "icndm_rti_model.c"]


def _run(cmd: list[str], what: str, timeout: float = 600.0) -> str:
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise ExportError(f"{what}: expected {cmd[0]} to run, got {exc}") from exc
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-3:]
        raise ExportError(f"{what}: {cmd[0]} exited {proc.returncode}: {' | '.join(tail)}")
    return proc.stdout


def compile_objects(out: str | os.PathLike, dest: str | os.PathLike, cc: str = "cc",
                    cflags: tuple[str, ...] = ("-O2",)) -> list[Path]:
    """Compile the library of ``out`` to object files in ``dest`` (one per source).

    Raises
    ------
    ExportError
        If the compiler is missing or fails.
    """
    out, dest = Path(out), Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    inc = ["-I" + str(out), "-I" + str(out / "daqp" / "include"), "-I" + str(out / "osqp"),
           "-I" + str(out / "osqp" / "inc" / "public"),
           "-I" + str(out / "osqp" / "inc" / "private")]
    objs = []
    for i, src in enumerate(library_sources(out)):
        obj = dest / f"{i:02d}_{src.stem}.o"
        _run([cc, *cflags, *inc, "-c", str(src), "-o", str(obj)], f"compile {src.name}")
        objs.append(obj)
    return objs


def undefined_symbols(objects: list[Path], nm: str = "nm") -> set[str]:
    """The symbols the objects take from outside themselves (after linking them together)."""
    defined: set[str] = set()
    wanted: set[str] = set()
    for obj in objects:
        for line in _run([nm, "-P", str(obj)], "nm").splitlines():
            parts = line.split()
            if len(parts) < 2:
                continue
            (wanted if parts[1] in ("U", "w") else defined).add(parts[0])
    return wanted - defined


def section_sizes(objects: list[Path], size: str = "size") -> dict[str, int]:
    """``text`` (code and read-only data), ``data`` and ``bss`` bytes of the objects
    (Berkeley format of the toolchain's ``size``), ``flash = text + data``,
    ``ram = data + bss`` (static; the workspace is the caller's)."""
    text = data = bss = 0
    for line in _run([size, *map(str, objects)], "size").splitlines()[1:]:
        parts = line.split()
        if len(parts) >= 3 and parts[0].isdigit():
            text, data, bss = text + int(parts[0]), data + int(parts[1]), bss + int(parts[2])
    return {"text": text, "data": data, "bss": bss, "flash": text + data, "ram": data + bss}
