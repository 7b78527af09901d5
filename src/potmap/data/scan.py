"""LIDAR scans and scan sequences.

A :class:`Scan` is one sweep of a 2-D range sensor: the sensor pose ``(x, y, theta)`` in a
fixed world frame, the beam angles relative to the sensor heading (counter-clockwise, radians),
the measured ranges in metres, the sensor's maximum range and a timestamp. A range equal to or
above ``max_range`` means *no return*: the beam saw nothing out to ``max_range``.

A :class:`ScanSequence` is an ordered list of scans that knows where it came from.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .._validation import check_positive
from ..errors import ValidationError

__all__ = ["Scan", "ScanSequence", "NO_RETURN_QUANTILE", "as_scan_sequence"]

#: a beam without a return is credited free up to this quantile of its scan's hit ranges
#: (:meth:`Scan.reach`; chosen on the dev logs: docs/defaults.md, "Beams without a return")
NO_RETURN_QUANTILE = 0.9


@dataclass(frozen=True, eq=False)
class Scan:
    """One 2-D LIDAR scan.

    Parameters
    ----------
    pose : array-like of shape (3,)
        Sensor pose ``(x, y, theta)`` in metres and radians, world frame.
    angles : array-like of shape (n,)
        Beam angles relative to the sensor heading, counter-clockwise, radians.
    ranges : array-like of shape (n,)
        Measured ranges in metres, >= 0. Values >= ``max_range`` mean no return.
    max_range : float
        Maximum range of the sensor in metres.
    time : float, default 0.0
        Timestamp in seconds (or the scan index where the source has no usable clock).

    Examples
    --------
    >>> import numpy as np
    >>> s = Scan(pose=[0, 0, 0], angles=np.linspace(-1, 1, 5), ranges=[1, 2, 30, 2, 1], max_range=30)
    >>> s.returned.tolist()
    [True, True, False, True, True]
    >>> s.endpoints().shape
    (5, 2)
    """

    pose: np.ndarray
    angles: np.ndarray
    ranges: np.ndarray
    max_range: float
    time: float = 0.0

    def __post_init__(self) -> None:
        pose = np.asarray(self.pose, dtype=np.float64)
        if pose.shape != (3,):
            raise ValidationError(f"pose must have shape (3,) = (x, y, theta), got shape {pose.shape}")
        if not np.isfinite(pose).all():
            raise ValidationError(f"pose must be finite, got {pose.tolist()}")
        angles = np.asarray(self.angles, dtype=np.float64)
        ranges = np.asarray(self.ranges, dtype=np.float64)
        if angles.ndim != 1:
            raise ValidationError(f"angles must be 1-D, got shape {angles.shape}")
        if ranges.shape != angles.shape:
            raise ValidationError(
                f"ranges must have the same shape as angles {angles.shape}, got {ranges.shape}"
            )
        if not np.isfinite(angles).all():
            raise ValidationError("angles must be finite")
        if np.isnan(ranges).any():
            i = int(np.argmax(np.isnan(ranges)))
            raise ValidationError(
                f"ranges contains NaN (beam {i}); use a value >= max_range for 'no return'"
            )
        if np.isinf(ranges).any():
            i = int(np.argmax(np.isinf(ranges)))
            raise ValidationError(
                f"ranges contains inf (beam {i}); use a value >= max_range for 'no return'"
            )
        if (ranges < 0).any():
            i = int(np.argmax(ranges < 0))
            raise ValidationError(f"ranges must be >= 0, got {ranges[i]!r} at beam {i}")
        max_range = check_positive("max_range", self.max_range)
        time = float(self.time)
        if not np.isfinite(time):
            raise ValidationError(f"time must be finite, got {self.time!r}")
        for a in (pose, angles, ranges):
            a.setflags(write=False)
        object.__setattr__(self, "pose", pose)
        object.__setattr__(self, "angles", angles)
        object.__setattr__(self, "ranges", ranges)
        object.__setattr__(self, "max_range", max_range)
        object.__setattr__(self, "time", time)

    @property
    def n_beams(self) -> int:
        return int(self.angles.shape[0])

    @property
    def returned(self) -> np.ndarray:
        """Boolean mask of beams that hit something (range > 0 and below ``max_range``)."""
        return (self.ranges < self.max_range) & (self.ranges > 0)

    @property
    def origin(self) -> np.ndarray:
        return self.pose[:2]

    def world_angles(self) -> np.ndarray:
        """Beam directions in the world frame (radians)."""
        return self.angles + self.pose[2]

    def endpoints(self, max_range: float | None = None) -> np.ndarray:
        """Beam end points in world coordinates, ``(n, 2)``; no-return beams end at ``max_range``."""
        r = np.minimum(self.ranges, self.max_range if max_range is None else max_range)
        a = self.world_angles()
        return np.column_stack([self.pose[0] + r * np.cos(a), self.pose[1] + r * np.sin(a)])

    def hits(self) -> np.ndarray:
        """World coordinates of the returned beams' end points, ``(k, 2)``."""
        return self.endpoints()[self.returned]

    def reach(self) -> float:
        """How far this scan sees: the ``NO_RETURN_QUANTILE`` (90 %) quantile of its returned
        beams' ranges (0 without a return). It is the free length credited by default to a
        beam without a return (:func:`potmap.data.sampling.no_return_cap`)."""
        cached = self.__dict__.get("_reach")
        if cached is not None:
            return cached
        r = self.ranges[self.returned]
        if r.size == 0:
            value = 0.0
        else:  # np.quantile's linear rule, from a partition (a fraction of its cost per scan)
            pos = NO_RETURN_QUANTILE * (r.size - 1)
            lo = int(np.floor(pos))
            hi = min(lo + 1, r.size - 1)
            part = np.partition(r, (lo, hi))
            value = float(min(part[lo] + (pos - lo) * (part[hi] - part[lo]), self.max_range))
        object.__setattr__(self, "_reach", value)  # the scan is immutable: computed once
        return value

    def observed_endpoints(self) -> np.ndarray:
        """Where each beam's observation ends, ``(n, 2)``: its hit, or for a beam without a
        return the point at the scan's :meth:`reach` (the free space credited to it)."""
        r = np.where(self.returned, self.ranges, self.reach())
        a = self.world_angles()
        return np.column_stack([self.pose[0] + r * np.cos(a), self.pose[1] + r * np.sin(a)])


@dataclass(eq=False)
class ScanSequence(Sequence):
    """An ordered sequence of scans with its provenance.

    Parameters
    ----------
    scans : list of Scan
    source : str
        Where the scans came from (a file path or a generator description).
    metadata : dict
        Free-form JSON-serialisable information (format, simulator parameters, ...).
    """

    scans: list[Scan]
    source: str = ""
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.scans = list(self.scans)
        for i, s in enumerate(self.scans):
            if not isinstance(s, Scan):
                raise ValidationError(f"scans[{i}] must be a Scan, got {type(s).__name__}")

    def __len__(self) -> int:
        return len(self.scans)

    def __iter__(self) -> Iterator[Scan]:
        return iter(self.scans)

    def __getitem__(self, idx):  # type: ignore[override]
        if isinstance(idx, slice):
            return ScanSequence(self.scans[idx], source=self.source, metadata=dict(self.metadata))
        return self.scans[idx]

    def subset(self, indices: Iterable[int]) -> ScanSequence:
        """A new sequence holding the scans at ``indices`` (in that order)."""
        return ScanSequence([self.scans[int(i)] for i in indices], self.source, dict(self.metadata))

    @property
    def poses(self) -> np.ndarray:
        """All sensor poses, ``(n_scans, 3)``."""
        if not self.scans:
            return np.zeros((0, 3))
        return np.stack([s.pose for s in self.scans])

    @property
    def times(self) -> np.ndarray:
        return np.array([s.time for s in self.scans], dtype=np.float64)

    @property
    def max_range(self) -> float:
        return max((s.max_range for s in self.scans), default=0.0)

    def bounds(self, max_range: float | None = None) -> tuple[float, float, float, float]:
        """Bounding box ``(xmin, ymin, xmax, ymax)`` of all poses and beam end points.

        No-return beams count up to ``max_range``; by default up to each scan's
        :meth:`Scan.reach`, as far as the maps credit them free space.
        """
        if not self.scans:
            raise ValidationError("the scan sequence is empty: it has no bounds")
        lo = np.array([np.inf, np.inf])
        hi = -lo
        for s in self.scans:
            ends = s.observed_endpoints() if max_range is None else s.endpoints(max_range)
            pts = np.vstack([ends, s.origin[None]])
            lo = np.minimum(lo, pts.min(0))
            hi = np.maximum(hi, pts.max(0))
        return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])

    def __repr__(self) -> str:
        return f"ScanSequence(n_scans={len(self)}, source={self.source!r})"


def as_scan_sequence(target, name: str = "target") -> ScanSequence:
    """``target`` as a non-empty ScanSequence: a Scan or a list of Scan is wrapped; anything
    else, or no scan at all, raises ``ValidationError`` naming ``name``.

    Examples
    --------
    >>> as_scan_sequence([])
    Traceback (most recent call last):
    ...
    potmap.errors.ValidationError: the target has no scans
    """
    if isinstance(target, Scan):
        return ScanSequence([target])
    if not isinstance(target, ScanSequence):
        try:
            target = ScanSequence(list(target))
        except TypeError:
            raise ValidationError(
                f"{name} must be a ScanSequence or a list of Scan, got {type(target).__name__}"
            ) from None
    if len(target) == 0:
        raise ValidationError(f"the {name} has no scans")
    return target
