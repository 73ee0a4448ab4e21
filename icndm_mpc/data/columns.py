"""Measurement files read into columns: a CSV streamed in blocks, or a column ``.npz``.

:func:`read_columns` is the file side of :mod:`~icndm_mpc.data.measurements` (which checks the
columns and splits them into trajectories): one float64 array per column, a CSV read in blocks
of :data:`_BLOCK` rows into one preallocated array (peak memory within 3x the file), every
malformed row named by its number.
"""

from __future__ import annotations

import csv
import os
from pathlib import Path

import numpy as np

from icndm_mpc._core.errors import DataFileError

__all__ = ["read_columns"]


def read_columns(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Columns of a CSV file (header row, numbers; an empty cell is NaN) or a column ``.npz``."""
    path = Path(path)
    if not path.is_file():
        raise DataFileError(f"{path}: expected a measurement file, got no such file")
    if path.suffix == ".npz":
        try:
            with np.load(path, allow_pickle=False) as z:
                cols = {k: np.asarray(z[k], dtype=float) for k in z.files}
        except (OSError, ValueError) as exc:
            raise DataFileError(f"{path}: expected a .npz of 1-D columns, got {exc}") from None
        bad = [k for k, v in cols.items() if v.ndim != 1]
        if bad:
            raise DataFileError(f"{path}: expected 1-D columns, got {bad} with other shapes")
        lengths = {v.size for v in cols.values()}
        if len(lengths) > 1:
            raise DataFileError(f"{path}: expected columns of one length, got {sorted(lengths)}")
        return cols
    return _read_csv(path)


#: Rows parsed per block of the streaming CSV reader (bounds the Python objects alive at once).
_BLOCK = 8192


def _csv_rows(path: Path) -> int:
    """Lines of ``path`` (a cheap first pass: the reader then fills one preallocated array)."""
    with open(path, "rb") as fh:
        return sum(block.count(b"\n") for block in iter(lambda: fh.read(1 << 20), b"")) + 1


def _header(path: Path, first: list[str] | None) -> list[str]:
    """The header row, checked for a separator other than the comma."""
    if first is None:
        raise DataFileError(f"{path}: expected a header row, got an empty file")
    header = [h.strip() for h in first]
    for sep, name in ((";", "semicolon"), ("\t", "tab")):
        if len(header) == 1 and sep in header[0]:
            raise DataFileError(f"{path}: the file looks {name}-separated: header "
                                f"{header[0][:60]!r}; expected comma-separated columns (export "
                                "the CSV with ',' as the separator and '.' as the decimal mark)")
    return header


def _parse_block(path: Path, header: list[str], block: list[list[str]], row0: int,
                 out: np.ndarray) -> None:
    """Rows ``block`` (file rows from ``row0``) into ``out``; an empty cell is NaN."""
    for r, row in enumerate(block):
        if len(row) != len(header):
            raise DataFileError(f"{path}: row {row0 + r}: expected {len(header)} cells, got "
                                f"{len(row)}")
    try:  # numpy's own string-to-float conversion, a block at a time
        out[:] = np.array(block, dtype=np.float64)
        return
    except ValueError:
        pass  # an empty cell (NaN) or a bad one: cell by cell, naming the bad one
    for r, row in enumerate(block):
        for c, cell in enumerate(row):
            cell = cell.strip()
            if not cell:
                out[r, c] = np.nan
                continue
            try:
                out[r, c] = float(cell)
            except ValueError:
                raise DataFileError(f"{path}: row {row0 + r}, column {header[c]!r}: expected "
                                    f"a number, got {cell!r}") from None


def _read_csv(path: Path) -> dict[str, np.ndarray]:
    """Columns of a CSV file, streamed: blocks of rows into one preallocated float64 array.

    A UTF-8 byte-order mark (as spreadsheet programs write) is dropped.
    """
    capacity = _csv_rows(path)
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            reader = csv.reader(fh)
            header = _header(path, next(reader, None))
            data = np.empty((capacity, len(header)))
            n, block = 0, []
            for row in reader:
                if not row:  # a blank line (e.g. the last)
                    continue
                block.append(row)
                if len(block) == _BLOCK:
                    _parse_block(path, header, block, n + 2, data[n:n + len(block)])
                    n, block = n + len(block), []
            if block:
                _parse_block(path, header, block, n + 2, data[n:n + len(block)])
                n += len(block)
    except UnicodeDecodeError as exc:
        raise DataFileError(f"{path}: expected UTF-8 text, got the byte "
                            f"0x{exc.object[exc.start]:02x}, which is not UTF-8 (save the file "
                            "as UTF-8, or it is not a CSV file)") from None
    except csv.Error as exc:
        raise DataFileError(f"{path}: expected CSV, got {exc}") from None
    if n == 0:
        raise DataFileError(f"{path}: expected data rows below the header "
                            f"{header}, got none")
    data = data[:n]
    return {h: data[:, c] for c, h in enumerate(header)}
