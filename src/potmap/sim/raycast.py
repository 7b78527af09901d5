"""Exact 2-D ray casting against line segments.

:class:`RayCaster` bins the segments into a uniform grid (each segment goes into every cell its
line crosses, cells padded by a hair) and walks each beam through the grid cell by cell
(Amanatides-Woo DDA) in a compiled numba loop, stopping at the first cell that holds a hit
closer than the cell's far side. :func:`brute_force_cast` is the pure-numpy reference that tests
every beam against every segment.

Both use the same ray-segment test, in the same floating-point operation order:

* a beam ``o + t d`` (``d`` a unit vector, ``t >= 0``) hits segment ``a + u (b - a)`` where
  ``0 <= u <= 1`` (with a ``1e-12`` tolerance on ``u``, so a beam through a shared vertex is
  never let through between two edges);
* a beam parallel to a segment does not hit it (it hits the adjacent edges at the corners);
* a beam that starts inside a polygon hits that polygon's boundary from the inside, and one
  that starts on a segment has range 0;
* a beam with no hit closer than ``max_range`` gets ``max_range`` exactly.

Their results agree to floating-point rounding (in practice bit for bit); the tests check
1e-9 m.
"""

from __future__ import annotations

import numpy as np

from .._validation import check_positive
from ..errors import ValidationError
from ._geometry import U_TOL

__all__ = ["RayCaster", "brute_force_cast", "beam_directions"]


def _check_segments(name: str, segments, *, allow_empty: bool = False) -> np.ndarray:
    try:
        seg = np.asarray(segments, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValidationError(f"{name} must be a numeric array of shape (m, 4)") from None
    if seg.ndim == 1 and seg.size == 0:
        seg = seg.reshape(0, 4)
    if seg.ndim != 2 or seg.shape[1] != 4:
        raise ValidationError(
            f"{name} must have shape (m, 4) = (ax, ay, bx, by) per row, got shape {seg.shape}")
    if not allow_empty and seg.shape[0] == 0:
        raise ValidationError(
            f"{name} is empty: an empty world has nothing to cast rays against "
            "(at least one segment is needed)")
    if not np.isfinite(seg).all():
        raise ValidationError(f"{name} contains non-finite coordinates; only finite are allowed")
    return np.ascontiguousarray(seg)


def beam_directions(angles) -> tuple[np.ndarray, np.ndarray]:
    """Unit direction vectors ``(cos, sin)`` of world-frame beam angles (radians)."""
    a = np.asarray(angles, dtype=np.float64).reshape(-1)
    if not np.isfinite(a).all():
        raise ValidationError("angles must be finite")
    return np.cos(a), np.sin(a)


def _check_rays(origins, angles) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    a = np.asarray(angles, dtype=np.float64).reshape(-1)
    o = np.asarray(origins, dtype=np.float64)
    n = a.shape[0]
    if not (np.isfinite(a).all() and np.isfinite(o).all()):
        raise ValidationError("origins and angles must be finite")
    if o.shape == (2,):
        return np.full(n, o[0]), np.full(n, o[1]), np.cos(a), np.sin(a)
    if o.ndim != 2 or o.shape[1] != 2 or o.shape[0] != n:
        raise ValidationError(
            f"origins must have shape (2,) or ({n}, 2) to match angles, got {o.shape}")
    return (np.ascontiguousarray(o[:, 0]), np.ascontiguousarray(o[:, 1]), np.cos(a), np.sin(a))


def brute_force_cast(segments, origins, angles, max_range: float, *,
                     chunk: int = 2048) -> np.ndarray:
    """Ranges of beams against segments by testing every pair (pure numpy reference).

    Parameters
    ----------
    segments : array-like of shape (m, 4)
        ``(ax, ay, bx, by)`` per segment.
    origins : array-like of shape (2,) or (n, 2)
        Beam start points.
    angles : array-like of shape (n,)
        World-frame beam directions, radians.
    max_range : float
        Range given to beams with no closer hit.
    chunk : int
        Beams per vectorised block (memory is ``chunk * m`` doubles).

    Returns
    -------
    ndarray of shape (n,)

    Examples
    --------
    >>> seg = [[1.0, -1.0, 1.0, 1.0]]
    >>> brute_force_cast(seg, [0.0, 0.0], [0.0, np.pi], 10.0).tolist()
    [1.0, 10.0]
    """
    seg = _check_segments("segments", segments, allow_empty=True)
    max_range = check_positive("max_range", max_range)
    ox, oy, dx, dy = _check_rays(origins, angles)
    out = np.full(ox.shape[0], max_range)
    if seg.shape[0] == 0:
        return out
    ax, ay, bx, by = (seg[:, i][None, :] for i in range(4))
    ex = bx - ax
    ey = by - ay
    for s in range(0, ox.shape[0], chunk):
        sl = slice(s, s + chunk)
        vx, vy = dx[sl, None], dy[sl, None]
        denom = vx * ey - vy * ex
        qx = ax - ox[sl, None]
        qy = ay - oy[sl, None]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (qx * ey - qy * ex) / denom
            u = (qx * vy - qy * vx) / denom
        ok = (denom != 0.0) & (t >= 0.0) & (u >= -U_TOL) & (u <= 1.0 + U_TOL)
        t = np.where(ok, t, np.inf)
        out[sl] = np.minimum(t.min(axis=1), max_range)
    return out


class RayCaster:
    """Fast exact ray caster over a fixed set of segments (uniform grid + numba DDA).

    Parameters
    ----------
    segments : array-like of shape (m, 4)
        ``(ax, ay, bx, by)`` per segment; at least one.
    cell_size : float, optional
        Grid cell edge in metres. Default: chosen from the segment density
        (about ``sqrt(area / m)``, within [0.25, 8] m, at most 4 million cells).

    Examples
    --------
    >>> import numpy as np
    >>> rc = RayCaster([[1.0, -1.0, 1.0, 1.0], [-2.0, -1.0, -2.0, 1.0]])
    >>> rc.cast([0.0, 0.0], [0.0, np.pi, np.pi / 2], max_range=5.0).tolist()
    [1.0, 2.0, 5.0]
    """

    def __init__(self, segments, cell_size: float | None = None) -> None:
        from . import _compiled

        seg = _check_segments("segments", segments)
        self._segments = seg
        seg.setflags(write=False)
        lo = np.minimum(seg[:, :2], seg[:, 2:]).min(axis=0)
        hi = np.maximum(seg[:, :2], seg[:, 2:]).max(axis=0)
        ext = np.maximum(hi - lo, 1e-3)
        if cell_size is None:
            cell = float(np.sqrt(ext[0] * ext[1] / seg.shape[0]))
            cell = float(np.clip(cell, 0.25, 8.0))
        else:
            cell = check_positive("cell_size", cell_size)
        while np.prod(np.ceil(ext / cell) + 2) > 4e6:
            cell *= 1.5
        self.cell_size = cell
        self._x0 = float(lo[0] - cell)
        self._y0 = float(lo[1] - cell)
        self._nx = int(np.ceil(ext[0] / cell)) + 2
        self._ny = int(np.ceil(ext[1] / cell)) + 2
        pad = 1e-6 * cell
        self._cstart, citems = _compiled.build_grid(
            seg, self._x0, self._y0, cell, self._nx, self._ny, pad)
        self._cseg = np.ascontiguousarray(seg[citems])
        self._empty = np.zeros((0, 4))

    @property
    def segments(self) -> np.ndarray:
        """The segments, ``(m, 4)`` (read-only)."""
        return self._segments

    @property
    def n_segments(self) -> int:
        return int(self._segments.shape[0])

    @property
    def grid_shape(self) -> tuple[int, int]:
        """Grid cells ``(nx, ny)``."""
        return self._nx, self._ny

    def cast(self, origins, angles, max_range: float, extra_segments=None) -> np.ndarray:
        """Range of each beam to the nearest segment (``max_range`` where none is closer).

        Parameters
        ----------
        origins : array-like of shape (2,) or (n, 2)
            Beam start points, world frame.
        angles : array-like of shape (n,)
            World-frame beam directions, radians.
        max_range : float
            Maximum range, > 0.
        extra_segments : array-like of shape (k, 4), optional
            More segments tested against every beam without the grid (e.g. moving agents).

        Returns
        -------
        ndarray of shape (n,)
        """
        from . import _compiled

        max_range = check_positive("max_range", max_range)
        ox, oy, dx, dy = _check_rays(origins, angles)
        extra = self._empty if extra_segments is None else _check_segments(
            "extra_segments", extra_segments, allow_empty=True)
        out = np.empty(ox.shape[0])
        _compiled.cast_grid(ox, oy, dx, dy, max_range, self._cseg, self._x0, self._y0,
                           self.cell_size, self._nx, self._ny, self._cstart, extra, out)
        return out

    def __repr__(self) -> str:
        return (f"RayCaster(n_segments={self.n_segments}, cell_size={self.cell_size:.3g}, "
                f"grid={self._nx}x{self._ny})")
