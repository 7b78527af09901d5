"""potmap's own scan sequence file: a versioned npz (no pickle).

Keys: ``poses (S, 3)``, ``angles (S, B)``, ``ranges (S, B)``, ``times (S,)``,
``max_range (S,)``; the JSON header holds ``source`` and ``metadata`` (e.g. the simulator's world
parameters). All scans in one file have the same number of beams.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..data.scan import Scan, ScanSequence
from ..errors import FileFormatError, ValidationError
from .atomic import load_npz, save_npz

__all__ = ["save_scans", "load_scans", "KIND", "VERSION"]

KIND = "scan-sequence"
VERSION = 1


def save_scans(path: str | Path, scans: ScanSequence) -> Path:
    """Write ``scans`` to ``path`` (``.npz``) atomically."""
    if len(scans) == 0:
        raise ValidationError("scans is empty: there is nothing to save")
    nb = {s.n_beams for s in scans}
    if len(nb) != 1:
        raise ValidationError(f"all scans must have the same number of beams to be saved, got {sorted(nb)}")
    arrays = {
        "poses": scans.poses,
        "angles": np.stack([s.angles for s in scans]),
        "ranges": np.stack([s.ranges for s in scans]),
        "times": scans.times,
        "max_range": np.array([s.max_range for s in scans]),
    }
    meta = {"source": scans.source, "metadata": scans.metadata}
    return save_npz(path, kind=KIND, version=VERSION, meta=meta, arrays=arrays)


def load_scans(path: str | Path) -> ScanSequence:
    """Read a file written by :func:`save_scans`."""
    meta, arr = load_npz(path, kind=KIND, versions=(VERSION,))
    try:
        poses, angles, ranges = arr["poses"], arr["angles"], arr["ranges"]
        times, max_range = arr["times"], arr["max_range"]
    except KeyError as exc:
        raise FileFormatError(f"{path}: scan-sequence file lacks key {exc}") from None
    s = poses.shape[0]
    if not (angles.shape[0] == ranges.shape[0] == times.shape[0] == max_range.shape[0] == s) \
            or angles.shape != ranges.shape:
        raise FileFormatError(f"{path}: inconsistent array shapes in scan-sequence file")
    try:
        scans = [Scan(poses[i], angles[i], ranges[i], float(max_range[i]), float(times[i]))
                 for i in range(s)]
    except ValidationError as exc:
        raise FileFormatError(f"{path}: invalid scan: {exc}") from None
    return ScanSequence(scans, source=str(path), metadata=meta.get("metadata", {}))
