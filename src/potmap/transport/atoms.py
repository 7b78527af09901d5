"""Atoms (sectors of source scans with their kernels) and the atom dictionary.

Sectors, their normalisation and the choice of source sectors are in
:mod:`potmap.transport.sectors` (re-exported here).

Examples
--------
>>> from potmap.sim import simulate
>>> src = simulate("town1", n_scans=20, n_beams=180, seed=0)        # doctest: +SKIP
>>> atoms = build_atoms([src], n_atoms=6, source_model="bhm")       # doctest: +SKIP
>>> atoms.save("atoms.npz"); AtomDictionary.load("atoms.npz")       # doctest: +SKIP
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .._validation import (
    UNSET,
    check_in,
    check_positive,
    check_random_state,
    renamed_keyword,
)
from ..data.sampling import DEFAULT_FREE_DENSITY, scan_to_points
from ..data.scan import Scan, ScanSequence
from ..errors import FileFormatError, ValidationError
from ..features import gamma_to_lengthscale
from ..io.atomic import load_npz, save_npz
from ..models.driver import ScanStream, drive
from ..models.kernel_map import KernelMap
from .sectors import (
    DEFAULT_N_SECTORS,
    DEFAULT_RADIUS,
    DEFAULT_SCALE_M,
    ScanSectors,
    _denormalise,
    _normalise,
    rotation_matrix,
    scan_sectors,
    sector_descriptor,
    select_sectors,
)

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
    "DEFAULT_SCALE_M",
    "SOURCE_MODELS",
]

_KIND = "atom-dictionary"
_VERSION = 1



def _warn_length_scale(owner: str, old: str = "length_scale", new: str = "scale_m") -> None:
    warnings.warn(f"{owner}.{old} is deprecated and will be removed in the next release; use "
                  f"{new} (metres per normalised unit)", DeprecationWarning, stacklevel=3)


def __getattr__(name: str):
    if name != "DEFAULT_LENGTH_SCALE":  # the name of earlier releases
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    _warn_length_scale("potmap.transport.atoms", "DEFAULT_LENGTH_SCALE", "DEFAULT_SCALE_M")
    return DEFAULT_SCALE_M
SOURCE_MODELS = ("auto", "bhm", "abhm")


# ---------------------------------------------------------------------------- atoms


def _lengthscales(atom: Atom) -> np.ndarray:
    """An atom's kernel lengthscales ``1 / sqrt(2 gamma)``, metres."""
    return gamma_to_lengthscale(atom.gammas)


def _spread(values: np.ndarray) -> dict | None:
    """min / median / max of ``values`` (None when empty)."""
    if values.size == 0:
        return None
    return {"min": float(values.min()), "median": float(np.median(values)),
            "max": float(values.max())}


@dataclass(eq=False)
class Atom:
    """A normalised sector of a source scan with the source map's kernels inside it.

    Attributes
    ----------
    hits, free : (n, 2) / (m, 2) normalised points
    hinges : (k, 2) normalised hinges; gammas, weight_mean, weight_var : (k,) (gamma in world units)
    center : (2,) world hit centroid; heading : world bearing of the sector middle (rad)
    scale_m : metres per normalised unit (the normaliser, 50 m; ``length_scale`` before,
        still readable with a DeprecationWarning)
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
    scale_m: float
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
        self.scale_m = float(self.scale_m)
        self.radius = float(self.radius)

    @property
    def n_kernels(self) -> int:
        return int(self.hinges.shape[0])

    def world_hinges(self) -> np.ndarray:
        """The atom's hinges back in the source's world coordinates."""
        return _denormalise(self.hinges, self.center, self.heading, self.scale_m)

    @property
    def length_scale(self) -> float:
        """Deprecated name of :attr:`scale_m`."""
        _warn_length_scale("Atom")
        return self.scale_m

    @classmethod
    def from_scan(cls, scan: Scan, sector: int, kernel_map: KernelMap | None, *,
                  n_sectors: int = DEFAULT_N_SECTORS, radius: float = DEFAULT_RADIUS,
                  scale_m: float = DEFAULT_SCALE_M,
                  free_density: float = DEFAULT_FREE_DENSITY, source: str = "",
                  scan_index: int = -1, random_state=None, length_scale=UNSET) -> Atom:
        """Cut sector ``sector`` out of ``scan`` and take ``kernel_map``'s kernels inside it
        (``length_scale=`` is the deprecated name of ``scale_m=``)."""
        scale_m = renamed_keyword("Atom.from_scan", "length_scale", length_scale, "scale_m",
                                  scale_m, DEFAULT_SCALE_M)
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
        return cls(_normalise(H, c, psi, scale_m), _normalise(F, c, psi, scale_m),
                   _normalise(km.hinges, c, psi, scale_m), km.gammas, km.weight_mean,
                   km.weight_var, c, psi, scale_m, radius,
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
        ls = {a.scale_m for a in self.atoms}
        if len(ls) > 1:
            raise ValidationError(f"all atoms must share one scale_m, got {sorted(ls)}")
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
    def scale_m(self) -> float:
        """Metres per normalised unit, shared by every atom (:data:`DEFAULT_SCALE_M`)."""
        return self.atoms[0].scale_m if self.atoms else DEFAULT_SCALE_M

    @property
    def length_scale(self) -> float:
        """Deprecated name of :attr:`scale_m`."""
        _warn_length_scale("AtomDictionary")
        return self.scale_m

    @property
    def radius(self) -> float:
        return max((a.radius for a in self.atoms), default=DEFAULT_RADIUS)

    def lengthscales(self) -> np.ndarray:
        """Every kernel's lengthscale ``1 / sqrt(2 gamma)`` in metres, atom after atom."""
        parts = [_lengthscales(a) for a in self.atoms]
        return np.concatenate(parts) if parts else np.zeros(0)

    @property
    def median_lengthscale(self) -> float:
        """The median kernel lengthscale of the dictionary, in metres (what
        ``CouplingConfig(hq_eps="auto")`` ties the coupling's eps to); a dictionary without
        kernels raises ``ValidationError``."""
        ls = self.lengthscales()
        if ls.size == 0:
            raise ValidationError("the atom dictionary has no kernels, so no median kernel "
                                  "lengthscale")
        return float(np.median(ls))

    def summary(self) -> dict:
        """What ``potmap info`` reports: the dictionary's sizes, its kernels' width spread
        (min / median / max lengthscale in metres) and the coupling eps that ``hq_eps="auto"``
        gives (m^2), and per atom its provenance, sizes (hits, free points, kernels) and width
        spread. JSON-serialisable; a spread is None where there are no kernels.

        Examples
        --------
        >>> a = Atom(np.zeros((3, 2)), np.ones((2, 2)), np.zeros((2, 2)), [2.0, 8.0], [1, 1],
        ...          [0.5, 0.5], [0, 0], 0.0, 50.0, 20.0, (0.0, 1.0), [0, 0, 0], "demo", 0, 0)
        >>> s = AtomDictionary([a]).summary()
        >>> s["atoms"][0]["n_hits"], s["atoms"][0]["n_free"], s["atoms"][0]["n_kernels"]
        (3, 2, 2)
        >>> s["lengthscale_m"]
        {'min': 0.25, 'median': 0.375, 'max': 0.5}
        """
        from .config import AUTO_EPS_FACTOR, auto_eps

        per_atom = [{"atom": i, "source": a.source, "scan": int(a.scan), "sector": int(a.sector),
                     "n_hits": int(a.hits.shape[0]), "n_free": int(a.free.shape[0]),
                     "n_points": int(a.hits.shape[0] + a.free.shape[0]),
                     "n_kernels": a.n_kernels, "lengthscale_m": _spread(_lengthscales(a))}
                    for i, a in enumerate(self.atoms)]
        ls = self.lengthscales()
        return {"kind": _KIND, "version": _VERSION, "n_atoms": len(self),
                "n_kernels": int(self.n_kernels),
                "n_hits": sum(a["n_hits"] for a in per_atom),
                "n_free": sum(a["n_free"] for a in per_atom),
                "scale_m": float(self.scale_m), "radius_m": float(self.radius),
                "lengthscale_m": _spread(ls),
                "auto_hq_eps_m2": auto_eps(float(np.median(ls))) if ls.size else None,
                "auto_eps_factor": AUTO_EPS_FACTOR, "params": dict(self.params),
                "atoms": per_atom}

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
        arrays["scalars"] = np.array([[a.heading, a.scale_m, a.radius, a.bearing[0],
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
            from ..models.abhm import (
                NO_BACKGROUND,
                AutomorphingHilbertMap,
                FeatureConfig,
                grouped_params,
            )
        except ImportError:
            if source_model == "abhm":
                raise ValidationError(
                    "source_model='abhm' needs potmap.models.abhm, which is not available; use "
                    "source_model='bhm'") from None
        else:
            # Atoms keep ABHM without a background (a transported BHM would speak for space
            # the sector never saw), as the BHM source keeps SINGLE_SCALE; params may name
            # the configs' fields flat (hinge_spacing=, n_steps=) or give configs, and win
            base = {**NO_BACKGROUND, "features": FeatureConfig(hinge_spacing=hinge_spacing)}
            abhm_params = grouped_params(params, base=base)

            def make_abhm(area, seed):
                # ABHM draws its initial hinges and its ELBO samples: seed it from
                # build_atoms' random_state unless source_params names its own
                return AutomorphingHilbertMap(**{"random_state": seed, **abhm_params})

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

    def region_points(i: int):
        """Scan ``i``'s labelled points inside the square (drawn from ``rng``, in order)."""
        pts = scan_to_points(seq[i], free_density=free_density, scan_index=i, random_state=rng)
        return pts.select(((pts.X >= lo) & (pts.X <= hi)).all(1))

    if kind == "bhm":  # scan by scan, by the scan driver (a scan with no point is skipped)
        drive(model, ScanStream([seq[i] for i in idx], (region_points(i) for i in idx), idx))
    else:
        parts = [region_points(i) for i in idx]
        model.fit(np.concatenate([p.X for p in parts]), np.concatenate([p.y for p in parts]))
    return model.to_kernel_map()


def build_atoms(sources: Sequence[ScanSequence], kernel_maps: Sequence[KernelMap] | None = None, *,
                n_atoms: int = 6, selection: str = "kmedoids", sectors=None,
                n_sectors: int = DEFAULT_N_SECTORS, radius: float = DEFAULT_RADIUS,
                scale_m: float = DEFAULT_SCALE_M,
                free_density: float = DEFAULT_FREE_DENSITY, source_model: str = "auto",
                hinge_spacing: float = 1.0, source_params: dict | None = None,
                fit_window: int = 15, scan_stride: int | None = None, min_hits: int = 10,
                random_state=0, length_scale=UNSET) -> AtomDictionary:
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
    scale_m = renamed_keyword("build_atoms", "length_scale", length_scale, "scale_m", scale_m,
                              DEFAULT_SCALE_M)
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
                                    scale_m=scale_m, free_density=free_density,
                                    source=seq.source, scan_index=t, random_state=rng))
    params = {"n_sectors": n_sectors, "radius": radius, "scale_m": scale_m,
              "free_density": free_density, "selection": selection if sectors is None else "explicit",
              "source_model": kind or "given", "hinge_spacing": hinge_spacing}
    return AtomDictionary(atoms, params=params)
