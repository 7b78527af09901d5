"""Occupancy metrics on held-out points: accuracy, ROC AUC and negative log-likelihood."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.stats import rankdata

from .._validation import check_labels
from ..errors import ValidationError

__all__ = ["Metrics", "compute_metrics", "roc_auc", "NLL_CLIP"]

#: probabilities are clipped to [NLL_CLIP, 1 - NLL_CLIP] before taking logs
NLL_CLIP = 1e-6


@dataclass(frozen=True)
class Metrics:
    """Accuracy at threshold 0.5, ROC AUC, mean NLL (natural log, clipped) and counts."""

    acc: float
    auc: float
    nll: float
    n: int
    n_occupied: int
    n_free: int

    def as_dict(self) -> dict:
        return asdict(self)


def roc_auc(y_true, score) -> float:
    """Area under the ROC curve (Mann-Whitney U; ties count one half). NaN with one class only."""
    y = np.asarray(y_true).astype(bool)
    s = np.asarray(score, dtype=np.float64)
    n1 = int(y.sum())
    n0 = y.size - n1
    if n1 == 0 or n0 == 0:
        return float("nan")
    r = rankdata(s)
    return float((r[y].sum() - n1 * (n1 + 1) / 2.0) / (n1 * n0))


def compute_metrics(y_true, p_occupied) -> Metrics:
    """Metrics of occupancy probabilities ``p_occupied`` against labels ``y_true`` (0/1).

    Examples
    --------
    >>> m = compute_metrics([0, 1, 1], [0.2, 0.9, 0.6])
    >>> m.acc, m.auc
    (1.0, 1.0)
    """
    p = np.asarray(p_occupied, dtype=np.float64).reshape(-1)
    y = check_labels("y_true", y_true, p.shape[0])
    if p.size == 0:
        raise ValidationError("no test points: metrics need at least one labelled point")
    if not np.isfinite(p).all() or (p < 0).any() or (p > 1).any():
        raise ValidationError("p_occupied must be finite probabilities in [0, 1]")
    pc = np.clip(p, NLL_CLIP, 1.0 - NLL_CLIP)
    nll = -np.mean(np.where(y == 1, np.log(pc), np.log1p(-pc)))
    acc = float(np.mean((p > 0.5) == (y == 1)))
    n1 = int(y.sum())
    return Metrics(acc=acc, auc=roc_auc(y, p), nll=float(nll), n=int(y.size), n_occupied=n1,
                   n_free=int(y.size - n1))
