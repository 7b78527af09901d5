"""The k-nearest-neighbour floor: no map at all, only a vote of nearby training labels.

``P(occupied | x)`` is the mean label of the ``n_neighbors`` training points nearest to ``x``
(a scipy KD-tree), clipped to ``[clip, 1 - clip]`` so its NLL is finite. It is the floor every
potmap model must beat: when test points sit a few centimetres from training points, as in
the ``beams`` protocol, such a lookup already scores well, and a continuous map only earns its
place where it generalises between and beyond the observations.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .._base import ParamsMixin
from .._validation import check_int, check_labels, check_points, check_positive
from ..errors import NotFittedError, ValidationError

__all__ = ["KNNVote"]


class KNNVote(ParamsMixin):
    """Mean label of the ``n_neighbors`` nearest training points (scikit-learn conventions).

    Parameters
    ----------
    n_neighbors : int, default 5
        Number of training points that vote; fewer when fewer are stored.
    clip : float, default 0.02
        Probabilities are clipped to ``[clip, 1 - clip]``; in ``[0, 0.5)``.

    Attributes
    ----------
    X_ : (n, 2) training points
    y_ : (n,) training labels
    n_scans_ : int, number of ``partial_fit`` calls

    Examples
    --------
    >>> import numpy as np
    >>> knn = KNNVote().fit([[0, 0], [0, 0.1], [5, 5], [5, 5.1], [5.1, 5]], [1, 1, 0, 0, 0])
    >>> knn.predict_proba([[5, 5.05]])[:, 1].round(2).tolist()
    [0.4]
    """

    def __init__(self, *, n_neighbors: int = 5, clip: float = 0.02) -> None:
        self.n_neighbors = n_neighbors
        self.clip = clip



    def _validated(self) -> tuple[int, float]:
        k = check_int("n_neighbors", self.n_neighbors, minimum=1)
        clip = check_positive("clip", self.clip, strict=False)
        if clip >= 0.5:
            raise ValidationError(f"clip must be in [0, 0.5), got {self.clip!r}")
        return k, clip

    def fit(self, X, y) -> KNNVote:
        """Store the training points (replacing any stored before)."""
        self._validated()
        X = check_points("X", X, allow_empty=False)
        y = check_labels("y", y, X.shape[0])
        self._parts = [(X, y)]
        self._tree = None
        self.n_scans_ = 1
        return self

    def partial_fit(self, X, y) -> KNNVote:
        """Add training points (one scan's); the tree is rebuilt lazily at the next query."""
        self._validated()
        X = check_points("X", X)
        y = check_labels("y", y, X.shape[0])
        if not hasattr(self, "_parts"):
            self._parts, self.n_scans_ = [], 0
        if X.shape[0]:
            self._parts.append((X, y))
            self._tree = None
        self.n_scans_ += 1
        return self

    def _check_fitted(self) -> None:
        if not getattr(self, "_parts", None):
            raise NotFittedError("this KNNVote holds no training points; call fit first")

    def _index(self) -> cKDTree:
        self._check_fitted()
        if self._tree is None:
            if len(self._parts) > 1:
                self._parts = [(np.concatenate([p[0] for p in self._parts]),
                                np.concatenate([p[1] for p in self._parts]))]
            self._tree = cKDTree(self._parts[0][0])
        return self._tree

    @property
    def X_(self) -> np.ndarray:
        self._index()
        return self._parts[0][0]

    @property
    def y_(self) -> np.ndarray:
        self._index()
        return self._parts[0][1]

    def predict_proba(self, X) -> np.ndarray:
        """``(n, 2)`` array of ``[P(free), P(occupied)]``."""
        k, clip = self._validated()
        tree = self._index()
        X = check_points("X", X)
        k = min(k, self.y_.size)
        if X.shape[0] == 0:
            return np.zeros((0, 2))
        _, idx = tree.query(X, k=k)
        idx = np.asarray(idx).reshape(X.shape[0], k)
        p = np.clip(self.y_[idx].mean(axis=1), clip, 1.0 - clip)
        return np.column_stack([1.0 - p, p])

    def predict(self, X) -> np.ndarray:
        """Labels (1 = occupied) at threshold 0.5."""
        return (self.predict_proba(X)[:, 1] > 0.5).astype(np.int64)
