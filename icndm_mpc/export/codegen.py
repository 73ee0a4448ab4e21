"""One compile-and-cache helper for CasADi C code: generate, compile, cache by content, load.

:func:`compile_library` writes the C of one or more ``casadi.Function`` objects, compiles it
with the system C compiler into a shared library named by a content hash, and reuses a library
already on disk under that name (also across processes: the library is renamed into place
atomically, so concurrent builders see all or nothing).

The cache is private (:func:`private_dir`): by default a per-user folder
(:func:`user_cache_dir`, created 0700), never a shared temp folder, and any folder (an explicit
``codegen_dir`` too) is refused when it is owned by someone else or writable by group or others.
Each library's SHA-256 is stored beside it (``NAME.so.sha256``) and checked before a cached
library is used (:func:`check_library`): a library without it or with another hash is rebuilt,
never loaded. The result is loaded either through
``casadi.external`` (:meth:`CompiledLibrary.external`) or called directly through ``ctypes``
(:class:`CompiledFunction`, a few microseconds per call instead of the tens that CasADi's Python
binding spends converting arguments).

No torch here: this module imports only the standard library, numpy and CasADi.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import stat
import subprocess
import sys
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from icndm_mpc._core.errors import ConfigError, ExportError
from icndm_mpc._core.io import atomic_write_text

__all__ = ["DEFAULT_FLAGS", "CompiledLibrary", "CompiledFunction", "check_library",
           "compile_library", "content_key", "private_dir", "user_cache_dir"]

#: Compiler flags of every library unless told otherwise.
DEFAULT_FLAGS: tuple[str, ...] = ("-O3", "-shared", "-fPIC")

Functions = Sequence[ca.Function] | Callable[[], Sequence[ca.Function]]


@dataclass(frozen=True)
class CompiledLibrary:
    """A compiled shared library of generated CasADi C code.

    Attributes
    ----------
    source, library
        The generated C file (absent when the library came from an older cache without it)
        and the shared library.
    compiled
        True when this call ran the compiler, False when a library on disk was reused.
    """

    source: Path
    library: Path
    compiled: bool

    def external(self, name: str) -> ca.Function:
        """The Function ``name`` of the library through ``casadi.external``."""
        return ca.external(name, str(self.library))


def user_cache_dir() -> Path:
    """The per-user folder of compiled code: ``$XDG_CACHE_HOME/icndm_mpc/codegen`` (default
    ``~/.cache``; ``~/Library/Caches`` on macOS, ``%LOCALAPPDATA%`` on Windows)."""
    if sys.platform == "win32":
        base = Path(os.environ.get("LOCALAPPDATA") or Path.home() / "AppData" / "Local")
    elif sys.platform == "darwin":
        base = Path.home() / "Library" / "Caches"
    else:
        base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    return base / "icndm_mpc" / "codegen"


def private_dir(path: str | os.PathLike) -> Path:
    """``path`` as a folder fit to load code from: created when missing and set to mode 0700
    whatever the umask (or a file system's default modes) gave it, refused when an existing one
    is owned by another user or writable by group or others.

    Raises
    ------
    ConfigError
        When the folder is someone else's or writable by others (the message says which).
    """
    path = Path(path)
    if not path.is_dir():
        path.parent.mkdir(parents=True, exist_ok=True)
        try:
            path.mkdir(mode=0o700)
        except FileExistsError:
            pass  # made by another process meanwhile: checked below as any existing folder
        else:  # ours: the mode asked for, not the umask's (0277 would leave it unwritable)
            os.chmod(path, 0o700)
    if not hasattr(os, "getuid"):  # Windows: the user's profile folder is private already
        return path
    st = os.stat(path)
    if st.st_uid != os.getuid():
        raise ConfigError(f"codegen folder {path}: owned by uid {st.st_uid}, not by you (uid "
                          f"{os.getuid()}); expected your own folder: compiled code is loaded "
                          "from it")
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        raise ConfigError(f"codegen folder {path}: writable by group or others (mode "
                          f"{stat.S_IMODE(st.st_mode):04o}); expected a private folder "
                          "(chmod go-w): compiled code is loaded from it")
    return path


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def check_library(library: str | os.PathLike, copy: str | os.PathLike | None = None) -> bool:
    """Whether ``library`` (or its ``copy``) has the SHA-256 stored beside it at build time."""
    library = Path(library)
    stored = library.with_name(library.name + ".sha256")
    try:
        expected = stored.read_text().strip()
        return library.is_file() and _sha256(Path(copy or library)) == expected
    except (OSError, UnicodeDecodeError):
        return False


def content_key(functions: Sequence[ca.Function], *extra: object) -> str:
    """Hex digest (16 characters) of the serialised Functions, ``extra`` and the CasADi version."""
    h = hashlib.sha256()
    for fun in functions:
        h.update(fun.serialize().encode())
    h.update(repr(extra).encode())
    h.update(ca.__version__.encode())
    return h.hexdigest()[:16]


def compile_library(
    functions: Functions,
    directory: str | os.PathLike,
    *,
    key: str | None = None,
    prefix: str = "icndm",
    compiler: str = "gcc",
    flags: Sequence[str] = DEFAULT_FLAGS,
) -> CompiledLibrary:
    """Generate C for ``functions``, compile it into ``directory`` and return the library.

    Parameters
    ----------
    functions
        The Functions to put in one library, or a callable returning them. A callable is only
        called when the library must be built, so an expensive build (e.g. ``expand()``) is
        skipped on a cache hit; it then needs ``key``.
    directory
        Cache folder (created 0700 if missing; refused when it is another user's or writable by
        group or others, :func:`private_dir`).
    key
        Identity of the library's content, chosen by the caller (e.g. a model hash and the
        step settings). Default: :func:`content_key` of the Functions and the flags.
    prefix
        Start of the file names: ``<prefix>_<hash>.c`` and ``.so``.
    compiler, flags
        The C compiler and its flags (``-lm`` is always added).

    Returns
    -------
    CompiledLibrary

    Raises
    ------
    ExportError
        If the compiler is missing or fails, or a callable ``functions`` comes without ``key``.
    ConfigError
        If ``directory`` is not private (:func:`private_dir`).
    """
    flags = tuple(flags)
    if key is None:
        if callable(functions):
            raise ExportError("compile_library: expected a key with a callable 'functions'")
        digest = content_key(functions, compiler, flags)
    else:
        digest = hashlib.sha256(repr((key, compiler, flags, ca.__version__)).encode()).hexdigest()
    name = f"{prefix}_{digest[:16]}"
    directory = private_dir(directory)
    source, library = directory / f"{name}.c", directory / f"{name}.so"
    if check_library(library):
        return CompiledLibrary(source, library, False)
    if shutil.which(compiler) is None:
        raise ExportError(f"compile_library: expected the C compiler {compiler!r}, not found")
    funs = functions() if callable(functions) else functions
    with tempfile.TemporaryDirectory(dir=directory) as tmp:
        gen = ca.CodeGenerator(f"{name}.c", {"with_header": False})
        for fun in funs:
            gen.add(fun)
        gen.generate(tmp + os.sep)
        tmp_lib = Path(tmp) / f"{name}.so"
        proc = subprocess.run(
            [compiler, *flags, str(Path(tmp) / f"{name}.c"), "-o", str(tmp_lib), "-lm"],
            capture_output=True,
            text=True,
            timeout=600,
            check=False,
        )
        if proc.returncode != 0:
            raise ExportError(
                f"compile_library: expected {compiler} to compile {name}.c, it failed with "
                f"code {proc.returncode}: {proc.stderr.strip()[-500:]}"
            )
        os.replace(Path(tmp) / f"{name}.c", source)
        digest = _sha256(tmp_lib)
        os.replace(tmp_lib, library)  # atomic: concurrent callers see all or nothing
        atomic_write_text(library.with_name(library.name + ".sha256"), digest + "\n")
    return CompiledLibrary(source, library, True)


class CompiledFunction:
    """A CasADi Function as generated C, compiled and called through ``ctypes``.

    Inputs and outputs live in preallocated Fortran-ordered buffers (CasADi's column-major
    layout): write into :attr:`inputs`, call, read :attr:`outputs`.

    Parameters
    ----------
    fun
        Function with dense inputs and outputs.
    directory
        Cache folder; the library is named by :func:`content_key` of the serialised Function,
        the compiler, the flags and the CasADi version, and reused when present.
    flags
        Compiler flags.
    compiler
        The C compiler.
    prefix
        Start of the library's file name.

    Attributes
    ----------
    library
        Path of the shared library.
    compiled
        True when building this object ran the compiler.

    Raises
    ------
    ExportError
        If the compiler is missing or fails.
    """

    def __init__(
        self,
        fun: ca.Function,
        directory: str | os.PathLike,
        flags: Sequence[str] = DEFAULT_FLAGS,
        *,
        compiler: str = "gcc",
        prefix: str = "rti",
    ) -> None:
        built = compile_library([fun], directory, prefix=prefix, compiler=compiler, flags=flags)
        self.library = built.library
        self.compiled = built.compiled
        self._bind(ctypes.CDLL(str(built.library)), fun)

    @classmethod
    def from_library(cls, lib: ctypes.CDLL, fun: ca.Function) -> CompiledFunction:
        """The function ``fun.name()`` of an already loaded library whose C was generated from
        ``fun`` (e.g. a compiled controller's ``icr_qp``), with this class's buffers."""
        self = cls.__new__(cls)
        self.library, self.compiled = None, False
        self._bind(lib, fun)
        return self

    def _bind(self, lib: ctypes.CDLL, fun: ca.Function) -> None:
        """Look up ``fun``'s entry point in ``lib`` and preallocate its buffers."""
        self._lib = lib
        fname = fun.name()
        self._fn = getattr(self._lib, fname)
        self._fn.argtypes = [ctypes.c_void_p] * 4 + [ctypes.c_int]
        self._fn.restype = ctypes.c_int
        sizes = [ctypes.c_longlong() for _ in range(4)]
        getattr(self._lib, fname + "_work")(*[ctypes.byref(s) for s in sizes])
        n_arg, n_res, n_iw, n_w = (max(int(s.value), 1) for s in sizes)
        self.inputs = [
            np.zeros((fun.size1_in(i), fun.size2_in(i)), order="F") for i in range(fun.n_in())
        ]
        self.outputs = [
            np.zeros((fun.size1_out(i), fun.size2_out(i)), order="F") for i in range(fun.n_out())
        ]
        dp = ctypes.POINTER(ctypes.c_double)
        self._arg = (dp * max(n_arg, fun.n_in()))(*[a.ctypes.data_as(dp) for a in self.inputs])
        self._res = (dp * max(n_res, fun.n_out()))(*[a.ctypes.data_as(dp) for a in self.outputs])
        self._iw = np.zeros(n_iw, dtype=np.int64)
        self._w = np.zeros(n_w)
        self._args = (
            ctypes.addressof(self._arg),
            ctypes.addressof(self._res),
            self._iw.ctypes.data,
            self._w.ctypes.data,
            0,
        )

    def __call__(self) -> None:
        """Evaluate with the current :attr:`inputs` into :attr:`outputs`."""
        if self._fn(*self._args) != 0:
            raise ExportError("CompiledFunction: the generated code returned an error")
