"""A tile store: a kernel map kept on disk as square tiles, written incrementally.

Kernels are filed by the tile holding their hinge: tile ``(i, j)`` holds the hinges with
``floor(x / tile_size) = i`` and ``floor(y / tile_size) = j``. A query loads only the tiles
whose kernels can reach it: a tile is read when some query point lies within the tile's largest
kernel radius (``cutoff * lengthscale``) of the bounding box of its hinges. Kernels of
neighbouring tiles are therefore fused at the borders, and the store predicts exactly what the
single :class:`~potmap.models.KernelMap` of all its kernels predicts.

On disk (one folder)::

    manifest.json             kind, version, tile size, generation, cutoff, bias, tiles, scans done
    tiles/tile_I_J_gG.npz     one versioned npz per tile (G: the generation that wrote it)

Every :meth:`TileStore.add` is a transaction: the tiles it changes are written to *new* files
first (each atomically), then the manifest is replaced atomically -- the commit -- and only
then are the superseded tile files deleted. An interrupted or failed ``add`` leaves the store
as it was before (stray new tile files are not referenced and are swept by the next ``add``),
and since the manifest lists the scans already done, a resumed run neither loses nor duplicates
scans.

One writer at a time: an ``add`` refuses to commit when the manifest on disk changed since
this object read it. Readers see the store as of when they opened it; one that lives across
another process's commits calls :meth:`TileStore.refresh` (the superseded tile files are
deleted by the commit).

Examples
--------
>>> from potmap.models import KernelMap
>>> store = TileStore("city-map", tile_size=50.0)                       # doctest: +SKIP
>>> store.add(KernelMap([[10.0, 20.0]], [2.0], [3.0], [0.1]), scan_ids=[0])   # doctest: +SKIP
1
>>> store.add(KernelMap([[10.0, 20.0]], [2.0], [3.0], [0.1]), scan_ids=[0])   # doctest: +SKIP
0
>>> store.predict_proba([[10.0, 20.0]])[:, 1]                          # doctest: +SKIP
array([0.95...])
"""

from __future__ import annotations

import json
import math
import os
import re
from collections import OrderedDict
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from .._validation import check_int, check_points, check_positive
from ..errors import FileFormatError, PotmapError, ValidationError
from ..features import DEFAULT_CUTOFF, gamma_to_lengthscale, join_extents
from ..io.atomic import atomic_write, load_npz, remove_quietly, save_npz
from ..models.kernel_map import BACKGROUND_SPACING, KernelMap
from ..models.predictive import ProbitPredictions

__all__ = ["TileStore", "TileInfo", "DEFAULT_TILE_SIZE", "MANIFEST"]

#: default tile edge in metres
DEFAULT_TILE_SIZE = 50.0
#: name of the manifest file inside the store folder
MANIFEST = "manifest.json"

_KIND = "potmap-tile-store"
_VERSION = 1
_EMPTY = KernelMap(np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros(0))
#: the prior where a store holds no kernel at all
_PRIOR = _EMPTY.with_background()
_TILE_KIND = "kernel-map-tile"
_TILE_VERSION = 1
_TILE_DIR = "tiles"
_TILE_RE = re.compile(r"^tile_(-?\d+)_(-?\d+)_g(\d+)\.npz$")

ScanId = int | str


@dataclass(frozen=True)
class TileInfo:
    """One tile as the manifest lists it.

    Attributes
    ----------
    index : (i, j)
        The tile covers ``[i * tile_size, (i + 1) * tile_size) x [j * tile_size, ...)``.
    file : str
        Path of the tile's npz, relative to the store folder.
    n_kernels : int
    bounds : (xmin, ymin, xmax, ymax)
        Bounding box of the tile's hinges.
    radius : float
        The largest kernel radius in the tile (metres): no kernel reaches farther than this
        from ``bounds``.
    """

    index: tuple[int, int]
    file: str
    n_kernels: int
    bounds: tuple[float, float, float, float]
    radius: float

    def as_json(self) -> dict:
        return {"index": list(self.index), "file": self.file, "n_kernels": self.n_kernels,
                "bounds": list(self.bounds), "radius": self.radius}

    @classmethod
    def from_json(cls, d: dict) -> TileInfo:
        i, j = (int(v) for v in d["index"])
        b = tuple(float(v) for v in d["bounds"])
        if len(b) != 4:
            raise ValueError(f"tile bounds must have 4 numbers, got {d['bounds']!r}")
        return cls((i, j), str(d["file"]), int(d["n_kernels"]), b, float(d["radius"]))  # type: ignore[arg-type]


@dataclass
class _State:
    tile_size: float
    generation: int = 0
    cutoff: float | None = None  # fixed by the first kernels
    bias_mean: float = 0.0
    bias_var: float = 0.0
    bias_extent: list | None = None  # where the bias acts (the kernel maps' extents joined)
    bias_reach: float | None = None
    extra: dict[str, list] | None = None  # key -> [dtype str, trailing shape]
    tiles: dict[tuple[int, int], TileInfo] = field(default_factory=dict)
    scans: list = field(default_factory=list)

    @property
    def n_kernels(self) -> int:
        return sum(t.n_kernels for t in self.tiles.values())

    def as_json(self) -> dict:
        return {"kind": _KIND, "version": _VERSION, "tile_size": self.tile_size,
                "generation": self.generation, "cutoff": self.cutoff,
                "bias_mean": self.bias_mean, "bias_var": self.bias_var,
                "bias_extent": self.bias_extent, "bias_reach": self.bias_reach,
                "extra": self.extra,
                "n_kernels": self.n_kernels,
                "tiles": [self.tiles[k].as_json() for k in sorted(self.tiles)],
                "scans_done": list(self.scans)}


def _read_manifest(path: Path) -> _State:
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise FileFormatError(f"{path}: corrupt or unreadable tile-store manifest ({exc})") from None
    if not isinstance(doc, dict) or doc.get("kind") != _KIND:
        kind = doc.get("kind") if isinstance(doc, dict) else None
        raise FileFormatError(f"{path}: holds a {kind!r} file, expected a potmap {_KIND!r} manifest")
    if doc.get("version") != _VERSION:
        raise FileFormatError(
            f"{path}: tile-store format version {doc.get('version')!r} is not supported "
            f"(this potmap reads versions [{_VERSION}])")
    try:
        tiles = [TileInfo.from_json(t) for t in doc["tiles"]]
        state = _State(tile_size=float(doc["tile_size"]), generation=int(doc["generation"]),
                       cutoff=None if doc["cutoff"] is None else float(doc["cutoff"]),
                       bias_mean=float(doc["bias_mean"]), bias_var=float(doc["bias_var"]),
                       bias_extent=doc.get("bias_extent"), bias_reach=doc.get("bias_reach"),
                       extra=doc["extra"], tiles={t.index: t for t in tiles},
                       scans=[_norm_id(s) for s in doc["scans_done"]])
    except (KeyError, TypeError, ValueError, ValidationError) as exc:
        raise FileFormatError(f"{path}: tile-store manifest is missing or has a bad entry "
                              f"({exc!r})") from None
    if not (state.tile_size > 0 and math.isfinite(state.tile_size)):
        raise FileFormatError(f"{path}: bad tile_size {state.tile_size!r}")
    return state


def _norm_id(v: Any) -> ScanId:
    if isinstance(v, (bool, np.bool_)):
        raise ValidationError(f"scan ids must be integers or strings, got {v!r}")
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, str):
        return v
    if isinstance(v, (float, np.floating)) and float(v).is_integer():
        return int(v)
    raise ValidationError(f"scan ids must be integers or strings, got {v!r}")


def _norm_ids(scan_ids: Any) -> list[ScanId]:
    if scan_ids is None:
        return []
    if isinstance(scan_ids, (str, int, np.integer)):
        scan_ids = [scan_ids]
    if isinstance(scan_ids, np.ndarray):
        scan_ids = scan_ids.reshape(-1).tolist()
    if not isinstance(scan_ids, Iterable):
        raise ValidationError(
            f"scan_ids must be None, a scan id or an iterable of scan ids, got {scan_ids!r}")
    out: list[ScanId] = []
    seen: set = set()
    for v in scan_ids:
        s = _norm_id(v)
        if s not in seen:
            seen.add(s)
            out.append(s)
    return out


def _concat(a: KernelMap, b: KernelMap) -> KernelMap:
    return KernelMap.concatenate([a, b])


def _box_dist2(P: np.ndarray, box) -> np.ndarray:
    x0, y0, x1, y1 = box
    dx = np.maximum(np.maximum(x0 - P[:, 0], P[:, 0] - x1), 0.0)
    dy = np.maximum(np.maximum(y0 - P[:, 1], P[:, 1] - y1), 0.0)
    return dx * dx + dy * dy


def _gap2(a, b) -> float:
    """Squared distance between two boxes ``(xmin, ymin, xmax, ymax)`` (0 if they meet)."""
    dx = max(b[0] - a[2], a[0] - b[2], 0.0)
    dy = max(b[1] - a[3], a[1] - b[3], 0.0)
    return dx * dx + dy * dy


def _reach(radius: float) -> float:
    """A radius with a hair of slack: loading one tile too many is harmless, one too few not."""
    return radius * (1.0 + 1e-9) + 1e-12


class TileStore(ProbitPredictions):
    """A kernel map on disk, stored, written and queried by square tiles.

    Parameters
    ----------
    path : folder of the store; created with an empty manifest when it does not exist.
    tile_size : float, optional
        Tile edge in metres (default 50). An existing store keeps its own; giving a different
        one raises :class:`ValidationError`.
    cache_tiles : int, default 8
        How many loaded tiles to keep in memory (least recently used first out).

    Attributes
    ----------
    tile_loads : int
        Tile files read from disk so far (cache hits not counted).

    Raises
    ------
    FileFormatError
        The manifest or a tile is corrupt, not a potmap tile store, or from another format
        version; or ``path`` is a non-empty folder that is not a tile store.
    PotmapError
        A new store cannot be created (read-only folder, full disk).

    Examples
    --------
    >>> store = TileStore("city-map", tile_size=50.0)              # doctest: +SKIP
    >>> store.add(kernel_map, scan_ids=range(100))                 # doctest: +SKIP
    >>> sorted(store.done_scans())[:3], len(store.tiles())          # doctest: +SKIP
    ([0, 1, 2], 12)
    >>> p = store.predict_proba(points)[:, 1]                      # doctest: +SKIP
    """

    def __init__(self, path: str | os.PathLike, tile_size: float | None = None, *,
                 cache_tiles: int = 8) -> None:
        self.path = Path(path)
        self.cache_tiles = check_int("cache_tiles", cache_tiles, minimum=0)
        self.tile_loads = 0
        self._cache: OrderedDict[str, KernelMap] = OrderedDict()
        if self.path.exists() and not self.path.is_dir():
            raise FileFormatError(f"{self.path}: is a file, not a tile-store folder")
        mpath = self.path / MANIFEST
        if mpath.exists():
            self._state = _read_manifest(mpath)
            if tile_size is not None:
                ts = check_positive("tile_size", tile_size)
                if ts != self._state.tile_size:
                    raise ValidationError(
                        f"tile_size={tile_size!r} does not match the tile store {self.path} "
                        f"(allowed: its own tile_size {self._state.tile_size!r}, or None)")
            return
        if self.path.is_dir() and any(p.name != _TILE_DIR for p in self.path.iterdir()):
            raise FileFormatError(
                f"{self.path}: not a tile store (no {MANIFEST}) and not empty; give a new or "
                "empty folder")
        ts = DEFAULT_TILE_SIZE if tile_size is None else check_positive("tile_size", tile_size)
        state = _State(tile_size=ts)
        made: list[Path] = []
        d = self.path
        while not d.exists() and d != d.parent:
            made.append(d)
            d = d.parent
        try:
            self._write_manifest(state)
        except OSError as exc:
            for d in made:  # innermost first
                try:
                    d.rmdir()
                except OSError:
                    pass
            raise PotmapError(f"cannot create the tile store {self.path}: "
                              f"{exc.strerror or exc}") from exc
        self._state = state

    # ------------------------------------------------------------------ info
    @property
    def tile_size(self) -> float:
        return self._state.tile_size

    @property
    def n_kernels(self) -> int:
        return self._state.n_kernels

    def __len__(self) -> int:
        return self.n_kernels

    def __repr__(self) -> str:
        return (f"TileStore({str(self.path)!r}, tile_size={self.tile_size!r}: "
                f"{len(self._state.tiles)} tiles, {self.n_kernels} kernels, "
                f"{len(self._state.scans)} scans done)")

    def tiles(self) -> list[TileInfo]:
        """The tiles, sorted by index."""
        return [self._state.tiles[k] for k in sorted(self._state.tiles)]

    def done_scans(self) -> frozenset:
        """Scan ids already added (a resumed run skips them)."""
        return frozenset(self._state.scans)

    def bounds(self) -> tuple[float, float, float, float]:
        """Bounding box of all hinges (what :func:`potmap.plotting.model_bounds` uses)."""
        if not self._state.tiles:
            raise ValidationError(f"the tile store {self.path} is empty: it has no bounds")
        b = np.array([t.bounds for t in self._state.tiles.values()])
        return (float(b[:, 0].min()), float(b[:, 1].min()), float(b[:, 2].max()),
                float(b[:, 3].max()))

    @property
    def cutoff(self) -> float:
        return DEFAULT_CUTOFF if self._state.cutoff is None else self._state.cutoff

    @property
    def bias_mean(self) -> float:
        return self._state.bias_mean

    @property
    def bias_var(self) -> float:
        return self._state.bias_var

    @property
    def bias_extent(self) -> tuple[float, float, float, float] | None:
        """The extent of the data the stored maps' bias was learned on (where it acts; None:
        everywhere), the stored kernel maps' extents joined."""
        e = self._state.bias_extent
        return None if e is None else tuple(float(v) for v in e)

    def refresh(self) -> None:
        """Re-read the manifest (to see commits made by another process)."""
        self._state = _read_manifest(self.path / MANIFEST)
        self._cache.clear()

    def clear_cache(self) -> None:
        """Forget the tiles held in memory."""
        self._cache.clear()

    # ------------------------------------------------------------------ writing
    def add(self, kernel_map, scan_ids=None) -> int:
        """Append a kernel map's kernels to their tiles and record its scans as done.

        Parameters
        ----------
        kernel_map : KernelMap (or a model with ``to_kernel_map()``)
            Its ``cutoff``, ``bias_mean``, ``bias_var`` and ``extra`` keys must match the
            store's (fixed by the first kernels added). The store holds kernels only: a map's
            ``lattices`` (an ABHM background's untouched hinges) are stored as the kernels
            :meth:`KernelMap.with_lattice_kernels` gives (the same predictions, one kernel
            per untouched hinge).
        scan_ids : scan id, iterable of scan ids, or None
            The scans these kernels come from (integers or strings). Scans already done are
            skipped: with a per-kernel ``extra["scan"]`` array, kernels of done scans are
            dropped; without it, a map whose scans are all done adds nothing, and a map mixing
            done and new scans is refused. ``None``: no resume bookkeeping (adding twice
            duplicates).

        Returns
        -------
        int
            The number of kernels added.

        Raises
        ------
        ValidationError
            Incompatible kernel map or bad scan ids.
        PotmapError
            The store cannot be written (read-only, disk full); the store is unchanged.
        """
        km = kernel_map
        if not isinstance(km, KernelMap) and hasattr(km, "to_kernel_map"):
            km = km.to_kernel_map()
        if not isinstance(km, KernelMap):
            raise ValidationError(
                f"kernel_map must be a KernelMap (or have to_kernel_map()), got "
                f"{type(kernel_map).__name__}")
        km = km.with_lattice_kernels()
        ids = _norm_ids(scan_ids)
        done = set(self._state.scans)
        if "scan" in km.extra:
            ks = np.asarray(km.extra["scan"])
            if ks.ndim != 1:
                raise ValidationError(f"extra['scan'] must be 1-D, got shape {ks.shape}")
            uniq, inv = np.unique(ks, return_inverse=True)
            per_scan = [_norm_id(v) for v in uniq.tolist()]
            if not ids:
                ids = per_scan
            else:
                stray = set(per_scan) - set(ids)
                if stray:
                    raise ValidationError(
                        f"extra['scan'] holds scan ids {sorted(map(str, stray))[:5]} that are "
                        "not in scan_ids; allowed: ids listed in scan_ids")
            new_scan = np.array([s not in done for s in per_scan], dtype=bool)
            keep = new_scan[inv.reshape(-1)] if len(ks) else np.zeros(0, bool)
        else:
            already = [s for s in ids if s in done]
            if already and len(already) < len(ids):
                raise ValidationError(
                    f"scan_ids mixes scans already done ({already[:5]}) with new ones, and the "
                    "kernel map has no per-kernel extra['scan'] to tell them apart; allowed: "
                    "only new scans, or a kernel map with extra['scan']")
            keep = np.full(len(km), not already)
        new_ids = [s for s in ids if s not in done]
        if not keep.any() and not new_ids:
            return 0
        sub = km if keep.all() else km.select(keep)
        if len(sub):
            self._check_compatible(sub)
        self._commit(sub, new_ids)
        return len(sub)

    def _check_compatible(self, km: KernelMap) -> None:
        st = self._state
        extra = {k: [np.asarray(v).dtype.str, list(np.asarray(v).shape[1:])]
                 for k, v in km.extra.items()}
        for k, (dt, _) in extra.items():
            if np.dtype(dt).kind == "O":
                raise ValidationError(f"extra[{k!r}] has dtype object, which cannot be stored")
        if st.cutoff is None:
            return
        for name, have, got in (("cutoff", st.cutoff, km.cutoff),
                                ("bias_mean", st.bias_mean, km.bias_mean),
                                ("bias_var", st.bias_var, km.bias_var)):
            if float(got) != have:
                raise ValidationError(
                    f"kernel_map.{name}={got!r} does not match the tile store's {name}; "
                    f"allowed: {have!r}")
        want = {k: v[1] for k, v in (st.extra or {}).items()}
        if {k: v[1] for k, v in extra.items()} != want:
            raise ValidationError(
                f"kernel_map.extra keys/shapes {sorted(extra)} do not match the tile store's; "
                f"allowed: {sorted(want)} with trailing shapes {want}")

    def _write_manifest(self, state: _State) -> None:
        text = json.dumps(state.as_json(), indent=1)
        atomic_write(self.path / MANIFEST, lambda tmp: tmp.write_text(text + "\n"))

    def _sweep(self) -> None:
        """Delete files no manifest refers to (left by an interrupted add). Best effort."""
        live = {t.file for t in self._state.tiles.values()}
        tdir = self.path / _TILE_DIR
        cands: list[Path] = []
        if tdir.is_dir():
            for p in tdir.iterdir():
                rel = f"{_TILE_DIR}/{p.name}"
                if (_TILE_RE.match(p.name) and rel not in live) or (
                        p.name.startswith(".tile_") and p.name.endswith(".tmp")):
                    cands.append(p)
        cands += [p for p in self.path.glob(f".{MANIFEST}.*.tmp")]
        for p in cands:
            try:
                p.unlink()
            except OSError:
                pass

    def _commit(self, km: KernelMap, new_ids: list[ScanId]) -> None:
        st = self._state
        gen = st.generation + 1
        written: list[Path] = []
        replaced: list[str] = []
        current = [self.path / MANIFEST]
        mpath = self.path / MANIFEST
        if mpath.exists() and _read_manifest(mpath).generation != st.generation:
            raise PotmapError(
                f"the tile store {self.path} changed on disk since it was opened (another "
                "writer?); only one writer at a time: call refresh() or reopen it")
        try:
            self._sweep()
            tiles = dict(st.tiles)
            if len(km):
                cutoff = float(km.cutoff)
                T = st.tile_size
                keys = np.floor(km.hinges / T).astype(np.int64)
                uniq, inv = np.unique(keys, axis=0, return_inverse=True)
                inv = inv.reshape(-1)
                order = np.argsort(inv, kind="stable")
                starts = np.r_[0, np.cumsum(np.bincount(inv, minlength=len(uniq)))]
                radius = cutoff * gamma_to_lengthscale(km.gammas)
                (self.path / _TILE_DIR).mkdir(parents=True, exist_ok=True)
                for t, (i, j) in enumerate(uniq.tolist()):
                    sel = order[starts[t]:starts[t + 1]]
                    part = km.select(sel)
                    part = KernelMap(part.hinges, part.gammas, part.weight_mean, part.weight_var,
                                     0.0, 0.0, cutoff, part.extra)
                    key = (int(i), int(j))
                    old = st.tiles.get(key)
                    r = float(radius[sel].max())
                    merged = part if old is None else _concat(self._load_tile(old), part)
                    if old is not None:
                        r = max(r, old.radius)
                        replaced.append(old.file)
                    rel = f"{_TILE_DIR}/tile_{key[0]}_{key[1]}_g{gen}.npz"
                    current[0] = self.path / rel
                    self._write_tile(self.path / rel, key, merged)
                    written.append(self.path / rel)
                    lo, hi = merged.hinges.min(0), merged.hinges.max(0)
                    tiles[key] = TileInfo(key, rel, len(merged),
                                          (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])),
                                          r)
            new = replace(st, generation=gen, tiles=tiles, scans=st.scans + list(new_ids))
            if len(km) and km.bias_extent is not None:  # the bias acts over every part's data
                new.bias_extent = list(join_extents(km.bias_extent, st.bias_extent))
                new.bias_reach = km.bias_reach
            if len(km) and st.cutoff is None:
                new.cutoff = float(km.cutoff)
                new.bias_mean, new.bias_var = float(km.bias_mean), float(km.bias_var)
                new.extra = {k: [np.asarray(v).dtype.str, list(np.asarray(v).shape[1:])]
                             for k, v in km.extra.items()}
            current[0] = self.path / MANIFEST
            self._write_manifest(new)  # the commit
        except BaseException as exc:
            remove_quietly(written)
            if isinstance(exc, OSError):
                raise PotmapError(
                    f"cannot write the tile store {self.path} ({current[0]}: "
                    f"{exc.strerror or exc}); the store is unchanged") from exc
            raise
        self._state = new
        for f in replaced:
            self._cache.pop(f, None)
            try:
                (self.path / f).unlink()
            except OSError:
                pass

    def _write_tile(self, path: Path, key: tuple[int, int], km: KernelMap) -> None:
        arrays = {"hinges": km.hinges, "gammas": km.gammas, "weight_mean": km.weight_mean,
                  "weight_var": km.weight_var}
        arrays.update({f"extra__{k}": v for k, v in km.extra.items()})
        save_npz(path, kind=_TILE_KIND, version=_TILE_VERSION,
                 meta={"index": list(key), "cutoff": km.cutoff, "tile_size": self.tile_size,
                       "n_kernels": len(km)}, arrays=arrays)

    # ------------------------------------------------------------------ reading
    def _load_tile(self, info: TileInfo) -> KernelMap:
        km = self._cache.get(info.file)
        if km is not None:
            self._cache.move_to_end(info.file)
            return km
        p = self.path / info.file
        if not p.exists():
            raise FileFormatError(
                f"tile store {self.path}: tile file {info.file} listed in the manifest is missing")
        meta, arr = load_npz(p, kind=_TILE_KIND, versions=(_TILE_VERSION,))
        self.tile_loads += 1
        try:
            if tuple(meta["index"]) != info.index:
                raise FileFormatError(
                    f"{p}: holds tile {meta['index']}, the manifest expects {list(info.index)}")
            km = KernelMap(arr["hinges"], arr["gammas"], arr["weight_mean"], arr["weight_var"],
                           0.0, 0.0, meta["cutoff"],
                           {k[7:]: v for k, v in arr.items() if k.startswith("extra__")})
        except (KeyError, TypeError, ValidationError) as exc:
            raise FileFormatError(f"{p}: bad tile file ({exc})") from None
        if len(km) != info.n_kernels:
            raise FileFormatError(
                f"{p}: holds {len(km)} kernels, the manifest expects {info.n_kernels}")
        if self.cache_tiles:
            self._cache[info.file] = km
            while len(self._cache) > self.cache_tiles:
                self._cache.popitem(last=False)
        return km

    def _tiles_for(self, X: np.ndarray) -> Iterator[tuple[TileInfo, np.ndarray]]:
        """Tiles with a kernel that may reach some point of ``X``, with those points' rows."""
        tiles = self._state.tiles
        T = self._state.tile_size
        pk = np.floor(X / T).astype(np.int64)
        uk, inv = np.unique(pk, axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        order = np.argsort(inv, kind="stable")
        starts = np.r_[0, np.cumsum(np.bincount(inv, minlength=len(uk)))]
        rmax = max(t.radius for t in tiles.values())
        reach = int(math.ceil(_reach(rmax) / T)) + 1
        if len(uk) * (2 * reach + 1) ** 2 < len(tiles):
            near: set[tuple[int, int]] = set()
            for a, b in uk.tolist():
                for di in range(-reach, reach + 1):
                    for dj in range(-reach, reach + 1):
                        if (a + di, b + dj) in tiles:
                            near.add((a + di, b + dj))
            keys = sorted(near)
        else:
            keys = sorted(tiles)
        for key in keys:
            info = tiles[key]
            r = _reach(info.radius)
            x0, y0, x1, y1 = info.bounds
            lox, hix = math.floor((x0 - r) / T) - 1, math.floor((x1 + r) / T) + 1
            loy, hiy = math.floor((y0 - r) / T) - 1, math.floor((y1 + r) / T) + 1
            cand = np.flatnonzero((uk[:, 0] >= lox) & (uk[:, 0] <= hix)
                                  & (uk[:, 1] >= loy) & (uk[:, 1] <= hiy))
            if cand.size == 0:
                continue
            idx = np.concatenate([order[starts[c]:starts[c + 1]] for c in cand])
            hit = _box_dist2(X[idx], info.bounds) <= r * r
            if hit.any():
                yield info, np.sort(idx[hit])

    def predict_logit(self, X) -> tuple[np.ndarray, np.ndarray]:
        """Mean and variance of the occupancy logit at ``X`` (n, 2), reading only the tiles
        whose kernels reach ``X``."""
        X = check_points("X", X)
        st = self._state
        t = self._bias_map().bias_taper(X)
        mean, var = t * st.bias_mean, t * t * st.bias_var
        for info, rows in self._tiles_for(X) if st.tiles else ():
            m, v = self._load_tile(info).predict_logit(X[rows])
            mean[rows] += m
            var[rows] += v
        if X.shape[0] == 0 or not st.tiles:
            return mean, var + _PRIOR.lattice_variance(X)
        # where no kernel reaches, the prior: the whole map's background lattice, built per tile
        # cell of the queries from the kernels within twice its kernels' reach and a spacing
        r = 2.0 * self.cutoff * 0.5 * BACKGROUND_SPACING + BACKGROUND_SPACING
        _, inv = np.unique(np.floor(X / st.tile_size).astype(np.int64), axis=0,
                           return_inverse=True)
        order = np.argsort(inv.reshape(-1), kind="stable")
        for rows in np.split(order, np.flatnonzero(np.diff(inv.reshape(-1)[order])) + 1):
            lo, hi = X[rows].min(0) - r, X[rows].max(0) + r
            near = self._kernels_near((lo[0], lo[1], hi[0], hi[1]))
            var[rows] += near.with_background().lattice_variance(X[rows])
        return mean, var

    def _kernels_near(self, box) -> KernelMap:
        """The kernels whose hinges lie in ``box`` (of every tile that may hold one)."""
        infos = [t for t in self.tiles() if _gap2(t.bounds, box) <= 0.0]
        parts = [km.select(_box_dist2(km.hinges, box) <= 0.0)
                 for km in (self._load_tile(t) for t in infos)]
        parts = [p for p in parts if len(p)]
        return KernelMap.concatenate(parts, cutoff=self.cutoff, extra_keys=()) if parts else _EMPTY

    def _bias_map(self) -> KernelMap:
        """An empty kernel map with the store's bias (where it acts)."""
        st = self._state
        z = np.zeros(0)
        return KernelMap(np.zeros((0, 2)), z, z, z, st.bias_mean, st.bias_var,
                         bias_extent=st.bias_extent, bias_reach=st.bias_reach)


    def to_kernel_map(self, area=None) -> KernelMap:
        """The store as one :class:`KernelMap`.

        ``area=(xmin, ymin, xmax, ymax)`` keeps only the kernels that reach the area (hinge
        within its kernel radius of it), so the result predicts like the store inside the area
        while reading only the tiles near it.
        """
        st = self._state
        infos = self.tiles()
        box = None
        if area is not None:
            from ..data.raster import check_area

            box = check_area(area)
            infos = [t for t in infos if _gap2(t.bounds, box) <= _reach(t.radius) ** 2]
        parts = []
        for t in infos:
            km = self._load_tile(t)
            if box is not None:
                r = km.cutoff * gamma_to_lengthscale(km.gammas)
                km = km.select(_box_dist2(km.hinges, box) <= r * r)
            parts.append(km)
        extra_keys = (st.extra or {})
        if parts:  # where no tile's kernel reaches, the prior
            return KernelMap.concatenate(parts, bias_mean=st.bias_mean, bias_var=st.bias_var,
                                         cutoff=self.cutoff, extra_keys=extra_keys,
                                         bias_extent=st.bias_extent,
                                         bias_reach=st.bias_reach).with_background()
        extra = {k: np.zeros((0, *shape), dtype=np.dtype(dt))
                 for k, (dt, shape) in extra_keys.items()}
        return KernelMap(np.zeros((0, 2)), np.zeros(0), np.zeros(0), np.zeros(0),
                         st.bias_mean, st.bias_var, self.cutoff, extra,
                         bias_extent=st.bias_extent, bias_reach=st.bias_reach).with_background()
