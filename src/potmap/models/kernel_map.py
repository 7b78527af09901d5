"""Kernel maps: the common currency of BHM, ABHM and parameter transport.

A kernel map is a set of RBF kernels ``(hinge h_m, precision gamma_m)`` with a Gaussian
(diagonal) distribution over their weights ``w_m ~ N(mean_m, var_m)``, plus an optional bias
weight. The occupancy logit at ``x`` is ``a(x) = bias + sum_m phi_m(x) w_m`` with mean and
variance

    E[a] = bias_mean + sum_m phi_m(x) mean_m,   Var[a] = bias_var + sum_m phi_m(x)^2 var_m,

and ``P(occupied | x) = sigmoid(E[a] / sqrt(1 + pi Var[a] / 8))`` (probit approximation).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from .._validation import check_points
from ..data.kernels import KernelParams, check_kernel_arrays
from ..errors import ValidationError
from ..features import DEFAULT_CUTOFF, rbf_features
from ..io.kernelfile import load_kernel_params, save_kernel_params
from .predictive import ProbitPredictions

__all__ = ["KernelMap"]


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
        Truncation radius in lengthscales.

    Examples
    --------
    >>> km = KernelMap([[0.0, 0.0]], [1.0], [5.0], [0.1])
    >>> float(km.predict_proba([[0.0, 0.0]])[0, 1]) > 0.99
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

    def __post_init__(self) -> None:
        (self.hinges, self.gammas, self.weight_mean, self.weight_var, self.bias_mean,
         self.bias_var, self.extra) = check_kernel_arrays(
            self.hinges, self.gammas, self.weight_mean, self.weight_var, self.bias_mean,
            self.bias_var, self.extra)
        self._tree: cKDTree | None = None

    def __len__(self) -> int:
        return int(self.hinges.shape[0])

    @property
    def n_kernels(self) -> int:
        return len(self)

    def _get_tree(self) -> cKDTree:
        if self._tree is None:
            self._tree = cKDTree(self.hinges)
        return self._tree

    def predict_logit(self, X, *, batch_size: int = 200_000) -> tuple[np.ndarray, np.ndarray]:
        """Mean and variance of the occupancy logit at ``X`` (n, 2)."""
        X = check_points("X", X)
        mean = np.full(X.shape[0], self.bias_mean)
        var = np.full(X.shape[0], self.bias_var)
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

    def bounds(self) -> tuple[float, float, float, float]:
        if len(self) == 0:
            raise ValidationError("the kernel map is empty: it has no bounds")
        lo, hi = self.hinges.min(0), self.hinges.max(0)
        return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])

    def select(self, mask) -> KernelMap:
        return KernelMap(self.hinges[mask], self.gammas[mask], self.weight_mean[mask],
                         self.weight_var[mask], self.bias_mean, self.bias_var, self.cutoff,
                         {k: v[mask] for k, v in self.extra.items()})

    @classmethod
    def concatenate(cls, parts: Sequence[KernelMap], *, bias_mean: float = 0.0,
                    bias_var: float = 0.0, cutoff: float | None = None,
                    extra_keys: Iterable[str] | None = None) -> KernelMap:
        """The kernels of ``parts``, in order, as one kernel map.

        Parameters
        ----------
        parts : sequence of KernelMap
            At least one. Each must carry every key of ``extra_keys``.
        bias_mean, bias_var : float
            The result's bias (the parts' biases are not combined).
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
                   {k: np.concatenate([p.extra[k] for p in parts]) for k in keys})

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
                   dict(params.extra))

    def to_params(self) -> KernelParams:
        """The arrays of this map as plain data (shared, not copied)."""
        return KernelParams(self.hinges, self.gammas, self.weight_mean, self.weight_var,
                            self.bias_mean, self.bias_var, self.cutoff, dict(self.extra))

    def save(self, path: str | Path) -> Path:
        """Write a versioned npz file atomically (no pickle; :mod:`potmap.io.kernelfile`)."""
        return save_kernel_params(path, self.to_params())

    @classmethod
    def load(cls, path: str | Path) -> KernelMap:
        """Read a file written by :meth:`save`."""
        return cls.from_params(load_kernel_params(path))
