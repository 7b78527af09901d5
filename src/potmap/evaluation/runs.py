"""Runs of a model over an :class:`~potmap.data.splits.EvaluationPlan` and what they produced.

A plan is a training stream and the checkpoints at which the map built from it is scored.
:func:`potmap.models.driver.drive` feeds a sequential model the stream once, in order, and
scores it at every checkpoint (:func:`potmap.evaluation.runner.evaluate` calls it;
:func:`run_sequential` is its old entry, deprecated);
:class:`Run` is what a model's run over a plan produced, and :func:`test_train_distances`
measures how far the test points of each checkpoint lie from the training points seen by
then.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from ..data.points import LabelledPoints
from ..data.splits import EvaluationPlan
from ..models.driver import ScanStream, drive

__all__ = ["run_sequential", "test_train_distances", "Run"]


def test_train_distances(plan: EvaluationPlan) -> np.ndarray:
    """Distance from every test point (pooled over checkpoints) to the nearest training point of
    the stream prefix its map had seen, in metres."""
    out = []
    parts: list[LabelledPoints] = []
    it = plan.iter_train_points()
    for k, test in zip(plan.stream_lengths, plan.tests, strict=True):
        while len(parts) < k:
            parts.append(next(it))
        X = np.concatenate([p.X for p in parts]) if parts else np.zeros((0, 2))
        if X.shape[0] == 0 or len(test) == 0:
            out.append(np.full(len(test), np.inf))
            continue
        d, _ = cKDTree(X).query(test.X, k=1)
        out.append(d)
    return np.concatenate(out) if out else np.zeros(0)


@dataclass
class Run:
    """What a model's run over a plan produced (internal)."""

    p: list[np.ndarray]
    times_ms: np.ndarray
    fit_s: float
    n_train: int
    model: Any
    extra: dict = field(default_factory=dict)


def run_sequential(plan: EvaluationPlan, absorb: Callable[[int], int],
                   predict: Callable[[LabelledPoints], np.ndarray],
                   progress: Callable[[int, int], None] | None = None
                   ) -> tuple[list[np.ndarray], np.ndarray, float, int]:
    """Drive a sequential model over ``plan``: ``absorb(i)`` takes stream element ``i`` (and
    returns how many training items it added), ``predict(test)`` is called at each checkpoint.

    Deprecated (removed in the next release): a thin wrapper over
    :func:`potmap.models.driver.drive` (``feed=`` the ``absorb``), which potmap itself and new
    code call directly.

    Returns ``(p per checkpoint, ms per element, wall seconds of the absorbs, n_train)``.
    """
    warnings.warn("potmap.evaluation.runs.run_sequential is deprecated and will be removed "
                  "in the next release; use potmap.models.driver.drive(model, ScanStream(...), "
                  "checkpoints=..., score=...)", DeprecationWarning, stacklevel=2)
    r = drive(None, ScanStream(n=len(plan)),
              checkpoints=list(zip(plan.stream_lengths, plan.tests, strict=True)),
              score=lambda _model, test: predict(test), progress=progress,
              feed=lambda _model, _step, i: absorb(i))
    return r.scores, r.times_ms, r.fit_s, r.n_train
