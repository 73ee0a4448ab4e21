"""DAQP's C sources, from its source distribution on the package registry.

The compiled RTI's QP solver is DAQP (Arnstrom, Bemporad, Axehill; MIT licence) compiled
from its own C sources for whatever target the library is built for, not a prebuilt archive.
Like any build dependency the source distribution ``daqp-DAQP_VERSION.tar.gz`` is fetched
once with pip (``pip download --no-deps --no-binary daqp``) into a cache folder and its
``csrc/`` and ``LICENSE`` are unpacked beside the generated sources. Nothing of DAQP is kept
in this repository.

``--no-binary daqp`` rather than ``:all:``: the latter also builds DAQP's build dependencies
(Cython) from source only to read DAQP's metadata, which took more than six minutes here;
with it the download is about 30 s, once.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

from icndm_mpc._core.errors import ExportError
from icndm_mpc._core.io import atomic_write

__all__ = ["DAQP_VERSION", "DAQP_CORE", "cache_folder", "sdist", "unpack", "version_header"]

#: The DAQP release the adapter (``templates/icndm_rti_daqp.c``) is written for.
DAQP_VERSION = "0.11.0"
#: DAQP's files that the compiled RTI links: its active-set core. The rest (setup, branch and
#: bound, hierarchies, AVIs, equality elimination) allocates and is not compiled.
DAQP_CORE = ("daqp.c", "auxiliary.c", "factorization.c")
_ENV = "ICNDM_MPC_DAQP_CACHE"


def cache_folder() -> Path:
    """Where the source distribution is kept: ``$ICNDM_MPC_DAQP_CACHE``, else
    ``~/.cache/icndm_mpc``."""
    env = os.environ.get(_ENV)
    return Path(env) if env else Path.home() / ".cache" / "icndm_mpc"


def sdist(cache: str | os.PathLike | None = None, timeout: float = 300.0) -> Path:
    """The source distribution of DAQP ``DAQP_VERSION``, downloaded unless already cached.

    Raises
    ------
    ExportError
        If pip cannot fetch it (no network and no cached copy); the message names the file
        to place in the cache instead.
    """
    folder = Path(cache) if cache is not None else cache_folder()
    name = f"daqp-{DAQP_VERSION}.tar.gz"
    target = folder / name
    if target.is_file():
        return target
    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=folder) as tmp:
        cmd = [sys.executable, "-m", "pip", "download", "--no-deps", "--no-binary", "daqp",
               "--disable-pip-version-check", "-q", f"daqp=={DAQP_VERSION}", "-d", tmp]
        try:
            run = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
        except (OSError, subprocess.TimeoutExpired) as exc:
            raise ExportError(f"qp_solver = 'daqp': expected pip to fetch {name}, got {exc}; "
                              f"or place the file in {folder}") from exc
        got = Path(tmp) / name
        if run.returncode != 0 or not got.is_file():
            tail = (run.stderr or run.stdout).strip().splitlines()[-1:] or ["no output"]
            raise ExportError(f"qp_solver = 'daqp': expected pip to fetch {name}, got exit "
                              f"{run.returncode} ({tail[0]}); or place the file in {folder}")
        os.replace(got, target)
    return target


def unpack(dest: str | os.PathLike, cache: str | os.PathLike | None = None) -> Path:
    """Write DAQP's ``csrc/include``, ``csrc/src`` and ``LICENSE`` into ``dest``.

    Returns
    -------
    pathlib.Path
        ``dest`` (with ``include/``, ``src/`` and ``LICENSE``).

    Raises
    ------
    ExportError
        If the archive lacks a core source file or the licence.
    """
    dest = Path(dest)
    archive = sdist(cache)
    root = f"daqp-{DAQP_VERSION}/"
    wanted = {f"{root}LICENSE": dest / "LICENSE"}
    with tarfile.open(archive) as tar:
        for m in tar.getmembers():
            rel = m.name[len(root):] if m.name.startswith(root) else ""
            parts = rel.split("/")
            if (m.isfile() and len(parts) == 3 and parts[0] == "csrc"
                    and parts[1] in ("include", "src") and parts[2].endswith((".c", ".h"))):
                wanted[m.name] = dest / parts[1] / parts[2]
        for member, path in wanted.items():
            try:
                data = tar.extractfile(member)
            except KeyError:
                data = None
            if data is None:
                raise ExportError(f"{archive}: expected {member}, found none")
            path.parent.mkdir(parents=True, exist_ok=True)
            payload = data.read()
            atomic_write(path, lambda fh, b=payload: fh.write(b))
    missing = [f for f in DAQP_CORE if not (dest / "src" / f).is_file()]
    if missing:
        raise ExportError(f"{archive}: expected DAQP's {missing} in csrc/src, found none")
    return dest


def version_header() -> str:
    """``daqp_version.h``: the release the sources are, for the adapter's build-time check."""
    major, minor, patch = (int(v) for v in DAQP_VERSION.split("."))
    return ("/* daqp_version.h -- generated by icndm_mpc: the DAQP release in daqp/ */\n"
            f'#define ICR_DAQP_VERSION "{DAQP_VERSION}"\n#define ICR_DAQP_MAJOR {major}\n'
            f"#define ICR_DAQP_MINOR {minor}\n#define ICR_DAQP_PATCH {patch}\n")
