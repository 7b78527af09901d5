"""Sparse RBF features whose hinges and widths move (the ABHM feature module).

The feature of kernel ``m`` at ``x`` is the one of :mod:`potmap.features`,
``phi_m(x) = exp(-gamma_m ||x - h_m||^2)``, truncated to zero where
``gamma_m ||x - h_m||^2 > cutoff^2 / 2`` (beyond ``cutoff`` lengthscales). During training the
hinges ``h`` and precisions ``gamma`` are (samples of) variational parameters, so the features
must be differentiable with respect to both, and they must stay sparse.

Sparsity comes from a :class:`NeighbourList`: the (point, kernel) pairs whose distance is below a
per-kernel search radius ``cutoff * lengthscale_m * (1 + slack) + margin``, found with a KD-tree
over the (fixed) data points, stored by point (CSR order). The list is rebuilt when a hinge has
drifted by more than ``margin`` or a kernel has widened past its search radius
(:meth:`NeighbourList.needs_refresh`). Features are then computed for the listed pairs only, by
gathers (``index_select`` of hinges and gammas by kernel) and one ``index_add`` per logit moment, so their cost
is ``O(S * pairs)`` and never ``O(S * N * M)``; autograd differentiates through the gathers.

:func:`dense_logit_moments` computes the same quantities with a dense ``(S, N, M)`` design (no
truncation), as the authors' code does; it exists for benchmarks and tests only.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree

from ...errors import ValidationError

__all__ = ["NeighbourList", "sparse_logit_moments", "dense_logit_moments"]


class NeighbourList:
    """(point, kernel) pairs within a per-kernel search radius, refreshed as kernels move.

    Parameters
    ----------
    X : (n, 2) float64 array
        The data points (they never move; the KD-tree is built over them once).
    cutoff : float
        Truncation radius in lengthscales.
    margin : float
        Extra search radius in metres: a hinge may drift this far before a rebuild.
    slack : float, default 0.25
        Relative extra radius: a kernel may widen by this fraction before a rebuild.

    Attributes
    ----------
    rows, cols : (P,) int64 arrays
        Point and kernel index of every pair, sorted by point.
    indptr : (n + 1,) int64 array
        Pairs of point ``i`` are ``rows[indptr[i]:indptr[i + 1]]``.
    n_builds : int
        How often the list was (re)built.

    Examples
    --------
    >>> import numpy as np
    >>> nl = NeighbourList(np.array([[0.0, 0.0], [5.0, 0.0]]), cutoff=3.5, margin=0.1)
    >>> nl.build(np.array([[0.0, 0.0]]), np.array([0.5]))
    >>> nl.rows.tolist(), nl.cols.tolist()
    ([0], [0])
    """

    def __init__(self, X: np.ndarray, *, cutoff: float, margin: float, slack: float = 0.25
                 ) -> None:
        self.X = np.ascontiguousarray(X, dtype=np.float64)
        self.cutoff = float(cutoff)
        self.margin = float(margin)
        self.slack = float(slack)
        self._tree = cKDTree(self.X)
        self.n_builds = 0

    @property
    def n_points(self) -> int:
        return int(self.X.shape[0])

    @property
    def n_pairs(self) -> int:
        return int(self.rows.shape[0])

    def build(self, hinges: np.ndarray, lengthscales: np.ndarray) -> None:
        """(Re)build the pairs for kernels at ``hinges`` (M, 2) with ``lengthscales`` (M,)."""
        hinges = np.asarray(hinges, dtype=np.float64)
        ls = np.asarray(lengthscales, dtype=np.float64)
        if not (np.isfinite(hinges).all() and np.isfinite(ls).all()):
            raise ValidationError(
                "hinges or lengthscales became non-finite during fitting; lower objective.lr")
        radius = self.cutoff * ls * (1.0 + self.slack) + self.margin
        lists = self._tree.query_ball_point(hinges, r=radius, return_sorted=False)
        counts = np.fromiter((len(a) for a in lists), dtype=np.int64, count=len(lists))
        total = int(counts.sum())
        rows = np.fromiter((i for a in lists for i in a), dtype=np.int64, count=total)
        cols = np.repeat(np.arange(len(lists), dtype=np.int64), counts)
        order = np.argsort(rows, kind="stable")
        self.rows, self.cols = rows[order], cols[order]
        self.indptr = np.zeros(self.n_points + 1, dtype=np.int64)
        np.cumsum(np.bincount(self.rows, minlength=self.n_points), out=self.indptr[1:])
        self._built_hinges = hinges.copy()
        self._built_reach = radius  # search radius per kernel
        self.kernel_counts = counts
        self.n_builds += 1

    def needs_refresh(self, hinges: np.ndarray, lengthscales: np.ndarray) -> bool:
        """True when some kernel's truncation disc may leave its searched disc.

        That is when ``drift_m + cutoff * lengthscale_m > search radius_m`` for any ``m``,
        with ``drift_m`` the distance the hinge moved since the last build.
        """
        drift = np.sqrt(((np.asarray(hinges) - self._built_hinges) ** 2).sum(1))
        need = drift + self.cutoff * np.asarray(lengthscales)
        return bool((need > self._built_reach).any())

    def batch(self, idx: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """Pairs of the points ``idx`` as ``(local_rows, cols)``; ``idx=None`` means all points.

        ``local_rows[p]`` indexes into ``idx`` (position in the batch).
        """
        if idx is None:
            return self.rows, self.cols
        idx = np.asarray(idx, dtype=np.int64)
        start = self.indptr[idx]
        counts = self.indptr[idx + 1] - start
        total = int(counts.sum())
        local = np.repeat(np.arange(idx.size, dtype=np.int64), counts)
        # positions start[i] + 0..counts[i]-1, vectorised
        offs = np.arange(total, dtype=np.int64) - np.repeat(np.cumsum(counts) - counts, counts)
        pos = np.repeat(start, counts) + offs
        return local, self.cols[pos]


def sparse_logit_moments(Xr: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor,
                         hinges: torch.Tensor, gammas: torch.Tensor, w_mean: torch.Tensor,
                         w_var: torch.Tensor, cutoff: float, n_rows: int
                         ) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and variance (over ``q(w)``) of the kernel part of the logit, from listed pairs.

    Parameters
    ----------
    Xr : (P, 2) tensor, the point of every pair (``X[rows]``, gathered once per list).
    rows, cols : (P,) int64 tensors, pairs (batch row, kernel).
    hinges : (S, M, 2) tensor, hinge samples; gammas : (S, M) tensor, precision samples.
    w_mean, w_var : (M,) tensors, mean and variance of the kernel weights.
    cutoff : float, truncation radius in lengthscales.
    n_rows : int, the batch size ``B``.

    Returns
    -------
    mean, var : (S, B) tensors, ``sum_m phi_m w_mean_m`` and ``sum_m phi_m^2 w_var_m``.

    Examples
    --------
    >>> import torch
    >>> Xr = torch.zeros(1, 2); r = torch.tensor([0]); c = torch.tensor([0])
    >>> m, v = sparse_logit_moments(Xr, r, c, torch.zeros(1, 1, 2), torch.ones(1, 1),
    ...                             torch.tensor([2.0]), torch.tensor([0.5]), 3.5, 1)
    >>> float(m), float(v)
    (2.0, 0.5)
    """
    # per-coordinate index_select on (S, M) tensors: much faster than gathering (S, M, 2)
    # rows, and its backward is an index_add
    dx = Xr[:, 0] - hinges[..., 0].contiguous().index_select(1, cols)   # (S, P)
    dy = Xr[:, 1] - hinges[..., 1].contiguous().index_select(1, cols)
    z = gammas.index_select(1, cols) * (dx * dx + dy * dy)             # (S, P)
    phi = torch.where(z <= 0.5 * cutoff * cutoff, torch.exp(-z),
                      torch.zeros((), dtype=z.dtype, device=z.device))
    S = hinges.shape[0]
    mean = torch.zeros(S, n_rows, dtype=phi.dtype, device=phi.device).index_add_(
        1, rows, phi * w_mean.index_select(0, cols))
    var = torch.zeros(S, n_rows, dtype=phi.dtype, device=phi.device).index_add_(
        1, rows, phi * phi * w_var.index_select(0, cols))
    return mean, var


def dense_logit_moments(X: torch.Tensor, hinges: torch.Tensor, gammas: torch.Tensor,
                        w_mean: torch.Tensor, w_var: torch.Tensor
                        ) -> tuple[torch.Tensor, torch.Tensor]:
    """The same moments from a dense ``(S, B, M)`` design without truncation (reference).

    Costs ``O(S B M)`` time and memory: for benchmarks and tests on small problems only.
    """
    d2 = ((X.unsqueeze(0).unsqueeze(2) - hinges.unsqueeze(1)) ** 2).sum(-1)  # (S, B, M)
    phi = torch.exp(-gammas.unsqueeze(1) * d2)
    return phi @ w_mean, (phi * phi) @ w_var
