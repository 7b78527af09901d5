"""Labelled point sets: the training and test data of every occupancy model.

Scans become labelled points by :func:`potmap.data.sampling.scans_to_points`; point-based formats
(BHM CSV, the CARLA test sets) load as a :class:`LabelledPoints` directly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .._validation import check_labels, check_points
from ..errors import ValidationError

__all__ = ["LabelledPoints"]


@dataclass(frozen=True, eq=False)
class LabelledPoints:
    """Points with occupancy labels and the scan and beam each came from.

    Parameters
    ----------
    X : ndarray of shape (n, 2)
        World coordinates in metres.
    y : ndarray of shape (n,)
        1 = occupied (a LIDAR hit), 0 = free (a sample along a beam).
    scan : ndarray of shape (n,), int
        Index of the scan (or time step) the point came from.
    beam : ndarray of shape (n,), int
        Index of the beam within its scan; for point-only data, a unique id per point.
    """

    X: np.ndarray
    y: np.ndarray
    scan: np.ndarray
    beam: np.ndarray

    def __post_init__(self) -> None:
        X = check_points("X", self.X)
        n = X.shape[0]
        y = check_labels("y", self.y, n)
        scan = np.asarray(self.scan, dtype=np.int64).reshape(-1)
        beam = np.asarray(self.beam, dtype=np.int64).reshape(-1)
        if scan.shape != (n,) or beam.shape != (n,):
            raise ValidationError(
                f"scan and beam must have shape ({n},), got {scan.shape} and {beam.shape}")
        object.__setattr__(self, "X", X)
        object.__setattr__(self, "y", y)
        object.__setattr__(self, "scan", scan)
        object.__setattr__(self, "beam", beam)

    def __len__(self) -> int:
        return int(self.X.shape[0])

    @classmethod
    def empty(cls) -> LabelledPoints:
        z = np.zeros(0, dtype=np.int64)
        return cls(np.zeros((0, 2)), np.zeros(0, dtype=np.int8), z, z)

    @classmethod
    def concatenate(cls, parts: list[LabelledPoints]) -> LabelledPoints:
        if not parts:
            return cls.empty()
        return cls(np.concatenate([p.X for p in parts]), np.concatenate([p.y for p in parts]),
                   np.concatenate([p.scan for p in parts]), np.concatenate([p.beam for p in parts]))

    def select(self, mask: np.ndarray) -> LabelledPoints:
        """The points where ``mask`` (boolean or an index array) selects."""
        return LabelledPoints(self.X[mask], self.y[mask], self.scan[mask], self.beam[mask])

    @property
    def n_occupied(self) -> int:
        return int(self.y.sum())

    @property
    def n_free(self) -> int:
        return len(self) - self.n_occupied
