"""The standalone library on a Cortex-M7: cross-built, counted in an emulator, run closed loop.

A folder written by :func:`~icndm_mpc.control.compiled.standalone.write_library` holds the
library and the harness's plant (``plant_model.c``). This module adds the bare-metal driver
``target_main.c`` (templates) and builds it three ways:

* :func:`record`: on the host (``cc -O2 -ffp-contract=off``, as build.sh's parity builds), the
  harness's closed loop over a reference profile, recording every step's inputs (measured
  currents, references, speed) and outputs (voltages, return code, QP iterations, monitor
  flags). The profile's reference jumps and its field-weakening points put samples on the
  voltage limit; :data:`CURRENT_LIMIT_STEP` one beyond the current limit.
* :func:`build_elf` with ``mode="replay"``: for a Cortex-M7 (arm-none-eabi-gcc, newlib's libm,
  our startup ``target_startup.c`` and linker script ``target.ld``), stepping the library over
  the recorded inputs; :func:`count` runs it in unicorn configured as a Cortex-M7 and counts the
  executed Thumb-2 instructions per step, per function, the software floating-point helper
  calls and the stack's high-water mark, and checks every step's outputs against the host's.
* :func:`build_elf` with ``mode="loop"``: the closed loop with the plant on the target, for
  qemu-system-arm's MPS2 AN500 board (a Cortex-M7), printing ``rmse_A`` by semihosting
  (:func:`run_loop`).

Counting: unicorn calls a Python hook per executed translation block (``UC_HOOK_BLOCK``), which
adds that block's instruction count, decoded once per block from its Thumb-2 halfwords (a
first halfword of ``0b11101``, ``0b11110`` or ``0b11111`` opens a 32-bit instruction); the
step boundary is the driver's ``icr_step_mark``. Instructions are executed instructions
(an instruction skipped by an IT block counts, as on the core).
"""

from __future__ import annotations

import bisect
import hashlib
import os
import re
import shutil
import struct
import subprocess
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from icndm_mpc._core.errors import ConfigError, ExportError
from icndm_mpc.control.compiled.footprint import (
    compile_objects,
    library_sources,
    workspace_size,
)

__all__ = ["M7_FLAGS", "CROSS_CC", "QEMU", "CURRENT_LIMIT_STEP", "Record", "Count", "missing_tools",
           "target_refs", "write_driver", "record", "build_elf", "count", "run_loop",
           "SOFT_FLOAT", "SHORT", "measure", "report", "PARITY_FLAGS", "harness_rmse",
           "DOUBLE_NOT_COUNTED"]

#: arm-none-eabi-gcc's flags for a Cortex-M7 with its FPU, by the library's precision: the
#: single-precision FPU (fpv5-sp-d16) for single, the double-precision one for double.
M7_FLAGS = {
    "single": ("-O2", "-mcpu=cortex-m7", "-mthumb", "-mfpu=fpv5-sp-d16", "-mfloat-abi=hard"),
    "double": ("-O2", "-mcpu=cortex-m7", "-mthumb", "-mfpu=fpv5-d16", "-mfloat-abi=hard"),
}
#: No FMA contraction on the target either: the host's operations in the host's order, so
#: that the outputs can be compared step by step (contraction would change the last bits).
PARITY_FLAGS = ("-ffp-contract=off",)
CROSS_CC = "arm-none-eabi-gcc"
QEMU = "qemu-system-arm"
#: A reference beyond the current limit (per unit of i_max, d and q): the soft current limit
#: binds.
CURRENT_LIMIT_STEP = (-0.75, 0.8)
#: libgcc's software floating-point helpers (ARM EABI names): arithmetic, comparisons and
#: conversions of float and double. Integer division and memory helpers are not among them.
SOFT_FLOAT = re.compile(r"^(?:__aeabi_(?:[df](?!.*mem)\w*|u?[il]2[df]|[ul]?l2[df])"
                        r"|__(?:add|sub|mul|div|neg)[sd]f[23]|__extendsfdf2|__truncdfsf2"
                        r"|__(?:eq|ne|lt|le|gt|ge|un|cmp)[sd]f2|__fix(?:uns)?[sd]f[sd]i"
                        r"|__float(?:un)?[sd]i[sd]f)$")
_HALF = ("0x1d", "0x1e", "0x1f")


def missing_tools(loop: bool = False) -> list[str]:
    """What :func:`count` (and with ``loop``, :func:`run_loop`) needs and is not installed."""
    need = [CROSS_CC, "cc"] + ([QEMU] if loop else [])
    out = [t for t in need if shutil.which(t) is None]
    if not Path("/usr/lib/arm-none-eabi/include/math.h").is_file():
        out.append("newlib (libnewlib-arm-none-eabi)")
    if not loop:
        try:
            import unicorn  # noqa: F401
        except ImportError:
            out.append("unicorn (Python package, the dev extra)")
    return out


def target_refs(params, steps: tuple[tuple[float, float], ...] | None = None
                ) -> tuple[tuple[float, float], ...]:
    """The harness's references (``steps``, default
    :data:`~icndm_mpc.control.compiled.standalone.REFERENCE_STEPS`) and
    :data:`CURRENT_LIMIT_STEP` at the motor's ``i_max``."""
    from icndm_mpc.control.compiled.standalone import REFERENCE_STEPS

    base = REFERENCE_STEPS if steps is None else steps
    i_max = float(params.i_max)
    return (*base, (CURRENT_LIMIT_STEP[0] * i_max, CURRENT_LIMIT_STEP[1] * i_max))


@dataclass(frozen=True)
class Record:
    """A recorded closed loop: per step ``inputs`` (y0, y1, ref0, ref1, w), ``codes`` (return
    code, QP iterations, monitor flags), ``u`` (V), and the loop's ``rmse`` (A)."""

    inputs: np.ndarray
    codes: np.ndarray
    u: np.ndarray
    rmse: float


@dataclass
class Count:
    """Instructions per step on the target and what they went to (:func:`count`)."""

    per_step: np.ndarray
    by_function: dict[str, int]
    soft_float_calls: int
    soft_float_instructions: int
    stack: int
    mismatches: list[str] = field(default_factory=list)
    seconds: float = 0.0

    def summary(self) -> dict:
        """Median, p99, max, mean per step and the totals (JSON-able)."""
        n = len(self.per_step)
        return {"steps": n, "median": float(np.median(self.per_step)),
                "p99": float(np.percentile(self.per_step, 99)),
                "max": int(self.per_step.max()), "mean": float(self.per_step.mean()),
                "soft_float_calls_per_step": self.soft_float_calls / n,
                "soft_float_instructions_per_step": self.soft_float_instructions / n,
                "stack": self.stack, "outputs_equal": not self.mismatches,
                "seconds": self.seconds}


def _run(cmd: list[str], what: str, timeout: float = 900.0, env: dict | None = None,
         both: bool = False) -> str:
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise ExportError(f"{what}: expected {cmd[0]} to run, got {exc}") from exc
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-3:]
        raise ExportError(f"{what}: {cmd[0]} exited {proc.returncode}: {' | '.join(tail)}")
    return proc.stdout + proc.stderr if both else proc.stdout


def _template(name: str) -> str:
    return resources.files("icndm_mpc.control.compiled").joinpath("templates", name).read_text()


def _single(out: Path) -> bool:
    return "#define ICNDM_RTI_SINGLE 1" in (out / "icndm_rti.h").read_text()


def _plant_sizes(out: Path) -> tuple[int, int, float]:
    main = (out / "main.c").read_text()
    vals = [re.search(rf"#define {k} (\S+)", main) for k in ("PLANT_SZ_IW", "PLANT_SZ_W",
                                                              "OMEGA_E")]
    if not all(vals):
        raise ExportError(f"{out}/main.c: expected the harness's plant sizes, found none")
    return int(vals[0].group(1)), int(vals[1].group(1)), float(vals[2].group(1))


def write_driver(out: str | os.PathLike, refs, hold: int, steps: int,
                 inputs: np.ndarray | None = None) -> Path:
    """Write ``target_main.c``, ``target_startup.c``, ``target.ld`` and ``target_record.h``
    (the profile: ``refs`` held ``hold`` samples each over ``steps``; with ``inputs``, the
    recorded inputs of the replay) into ``out``."""
    out = Path(out)
    if hold < 1 or steps < 1 or not refs:
        raise ConfigError(f"target profile: expected hold >= 1, steps >= 1 and references, got "
                          f"hold={hold}, steps={steps}, {len(refs)} references")
    siw, sw, omega = _plant_sizes(out)
    from icndm_mpc.control.compiled.standalone import harness_template

    (out / "target_main.c").write_text(harness_template("target_main.c"))
    for name in ("target_startup.c", "target.ld"):
        (out / name).write_text(_template(name))
    lines = ["/* target_record.h -- the profile of target_main.c (generated) */",
             f"#define REC_STEPS {steps}", f"#define REC_HOLD {hold}",
             f"#define REC_N_REF {len(refs)}", f"#define PLANT_SZ_IW {siw}",
             f"#define PLANT_SZ_W {sw}", f"#define OMEGA_E {omega!r}",
             "static const double REC_REFS[REC_N_REF][2] = {"
             + ", ".join(f"{{{float(a)!r}, {float(b)!r}}}" for a, b in refs) + "};"]
    if inputs is not None:
        if inputs.shape != (steps, 5):
            raise ExportError(f"replay inputs: expected shape ({steps}, 5), got {inputs.shape}")
        rows = ",\n".join("{" + ", ".join(float(v).hex() for v in r) + "}" for r in inputs)
        lines.append(f"static const icndm_rti_real REC_IN[REC_STEPS][5] = {{\n{rows}}};")
    (out / "target_record.h").write_text("\n".join(lines) + "\n")
    return out


def _includes(out: Path) -> list[str]:
    """-I flags of the driver and the plant (double: no single flags; the library's own
    objects come from :func:`_library_objects`)."""
    return ["-I" + str(out)]


def _library_objects(out: Path, work: Path, cc: str, flags: tuple[str, ...]) -> list[Path]:
    """The library's objects (footprint's compile, the single flags included), compiled once
    per folder state and flags into ``work``."""
    key = repr((cc, flags, [(str(p.resolve()), p.stat().st_mtime_ns, p.stat().st_size)
                            for p in library_sources(out)]))
    objdir = work / f"objs_{hashlib.sha256(key.encode()).hexdigest()[:12]}"
    if not (objdir / "done").is_file():
        compile_objects(out, objdir, cc, flags)
        (objdir / "done").write_text("")
    return sorted(objdir.glob("*.o"))


def record(out: str | os.PathLike, work: str | os.PathLike, refs, hold: int = 200,
           steps: int = 2000, cache: str | os.PathLike | None = None) -> Record:
    """The host's closed loop of the library in ``out`` over the profile, recorded step by
    step (host ``cc -O2 -ffp-contract=off``; see the module's docstring).

    Raises
    ------
    ExportError
        If the build or the run fails, or the loop returns an error.
    """
    out, work = Path(out), Path(work)
    work.mkdir(parents=True, exist_ok=True)
    write_driver(out, refs, hold, steps)
    exe = work / "target_record"
    flags = ("-O2", *PARITY_FLAGS)
    objs = _library_objects(out, Path(cache or work), "cc", flags)
    _run(["cc", *flags, "-DICR_MODE=0", *_includes(out), str(out / "target_main.c"),
          str(out / "plant_model.c"), *map(str, objs), "-o", str(exe), "-lm"],
         "build the recorder")
    text = _run([str(exe)], "record the closed loop").splitlines()
    m = re.match(r"rmse_A=(\S+) fallbacks=(\d+)", text[-1]) if text else None
    if m is None or len(text) != steps + 1:
        raise ExportError(f"recorder: expected {steps} steps and rmse_A, got {len(text)} lines")
    rows = [ln.split() for ln in text[:-1]]
    inputs = np.array([[float.fromhex(v) for v in r[:5]] for r in rows])
    codes = np.array([[int(v) for v in r[5:8]] for r in rows], dtype=np.int64)
    u = np.array([[float.fromhex(v) for v in r[8:10]] for r in rows])
    return Record(inputs, codes, u, float(m.group(1)))


def harness_rmse(out: str | os.PathLike, work: str | os.PathLike, steps: int,
                 cache: str | os.PathLike | None = None) -> tuple[float, int]:
    """The host harness's own closed loop (the folder's ``main.c``: its references held 200
    samples each) over ``steps`` samples without the yardstick, built as :func:`record`
    builds (``cc -O2 -ffp-contract=off``, the same library objects): ``(rmse_A, fallbacks)``
    it printed.

    Raises
    ------
    ExportError
        If the build or the run fails or prints no rmse_A.
    """
    out, work = Path(out), Path(work)
    if steps < 1:
        raise ConfigError(f"harness steps: expected >= 1, got {steps}")
    work.mkdir(parents=True, exist_ok=True)
    exe = work / "closed_loop"
    flags = ("-O2", *PARITY_FLAGS)
    objs = _library_objects(out, Path(cache or work), "cc", flags)
    # the harness without its yardstick (a library of its own that is not compared here)
    _run(["cc", *flags, "-DICR_YARDSTICK=0", *_includes(out), str(out / "main.c"),
          str(out / "plant_model.c"),
          *map(str, objs), "-o", str(exe), "-lm"], "build the harness")
    text = _run([str(exe), str(steps), "0"], "run the harness")
    rmse = re.search(r"rmse_A=(\S+)", text)
    fb = re.search(r"fallbacks=(\d+)", text)
    if rmse is None or fb is None:
        raise ExportError(f"harness: expected rmse_A and fallbacks, got {text.strip()[-200:]!r}")
    return float(rmse.group(1)), int(fb.group(1))


def build_elf(out: str | os.PathLike, work: str | os.PathLike, mode: str, refs, hold: int,
              steps: int, inputs: np.ndarray | None = None,
              extra_flags: tuple[str, ...] = (), cache: str | os.PathLike | None = None
              ) -> Path:
    """The bare-metal ELF of the library in ``out`` for a Cortex-M7 (:data:`M7_FLAGS` of its
    precision and :data:`PARITY_FLAGS`): ``mode`` ``"replay"`` (the recorded ``inputs``) or
    ``"loop"`` (the closed loop with the plant), linked with newlib's libm.

    Raises
    ------
    ExportError
        If the cross compiler is missing or fails.
    """
    out, work = Path(out), Path(work)
    if mode not in ("replay", "loop"):
        raise ConfigError(f"target mode: expected 'replay' or 'loop', got {mode!r}")
    work.mkdir(parents=True, exist_ok=True)
    write_driver(out, refs, hold, steps, inputs if mode == "replay" else None)
    flags = (*M7_FLAGS["single" if _single(out) else "double"], *PARITY_FLAGS, *extra_flags,
             "-std=gnu11", "-ffunction-sections", "-fdata-sections")
    objs = _library_objects(out, Path(cache or work), CROSS_CC, flags)
    srcs = [out / "target_main.c", out / "target_startup.c"]
    if mode == "loop":
        srcs.append(out / "plant_model.c")
    elf = work / f"target_{mode}.elf"
    _run([CROSS_CC, *flags, f"-DICR_MODE={1 if mode == 'replay' else 2}", *_includes(out),
          *map(str, srcs), *map(str, objs), "-nostartfiles", "-T", str(out / "target.ld"),
          "-Wl,--gc-sections", "-o", str(elf), "-lm", "-lc", "-lgcc", "-lnosys"],
         f"cross-compile the {mode} build")
    return elf


def _elf_segments(elf: Path) -> list[tuple[int, bytes, int]]:
    """The ELF32's loadable segments: (physical address, file bytes, memory size)."""
    data = elf.read_bytes()
    if data[:4] != b"\x7fELF" or data[4] != 1:
        raise ExportError(f"{elf}: expected a 32-bit ELF, found none")
    phoff, = struct.unpack_from("<I", data, 28)
    phentsize, phnum = struct.unpack_from("<HH", data, 42)
    segs = []
    for i in range(phnum):
        ptype, off, _vaddr, paddr, filesz, memsz, _, _ = struct.unpack_from(
            "<8I", data, phoff + i * phentsize)
        if ptype == 1 and filesz:
            segs.append((paddr, data[off:off + filesz], memsz))
    return segs


def _symbols(elf: Path) -> dict[str, tuple[int, int]]:
    """Function and object symbols: name -> (address, size) (Thumb bit cleared)."""
    syms = {}
    for line in _run(["arm-none-eabi-nm", "-S", "--defined-only", str(elf)], "nm").splitlines():
        parts = line.split()
        if len(parts) == 4:
            syms[parts[3]] = (int(parts[0], 16) & ~1, int(parts[1], 16))
        elif len(parts) == 3:
            syms[parts[2]] = (int(parts[0], 16) & ~1, 0)
    return syms


def count(elf: str | os.PathLike, rec: Record | None = None, atol: float | None = None
          ) -> Count:
    """Run a replay ELF in unicorn as a Cortex-M7 and count executed instructions per step.

    Parameters
    ----------
    elf
        From :func:`build_elf` with ``mode="replay"``.
    rec
        The host's record of the same inputs: every step's return code, iterations and monitor
        flags must equal it, its voltages within ``atol`` (V; default 1e-6 of the largest
        recorded |u| in double, 1e-3 of it in single); the mismatches go into
        :attr:`Count.mismatches`.

    Raises
    ------
    ExportError
        If unicorn is missing or the run faults.
    """
    import time

    try:
        import unicorn as uc
        from unicorn import arm_const as ac
    except ImportError as exc:
        raise ExportError(f"count: expected the unicorn package (dev extra), got {exc}") from exc
    elf = Path(elf)
    syms = _symbols(elf)
    for need in ("main", "icr_step_mark", "icr_exit", "__stack_bottom", "__stack_top",
                 "icr_out", "Reset_Handler"):
        if need not in syms:
            raise ExportError(f"{elf}: expected the symbol {need}, found none")
    mu = uc.Uc(uc.UC_ARCH_ARM, uc.UC_MODE_THUMB | uc.UC_MODE_MCLASS)
    mu.ctl_set_cpu_model(ac.UC_CPU_ARM_CORTEX_M7)
    mu.mem_map(0x00000000, 0x400000, uc.UC_PROT_ALL)
    mu.mem_map(0x20000000, 0x400000, uc.UC_PROT_ALL)
    mu.mem_map(0xE000E000, 0x1000, uc.UC_PROT_ALL)  # the system control space's CPACR
    for addr, blob, _ in _elf_segments(elf):
        mu.mem_write(addr, blob)
    lo, hi = syms["__stack_bottom"][0], syms["__stack_top"][0]
    paint = b"\xa5" * (hi - lo)
    mu.mem_write(lo, paint)
    # function starts for the split by function
    funcs = sorted((a, n) for n, (a, s) in syms.items() if s > 0 and a < 0x400000)
    starts = [a for a, _ in funcs]
    soft = {a for n, (a, _) in syms.items() if SOFT_FLOAT.match(n)}
    ninstr: dict[int, int] = {}
    hits: dict[int, int] = {}
    total = [0]

    def on_block(m, address, size, _user):
        n = ninstr.get(address)
        if n is None:
            code = bytes(m.mem_read(address, size))
            n = i = 0
            while i < size:
                i += 4 if hex(code[i + 1] >> 3) in _HALF else 2
                n += 1
            ninstr[address] = n
        total[0] += n
        hits[address] = hits.get(address, 0) + 1

    marks: list[int] = []
    main_sp: list[int] = []

    def on_mark(m, _address, _size, _user):
        marks.append(total[0])
        if not main_sp:
            main_sp.append(m.reg_read(ac.UC_ARM_REG_SP))

    mark = syms["icr_step_mark"][0]
    mu.hook_add(uc.UC_HOOK_BLOCK, on_block)
    mu.hook_add(uc.UC_HOOK_CODE, on_mark, begin=mark, end=mark)
    mu.reg_write(ac.UC_ARM_REG_SP, hi)
    t0 = time.perf_counter()
    try:
        mu.emu_start(syms["Reset_Handler"][0] | 1, syms["icr_exit"][0], timeout=0, count=0)
    except uc.UcError as exc:
        pc = mu.reg_read(ac.UC_ARM_REG_PC)
        raise ExportError(f"{elf}: expected the replay to run to icr_exit, faulted at "
                          f"{pc:#x}: {exc}") from exc
    seconds = time.perf_counter() - t0
    code = mu.reg_read(ac.UC_ARM_REG_R0)
    if code != 0:
        raise ExportError(f"{elf}: expected main to return 0, got {code}")
    steps = len(marks) - 1
    per_step = np.diff(np.array(marks, dtype=np.int64))
    # the mark's own few instructions belong to the step before: subtract nothing; they are
    # a constant handful per step
    stack_mem = bytes(mu.mem_read(lo, hi - lo))
    low = next((i for i in range(0, len(stack_mem), 4) if stack_mem[i:i + 4] != b"\xa5" * 4),
               len(stack_mem))
    stack = main_sp[0] - (lo + low) if main_sp else 0
    by_fn: dict[str, int] = {}
    soft_calls = soft_ins = 0
    for a, h in hits.items():
        j = bisect.bisect_right(starts, a) - 1
        name = funcs[j][1] if j >= 0 and a < funcs[j][0] + max(syms[funcs[j][1]][1], 1) \
            else "?"
        by_fn[name] = by_fn.get(name, 0) + h * ninstr[a]
        if a in soft:
            soft_calls += h
        if j >= 0 and funcs[j][0] in soft:
            soft_ins += h * ninstr[a]
    mism: list[str] = []
    if rec is not None:
        mism = _compare(mu, *syms["icr_out"], rec, steps, atol)
    return Count(per_step, dict(sorted(by_fn.items(), key=lambda t: -t[1])), soft_calls,
                 soft_ins, int(stack), mism, seconds)


def _compare(mu, addr: int, size: int, rec: Record, steps: int, atol: float | None
             ) -> list[str]:
    """Mismatches of the replay's ``icr_out`` (``size`` bytes) against the host's record."""
    n = len(rec.codes)
    if steps != n or size % n:
        return [f"steps: expected {n}, got {steps} ({size} bytes of outputs)"]
    row = size // n  # 20: float u (single), 32: double u and padding
    if row not in (20, 32):
        return [f"outputs: expected rows of 20 or 32 bytes, got {row}"]
    raw = bytes(mu.mem_read(addr, size))
    fmt = "<2f3i" if row == 20 else "<2d3i4x"
    out = [struct.unpack_from(fmt, raw, k * row) for k in range(n)]
    u = np.array([o[:2] for o in out])
    codes = np.array([o[2:5] for o in out], dtype=np.int64)
    scale = float(np.abs(rec.u).max()) or 1.0
    tol = atol if atol is not None else (1e-3 if row == 20 else 1e-6) * scale
    mism = []
    for k in np.nonzero((codes != rec.codes).any(axis=1))[0][:5]:
        mism.append(f"step {k}: (rc, iterations, flags) {tuple(map(int, codes[k]))} on the "
                    f"target, {tuple(map(int, rec.codes[k]))} on the host")
    du = np.abs(u - rec.u).max(axis=1)
    for k in np.nonzero(du > tol)[0][:5]:
        mism.append(f"step {k}: |u - u_host| = {du[k]:.3g} V > {tol:.3g} V")
    return mism


def run_loop(elf: str | os.PathLike, timeout: float = 600.0) -> tuple[float, int]:
    """Run a loop ELF on qemu-system-arm's MPS2 AN500 board (Cortex-M7) with semihosting:
    ``(rmse_A, fallbacks)`` it printed.

    Raises
    ------
    ExportError
        If qemu is missing, the run fails or prints no rmse_A.
    """
    text = _run([QEMU, "-M", "mps2-an500", "-nographic", "-monitor", "none", "-serial", "none",
                 "-semihosting-config", "enable=on,target=native", "-kernel", str(elf)],
                "qemu", timeout=timeout, both=True)  # semihosting writes to stderr
    m = re.search(r"rmse_A=(\S+) fallbacks=(\d+)", text)
    if m is None:
        raise ExportError(f"qemu: expected rmse_A, got {text.strip()[-200:]!r}")
    return float(m.group(1)), int(m.group(2))


#: The short sequence of the regression test and of the committed figure: the references
#: held ``hold`` samples each over ``steps`` (jumps every ``hold`` steps, from rest).
SHORT = {"hold": 4, "steps": 12}


def measure(out: str | os.PathLike, work: str | os.PathLike, refs, hold: int, steps: int,
            cache: str | os.PathLike | None = None) -> dict:
    """Record the host's loop over the profile, count its replay on the target and check
    it: the figures of :func:`report` (JSON-able), ``per_step`` included.

    Raises
    ------
    ExportError
        If a tool is missing or fails.
    """
    out, work = Path(out), Path(work)
    rec = record(out, work, refs, hold, steps, cache)
    elf = build_elf(out, work, "replay", refs, hold, steps, rec.inputs, cache=cache)
    c = count(elf, rec)
    n = len(c.per_step)
    syms = _symbols(elf)
    lib = dict(c.by_function)
    text = int(_run(["arm-none-eabi-size", "-A", str(elf)], "size").split(".text")[1].split()[0])
    ws = workspace_size(out)
    return {**c.summary(), "per_step": [int(v) for v in c.per_step],
            "by_function": {f: v / n for f, v in list(lib.items())[:14]},
            "mismatches": c.mismatches, "text_bytes": text, "workspace": ws,
            "ram": ws + c.stack, "hold": hold, "rmse_A": rec.rmse,
            "qp_iterations_max": int(rec.codes[:, 1].max()),
            "fallbacks": int((rec.codes[:, 0] == 1).sum()),
            "flags": " ".join((*M7_FLAGS["single" if _single(out) else "double"],
                               *PARITY_FLAGS)),
            "icr_out": syms["icr_out"][1]}


def report(out: str | os.PathLike, work: str | os.PathLike, refs, hold: int = 200,
           steps: int = 1200) -> tuple[str, dict]:
    """The Cortex-M7 figures of the library in ``out``: ``(markdown, data)``, with ``data``
    ``{"sequence": measure(profile), "short": measure(SHORT)}`` (``{"missing": [...]}``
    where a tool is absent; for a double library ``{"not_counted": reason, "loop": ...}``,
    its closed loop on the board over the harness's own profile, ``hold`` and ``steps``
    apart: :data:`DOUBLE_NOT_COUNTED`)."""
    from icndm_mpc._core.io import markdown_table

    miss = missing_tools()
    if miss:
        return (f"Cortex-M7 count: not made (missing {', '.join(miss)}).\n",
                {"missing": miss})
    work = Path(work)
    if not _single(Path(out)):
        return _double_report(Path(out), work)
    seq = measure(out, work / "sequence", refs, hold, steps, cache=work)
    short = measure(out, work / "short", refs, SHORT["hold"], SHORT["steps"], cache=work)
    ok = "equal to the host build's at every step" if not seq["mismatches"] else \
        "NOT equal to the host's: " + "; ".join(seq["mismatches"])
    md = [f"## Cortex-M7, counted (unicorn {_unicorn_version()} as a Cortex-M7)", "",
          f"`arm-none-eabi-gcc {seq['flags']}`, newlib's libm; the harness's closed loop "
          f"recorded on the host ({steps} steps, {len(refs)} references held {hold} samples "
          f"each, from rest: reference jumps, field weakening on the voltage limit, one "
          f"reference beyond the current limit), replayed on the target: outputs (voltages, "
          f"return codes, QP iterations up to {seq['qp_iterations_max']}, monitor flags) "
          f"{ok}. Executed Thumb-2 instructions per step (`icndm_rti_step`):", "",
          markdown_table(["median", "p99", "max", "mean", "soft-float calls / step",
                          "their instructions / step", "code (.text, with driver)",
                          "workspace", "stack high-water", "workspace + stack"],
                         [[f"{seq['median']:,.0f}", f"{seq['p99']:,.0f}", f"{seq['max']:,}",
                           f"{seq['mean']:,.0f}", f"{seq['soft_float_calls_per_step']:,.1f}",
                           f"{seq['soft_float_instructions_per_step']:,.0f}",
                           f"{seq['text_bytes']:,} B", f"{seq['workspace']:,} B",
                           f"{seq['stack']:,} B", f"{seq['ram']:,} B"]]), "",
          f"At 600 MHz and one cycle per instruction the median is {seq['median'] / 600:.0f} "
          f"us and the max {seq['max'] / 600:.0f} us (100 us sample: 60,000 instructions).",
          "", markdown_table(["function (exclusive, mean per step)", "instructions"],
                             [[f, f"{v:,.0f}"] for f, v in seq["by_function"].items()]), "",
          f"Short sequence ({SHORT['steps']} steps, held {SHORT['hold']}): median "
          f"{short['median']:,.0f}, max {short['max']:,} (the regression test's figure).", ""]
    return "\n".join(md), {"sequence": seq, "short": short}


#: Why the double library is not counted: what unicorn's Cortex-M7 does with it.
DOUBLE_NOT_COUNTED = ("unicorn's Cortex-M7 takes no double-precision FPU arithmetic (the first "
                      "one, vcmpe.f64 in icndm_rti_init, faults: UC_ERR_INSN_INVALID)")


def _double_report(out: Path, work: Path) -> tuple[str, dict]:
    """The double library on the target: not counted (:data:`DOUBLE_NOT_COUNTED`); its closed
    loop on qemu's mps2-an500 against the host harness's (the harness's own profile once)."""
    from icndm_mpc.control.compiled.standalone import REFERENCE_STEPS

    hold = 200
    steps = hold * len(REFERENCE_STEPS)
    host, host_fb = harness_rmse(out, work / "harness", steps, cache=work)
    elf = build_elf(out, work / "loop", "loop", REFERENCE_STEPS, hold, steps, cache=work)
    board, board_fb = run_loop(elf)
    md = ["## Cortex-M7, double", "",
          f"Not counted: {DOUBLE_NOT_COUNTED}; the single library is counted "
          "(`--precision single`). The closed loop on qemu's `mps2-an500` board (a Cortex-M7, "
          f"`arm-none-eabi-gcc {' '.join(M7_FLAGS['double'])}`), the harness's own profile "
          f"({steps} steps): rmse_A {board:.9g} with {board_fb} fallbacks, the host harness "
          f"{host:.9g} with {host_fb}.", ""]
    return "\n".join(md), {"not_counted": DOUBLE_NOT_COUNTED, "loop": {
        "steps": steps, "rmse_A": board, "fallbacks": board_fb, "host_rmse_A": host,
        "host_fallbacks": host_fb}}


def _unicorn_version() -> str:
    import unicorn

    return unicorn.__version__
