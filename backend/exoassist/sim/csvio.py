"""CSV output: simulation rows (:data:`COLUMNS`) and small tables, written atomically.

A file is written to a temporary sibling and renamed into place, so a failed write
leaves any previous file untouched and never a half-written one.
"""

from __future__ import annotations

import csv
import io
import os
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from .columns import COLUMNS


def check_writable(path: str | Path) -> Path:
    """Raise OSError (with the reason) unless ``path`` can be created or replaced as a file."""
    p = Path(path)
    if p.is_dir():
        raise OSError(f"{p} is a directory")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise OSError(f"directory {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OSError(f"directory {parent} is not writable")
    if p.exists() and not os.access(p, os.W_OK):
        raise OSError(f"{p} is not writable")
    return p


def write_text_atomic(path: str | Path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` via a temporary file and a rename."""
    p = check_writable(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent if str(p.parent) else ".")
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as fh:
            fh.write(text)
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return p


def _fmt(v: object) -> str:
    if isinstance(v, float | np.floating):
        return f"{float(v):.10g}"
    return str(v)


def rows_to_csv(rows: ArrayLike, columns: Sequence[str] = COLUMNS) -> str:
    """CSV text: the header ``columns`` then one line per row, floats with 10 significant digits."""
    r = np.asarray(rows, dtype=float)
    if r.ndim != 2 or r.shape[1] != len(columns):
        raise ValueError(f"rows must have shape (n, {len(columns)}), got {r.shape}")
    if not np.all(np.isfinite(r)):
        raise ValueError("rows contain a non-finite value")
    buf = io.StringIO()
    buf.write(",".join(columns) + "\n")
    for row in r:
        buf.write(",".join(f"{v:.10g}" for v in row) + "\n")
    return buf.getvalue()


def write_rows_csv(path: str | Path, rows: ArrayLike, columns: Sequence[str] = COLUMNS) -> Path:
    """Write simulation rows with the exact header ``columns`` (default :data:`COLUMNS`)."""
    return write_text_atomic(path, rows_to_csv(rows, columns))


def write_table_csv(path: str | Path, records: Sequence[Mapping[str, object]], columns: Sequence[str]) -> Path:
    """Write a list of records, one line each, with the header ``columns`` (missing keys refused)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    for rec in records:
        missing = [c for c in columns if c not in rec]
        if missing:
            raise ValueError(f"record lacks column {missing[0]!r}")
        w.writerow([_fmt(rec[c]) for c in columns])
    return write_text_atomic(path, buf.getvalue())


def read_rows_csv(path: str | Path) -> tuple[list[str], np.ndarray]:
    """Read back a rows CSV: (header, (n, len(header)) float array)."""
    with open(path, encoding="utf-8", newline="") as fh:
        reader = csv.reader(fh)
        header = next(reader)
        data = [[float(x) for x in line] for line in reader if line]
    return header, np.asarray(data, dtype=float).reshape(-1, len(header))
