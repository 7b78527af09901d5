"""Held-out test protocols (both seeded; training never sees a test beam).

``beams``
    In every scan, ``test_fraction`` (default 20%) of the beams are held out; their hits and
    free samples are the test points.
``blocks``
    ``test_fraction`` (default 10%) of the scans are held out as random blocks of
    ``block_length`` (default 40) consecutive scans, as in the Hilbert maps reference protocol.

A :class:`HoldOut` stores, per scan, which beams are test beams. Test points are sampled with
their own seeded generator, so every model sees exactly the same test set for a seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .._validation import check_in, check_int
from ..errors import ValidationError
from .points import LabelledPoints
from .sampling import DEFAULT_FREE_DENSITY, DEFAULT_MARGIN, scan_to_points
from .scan import Scan, ScanSequence

__all__ = ["HoldOut", "make_holdout", "split_points", "PROTOCOLS"]

PROTOCOLS = ("beams", "blocks")
_DEFAULT_FRACTION = {"beams": 0.2, "blocks": 0.1}


def _subset_beams(scan: Scan, keep: np.ndarray) -> Scan:
    return Scan(scan.pose, scan.angles[keep], scan.ranges[keep], scan.max_range, scan.time)


@dataclass(frozen=True, eq=False)
class HoldOut:
    """Which beams of which scans are held out for testing.

    Attributes
    ----------
    protocol : str
    seed : int
    test_masks : list of bool arrays, one per scan (True = test beam)
    """

    protocol: str
    seed: int
    test_masks: list[np.ndarray]

    @property
    def test_scan_indices(self) -> np.ndarray:
        """Scans with at least one test beam."""
        return np.array([i for i, m in enumerate(self.test_masks) if m.any()], dtype=np.int64)

    def _check(self, scans: ScanSequence) -> None:
        if len(scans) != len(self.test_masks):
            raise ValidationError(
                f"this hold-out was made for {len(self.test_masks)} scans, got {len(scans)}")

    def train_scans(self, scans: ScanSequence) -> tuple[ScanSequence, np.ndarray]:
        """Scans restricted to their training beams (scans with none are dropped).

        Returns the sequence and the original index of each kept scan.
        """
        self._check(scans)
        kept, idx = [], []
        for i, (s, m) in enumerate(zip(scans, self.test_masks, strict=True)):
            if (~m).any():
                kept.append(s if not m.any() else _subset_beams(s, ~m))
                idx.append(i)
        return ScanSequence(kept, scans.source, dict(scans.metadata)), np.array(idx, np.int64)

    def test_points(self, scans: ScanSequence, *, free_density: float = DEFAULT_FREE_DENSITY,
                    margin: float = DEFAULT_MARGIN, free_range: float | None = None
                    ) -> LabelledPoints:
        """Labelled points of the test beams (seeded by the hold-out's seed)."""
        self._check(scans)
        rng = np.random.default_rng([self.seed, 7919])
        parts = [
            scan_to_points(s, beams=np.flatnonzero(m), scan_index=i, free_density=free_density,
                           margin=margin, free_range=free_range, random_state=rng)
            for i, (s, m) in enumerate(zip(scans, self.test_masks, strict=True)) if m.any()
        ]
        return LabelledPoints.concatenate(parts)

    def train_points(self, scans: ScanSequence, *, free_density: float = DEFAULT_FREE_DENSITY,
                     margin: float = DEFAULT_MARGIN, free_range: float | None = None,
                     random_state=None) -> LabelledPoints:
        """Labelled points of the training beams."""
        self._check(scans)
        rng = np.random.default_rng([self.seed, 104729]) if random_state is None else random_state
        parts = [
            scan_to_points(s, beams=np.flatnonzero(~m), scan_index=i, free_density=free_density,
                           margin=margin, free_range=free_range, random_state=rng)
            for i, (s, m) in enumerate(zip(scans, self.test_masks, strict=True)) if (~m).any()
        ]
        return LabelledPoints.concatenate(parts)


def _block_scans(n_scans: int, fraction: float, block_length: int, rng) -> np.ndarray:
    n_blocks_total = max(1, n_scans // block_length)
    k = max(1, int(round(fraction * n_scans / block_length)))
    if n_scans < 2 * block_length:
        # too few scans for whole blocks: hold out one block of fraction * n_scans scans
        length = max(1, int(round(fraction * n_scans)))
        start = int(rng.integers(0, n_scans - length + 1))
        return np.arange(start, start + length)
    k = min(k, n_blocks_total - 1)
    chosen = np.sort(rng.choice(n_blocks_total, size=k, replace=False))
    return np.concatenate([np.arange(c * block_length, (c + 1) * block_length) for c in chosen])


def make_holdout(scans: ScanSequence, protocol: str = "beams", seed: int = 0, *,
                 test_fraction: float | None = None, block_length: int = 40) -> HoldOut:
    """Build a seeded hold-out for ``scans``.

    Examples
    --------
    >>> import numpy as np
    >>> from potmap.data import Scan, ScanSequence
    >>> seq = ScanSequence([Scan([0, 0, 0], np.linspace(-1, 1, 10), np.ones(10), 5.0)] * 3)
    >>> h = make_holdout(seq, "beams", seed=0)
    >>> [int(m.sum()) for m in h.test_masks]
    [2, 2, 2]
    """
    check_in("protocol", protocol, PROTOCOLS)
    seed = check_int("seed", seed)
    block_length = check_int("block_length", block_length, minimum=1)
    frac = _DEFAULT_FRACTION[protocol] if test_fraction is None else float(test_fraction)
    if not 0.0 < frac < 1.0:
        raise ValidationError(f"test_fraction must be in (0, 1), got {test_fraction!r}")
    if len(scans) == 0:
        raise ValidationError("scans is empty: a hold-out needs at least one scan")
    rng = np.random.default_rng(seed)
    if protocol == "beams":
        masks = []
        for s in scans:
            m = np.zeros(s.n_beams, dtype=bool)
            k = int(round(frac * s.n_beams))
            if k:
                m[rng.choice(s.n_beams, size=k, replace=False)] = True
            masks.append(m)
    else:
        if len(scans) < 2:
            raise ValidationError("protocol 'blocks' needs at least 2 scans")
        test = np.zeros(len(scans), dtype=bool)
        test[_block_scans(len(scans), frac, block_length, rng)] = True
        masks = [np.full(s.n_beams, t) for s, t in zip(scans, test, strict=True)]
    return HoldOut(protocol, seed, masks)


def split_points(points: LabelledPoints, protocol: str = "beams", seed: int = 0, *,
                 test_fraction: float | None = None, block_length: int = 40
                 ) -> tuple[LabelledPoints, LabelledPoints]:
    """Split point-only data (no beams) into ``(train, test)``.

    ``beams``: each point is its own beam, ``test_fraction`` of every scan's points are held out.
    ``blocks``: whole scan ids are held out in blocks of ``block_length`` consecutive ids.
    """
    check_in("protocol", protocol, PROTOCOLS)
    seed = check_int("seed", seed)
    frac = _DEFAULT_FRACTION[protocol] if test_fraction is None else float(test_fraction)
    if not 0.0 < frac < 1.0:
        raise ValidationError(f"test_fraction must be in (0, 1), got {test_fraction!r}")
    rng = np.random.default_rng(seed)
    if protocol == "beams":
        test = rng.random(len(points)) < frac
    else:
        ids = np.unique(points.scan)
        if ids.size < 2:
            raise ValidationError("protocol 'blocks' needs points from at least 2 scans")
        held = ids[_block_scans(ids.size, frac, block_length, rng)]
        test = np.isin(points.scan, held)
    return points.select(~test), points.select(test)
