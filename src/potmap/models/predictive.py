"""The probit-moderated predictive shared by every model (private helpers)."""

from __future__ import annotations

import numpy as np

__all__ = ["probit_probability", "sigmoid", "proba_columns"]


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
