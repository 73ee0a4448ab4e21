"""Small file helpers shared by every writer: atomic writes, one JSON policy, Markdown tables.

One policy for JSON: numpy scalars and arrays become Python numbers and lists, paths become
strings, dataclasses become dicts, non-finite floats become ``null`` (so every file the toolkit
writes is strict JSON), and anything else is a ``TypeError`` naming the type instead of a
silent ``repr``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np

__all__ = ["atomic_write", "atomic_write_npz", "atomic_write_text", "dumps_json", "jsonable",
           "markdown_table", "write_json"]


def atomic_write(path: str | os.PathLike, write: Callable[[IO[bytes]], Any]) -> None:
    """Call ``write(file)`` on a temporary binary file beside ``path``, then rename it over.

    A failed write leaves ``path`` as it was and no temporary file behind. The file gets the
    permissions of a plain ``open(path, "w")``: ``0666`` less the user's umask.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        if hasattr(os, "fchmod"):  # mkstemp makes 0600; a written file follows the umask
            os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _umask() -> int:
    """The process's umask, read without changing it where the system tells it (Linux)."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)  # elsewhere: set and restore (not atomic with other threads)
    os.umask(mask)
    return mask


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    data = text.encode()
    atomic_write(path, lambda fh: fh.write(data))


def atomic_write_npz(path: str | os.PathLike, **arrays: Any) -> None:
    """Write ``arrays`` as one ``.npz`` (``np.savez``) to ``path`` atomically."""
    atomic_write(path, lambda fh: np.savez(fh, **arrays))


def jsonable(obj: Any) -> Any:
    """``obj`` converted to plain JSON types under the package's one policy (module docstring)."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [jsonable(v) for v in obj]
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return jsonable(dataclasses.asdict(obj))
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return jsonable(obj.item())
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if obj is None or isinstance(obj, bool | int | float | str):
        return obj
    raise TypeError(f"JSON: expected numbers, strings, lists, dicts or arrays, got {type(obj)!r}")


def dumps_json(obj: Any, indent: int | None = 2, sort_keys: bool = False) -> str:
    """Strict JSON text of ``obj`` under the package's policy, with a trailing newline."""
    return json.dumps(jsonable(obj), indent=indent, sort_keys=sort_keys, allow_nan=False) + "\n"


def write_json(path: str | os.PathLike, obj: Any, indent: int | None = 2,
               sort_keys: bool = False) -> None:
    """Write ``obj`` as strict JSON to ``path`` atomically."""
    atomic_write_text(path, dumps_json(obj, indent=indent, sort_keys=sort_keys))


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A GitHub Markdown table; cells are ``str()``-ed, ``|`` inside a cell is escaped."""
    def cell(v: Any) -> str:
        return str(v).replace("|", "\\|")

    width = len(header)
    for i, row in enumerate(rows):
        if len(row) != width:
            raise ValueError(f"markdown_table: row {i} has {len(row)} cells, header has {width}")
    lines = ["| " + " | ".join(cell(h) for h in header) + " |", "|" + "---|" * width]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)
