"""Keyframes: transport only the scans that see space no earlier transport covered.

Consecutive LIDAR scans overlap almost entirely, and the transport of a scan whose sectors
were all transported before adds copies of kernels the map already holds. :class:`Coverage`
keeps the set of cells (``cell`` metres, default 1 m) of the hits of every transported scan;
a scan whose hits lie in covered cells for all but a fraction ``novelty`` of them is not
transported (a keyframe rule on what the scan sees rather than on how far the pose moved, so
a robot turning on the spot still gets its new view transported).

Examples
--------
>>> import numpy as np
>>> cov = Coverage(cell=1.0)
>>> P = np.array([[0.2, 0.3], [5.5, 1.0]])
>>> cov.novelty(P)
1.0
>>> cov.add(P); cov.novelty(P + 0.1)
0.0
"""

from __future__ import annotations

import numpy as np

from .._validation import check_positive

__all__ = ["Coverage"]


class Coverage:
    """Cells already covered by transported scans (see the module docstring)."""

    def __init__(self, cell: float = 1.0) -> None:
        self.cell = check_positive("keyframe_cell", cell)
        self._keys = np.zeros(0, dtype=np.int64)

    def _cells(self, P: np.ndarray) -> np.ndarray:
        ij = np.floor(np.asarray(P, dtype=np.float64) / self.cell).astype(np.int64)
        return (ij[:, 0] + (1 << 31)) * (1 << 32) + (ij[:, 1] + (1 << 31))

    def novelty(self, P: np.ndarray) -> float:
        """Fraction of the points ``P`` (n, 2) in cells no transported scan covered (1.0 for
        no points: a scan that sees nothing is never skipped for having been seen)."""
        if len(P) == 0:
            return 1.0
        return float(1.0 - np.isin(self._cells(P), self._keys, assume_unique=False).mean())

    def add(self, P: np.ndarray) -> None:
        """Mark the cells of the points ``P`` as covered."""
        if len(P):
            self._keys = np.union1d(self._keys, self._cells(P))
