"""Kernel maps: the common currency of BHM, ABHM and parameter transport.

A kernel map is a set of RBF kernels ``(hinge h_m, precision gamma_m)`` with a Gaussian
(diagonal) distribution over their weights ``w_m ~ N(mean_m, var_m)``, plus an optional bias
weight. The occupancy logit at ``x`` is ``a(x) = bias + sum_m phi_m(x) w_m`` with mean and
variance

    E[a] = bias_mean + sum_m phi_m(x) mean_m,   Var[a] = bias_var + sum_m phi_m(x)^2 var_m,

and ``P(occupied | x) = sigmoid(E[a] / sqrt(1 + pi Var[a] / 8))`` (probit approximation).
The bias acts over the extent of the data it was learned on (``bias_extent``) and fades beyond
it within ``bias_reach`` (:func:`~potmap.features.area_taper` ``t(x)``: the bias adds
``t bias_mean`` and ``t^2 bias_var``), so far from the data the map returns to its prior.

A map may also carry ``lattices`` (:class:`~potmap.data.lattice.LatticePrior`): hinge lattices
whose untouched hinges have weights at the prior ``N(0, prior_var)``. They are not kernels of
the map (no rows in ``hinges``), but each adds ``prior_var * sum_{h untouched} phi(x, h)^2``
to ``Var[a]``, exactly as if they were: a BHM's lattice is mostly untouched hinges, and this
keeps the map as uncertain as the BHM away from the data at a fraction of the size.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from .._validation import check_points
from ..data.kernels import KernelParams, check_bias_extent, check_kernel_arrays, check_lattices
from ..data.lattice import LatticePrior
from ..errors import ValidationError
from ..features import (
    BIAS_REACH,
    DEFAULT_CUTOFF,
    HingeGrid,
    area_taper,
    lengthscale_to_gamma,
    rbf_features,
)
from ..io.kernelfile import load_kernel_params, save_kernel_params
from .predictive import ProbitPredictions

__all__ = ["KernelMap", "BACKGROUND_SPACING", "BACKGROUND_PRIOR_VAR"]

#: spacing (m) of the background lattice of :meth:`KernelMap.with_background` (a BHM's coarse
#: lattice at its default hinge spacing)
BACKGROUND_SPACING = 2.0
#: prior variance of the background lattice's weights (a BHM's default ``prior_var``)
BACKGROUND_PRIOR_VAR = 30.0


@dataclass(eq=False)
class KernelMap(ProbitPredictions):
    """RBF kernels with Gaussian weights; predicts occupancy anywhere.

    Parameters
    ----------
    hinges, gammas, weight_mean, weight_var, bias_mean, bias_var, extra
        The arrays of :class:`~potmap.data.kernels.KernelParams` (described there, checked
        by the same :func:`~potmap.data.kernels.check_kernel_arrays`);
        ``KernelMap.from_params(params)`` is the model of a ``KernelParams``.
    cutoff : float, default :data:`~potmap.features.DEFAULT_CUTOFF`
        Truncation radius in lengthscales (of the kernels and of the lattices' hinges).
    bias_extent, bias_reach
        Where the bias acts (module docstring; :class:`~potmap.data.kernels.KernelParams`);
        ``bias_reach=None`` is :data:`~potmap.features.BIAS_REACH`.
    lattices : tuple of LatticePrior, default ()
        Lattices whose untouched hinges add their prior variance (module docstring). They are
        not counted in ``len`` (:attr:`n_untouched` counts them); :meth:`select` keeps them
        whole, :meth:`concatenate` joins them, :meth:`with_lattice_kernels` turns them into
        ordinary kernels (the same predictions) for consumers that take kernels only.

    Examples
    --------
    >>> km = KernelMap([[0.0, 0.0]], [1.0], [5.0], [0.1])
    >>> float(km.predict_proba([[0.0, 0.0]])[0, 1]) > 0.99
    True
    >>> lp = LatticePrior((-1.0, -1.0), 1.0, (3, 3), 2.0, 30.0, np.zeros(9, bool))
    >>> wide = KernelMap(km.hinges, km.gammas, km.weight_mean, km.weight_var, lattices=(lp,))
    >>> len(wide), wide.n_untouched
    (1, 9)
    >>> bool(wide.predict_logit([[0.0, 0.0]])[1][0] > km.predict_logit([[0.0, 0.0]])[1][0])
    True
    """

    hinges: np.ndarray
    gammas: np.ndarray
    weight_mean: np.ndarray
    weight_var: np.ndarray
    bias_mean: float = 0.0
    bias_var: float = 0.0
    cutoff: float = DEFAULT_CUTOFF
    extra: dict[str, np.ndarray] = field(default_factory=dict)
    lattices: tuple[LatticePrior, ...] = ()
    bias_extent: tuple[float, float, float, float] | None = None
    bias_reach: float | None = None

    def __post_init__(self) -> None:
        self.bias_extent, self.bias_reach = check_bias_extent(self.bias_extent,
                                                              self.bias_reach)
        (self.hinges, self.gammas, self.weight_mean, self.weight_var, self.bias_mean,
         self.bias_var, self.extra) = check_kernel_arrays(
            self.hinges, self.gammas, self.weight_mean, self.weight_var, self.bias_mean,
            self.bias_var, self.extra)
        self.lattices = check_lattices(self.lattices)
        self._tree: cKDTree | None = None
        self._lattice_cache: list | None = None

    def __len__(self) -> int:
        return int(self.hinges.shape[0])

    @property
    def n_kernels(self) -> int:
        return len(self)

    @property
    def n_untouched(self) -> int:
        """Untouched lattice hinges the ``lattices`` carry (not kernels of the map)."""
        return sum(lp.n_untouched for lp in self.lattices)

    def _get_tree(self) -> cKDTree:
        if self._tree is None:
            self._tree = cKDTree(self.hinges)
        return self._tree

    @property
    def bias_support(self) -> dict:
        """Where the bias acts, as keywords of the constructor (``bias_extent``,
        ``bias_reach``): a map derived from this one passes them on."""
        return {"bias_extent": self.bias_extent, "bias_reach": self.bias_reach}

    def bias_taper(self, X) -> np.ndarray:
        """Where the bias acts at ``X`` (``(n,)``: :func:`~potmap.features.area_taper` of
        ``bias_extent`` and ``bias_reach``)."""
        return area_taper(X, self.bias_extent,
                          BIAS_REACH if self.bias_reach is None else self.bias_reach)

    def _kernel_logit(self, X: np.ndarray, batch_size: int) -> tuple[np.ndarray, np.ndarray]:
        t = self.bias_taper(X)
        mean, var = t * self.bias_mean, t * t * self.bias_var
        if len(self) == 0:
            return mean, var
        tree = self._get_tree()
        for s in range(0, X.shape[0], batch_size):
            F = rbf_features(X[s:s + batch_size], self.hinges, self.gammas, cutoff=self.cutoff,
                             tree=tree)
            mean[s:s + batch_size] += F @ self.weight_mean
            F.data **= 2
            var[s:s + batch_size] += F @ self.weight_var
        return mean, var

    def predict_logit(self, X, *, batch_size: int = 200_000) -> tuple[np.ndarray, np.ndarray]:
        """Mean and variance of the occupancy logit at ``X`` (n, 2)."""
        X = check_points("X", X)
        mean, var = self._kernel_logit(X, batch_size)
        if self.lattices:
            var += self.lattice_variance(X)
        return mean, var

    def lattice_variance(self, X) -> np.ndarray:
        """The variance the ``lattices``' untouched hinges add at ``X`` (n, 2): ``prior_var *
        sum phi(x, h)^2`` over them (0 where none is within the cutoff)."""
        X = check_points("X", X)
        out = np.zeros(X.shape[0])
        if self._lattice_cache is None:
            self._lattice_cache = [
                (HingeGrid(lp.origin, lp.spacing, lp.shape, lp.gamma, self.cutoff),
                 np.where(lp.touched, 0.0, lp.prior_var)) for lp in self.lattices]
        for (grid, pv), lp in zip(self._lattice_cache, self.lattices, strict=True):
            for s in range(0, X.shape[0], 65536):
                o = out[s:s + 65536]
                if lp.n_untouched:
                    for flat, phi, _ in grid.iter_offsets(X[s:s + 65536]):
                        phi *= phi
                        phi *= pv[flat]
                        o += phi
                if lp.unbounded:
                    o += lp.prior_var * grid.exterior_sq(X[s:s + 65536])
        return out

    def with_background(self, *, spacing: float = BACKGROUND_SPACING,
                        lengthscale: float | None = None,
                        prior_var: float = BACKGROUND_PRIOR_VAR) -> KernelMap:
        """This map with an unbounded background lattice at its prior: wherever no kernel
        of the map is within reach, the logit's variance is the prior's, so a point far from
        every kernel predicts 0.5 with a wide standard deviation instead of a confident
        constant.

        The background is a lattice of ``spacing`` (default 2 m, the coarse lattice of a
        BHM) with kernels of ``lengthscale`` (default ``spacing / 2``) whose weights are
        ``N(0, prior_var)``; the hinges within the cutoff radius of a kernel of the map count
        as touched (their space is the map's: they add nothing), every other hinge, to
        infinity, adds ``prior_var * phi^2`` (:class:`~potmap.data.lattice.LatticePrior`,
        ``unbounded``). A map that already has an unbounded lattice is returned as it is.

        Examples
        --------
        >>> km = KernelMap([[0.0, 0.0]], [8.0], [5.0], [0.01]).with_background()
        >>> p, sd = km.predict_std([[0.0, 0.0], [500.0, 0.0]])
        >>> bool(p[0] > 0.9), round(float(p[1]), 2), bool(sd[1] > 0.25)
        (True, 0.5, True)
        """
        if any(lp.unbounded for lp in self.lattices):
            return self
        ls = 0.5 * float(spacing) if lengthscale is None else float(lengthscale)
        gamma = float(lengthscale_to_gamma(ls))
        reach = self.cutoff * ls
        # anchored at whole multiples of the spacing, so that the background of a part of a
        # map (a tile store's neighbourhood of a query) is the background of the whole there
        if len(self):
            lo = np.floor((self.hinges.min(0) - reach) / spacing) * spacing
            hi = np.ceil((self.hinges.max(0) + reach) / spacing) * spacing
        else:
            lo = hi = np.zeros(2)
        grid = HingeGrid.from_area((lo[0], lo[1], hi[0], hi[1]), spacing, gamma, self.cutoff)
        touched = np.zeros(grid.n_hinges, dtype=bool)
        if len(self):
            near = self._get_tree().query_ball_point(grid.hinges(), r=reach,
                                                     return_length=True)
            touched = np.asarray(near) > 0
        lp = LatticePrior(grid.origin, grid.spacing, grid.shape, gamma, prior_var, touched,
                          unbounded=True)
        return KernelMap(self.hinges, self.gammas, self.weight_mean, self.weight_var,
                         self.bias_mean, self.bias_var, self.cutoff, dict(self.extra),
                         self.lattices + (lp,), **self.bias_support)

    def bounds(self) -> tuple[float, float, float, float]:
        """``(xmin, ymin, xmax, ymax)`` of the hinges, the lattices' included."""
        boxes = [lp.extent() for lp in self.lattices]
        if len(self):
            lo, hi = self.hinges.min(0), self.hinges.max(0)
            boxes.append((lo[0], lo[1], hi[0], hi[1]))
        if not boxes:
            raise ValidationError("the kernel map is empty: it has no bounds")
        b = np.asarray(boxes, dtype=np.float64)
        return (float(b[:, 0].min()), float(b[:, 1].min()), float(b[:, 2].max()),
                float(b[:, 3].max()))

    def select(self, mask) -> KernelMap:
        """The kernels ``mask`` selects (bool or indices); the ``lattices`` are kept whole."""
        return KernelMap(self.hinges[mask], self.gammas[mask], self.weight_mean[mask],
                         self.weight_var[mask], self.bias_mean, self.bias_var, self.cutoff,
                         {k: v[mask] for k, v in self.extra.items()}, self.lattices,
                         **self.bias_support)

    def with_lattice_kernels(self) -> KernelMap:
        """This map with the lattices' untouched hinges as ordinary kernels (mean 0, prior
        variance; ``extra`` entries 0, -1 for ``"tile"``, ``log(gamma)`` for
        ``"log_gamma_loc"``) appended after its own, and no ``lattices`` but what lies beyond
        the windows of unbounded ones: the same predictions, for consumers that take kernels
        only (a tile store, transport).

        Examples
        --------
        >>> lp = LatticePrior((0.0, 0.0), 1.0, (2, 2), 2.0, 30.0, np.zeros(4, bool))
        >>> km = KernelMap(np.zeros((0, 2)), [], [], [], lattices=(lp,))
        >>> full = km.with_lattice_kernels()
        >>> len(full), full.n_untouched
        (4, 0)
        """
        if not self.lattices:
            return self
        # an unbounded lattice's hinges beyond its window stay a lattice (all its own hinges
        # touched: they are kernels now), so the map still returns to its prior far away
        keep = tuple(LatticePrior(lp.origin, lp.spacing, lp.shape, lp.gamma, lp.prior_var,
                                  np.ones(lp.n_hinges, dtype=bool), unbounded=True)
                     for lp in self.lattices if lp.unbounded)
        if all(not lp.n_untouched for lp in self.lattices) and len(keep) == len(self.lattices):
            return self
        H = [lp.untouched_hinges() for lp in self.lattices]
        G = [np.full(h.shape[0], lp.gamma) for h, lp in zip(H, self.lattices, strict=True)]
        V = [np.full(h.shape[0], lp.prior_var) for h, lp in zip(H, self.lattices, strict=True)]
        n = sum(h.shape[0] for h in H)
        g = np.concatenate(G)
        extra = {}
        for k, v in self.extra.items():
            fill = np.full((n, *v.shape[1:]), -1 if k == "tile" else 0, dtype=v.dtype)
            if k == "log_gamma_loc":
                fill = np.log(g).astype(v.dtype)
            extra[k] = np.concatenate([v, fill])
        return KernelMap(np.concatenate([self.hinges, *H]), np.concatenate([self.gammas, g]),
                         np.concatenate([self.weight_mean, np.zeros(n)]),
                         np.concatenate([self.weight_var, *V]), self.bias_mean, self.bias_var,
                         self.cutoff, extra, keep, **self.bias_support)

    @classmethod
    def concatenate(cls, parts: Sequence[KernelMap], *, bias_mean: float = 0.0,
                    bias_var: float = 0.0, cutoff: float | None = None,
                    extra_keys: Iterable[str] | None = None,
                    bias_extent: tuple | None = None,
                    bias_reach: float | None = None) -> KernelMap:
        """The kernels of ``parts``, in order, as one kernel map.

        Parameters
        ----------
        parts : sequence of KernelMap
            At least one. Each must carry every key of ``extra_keys``. Their ``lattices`` are
            joined, in order.
        bias_mean, bias_var : float
            The result's bias (the parts' biases are not combined).
        bias_extent, bias_reach
            Where the result's bias acts (None: everywhere; the default reach).
        cutoff : float, optional
            Default: the first part's.
        extra_keys : iterable of str, optional
            The per-kernel ``extra`` arrays to concatenate; default the first part's keys.

        Examples
        --------
        >>> a = KernelMap([[0.0, 0.0]], [1.0], [2.0], [0.1])
        >>> len(KernelMap.concatenate([a, a]))
        2
        """
        parts = list(parts)
        if not parts:
            raise ValidationError("concatenate needs at least one kernel map")
        keys = list(parts[0].extra) if extra_keys is None else list(extra_keys)
        return cls(np.concatenate([p.hinges for p in parts]),
                   np.concatenate([p.gammas for p in parts]),
                   np.concatenate([p.weight_mean for p in parts]),
                   np.concatenate([p.weight_var for p in parts]), bias_mean, bias_var,
                   parts[0].cutoff if cutoff is None else cutoff,
                   {k: np.concatenate([p.extra[k] for p in parts]) for k in keys},
                   tuple(lp for p in parts for lp in p.lattices), bias_extent, bias_reach)

    # ------------------------------------------------------------------ data and files
    @classmethod
    def from_params(cls, params: KernelParams) -> KernelMap:
        """The kernel map of ``params`` (what the loaders of :mod:`potmap.io` return).

        Examples
        --------
        >>> p = KernelParams([[0.0, 0.0]], [1.0], [5.0], [0.1])
        >>> KernelMap.from_params(p).cutoff == DEFAULT_CUTOFF
        True
        """
        if not isinstance(params, KernelParams):
            raise ValidationError(f"params must be a KernelParams, got {type(params).__name__}")
        return cls(params.hinges, params.gammas, params.weight_mean, params.weight_var,
                   params.bias_mean, params.bias_var,
                   DEFAULT_CUTOFF if params.cutoff is None else params.cutoff,
                   dict(params.extra), params.lattices, params.bias_extent, params.bias_reach)

    def to_params(self) -> KernelParams:
        """The arrays of this map as plain data (shared, not copied)."""
        return KernelParams(self.hinges, self.gammas, self.weight_mean, self.weight_var,
                            self.bias_mean, self.bias_var, self.cutoff, dict(self.extra),
                            self.lattices, **self.bias_support)

    def save(self, path: str | Path) -> Path:
        """Write a versioned npz file atomically (no pickle; :mod:`potmap.io.kernelfile`)."""
        return save_kernel_params(path, self.to_params())

    @classmethod
    def load(cls, path: str | Path) -> KernelMap:
        """Read a file written by :meth:`save`."""
        return cls.from_params(load_kernel_params(path))
