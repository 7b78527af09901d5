"""Sparse squared-exponential (RBF) features.

The feature of kernel ``m`` at a point ``x`` is

    phi_m(x) = exp(-gamma_m * ||x - h_m||^2),

with ``gamma_m`` the kernel *precision* in sklearn's parameterisation; the lengthscale is
``lengthscale = 1 / sqrt(2 * gamma)``. Features are truncated to zero beyond
``cutoff`` lengthscales from the hinge (default 3.5, where phi = exp(-3.5^2 / 2) = 2.2e-3), so
every point touches only nearby kernels and the design matrix is sparse.

Two builders share that definition:

* :func:`rbf_features` for arbitrary hinges with per-kernel gamma (KD-tree neighbour search);
* :class:`HingeGrid` for a regular lattice with one gamma (a fixed stencil, no tree), used by BHM.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from ._validation import check_points, check_positive
from .errors import ValidationError

__all__ = [
    "DEFAULT_CUTOFF",
    "gamma_to_lengthscale",
    "lengthscale_to_gamma",
    "rbf_features",
    "RBFIndex",
    "dense_rbf_features",
    "HingeGrid",
    "BIAS_REACH",
    "area_taper",
    "extent_of",
    "join_extents",
]

#: truncation radius in lengthscales
DEFAULT_CUTOFF = 3.5


def gamma_to_lengthscale(gamma):
    """``lengthscale = 1 / sqrt(2 gamma)``."""
    return 1.0 / np.sqrt(2.0 * np.asarray(gamma, dtype=np.float64))


def lengthscale_to_gamma(lengthscale):
    """``gamma = 1 / (2 lengthscale^2)``."""
    return 1.0 / (2.0 * np.asarray(lengthscale, dtype=np.float64) ** 2)


def _check_gammas(gammas, m: int) -> np.ndarray:
    g = np.asarray(gammas, dtype=np.float64)
    if g.ndim == 0:
        g = np.full(m, float(g))
    g = g.reshape(-1)
    if g.shape[0] != m:
        raise ValidationError(f"gammas must be a scalar or have shape ({m},), got {g.shape}")
    if not (np.isfinite(g).all() and (g > 0).all()):
        bad = g[~(np.isfinite(g) & (g > 0))][0]
        raise ValidationError(f"gammas must be finite and > 0, got {bad!r}")
    return g


def dense_rbf_features(X, hinges, gammas) -> np.ndarray:
    """Untruncated dense features ``(n, M)`` (a reference for tests and small problems)."""
    X = check_points("X", X)
    H = check_points("hinges", hinges)
    g = _check_gammas(gammas, H.shape[0])
    d2 = ((X[:, None, :] - H[None, :, :]) ** 2).sum(-1)
    return np.exp(-g[None, :] * d2)


#: Points per neighbour query in :func:`rbf_features` (bounds its candidate lists).
_CHUNK_POINTS = 20000


def rbf_features(X, hinges, gammas, *, cutoff: float = DEFAULT_CUTOFF, tree: cKDTree | None = None
                 ) -> sp.csr_matrix:
    """Sparse truncated RBF features ``(n, M)`` with per-kernel gamma.

    Parameters
    ----------
    X : array of shape (n, 2)
    hinges : array of shape (M, 2)
    gammas : float or array of shape (M,)
        Kernel precisions (not lengthscales), > 0.
    cutoff : float
        Truncation radius in lengthscales; kernel ``m`` is zero beyond
        ``cutoff * lengthscale_m``.
    tree : cKDTree, optional
        A tree over ``hinges`` to reuse (used when all kernels fall in one width group).

    Notes
    -----
    Kernels are searched in groups of similar radius (within a factor of 2), points in
    chunks of 20,000, so memory stays bounded when a few kernels are much wider than the
    rest (learned ABHM kernels reach lengthscales of several metres).

    Examples
    --------
    >>> import numpy as np
    >>> F = rbf_features([[0.0, 0.0]], [[0.0, 0.0], [1.0, 0.0], [50.0, 0.0]], 2.0)
    >>> F.shape, F.nnz
    ((1, 3), 2)
    """
    X = check_points("X", X)
    return RBFIndex(hinges, gammas, cutoff=cutoff, tree=tree).features(X)


class RBFIndex:
    """Kernels (hinges with per-kernel gammas) indexed for :func:`rbf_features`: grouped by
    radius (a factor of 2 per group), one tree per group, built once, so that a set of kernels
    queried again and again (a map's placed kernels, scan after scan) is not re-indexed.

    Examples
    --------
    >>> idx = RBFIndex([[0.0, 0.0], [1.0, 0.0], [50.0, 0.0]], 2.0)
    >>> idx.features(np.array([[0.0, 0.0]])).nnz
    2
    """

    def __init__(self, hinges, gammas, *, cutoff: float = DEFAULT_CUTOFF,
                 tree: cKDTree | None = None) -> None:
        self.hinges = check_points("hinges", hinges)
        self.gammas = _check_gammas(gammas, self.hinges.shape[0])
        self.cutoff = check_positive("cutoff", cutoff)
        self.groups: list[tuple[np.ndarray | None, cKDTree, float]] = []
        if self.hinges.shape[0] == 0:
            return
        radius = self.cutoff * gamma_to_lengthscale(self.gammas)  # per kernel
        self._r2 = radius ** 2
        # Kernels are grouped by radius (a factor of 2 per group) and each group is searched
        # with its own widest radius, points in chunks: a few very wide (learned) kernels no
        # longer make every point a candidate of every kernel, and memory stays bounded.
        bucket = np.floor(np.log2(radius / radius.min())).astype(np.int64)
        buckets = np.unique(bucket)
        if buckets.size == 1:
            t = cKDTree(self.hinges) if tree is None else tree
            self.groups.append((None, t, float(radius.max())))
        else:
            for k in buckets:
                idx = np.flatnonzero(bucket == k)
                self.groups.append((idx, cKDTree(self.hinges[idx]), float(radius[idx].max())))

    def features(self, X: np.ndarray) -> sp.csr_matrix:
        """Sparse truncated RBF features ``(n, M)`` at the points ``X`` (n, 2)."""
        n, m = X.shape[0], self.hinges.shape[0]
        if n == 0 or m == 0:
            return sp.csr_matrix((n, m))
        R, C, V = [], [], []
        for start in range(0, n, _CHUNK_POINTS):
            # all (point, kernel) pairs within the search radius, found in C by a dual-tree
            # search (not a Python list per point), the chunk's tree built once
            tx = cKDTree(X[start:start + _CHUNK_POINTS])
            for idx, t, r_search in self.groups:
                pairs = tx.sparse_distance_matrix(t, r_search, output_type="ndarray")
                cols = pairs["j"].astype(np.int64)
                if idx is not None:
                    cols = idx[cols]
                d2 = pairs["v"] ** 2
                keep = d2 <= self._r2[cols]
                cols = cols[keep]
                R.append(pairs["i"].astype(np.int64)[keep] + start)
                C.append(cols)
                V.append(np.exp(-self.gammas[cols] * d2[keep]))
        return sp.csr_matrix((np.concatenate(V), (np.concatenate(R), np.concatenate(C))),
                             shape=(n, m))


#: how far beyond its data's extent a map's bias (its learned background) acts [m]: the
#: Gaussian fall-off of :func:`area_taper` (chosen on the dev logs: docs/defaults.md,
#: "The learned background")
BIAS_REACH = 3.0


def extent_of(X, extent=None) -> tuple[float, float, float, float] | None:
    """The bounding box ``(xmin, ymin, xmax, ymax)`` of the points ``X`` (n, 2), joined with
    ``extent`` (a box or None); None for no points and no box.

    Examples
    --------
    >>> extent_of(np.array([[0.0, 1.0], [2.0, -1.0]]), (1.0, 0.0, 5.0, 0.5))
    (0.0, -1.0, 5.0, 1.0)
    """
    X = np.asarray(X, dtype=np.float64).reshape(-1, 2)
    if X.shape[0] == 0:
        return join_extents(None, extent)
    lo, hi = X.min(0), X.max(0)
    return join_extents((lo[0], lo[1], hi[0], hi[1]), extent)


def join_extents(a, b) -> tuple[float, float, float, float] | None:
    """The smallest box ``(xmin, ymin, xmax, ymax)`` holding the boxes ``a`` and ``b`` (either
    may be None).

    Examples
    --------
    >>> join_extents((0, 0, 1, 1), (2, -1, 3, 0.5))
    (0.0, -1.0, 3.0, 1.0)
    """
    if a is None or b is None:
        box = b if a is None else a
        return None if box is None else tuple(float(v) for v in box)
    return (float(min(a[0], b[0])), float(min(a[1], b[1])), float(max(a[2], b[2])),
            float(max(a[3], b[3])))


def area_taper(X, extent, reach: float = BIAS_REACH) -> np.ndarray:
    """Where a map's bias acts: 1 inside the box ``extent`` ``(xmin, ymin, xmax, ymax)`` of its
    data, ``exp(-d^2 / (2 reach^2))`` at a distance ``d`` outside it (``(n,)``).

    A map's bias is its learned background ("this building is mostly free"); it is fitted
    on the data and holds only where the data are: beyond their extent it fades within a few
    ``reach`` and the map returns to its prior. ``extent=None`` or ``reach=inf`` give 1
    everywhere (a global constant).

    Examples
    --------
    >>> area_taper(np.array([[5.0, 5.0], [13.0, 5.0], [510.0, 5.0]]), (0, 0, 10, 10), 3.0)
    array([1.        , 0.60653066, 0.        ])
    """
    X = np.asarray(X, dtype=np.float64).reshape(-1, 2)
    if extent is None or not np.isfinite(reach):
        return np.ones(X.shape[0])
    e = np.asarray(extent, dtype=np.float64)
    dx = np.maximum(np.maximum(e[0] - X[:, 0], X[:, 0] - e[2]), 0.0)
    dy = np.maximum(np.maximum(e[1] - X[:, 1], X[:, 1] - e[3]), 0.0)
    return np.exp(-(dx * dx + dy * dy) / (2.0 * reach * reach))


@lru_cache(maxsize=64)
def _stencil(reach: float) -> np.ndarray:
    # A point sits at base + f, 0 <= f < 1 per axis, so node base + d is at least -d (d <= 0)
    # or d - 1 (d >= 1) away along that axis; keep the offsets whose nearest possible point is
    # within ``reach`` spacings.
    lo, hi = -int(np.floor(reach)), int(np.floor(reach)) + 1
    d = np.arange(lo, hi + 1)
    di, dj = np.meshgrid(d, d, indexing="ij")
    off = np.column_stack([di.ravel(), dj.ravel()])
    near = np.where(off <= 0, -off, off - 1).astype(np.float64)
    out = off[(near ** 2).sum(1) <= reach ** 2 + 1e-12]
    out.setflags(write=False)
    return out


@dataclass(frozen=True)
class HingeGrid:
    """A regular lattice of hinges with one gamma, and its fixed neighbour stencil.

    Hinge ``(i, j)`` sits at ``origin + (i, j) * spacing``, ``0 <= i < shape[0]``,
    ``0 <= j < shape[1]``; its flat index is ``i * shape[1] + j``.

    Examples
    --------
    >>> g = HingeGrid.from_area((0, 0, 10, 5), spacing=1.0, gamma=2.0)
    >>> g.shape, g.n_hinges
    ((11, 6), 66)
    """

    origin: tuple[float, float]
    spacing: float
    shape: tuple[int, int]
    gamma: float
    cutoff: float = DEFAULT_CUTOFF

    @classmethod
    def from_area(cls, area, spacing: float, gamma: float, cutoff: float = DEFAULT_CUTOFF
                  ) -> HingeGrid:
        """A lattice covering ``area = (xmin, ymin, xmax, ymax)`` (both edges included)."""
        spacing = check_positive("hinge_spacing", spacing)
        gamma = check_positive("gamma", gamma)
        cutoff = check_positive("cutoff", cutoff)
        a = np.asarray(area, dtype=np.float64).reshape(-1)
        if a.shape != (4,) or not np.isfinite(a).all() or a[2] < a[0] or a[3] < a[1]:
            raise ValidationError(
                f"area must be (xmin, ymin, xmax, ymax) with xmin <= xmax and ymin <= ymax, got {area!r}")
        nx = int(np.floor((a[2] - a[0]) / spacing + 1e-9)) + 1
        ny = int(np.floor((a[3] - a[1]) / spacing + 1e-9)) + 1
        if nx * ny > 50_000_000:
            raise ValidationError(
                f"area {tuple(a)} at hinge_spacing {spacing} needs {nx * ny} hinges; "
                "allowed at most 50,000,000 (use a larger spacing or a smaller area)")
        return cls((float(a[0]), float(a[1])), spacing, (nx, ny), gamma, cutoff)

    @property
    def n_hinges(self) -> int:
        return self.shape[0] * self.shape[1]

    @property
    def lengthscale(self) -> float:
        return float(gamma_to_lengthscale(self.gamma))

    @property
    def radius(self) -> float:
        return self.cutoff * self.lengthscale

    def hinges(self) -> np.ndarray:
        """All hinge coordinates, ``(n_hinges, 2)``, in flat-index order."""
        i, j = np.meshgrid(np.arange(self.shape[0]), np.arange(self.shape[1]), indexing="ij")
        return np.column_stack([self.origin[0] + i.ravel() * self.spacing,
                                self.origin[1] + j.ravel() * self.spacing])

    def grown_to_cover(self, X: np.ndarray | None = None, *, bounds=None):
        """The lattice enlarged (by whole spacings, with slack so that growth is rare) to
        cover ``X`` with its kernel radius, and the ``(rows, cols)`` slice of this lattice in
        it; None when this lattice already covers ``X``.

        ``bounds = (xmin, ymin, xmax, ymax)`` of ``X`` may be given instead of ``X`` (the
        per-scan case: the already-covered test then runs on plain floats, cheaper than the
        array reductions).
        """
        g = self
        r = g.radius
        if bounds is None:
            lo, hi = X.min(0), X.max(0)
            bounds = (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))
        x0, y0, x1, y1 = (float(v) for v in bounds)
        ox, oy = g.origin
        ex, ey = ox + (g.shape[0] - 1) * g.spacing, oy + (g.shape[1] - 1) * g.spacing
        if (x0 - r >= ox - 1e-9 and y0 - r >= oy - 1e-9 and x1 + r <= ex + 1e-9
                and y1 + r <= ey + 1e-9):
            return None
        lo_have, hi_have = np.array([ox, oy]), np.array([ex, ey])
        lo_need, hi_need = np.array([x0 - r, y0 - r]), np.array([x1 + r, y1 + r])
        # grow by whole cells, with slack so that growth is rare
        slack = max(10.0 * g.spacing, 0.25 * float((hi_have - lo_have).max()))
        shift = np.ceil(np.maximum(lo_have - lo_need, 0) / g.spacing
                        + (lo_need < lo_have - 1e-9) * slack / g.spacing).astype(int)
        extra = np.ceil(np.maximum(hi_need - hi_have, 0) / g.spacing
                        + (hi_need > hi_have + 1e-9) * slack / g.spacing).astype(int)
        new_shape = (g.shape[0] + shift[0] + extra[0], g.shape[1] + shift[1] + extra[1])
        if new_shape[0] * new_shape[1] > 50_000_000:
            raise ValidationError("the map would need more than 50,000,000 hinges; give area=")
        new_origin = (g.origin[0] - shift[0] * g.spacing, g.origin[1] - shift[1] * g.spacing)
        sl = (slice(shift[0], shift[0] + g.shape[0]), slice(shift[1], shift[1] + g.shape[1]))
        return HingeGrid(new_origin, g.spacing, new_shape, g.gamma, g.cutoff), sl

    def stencil(self) -> np.ndarray:
        """Integer offsets ``(k, 2)``, from a point's base node ``floor((x - origin) /
        spacing)``, of every lattice node that can lie within the kernel radius."""
        return _stencil(self.radius / self.spacing).copy()

    def _cells(self, X: np.ndarray):
        """``(st, frac, base, box)`` of points ``X`` (n >= 1, 2): the stencil, each point's
        position in its base cell and the base cell, and the box ``(lo0, lo1, hi0, hi1)`` of
        every node index some point's stencil touches (it may reach beyond the lattice)."""
        st = _stencil(self.radius / self.spacing)
        u = (X - np.asarray(self.origin)) / self.spacing
        fl = np.floor(u)
        base = fl.astype(np.int64)
        box = (int(base[:, 0].min()) + int(st[:, 0].min()),
               int(base[:, 1].min()) + int(st[:, 1].min()),
               int(base[:, 0].max()) + int(st[:, 0].max()),
               int(base[:, 1].max()) + int(st[:, 1].max()))
        return st, u - fl, base, box

    def _inside(self, box) -> bool:
        lo0, lo1, hi0, hi1 = box
        return lo0 >= 0 and lo1 >= 0 and hi0 < self.shape[0] and hi1 < self.shape[1]

    def iter_offsets(self, X: np.ndarray):
        """Yield ``(flat_index, phi, valid)`` per stencil offset for points ``X`` (n, 2).

        ``flat_index`` is clipped to the grid where ``valid`` is False (then ``phi`` is 0), so
        callers can gather without bounds checks.
        """
        X = np.asarray(X, dtype=np.float64).reshape(-1, 2)
        if X.shape[0] == 0:
            for _ in range(_stencil(self.radius / self.spacing).shape[0]):
                yield np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros(0, dtype=bool)
            return
        st, frac, base, box = self._cells(X)
        fx, fy = frac[:, 0], frac[:, 1]
        r2max = (self.radius / self.spacing) ** 2
        gs = self.gamma * self.spacing ** 2
        nx, ny = self.shape
        # every neighbour of every point inside the lattice: no bounds checks needed
        inside = self._inside(box)
        bflat = base[:, 0] * ny + base[:, 1]
        for di, dj in st.tolist():
            ex, ey = fx - di, fy - dj
            d2 = ex * ex
            d2 += ey * ey
            valid = d2 <= r2max
            if inside:
                flat = bflat + (di * ny + dj)
            else:
                i, j = base[:, 0] + di, base[:, 1] + dj
                valid &= (i >= 0) & (i < nx) & (j >= 0) & (j < ny)
                flat = np.clip(i, 0, nx - 1) * ny + np.clip(j, 0, ny - 1)
            d2 *= -gs
            phi = np.exp(d2, out=d2)
            phi *= valid
            yield flat, phi, valid

    def exterior_sq(self, X: np.ndarray) -> np.ndarray:
        """``sum phi(x, h)^2`` over the hinges ``h`` of the *unbounded* lattice that lie outside
        this one (``(n,)``, 0 for points whose every neighbour is inside).

        The lattice is a window of an infinite one whose other hinges were never reached by
        data, so their weights are at the prior: a map adds ``prior_var`` times this to its
        logit variance, which keeps a point far outside the window at the prior.

        Examples
        --------
        >>> g = HingeGrid.from_area((0, 0, 10, 10), spacing=1.0, gamma=2.0)
        >>> inside, far = g.exterior_sq(np.array([[5.0, 5.0], [500.0, 5.0]]))
        >>> float(inside), round(float(far), 2)
        (0.0, 1.07)
        """
        X = np.asarray(X, dtype=np.float64).reshape(-1, 2)
        out = np.zeros(X.shape[0])
        if X.shape[0] == 0:
            return out
        st, frac, base, box = self._cells(X)
        if self._inside(box):
            return out
        r2max = (self.radius / self.spacing) ** 2
        gs2 = 2.0 * self.gamma * self.spacing ** 2
        nx, ny = self.shape
        for di, dj in st.tolist():
            ex, ey = frac[:, 0] - di, frac[:, 1] - dj
            d2 = ex * ex + ey * ey
            i, j = base[:, 0] + di, base[:, 1] + dj
            outside = (d2 <= r2max) & ((i < 0) | (i >= nx) | (j < 0) | (j >= ny))
            out += np.exp(-gs2 * d2) * outside
        return out

    def features(self, X) -> sp.csr_matrix:
        """Sparse features ``(n, n_hinges)`` of points ``X`` (equal to :func:`rbf_features`)."""
        X = check_points("X", X)
        n = X.shape[0]
        rows_l, cols_l, vals_l = [], [], []
        ar = np.arange(n)
        for flat, phi, valid in self.iter_offsets(X):
            rows_l.append(ar[valid])
            cols_l.append(flat[valid])
            vals_l.append(phi[valid])
        if not rows_l:
            return sp.csr_matrix((n, self.n_hinges))
        rows = np.concatenate(rows_l)
        cols = np.concatenate(cols_l)
        vals = np.concatenate(vals_l)
        return sp.csr_matrix((vals, (rows, cols)), shape=(n, self.n_hinges))
