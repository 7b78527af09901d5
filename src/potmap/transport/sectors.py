"""Sectors of a scan, their normalisation, and the choice of source sectors for atoms.

Sectors
-------
A scan is cut into circular sectors around the sensor: sector ``k`` holds the points within
``radius`` (default 20 m) of the sensor whose beam angle (sensor frame) lies in
``[a0 + k w, a0 + (k + 1) w)``, with ``w = 2 pi / n_sectors`` (default 5 sectors of 72 deg) and
``a0`` the scan's first beam angle. Sectors tile the scan's field of view, so a 360 deg scanner
gets ``n_sectors`` sectors and a 180 deg one ``ceil(n_sectors / 2)`` (the last one may be
narrower). Hits are the returned beams' end points within ``radius``; free points are placed
along the beams at ``free_density`` points per metre, *stratified* (evenly spaced fractions of
each beam, the density of :func:`potmap.data.scan_to_points` without its randomness), so that
identical scans give identical point clouds and an identity transfer is exact.

Normalisation (for both atoms and target sectors)
-------------------------------------------------
``x_n = R(-psi) (x - c) / scale_m`` with ``c`` the hit centroid (the free-point centroid
when the sector has no hits), ``psi`` the world bearing of the sector's middle (so every
sector "looks" along +x, with the sensor behind it) and ``scale_m = 50``, the metres per
normalised unit (the authors' ``scale_factor = 1/50``; called ``length_scale`` before, a name
too close to a kernel's ``lengthscale``, which is another thing): their Sinkhorn regularisations (0.005 for ranking, 0.0005 for the
high-quality solve on a max-normalised cost) are meant for these units, so they carry over
unchanged. (The authors rotate atoms by the scan bearing and do not rotate target sectors; with
both rotated to their own middle bearing, rotation 0 is the natural alignment and the 9
searched rotations are relative.) Kernels keep their precision ``gamma`` in world units: hinges
are normalised like points, gammas are untouched (kernels are isotropic, rotation needs no
correction, and scaling is undone before use).

Atom selection
--------------
:func:`select_sectors` picks atoms automatically: every candidate sector (every
``scan_stride``-th scan, sectors with at least ``min_hits`` hits) gets a cheap shape descriptor
-- the median clipped range in ``n_bins`` sub-bearings, divided by ``radius``, plus the fraction
of beams that hit within ``radius`` -- and ``n_atoms`` candidates are chosen by k-medoids on
it (initialised by farthest-point sampling from the medoid), so the dictionary covers the
varied geometries (corridors, corners, open space, walls at several distances) with
representative, not outlying, sectors.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .._validation import check_in, check_int, check_positive
from ..data.sampling import DEFAULT_FREE_DENSITY, DEFAULT_MARGIN, no_return_cap
from ..data.scan import Scan, ScanSequence
from ..errors import ValidationError

__all__ = ["ScanSectors", "TargetSectors", "scan_sectors", "sector_descriptor", "select_sectors",
           "rotation_matrix", "DEFAULT_RADIUS", "DEFAULT_N_SECTORS", "DEFAULT_SCALE_M"]

#: sector radius in metres (authors: ``lidar_radius = 20``)
DEFAULT_RADIUS = 20.0
#: sectors per 360 degrees (authors: 5 x 72 deg)
DEFAULT_N_SECTORS = 5
#: metres per normalised unit of atoms and sectors (authors: ``scale_factor = 1/50``)
DEFAULT_SCALE_M = 50.0


def rotation_matrix(theta: float) -> np.ndarray:
    """Counter-clockwise rotation by ``theta`` radians (acts on column vectors)."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def _normalise(P: np.ndarray, c: np.ndarray, psi: float, scale_m: float) -> np.ndarray:
    return ((P - c) @ rotation_matrix(-psi).T) / scale_m


def _denormalise(P: np.ndarray, c: np.ndarray, psi: float, scale_m: float) -> np.ndarray:
    return (P * scale_m) @ rotation_matrix(psi).T + c


# ---------------------------------------------------------------------------- sectors


@dataclass(eq=False)
class ScanSectors:
    """The labelled points of one scan within ``radius``, with their sector index.

    Attributes
    ----------
    hits, free : (n, 2) / (m, 2) world coordinates
    hit_sector, free_sector : int arrays, the sector of each point
    starts : (n_sectors,) sensor-frame start angle of each sector
    width : float, sector width in radians
    pose : (3,) sensor pose
    """

    hits: np.ndarray
    free: np.ndarray
    hit_sector: np.ndarray
    free_sector: np.ndarray
    starts: np.ndarray
    width: float
    pose: np.ndarray
    radius: float

    @property
    def n_sectors(self) -> int:
        return int(self.starts.shape[0])

    def heading(self, k: int) -> float:
        """World bearing of the middle of sector ``k``."""
        return float(self.pose[2] + self.starts[k] + 0.5 * self.width)

    def sector(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        return self.hits[self.hit_sector == k], self.free[self.free_sector == k]


def _beam_points(scan: Scan, free_density: float, margin: float, radius: float,
                 beams: np.ndarray | None):
    """Hits and *stratified* free points of a scan within ``radius``, with their beam index.

    Free points sit at the fractions ``margin + (1 - 2 margin) (k + 1/2) / n`` of each beam's
    free length (``n = max(1, round(length * free_density))``, the length of a beam with no
    return being the scan's own reach, :func:`potmap.data.sampling.no_return_cap`, as in
    training): the same density as :func:`potmap.data.scan_to_points` but
    deterministic, so that identical scans give identical point clouds (the transport only
    uses them as shape samples; the random sampler is for training and test points).
    """
    idx = np.arange(scan.n_beams) if beams is None else np.asarray(beams, dtype=np.int64)
    r = scan.ranges[idx]
    hit = (r < scan.max_range) & (r > 0)
    length = np.where(hit, r, no_return_cap(scan))
    wa = scan.angles[idx] + scan.pose[2]
    cos, sin = np.cos(wa), np.sin(wa)
    n_free = np.where(length > 0, np.maximum(1, np.rint(length * free_density)), 0).astype(np.int64)
    rep = np.repeat(np.arange(idx.size), n_free)
    start = np.concatenate([[0], np.cumsum(n_free)[:-1]])
    k = np.arange(rep.size) - start[rep]
    frac = margin + (1.0 - 2.0 * margin) * (k + 0.5) / n_free[rep]
    dist = frac * length[rep]
    keep = dist <= radius
    rep, dist = rep[keep], dist[keep]
    free = np.column_stack([scan.pose[0] + dist * cos[rep], scan.pose[1] + dist * sin[rep]])
    hr = r[hit]
    hits = np.column_stack([scan.pose[0] + hr * cos[hit], scan.pose[1] + hr * sin[hit]])
    hk = hr <= radius
    return hits[hk], idx[hit][hk], free, idx[rep]


def scan_sectors(scan: Scan, *, n_sectors: int = DEFAULT_N_SECTORS, radius: float = DEFAULT_RADIUS,
                 free_density: float = DEFAULT_FREE_DENSITY, margin: float = DEFAULT_MARGIN,
                 beams: np.ndarray | None = None, random_state=None) -> ScanSectors:
    """Cut a scan into sectors (see the module docstring).

    ``beams`` restricts the scan to those beam indices (e.g. the training beams of a hold-out).
    Free points are stratified along the beams (deterministic); ``random_state`` is unused and
    kept for API compatibility.
    """
    n_sectors = check_int("n_sectors", n_sectors, minimum=1)
    radius = check_positive("radius", radius)
    free_density = check_positive("free_density", free_density)
    if scan.n_beams == 0:
        raise ValidationError("the scan has no beams")
    H, hb, F, fb = _beam_points(scan, free_density, margin, radius, beams)
    width = 2.0 * math.pi / n_sectors
    a0 = float(scan.angles.min())
    fov = float(scan.angles.max() - a0)
    count = max(1, min(n_sectors, int(math.ceil((fov + 1e-9) / width))))
    if fov >= 2 * math.pi - 2 * math.pi / max(scan.n_beams, 1) - 1e-9:
        count = n_sectors
    starts = a0 + width * np.arange(count)

    def sector_of(b):
        return np.clip(np.floor((scan.angles[b] - a0) / width + 1e-12).astype(np.int64), 0,
                       count - 1)

    return ScanSectors(H, F, sector_of(hb), sector_of(fb), starts, width,
                       np.asarray(scan.pose, dtype=np.float64), radius)


def sector_descriptor(scan: Scan, start: float, width: float, radius: float, n_bins: int = 8
                      ) -> np.ndarray:
    """Cheap shape descriptor of a sector: clipped median range per sub-bearing and hit fraction."""
    ang = scan.angles
    r = np.where(scan.returned, np.minimum(scan.ranges, radius), radius) / radius
    sel = (ang >= start) & (ang < start + width)
    if not sel.any():
        return np.ones(n_bins + 1)
    b = np.clip(((ang[sel] - start) / width * n_bins).astype(np.int64), 0, n_bins - 1)
    rs = r[sel]
    out = np.ones(n_bins + 1)
    for k in range(n_bins):
        v = rs[b == k]
        if v.size:
            out[k] = np.median(v)
    out[n_bins] = float(np.mean(rs < 1.0))
    return out


def _farthest_points(D: np.ndarray, k: int) -> np.ndarray:
    """``k`` indices by farthest-point sampling on a distance matrix, from its medoid."""
    first = int(np.argmin(D.sum(1)))
    med = [first]
    mind = D[first].copy()
    while len(med) < k:
        j = int(np.argmax(mind))
        med.append(j)
        mind = np.minimum(mind, D[j])
    return np.array(med)


def _kmedoids(D: np.ndarray, k: int, n_iter: int = 20) -> np.ndarray:
    """k-medoids (alternating) on a distance matrix, initialised by farthest-point sampling."""
    med = _farthest_points(D, k)
    for _ in range(n_iter):
        assign = np.argmin(D[:, med], axis=1)
        new = med.copy()
        for c in range(k):
            members = np.flatnonzero(assign == c)
            if members.size:
                new[c] = members[np.argmin(D[np.ix_(members, members)].sum(1))]
        if np.array_equal(np.sort(new), np.sort(med)):
            break
        med = new
    return med


def select_sectors(sources: Sequence[ScanSequence], n_atoms: int = 6, *,
                   n_sectors: int = DEFAULT_N_SECTORS, radius: float = DEFAULT_RADIUS,
                   scan_stride: int | None = None, max_candidates: int = 400, min_hits: int = 10,
                   selection: str = "kmedoids", n_bins: int = 8
                   ) -> list[tuple[int, int, int]]:
    """Choose ``n_atoms`` sectors ``(source index, scan index, sector index)`` automatically.

    Parameters
    ----------
    selection : {"kmedoids", "fps"}
        k-medoids on the shape descriptors (default) or plain farthest-point sampling.
    scan_stride : int, optional
        Look at every this many scans (default: enough for about ``max_candidates`` sectors).

    Raises
    ------
    ValidationError
        If no sector has ``min_hits`` hits.
    """
    n_atoms = check_int("n_atoms", n_atoms, minimum=1)
    check_in("selection", selection, ("kmedoids", "fps"))
    total_scans = sum(len(s) for s in sources)
    if total_scans == 0:
        raise ValidationError("the source datasets have no scans")
    if scan_stride is None:
        scan_stride = max(1, int(total_scans * n_sectors / max_candidates))
    scan_stride = check_int("scan_stride", scan_stride, minimum=1)
    width = 2 * math.pi / n_sectors
    cands, desc = [], []
    for si, seq in enumerate(sources):
        for t in range(0, len(seq), scan_stride):
            scan = seq[t]
            a0 = float(scan.angles.min())
            fov = float(scan.angles.max() - a0)
            count = n_sectors if fov >= 2 * math.pi * (1 - 1.0 / max(scan.n_beams, 1)) - 1e-9 \
                else max(1, min(n_sectors, int(math.ceil((fov + 1e-9) / width))))
            ang, rng_ = scan.angles, scan.ranges
            ok = scan.returned & (rng_ <= radius)
            for k in range(count):
                start = a0 + k * width
                sel = (ang >= start) & (ang < start + width)
                if int((ok & sel).sum()) < min_hits:
                    continue
                cands.append((si, t, k))
                desc.append(sector_descriptor(scan, start, width, radius, n_bins))
    if not cands:
        raise ValidationError(
            f"no source sector has at least min_hits={min_hits} hits within radius={radius} m; "
            "lower min_hits or raise radius")
    desc = np.asarray(desc)
    k = min(n_atoms, len(cands))
    D = np.sqrt(((desc[:, None, :] - desc[None, :, :]) ** 2).sum(-1))
    if selection == "fps":
        idx = _farthest_points(D, k)
    else:
        idx = _kmedoids(D, k)
    return [cands[i] for i in sorted(idx.tolist())]


class TargetSectors:
    """Step 1 of parameter transport: a target scan cut into sectors, normalised like the
    atoms (:class:`~potmap.transport.config.SectorConfig`).

    Parameters
    ----------
    config : SectorConfig
    scale_m : float
        The atoms' normaliser (metres per normalised unit).
    default_radius : float
        The radius when the config leaves it to the atoms (their radius).

    Examples
    --------
    >>> from potmap.sim import simulate
    >>> from potmap.transport.config import SectorConfig
    >>> cut = TargetSectors(SectorConfig(n_sectors=4), scale_m=50.0, default_radius=20.0)
    >>> secs = cut.cut(simulate("indoor", n_scans=1, seed=0)[0], np.random.default_rng(0))
    >>> 0 < len(secs) <= 4
    True
    """

    def __init__(self, config, *, scale_m: float, default_radius: float) -> None:
        c = config.check()
        self.config = config
        self.n_sectors = c["n_sectors"]
        self.radius = check_positive("radius", default_radius if c["radius"] is None
                                     else c["radius"])
        self.free_density = c["free_density"]
        self.scale_m = float(scale_m)

    def cut(self, scan: Scan, rng: np.random.Generator) -> list[dict]:
        """The non-empty sectors of ``scan``: per sector its index ``k``, centre ``c``,
        heading ``psi``, normalised ``hits`` and ``free`` points and the same in metres
        (``world``); ``rng`` draws the free points along the beams."""
        secs = scan_sectors(scan, n_sectors=self.n_sectors, radius=self.radius,
                            free_density=self.free_density, random_state=rng)
        out = []
        for k in range(secs.n_sectors):
            H, F = secs.sector(k)
            if H.shape[0] + F.shape[0] == 0:
                continue  # empty sector: skipped
            c = H.mean(0) if H.shape[0] else F.mean(0)
            psi = secs.heading(k)
            out.append(dict(k=k, c=c, psi=psi, hits=_normalise(H, c, psi, self.scale_m),
                            free=_normalise(F, c, psi, self.scale_m), world=(H, F)))
        return out
