"""The 2-D "virtual laser" file derived from KITTI raw drive 2011_09_26_drive_0013.

``kitti0013_2d_scans.npz`` holds, per Velodyne frame, the smallest horizontal range in each of
720 azimuth bins within a height band (see the data README):

======================  ==================  ====================================================
key                     shape, dtype        meaning
======================  ==================  ====================================================
``ranges``              (F, B) float32      metres; ``inf`` = no return within 80 m
``angles``              (B,) float32        bin azimuths in the Velodyne frame (CCW from forward)
``pose_xyyaw``          (F, 3) float64      Velodyne pose ``x, y, yaw`` in the world frame
``frame`` (optional)    (F,) int            frame index (10 Hz)
``timestamp`` (opt.)    (F,) str            Velodyne timestamps, kept in the metadata
``params`` (opt.)       (1,) str            a summary of how the file was made
======================  ==================  ====================================================

The file is read with ``allow_pickle=False``; object arrays are refused.
"""

from __future__ import annotations

import logging
import zipfile
from pathlib import Path

import numpy as np

from .._validation import check_positive
from ..data.scan import Scan, ScanSequence
from ..errors import FileFormatError

__all__ = ["load_kitti"]

logger = logging.getLogger(__name__)


def _open_npz(path: Path, *, what: str) -> np.lib.npyio.NpzFile:
    """``np.load(path, allow_pickle=False)`` with :class:`FileFormatError` for unusable files."""
    if not path.exists():
        raise FileFormatError(f"{path}: no such file (expected {what})")
    if not path.is_file():
        raise FileFormatError(f"{path}: not a regular file (expected {what})")
    if not zipfile.is_zipfile(path):
        raise FileFormatError(f"{path}: not an npz file (not a zip archive); expected {what}")
    try:
        z = np.load(path, allow_pickle=False)
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as exc:
        raise FileFormatError(f"{path}: corrupt npz file ({exc}); expected {what}") from None
    if not isinstance(z, np.lib.npyio.NpzFile):  # pragma: no cover - zip that is a plain .npy?
        raise FileFormatError(f"{path}: not an npz archive; expected {what}")
    return z


def _npz_array(z: np.lib.npyio.NpzFile, key: str, path: Path, *, what: str) -> np.ndarray:
    """Read one key of an open npz, naming the file and key in every error."""
    if key not in z.files:
        raise FileFormatError(
            f"{path}: key {key!r} is missing (keys present: {sorted(z.files)}); expected {what}")
    try:
        return z[key]
    except ValueError as exc:  # object arrays with allow_pickle=False
        raise FileFormatError(
            f"{path}: key {key!r} cannot be read without pickle ({exc}); expected a numeric "
            f"array in {what}") from None
    except (zipfile.BadZipFile, OSError, EOFError) as exc:
        raise FileFormatError(f"{path}: key {key!r} is corrupt ({exc})") from None


def _numeric(a: np.ndarray, key: str, path: Path) -> np.ndarray:
    if a.dtype.kind not in "biuf":
        raise FileFormatError(f"{path}: key {key!r} must be numeric, got dtype {a.dtype}")
    return a.astype(np.float64)


def load_kitti(path: str | Path, *, max_range: float = 80.0, rate_hz: float = 10.0) -> ScanSequence:
    """Read the 2-D KITTI scan file ``kitti0013_2d_scans.npz``.

    Parameters
    ----------
    path : str or Path
        The npz file.
    max_range : float, default 80.0
        Sensor maximum range in metres (the file's range cut-off). ``inf`` bins become
        ``max_range``, i.e. no return; any finite reading ``>= max_range`` is also no return.
    rate_hz : float, default 10.0
        Frame rate; scan ``time`` is ``frame / rate_hz`` seconds.

    Returns
    -------
    ScanSequence
        One scan per frame; ``metadata`` holds ``format``, ``max_range``, ``frames``,
        ``timestamps`` and ``params`` (where the file has them).

    Raises
    ------
    FileFormatError
        For a missing or corrupt file, a missing key, an object array, a shape mismatch, NaN or
        negative ranges, or non-finite poses; the message names the file and the key.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "k.npz"
    >>> np.savez(p, ranges=np.array([[5.0, np.inf]], np.float32), angles=np.array([0.0, 1.0]),
    ...          pose_xyyaw=np.zeros((1, 3)), frame=np.array([3]))
    >>> seq = load_kitti(p)
    >>> seq[0].ranges.tolist(), seq[0].returned.tolist(), seq[0].time
    ([5.0, 80.0], [True, False], 0.3)
    """
    path = Path(path)
    max_range = check_positive("max_range", max_range)
    rate_hz = check_positive("rate_hz", rate_hz)
    what = "the 2-D KITTI scan file (keys ranges, angles, pose_xyyaw, frame)"
    with _open_npz(path, what=what) as z:
        ranges = _numeric(_npz_array(z, "ranges", path, what=what), "ranges", path)
        angles = _numeric(_npz_array(z, "angles", path, what=what), "angles", path)
        poses = _numeric(_npz_array(z, "pose_xyyaw", path, what=what), "pose_xyyaw", path)
        if ranges.ndim != 2:
            raise FileFormatError(f"{path}: key 'ranges' must have shape (frames, beams), "
                                  f"got {ranges.shape}")
        f, b = ranges.shape
        if f == 0 or b == 0:
            raise FileFormatError(f"{path}: key 'ranges' holds no scans (shape {ranges.shape}); "
                                  f"expected {what} with at least one frame of beams")
        if angles.shape != (b,):
            raise FileFormatError(f"{path}: key 'angles' must have shape ({b},) to match "
                                  f"'ranges' {ranges.shape}, got {angles.shape}")
        if poses.shape != (f, 3):
            raise FileFormatError(f"{path}: key 'pose_xyyaw' must have shape ({f}, 3) to match "
                                  f"'ranges' {ranges.shape}, got {poses.shape}")
        if "frame" in z.files:
            frames = _numeric(_npz_array(z, "frame", path, what=what), "frame", path).reshape(-1)
            if frames.shape != (f,):
                raise FileFormatError(f"{path}: key 'frame' must have shape ({f},), got "
                                      f"{frames.shape}")
        else:
            frames = np.arange(f, dtype=np.float64)
        stamps = params = None
        if "timestamp" in z.files:
            ts = _npz_array(z, "timestamp", path, what=what).reshape(-1)
            stamps = [str(v) for v in ts] if ts.shape == (f,) else None
        if "params" in z.files:
            params = " ".join(str(v) for v in _npz_array(z, "params", path, what=what).reshape(-1))
    if not np.isfinite(angles).all():
        raise FileFormatError(f"{path}: key 'angles' contains non-finite values")
    if not np.isfinite(poses).all():
        i = int(np.argwhere(~np.isfinite(poses))[0, 0])
        raise FileFormatError(f"{path}: key 'pose_xyyaw' is not finite at frame {i}")
    if not np.isfinite(frames).all():
        raise FileFormatError(f"{path}: key 'frame' contains non-finite values")
    bad = np.isnan(ranges) | (ranges < 0) | (ranges == -np.inf)
    if bad.any():
        i, j = (int(v) for v in np.argwhere(bad)[0])
        raise FileFormatError(f"{path}: key 'ranges' has {float(ranges[i, j])} at frame {i}, bin {j}; "
                              "ranges must be >= 0 or +inf (no return)")
    ranges = np.where(np.isposinf(ranges), max_range, ranges)
    angles.setflags(write=False)
    scans = [Scan(poses[i], angles, ranges[i], max_range, float(frames[i]) / rate_hz)
             for i in range(f)]
    metadata: dict = {"format": "kitti-2d", "max_range": max_range, "rate_hz": rate_hz,
                      "frames": [int(v) if float(v).is_integer() else float(v) for v in frames],
                      "no_return_fraction": float(np.mean(ranges >= max_range)) if f else 0.0}
    if stamps is not None:
        metadata["timestamps"] = stamps
    if params is not None:
        metadata["params"] = params
    logger.info("%s: %d frames of %d bins, max_range %.1f m", path, f, b, max_range)
    return ScanSequence(scans, source=str(path), metadata=metadata)
