"""The evaluation pipeline: drive a model over an :class:`~potmap.data.splits.EvaluationPlan`.

A plan is a training stream and the checkpoints at which the map built from it is scored.
:func:`run_sequential` feeds a sequential model the stream once, in order, and asks it for
predictions at every checkpoint; :func:`test_train_distances` measures how far the test points
of each checkpoint lie from the training points seen by then.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from ..data.points import LabelledPoints
from ..data.splits import EvaluationPlan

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


def _score_due(i: int, pending: list, predict, out: list) -> None:
    """Score every pending checkpoint whose stream length is ``i`` (before element ``i``)."""
    while pending and pending[0][0] == i:
        _, test = pending.pop(0)
        out.append(predict(test))


def run_sequential(plan: EvaluationPlan, absorb: Callable[[int], int],
                   predict: Callable[[LabelledPoints], np.ndarray],
                   progress: Callable[[int, int], None] | None = None
                   ) -> tuple[list[np.ndarray], np.ndarray, float, int]:
    """Drive a sequential model over ``plan``: ``absorb(i)`` takes stream element ``i`` (and
    returns how many training items it added), ``predict(test)`` is called at each checkpoint.

    Returns ``(p per checkpoint, ms per element, wall seconds of the absorbs, n_train)``.
    """
    pending = list(zip(plan.stream_lengths, plan.tests, strict=True))
    out: list[np.ndarray] = []
    times, n_train, fit_s = [], 0, 0.0
    n = len(plan)
    for i in range(n):
        _score_due(i, pending, predict, out)
        t0 = time.perf_counter()
        n_train += absorb(i)
        dt = time.perf_counter() - t0
        fit_s += dt
        times.append(dt * 1e3)
        if progress is not None:
            progress(i + 1, n)
    _score_due(n, pending, predict, out)
    return out, np.asarray(times), fit_s, n_train
