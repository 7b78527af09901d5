"""Transport maps: barycentric projection, out-of-sample maps, and an ``ot.da``-style class.

Given an entropic plan ``P`` between source samples ``x_i`` and target samples ``y_j``, the
*barycentric map* sends each source sample to

    T(x_i) = sum_j P_ij y_j / sum_j P_ij.

Points that are not source samples (the hinges of a kernel map) need an *out-of-sample* map;
two are offered, both defined by the displacements ``d_i = T(x_i) - x_i``:

``"ferradans"`` (the authors' choice, POT's ``out_of_sample_map='ferradans'``)
    ``h' = h + d_{i*}`` with ``i*`` the nearest source sample of ``h``: piecewise constant.
``"knn"``
    ``h' = h + sum_k w_k d_{i_k}`` over the ``k`` nearest source samples with Gaussian weights
    ``w_k ~ exp(-||h - x_{i_k}||^2 / (2 sigma^2))``, ``sigma`` = the distance to the nearest
    sample (floored at ``bandwidth_floor``): smooth, and equal to Ferradans for a hinge that
    sits on a source sample.

Examples
--------
>>> import numpy as np
>>> rng = np.random.default_rng(0)
>>> Xs = rng.normal(size=(50, 2)); Xt = Xs + [3.0, 0.0]
>>> ot_map = SinkhornTransport(reg_e=1e-3, norm="max").fit(Xs, Xt)
>>> bool(np.allclose(ot_map.transform(Xs[:3] + 0.01), Xs[:3] + 0.01 + [3.0, 0.0], atol=0.1))
True
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree

from .._base import ParamsMixin
from .._validation import check_in, check_int, check_points, check_positive
from ..errors import NotFittedError, ValidationError
from .sinkhorn import DEFAULT_MEMORY_BUDGET, SinkhornResult, sinkhorn_points

__all__ = [
    "barycentric_map",
    "nearest_displacement",
    "knn_displacement",
    "out_of_sample_map",
    "OOS_MAPS",
    "SinkhornTransport",
]

OOS_MAPS = ("ferradans", "knn")


def barycentric_map(result: SinkhornResult, Y=None) -> np.ndarray:
    """``T(x_i) = sum_j P_ij y_j / sum_j P_ij`` for the source samples of a solve (numpy).

    Examples
    --------
    >>> from potmap.transport.sinkhorn import sinkhorn_points
    >>> r = sinkhorn_points([[0.0, 0.0]], [[1.0, 1.0], [3.0, 1.0]], eps=1.0)
    >>> barycentric_map(r).round(3).tolist()
    [[2.0, 1.0]]
    """
    return result.barycentric_map(Y).detach().cpu().double().numpy()


def nearest_displacement(H, Xs, Ts, *, tree: cKDTree | None = None) -> np.ndarray:
    """Ferradans out-of-sample map: move each ``H`` by its nearest source sample's displacement.

    Parameters
    ----------
    H : (k, d) points to move; Xs : (n, d) source samples; Ts : (n, d) their images ``T(x_i)``.
    tree : optional cKDTree over ``Xs``.

    Examples
    --------
    >>> nearest_displacement([[0.1, 0.0]], [[0.0, 0.0], [5.0, 0.0]], [[1.0, 0.0], [5.0, 5.0]]).tolist()
    [[1.1, 0.0]]
    """
    H, Xs, Ts = _check_oos(H, Xs, Ts)
    if H.shape[0] == 0:
        return H.copy()
    tree = cKDTree(Xs) if tree is None else tree
    _, idx = tree.query(H, k=1)
    return H + (Ts - Xs)[idx]


def knn_displacement(H, Xs, Ts, *, k: int = 8, bandwidth: float | None = None,
                     bandwidth_floor: float = 1e-3, tree: cKDTree | None = None) -> np.ndarray:
    """Smooth out-of-sample map: Gaussian-weighted mean displacement of the ``k`` nearest samples.

    Parameters
    ----------
    H, Xs, Ts : as in :func:`nearest_displacement`.
    k : int
        Neighbours (at most the number of source samples).
    bandwidth : float, optional
        Fixed Gaussian width; default per hinge: the distance to its nearest sample, at least
        ``bandwidth_floor`` (in the units of the points).

    Examples
    --------
    >>> knn_displacement([[0.0, 0.0]], [[0.0, 0.0], [5.0, 0.0]], [[1.0, 0.0], [5.0, 5.0]], k=2).tolist()
    [[1.0, 0.0]]
    """
    H, Xs, Ts = _check_oos(H, Xs, Ts)
    k = check_int("k", k, minimum=1)
    floor = check_positive("bandwidth_floor", bandwidth_floor)
    if H.shape[0] == 0:
        return H.copy()
    k = min(k, Xs.shape[0])
    tree = cKDTree(Xs) if tree is None else tree
    dist, idx = tree.query(H, k=k)
    if k == 1:
        dist, idx = dist[:, None], idx[:, None]
    if bandwidth is None:
        sig = np.maximum(dist[:, :1], floor)
    else:
        sig = np.full((H.shape[0], 1), check_positive("bandwidth", bandwidth))
    logw = -0.5 * (dist ** 2 - dist[:, :1] ** 2) / sig ** 2
    w = np.exp(logw)
    w /= w.sum(1, keepdims=True)
    D = (Ts - Xs)[idx]  # (k_h, k, d)
    return H + np.einsum("hk,hkd->hd", w, D)


def out_of_sample_map(H, Xs, Ts, method: str = "ferradans", **kw) -> np.ndarray:
    """Dispatch to :func:`nearest_displacement` (``"ferradans"``) or :func:`knn_displacement`."""
    check_in("out_of_sample_map", method, OOS_MAPS)
    if method == "ferradans":
        return nearest_displacement(H, Xs, Ts, tree=kw.get("tree"))
    return knn_displacement(H, Xs, Ts, **kw)


def _check_oos(H, Xs, Ts):
    Xs = np.asarray(Xs, dtype=np.float64)
    d = Xs.shape[1] if Xs.ndim == 2 else 2
    H = check_points("H", H, dim=d)
    Xs = check_points("Xs", Xs, dim=d, allow_empty=False)
    Ts = check_points("Ts", Ts, dim=d)
    if Ts.shape != Xs.shape:
        raise ValidationError(f"Ts must have the shape of Xs {Xs.shape}, got {Ts.shape}")
    return H, Xs, Ts


class SinkhornTransport(ParamsMixin):
    """Entropic OT domain adaptation in the style of POT's ``ot.da.SinkhornTransport``.

    Parameters
    ----------
    reg_e : float, default 1e-1
        Entropic regularisation ``eps`` (> 0), in normalised cost units. ``reg`` is an alias.
    max_iter : int, default 1000
    tol : float, default 1e-8
        L1 marginal error to reach (see :mod:`potmap.transport.sinkhorn`).
    norm : None, "max", "mean" or float, default None
        Cost normalisation (POT's ``norm``).
    out_of_sample_map : {"ferradans", "knn"}, default "ferradans"
    k : int, default 8
        Neighbours of the ``"knn"`` map.
    eps_scaling : bool, default True
    dtype : torch.float32 or torch.float64, default float64
    memory_budget : int
        Bytes for the dense cost; larger problems are solved online.
    warn : bool
        Emit ConvergenceWarning on non-convergence.

    Attributes
    ----------
    coupling_ : (ns, nt) ndarray, the plan (computed on first access)
    cost_ : (ns, nt) ndarray, the normalised cost matrix (POT's ``cost_``)
    transport_cost_ : float, ``<C, P>`` in normalised units
    log_ : dict with ``n_iter``, ``marginal_error``, ``converged``, ``f``, ``g``, ``cost_scale``
    xs_, xt_ : the fitted samples
    result_ : SinkhornResult

    Examples
    --------
    >>> import numpy as np
    >>> Xs = np.array([[0.0, 0.0], [1.0, 0.0]]); Xt = Xs + [0.0, 1.0]
    >>> st = SinkhornTransport(reg_e=1e-3, norm="max").fit(Xs, Xt)
    >>> st.transform(Xs).round(3).tolist()
    [[0.0, 1.0], [1.0, 1.0]]
    >>> st.log_["converged"]
    True
    """

    def __init__(self, reg_e: float = 1e-1, *, max_iter: int = 1000, tol: float = 1e-8,
                 norm=None, out_of_sample_map: str = "ferradans", k: int = 8,
                 eps_scaling: bool = True, dtype=torch.float64,
                 memory_budget: int = DEFAULT_MEMORY_BUDGET, warn: bool = True,
                 reg: float | None = None) -> None:
        self.reg_e = reg_e if reg is None else reg
        self.max_iter = max_iter
        self.tol = tol
        self.norm = norm
        self.out_of_sample_map = out_of_sample_map
        self.k = k
        self.eps_scaling = eps_scaling
        self.dtype = dtype
        self.memory_budget = memory_budget
        self.warn = warn

    @classmethod
    def _param_names(cls) -> tuple[str, ...]:
        # ``reg`` is only another spelling of ``reg_e`` (POT's name), not a parameter of its own
        return tuple(n for n in super()._param_names() if n != "reg")

    def fit(self, Xs, Xt, a=None, b=None) -> SinkhornTransport:
        """Solve the entropic OT problem between ``Xs`` (weights ``a``) and ``Xt`` (``b``)."""
        check_in("out_of_sample_map", self.out_of_sample_map, OOS_MAPS)
        Xs = check_points("Xs", Xs, dim=np.asarray(Xs).shape[-1] if np.ndim(Xs) == 2 else 2,
                          allow_empty=False)
        Xt = check_points("Xt", Xt, dim=Xs.shape[1], allow_empty=False)
        res = sinkhorn_points(Xs, Xt, a, b, eps=self.reg_e, cost_norm=self.norm,
                              max_iter=self.max_iter, tol=self.tol, eps_scaling=self.eps_scaling,
                              dtype=self.dtype, memory_budget=self.memory_budget, warn=self.warn)
        self.xs_, self.xt_ = Xs, Xt
        self.result_ = res
        self.transport_cost_ = float(res.cost[0])
        self.log_ = {"n_iter": res.n_iter, "marginal_error": float(res.marginal_error[0]),
                     "converged": bool(res.converged[0]),
                     "f": res.f[0].double().numpy(), "g": res.g[0].double().numpy(),
                     "cost_scale": float(res.cost_scale[0]), "eps": res.eps}
        self._coupling = None
        self._bary = None
        self._tree = None
        return self

    def _check(self) -> None:
        if not hasattr(self, "result_"):
            raise NotFittedError("this SinkhornTransport is not fitted yet; call fit(Xs, Xt) first")

    @property
    def coupling_(self) -> np.ndarray:
        self._check()
        if self._coupling is None:
            self._coupling = self.result_.plan().double().numpy()
        return self._coupling

    @property
    def cost_(self) -> np.ndarray:
        self._check()
        return self.result_.cost_matrix().double().numpy()

    def barycentric_(self) -> np.ndarray:
        """Images ``T(x_i)`` of the fitted source samples."""
        self._check()
        if self._bary is None:
            self._bary = barycentric_map(self.result_)
        return self._bary

    def transform(self, Xs=None) -> np.ndarray:
        """Map points: the fitted samples by the barycentric map, others out of sample."""
        self._check()
        if Xs is None:
            return self.barycentric_()
        X = check_points("Xs", Xs, dim=self.xs_.shape[1])
        T = self.barycentric_()
        if X.shape == self.xs_.shape and np.array_equal(X, self.xs_):
            return T.copy()
        if self._tree is None:
            self._tree = cKDTree(self.xs_)
        if self.out_of_sample_map == "ferradans":
            return nearest_displacement(X, self.xs_, T, tree=self._tree)
        return knn_displacement(X, self.xs_, T, k=self.k, tree=self._tree)

    def fit_transform(self, Xs, Xt, a=None, b=None) -> np.ndarray:
        return self.fit(Xs, Xt, a, b).transform()
