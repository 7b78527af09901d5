"""CARMEN laser logs (``.log`` and ``.log.gz``), as used by the Radish / Freiburg 2-D datasets.

Only ``FLASER`` messages are read; one line is one scan::

    FLASER n r_1 ... r_n x y theta odom_x odom_y odom_theta ipc_timestamp ipc_hostname logger_timestamp

Conventions used by :func:`load_carmen`:

* **Pose**: ``x y theta``, the fields right after the ranges (``fields[-9:-6]``). In the
  GMapping-corrected ("gfs") logs this is the corrected laser pose; the ``odom_*`` fields are
  ignored.
* **Beam angles** (robot-relative, counter-clockwise, beam 0 on the right): ``-pi/2 + i*Delta``
  with ``Delta = pi/n`` for even ``n`` (180 -> 1 deg, 360 -> 0.5 deg, the Ramos & Ott convention)
  and ``Delta = pi/(n-1)`` for odd ``n`` (181 -> 1 deg, 361 -> 0.5 deg, both ends included).
  Other beam counts follow the same rule and log a warning; ``angle_increment=`` overrides it.
* **No return**: the sensor's "nothing seen" value is the largest value of the file (81.91,
  81.83, about 51, 32.77, ...). Some corrected logs spread it over a few centimetres (e.g.
  51.05-51.16 in the 50-m logs), so every reading within ``no_return_tolerance`` (0.25 m) of the
  largest value counts as no return, and ``max_range`` is set to the smallest of those readings
  (:class:`~potmap.data.scan.Scan` treats ``range >= max_range`` as no return). Readings above
  10 km (no 2-D laser reaches that far; e.g. a corrupt ``1e308``) take no part in this rule
  and count as no return, so one such reading cannot turn every genuine no-return into a hit.
  An explicit ``max_range=`` overrides this rule.
* **Time**: the logs' timestamps are unreliable (0 everywhere, printed with too few digits, or
  wrapping around), so each scan's ``time`` is its index in file order (0, 1, 2, ...). The raw
  ``ipc_timestamp`` values are kept in ``metadata["ipc_timestamps"]`` (one per scan, in the order
  of the loaded sequence; a subset of the sequence keeps the full list).

``ODOM``, ``NEFF``, ``PARAM`` and any other message type, ``#`` comments and blank lines are
ignored. A corrupt or truncated ``FLASER`` line raises :class:`~potmap.errors.FileFormatError`
naming the file and the line number.
"""

from __future__ import annotations

import gzip
import logging
import math
import re
import zlib
from collections import Counter
from pathlib import Path

import numpy as np

from .._validation import check_positive
from ..data.scan import Scan, ScanSequence
from ..errors import FileFormatError, ValidationError

__all__ = ["load_carmen", "carmen_beam_angles"]

logger = logging.getLogger(__name__)

_GZIP_MAGIC = b"\x1f\x8b"
_MESSAGE_NAME = re.compile(r"[A-Za-z][A-Za-z0-9_]*")
_KNOWN_BEAM_COUNTS = (180, 181, 360, 361)
_FLASER_LAYOUT = ("FLASER n r_1..r_n x y theta odom_x odom_y odom_theta ipc_timestamp "
                  "ipc_hostname logger_timestamp")
_TRAILING_FIELDS = 9  # x y theta odom_x odom_y odom_theta ipc_timestamp ipc_hostname logger_ts
#: readings above this many metres are implausible for a 2-D laser (corrupt values such as 1e308)
IMPLAUSIBLE_RANGE = 1e4


def _read_text(path: Path, *, what: str) -> str:
    """Return the text of ``path``, gunzipping it if it starts with the gzip magic bytes.

    A name ending in ``.gz`` must be gzip data. Raises :class:`FileFormatError` naming the file.
    """
    if not path.exists():
        raise FileFormatError(f"{path}: no such file (expected {what})")
    if not path.is_file():
        raise FileFormatError(f"{path}: not a regular file (expected {what})")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise FileFormatError(f"{path}: cannot be read ({exc})") from None
    if data[:2] == _GZIP_MAGIC:
        try:
            data = gzip.decompress(data)
        except (OSError, EOFError, zlib.error) as exc:
            raise FileFormatError(
                f"{path}: corrupt or truncated gzip data ({exc}); expected {what}") from None
    elif path.name.lower().endswith(".gz"):
        raise FileFormatError(
            f"{path}: not gzip-compressed (no gzip magic bytes), although its name ends in .gz; "
            f"expected gzip-compressed {what}")
    if b"\x00" in data:
        raise FileFormatError(f"{path}: binary data (NUL bytes), not a text file; expected {what}")
    return data.decode("latin-1")


def carmen_beam_angles(n: int, angle_increment: float | None = None) -> np.ndarray:
    """Robot-relative beam angles of an ``n``-beam CARMEN laser scan.

    Parameters
    ----------
    n : int
        Number of beams (>= 1).
    angle_increment : float, optional
        Angle between beams in radians. Default: ``pi/n`` for even ``n``, ``pi/(n-1)`` for odd
        ``n`` (a 180-degree field of view, beam 0 at ``-pi/2``).

    Returns
    -------
    ndarray of shape (n,)
        ``-pi/2 + i * angle_increment``.

    Examples
    --------
    >>> a = carmen_beam_angles(181)
    >>> round(float(a[0]), 4), round(float(a[-1]), 4)
    (-1.5708, 1.5708)
    >>> round(float(np.degrees(carmen_beam_angles(360)[1] - carmen_beam_angles(360)[0])), 6)
    0.5
    """
    if n < 1:
        raise ValidationError(f"n must be >= 1, got {n!r}")
    if angle_increment is None:
        delta = math.pi / n if n % 2 == 0 or n == 1 else math.pi / (n - 1)
    else:
        delta = check_positive("angle_increment", angle_increment)
    return -math.pi / 2 + np.arange(n, dtype=np.float64) * delta


def _bad_field(path: Path, lineno: int, fields: list[str], positions) -> FileFormatError:
    """The error for the first field at ``positions`` that is not a number."""
    for j in positions:
        try:
            float(fields[j])
        except ValueError:
            return FileFormatError(
                f"{path}, line {lineno}: field {j + 1} ({fields[j]!r}) of the FLASER line is "
                f"not a number ({_FLASER_LAYOUT})")
    return FileFormatError(f"{path}, line {lineno}: non-numeric field in the FLASER line")


def load_carmen(path: str | Path, *, max_range: float | None = None,
                no_return_tolerance: float = 0.25,
                angle_increment: float | None = None) -> ScanSequence:
    """Read the ``FLASER`` scans of a CARMEN log (``.log`` or ``.log.gz``).

    Parameters
    ----------
    path : str or Path
        The log. Gzip data is recognised by its magic bytes, whatever the name.
    max_range : float, optional
        Sensor maximum range in metres; readings ``>= max_range`` are no return. Default: from
        the file, see ``no_return_tolerance``.
    no_return_tolerance : float, default 0.25
        Used when ``max_range`` is not given: readings within this many metres of the file's
        largest reading are no return, and ``max_range`` is the smallest of them. ``0`` makes
        only the readings equal to the largest value no return.
    angle_increment : float, optional
        Beam spacing in radians; default ``pi/n`` (even ``n``) or ``pi/(n-1)`` (odd ``n``).

    Returns
    -------
    ScanSequence
        One scan per ``FLASER`` line, in file order; ``time`` is the scan index.
        ``metadata`` holds ``format``, ``max_range``, ``max_range_rule``, ``largest_range``,
        ``beam_counts``, ``no_return_fraction``, ``ipc_timestamps`` and ``ignored_messages``.

    Raises
    ------
    FileFormatError
        For a missing file, bad gzip data, a corrupt or truncated ``FLASER`` line (the message
        names the file and the line number), or a file without ``FLASER`` lines.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "tiny.log"
    >>> _ = p.write_text("FLASER 4 1.0 2.0 81.91 3.0 0 0 0 0 0 0 1.5 host 1.5\\n")
    >>> seq = load_carmen(p)
    >>> len(seq), seq[0].max_range, seq[0].returned.tolist()
    (1, 81.91, [True, True, False, True])
    """
    path = Path(path)
    if max_range is not None:
        max_range = check_positive("max_range", max_range)
    tol = check_positive("no_return_tolerance", no_return_tolerance, strict=False)
    if angle_increment is not None:
        angle_increment = check_positive("angle_increment", angle_increment)
    text = _read_text(path, what="a CARMEN log (text lines such as 'FLASER n r_1 .. r_n x y theta ...')")

    ranges: list[np.ndarray] = []
    poses: list[list[float]] = []
    stamps: list[float] = []
    linenos: list[int] = []
    ignored: Counter[str] = Counter()
    for lineno, line in enumerate(text.splitlines(), start=1):
        head = line.lstrip()
        if not head or head[0] == "#":
            continue
        if not head.startswith("FLASER") or (len(head) > 6 and not head[6].isspace()):
            tag = head.split(None, 1)[0]
            if not _MESSAGE_NAME.fullmatch(tag):
                raise FileFormatError(
                    f"{path}, line {lineno}: not a CARMEN message (a line must start with a "
                    f"message name such as FLASER, ODOM or PARAM, got {tag[:40]!r})")
            ignored[tag] += 1
            continue
        fields = head.split()
        if len(fields) < 2:
            raise FileFormatError(
                f"{path}, line {lineno}: truncated FLASER line (no beam count; {_FLASER_LAYOUT})")
        try:
            n = int(fields[1])
        except ValueError:
            raise FileFormatError(
                f"{path}, line {lineno}: FLASER beam count {fields[1]!r} is not an integer "
                f"({_FLASER_LAYOUT})") from None
        if n < 1:
            raise FileFormatError(f"{path}, line {lineno}: FLASER beam count must be >= 1, got {n}")
        if len(fields) != n + 2 + _TRAILING_FIELDS:
            raise FileFormatError(
                f"{path}, line {lineno}: FLASER line has {len(fields)} fields, expected "
                f"{n + 2 + _TRAILING_FIELDS} for n = {n} beams ({_FLASER_LAYOUT}); the line is "
                "truncated or corrupt, or its beam count does not match its ranges")
        try:
            r = np.array(fields[2:n + 2], dtype=np.float64)
        except ValueError:
            raise _bad_field(path, lineno, fields, range(2, n + 2)) from None
        try:
            pose = [float(v) for v in fields[n + 2:n + 5]]
            stamp = float(fields[n + 8])
            float(fields[n + 10])
        except ValueError:
            raise _bad_field(path, lineno, fields, [*range(n + 2, n + 5), n + 8, n + 10]) from None
        if not np.isfinite(r).all() or (r < 0).any():
            i = int(np.argmax(~np.isfinite(r) | (r < 0)))
            raise FileFormatError(
                f"{path}, line {lineno}: range r_{i + 1} = {fields[2 + i]!r} is not a finite "
                "number >= 0")
        if not all(math.isfinite(v) for v in pose):
            raise FileFormatError(f"{path}, line {lineno}: pose (x, y, theta) = {pose} is not finite")
        ranges.append(r)
        poses.append(pose)
        stamps.append(stamp)
        linenos.append(lineno)

    if not ranges:
        what = f" (it has only {dict(ignored)} messages)" if ignored else ""
        raise FileFormatError(f"{path}: no FLASER lines, so no laser scans{what}; expected a "
                              f"CARMEN log with lines '{_FLASER_LAYOUT}'")

    flat = np.concatenate(ranges)
    implausible = flat > IMPLAUSIBLE_RANGE
    n_implausible = int(implausible.sum())
    if n_implausible:
        logger.warning("%s: %d readings above %g m (largest %r) are implausible; they count as "
                       "no return", path, n_implausible, IMPLAUSIBLE_RANGE, float(flat.max()))
    plausible = flat[~implausible]
    if plausible.size == 0 and max_range is None:
        raise FileFormatError(f"{path}: every range reading is above {IMPLAUSIBLE_RANGE:g} m; "
                              "cannot infer max_range (pass max_range=)")
    largest = float(plausible.max()) if plausible.size else float(flat.max())
    if max_range is None:
        flat = plausible
        if largest <= 0:
            raise FileFormatError(f"{path}: every range reading is 0; cannot infer max_range "
                                  "(pass max_range=)")
        mr = float(flat[flat >= largest - tol].min())
        rule = (f"smallest reading within {tol} m of the file's largest reading {largest}"
                if tol > 0 else "the file's largest reading")
    else:
        mr = max_range
        rule = "given"
    beam_counts = sorted({r.shape[0] for r in ranges})
    angles = {}
    for n in beam_counts:
        if angle_increment is None and n not in _KNOWN_BEAM_COUNTS:
            logger.warning("%s: %d-beam scans; assuming a 180-degree field of view with "
                           "Delta = %s (pass angle_increment= if that is wrong)", path, n,
                           "pi/n" if n % 2 == 0 else "pi/(n-1)")
        angles[n] = carmen_beam_angles(n, angle_increment)
        angles[n].setflags(write=False)
    scans = []
    for i, (r, pose) in enumerate(zip(ranges, poses, strict=True)):
        try:
            scans.append(Scan(pose, angles[r.shape[0]], r, mr, float(i)))
        except ValidationError as exc:  # pragma: no cover - checked above
            raise FileFormatError(f"{path}, line {linenos[i]}: invalid scan: {exc}") from None
    flat = np.concatenate(ranges)
    no_return = float(np.mean(flat >= mr))
    metadata = {
        "format": "carmen",
        "max_range": mr,
        "max_range_rule": rule,
        "largest_range": largest,
        "implausible_readings": n_implausible,
        "no_return_fraction": no_return,
        "beam_counts": beam_counts,
        "angle_convention": ("-pi/2 + i*Delta, Delta = pi/n (even n) or pi/(n-1) (odd n)"
                             if angle_increment is None else f"-pi/2 + i*{angle_increment}"),
        "time": "scan index in file order (the log's timestamps are unreliable)",
        "ipc_timestamps": stamps,
        "ignored_messages": dict(ignored),
    }
    logger.info("%s: %d scans, beams %s, max_range %.3f m (%s), %.1f%% no return", path,
                len(scans), beam_counts, mr, rule, 100 * no_return)
    return ScanSequence(scans, source=str(path), metadata=metadata)
