"""The probit-moderated predictive shared by every model (private helpers)."""

from __future__ import annotations

import numpy as np

__all__ = ["probit_probability", "sigmoid", "proba_columns", "probability_mean_std",
           "ProbitPredictions"]


def sigmoid(a: np.ndarray) -> np.ndarray:
    """Numerically stable logistic function."""
    a = np.asarray(a, dtype=np.float64)
    out = np.empty_like(a)
    pos = a >= 0
    out[pos] = 1.0 / (1.0 + np.exp(-a[pos]))
    e = np.exp(a[~pos])
    out[~pos] = e / (1.0 + e)
    return out


def probit_probability(mean: np.ndarray, var: np.ndarray) -> np.ndarray:
    """``E[sigmoid(a)]`` for ``a ~ N(mean, var)`` by MacKay's probit approximation.

    ``p = sigmoid(mean / sqrt(1 + pi * var / 8))``.
    """
    return sigmoid(np.asarray(mean) / np.sqrt(1.0 + np.pi * np.asarray(var) / 8.0))


def proba_columns(p: np.ndarray) -> np.ndarray:
    """``(n, 2)`` array ``[P(free), P(occupied)]`` in scikit-learn's column order."""
    p = np.asarray(p, dtype=np.float64)
    return np.column_stack([1.0 - p, p])


_GH_X, _GH_W = np.polynomial.hermite_e.hermegauss(24)
_GH_W = _GH_W / _GH_W.sum()


def probability_mean_std(mean: np.ndarray, var: np.ndarray, *, chunk: int = 65536
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Mean and standard deviation of ``sigmoid(a)``, ``a ~ N(mean, var)``.

    The mean is the probit approximation (what ``predict_proba`` returns); the standard
    deviation is computed by 24-point Gauss-Hermite quadrature.
    """
    mean = np.asarray(mean, dtype=np.float64)
    var = np.asarray(var, dtype=np.float64)
    p = probit_probability(mean, var)
    std = np.empty_like(mean)
    sd = np.sqrt(var)
    for s in range(0, mean.size, chunk):
        a = mean[s:s + chunk, None] + sd[s:s + chunk, None] * _GH_X[None, :]
        sg = sigmoid(a)
        m1 = sg @ _GH_W
        m2 = (sg * sg) @ _GH_W
        std[s:s + chunk] = np.sqrt(np.maximum(m2 - m1 * m1, 0.0))
    return p, std


class ProbitPredictions:
    """``predict_proba``, ``predict`` and ``predict_std`` from a model's ``predict_logit(X)``
    (the mean and variance of the occupancy logit), by the probit-moderated predictive."""

    def predict_proba(self, X) -> np.ndarray:
        """``(n, 2)`` array ``[P(free), P(occupied)]`` by the probit-moderated predictive."""
        return proba_columns(probit_probability(*self.predict_logit(X)))

    def predict(self, X) -> np.ndarray:
        """Occupied (1) where ``P(occupied) > 0.5``, else 0."""
        return (self.predict_proba(X)[:, 1] > 0.5).astype(np.int8)

    def predict_std(self, X) -> tuple[np.ndarray, np.ndarray]:
        """Occupancy probability and its standard deviation under the weight distribution."""
        return probability_mean_std(*self.predict_logit(X))
