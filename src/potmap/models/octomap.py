"""OctoMap baseline: a classic log-odds occupancy grid built with the OctoMap library.

:class:`OctoMapBaseline` inserts 2-D scans into an ``octomap.OcTree`` (the ``octomap-python``
binding, an optional dependency: ``pip install "potmap[octomap]"``) and answers
``predict_proba`` queries from its voxels. It is the reference the kernel models are compared
against. Importing this module never needs the binding; :meth:`OctoMapBaseline.fit` and
:meth:`OctoMapBaseline.partial_fit` raise an ImportError with the install command when it is
missing (``__init__`` only stores its arguments, scikit-learn style).

**2-D in a 3-D octree.** Every scan is embedded in one horizontal layer of voxels: the sensor
origin and all beam end points get the same height, the *centre* of the voxel layer that holds
``z``, ``z_ = (floor(z / resolution) + 0.5) * resolution`` (``resolution / 2`` for the default
``z = 0``). A plane exactly at ``z = 0`` would lie on a voxel boundary, where rounding could
spread the rays over two layers; at the layer centre the rays stay inside one layer, so the
octree behaves as a quadtree-like 2-D grid with cells ``resolution`` wide (cell ``i`` covers
``[i * resolution, (i + 1) * resolution)`` on each axis). Queries are made at the same height.

**Beams** (per scan, with ``M`` = the scan's ``max_range``, or ``max_range`` if that is
smaller, and ``F`` = ``free_range``, default the scan's own reach
:func:`~potmap.data.sampling.no_return_cap`, as for every model, never more than ``M``):

* a returned beam with range ``< M`` marks the cells it crosses free and its end cell occupied;
* a returned beam with range ``>= M`` is cut at ``M`` and marks free cells only (OctoMap's
  ``maxrange`` rule);
* a beam with no return (``Scan.returned`` false: range ``>= max_range`` or 0) marks the cells
  up to ``F`` free and has no occupied end; ``free_range = 0`` drops such beams.

A scan is integrated with ``OcTree.insertPointCloud`` (C++ ray casting), which updates each voxel
at most once per call, occupied winning over free. When ``F != M`` the no-return beams need a
second call with their own range limit, so a voxel can then get one hit and one miss from the
same scan. As in OctoMap, a cut beam's free space ends in the cell before the one holding
its cut point.

**Coordinates** are converted to single precision by OctoMap (as for every OctoMap user), and
the map covers ``[-32768, 32767] * resolution`` metres on each axis (about +-3.3 km at 0.1 m);
scans reaching outside raise :class:`~potmap.errors.ValidationError`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

import numpy as np

from .._base import ParamsMixin
from .._validation import check_points, check_positive
from ..data.sampling import free_length
from ..data.scan import Scan
from ..errors import NotFittedError, ValidationError
from .predictive import proba_columns, sigmoid

__all__ = ["OctoMapBaseline"]

_INSTALL_HINT = (
    'OctoMapBaseline needs the optional dependency "octomap-python" (module "octomap"), which '
    'could not be imported; install it with: pip install "potmap[octomap]"'
)

#: OctoMap keys are 16-bit: cell indices run over [-_KEY_HALF, _KEY_HALF - 1] on each axis
_KEY_HALF = 32768


def _require_octomap():
    """Import the ``octomap`` binding or raise an ImportError that says how to install it."""
    try:
        import octomap
    except ImportError as exc:
        raise ImportError(_INSTALL_HINT) from exc
    return octomap


def _check_prob(name: str, value: Any, lo: float, hi: float, *, closed: bool = False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValidationError(f"{name} must be a number, got {value!r}") from None
    ok = (lo <= v <= hi) if closed else (lo < v < hi)
    if not ok:
        interval = f"[{lo}, {hi}]" if closed else f"({lo}, {hi})"
        raise ValidationError(f"{name} must be in {interval}, got {value!r}")
    return v


#: a dense cell table is used when its bounding box has at most this many cells ...
_DENSE_MIN_CELLS = 1 << 20
#: ... or at most this many cells per observed cell; otherwise a sorted key table
_DENSE_MAX_FILL = 8


class _DenseCells:
    """P(occupied) of the observed cells on their bounding-box grid (NaN: never observed)."""

    def __init__(self, lo: tuple[int, int], grid: np.ndarray) -> None:
        self.lo, self.grid = lo, grid

    def lookup(self, ix: np.ndarray, iy: np.ndarray) -> np.ndarray:
        nx, ny = self.grid.shape
        i = ix - self.lo[0]
        j = iy - self.lo[1]
        ok = (i >= 0) & (i < nx) & (j >= 0) & (j < ny)
        flat = i * ny + j
        flat[~ok] = 0
        out = self.grid.ravel()[flat]
        out[~ok] = np.nan
        return out


class _SparseCells:
    """P(occupied) of the observed cells, sorted by their packed cell key."""

    def __init__(self, keys: np.ndarray, values: np.ndarray) -> None:
        self.keys_, self.values = keys, values

    @staticmethod
    def keys(ix: np.ndarray, iy: np.ndarray) -> np.ndarray:
        # indices are clipped to [-_KEY_HALF - 1, _KEY_HALF], so 2 * _KEY_HALF + 2 values a side
        w = 2 * _KEY_HALF + 2
        return (ix + _KEY_HALF + 1) * w + (iy + _KEY_HALF + 1)

    def lookup(self, ix: np.ndarray, iy: np.ndarray) -> np.ndarray:
        q = self.keys(ix, iy)
        out = np.full(q.shape[0], np.nan)
        if self.keys_.size:
            pos = np.minimum(np.searchsorted(self.keys_, q), self.keys_.size - 1)
            found = self.keys_[pos] == q
            out[found] = self.values[pos[found]]
        return out


class OctoMapBaseline(ParamsMixin):
    """Occupancy map of 2-D scans in an OctoMap octree (log-odds updates, clamping).

    ``__init__`` only stores its arguments; they are checked by :meth:`fit` and
    :meth:`partial_fit`. The defaults of the sensor model are OctoMap's own.

    Parameters
    ----------
    resolution : float, default 0.1
        Voxel (cell) edge length in metres, > 0.
    max_range : float or None, default None
        Beams are inserted up to ``min(max_range, scan.max_range)``; None: each scan's own
        ``max_range``. Returns at or beyond it mark free cells only.
    free_range : float or None, default None
        Length of free space credited to a beam with no return (capped at the scan's
        ``max_range`` and at ``max_range``); None: the scan's own reach
        (:func:`~potmap.data.sampling.no_return_cap`, the default of every model); 0 drops
        such beams. These beams never mark an occupied cell.
    prob_hit, prob_miss : float, default 0.7, 0.4
        Inverse sensor model: occupancy probability of an end cell, in (0.5, 1), and of a cell
        a beam passes through, in (0, 0.5).
    clamping_thresh_min, clamping_thresh_max : float, default 0.1192, 0.971
        Bounds the occupancy probability of every voxel is clamped to, 0 < min < max < 1.
    unknown : float, default 0.5
        P(occupied) returned for cells that no beam has observed, in [0, 1].
    z : float, default 0.0
        Height of the scan plane; scans and queries use the centre of its voxel layer.

    Attributes
    ----------
    tree_ : octomap.OcTree
        The octree (treat as read-only: edits are not seen by cached queries).
    z_ : float
        Height of the voxel layer centre actually used.
    n_scans_ : int
        Number of scans inserted.
    n_nodes_ : int
        Number of octree nodes (inner nodes and leaves).
    n_leaves_ : int
        Number of leaf voxels, i.e. observed cells.
    classes_ : ndarray, ``[0, 1]``
        Column labels of :meth:`predict_proba` (free, occupied).

    Examples
    --------
    >>> import numpy as np
    >>> from potmap.data import Scan
    >>> scan = Scan([0, 0, 0], np.linspace(-np.pi, np.pi, 360, endpoint=False),
    ...             np.full(360, 2.0), max_range=10)
    >>> m = OctoMapBaseline(resolution=0.1).fit([scan])  # doctest: +SKIP
    >>> m.predict_proba([[0.5, 0.0], [2.0, 0.0], [5.0, 0.0]])[:, 1]  # doctest: +SKIP
    array([0.4, 0.7, 0.5])
    """

    def __init__(
        self,
        *,
        resolution: float = 0.1,
        max_range: float | None = None,
        free_range: float | None = None,
        prob_hit: float = 0.7,
        prob_miss: float = 0.4,
        clamping_thresh_min: float = 0.1192,
        clamping_thresh_max: float = 0.971,
        unknown: float = 0.5,
        z: float = 0.0,
    ) -> None:
        self.resolution = resolution
        self.max_range = max_range
        self.free_range = free_range
        self.prob_hit = prob_hit
        self.prob_miss = prob_miss
        self.clamping_thresh_min = clamping_thresh_min
        self.clamping_thresh_max = clamping_thresh_max
        self.unknown = unknown
        self.z = z

    # ------------------------------------------------------------------ parameters

    def _validated_params(self) -> dict[str, Any]:
        res = check_positive("resolution", self.resolution)
        max_range = None if self.max_range is None else check_positive("max_range", self.max_range)
        free_range = (None if self.free_range is None
                      else check_positive("free_range", self.free_range, strict=False,
                                                     allow_inf=True))
        prob_hit = _check_prob("prob_hit", self.prob_hit, 0.5, 1.0)
        prob_miss = _check_prob("prob_miss", self.prob_miss, 0.0, 0.5)
        cmin = _check_prob("clamping_thresh_min", self.clamping_thresh_min, 0.0, 1.0)
        cmax = _check_prob("clamping_thresh_max", self.clamping_thresh_max, 0.0, 1.0)
        if not cmin < cmax:
            raise ValidationError(
                f"clamping_thresh_min must be < clamping_thresh_max, got {self.clamping_thresh_min!r}"
                f" and {self.clamping_thresh_max!r}")
        unknown = _check_prob("unknown", self.unknown, 0.0, 1.0, closed=True)
        try:
            z = float(self.z)
        except (TypeError, ValueError):
            raise ValidationError(f"z must be a number, got {self.z!r}") from None
        if not math.isfinite(z):
            raise ValidationError(f"z must be finite, got {self.z!r}")
        iz = math.floor(z * (1.0 / res))
        if not -_KEY_HALF < iz < _KEY_HALF - 1:
            raise ValidationError(
                f"z = {z!r} is outside the octree's extent of +-{_KEY_HALF * res:g} m "
                f"at resolution {res!r}")
        return dict(resolution=res, max_range=max_range, free_range=free_range,
                    prob_hit=prob_hit, prob_miss=prob_miss, cmin=cmin, cmax=cmax,
                    unknown=unknown, z=z, z_layer=(iz + 0.5) * res)

    @staticmethod
    def _tree_settings(p: dict[str, Any]) -> tuple:
        return (p["resolution"], p["prob_hit"], p["prob_miss"], p["cmin"], p["cmax"], p["z_layer"])

    def _new_tree(self, octomap, p: dict[str, Any]):
        tree = octomap.OcTree(p["resolution"])
        tree.setProbHit(p["prob_hit"])
        tree.setProbMiss(p["prob_miss"])
        tree.setClampingThresMin(p["cmin"])
        tree.setClampingThresMax(p["cmax"])
        return tree

    # ------------------------------------------------------------------ fitting

    def fit(self, scans: Iterable[Scan] | Scan) -> OctoMapBaseline:
        """Build a new map from ``scans`` (an iterable of :class:`Scan`, e.g. a ScanSequence).

        Scans are inserted in order; a failure leaves the previous fit untouched.
        """
        octomap = _require_octomap()
        p = self._validated_params()
        if isinstance(scans, Scan):
            scans = [scans]
        try:
            iterator = iter(scans)
        except TypeError:
            raise ValidationError(
                f"scans must be an iterable of Scan, got {type(scans).__name__}") from None
        tree = self._new_tree(octomap, p)
        n = 0
        for i, scan in enumerate(iterator):
            self._insert(tree, scan, p, name=f"scans[{i}]")
            n += 1
        if n == 0:
            raise ValidationError("scans is empty: at least one Scan is needed to fit a map")
        tree.updateInnerOccupancy()
        self._set_fitted(tree, p, n)
        return self

    def partial_fit(self, scan: Scan) -> OctoMapBaseline:
        """Insert one more scan (starts a new map if the model is not fitted yet)."""
        octomap = _require_octomap()
        p = self._validated_params()
        tree = getattr(self, "tree_", None)
        if tree is None:
            tree = self._new_tree(octomap, p)
            n = 0
        else:
            if self._tree_settings(p) != self._settings:
                raise ValidationError(
                    "resolution, prob_hit, prob_miss, the clamping thresholds or z changed since "
                    "the map was started; call fit to rebuild it with the new values")
            n = self.n_scans_
        self._insert(tree, scan, p, name="scan")
        # inner nodes are brought up to date lazily, before the next query: doing it after every
        # scan costs O(map size) per scan, i.e. quadratic time over a long log
        self._set_fitted(tree, p, n + 1)
        self._inner_stale = True
        return self

    def _set_fitted(self, tree, p: dict[str, Any], n_scans: int) -> None:
        self.tree_ = tree
        self.z_ = p["z_layer"]
        self.n_scans_ = n_scans
        self.classes_ = np.array([0, 1])
        self._settings = self._tree_settings(p)
        self._table = None  # cell lookup table, rebuilt lazily by predict_proba
        self._inner_stale = False

    def _insert(self, tree, scan: Scan, p: dict[str, Any], *, name: str) -> None:
        if not isinstance(scan, Scan):
            raise ValidationError(f"{name} must be a Scan, got {type(scan).__name__}")
        res = p["resolution"]
        M = scan.max_range if p["max_range"] is None else min(p["max_range"], scan.max_range)
        F = min(free_length(scan, p["free_range"]), M)
        r = scan.ranges
        a = scan.world_angles()
        dirs = np.column_stack([np.cos(a), np.sin(a)])
        ox, oy = scan.origin
        returned = scan.returned
        hit = returned & (r < M)
        cut = returned & ~hit
        miss = ~returned if F > 0 else np.zeros_like(returned)

        # Range check on everything the rays actually reach (origin and ray ends).
        reach = np.where(hit, r, np.where(cut, M, np.where(miss, F, 0.0)))
        ends = scan.origin + dirs * reach[:, None]
        keys = np.floor(np.vstack([ends, scan.origin[None]]) * (1.0 / res))
        if (keys < -_KEY_HALF + 1).any() or (keys > _KEY_HALF - 2).any():
            raise ValidationError(
                f"{name} reaches outside the octree's extent of +-{_KEY_HALF * res:g} m per axis "
                f"at resolution {res!r} (pose {scan.pose.tolist()}); use a coarser resolution or "
                "shift the data's origin")

        # Beams cut at length L are given an end point safely beyond L, and OctoMap's maxrange=L
        # then inserts them as free space only, up to L.
        def beyond(length: float) -> float:
            return length + max(res, 1e-3 * length)

        z = p["z_layer"]
        origin = np.array([ox, oy, z])
        same = F == M
        length1 = np.where(hit, r, beyond(M))
        sel1 = hit | cut | (miss if same else False)
        batches = [(sel1, length1, M)]
        if not same and miss.any():
            batches.append((miss, np.full(r.shape, beyond(F)), F))
        for sel, length, maxrange in batches:
            if not sel.any():
                continue
            pts = np.empty((int(sel.sum()), 3))
            pts[:, :2] = scan.origin + dirs[sel] * length[sel, None]
            pts[:, 2] = z
            tree.insertPointCloud(pts, origin, maxrange=float(maxrange), lazy_eval=True)

    # ------------------------------------------------------------------ fitted state

    def _check_fitted(self):
        tree = self.__dict__.get("tree_")
        if tree is None:
            raise NotFittedError(
                "this OctoMapBaseline is not fitted yet; call fit(scans) or partial_fit(scan) "
                "before using it")
        return tree

    @property
    def n_nodes_(self) -> int:
        return int(self._check_fitted().size())

    @property
    def n_leaves_(self) -> int:
        return int(self._check_fitted().getNumLeafNodes())

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state.pop("_table", None)
        tree = state.pop("tree_", None)
        if tree is not None:
            state["_tree_bytes"] = tree.write()  # full log-odds (.ot format)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        state = dict(state)
        data = state.pop("_tree_bytes", None)
        self.__dict__.update(state)
        self._table = None
        if data is not None:
            octomap = _require_octomap()
            tree = octomap.OcTree.read(data)
            res, prob_hit, prob_miss, cmin, cmax, _ = self._settings
            tree.setProbHit(prob_hit)
            tree.setProbMiss(prob_miss)
            tree.setClampingThresMin(cmin)
            tree.setClampingThresMax(cmax)
            self.tree_ = tree

    # ------------------------------------------------------------------ prediction

    def predict_proba(self, X: Any) -> np.ndarray:
        """``[P(free), P(occupied)]`` at each point of ``X``, shape ``(n, 2)``.

        A point takes the probability of the cell holding it; cells never observed (and points
        outside the octree) get ``unknown``.

        Small queries on a freshly updated map are answered by ``OcTree.search`` point by
        point; larger ones (at least as many points as the octree has nodes) first read every
        leaf into a cell table (a dense grid over the observed cells' bounding box, or sorted
        cell keys when that box is mostly empty; cached until the next fit or partial_fit) and
        are then looked up vectorised. All routes give identical results.
        """
        tree = self._check_fitted()
        if getattr(self, "_inner_stale", False):
            tree.updateInnerOccupancy()
            self._inner_stale = False
        X = check_points("X", X)
        unknown = _check_prob("unknown", self.unknown, 0.0, 1.0, closed=True)
        n = X.shape[0]
        if n == 0:
            return np.zeros((0, 2))
        res = self._settings[0]
        # OctoMap turns coordinates into cell keys in single precision: do the same. Indices
        # outside the octree are clipped to one step beyond it, where no cell exists.
        Xf = X.astype(np.float32).astype(np.float64)
        ij = np.multiply(Xf, 1.0 / res)
        np.floor(ij, out=ij)
        np.clip(ij, -_KEY_HALF - 1, _KEY_HALF, out=ij)
        ij = ij.astype(np.int64)
        ix, iy = ij[:, 0], ij[:, 1]
        if self._table is None and n < tree.size():
            p = self._search_proba(tree, Xf, ix, iy)
        else:
            if self._table is None:
                self._table = self._build_table(tree)
            if self._table is False:  # the tree holds coarse (pruned) leaves
                p = self._search_proba(tree, Xf, ix, iy)
            else:
                p = self._table.lookup(ix, iy)
        p[np.isnan(p)] = unknown
        return proba_columns(p)

    def _search_proba(self, tree, Xf, ix, iy) -> np.ndarray:
        inside = (ix >= -_KEY_HALF) & (ix < _KEY_HALF) & (iy >= -_KEY_HALF) & (iy < _KEY_HALF)
        logodds = np.full(Xf.shape[0], np.nan)
        logodds[inside] = self._search(tree, Xf[inside])
        seen = ~np.isnan(logodds)
        logodds[seen] = sigmoid(logodds[seen])
        return logodds

    def _search(self, tree, Xf: np.ndarray) -> np.ndarray:
        null = _require_octomap().NullPointerException
        z = self.z_
        search = tree.search
        out = np.full(Xf.shape[0], np.nan)
        for i, (x, y) in enumerate(Xf.tolist()):
            try:
                out[i] = search((x, y, z)).getValue()
            except null:  # no node: never observed
                pass
        return out

    def _build_table(self, tree):
        res = self._settings[0]
        rows = [(it.getX(), it.getY(), it.getZ(), it.getSize(), it.getValue())
                for it in tree.begin_leafs()]
        if not rows:
            return _SparseCells(np.zeros(0, dtype=np.int64), np.zeros(0))
        a = np.asarray(rows, dtype=np.float64)
        in_layer = np.abs(a[:, 2] - self.z_) < 0.5 * a[:, 3]
        a = a[in_layer]
        if (a[:, 3] > 1.5 * res).any():
            return False
        ix = np.rint(a[:, 0] / res - 0.5).astype(np.int64)
        iy = np.rint(a[:, 1] / res - 0.5).astype(np.int64)
        if ix.size == 0:
            return _SparseCells(np.zeros(0, dtype=np.int64), np.zeros(0))
        prob = sigmoid(a[:, 4])
        lo = (int(ix.min()), int(iy.min()))
        shape = (int(ix.max()) - lo[0] + 1, int(iy.max()) - lo[1] + 1)
        if shape[0] * shape[1] <= max(_DENSE_MIN_CELLS, _DENSE_MAX_FILL * ix.size):
            grid = np.full(shape, np.nan)
            grid[ix - lo[0], iy - lo[1]] = prob
            return _DenseCells(lo, grid)
        keys = _SparseCells.keys(ix, iy)
        order = np.argsort(keys, kind="stable")
        return _SparseCells(keys[order], prob[order])

    def __repr__(self) -> str:
        defaults = OctoMapBaseline()
        args = ", ".join(f"{k}={v!r}" for k, v in vars(self).items()
                         if not k.startswith("_") and not k.endswith("_")
                         and v != getattr(defaults, k))
        return f"OctoMapBaseline({args})"
