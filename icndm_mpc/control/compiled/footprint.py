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
import re
import subprocess
from pathlib import Path

from icndm_mpc._core.errors import ExportError
from icndm_mpc.control.compiled.build import source_files

__all__ = ["SINGLE_FLAGS", "HEAP", "STACK_FLAGS", "library_sources", "compile_objects",
           "undefined_symbols", "section_sizes", "stack_depth", "TARGETS", "workspace_size",
           "state_size", "measure", "instructions_per_step"]

#: Flags of the library's files (not the harness's double plant) in single precision: DAQP's
#: ``c_float`` is float, and unsuffixed constants are float (DAQP's own sources, which are not
#: ours to edit, and ours write ``2.0`` for a real: without it each such constant promotes its
#: expression to double, software floating point on a single-precision FPU).
SINGLE_FLAGS = ("-DDAQP_SINGLE_PRECISION", "-fsingle-precision-constant")

#: The C library's heap functions: none may be referenced.
HEAP = frozenset({"malloc", "calloc", "realloc", "free", "aligned_alloc", "posix_memalign"})


#: GCC's per-function stack sizes with the call graph (``.ci`` files beside the objects).
STACK_FLAGS = ("-fcallgraph-info=su",)
_NODE = re.compile(r'node: \{ title: "([^"]+)" label: "[^"]*?\\n[^"]*?\\n(\d+) bytes \(([\w,]+)\)')
_EDGE = re.compile(r'edge: \{ sourcename: "([^"]+)" targetname: "([^"]+)"')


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
    if "#define ICNDM_RTI_SINGLE 1" in (out / "icndm_rti.h").read_text():
        inc.extend(SINGLE_FLAGS)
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


def stack_depth(objects: list[Path], entry: str = "icndm_rti_step") -> tuple[int, list[str]]:
    """The deepest stack of a call from ``entry``: bytes and the chain of functions.

    From GCC's call graph with stack usage (objects compiled with :data:`STACK_FLAGS`):
    each function's own frame, summed along the worst path through the library's functions.
    Functions outside the objects (libm's, ``memcpy``) count 0; a frame GCC calls
    ``dynamic`` counts what it states. A recursive call is counted once and marked in the
    chain (``f (recursive)``): no static bound exists there.

    Raises
    ------
    ExportError
        If the call graph is missing or names no ``entry``.
    """
    frames: dict[str, int] = {}
    calls: dict[str, set[str]] = {}
    for obj in objects:
        ci = obj.with_suffix(".ci")
        if not ci.is_file():
            raise ExportError(f"{ci}: expected GCC's call graph (compile with {STACK_FLAGS}), "
                              f"found none")
        text = ci.read_text()
        for title, size, _ in _NODE.findall(text):
            frames[title] = max(frames.get(title, 0), int(size))
        for src, dst in _EDGE.findall(text):
            calls.setdefault(src, set()).add(dst)
    if entry not in frames:
        raise ExportError(f"stack: expected {entry} in the call graph, found none")
    memo: dict[str, tuple[int, list[str]]] = {}

    def worst(f: str, path: tuple[str, ...]) -> tuple[int, list[str]]:
        if f in path:
            return 0, [f"{f} (recursive)"]
        if f not in memo:
            best: tuple[int, list[str]] = (0, [])
            for g in sorted(calls.get(f, ())):
                best = max(best, worst(g, (*path, f)), key=lambda t: t[0])
            memo[f] = (frames.get(f, 0) + best[0], [f, *best[1]] if f in frames else best[1])
        return memo[f]

    return worst(entry, ())


#: The targets of :func:`measure`: name -> (compiler, nm, size, flags).
TARGETS = {
    "host (x86-64)": ("gcc", "nm", "size", ("-O2",)),
    "aarch64": ("aarch64-linux-gnu-gcc", "aarch64-linux-gnu-nm", "aarch64-linux-gnu-size",
                ("-O2",)),
    "cortex-m7": ("arm-none-eabi-gcc", "arm-none-eabi-nm", "arm-none-eabi-size",
                  ("-O2", "-mcpu=cortex-m7", "-mfpu=fpv5-d16", "-mfloat-abi=hard", "-mthumb")),
}


def workspace_size(out: str | os.PathLike) -> int:
    """``ICNDM_RTI_WORKSPACE_SIZE`` of a generated folder's header."""
    m = re.search(r"#define ICNDM_RTI_WORKSPACE_SIZE (\d+)", (Path(out) / "icndm_rti.h")
                  .read_text())
    if not m:
        raise ExportError(f"{out}/icndm_rti.h: expected ICNDM_RTI_WORKSPACE_SIZE, found none")
    return int(m.group(1))


def state_size(out: str | os.PathLike, work: str | os.PathLike, cc: str = "cc",
               cflags: tuple[str, ...] = ("-O2",), nm: str = "nm") -> int:
    """``sizeof(icr_state)`` for a target: the bytes of the workspace the state occupies
    (``ICNDM_RTI_WORKSPACE_SIZE`` is a bound of it), read from a probe object's symbol size.

    Raises
    ------
    ExportError
        If the compiler or ``nm`` fails, or the probe's size is not listed.
    """
    out, work = Path(out), Path(work)
    work.mkdir(parents=True, exist_ok=True)
    probe = work / "icr_state_probe.c"
    probe.write_text('#include "icndm_rti_internal.h"\n'
                     "const unsigned char icr_state_probe[sizeof(icr_state)] = {0};\n")
    obj = work / "icr_state_probe.o"
    single = "#define ICNDM_RTI_SINGLE 1" in (out / "icndm_rti.h").read_text()
    inc = ["-I" + str(out), "-I" + str(out / "daqp" / "include"), "-I" + str(out / "osqp"),
           "-I" + str(out / "osqp" / "inc" / "public"),
           "-I" + str(out / "osqp" / "inc" / "private"),
           *(SINGLE_FLAGS if single else ())]
    _run([cc, *cflags, *inc, "-c", str(probe), "-o", str(obj)], "compile the state probe")
    for line in _run([nm, "-S", "-P", str(obj)], "nm").splitlines():
        parts = line.split()
        if parts and parts[0] == "icr_state_probe" and len(parts) >= 4:
            return int(parts[3], 16)
    raise ExportError(f"{obj}: expected the size of icr_state_probe, found none")


def measure(out: str | os.PathLike, work: str | os.PathLike) -> dict[str, dict]:
    """Flash, static RAM, workspace, worst stack and outside symbols of the library of
    ``out`` for each of :data:`TARGETS` whose compiler is installed (the others:
    ``{"missing": compiler}``); objects go to ``work``."""
    import shutil

    rows: dict[str, dict] = {}
    ws = workspace_size(out)
    for name, (cc, nm, size, flags) in TARGETS.items():
        if shutil.which(cc) is None:
            rows[name] = {"missing": cc}
            continue
        objs = compile_objects(out, Path(work) / name.split()[0], cc, (*flags, *STACK_FLAGS))
        sizes = section_sizes(objs, size)
        stack, chain = stack_depth(objs)
        need = undefined_symbols(objs, nm)
        state = state_size(out, Path(work) / name.split()[0] / "probe", cc, flags, nm)
        rows[name] = {**sizes, "workspace": ws, "state": state, "stack": stack,
                      "stack_chain": [c.rsplit(":", 1)[-1] for c in chain],
                      "heap": sorted(need & HEAP), "outside": sorted(need)}
    return rows


def _callgrind(exe: Path, steps: int, dest: Path) -> tuple[int, Path]:
    prof = dest / f"callgrind.{steps}.out"
    # (the harness's second argument 0: no yardstick loop in the count)
    _run(["valgrind", "--tool=callgrind", f"--callgrind-out-file={prof}", str(exe),
          str(steps), "0"], "valgrind", timeout=1800)
    m = re.search(r"^(?:summary|totals):\s*(\d+)", prof.read_text(), re.MULTILINE)
    if not m:
        raise ExportError(f"{prof}: expected callgrind's totals, found none")
    return int(m.group(1)), prof


def instructions_per_step(exe: str | os.PathLike, work: str | os.PathLike, steps: int = 500,
                          top: int = 8) -> dict:
    """Instructions per step of a harness ``closed_loop`` (host build) under valgrind's
    callgrind: the marginal count between a ``steps`` and a ``2 steps`` run (the plant's
    step included, set-up excluded), and the ``top`` functions' exclusive share of the
    longer run (``callgrind_annotate``).

    Raises
    ------
    ExportError
        If valgrind is missing or fails.
    """
    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    n1, _ = _callgrind(Path(exe), steps, work)
    n2, prof = _callgrind(Path(exe), 2 * steps, work)
    shares = []
    for line in _run(["callgrind_annotate", "--inclusive=no", str(prof)],
                     "callgrind_annotate").splitlines():
        m = re.match(r"\s*([\d,]+)\s+\(\s*([\d.]+)%\)\s+\S*?:?(\S+)", line)
        if m and len(shares) < top and "PROGRAM TOTALS" not in line:
            shares.append((m.group(3).rsplit(":", 1)[-1], float(m.group(2))))
    return {"per_step": (n2 - n1) / steps, "steps": (steps, 2 * steps), "by_function": shares}


def _harness(out: Path, work: Path) -> Path:
    """The host harness of ``out`` built with build.sh's portable flags (no FMA), in work."""
    env = {**os.environ, "CC": "gcc", "CFLAGS": "-O2 -ffp-contract=off"}
    try:
        subprocess.run(["sh", str(out / "build.sh")], check=True, capture_output=True,
                       env=env, timeout=900)
    except (OSError, subprocess.SubprocessError) as exc:
        raise ExportError(f"{out}/build.sh: expected the harness to build, got {exc}") from exc
    exe = work / "closed_loop_host"
    work.mkdir(parents=True, exist_ok=True)
    os.replace(out / "closed_loop", exe)
    return exe


def report(out: str | os.PathLike, work: str | os.PathLike, clock_mhz: float = 600.0,
           steps: int = 1000, top: int = 12) -> tuple[str, dict]:
    """The footprint table of a generated folder: ``(markdown, data)``.

    Per target (:func:`measure`): flash, static RAM, the workspace (the bound the caller
    allocates, and ``sizeof(icr_state)`` in it: :func:`state_size`), the worst stack; and the
    instructions per step of the host harness under callgrind
    (:func:`instructions_per_step`; ``None`` without valgrind), with the time that count
    would take at ``clock_mhz`` and one instruction per cycle, an x86 estimate kept as a
    cross-check of the count on the target (:func:`~icndm_mpc.control.compiled.target.report`).
    """
    import shutil

    from icndm_mpc._core.io import markdown_table

    out, work = Path(out), Path(work)
    rows = measure(out, work)
    ins = None
    if shutil.which("valgrind"):
        ins = instructions_per_step(_harness(out, work), work / "callgrind", steps, top)
    table = [[name, *(["not installed: " + r["missing"], "", "", "", "", ""] if "missing" in r
                      else [f"{r['flash']:,} B", f"{r['ram']} B", f"{r['workspace']:,} B",
                            f"{r['state']:,} B", f"{r['stack']:,} B",
                            ", ".join(r["heap"]) or "none"])]
             for name, r in rows.items()]
    md = ["# Footprint of the compiled RTI library (no harness)", "",
          markdown_table(["target", "flash (text + data)", "static RAM (data + bss)",
                          "workspace (caller's)", "of it the state", "worst stack",
                          "heap calls"], table), ""]
    if ins is not None:
        per = ins["per_step"]
        md += [f"Instructions per step, host x86-64 build (`-O2 -ffp-contract=off`), "
               f"callgrind, marginal between {ins['steps'][0]} and {ins['steps'][1]} steps "
               f"of the harness (plant step included): {per:,.0f}. At {clock_mhz:.0f} MHz and "
               f"one instruction per cycle that is {per / clock_mhz:.0f} us: an x86 "
               f"estimate, a cross-check of the count on the Cortex-M7 (below).", "",
               markdown_table(["function (exclusive)", "share"],
                              [[f, f"{s:.1f} %"] for f, s in ins["by_function"]]), ""]
    else:
        md += ["Instructions per step: not measured (no valgrind; the installed qemu has no "
               "TCG instruction-count plugin).", ""]
    return "\n".join(md), {"targets": rows, "instructions": ins, "clock_mhz": clock_mhz}
