"""ABHM's initial geometry: a hinge lattice over an area, and hinges on the hits."""

from __future__ import annotations

import math

import numpy as np

from ..._validation import (
    check_in,
    check_int,
    check_points,
    check_positive,
    check_random_state,
)
from ...errors import ValidationError


def initial_hinges(area, *, spacing: float | None = None, n_hinges: int | None = None,
                   method: str = "halton", random_state=None) -> np.ndarray:
    """Initial hinges over ``area = (xmin, ymin, xmax, ymax)``.

    ``method="halton"``: a scrambled Halton set (``scipy.stats.qmc.Halton``) of ``n_hinges``
    points (default ``area / spacing^2``); ``"grid"``: a lattice of the given ``spacing`` (or the
    spacing that gives about ``n_hinges`` points), centred in the area.

    Examples
    --------
    >>> initial_hinges((0, 0, 10, 10), spacing=1.0, random_state=0).shape
    (100, 2)
    >>> initial_hinges((0, 0, 10, 10), spacing=1.0, method="grid").shape
    (100, 2)
    """
    check_in("init", method, ("halton", "grid"))
    a = np.asarray(area, dtype=np.float64).reshape(-1)
    if a.shape != (4,) or not np.isfinite(a).all() or a[2] < a[0] or a[3] < a[1]:
        raise ValidationError(
            f"area must be (xmin, ymin, xmax, ymax) with xmin <= xmax, ymin <= ymax, got {area!r}")
    w, h = max(a[2] - a[0], 1e-9), max(a[3] - a[1], 1e-9)
    if n_hinges is None:
        spacing = check_positive("hinge_spacing", spacing)
        n_hinges = max(1, int(round(w * h / spacing ** 2)))
    n_hinges = check_int("n_hinges", n_hinges, minimum=1)
    if n_hinges > 5_000_000:
        raise ValidationError(f"{n_hinges} hinges requested; allowed at most 5,000,000 "
                              "(use a larger hinge_spacing or fit by regions with TiledABHM)")
    if method == "halton":
        from scipy.stats import qmc

        rng = check_random_state(random_state)
        u = qmc.Halton(d=2, scramble=True, seed=rng).random(n_hinges)
        return a[:2] + u * np.array([w, h])
    sp_ = spacing if spacing is not None else math.sqrt(w * h / n_hinges)
    nx, ny = max(1, int(round(w / sp_))), max(1, int(round(h / sp_)))
    xs = a[0] + (np.arange(nx) + 0.5) * (w / nx)
    ys = a[1] + (np.arange(ny) + 0.5) * (h / ny)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    return np.column_stack([gx.ravel(), gy.ravel()])


def hit_hinges(hits, spacing: float) -> np.ndarray:
    """Hinges on the occupied points: the centroid of the hits in each ``spacing`` square cell.

    Examples
    --------
    >>> hit_hinges([[0.1, 0.1], [0.3, 0.1], [5.0, 5.0]], 1.0).tolist()
    [[0.2, 0.1], [5.0, 5.0]]
    """
    hits = check_points("hits", hits)
    spacing = check_positive("hit_spacing", spacing)
    if hits.shape[0] == 0:
        return np.zeros((0, 2))
    cell = np.floor(hits / spacing).astype(np.int64)
    _, inv = np.unique(cell, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    cnt = np.bincount(inv)
    return np.column_stack([np.bincount(inv, hits[:, 0]) / cnt, np.bincount(inv, hits[:, 1]) / cnt])
