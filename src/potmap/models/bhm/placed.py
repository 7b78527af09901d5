"""Placed kernels: free-form RBF basis functions of a BHM beside its lattices.

A :class:`~potmap.models.bhm.BayesianHilbertMap` predicts with the kernels of its regular
lattices. :meth:`~potmap.models.bhm.BayesianHilbertMap.add_kernels` gives it more: kernels at
any position with any width, each with its own Gaussian prior ``N(mean, var)``. They are
ordinary weights of the model from then on: the sequential Jaakkola-Jordan update moves them
together with the lattice weights (one design, one compiled EM), and predictions, kernel
maps and files include them. RePOT (:mod:`potmap.transport.repot_online`) places the kernels
that parameter transport moved from a source map, so that the target map starts from the
transported geometry and its data correct it.

Kernels are held one per cell of a square grid of side ``cell``: the kernels of one call that
fall into one cell are fused into one (their mean hinge and gamma, the precision-weighted mean
weight and the *average* precision, :mod:`potmap.transport.aggregate`'s rule for copies of one
source posterior), and a cell that already holds a kernel keeps it (its weight may have seen
data since; a later copy of the same source kernel would count the source twice).

Examples
--------
>>> import numpy as np
>>> pk = PlacedKernels(cell=0.5)
>>> pk.add([[0.0, 0.0], [0.1, 0.1], [3.0, 0.0]], [8.0, 8.0, 2.0], [2.0, 4.0, -1.0],
...        [1.0, 1.0, 0.5])
2
>>> pk.add([[0.05, 0.0]], [8.0], [9.0], [1.0])  # its cell is held: not added
0
>>> len(pk), pk.mean.round(2).tolist()
(2, [3.0, -1.0])
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ..._validation import check_points, check_positive
from ...errors import ValidationError
from ...features import DEFAULT_CUTOFF, RBFIndex

__all__ = ["PlacedKernels"]

_OFF = np.int64(2 ** 31)


class PlacedKernels:
    """The placed kernels of one map (see the module docstring).

    Parameters
    ----------
    cell : float
        Side of the fusion cells [m], > 0.
    cutoff : float
        Truncation radius of the kernels in lengthscales.

    Attributes
    ----------
    hinges : (k, 2); gammas, mean, prec, prior_mean, prior_prec : (k,)
        Positions, RBF precisions, posterior weight means and precisions, and the priors they
        were placed with (a batch ``fit`` starts from these).
    """

    def __init__(self, cell: float, cutoff: float = DEFAULT_CUTOFF) -> None:
        self.cell = check_positive("cell", cell)
        self.cutoff = check_positive("cutoff", cutoff)
        z = np.zeros(0)
        self.hinges = np.zeros((0, 2))
        self.gammas, self.mean, self.prec = z, z.copy(), z.copy()
        self.prior_mean, self.prior_prec = z.copy(), z.copy()
        self._keys = np.zeros(0, dtype=np.int64)  # sorted cell keys of the held kernels
        self._index: RBFIndex | None = None  # built on first use after a change

    def __len__(self) -> int:
        return int(self.hinges.shape[0])

    def _cell_keys(self, H: np.ndarray) -> np.ndarray:
        ij = np.floor(H / self.cell).astype(np.int64) + _OFF
        return (ij[:, 0] << np.int64(32)) | ij[:, 1]

    def add(self, hinges, gammas, mean, var) -> int:
        """Place kernels with priors ``N(mean, var)``; returns how many cells were new."""
        H = check_points("hinges", hinges, allow_empty=True)
        n = H.shape[0]
        arrs = []
        for name, v in (("gammas", gammas), ("mean", mean), ("var", var)):
            a = np.asarray(v, dtype=np.float64).reshape(-1)
            if a.shape != (n,):
                raise ValidationError(f"{name} must hold one value per hinge ({n}), got "
                                      f"{a.shape[0]}")
            if not np.isfinite(a).all():
                raise ValidationError(f"{name} must be finite")
            arrs.append(a)
        g, m, v = arrs
        if n and ((g <= 0).any() or (v <= 0).any()):
            raise ValidationError("gammas and var must be > 0")
        if n == 0:
            return 0
        if np.abs(H).max() / self.cell >= 2 ** 30:
            raise ValidationError(f"hinges lie too far from the origin for cell={self.cell}")
        keys = self._cell_keys(H)
        ukeys, inv = np.unique(keys, return_inverse=True)
        inv = inv.reshape(-1)
        cnt = np.bincount(inv).astype(np.float64)
        w = 1.0 / v
        psum = np.bincount(inv, w)
        fused_m = np.bincount(inv, w * m) / psum
        fused_p = psum / cnt  # the average precision: copies of one source, not evidence
        fused_h = np.column_stack([np.bincount(inv, H[:, 0]), np.bincount(inv, H[:, 1])]
                                  ) / cnt[:, None]
        fused_g = np.bincount(inv, g) / cnt
        new = ~np.isin(ukeys, self._keys, assume_unique=True)
        if not new.any():
            return 0
        self.hinges = np.vstack([self.hinges, fused_h[new]])
        self.gammas = np.concatenate([self.gammas, fused_g[new]])
        self.mean = np.concatenate([self.mean, fused_m[new]])
        self.prec = np.concatenate([self.prec, fused_p[new]])
        self.prior_mean = np.concatenate([self.prior_mean, fused_m[new]])
        self.prior_prec = np.concatenate([self.prior_prec, fused_p[new]])
        self._keys = np.sort(np.concatenate([self._keys, ukeys[new]]))
        self._index = None
        return int(new.sum())

    def reset_to_prior(self) -> None:
        """Posterior back to the priors the kernels were placed with."""
        self.mean = self.prior_mean.copy()
        self.prec = self.prior_prec.copy()

    def features(self, X: np.ndarray) -> sp.csr_matrix:
        """Design ``(n, k)`` of the placed kernels at ``X`` (:func:`~potmap.features.
        rbf_features`, the kernels indexed once per set, not once per call)."""
        if self._index is None:
            self._index = RBFIndex(self.hinges, self.gammas, cutoff=self.cutoff)
        return self._index.features(X)

    def logit(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Their contribution to the logit's mean and variance at ``X``."""
        F = self.features(X)
        if F.shape[1] == 0:
            return np.zeros(X.shape[0]), np.zeros(X.shape[0])
        return F @ self.mean, (F.multiply(F)) @ (1.0 / self.prec)

    # ------------------------------------------------------------------ files
    def to_arrays(self) -> dict[str, np.ndarray]:
        return {"placed_hinges": self.hinges, "placed_gammas": self.gammas,
                "placed_mean": self.mean, "placed_prec": self.prec,
                "placed_prior_mean": self.prior_mean, "placed_prior_prec": self.prior_prec}

    @classmethod
    def from_arrays(cls, cell: float, cutoff: float, arr) -> PlacedKernels:
        pk = cls(cell, cutoff)
        pk.hinges = np.asarray(arr["placed_hinges"], dtype=np.float64).reshape(-1, 2)
        k = pk.hinges.shape[0]
        for name in ("gammas", "mean", "prec", "prior_mean", "prior_prec"):
            a = np.asarray(arr[f"placed_{name}"], dtype=np.float64).reshape(-1)
            if a.shape != (k,):
                raise ValueError(f"placed_{name} has {a.shape[0]} entries, expected {k}")
            setattr(pk, name, a)
        if k and ((pk.gammas <= 0).any() or (pk.prec <= 0).any()
                  or (pk.prior_prec <= 0).any()):
            raise ValueError("placed kernels need gammas and precisions > 0")
        pk._keys = np.unique(pk._cell_keys(pk.hinges)) if k else pk._keys
        return pk
