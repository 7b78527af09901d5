"""Atoms (sectors of source scans with their kernels) and the atom dictionary.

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
``x_n = R(-psi) (x - c) / length_scale`` with ``c`` the hit centroid (the free-point centroid
when the sector has no hits), ``psi`` the world bearing of the sector's middle (so every
sector "looks" along +x, with the sensor behind it) and ``length_scale = 50`` m, the authors'
``scale_factor = 1/50``: their Sinkhorn regularisations (0.005 for ranking, 0.0005 for the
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

Examples
--------
>>> from potmap.sim import simulate
>>> src = simulate("town1", n_scans=20, n_beams=180, seed=0)        # doctest: +SKIP
>>> atoms = build_atoms([src], n_atoms=6, source_model="bhm")       # doctest: +SKIP
>>> atoms.save("atoms.npz"); AtomDictionary.load("atoms.npz")       # doctest: +SKIP
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .._validation import check_in, check_int, check_positive, check_random_state
from ..data.sampling import DEFAULT_FREE_DENSITY, DEFAULT_MARGIN, scan_to_points
from ..data.scan import Scan, ScanSequence
from ..errors import FileFormatError, ValidationError
from ..io.atomic import load_npz, save_npz
from ..models.kernel_map import KernelMap

__all__ = [
    "Atom",
    "AtomDictionary",
    "ScanSectors",
    "scan_sectors",
    "sector_descriptor",
    "select_sectors",
    "build_atoms",
    "rotation_matrix",
    "DEFAULT_RADIUS",
    "DEFAULT_N_SECTORS",
    "DEFAULT_LENGTH_SCALE",
    "SOURCE_MODELS",
]

_KIND = "atom-dictionary"
_VERSION = 1

#: sector radius in metres (authors: ``lidar_radius = 20``)
DEFAULT_RADIUS = 20.0
#: sectors per 360 degrees (authors: 5 x 72 deg)
DEFAULT_N_SECTORS = 5
#: normalisation length in metres (authors: ``scale_factor = 1/50``)
DEFAULT_LENGTH_SCALE = 50.0
SOURCE_MODELS = ("auto", "bhm", "abhm")


def rotation_matrix(theta: float) -> np.ndarray:
    """Counter-clockwise rotation by ``theta`` radians (acts on column vectors)."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, -s], [s, c]])


def _normalise(P: np.ndarray, c: np.ndarray, psi: float, length_scale: float) -> np.ndarray:
    return ((P - c) @ rotation_matrix(-psi).T) / length_scale


def _denormalise(P: np.ndarray, c: np.ndarray, psi: float, length_scale: float) -> np.ndarray:
    return (P * length_scale) @ rotation_matrix(psi).T + c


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
    return being ``max_range``): the same density as :func:`potmap.data.scan_to_points` but
    deterministic, so that identical scans give identical point clouds (the transport only
    uses them as shape samples; the random sampler is for training and test points).
    """
    idx = np.arange(scan.n_beams) if beams is None else np.asarray(beams, dtype=np.int64)
    r = scan.ranges[idx]
    hit = (r < scan.max_range) & (r > 0)
    length = np.where(hit, r, scan.max_range)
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


def _kmedoids(D: np.ndarray, k: int, n_iter: int = 20) -> np.ndarray:
    """k-medoids (alternating) on a distance matrix, initialised by farthest-point sampling."""
    first = int(np.argmin(D.sum(1)))
    med = [first]
    mind = D[first].copy()
    while len(med) < k:
        j = int(np.argmax(mind))
        med.append(j)
        mind = np.minimum(mind, D[j])
    med = np.array(med)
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
        first = int(np.argmin(D.sum(1)))
        med = [first]
        mind = D[first].copy()
        while len(med) < k:
            j = int(np.argmax(mind))
            med.append(j)
            mind = np.minimum(mind, D[j])
        idx = np.array(med)
    else:
        idx = _kmedoids(D, k)
    return [cands[i] for i in sorted(idx.tolist())]


# ---------------------------------------------------------------------------- atoms


@dataclass(eq=False)
class Atom:
    """A normalised sector of a source scan with the source map's kernels inside it.

    Attributes
    ----------
    hits, free : (n, 2) / (m, 2) normalised points
    hinges : (k, 2) normalised hinges; gammas, weight_mean, weight_var : (k,) (gamma in world units)
    center : (2,) world hit centroid; heading : world bearing of the sector middle (rad)
    length_scale : metres per normalised unit
    radius : sector radius (m); bearing : (start, width) in the sensor frame (rad)
    pose : (3,) the source scan's sensor pose
    source : str, source dataset; scan, sector : int, provenance
    """

    hits: np.ndarray
    free: np.ndarray
    hinges: np.ndarray
    gammas: np.ndarray
    weight_mean: np.ndarray
    weight_var: np.ndarray
    center: np.ndarray
    heading: float
    length_scale: float
    radius: float
    bearing: tuple[float, float]
    pose: np.ndarray
    source: str = ""
    scan: int = -1
    sector: int = -1
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("hits", "free", "hinges"):
            a = np.asarray(getattr(self, name), dtype=np.float64).reshape(-1, 2)
            if not np.isfinite(a).all():
                raise ValidationError(f"atom {name} must be finite")
            setattr(self, name, a)
        k = self.hinges.shape[0]
        for name in ("gammas", "weight_mean", "weight_var"):
            a = np.asarray(getattr(self, name), dtype=np.float64).reshape(-1)
            if a.shape != (k,) or not np.isfinite(a).all():
                raise ValidationError(f"atom {name} must be finite with shape ({k},)")
            setattr(self, name, a)
        if (self.gammas <= 0).any() or (self.weight_var < 0).any():
            raise ValidationError("atom gammas must be > 0 and weight_var >= 0")
        if self.hits.shape[0] + self.free.shape[0] == 0:
            raise ValidationError("an atom needs at least one hit or free point")
        self.center = np.asarray(self.center, dtype=np.float64).reshape(2)
        self.pose = np.asarray(self.pose, dtype=np.float64).reshape(3)
        self.bearing = (float(self.bearing[0]), float(self.bearing[1]))
        self.heading = float(self.heading)
        self.length_scale = float(self.length_scale)
        self.radius = float(self.radius)

    @property
    def n_kernels(self) -> int:
        return int(self.hinges.shape[0])

    def world_hinges(self) -> np.ndarray:
        """The atom's hinges back in the source's world coordinates."""
        return _denormalise(self.hinges, self.center, self.heading, self.length_scale)

    @classmethod
    def from_scan(cls, scan: Scan, sector: int, kernel_map: KernelMap | None, *,
                  n_sectors: int = DEFAULT_N_SECTORS, radius: float = DEFAULT_RADIUS,
                  length_scale: float = DEFAULT_LENGTH_SCALE,
                  free_density: float = DEFAULT_FREE_DENSITY, source: str = "",
                  scan_index: int = -1, random_state=None) -> Atom:
        """Cut sector ``sector`` out of ``scan`` and take ``kernel_map``'s kernels inside it."""
        secs = scan_sectors(scan, n_sectors=n_sectors, radius=radius, free_density=free_density,
                            random_state=random_state)
        if not 0 <= sector < secs.n_sectors:
            raise ValidationError(f"sector must be in [0, {secs.n_sectors}), got {sector}")
        H, F = secs.sector(sector)
        if H.shape[0] + F.shape[0] == 0:
            raise ValidationError(f"sector {sector} of scan {scan_index} is empty")
        c = H.mean(0) if H.shape[0] else F.mean(0)
        psi = secs.heading(sector)
        if kernel_map is not None and len(kernel_map):
            d = kernel_map.hinges - scan.pose[:2]
            r2 = (d * d).sum(1)
            ang = np.arctan2(d[:, 1], d[:, 0]) - scan.pose[2] - secs.starts[sector]
            ang = np.mod(ang, 2 * math.pi)
            m = (r2 <= radius * radius) & (ang < secs.width)
            km = kernel_map.select(m)
        else:
            km = KernelMap(np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros(0))
        return cls(_normalise(H, c, psi, length_scale), _normalise(F, c, psi, length_scale),
                   _normalise(km.hinges, c, psi, length_scale), km.gammas, km.weight_mean,
                   km.weight_var, c, psi, length_scale, radius,
                   (float(secs.starts[sector]), float(secs.width)), scan.pose, source,
                   int(scan_index), int(sector))


class AtomDictionary(Sequence):
    """An ordered collection of atoms, saved as one versioned npz file (no pickle).

    Examples
    --------
    >>> import numpy as np
    >>> a = Atom(np.zeros((3, 2)), np.ones((2, 2)), np.zeros((1, 2)), [2.0], [1.0], [0.5],
    ...          [0, 0], 0.0, 50.0, 20.0, (0.0, 1.0), [0, 0, 0], "demo", 0, 0)
    >>> len(AtomDictionary([a, a]))
    2
    """

    def __init__(self, atoms: Sequence[Atom], *, params: dict | None = None) -> None:
        self.atoms = list(atoms)
        for i, a in enumerate(self.atoms):
            if not isinstance(a, Atom):
                raise ValidationError(f"atoms[{i}] must be an Atom, got {type(a).__name__}")
        ls = {a.length_scale for a in self.atoms}
        if len(ls) > 1:
            raise ValidationError(f"all atoms must share one length_scale, got {sorted(ls)}")
        self.params = dict(params or {})

    def __len__(self) -> int:
        return len(self.atoms)

    def __getitem__(self, i):  # type: ignore[override]
        return self.atoms[i]

    def __repr__(self) -> str:
        return f"AtomDictionary(n_atoms={len(self)}, n_kernels={self.n_kernels})"

    @property
    def n_kernels(self) -> int:
        return sum(a.n_kernels for a in self.atoms)

    @property
    def length_scale(self) -> float:
        return self.atoms[0].length_scale if self.atoms else DEFAULT_LENGTH_SCALE

    @property
    def radius(self) -> float:
        return max((a.radius for a in self.atoms), default=DEFAULT_RADIUS)

    def check_nonempty(self) -> None:
        if len(self) == 0:
            raise ValidationError(
                "the atom dictionary has no atoms; build it with build_atoms(sources, ...) from "
                "source scans with at least one non-empty sector")

    # ------------------------------------------------------------------ files
    def save(self, path: str | Path) -> Path:
        """Write the dictionary atomically as a versioned npz file."""
        arrays: dict[str, np.ndarray] = {}
        for name in ("hits", "free", "hinges"):
            parts = [getattr(a, name) for a in self.atoms]
            arrays[name] = np.concatenate(parts) if parts else np.zeros((0, 2))
            arrays[f"{name}_count"] = np.array([p.shape[0] for p in parts], dtype=np.int64)
        for name in ("gammas", "weight_mean", "weight_var"):
            parts = [getattr(a, name) for a in self.atoms]
            arrays[name] = np.concatenate(parts) if parts else np.zeros(0)
        arrays["center"] = np.array([a.center for a in self.atoms]).reshape(-1, 2)
        arrays["pose"] = np.array([a.pose for a in self.atoms]).reshape(-1, 3)
        arrays["scalars"] = np.array([[a.heading, a.length_scale, a.radius, a.bearing[0],
                                       a.bearing[1]] for a in self.atoms]).reshape(-1, 5)
        arrays["index"] = np.array([[a.scan, a.sector] for a in self.atoms],
                                   dtype=np.int64).reshape(-1, 2)
        meta = {"sources": [a.source for a in self.atoms], "params": self.params,
                "n_atoms": len(self)}
        return save_npz(path, kind=_KIND, version=_VERSION, meta=meta, arrays=arrays)

    @classmethod
    def load(cls, path: str | Path) -> AtomDictionary:
        """Read a file written by :meth:`save`; a corrupt or foreign file raises FileFormatError."""
        meta, arr = load_npz(path, kind=_KIND, versions=(_VERSION,))
        try:
            n = int(meta["n_atoms"])
            sources = list(meta["sources"])
            counts = {k: arr[f"{k}_count"].astype(np.int64) for k in ("hits", "free", "hinges")}
            for k, c in counts.items():
                if c.shape != (n,) or (c < 0).any() or int(c.sum()) != arr[k].shape[0]:
                    raise FileFormatError(f"{path}: inconsistent {k} counts")
            if int(counts["hinges"].sum()) != arr["gammas"].shape[0]:
                raise FileFormatError(f"{path}: hinge and gamma counts differ")
            if arr["scalars"].shape != (n, 5) or arr["index"].shape != (n, 2) or len(sources) != n:
                raise FileFormatError(f"{path}: per-atom arrays do not match n_atoms={n}")
            offs = {k: np.concatenate([[0], np.cumsum(c)]) for k, c in counts.items()}
            atoms = []
            for i in range(n):
                def sl(k, i=i):
                    return slice(int(offs[k][i]), int(offs[k][i + 1]))
                sc = arr["scalars"][i]
                atoms.append(Atom(
                    arr["hits"][sl("hits")], arr["free"][sl("free")], arr["hinges"][sl("hinges")],
                    arr["gammas"][sl("hinges")], arr["weight_mean"][sl("hinges")],
                    arr["weight_var"][sl("hinges")], arr["center"][i], sc[0], sc[1], sc[2],
                    (sc[3], sc[4]), arr["pose"][i], str(sources[i]), int(arr["index"][i, 0]),
                    int(arr["index"][i, 1])))
            return cls(atoms, params=meta.get("params", {}))
        except FileFormatError:
            raise
        except (KeyError, TypeError, ValueError, IndexError) as exc:
            raise FileFormatError(f"{path}: atom-dictionary file is missing or has a bad entry "
                                  f"({exc})") from None


# ---------------------------------------------------------------------------- building


def _source_model_factory(source_model: str, hinge_spacing: float, params: dict):
    check_in("source_model", source_model, SOURCE_MODELS)
    if source_model in ("auto", "abhm"):
        try:  # ABHM needs torch; "auto" falls back to BHM without it
            from ..models.abhm import NO_BACKGROUND, AutomorphingHilbertMap
        except ImportError:
            if source_model == "abhm":
                raise ValidationError(
                    "source_model='abhm' needs potmap.models.abhm, which is not available; use "
                    "source_model='bhm'") from None
        else:
            def make_abhm(area, seed):
                # ABHM draws its initial hinges and its ELBO samples: seed it from
                # build_atoms' random_state unless source_params names its own. Atoms keep
                # ABHM without a background (a transported BHM would speak for space the
                # sector never saw), as the BHM source keeps SINGLE_SCALE
                return AutomorphingHilbertMap(**{**NO_BACKGROUND, "random_state": seed,
                                                 "hinge_spacing": hinge_spacing, **params})

            return "abhm", make_abhm
    from ..models.bhm import SINGLE_SCALE, BayesianHilbertMap

    def make_bhm(area, seed):
        # atoms carry the single fine lattice (no bias, no coarse kernels: a transported bias
        # or 2 m kernel would speak for space the sector never saw) unless params say otherwise
        return BayesianHilbertMap(**{**SINGLE_SCALE, "hinge_spacing": hinge_spacing,
                                     "area": area, **params})

    return "bhm", make_bhm


def _fit_region(seq: ScanSequence, t: int, factory, kind: str, radius: float, window: int,
                free_density: float, rng) -> KernelMap:
    """Fit a source map on the square around scan ``t``'s pose that its sectors need."""
    pose = seq[t].pose
    pad = 2.0
    area = (pose[0] - radius - pad, pose[1] - radius - pad, pose[0] + radius + pad,
            pose[1] + radius + pad)
    lo, hi = np.array(area[:2]), np.array(area[2:])
    # only the stochastic (ABHM) fit takes a seed; BHM is deterministic, and drawing none for
    # it keeps its point samples (and so its atoms) as they were
    seed = int(rng.integers(2 ** 31)) if kind == "abhm" else None
    model = factory(area, seed)
    idx = [i for i in range(max(0, t - window), min(len(seq), t + window + 1))
           if np.linalg.norm(seq[i].pose[:2] - pose[:2]) <= 2 * radius]
    Xs, ys = [], []
    for i in idx:
        pts = scan_to_points(seq[i], free_density=free_density, scan_index=i, random_state=rng)
        m = ((pts.X >= lo) & (pts.X <= hi)).all(1)
        Xs.append(pts.X[m])
        ys.append(pts.y[m])
    if kind == "bhm":
        for X, y in zip(Xs, ys, strict=True):
            if X.shape[0]:
                model.partial_fit(X, y)
    else:
        model.fit(np.concatenate(Xs), np.concatenate(ys))
    return model.to_kernel_map()


def build_atoms(sources: Sequence[ScanSequence], kernel_maps: Sequence[KernelMap] | None = None, *,
                n_atoms: int = 6, selection: str = "kmedoids", sectors=None,
                n_sectors: int = DEFAULT_N_SECTORS, radius: float = DEFAULT_RADIUS,
                length_scale: float = DEFAULT_LENGTH_SCALE,
                free_density: float = DEFAULT_FREE_DENSITY, source_model: str = "auto",
                hinge_spacing: float = 1.0, source_params: dict | None = None,
                fit_window: int = 15, scan_stride: int | None = None, min_hits: int = 10,
                random_state=0) -> AtomDictionary:
    """Build an atom dictionary from source scans and (optionally) their fitted kernel maps.

    Parameters
    ----------
    sources : list of ScanSequence
    kernel_maps : list of KernelMap, optional
        One fitted map per source (e.g. ``BayesianHilbertMap.to_kernel_map()``). If None, a
        source model is fitted on only the region each chosen atom needs: the square of side
        ``2 radius`` around the atom's scan pose, on the scans within ``fit_window`` scans of it
        (and within ``2 radius`` metres), points cropped to the square.
    n_atoms : int, default 6
    selection : {"kmedoids", "fps"}
        Automatic sector selection rule (see :func:`select_sectors`); ignored if ``sectors``.
    sectors : list of (source index, scan index, sector index), optional
        An explicit list instead of automatic selection.
    source_model : {"auto", "bhm", "abhm"}
        Model fitted when ``kernel_maps`` is None; ``auto`` uses ABHM when
        :mod:`potmap.models.abhm` is importable, else BHM.
    hinge_spacing : float, default 1.0
        Hinge spacing of the source model: BHM's lattice (lengthscale half of it), or ABHM's
        initial free-space lattice (its hit-cell spacing comes from ``source_params``).
        Recorded in ``params``; the transfer's fusion cell defaults to half of it.
    source_params : dict, optional
        Extra keyword parameters of the source model.
    random_state : None, int or numpy Generator, default 0
        Seeds every random choice: the source points and, for ABHM, each region's fit (unless
        ``source_params`` gives its own ``random_state``). The same inputs and seed give the
        same dictionary.

    Returns
    -------
    AtomDictionary

    Examples
    --------
    >>> from potmap.sim import simulate                                  # doctest: +SKIP
    >>> atoms = build_atoms([simulate("town1", n_scans=40)], source_model="bhm")  # doctest: +SKIP
    """
    sources = list(sources)
    if not sources:
        raise ValidationError("build_atoms needs at least one source ScanSequence")
    for i, s in enumerate(sources):
        if not isinstance(s, ScanSequence):
            raise ValidationError(f"sources[{i}] must be a ScanSequence, got {type(s).__name__}")
    if kernel_maps is not None:
        kernel_maps = list(kernel_maps)
        if len(kernel_maps) != len(sources):
            raise ValidationError(
                f"give one kernel map per source: {len(sources)} sources, {len(kernel_maps)} maps")
    rng = check_random_state(random_state)
    if sectors is None:
        chosen = select_sectors(sources, n_atoms, n_sectors=n_sectors, radius=radius,
                                scan_stride=scan_stride, min_hits=min_hits, selection=selection)
    else:
        chosen = [(int(a), int(b), int(c)) for a, b, c in sectors]
        for si, t, _ in chosen:
            if not (0 <= si < len(sources) and 0 <= t < len(sources[si])):
                raise ValidationError(f"sector {(si, t)} is out of range of the sources")
    kind, factory = (None, None) if kernel_maps is not None else _source_model_factory(
        source_model, check_positive("hinge_spacing", hinge_spacing), dict(source_params or {}))
    fitted: dict[tuple[int, int], KernelMap] = {}
    atoms = []
    for si, t, k in chosen:
        seq = sources[si]
        if kernel_maps is not None:
            km = kernel_maps[si]
        else:
            if (si, t) not in fitted:
                fitted[(si, t)] = _fit_region(seq, t, factory, kind, radius, fit_window,
                                              free_density, rng)
            km = fitted[(si, t)]
        atoms.append(Atom.from_scan(seq[t], k, km, n_sectors=n_sectors, radius=radius,
                                    length_scale=length_scale, free_density=free_density,
                                    source=seq.source, scan_index=t, random_state=rng))
    params = {"n_sectors": n_sectors, "radius": radius, "length_scale": length_scale,
              "free_density": free_density, "selection": selection if sectors is None else "explicit",
              "source_model": kind or "given", "hinge_spacing": hinge_spacing}
    return AtomDictionary(atoms, params=params)
