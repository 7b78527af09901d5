"""Bayesian Hilbert Maps: Bayesian logistic regression on sparse RBF features.

Model
-----
``y_n ~ Bernoulli(sigmoid(phi(x_n) . w))`` with ``phi`` the truncated squared-exponential
features of a regular hinge lattice (:class:`potmap.features.HingeGrid`), an optional bias
feature, and a Gaussian prior ``w ~ N(0, prior_var I)``.

Inference
---------
Variational EM with the Jaakkola-Jordan bound
``sigmoid(a) >= sigmoid(xi) exp((a - xi)/2 - lambda(xi) (a^2 - xi^2))``,
``lambda(xi) = tanh(xi/2) / (4 xi)`` (series ``1/8 - xi^2/96`` near 0, so never 0/0).
Given ``xi`` the bound is a Gaussian in ``w`` with precision ``P = P0 + 2 Phi^T diag(lambda) Phi``
and linear term ``b = P0 m0 + Phi^T (y - 1/2)``.

* ``covariance="full"``: ``q(w) = N(P^-1 b, P^-1)`` exactly (dense; for small maps).
* ``covariance="diag"`` (default): the mean-field (fully factorised) optimum of the same bound:
  mean ``P^-1 b`` -- the exact mean, solved by preconditioned conjugate gradients on the
  sparse ``P`` -- and variances ``1 / P_dd``. This is *not* the authors' ``b_d / P_dd``, which
  inflates logits where kernels overlap.

The M-step sets ``xi_n^2 = E[(phi_n . w)^2]``. The data of one call are counted exactly once.

Sequential mapping (:meth:`BayesianHilbertMap.partial_fit`): the posterior after scan ``t`` is
the prior of scan ``t+1``. The prior is held fixed during the scan's EM iterations and ``xi`` is
initialised from the prior predictive. Only hinges that the scan touches are updated.
``max_precision`` optionally caps each weight's precision (a forgetting floor, like OctoMap's
clamping), so that a static-world posterior seen a thousand times can still change.
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from .._base import ParamsMixin
from .._validation import check_in, check_int, check_labels, check_points, check_positive
from ..errors import ConvergenceWarning, FileFormatError, NotFittedError, ValidationError
from ..features import DEFAULT_CUTOFF, HingeGrid, lengthscale_to_gamma
from ..io.atomic import load_npz, save_npz
from .jj import jj_lambda, jj_system
from .jj import pcg as _pcg
from .kernel_map import KernelMap
from .predictive import proba_columns, probit_probability

__all__ = ["BayesianHilbertMap", "jj_lambda", "FitInfo"]

log = logging.getLogger(__name__)

_KIND = "bhm"
_VERSION = 1
_MAX_FULL = 6000
_PCG_RTOL = 1e-5  # relative residual of the CG solve in partial_fit (fit uses 1e-10)


@dataclass(frozen=True)
class FitInfo:
    """Convergence report of the last ``fit`` or ``partial_fit`` call."""

    n_iter: int
    converged: bool
    max_change: float
    n_points: int
    n_active: int


class BayesianHilbertMap(ParamsMixin):
    """Bayesian Hilbert Map on a regular hinge lattice (scikit-learn conventions).

    Parameters
    ----------
    hinge_spacing : float, default 0.25
        Distance between neighbouring hinges in metres.
    lengthscale : float, optional
        RBF lengthscale in metres (``gamma = 1 / (2 lengthscale^2)``). Default
        ``0.5 * hinge_spacing``. Give either ``lengthscale`` or ``gamma``, not both.
    gamma : float, optional
        RBF precision (sklearn's parameterisation).
    prior_var : float, default 10.0
        Prior variance of every weight (prior mean 0).
    covariance : {"diag", "full"}, default "diag"
        Mean-field (sparse, any size) or full covariance (dense, at most 6000 weights).
    bias : bool, default False
        Add a bias feature. Without it, unseen space predicts exactly 0.5.
    n_iter : int, default 20
        Maximum EM iterations of a batch ``fit``.
    scan_n_iter : int, default 3
        Maximum EM iterations per ``partial_fit`` call. Each call starts from the prior
        predictive, so few are needed: on the shared indoor logs 2, 3 and 5 iterations give the
        same AUC to 3 decimals (see ``docs/defaults.md``).
    tol : float, default 1e-2
        EM stops when no ``xi`` changes by more than ``tol * (1 + xi)``.
    max_precision : float or None, default None
        Optional cap on each weight's posterior precision during sequential fitting.
    area : (xmin, ymin, xmax, ymax), optional
        Area of the hinge lattice. Default: the data's bounding box, padded by the kernel radius
        and grown automatically when later data fall outside.
    cutoff : float, default 3.5
        Feature truncation radius in lengthscales.
    random_state : None or int
        Unused by the deterministic VI; kept for a uniform API.

    Attributes
    ----------
    grid_ : HingeGrid
    mean_ : (n_weights,) posterior means (bias last when ``bias=True``)
    var_ : (n_weights,) posterior marginal variances
    fit_info_ : FitInfo
    n_scans_ : int, number of ``partial_fit`` calls so far

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> X = rng.uniform(0, 4, (400, 2)); y = (X[:, 0] > 2).astype(int)
    >>> m = BayesianHilbertMap(hinge_spacing=0.5).fit(X, y)
    >>> bool(m.predict_proba([[3.5, 2.0]])[0, 1] > 0.8)
    True
    """

    def __init__(self, *, hinge_spacing: float = 0.25, lengthscale: float | None = None,
                 gamma: float | None = None, prior_var: float = 10.0, covariance: str = "diag",
                 bias: bool = False, n_iter: int = 20, scan_n_iter: int = 3, tol: float = 1e-2,
                 max_precision: float | None = None, area=None, cutoff: float = DEFAULT_CUTOFF,
                 random_state=None) -> None:
        self.hinge_spacing = hinge_spacing
        self.lengthscale = lengthscale
        self.gamma = gamma
        self.prior_var = prior_var
        self.covariance = covariance
        self.bias = bias
        self.n_iter = n_iter
        self.scan_n_iter = scan_n_iter
        self.tol = tol
        self.max_precision = max_precision
        self.area = area
        self.cutoff = cutoff
        self.random_state = random_state

    # ------------------------------------------------------------------ params


    def _validated(self) -> dict:
        spacing = check_positive("hinge_spacing", self.hinge_spacing)
        if self.lengthscale is not None and self.gamma is not None:
            raise ValidationError("give either lengthscale or gamma, not both")
        if self.gamma is not None:
            gamma = check_positive("gamma", self.gamma)
        else:
            ls = 0.5 * spacing if self.lengthscale is None else check_positive(
                "lengthscale", self.lengthscale)
            gamma = float(lengthscale_to_gamma(ls))
        cutoff = check_positive("cutoff", self.cutoff)
        reach = cutoff / np.sqrt(2.0 * gamma) / spacing
        if reach > 25:
            raise ValidationError(
                f"the kernel radius ({reach:.0f} hinge spacings: cutoff * lengthscale / "
                f"hinge_spacing) is too large; features would be nearly dense. Allowed at most 25: "
                "use a larger hinge_spacing or a smaller lengthscale (larger gamma)")
        return dict(
            spacing=spacing, gamma=gamma,
            prior_var=check_positive("prior_var", self.prior_var),
            covariance=check_in("covariance", self.covariance, ("diag", "full")),
            n_iter=check_int("n_iter", self.n_iter, minimum=1),
            scan_n_iter=check_int("scan_n_iter", self.scan_n_iter, minimum=1),
            tol=check_positive("tol", self.tol),
            max_precision=None if self.max_precision is None else check_positive(
                "max_precision", self.max_precision),
            cutoff=cutoff,
        )

    # ------------------------------------------------------------------ state
    def _check_fitted(self) -> None:
        if not hasattr(self, "mean_"):
            raise NotFittedError(
                "this BayesianHilbertMap is not fitted yet; call fit or partial_fit first")

    @property
    def n_weights_(self) -> int:
        self._check_fitted()
        return self.mean_.shape[0]

    @property
    def hinges_(self) -> np.ndarray:
        self._check_fitted()
        return self.grid_.hinges()

    @property
    def var_(self) -> np.ndarray:
        self._check_fitted()
        if self._cov is not None:
            return np.diag(self._cov).copy()
        return 1.0 / self._prec

    def _init_state(self, X: np.ndarray, p: dict) -> None:
        area = self.area
        if area is None:
            pad = p["cutoff"] / np.sqrt(2 * p["gamma"])
            lo, hi = X.min(0) - pad, X.max(0) + pad
            area = (lo[0], lo[1], hi[0], hi[1])
        self.grid_ = HingeGrid.from_area(area, p["spacing"], p["gamma"], p["cutoff"])
        m = self.grid_.n_hinges + int(bool(self.bias))
        if p["covariance"] == "full" and m > _MAX_FULL:
            raise ValidationError(
                f"covariance='full' allows at most {_MAX_FULL} weights, this area needs {m}; "
                "use covariance='diag', a larger hinge_spacing or a smaller area")
        self.mean_ = np.zeros(m)
        self._prec = np.full(m, 1.0 / p["prior_var"])
        self._cov = np.eye(m) * p["prior_var"] if p["covariance"] == "full" else None
        self._full_prec = np.eye(m) / p["prior_var"] if p["covariance"] == "full" else None
        self.n_scans_ = 0

    def _grow(self, X: np.ndarray, p: dict) -> None:
        """Enlarge the lattice (diagonal models only) so that it covers ``X``."""
        g = self.grid_
        r = g.radius
        lo_have = np.asarray(g.origin)
        hi_have = lo_have + (np.asarray(g.shape) - 1) * g.spacing
        lo_need, hi_need = X.min(0) - r, X.max(0) + r
        if (lo_need >= lo_have - 1e-9).all() and (hi_need <= hi_have + 1e-9).all():
            return
        if self._cov is not None:
            raise ValidationError(
                "data fall outside the area of a full-covariance map; give area= covering all data")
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
        ng = HingeGrid(new_origin, g.spacing, new_shape, g.gamma, g.cutoff)
        nb = int(bool(self.bias))
        mean = np.zeros(ng.n_hinges + nb)
        prec = np.full(ng.n_hinges + nb, 1.0 / p["prior_var"])
        old = self.mean_[: g.n_hinges].reshape(g.shape)
        oldp = self._prec[: g.n_hinges].reshape(g.shape)
        sl = (slice(shift[0], shift[0] + g.shape[0]), slice(shift[1], shift[1] + g.shape[1]))
        mean[: ng.n_hinges].reshape(new_shape)[sl] = old
        prec[: ng.n_hinges].reshape(new_shape)[sl] = oldp
        if nb:
            mean[-1], prec[-1] = self.mean_[-1], self._prec[-1]
        self.grid_, self.mean_, self._prec = ng, mean, prec
        log.debug("hinge lattice grown to %s", new_shape)

    def _design(self, X: np.ndarray) -> sp.csr_matrix:
        F = self.grid_.features(X)
        if self.bias:
            F = sp.hstack([F, np.ones((X.shape[0], 1))], format="csr")
        return F

    # ------------------------------------------------------------------ fitting
    def fit(self, X, y) -> BayesianHilbertMap:
        """Fit the posterior from the prior on all of ``X, y`` at once (batch VI).

        Parameters
        ----------
        X : (n, 2) array of points; y : (n,) array of 0/1 labels.
        """
        X, y = self._check_Xy(X, y)
        p = self._validated()
        self._init_state(X, p)
        info = self._update(X, y, p, sequential=False)
        if not info.converged:
            warnings.warn(
                f"BHM EM did not converge in n_iter={p['n_iter']} iterations (largest relative xi "
                f"change {info.max_change:.2g} > tol={p['tol']}); increase n_iter or tol",
                ConvergenceWarning, stacklevel=2)
        return self

    def partial_fit(self, X, y) -> BayesianHilbertMap:
        """Update the posterior with one more batch (a scan): the current posterior is the prior."""
        X, y = self._check_Xy(X, y, allow_empty=True)
        p = self._validated()
        if not hasattr(self, "mean_"):
            if X.shape[0] == 0:
                raise ValidationError("the first partial_fit needs at least one point (X is empty)")
            self._init_state(X, p)
        if X.shape[0] == 0:
            self.n_scans_ += 1
            return self
        self._grow(X, p)
        self._update(X, y, p, sequential=True)
        self.n_scans_ += 1
        return self

    def set_prior(self, X, mean, var) -> int:
        """Set the prior of the fine-lattice weights at ``X`` that are still at the prior.

        Each point of ``X`` (n, 2) names its nearest hinge of the lattice (grown to cover ``X``;
        an unfitted map is initialised on ``X``); that weight's prior becomes
        ``N(mean, var)``, averaged over the points that name it, but only where the weight is
        still exactly at the plain prior (mean 0, variance ``prior_var``): a weight that data
        (``partial_fit``) or an earlier ``set_prior`` have touched is left as it is, so calling
        this again with the same points changes nothing. Online RePOT
        (:mod:`potmap.transport.repot_online`) uses it to put transported weights under the
        sequential update. Diagonal covariance only. Returns the number of weights set.
        """
        X = check_points("X", X, allow_empty=True)
        mean = np.asarray(mean, dtype=np.float64).reshape(-1)
        var = np.asarray(var, dtype=np.float64).reshape(-1)
        if mean.shape != (X.shape[0],) or var.shape != (X.shape[0],):
            raise ValidationError(f"set_prior needs one mean and one var per point of X "
                                  f"({X.shape[0]}), got {mean.shape[0]} and {var.shape[0]}")
        if not (np.isfinite(mean).all() and np.isfinite(var).all() and (var > 0).all()):
            raise ValidationError("set_prior: mean must be finite and var finite and > 0")
        p = self._validated()
        if p["covariance"] != "diag":
            raise ValidationError(f"set_prior needs covariance='diag', got {self.covariance!r}")
        if X.shape[0] == 0:
            return 0
        if not hasattr(self, "mean_"):
            self._init_state(X, p)
        self._grow(X, p)
        g = self.grid_
        nh = g.n_hinges
        ij = np.rint((X - np.asarray(g.origin)) / g.spacing).astype(np.int64)
        ij = np.clip(ij, 0, np.asarray(g.shape) - 1)
        node, inv = np.unique(ij[:, 0] * g.shape[1] + ij[:, 1], return_inverse=True)
        cnt = np.bincount(inv)
        m = np.bincount(inv, mean) / cnt
        v = np.bincount(inv, var) / cnt
        free = (self.mean_[:nh][node] == 0.0) & (self._prec[:nh][node] == 1.0 / p["prior_var"])
        self.mean_[:nh][node[free]] = m[free]
        self._prec[:nh][node[free]] = 1.0 / v[free]
        return int(free.sum())

    def _check_Xy(self, X, y, allow_empty: bool = False):
        X = check_points("X", X, allow_empty=allow_empty)
        y = check_labels("y", y, X.shape[0])
        return X, y.astype(np.float64)

    def _update(self, X: np.ndarray, y: np.ndarray, p: dict, sequential: bool) -> FitInfo:
        if sequential:
            p = dict(p, n_iter=p["scan_n_iter"])
        if self._cov is not None:
            info = self._update_full(self._design(X), y, p)
        else:
            info = self._update_diag(X, y, p, sequential)
        self.fit_info_ = info
        return info

    def _local_design(self, X: np.ndarray) -> tuple[np.ndarray, sp.csr_matrix, sp.csr_matrix]:
        """Features restricted to the weights ``X`` touches: ``(active, F, F**2)``.

        Built straight in CSR order from the lattice stencil (no sort, no column slicing).
        """
        flat, phi, valid = self.grid_.neighbours(X)
        g = self.grid_
        ny = g.shape[1]
        fi, fj = flat[valid] // ny, flat[valid] % ny
        i0, j0 = fi.min(), fj.min()
        wj = int(fj.max() - j0 + 1)
        local = (fi - i0) * wj + (fj - j0)
        size = int(local.max()) + 1
        present = np.bincount(local, minlength=size) > 0
        lut = np.cumsum(present) - 1
        cells = np.flatnonzero(present)
        active = (cells // wj + i0) * ny + (cells % wj + j0)
        cols = lut[local]
        vals = phi[valid]
        indptr = np.concatenate([[0], np.cumsum(valid.sum(1))])
        n = X.shape[0]
        if self.bias:
            # bias column last: insert one entry per row
            nper = valid.sum(1)
            cols_b = np.insert(cols, indptr[1:], active.size)
            vals_b = np.insert(vals, indptr[1:], 1.0)
            indptr = np.concatenate([[0], np.cumsum(nper + 1)])
            cols, vals = cols_b, vals_b
            active = np.append(active, g.n_hinges)
        F = sp.csr_matrix((vals, cols, indptr), shape=(n, active.size))
        F2 = sp.csr_matrix((vals * vals, cols, indptr), shape=(n, active.size))
        return active, F, F2

    def _update_diag(self, X: np.ndarray, y: np.ndarray, p: dict, sequential: bool
                     ) -> FitInfo:
        # restrict to the weights this batch touches
        active, Fa, Fa2 = self._local_design(X)
        FaT, Fa2T = Fa.T, Fa2.T
        m0 = self.mean_[active]
        p0 = self._prec[active]
        b = p0 * m0 + FaT @ (y - 0.5)
        # xi from the prior predictive
        xi = np.sqrt((Fa @ m0) ** 2 + Fa2 @ (1.0 / p0))
        m = m0.copy()
        converged, change, it = False, np.inf, 0
        for it in range(1, p["n_iter"] + 1):
            # E-step at the current xi: exact mean-field mean P^-1 b and precisions diag(P)
            lam2, diag, matvec = jj_system(p0, Fa, FaT, Fa2T, xi)
            m, _, _ = _pcg(matvec, b, diag, m, rtol=_PCG_RTOL if sequential else 1e-10,
                           maxiter=200 if sequential else 2000)
            # M-step
            xi_new = np.sqrt((Fa @ m) ** 2 + Fa2 @ (1.0 / diag))
            change = float(np.max(np.abs(xi_new - xi) / (1.0 + xi_new))) if xi.size else 0.0
            xi = xi_new
            if change <= p["tol"]:
                converged = True
                break
        if sequential and p["max_precision"] is not None:
            diag = np.minimum(diag, np.maximum(p["max_precision"], p0))
        self.mean_[active] = m
        self._prec[active] = diag
        return FitInfo(it, converged, change, X.shape[0], int(active.size))

    def _update_full(self, F: sp.csr_matrix, y: np.ndarray, p: dict) -> FitInfo:
        Fd = F.toarray()
        P0 = self._full_prec
        b = P0 @ self.mean_ + Fd.T @ (y - 0.5)
        S0 = self._cov
        xi = np.sqrt((Fd @ self.mean_) ** 2 + np.einsum("ij,jk,ik->i", Fd, S0, Fd))
        converged, change, it = False, np.inf, 0

        def estep(xi):
            P = P0 + 2.0 * (Fd.T * jj_lambda(xi)) @ Fd
            L = np.linalg.cholesky(P)
            mu = np.linalg.solve(L.T, np.linalg.solve(L, b))
            Linv_F = np.linalg.solve(L, Fd.T)  # L^-1 phi_n as columns
            return P, L, mu, Linv_F

        for it in range(1, p["n_iter"] + 1):
            P, L, mu, LF = estep(xi)
            xi_new = np.sqrt((Fd @ mu) ** 2 + (LF ** 2).sum(0))
            change = float(np.max(np.abs(xi_new - xi) / (1.0 + xi_new)))
            xi = xi_new
            if change <= p["tol"]:
                converged = True
                break
        P, L, mu, _ = estep(xi)
        Linv = np.linalg.solve(L, np.eye(L.shape[0]))
        self._full_prec = P
        self._cov = Linv.T @ Linv
        self.mean_ = mu
        self._prec = np.diag(P).copy()
        return FitInfo(it, converged, change, Fd.shape[0], Fd.shape[1])

    def fit_scans(self, scans, *, free_density: float | None = None, margin: float | None = None,
                  random_state=None, callback=None) -> BayesianHilbertMap:
        """Sequentially map a scan sequence: sample each scan's labelled points, ``partial_fit``.

        ``callback(i, scan)`` (optional) is called after each scan, e.g. for a progress bar.
        """
        from .._validation import check_random_state
        from ..data.sampling import DEFAULT_FREE_DENSITY, DEFAULT_MARGIN, scan_to_points

        rng = check_random_state(self.random_state if random_state is None else random_state)
        fd = DEFAULT_FREE_DENSITY if free_density is None else free_density
        mg = DEFAULT_MARGIN if margin is None else margin
        for i, s in enumerate(scans):
            pts = scan_to_points(s, free_density=fd, margin=mg, scan_index=i, random_state=rng)
            self.partial_fit(pts.X, pts.y)
            if callback is not None:
                callback(i, s)
        return self

    # ------------------------------------------------------------------ prediction
    def predict_logit(self, X, *, batch_size: int = 65536) -> tuple[np.ndarray, np.ndarray]:
        """Mean and variance of the occupancy logit at ``X`` (each of shape ``(n,)``)."""
        self._check_fitted()
        X = check_points("X", X)
        n = X.shape[0]
        mean = np.empty(n)
        var = np.empty(n)
        nh = self.grid_.n_hinges
        if self._cov is not None:
            for s in range(0, n, batch_size):
                F = self._design(X[s:s + batch_size]).toarray()
                mean[s:s + batch_size] = F @ self.mean_
                var[s:s + batch_size] = np.einsum("ij,jk,ik->i", F, self._cov, F)
            return mean, var
        w = self.mean_[:nh]
        v = 1.0 / self._prec[:nh]
        for s in range(0, n, batch_size):
            xs = X[s:s + batch_size]
            mu = np.zeros(xs.shape[0])
            va = np.zeros(xs.shape[0])
            for flat, phi, _ in self.grid_.iter_offsets(xs):
                mu += phi * w[flat]
                va += phi * phi * v[flat]
            mean[s:s + batch_size] = mu
            var[s:s + batch_size] = va
        if self.bias:
            mean += self.mean_[-1]
            var += 1.0 / self._prec[-1]
        return mean, var

    def predict_proba(self, X) -> np.ndarray:
        """``(n, 2)`` array ``[P(free), P(occupied)]`` by the probit-moderated predictive."""
        return proba_columns(probit_probability(*self.predict_logit(X)))

    def predict(self, X) -> np.ndarray:
        """Occupied (1) where ``P(occupied) > 0.5``, else 0."""
        return (self.predict_proba(X)[:, 1] > 0.5).astype(np.int8)

    def predict_std(self, X) -> tuple[np.ndarray, np.ndarray]:
        """Occupancy probability and its standard deviation under ``q(w)`` at ``X``."""
        from .predictive import probability_mean_std

        return probability_mean_std(*self.predict_logit(X))

    # ------------------------------------------------------------------ export & files
    def to_kernel_map(self) -> KernelMap:
        """The fitted map as a :class:`KernelMap` (hinges with data only; same predictions)."""
        self._check_fitted()
        nh = self.grid_.n_hinges
        var = self.var_
        touched = (self.mean_[:nh] != 0) | (var[:nh] < self.prior_var * (1 - 1e-12))
        bm, bv = (self.mean_[-1], var[-1]) if self.bias else (0.0, 0.0)
        return KernelMap(self.grid_.hinges()[touched], np.full(int(touched.sum()), self.grid_.gamma),
                         self.mean_[:nh][touched], var[:nh][touched], bm, bv, self.grid_.cutoff)

    def save(self, path: str | Path) -> Path:
        """Write a versioned npz file atomically (loads without pickle)."""
        self._check_fitted()
        g = self.grid_
        meta = {"params": {k: v for k, v in self.get_params().items() if k != "random_state"},
                "grid": {"origin": [float(o) for o in g.origin], "spacing": float(g.spacing),
                         "shape": [int(n) for n in g.shape],
                         "gamma": g.gamma, "cutoff": g.cutoff},
                "n_scans": int(getattr(self, "n_scans_", 0))}
        if meta["params"]["area"] is not None:
            meta["params"]["area"] = [float(a) for a in meta["params"]["area"]]
        arrays = {"mean": self.mean_, "prec": self._prec}
        if self._cov is not None:
            arrays["full_prec"] = self._full_prec
            arrays["cov"] = self._cov
        return save_npz(path, kind=_KIND, version=_VERSION, meta=meta, arrays=arrays)

    @classmethod
    def load(cls, path: str | Path) -> BayesianHilbertMap:
        """Read a file written by :meth:`save`."""
        meta, arr = load_npz(path, kind=_KIND, versions=(_VERSION,))
        try:
            model = cls(**meta["params"])
            g = meta["grid"]
            model.grid_ = HingeGrid(tuple(g["origin"]), g["spacing"], tuple(g["shape"]),
                                    g["gamma"], g["cutoff"])
            model.mean_ = np.asarray(arr["mean"], dtype=np.float64)
            model._prec = np.asarray(arr["prec"], dtype=np.float64)
            if "full_prec" in arr:
                model._full_prec = np.asarray(arr["full_prec"], dtype=np.float64)
                model._cov = np.asarray(arr["cov"], dtype=np.float64)
            else:
                model._full_prec = model._cov = None
            model.n_scans_ = int(meta.get("n_scans", 0))
            expected = model.grid_.n_hinges + int(bool(model.bias))
        except (KeyError, TypeError, ValueError, AttributeError, IndexError,
                OverflowError) as exc:  # ValidationError is a ValueError
            raise FileFormatError(f"{path}: bhm file is missing or has a bad entry {exc}") from None
        if model.mean_.shape != (expected,) or model._prec.shape != (expected,):
            raise FileFormatError(f"{path}: bhm weights have the wrong shape for its grid")
        if model._full_prec is not None and (model._full_prec.shape != (expected, expected)
                                             or model._cov.shape != (expected, expected)):
            raise FileFormatError(f"{path}: bhm full precision / covariance have the wrong shape "
                                  "for its grid")
        return model
