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
from .config import KeyframeConfig

__all__ = ["Coverage", "Keyframes"]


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


class Keyframes:
    """Which scans (or sectors) are transported, by :class:`KeyframeConfig`'s novelty rule.

    Parameters
    ----------
    config : KeyframeConfig
    radius : float
        Only hits within this distance of the sensor count (the sector radius).

    Attributes
    ----------
    stats : dict, ``keyframe_unit="sector"``: the non-empty sectors seen (``sectors``) and
        transported (``transported``)

    Examples
    --------
    >>> from potmap.sim import simulate
    >>> scan = simulate("indoor", n_scans=1, seed=0)[0]
    >>> kf = Keyframes(KeyframeConfig(keyframe_novelty=0.5), radius=20.0)
    >>> kf.skip(scan, n_transported=0), kf.skip(scan, n_transported=1)
    (False, True)
    """

    def __init__(self, config: KeyframeConfig, radius: float) -> None:
        c = config.check()
        self.config = config
        self.novelty = c["keyframe_novelty"]
        self.unit = c["keyframe_unit"]
        self.radius = float(radius)
        self.coverage = Coverage(c["keyframe_cell"])
        self.stats = {"sectors": 0, "transported": 0}

    @property
    def per_sector(self) -> bool:
        """Whether the rule keeps or drops sectors (rather than whole scans)."""
        return self.novelty is not None and self.unit == "sector"

    def skip(self, scan, n_transported: int) -> bool:
        """Whether ``scan`` is not transported (``keyframe_unit="scan"``): once a scan was
        transported, one whose hits within ``radius`` lie in covered cells, all but a
        fraction ``keyframe_novelty`` of them; a kept scan's cells are marked covered."""
        if self.novelty is None or self.unit != "scan":
            return False
        hits = scan.hits()
        d = hits - scan.pose[:2]
        hits = hits[(d * d).sum(1) <= self.radius ** 2]
        if n_transported and self.coverage.novelty(hits) < self.novelty:
            return True
        self.coverage.add(hits)
        return False

    def novel_sectors(self, sectors: list[dict]) -> list[dict]:
        """The sectors (``keyframe_unit="sector"``) with at least a fraction
        ``keyframe_novelty`` of their hits (free points where they have no hits) in cells no
        earlier transport covered; their cells are then marked covered."""
        cov = self.coverage
        pts = [s["world"][0] if s["world"][0].shape[0] else s["world"][1] for s in sectors]
        keep = [cov.novelty(P) >= self.novelty for P in pts]
        for P, k in zip(pts, keep, strict=True):
            if k:
                cov.add(P)
        self.stats["sectors"] += len(sectors)
        self.stats["transported"] += int(sum(keep))
        return [s for s, k in zip(sectors, keep, strict=True) if k]
