"""Bayesian Hilbert Maps CSV files: one labelled point per row, ``t, x, y, occupied``.

This is the input format of the BHM reference code (``RansML/Bayesian_Hilbert_Maps``, e.g. its
``intel.csv``): comma-separated columns *time step*, *x*, *y* (metres) and *occupied* (1 = hit,
0 = free point on a beam). An optional header line is recognised when its fields are not all
numbers (none of them is a number: a first row with a typo such as ``0,1.0,2.O,1`` is a bad
data row, not a header); the columns are always read in the order ``t, x, y, occupied``. A
UTF-8 byte-order mark at the start of the file is ignored. Gzip-compressed files
(``.csv.gz``) are read transparently.

The ``t`` column becomes :attr:`LabelledPoints.scan`: ``int(t)`` when every ``t`` is a whole
number (the usual case), otherwise the dense rank of ``t`` (0 for the smallest distinct value,
1 for the next, ...) so that distinct times never merge. ``beam`` is the data row index
(0-based), a unique id per point.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ..data.points import LabelledPoints
from ..errors import FileFormatError
from .carmen import _read_text

__all__ = ["load_bhm_csv"]

logger = logging.getLogger(__name__)

_COLUMNS = ("t", "x", "y", "occupied")


def _time_to_scan(t: np.ndarray) -> np.ndarray:
    """Scan ids for times ``t``: ``int(t)`` if all are whole numbers, else their dense rank."""
    if t.size and np.abs(t).max() >= 2.0**62:
        raise ValueError("times must have |t| < 2**62")
    if t.size == 0 or np.array_equal(t, np.round(t)):
        return t.astype(np.int64)
    logger.info("time column has fractional values; using the rank of each distinct time as "
                "the scan index")
    return np.unique(t, return_inverse=True)[1].reshape(-1).astype(np.int64)


def _is_number(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def load_bhm_csv(path: str | Path) -> LabelledPoints:
    """Read a BHM CSV file of ``t, x, y, occupied`` rows.

    Parameters
    ----------
    path : str or Path
        The ``.csv`` (or ``.csv.gz``) file, with or without a header line.

    Returns
    -------
    LabelledPoints
        ``X`` = the ``x, y`` columns, ``y`` = the 0/1 label, ``scan`` = the time step,
        ``beam`` = the data row index.

    Raises
    ------
    FileFormatError
        Naming the file and line for a row with the wrong number of columns, a non-numeric or
        non-finite value, or a label other than 0/1; also for a file without data rows.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "pts.csv"
    >>> _ = p.write_text("t,x,y,occupied\\n0,1.0,2.0,1\\n0,0.5,1.0,0\\n1,3.0,1.0,1\\n")
    >>> pts = load_bhm_csv(p)
    >>> len(pts), pts.y.tolist(), pts.scan.tolist()
    (3, [1, 0, 1], [0, 0, 1])
    """
    path = Path(path)
    text = _read_text(path, what="a BHM CSV file with columns t, x, y, occupied")
    for bom in ("\ufeff", "\xef\xbb\xbf"):  # a UTF-8 BOM, decoded or read as latin-1
        if text.startswith(bom):
            text = text[len(bom):]
    rows: list[list[str]] = []
    linenos: list[int] = []
    header_seen = False
    for lineno, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s:
            continue
        parts = [p.strip() for p in s.split(",")]
        if not rows and not header_seen and not any(_is_number(p) for p in parts):
            header_seen = True
            if len(parts) != len(_COLUMNS):
                raise FileFormatError(
                    f"{path}, line {lineno}: header has {len(parts)} columns {parts[:8]}, "
                    f"expected 4 ({', '.join(_COLUMNS)})")
            continue
        if len(parts) != len(_COLUMNS):
            raise FileFormatError(
                f"{path}, line {lineno}: {len(parts)} columns, expected 4 "
                f"({', '.join(_COLUMNS)}, comma-separated)")
        rows.append(parts)
        linenos.append(lineno)
    if not rows:
        raise FileFormatError(f"{path}: no data rows; expected lines 't, x, y, occupied'")
    try:
        data = np.array(rows, dtype=np.float64)
    except ValueError:
        for parts, lineno in zip(rows, linenos, strict=True):
            for name, p in zip(_COLUMNS, parts, strict=True):
                if not _is_number(p):
                    raise FileFormatError(
                        f"{path}, line {lineno}: column {name!r} value {p!r} is not a number"
                    ) from None
        raise FileFormatError(f"{path}: non-numeric values") from None  # pragma: no cover
    bad = ~np.isfinite(data)
    if bad.any():
        i, j = (int(v) for v in np.argwhere(bad)[0])
        raise FileFormatError(
            f"{path}, line {linenos[i]}: column {_COLUMNS[j]!r} value {rows[i][j]!r} is not "
            "finite (NaN/inf not allowed)")
    lab = data[:, 3]
    bad = (lab != 0) & (lab != 1)
    if bad.any():
        i = int(np.argmax(bad))
        raise FileFormatError(
            f"{path}, line {linenos[i]}: label (column 'occupied') is {rows[i][3]!r}; labels "
            "must be 0 (free) or 1 (occupied)")
    t = data[:, 0]
    if np.abs(t).max() >= 2.0**62:
        i = int(np.argmax(np.abs(t) >= 2.0**62))
        raise FileFormatError(f"{path}, line {linenos[i]}: time {rows[i][0]!r} is out of range")
    pts = LabelledPoints(data[:, 1:3], lab.astype(np.int8), _time_to_scan(t),
                         np.arange(len(rows), dtype=np.int64))
    logger.info("%s: %d points (%d occupied) in %d time steps", path, len(pts), pts.n_occupied,
                np.unique(pts.scan).size)
    return pts
