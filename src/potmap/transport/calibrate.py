"""Calibrating transported kernels by how well their sector matched.

A transported sector is only as good as its match. :func:`shrink_factor` measures the match on
the target sector's own points (its hits and the free points along its beams, the very points
the transport was solved on): the transported kernels' logit at those points is scaled by the
factor ``tau`` in ``[0, 1]`` (a grid of 11 values) that minimises their mean logistic loss, and
the kernels' weight means are multiplied by it. A sector whose transported walls are where the
target has walls keeps ``tau = 1``; a badly matched one (confident walls in free space) gets a
small ``tau`` and predicts near 0.5 instead of a confident wrong wall. The same factor of the
atom on its own source points (what a perfect match achieves with these kernels: broad kernels
blur walls into the free space in front of them even at the source) is the reference:
:class:`~potmap.transport.pot.ParameterTransport` multiplies the weight means by
``min(1, tau_target / tau_atom)``. Nothing is fitted beyond that one number per sector; the
weights themselves still come from the source.

Examples
--------
>>> import numpy as np
>>> H = np.array([[0.0, 0.0]]); g = np.array([2.0]); m = np.array([5.0])
>>> bool(shrink_factor(H, g, m, 3.5, hits=H, free=np.zeros((0, 2))) == 1.0)
True
>>> float(shrink_factor(H, g, m, 3.5, hits=np.zeros((0, 2)), free=H + 0.1, min_points=1))
0.0
"""

from __future__ import annotations

import numpy as np

from ..features import rbf_features

__all__ = ["shrink_factor", "wall_support", "TAUS", "CALIBRATIONS"]

#: ``ParameterTransport(calibrate=...)``: per-sector factor, per-wall-kernel support, both
CALIBRATIONS = ("self", "walls", "both", None)
#: the shrink factors tried
TAUS = np.linspace(0.0, 1.0, 11)


def shrink_factor(hinges: np.ndarray, gammas: np.ndarray, means: np.ndarray, cutoff: float, *,
                  hits: np.ndarray, free: np.ndarray, variances: np.ndarray | None = None,
                  min_points: int = 5,
                  max_points: int = 300) -> float:
    """The factor in ``[0, 1]`` for the weight means of one transported sector (see the
    module docstring), scored on the probit-moderated predictive when the weight
    ``variances`` are given. 1.0 when there are no kernels or fewer than ``min_points`` points.
    At most ``max_points`` hits and as many free points are used (evenly strided)."""
    hits = hits[:: max(1, -(-hits.shape[0] // max_points))]
    free = free[:: max(1, -(-free.shape[0] // max_points))]
    X = np.vstack([hits, free])
    if hinges.shape[0] == 0 or X.shape[0] < min_points:
        return 1.0
    F = rbf_features(X, hinges, gammas, cutoff=cutoff)
    f = F @ means
    F.data **= 2
    v = F @ (np.zeros_like(means) if variances is None else variances)
    z = np.where(np.arange(X.shape[0]) < hits.shape[0], f, -f)
    covered = f != 0
    if not covered.any():
        return 1.0
    # the probit-moderated predictive the map will use: sigmoid(tau f / sqrt(1 + pi v / 8))
    zt = TAUS[:, None] * (z[covered] / np.sqrt(1.0 + np.pi * v[covered] / 8.0))[None]
    loss = np.logaddexp(0.0, -zt).mean(1)
    return float(TAUS[int(np.argmin(loss))])


def wall_support(hinges: np.ndarray, gammas: np.ndarray, means: np.ndarray,
                 hits: np.ndarray) -> np.ndarray:
    """Per-kernel factors for the weight means: a transported *wall* kernel (positive mean)
    is only as good as the target's evidence for a wall there, ``exp(-(d / 2 l)^2)`` with
    ``d`` its distance to the nearest target hit and ``l`` its lengthscale (1 within a
    lengthscale or so of a hit, 0 where the target saw no wall at all); free kernels
    (negative means) keep 1. The transport matched the atom's hits onto the target's hits,
    so a wall kernel far from every target hit is a wall the target does not have.
    """
    from scipy.spatial import cKDTree

    out = np.ones(hinges.shape[0])
    wall = means > 0
    if not wall.any():
        return out
    if hits.shape[0] == 0:
        out[wall] = 0.0
        return out
    d, _ = cKDTree(hits).query(hinges[wall], k=1)
    ls = 1.0 / np.sqrt(2.0 * gammas[wall])
    out[wall] = np.exp(-(d / (2.0 * ls)) ** 2)
    return out
