"""Files shipped inside the package: controller settings, motor files, reference profiles and
trained models.

A checkout keeps one copy of each at its top level (``controllers/``, ``motors/``,
``profiles/``, ``models/``);
``icndm_mpc/resources/`` holds a link to each, through which the wheel carries them as package
data. They are read where the package is installed: from a checkout with an editable install
that is the checkout, from a wheel its ``site-packages``.
"""

from __future__ import annotations

import os
from importlib import resources
from pathlib import Path

from icndm_mpc._core.errors import ConfigError

__all__ = ["RESOURCES", "KINDS", "resource_path", "resolve", "shipped_name"]

#: The folder of the shipped files: ``controllers/``, ``motors/``, ``profiles/`` and ``models/``.
RESOURCES = Path(str(resources.files("icndm_mpc"))) / "resources"
#: The kinds of shipped file, each a folder of :data:`RESOURCES`.
KINDS = ("controllers", "motors", "profiles", "models")


def resolve(path: str | os.PathLike) -> Path:
    """``path`` as given when it exists; else the shipped file it names, if there is one.

    ``models/pmsm_icndm``, ``motors/default.toml`` or ``controllers/rti.toml`` name the
    shipped files from any directory (as they did from a checkout's root before the files
    became package data). A path that is neither comes back unchanged, so that the caller's
    error names what the user gave.
    """
    p = Path(path)
    if p.exists() or p.is_absolute() or not p.parts or p.parts[0] not in KINDS:
        return p
    shipped = RESOURCES / p
    return shipped if shipped.exists() else p


def resource_path(*parts: str) -> Path:
    """The shipped file or folder ``RESOURCES / parts``.

    Raises
    ------
    ConfigError
        If it is not there (a package installed without its data, or an unknown name).
    """
    path = RESOURCES.joinpath(*parts)
    if not path.exists():
        kind = parts[0] if parts else "resources"
        known = sorted(p.name for p in (RESOURCES / kind).iterdir()) if (
            RESOURCES / kind).is_dir() else []
        raise ConfigError(f"shipped file {'/'.join(parts)!r}: expected one of the package's "
                          f"{kind} {known}, got no such file under {RESOURCES}")
    return path


def shipped_name(path: str | Path) -> str:
    """``path`` relative to :data:`RESOURCES` when it is a shipped file, else as given.

    Results and cards record shipped models as ``models/NAME``, the same on every machine.
    """
    p = Path(path).resolve()
    for kind in KINDS:
        # each kind's folder resolved on its own: in a checkout it is a link to the top level
        try:
            return (Path(kind) / p.relative_to((RESOURCES / kind).resolve())).as_posix()
        except ValueError:
            continue
    return str(path)
