"""RePOT: refine transported kernels on the target's own training data.

A Bayesian Hilbert map whose basis is the transported kernels (hinges ``h_m`` and precisions
``gamma_m`` fixed) and whose weight prior is the transported weight distribution
``w_m ~ N(mu_m, s * v_m)`` (``s = var_scale``, variances floored at ``min_var``), plus an
optional bias weight. Only the weights are updated, by the same variational EM as :mod:`potmap.models.bhm` (Jaakkola-Jordan
bound, proper mean-field: the exact mean ``P^-1 b`` by preconditioned conjugate gradients on
the sparse precision, variances ``1 / P_dd``), reusing :func:`potmap.features.rbf_features`,
:mod:`potmap.models.jj` (the Jaakkola-Jordan step and the conjugate-gradient solver).

Data discipline: RePOT is fitted on the target's **training** beams only. It records the
``(scan, beam)`` ids of every point it was fitted on (:attr:`RePOT.fitted_ids_`), and
:meth:`RePOT.assert_not_fitted_on` raises if any of them belongs to a given (test) set, so the
authors' leak (fitting RePOT on the evaluation points) cannot happen silently.

Examples
--------
>>> import numpy as np
>>> from potmap.models.kernel_map import KernelMap
>>> prior = KernelMap([[0.0, 0.0], [2.0, 0.0]], [2.0, 2.0], [0.0, 0.0], [1.0, 1.0])
>>> X = np.array([[0.0, 0.0]] * 20 + [[2.0, 0.0]] * 20); y = np.r_[np.ones(20), np.zeros(20)]
>>> r = RePOT(prior).fit(X, y)
>>> p = r.predict_proba([[0.0, 0.0], [2.0, 0.0]])[:, 1]
>>> bool(p[0] > 0.9 and p[1] < 0.1)
True
"""

from __future__ import annotations

import warnings

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from .._base import ParamsMixin
from .._validation import (
    check_instance,
    check_int,
    check_labels,
    check_optional,
    check_points,
    check_positive,
)
from ..data.points import LabelledPoints
from ..errors import ConvergenceWarning, NotFittedError, ValidationError
from ..features import extent_of, gamma_to_lengthscale, lengthscale_to_gamma, rbf_features
from .jj import jj_system
from .jj import pcg as _pcg
from .kernel_map import KernelMap

__all__ = ["RePOT", "point_ids", "refine_map"]

_ID_SHIFT = np.int64(1) << np.int64(32)


def point_ids(points: LabelledPoints) -> np.ndarray:
    """Unique int64 ids ``scan * 2**32 + beam`` of the beams the points came from."""
    return np.unique(points.scan.astype(np.int64) * _ID_SHIFT + points.beam.astype(np.int64))


def _pad_extra(v: np.ndarray, n: int) -> np.ndarray:
    """``v`` (per-kernel metadata) followed by ``n`` "not a transported kernel" entries of
    its own dtype and trailing shape: -1 for integers, NaN for floats, False for booleans,
    the largest value for unsigned integers, empty strings, None for objects."""
    k = v.dtype.kind
    fill = {"i": -1, "f": np.nan, "c": np.nan, "b": False, "U": "", "S": b"",
            "O": None}.get(k, 0)
    if k == "u":
        fill = np.iinfo(v.dtype).max
    pad = np.full((n, *v.shape[1:]), fill, dtype=v.dtype)
    return np.concatenate([v, pad])


class RePOT(ParamsMixin):
    """Refined parameter optimal transport (weights only, transported prior).

    Parameters
    ----------
    prior : KernelMap
        The transported map (hinges, gammas, weight mean and variance).
    n_iter : int, default 10
        Maximum EM iterations of a batch fit (the authors run 5; on town1 -> town2 the batch
        fit needs 6-8 to reach ``tol``).
    tol : float, default 2.5e-2
        EM stops when 99 % of the ``xi`` change by less than ``tol * (1 + xi)`` (a few points
        at kernel edges keep moving long after the map has settled).
    var_scale : float, default 100
        Multiplies the transported variances. The source posterior is certain about the
        *source*; as a prior for another place it must be much weaker (100 beat 1 and 10,
        ``docs/architecture.md``).
    min_var : float, default 1e-4
        Floor of the prior variances (a transported kernel is never certain).
    bias : bool or None, default None
        Add a bias weight (prior ``N(0, bias_prior_var)``, eliminated exactly in the solve):
        space without transported kernels then predicts what the training data say (mostly
        free) instead of exactly 0.5. The price: space nobody observed is painted free too.
        None: a bias without ``fill_spacing``, none with it (the fill kernels cover the
        observed space, so unobserved space keeps 0.5; held-out beams lie in observed space,
        so the protocol cannot see what the bias does to unobserved space)
        (measurements: ``docs/architecture.md``).
    bias_prior_var : float, default 10.0
    pcg_rtol : float, default 1e-4
        Relative residual of the conjugate-gradient solves for the mean (1e-4 gives the maps
        of 1e-8, faster; ``docs/architecture.md``).
    fill_spacing : float, "auto" or None, default None
        Off by default (the basis is exactly the transported kernels). A spacing in metres
        (``"auto"``: twice the median lengthscale of the transported kernels, so the fill
        kernels look like them, by BHM's rule lengthscale = spacing / 2) adds plain BHM
        kernels where the transport left gaps: the nodes of a lattice of that
        spacing that lie next to a point of the first batch of training data (within one
        spacing) and farther than one spacing from every transported hinge, with prior
        ``N(0, fill_prior_var)``. POT only places kernels within the sector radius of each
        pose (20 m), while a LIDAR sees further. Without fill, everything outside that radius
        gets the bias alone. The fill kernels are fixed when the first batch is fitted.
    fill_lengthscale : float, optional
        Their lengthscale in metres (default: half of ``fill_spacing``, BHM's rule).
    fill_prior_var : float, default 10.0
        Their prior weight variance (BHM's default).

    Attributes
    ----------
    mean_, var_ : (M,) posterior weight means and variances (``M + 1`` with the bias, last)
    kernel_map_ : KernelMap of the refined map (same hinges and gammas as the prior, plus
        the fill kernels, marked ``extra["fill"]``, when ``fill_spacing`` is set)
    n_fill_ : int, number of fill kernels added
    fill_spacing_ : float, the fill lattice spacing used (m; with ``fill_spacing`` set)
    fitted_ids_ : int64 array of the ``(scan, beam)`` ids it was fitted on (see :func:`point_ids`)
    n_points_ : int, number of points fitted
    fit_info_ : dict with ``n_iter``, ``converged``, ``max_change``, ``n_active``
    """

    def __init__(self, prior: KernelMap, *, n_iter: int = 10, tol: float = 2.5e-2,
                 var_scale: float = 100.0, min_var: float = 1e-4, bias: bool | None = None,
                 bias_prior_var: float = 10.0, pcg_rtol: float = 1e-4,
                 fill_spacing: float | None = None, fill_lengthscale: float | None = None,
                 fill_prior_var: float = 10.0) -> None:
        self.prior = prior
        self.n_iter = n_iter
        self.tol = tol
        self.var_scale = var_scale
        self.min_var = min_var
        self.bias = bias
        self.bias_prior_var = bias_prior_var
        self.pcg_rtol = pcg_rtol
        self.fill_spacing = fill_spacing
        self.fill_lengthscale = fill_lengthscale
        self.fill_prior_var = fill_prior_var

    def _validated(self) -> dict:
        """Every parameter, checked once (when a fit starts from the prior)."""
        check_instance("prior", self.prior, KernelMap, "a KernelMap (the transported map)")
        if len(self.prior) + self.prior.n_untouched == 0:
            raise ValidationError("the transported prior has no kernels; nothing to refine")
        fs = self.fill_spacing
        if isinstance(fs, (bool, str)) and fs != "auto":
            raise ValidationError(f"fill_spacing must be a positive number, 'auto' or None, "
                                  f"got {fs!r}")
        return dict(
            n_iter=check_int("n_iter", self.n_iter, minimum=1),
            tol=check_positive("tol", self.tol),
            var_scale=check_positive("var_scale", self.var_scale),
            min_var=check_positive("min_var", self.min_var),
            bias_prior_var=check_positive("bias_prior_var", self.bias_prior_var),
            pcg_rtol=check_positive("pcg_rtol", self.pcg_rtol),
            fill_spacing=fs if fs in (None, "auto") else check_positive("fill_spacing", fs),
            fill_lengthscale=check_optional(check_positive, "fill_lengthscale",
                                            self.fill_lengthscale),
            fill_prior_var=check_positive("fill_prior_var", self.fill_prior_var),
        )

    def _fill(self, km: KernelMap, X: np.ndarray) -> KernelMap:
        """The prior plus lattice kernels in the transport's gaps (see ``fill_spacing``)."""
        p = self._p
        s = p["fill_spacing"]
        if s == "auto":
            s = 2.0 * float(np.median(gamma_to_lengthscale(km.gammas)))
        self.fill_spacing_ = s
        ls = s / 2.0 if p["fill_lengthscale"] is None else p["fill_lengthscale"]
        pv = p["fill_prior_var"]
        origin = X.min(0)
        cells = np.unique(np.round((X - origin) / s).astype(np.int64), axis=0)
        # the lattice nodes next to the data: each data cell and its 8 neighbours
        off = np.array([(i, j) for i in (-1, 0, 1) for j in (-1, 0, 1)], dtype=np.int64)
        nodes = np.unique((cells[:, None, :] + off[None]).reshape(-1, 2), axis=0)
        H = origin + nodes * s
        d_data, _ = cKDTree(X).query(H, distance_upper_bound=s)
        H = H[np.isfinite(d_data)]
        d_prior, _ = cKDTree(km.hinges).query(H, distance_upper_bound=s)
        H = H[~np.isfinite(d_prior)]
        n = H.shape[0]
        self.n_fill_ = int(n)
        extra = {k: _pad_extra(np.asarray(v), n) for k, v in km.extra.items()
                 if k != "fill"}
        old_fill = np.asarray(km.extra.get("fill", np.zeros(len(km), dtype=bool)), dtype=bool)
        extra["fill"] = np.r_[old_fill, np.ones(n, dtype=bool)]
        if n == 0:
            return KernelMap(km.hinges, km.gammas, km.weight_mean, km.weight_var,
                             km.bias_mean, km.bias_var, km.cutoff, extra, **km.bias_support)
        return KernelMap(np.vstack([km.hinges, H]),
                         np.r_[km.gammas, np.full(n, lengthscale_to_gamma(ls))],
                         np.r_[km.weight_mean, np.zeros(n)],
                         np.r_[km.weight_var, np.full(n, pv / p["var_scale"])],
                         km.bias_mean, km.bias_var, km.cutoff, extra, **km.bias_support)

    def _init(self, X: np.ndarray | None = None) -> None:
        self._p = p = self._validated()
        # a prior's lattices (untouched BHM hinges) become kernels the refinement can move
        km, vs, mv = self.prior.with_lattice_kernels(), p["var_scale"], p["min_var"]
        self.n_fill_ = 0
        self._bias = (self.fill_spacing is None) if self.bias is None else bool(self.bias)
        if self.fill_spacing is not None and X is not None:
            km = self._fill(km, X)
        self._basis = km
        self.mean_ = km.weight_mean.copy()
        self._prec = 1.0 / np.maximum(km.weight_var * vs, mv)
        if self._bias:
            bv = p["bias_prior_var"]
            # the bias weight is stored last: prior N(prior's bias mean, bias_prior_var)
            self.mean_ = np.append(self.mean_, km.bias_mean)
            self._prec = np.append(self._prec, 1.0 / bv)
        self._tree = cKDTree(km.hinges)
        self._ids: list[np.ndarray] = []
        self._km: KernelMap | None = None
        self.n_points_ = 0
        self.extent_ = None  # of the points fitted: where a learned bias acts

    @property
    def var_(self) -> np.ndarray:
        """Posterior weight variances (the bias last when ``bias=True``)."""
        self._check_fitted()
        return 1.0 / self._prec

    def _check_fitted(self) -> None:
        if not hasattr(self, "mean_"):
            raise NotFittedError("this RePOT is not fitted yet; call fit(points) first")

    @staticmethod
    def _xy(X, y, ids):
        if isinstance(X, LabelledPoints):
            if y is not None:
                raise ValidationError("give LabelledPoints alone, or X and y, not both")
            return X.X, X.y.astype(np.float64), point_ids(X)
        if y is None:
            raise ValidationError("fit needs LabelledPoints or X and y")
        X = check_points("X", X, allow_empty=False)
        y = check_labels("y", y, X.shape[0]).astype(np.float64)
        if ids is None:
            ids = np.zeros(0, dtype=np.int64)
        return X, y, np.unique(np.asarray(ids, dtype=np.int64))

    def fit(self, X, y=None, *, ids=None) -> RePOT:
        """Refine the weights on training points (resets the posterior to the prior first).

        Parameters
        ----------
        X : LabelledPoints (ids recorded from its scan and beam columns), or an (n, 2) array
        y : (n,) labels when ``X`` is an array
        ids : optional int64 ids of the beams of ``X`` (an array ``X`` has none otherwise)
        """
        X, y, ids = self._xy(X, y, ids)
        self._init(X)
        return self._fit(X, y, ids)

    def partial_fit(self, X, y=None, *, ids=None) -> RePOT:
        """Sequential update: the current posterior is the prior of this batch (e.g. a scan)."""
        X, y, ids = self._xy(X, y, ids)
        if not hasattr(self, "mean_"):
            self._init(X)
        return self._fit(X, y, ids)

    def _fit(self, X: np.ndarray, y: np.ndarray, ids: np.ndarray) -> RePOT:
        n_iter, tol = self._p["n_iter"], self._p["tol"]
        km = self._basis
        M = len(km)
        F = rbf_features(X, km.hinges, km.gammas, cutoff=km.cutoff, tree=self._tree).tocsc()
        active = np.flatnonzero(np.diff(F.indptr) > 0)
        self._ids.append(ids)
        self._km = None
        self.n_points_ += int(X.shape[0])
        self.extent_ = extent_of(X, self.extent_)
        if active.size == 0 and not self._bias:
            self.fit_info_ = {"n_iter": 0, "converged": True, "max_change": 0.0, "n_active": 0}
            return self
        Fa = sp.csr_matrix(F[:, active])
        Fa2 = Fa.multiply(Fa).tocsr()
        FaT, Fa2T = Fa.T.tocsr(), Fa2.T.tocsr()
        m0 = self.mean_[active]
        p0 = self._prec[active]
        r = y - 0.5
        bw = p0 * m0 + FaT @ r
        # the bias (a weight on a constant feature) is eliminated exactly by a Schur
        # complement: P = [[A, c], [c^T, d]] -> two CG solves with the sparse kernel block A
        # (a dense bias column in A itself would make Jacobi-preconditioned CG crawl)
        mb0, pb0 = (self.mean_[M], self._prec[M]) if self._bias else (0.0, np.inf)
        bb = pb0 * mb0 + r.sum() if self._bias else 0.0
        mb, vb = (mb0, 1.0 / pb0) if self._bias else (0.0, 0.0)
        xi = np.sqrt((Fa @ m0 + mb) ** 2 + Fa2 @ (1.0 / p0) + vb)
        m = m0.copy()
        converged, change, it = False, np.inf, 0
        diag, d = p0, pb0
        for it in range(1, n_iter + 1):
            lam2, diag, matvec = jj_system(p0, Fa, FaT, Fa2T, xi)
            if self._bias:
                # block Gauss-Seidel on [[A, c], [c^T, d]]: the bias from the current kernel
                # weights, then one CG solve for the weights given the bias. Same fixed point
                # as the exact joint solve; EM iterates anyway, and it halves the CG work.
                c = FaT @ lam2
                d = pb0 + float(lam2.sum())
                mb = (bb - float(c @ m)) / d
                m, _, _ = _pcg(matvec, bw - c * mb, diag, m, rtol=self._p["pcg_rtol"], maxiter=2000)
                vb = 1.0 / d
            else:
                m, _, _ = _pcg(matvec, bw, diag, m, rtol=self._p["pcg_rtol"], maxiter=2000)
            xi_new = np.sqrt((Fa @ m + mb) ** 2 + Fa2 @ (1.0 / diag) + vb)
            rel = np.abs(xi_new - xi) / (1.0 + xi_new)
            change = float(np.quantile(rel, 0.99)) if rel.size else 0.0
            xi = xi_new
            if change <= tol:
                converged = True
                break
        self.mean_[active] = m
        self._prec[active] = diag
        if self._bias:
            self.mean_[M], self._prec[M] = mb, d
        self.fit_info_ = {"n_iter": it, "converged": converged, "max_change": change,
                          "n_active": int(active.size)}
        if not converged and n_iter > 1:
            warnings.warn(
                f"RePOT EM did not converge in n_iter={n_iter} iterations (99th percentile of "
                f"the relative xi change {change:.2g} > tol={tol}); increase n_iter or tol",
                ConvergenceWarning, stacklevel=3)
        return self

    # ------------------------------------------------------------------ results
    @property
    def fitted_ids_(self) -> np.ndarray:
        self._check_fitted()
        if not self._ids:
            return np.zeros(0, dtype=np.int64)
        return np.unique(np.concatenate(self._ids))

    def assert_not_fitted_on(self, points: LabelledPoints) -> None:
        """Raise AssertionError if any beam of ``points`` was used for fitting."""
        self._check_fitted()
        bad = np.intersect1d(self.fitted_ids_, point_ids(points))
        if bad.size:
            s, b = divmod(int(bad[0]), int(_ID_SHIFT))
            raise AssertionError(
                f"RePOT was fitted on {bad.size} beams of this point set (first: scan {s}, "
                f"beam {b}); test beams must never be used for fitting")

    @property
    def kernel_map_(self) -> KernelMap:
        self._check_fitted()
        if self._km is None:
            km = self._basis
            m = len(km)
            var = self.var_
            # a bias learned here acts over the points it was learned on (fading beyond)
            bm, bv = (self.mean_[m], var[m]) if self._bias else (km.bias_mean, km.bias_var)
            ext = self.extent_ if self._bias else km.bias_extent
            self._km = KernelMap(km.hinges, km.gammas, self.mean_[:m].copy(), var[:m], bm, bv,
                                 km.cutoff, dict(km.extra), bias_extent=ext,
                                 bias_reach=km.bias_reach).with_background()
        return self._km

    def predict_logit(self, X):
        return self.kernel_map_.predict_logit(X)

    def predict_proba(self, X) -> np.ndarray:
        """``[P(free), P(occupied)]`` of the refined map."""
        return self.kernel_map_.predict_proba(X)


def refine_map(km: KernelMap, target, *, free_density: float, random_state=0, points=None,
               repot_params: dict | None = None) -> KernelMap:
    """Batch RePOT of a transported map on the target's own beams (``repot-batch``; the
    refinement of the distributed driver when the run was resumed).

    ``points`` default to all target beams, sampled with a generator seeded from
    ``random_state``.
    """
    from ..data.sampling import scans_to_points

    if points is None:
        points = scans_to_points(target, free_density=free_density,
                                 random_state=np.random.default_rng([int(random_state), 31]))
    return RePOT(km, **(repot_params or {})).fit(points).kernel_map_
