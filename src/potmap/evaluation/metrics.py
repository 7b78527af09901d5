"""Occupancy metrics on held-out points: accuracy, ROC AUC and negative log-likelihood.

Besides the plain metrics over every test point, :func:`compute_metrics` reports *balanced*
accuracy and NLL: on a seeded subsample that keeps every point of the rarer class and as many
points drawn from the other (the authors' test-set design, equal numbers of free and occupied
points), so a map cannot score well by predicting "free" everywhere.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.stats import rankdata

from .._validation import check_labels
from ..errors import ValidationError

__all__ = ["Metrics", "compute_metrics", "roc_auc", "balanced_subsample",
           "expected_calibration_error", "reliability", "NLL_CLIP", "ECE_BINS"]

#: equal-width probability bins of the expected calibration error
ECE_BINS = 15

#: probabilities are clipped to [NLL_CLIP, 1 - NLL_CLIP] before taking logs (as scikit-learn's
#: log loss does), so one confident wrong point costs at most about 34.5 nats
NLL_CLIP = 1e-15


@dataclass(frozen=True)
class Metrics:
    """Accuracy at threshold 0.5, ROC AUC, mean NLL (natural log, clipped), the expected
    calibration error (``ece``, :func:`expected_calibration_error`) and counts.

    ``acc_balanced`` and ``nll_balanced`` are the same on a seeded subsample with as many
    free as occupied points (NaN when one class is missing).
    """

    acc: float
    auc: float
    nll: float
    n: int
    n_occupied: int
    n_free: int
    acc_balanced: float = float("nan")
    nll_balanced: float = float("nan")
    ece: float = float("nan")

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


def balanced_subsample(y, seed: int = 0) -> np.ndarray:
    """Indices of a seeded subsample of ``y`` (0/1) with equally many points of each class.

    Every point of the rarer class is kept, the same number is drawn without replacement from
    the other; the indices are sorted. Empty when one class is missing.

    Examples
    --------
    >>> balanced_subsample([0, 0, 0, 1], seed=0).size
    2
    """
    y = np.asarray(y).astype(bool)
    occ, free = np.flatnonzero(y), np.flatnonzero(~y)
    k = min(occ.size, free.size)
    if k == 0:
        return np.zeros(0, dtype=np.int64)
    rng = np.random.default_rng([int(seed), 6151])
    if occ.size > k:
        occ = rng.choice(occ, size=k, replace=False)
    if free.size > k:
        free = rng.choice(free, size=k, replace=False)
    return np.sort(np.concatenate([occ, free])).astype(np.int64)


def reliability(y_true, p_occupied, n_bins: int = ECE_BINS
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The reliability diagram of ``p_occupied``: per equal-width bin of ``[0, 1]``, the
    number of points, their mean predicted probability and the fraction that is occupied
    (NaN for an empty bin). The last bin includes 1.

    Examples
    --------
    >>> n, conf, freq = reliability([0, 1, 1, 0], [0.1, 0.9, 0.8, 0.3], n_bins=2)
    >>> n.tolist(), freq.tolist()
    ([2, 2], [0.0, 1.0])
    """
    p = np.asarray(p_occupied, dtype=np.float64).reshape(-1)
    y = np.asarray(y_true, dtype=np.float64).reshape(-1)
    b = np.minimum((p * n_bins).astype(np.int64), n_bins - 1)
    n = np.bincount(b, minlength=n_bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        conf = np.bincount(b, p, minlength=n_bins) / n
        freq = np.bincount(b, y, minlength=n_bins) / n
    return n, conf, freq


def expected_calibration_error(y_true, p_occupied, n_bins: int = ECE_BINS) -> float:
    """Expected calibration error: ``sum_b (n_b / n) |freq_b - conf_b|`` over ``n_bins``
    equal-width probability bins (:func:`reliability`); 0 for a calibrated map.

    Examples
    --------
    >>> round(expected_calibration_error([0, 1, 1, 0], [0.1, 0.9, 0.8, 0.3], n_bins=2), 3)
    0.175
    """
    n, conf, freq = reliability(y_true, p_occupied, n_bins)
    k = n > 0
    return float(np.sum(n[k] * np.abs(freq[k] - conf[k])) / max(int(n.sum()), 1))


def _nll(y: np.ndarray, p: np.ndarray) -> float:
    pc = np.clip(p, NLL_CLIP, 1.0 - NLL_CLIP)
    return float(-np.mean(np.where(y == 1, np.log(pc), np.log1p(-pc))))


def compute_metrics(y_true, p_occupied, *, balance_seed: int = 0) -> Metrics:
    """Metrics of occupancy probabilities ``p_occupied`` against labels ``y_true`` (0/1).

    Parameters
    ----------
    y_true : array of 0/1
    p_occupied : array of probabilities in [0, 1]
    balance_seed : int
        Seed of the balanced subsample behind ``acc_balanced`` and ``nll_balanced``.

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
    correct = (p > 0.5) == (y == 1)
    n1 = int(y.sum())
    b = balanced_subsample(y, balance_seed)
    acc_b = float(np.mean(correct[b])) if b.size else float("nan")
    nll_b = _nll(y[b], p[b]) if b.size else float("nan")
    return Metrics(acc=float(np.mean(correct)), auc=roc_auc(y, p), nll=_nll(y, p), n=int(y.size),
                   n_occupied=n1, n_free=int(y.size - n1), acc_balanced=acc_b,
                   nll_balanced=nll_b, ece=expected_calibration_error(y, p))
