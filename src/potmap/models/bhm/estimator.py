"""Bayesian Hilbert Maps: Bayesian logistic regression on sparse RBF features.

Model
-----
``y_n ~ Bernoulli(sigmoid(phi(x_n) . w))`` with ``phi`` the truncated squared-exponential
features of a regular hinge lattice (:class:`potmap.features.HingeGrid`), by default a second,
coarse lattice of wide kernels under it and a bias feature, and a Gaussian prior
``w ~ N(0, prior_var I)``. The fine kernels draw walls; the coarse ones and the bias carry the
free space between and beyond them, which a single narrow lattice leaves at the prior 0.5.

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
initialised from the prior predictive. Only hinges that the scan touches are updated. The
precision a scan adds is divided by ``precision_discount``, because the diagonal of the
mean-field precision overstates the marginal precision of the correlated weights.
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

from ..._base import ParamsMixin
from ..._validation import check_in, check_int, check_labels, check_points, check_positive
from ...errors import ConvergenceWarning, NotFittedError, ValidationError
from ...features import (
    BIAS_REACH,
    DEFAULT_CUTOFF,
    HingeGrid,
    area_taper,
    extent_of,
    join_extents,
    lengthscale_to_gamma,
)
from ..jj import jj_lambda
from ..kernel_map import KernelMap
from ..predictive import ProbitPredictions
from . import _compiled
from .files import load_bhm, save_bhm
from .full import update_full
from .placed import PlacedKernels
from .to_kernel_map import kernel_map_of

__all__ = ["BayesianHilbertMap", "jj_lambda", "FitInfo", "SINGLE_SCALE", "COARSE_FACTOR",
           "compile_kernels"]

log = logging.getLogger(__name__)

_MAX_FULL = 6000
#: ``coarse_spacing="auto"`` is this many fine hinge spacings (2 m at the default 0.25 m)
COARSE_FACTOR = 8.0
#: the single-lattice model of Senanayake and Ramos (2017): no bias, no coarse lattice, no
#: precision discount (the defaults of earlier releases; ``BayesianHilbertMap(**SINGLE_SCALE)``)
SINGLE_SCALE = {"bias": False, "coarse_spacing": None, "prior_var": 10.0,
                "precision_discount": 1.0}
_PCG_RTOL = 1e-5  # relative residual of the CG solve in partial_fit (fit uses 1e-10)


def compile_kernels() -> None:
    """Compile BHM's numba kernels now (or load them from numba's on-disk cache), so that the
    first ``fit`` or ``partial_fit`` is not slowed by it, e.g. before timing.

    Examples
    --------
    >>> compile_kernels()
    """
    _compiled.warm_up()


@dataclass(frozen=True)
class FitInfo:
    """Convergence report of the last ``fit`` or ``partial_fit`` call."""

    n_iter: int
    converged: bool
    max_change: float
    n_points: int
    n_active: int


class BayesianHilbertMap(ProbitPredictions, ParamsMixin):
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
    prior_var : float, default 30.0
        Prior variance of every weight (prior mean 0).
    covariance : {"diag", "full"}, default "diag"
        Mean-field (sparse, any size) or full covariance (dense, at most 6000 weights).
    bias : bool, default True
        Add a bias feature: the map's learned background logit ("this building is mostly
        free"). It acts only where the data are: over the extent of the points the map has
        absorbed (``extent_``), fading beyond it within ``bias_reach`` (:func:`~potmap.
        features.area_taper`), so far from the data the map returns to its prior (P 0.5,
        a wide spread). Without it and without a coarse lattice, unseen space inside the
        area predicts exactly 0.5 too.
    bias_reach : float, default :data:`~potmap.features.BIAS_REACH` (3 m)
        The Gaussian fall-off of the bias beyond the data's extent [m]; ``inf`` makes the bias a
        global constant (it then claims the background everywhere, 500 m from any beam too).
    n_iter : int, default 50
        Maximum EM iterations of a batch ``fit`` (it stops at ``tol``; with the coarse lattice
        and the bias, a small map can need twice the single lattice's iterations, 22 against 11
        in the example below).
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
    coarse_spacing : "auto", float or None, default "auto"
        Spacing of a second, coarse hinge lattice under the fine one, whose wide kernels carry
        the occupancy of the space between and beyond the fine kernels (free space seen by few
        beams, sparse scans). ``"auto"`` is ``8 * hinge_spacing``; None gives the single fine
        lattice. Its weights follow the fine ones in ``mean_`` (before the bias).
    coarse_lengthscale : float, optional
        Lengthscale of the coarse kernels; default ``0.5 * coarse_spacing``.
    coarse_prior_var : float, optional
        Prior variance of the coarse weights; default ``prior_var``.
    precision_discount : float, default 2.0
        ``partial_fit`` divides the precision each scan adds by this factor (>= 1; 1 keeps the
        mean-field precision). The diagonal of the mean-field precision overstates the marginal
        precision of correlated weights, so without a discount each new scan moves the weights
        too little and the map stays under-confident; the default was measured on the dev logs
        (``docs/defaults.md``). Batch ``fit`` is not affected.
    random_state : None or int
        Unused by the deterministic VI; kept for a uniform API.

    Attributes
    ----------
    grid_ : HingeGrid
    mean_ : (n_weights,) posterior means (bias last when ``bias=True``)
    var_ : (n_weights,) posterior marginal variances
    fit_info_ : FitInfo
    n_scans_ : int, number of ``partial_fit`` calls so far
    extent_ : (xmin, ymin, xmax, ymax) of the points absorbed (None before any), where the
        bias acts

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
                 gamma: float | None = None, prior_var: float = 30.0, covariance: str = "diag",
                 bias: bool = True, n_iter: int = 50, scan_n_iter: int = 3, tol: float = 1e-2,
                 max_precision: float | None = None, area=None, cutoff: float = DEFAULT_CUTOFF,
                 coarse_spacing: float | str | None = "auto",
                 coarse_lengthscale: float | None = None, coarse_prior_var: float | None = None,
                 precision_discount: float = 2.0, bias_reach: float = BIAS_REACH,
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
        self.coarse_spacing = coarse_spacing
        self.coarse_lengthscale = coarse_lengthscale
        self.coarse_prior_var = coarse_prior_var
        self.precision_discount = precision_discount
        self.bias_reach = bias_reach
        self.random_state = random_state

    # ------------------------------------------------------------------ params


    def checked_params(self) -> dict:
        """Every parameter checked (a ValidationError names a bad one), resolved for a fit."""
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
            bias_reach=check_positive("bias_reach", self.bias_reach, allow_inf=True),
            discount=self._validated_discount(),
            coarse=self._validated_coarse(spacing, gamma, cutoff),
        )

    def _validated_discount(self) -> float:
        d = check_positive("precision_discount", self.precision_discount)
        if d < 1.0:
            raise ValidationError(
                f"precision_discount must be >= 1 (1 keeps the mean-field precision), got {d!r}")
        return float(d)

    def _validated_coarse(self, spacing: float, gamma: float, cutoff: float):
        """``(spacing, gamma, prior_var)`` of the coarse lattice, or None without one."""
        if self.coarse_spacing is None:
            for name in ("coarse_lengthscale", "coarse_prior_var"):
                if getattr(self, name) is not None:
                    raise ValidationError(f"{name}={getattr(self, name)!r} needs coarse_spacing")
            return None
        if isinstance(self.coarse_spacing, str):
            if self.coarse_spacing != "auto":
                raise ValidationError(
                    f"coarse_spacing must be 'auto', a number of metres or None, got "
                    f"{self.coarse_spacing!r}")
            cs = COARSE_FACTOR * spacing
        else:
            cs = check_positive("coarse_spacing", self.coarse_spacing)
        if cs <= spacing:
            raise ValidationError(
                f"coarse_spacing={cs!r} must be larger than hinge_spacing={spacing!r} (it is the "
                "spacing of a second, coarser lattice under the fine one)")
        cls = 0.5 * cs if self.coarse_lengthscale is None else check_positive(
            "coarse_lengthscale", self.coarse_lengthscale)
        cpv = self.prior_var if self.coarse_prior_var is None else check_positive(
            "coarse_prior_var", self.coarse_prior_var)
        cg = float(lengthscale_to_gamma(cls))
        if cutoff * cls / cs > 25:
            raise ValidationError(
                f"coarse_lengthscale={cls!r} is more than 25 coarse spacings wide at cutoff "
                f"{cutoff}; allowed at most 25 (use a smaller coarse_lengthscale)")
        return cs, cg, float(cpv)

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

    @property
    def grids_(self) -> tuple[HingeGrid, ...]:
        """The hinge lattices, fine first (a second, coarse one with ``coarse_spacing``)."""
        self._check_fitted()
        return (self.grid_,) if self._coarse is None else (self.grid_, self._coarse)

    def _blocks(self) -> list[tuple[HingeGrid, int]]:
        """``(grid, first weight index)`` of every lattice."""
        out = [(self.grid_, 0)]
        if self._coarse is not None:
            out.append((self._coarse, self.grid_.n_hinges))
        return out

    @property
    def _n_lattice(self) -> int:
        return sum(g.n_hinges for g in self.grids_)

    def _init_state(self, X: np.ndarray, p: dict) -> None:
        area = self.area
        if area is None:
            pad = p["cutoff"] / np.sqrt(2 * p["gamma"])
            lo, hi = X.min(0) - pad, X.max(0) + pad
            area = (lo[0], lo[1], hi[0], hi[1])
        self.grid_ = HingeGrid.from_area(area, p["spacing"], p["gamma"], p["cutoff"])
        prior_prec = [np.full(self.grid_.n_hinges, 1.0 / p["prior_var"])]
        self._coarse = None
        if p["coarse"] is not None:
            cs, cg, cpv = p["coarse"]
            # the coarse lattice reaches as far beyond the fine one as its kernels are wide
            # (and one spacing more, as the lattice stops at the last whole spacing)
            r = p["cutoff"] / np.sqrt(2 * cg) + cs
            a = np.asarray(area, dtype=np.float64)
            self._coarse = HingeGrid.from_area((a[0] - r, a[1] - r, a[2] + r, a[3] + r), cs, cg,
                                               p["cutoff"])
            prior_prec.append(np.full(self._coarse.n_hinges, 1.0 / cpv))
        if self.bias:
            prior_prec.append(np.array([1.0 / p["prior_var"]]))
        prec = np.concatenate(prior_prec)
        m = prec.size
        if p["covariance"] == "full" and m > _MAX_FULL:
            raise ValidationError(
                f"covariance='full' allows at most {_MAX_FULL} weights, this area needs {m}; "
                "use covariance='diag', a larger hinge_spacing or a smaller area")
        self.mean_ = np.zeros(m)
        self._prec = prec
        self._cov = np.diag(1.0 / prec) if p["covariance"] == "full" else None
        self._full_prec = np.diag(prec) if p["covariance"] == "full" else None
        self.n_scans_ = 0
        self.extent_ = None

    def _grow(self, X: np.ndarray, p: dict) -> tuple[float, float, float, float]:
        """Enlarge the lattices (diagonal models only) so that they cover ``X``; returns the
        bounds ``(xmin, ymin, xmax, ymax)`` of ``X``."""
        # the batch's bounds once, from a compiled loop (numpy's X.min(0) on two columns costs
        # more than a scan's design)
        bounds = tuple(float(v) for v in
                       _compiled.bounds(np.ascontiguousarray(X, dtype=np.float64)))
        grown = [g.grown_to_cover(bounds=bounds) for g, _ in self._blocks()]
        if all(gr is None for gr in grown):
            return bounds
        if self._cov is not None:
            raise ValidationError(
                "data fall outside the area of a full-covariance map; give area= covering all data")
        prior_vars = [p["prior_var"]] + ([p["coarse"][2]] if p["coarse"] is not None else [])
        means, precs, grids = [], [], []
        for (g, start), gr, pv in zip(self._blocks(), grown, prior_vars, strict=True):
            old_m = self.mean_[start:start + g.n_hinges]
            old_p = self._prec[start:start + g.n_hinges]
            if gr is None:
                grids.append(g)
                means.append(old_m)
                precs.append(old_p)
                continue
            ng, sl = gr
            mean = np.zeros(ng.shape)
            prec = np.full(ng.shape, 1.0 / pv)
            mean[sl] = old_m.reshape(g.shape)
            prec[sl] = old_p.reshape(g.shape)
            grids.append(ng)
            means.append(mean.ravel())
            precs.append(prec.ravel())
            log.debug("hinge lattice (spacing %g) grown to %s", g.spacing, ng.shape)
        if self.bias:
            means.append(self.mean_[-1:])
            precs.append(self._prec[-1:])
        self.grid_ = grids[0]
        self._coarse = grids[1] if len(grids) > 1 else None
        self.mean_, self._prec = np.concatenate(means), np.concatenate(precs)
        return bounds

    def _design(self, X: np.ndarray) -> sp.csr_matrix:
        F = sp.hstack([g.features(X) for g in self.grids_], format="csr")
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
        p = self.checked_params()
        self._init_state(X, p)
        if getattr(self, "placed_", None) is not None:
            self.placed_.reset_to_prior()
        self.extent_ = extent_of(X)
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
        p = self.checked_params()
        if not hasattr(self, "mean_"):
            if X.shape[0] == 0:
                raise ValidationError("the first partial_fit needs at least one point (X is empty)")
            self._init_state(X, p)
        if X.shape[0] == 0:
            self.n_scans_ += 1
            return self
        self.extent_ = join_extents(self._grow(X, p), self.extent_)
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
        p = self.checked_params()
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

    def add_kernels(self, hinges, gammas, mean, var, *, cell: float | None = None) -> int:
        """Add free-form RBF kernels as basis functions, each with its own prior
        ``N(mean, var)`` (:mod:`potmap.models.bhm.placed`).

        From then on they are weights of the map like the lattice's: ``partial_fit`` updates
        them with the lattice weights, and predictions, :meth:`to_kernel_map` and files
        include them (:attr:`placed_`). Kernels are held one per cell of side ``cell``
        (default: ``hinge_spacing``): a call's kernels in one cell are fused, and a cell that
        holds a kernel keeps it. Diagonal covariance only. Returns the number of kernels
        added.

        Examples
        --------
        >>> m = BayesianHilbertMap(hinge_spacing=0.5)
        >>> m.add_kernels([[1.0, 1.0]], [2.0], [4.0], [0.5])
        1
        >>> m.fit([[0.0, 0.0], [3.0, 3.0]], [0, 0]).placed_.mean.round(1).tolist()
        [4.0]
        """
        p = self.checked_params()
        if p["covariance"] != "diag":
            raise ValidationError(f"add_kernels needs covariance='diag', got "
                                  f"{self.covariance!r}")
        pk = getattr(self, "placed_", None)
        if pk is None:
            c = p["spacing"] if cell is None else check_positive("cell", cell)
            pk = self.placed_ = PlacedKernels(c, p["cutoff"])
        elif cell is not None and float(cell) != pk.cell:
            raise ValidationError(f"cell={cell!r} differs from the cell of the kernels already "
                                  f"placed ({pk.cell}); one map has one cell")
        return pk.add(hinges, gammas, mean, var)

    def _check_Xy(self, X, y, allow_empty: bool = False):
        X = check_points("X", X, allow_empty=allow_empty)
        y = check_labels("y", y, X.shape[0])
        return X, y.astype(np.float64)

    def _update(self, X: np.ndarray, y: np.ndarray, p: dict, sequential: bool) -> FitInfo:
        if sequential:
            p = dict(p, n_iter=p["scan_n_iter"])
        if self._cov is not None:
            info = FitInfo(*update_full(self, self._design(X), y, p))
        else:
            info = self._update_diag(X, y, p, sequential)
        self.fit_info_ = info
        return info

    def _lattice_arrays(self) -> tuple:
        """The lattices as the arrays :func:`~._compiled.local_design` takes (cached)."""
        blocks = self._blocks()
        # keyed by the lattice objects themselves (held, so an id is never reused)
        key = tuple(g for g, _ in blocks) + (bool(self.bias),)
        cached = getattr(self, "_lattice_cache", None)
        if (cached is not None and len(cached[0]) == len(key)
                and all(a is b for a, b in zip(cached[0], key, strict=True))):
            return cached[1]
        arrays = _compiled.lattice_arrays(blocks, self._n_lattice, bool(self.bias))
        self._lattice_cache = (key, arrays)
        return arrays

    def _local_design(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                    np.ndarray]:
        """Features restricted to the weights ``X`` touches: ``(active, indptr, indices,
        data)``, a CSR matrix (n, active.size) with unsigned 32-bit indices.

        The columns are numbered in the order the points first reach them (``active[k]`` is
        column ``k``'s weight), the bias last.
        """
        X = np.ascontiguousarray(X, dtype=np.float64)
        arrays = self._lattice_arrays()
        st_ptr = arrays[6]
        per_point = int(st_ptr[-1]) + 1  # every stencil offset of every lattice, and the bias
        if X.shape[0] * per_point >= 2 ** 31:
            raise ValidationError(
                f"X has {X.shape[0]} points, allowed fewer than {2 ** 31 // per_point} per call "
                "at this lattice; map them in chunks with partial_fit")
        return _compiled.local_design(X, *arrays)

    def _update_diag(self, X: np.ndarray, y: np.ndarray, p: dict, sequential: bool
                     ) -> FitInfo:
        # restrict to the weights this batch touches, placed kernels included; the EM loop is
        # compiled (:func:`~._compiled.em_update`)
        active, indptr, indices, data = self._local_design(X)
        m0, p0 = self.mean_[active], self._prec[active]
        pk, cols = getattr(self, "placed_", None), None
        if pk is not None and len(pk):
            Fp = pk.features(X)
            cols = np.unique(Fp.indices)
            if cols.size:
                C = sp.hstack([sp.csr_matrix((data, indices.astype(np.int64), indptr),
                                             shape=(X.shape[0], active.size)), Fp[:, cols]],
                              format="csr")
                indptr, indices, data = (C.indptr.astype(indptr.dtype),
                                         C.indices.astype(indices.dtype), C.data)
                m0 = np.concatenate([m0, pk.mean[cols]])
                p0 = np.concatenate([p0, pk.prec[cols]])
        m, diag, it, converged, change, _ = _compiled.em_update(
            indptr, indices, data, np.ascontiguousarray(y, dtype=np.float64),
            m0, p0, int(p["n_iter"]), float(p["tol"]),
            _PCG_RTOL if sequential else 1e-10, 200 if sequential else 2000)
        if sequential and p["discount"] != 1.0:
            diag = p0 + (diag - p0) / p["discount"]
        if sequential and p["max_precision"] is not None:
            diag = np.minimum(diag, np.maximum(p["max_precision"], p0))
        na = active.size
        self.mean_[active] = m[:na]
        self._prec[active] = diag[:na]
        if cols is not None and cols.size:
            pk.mean[cols] = m[na:]
            pk.prec[cols] = diag[na:]
        return FitInfo(int(it), bool(converged), float(change), X.shape[0], int(m.size))

    def fit_scans(self, scans, *, free_density: float | None = None, margin: float | None = None,
                  free_range: float | None = None, random_state=None,
                  callback=None) -> BayesianHilbertMap:
        """Sequentially map a scan sequence: sample each scan's labelled points, ``partial_fit``
        (:func:`potmap.models.pipeline.map_scans`, whose parameters these are).

        ``free_density``, ``margin``, ``free_range``: the beam sampling; ``random_state`` seeds
        it (default the map's own); ``callback(i, scan)`` is called after each scan.
        """
        from ..pipeline import map_scans

        seq = scans if hasattr(scans, "__getitem__") else list(scans)
        progress = None if callback is None else (
            lambda done, total: callback(done - 1, seq[done - 1]))
        rs = self.random_state if random_state is None else random_state
        return map_scans(self, seq, free_density=free_density, margin=margin,
                         free_range=free_range, random_state=rs, progress=progress)

    # ------------------------------------------------------------------ prediction
    def predict_logit(self, X, *, batch_size: int = 65536) -> tuple[np.ndarray, np.ndarray]:
        """Mean and variance of the occupancy logit at ``X`` (each of shape ``(n,)``)."""
        self._check_fitted()
        X = check_points("X", X)
        n = X.shape[0]
        mean = np.empty(n)
        var = np.empty(n)
        if self._cov is not None:
            for s in range(0, n, batch_size):
                F = self._design(X[s:s + batch_size]).toarray()
                if self.bias:  # the bias column holds where the bias acts
                    F[:, -1] = self.bias_taper(X[s:s + batch_size])
                mean[s:s + batch_size] = F @ self.mean_
                var[s:s + batch_size] = np.einsum("ij,jk,ik->i", F, self._cov, F)
            var += self._exterior_var(X)
            return mean, var
        mean[:] = 0.0
        var[:] = 0.0
        for g, start in self._blocks():
            w = self.mean_[start:start + g.n_hinges]
            v = 1.0 / self._prec[start:start + g.n_hinges]
            for s in range(0, n, batch_size):
                xs = X[s:s + batch_size]
                mu = mean[s:s + batch_size]
                va = var[s:s + batch_size]
                for flat, phi, _ in g.iter_offsets(xs):
                    mu += phi * w[flat]
                    va += phi * phi * v[flat]
        if self.bias:
            t = self.bias_taper(X)
            mean += t * self.mean_[-1]
            var += t * t / self._prec[-1]
        if getattr(self, "placed_", None) is not None and len(self.placed_):
            pm, pv = self.placed_.logit(X)
            mean += pm
            var += pv
        var += self._exterior_var(X)
        return mean, var

    def bias_taper(self, X) -> np.ndarray:
        """Where the bias acts at ``X`` (``(n,)``, 1 over :attr:`extent_`, fading beyond it
        within ``bias_reach``: :func:`~potmap.features.area_taper`)."""
        self._check_fitted()
        return area_taper(X, getattr(self, "extent_", None), float(self.bias_reach))

    def _exterior_var(self, X: np.ndarray) -> np.ndarray:
        """The prior variance of the hinges beyond the stored lattices (they are windows of
        unbounded lattices whose other hinges no data reached), so that the map returns to its
        prior, not to a confident constant, away from its area."""
        out = np.zeros(X.shape[0])
        for g, _ in self._blocks():
            out += g.exterior_sq(X) / self._prior_prec(g)
        return out

    # ------------------------------------------------------------------ export & files
    def to_kernel_map(self, *, untouched: bool | str = False) -> KernelMap:
        """The fitted map as a :class:`KernelMap`.

        By default only the hinges that data touched are kept: the logit mean is the same as
        :meth:`predict_logit`'s, but its variance lacks the prior variance of the untouched
        hinges (``phi^2 prior_var``), so away from the data the kernel map is more confident
        than the BHM. ``untouched=True`` keeps every hinge of the lattice as a kernel (mean 0,
        prior variance for the untouched ones); ``untouched="lattice"`` keeps the touched ones
        as kernels and carries the others as the map's ``lattices``
        (:class:`~potmap.data.lattice.LatticePrior`, one per lattice, unbounded: the same
        predictions, a fraction of the kernels). With either, mean and variance equal
        :meth:`predict_logit`'s, beyond the lattices' area too.
        """
        self._check_fitted()
        return kernel_map_of(self, untouched)

    def _prior_prec(self, g: HingeGrid) -> float:
        if g is self.grid_ or self.coarse_prior_var is None:
            return 1.0 / float(self.prior_var)
        return 1.0 / float(self.coarse_prior_var)

    def save(self, path: str | Path) -> Path:
        """Write a versioned npz file atomically (loads without pickle)."""
        self._check_fitted()
        return save_bhm(self, path)

    @classmethod
    def load(cls, path: str | Path) -> BayesianHilbertMap:
        """Read a file written by :meth:`save` (any version this potmap knows)."""
        return load_bhm(cls, path)
