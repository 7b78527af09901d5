"""Small 2-D geometry helpers for the world generators (private).

Polygons are ``(k, 2)`` float arrays of vertices, counter-clockwise, not closed (the last
vertex is not a copy of the first). Polylines are ``(k, 2)`` arrays of points. Segments are
``(m, 4)`` arrays of ``(ax, ay, bx, by)``.
"""

from __future__ import annotations

import numpy as np

TAU = 2.0 * np.pi
#: tolerance on the segment parameter u of the ray-segment test: a beam through a vertex
#: hits both adjacent edges instead of slipping between them
U_TOL = 1e-12


def rot(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s], [s, c]])


def transform(local: np.ndarray, x: float, y: float, yaw: float) -> np.ndarray:
    """Points ``local`` (k, 2) rotated by ``yaw`` and moved to ``(x, y)``."""
    c, s = np.cos(yaw), np.sin(yaw)
    out = np.empty_like(local, dtype=np.float64)
    out[:, 0] = x + c * local[:, 0] - s * local[:, 1]
    out[:, 1] = y + s * local[:, 0] + c * local[:, 1]
    return out


def signed_area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def ccw(poly: np.ndarray) -> np.ndarray:
    """``poly`` with counter-clockwise vertex order."""
    return poly[::-1].copy() if signed_area(poly) < 0 else poly


def box(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    """Axis-aligned rectangle, counter-clockwise."""
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)


def rect(cx: float, cy: float, length: float, width: float, yaw: float = 0.0) -> np.ndarray:
    """Rectangle of ``length`` along ``yaw`` and ``width`` across, centred at ``(cx, cy)``."""
    hl, hw = 0.5 * length, 0.5 * width
    return transform(box(-hl, -hw, hl, hw), cx, cy, yaw)


def chamfered_rect(cx: float, cy: float, length: float, width: float, yaw: float,
                   chamfer: float) -> np.ndarray:
    """Rectangle with its four corners cut by ``chamfer`` (an octagon; e.g. a car)."""
    hl, hw = 0.5 * length, 0.5 * width
    c = min(chamfer, 0.45 * length, 0.45 * width)
    loc = np.array([[-hl + c, -hw], [hl - c, -hw], [hl, -hw + c], [hl, hw - c],
                    [hl - c, hw], [-hl + c, hw], [-hl, hw - c], [-hl, -hw + c]])
    return transform(loc, cx, cy, yaw)


def regular_polygon(cx: float, cy: float, radius: float, n: int, phase: float = 0.0) -> np.ndarray:
    a = phase + TAU * np.arange(n) / n
    return np.column_stack([cx + radius * np.cos(a), cy + radius * np.sin(a)])


def ellipse(cx: float, cy: float, a: float, b: float, yaw: float, n: int) -> np.ndarray:
    th = TAU * np.arange(n) / n
    return transform(np.column_stack([a * np.cos(th), b * np.sin(th)]), cx, cy, yaw)


def poly_segments(poly: np.ndarray) -> np.ndarray:
    """Closed polygon edges as ``(k, 4)`` segments."""
    return np.hstack([poly, np.roll(poly, -1, axis=0)])


def cumlen(path: np.ndarray) -> np.ndarray:
    d = np.hypot(*np.diff(path, axis=0).T)
    return np.concatenate([[0.0], np.cumsum(d)])


def dedupe(path: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    """Drop consecutive points closer than ``tol``."""
    if len(path) < 2:
        return path
    keep = np.concatenate([[True], np.hypot(*np.diff(path, axis=0).T) > tol])
    return path[keep]


def interp(path: np.ndarray, cum: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points and unit tangents at arc lengths ``s`` (clamped to the path)."""
    s = np.clip(np.asarray(s, dtype=np.float64), 0.0, cum[-1])
    i = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(cum) - 2)
    seg = path[i + 1] - path[i]
    ln = cum[i + 1] - cum[i]
    f = np.where(ln > 0, (s - cum[i]) / np.where(ln > 0, ln, 1.0), 0.0)
    pts = path[i] + f[..., None] * seg
    tan = seg / np.where(ln > 0, ln, 1.0)[..., None]
    return pts, tan


def sub_path(path: np.ndarray, s0: float, s1: float) -> np.ndarray:
    """The part of ``path`` between arc lengths ``s0 < s1``."""
    cum = cumlen(path)
    s0, s1 = max(0.0, s0), min(cum[-1], s1)
    inner = path[(cum > s0) & (cum < s1)]
    p0, _ = interp(path, cum, np.array([s0]))
    p1, _ = interp(path, cum, np.array([s1]))
    return dedupe(np.vstack([p0, inner, p1]))


def offset(path: np.ndarray, d: float) -> np.ndarray:
    """``path`` moved sideways by ``d`` (positive: to the left of the direction of travel)."""
    t = np.diff(path, axis=0)
    t /= np.hypot(t[:, 0], t[:, 1])[:, None]
    n = np.column_stack([-t[:, 1], t[:, 0]])
    nv = np.vstack([n[:1], n[:-1] + n[1:], n[-1:]])
    nv /= np.hypot(nv[:, 0], nv[:, 1])[:, None]
    # miter: keep the offset distance d from both adjacent segments at interior vertices
    cosh = np.ones(len(path))
    cosh[1:-1] = np.clip(np.einsum("ij,ij->i", nv[1:-1], n[:-1]), 0.3, 1.0)
    return path + d * nv / cosh[:, None]


def band(path: np.ndarray, d0: float, d1: float) -> np.ndarray:
    """Polygon between the offsets ``d0`` and ``d1`` of ``path`` (a kerb, a fence, a wall)."""
    return ccw(np.vstack([offset(path, d0), offset(path, d1)[::-1]]))


def thick_segment(a, b, thickness: float, extend: float = 0.0) -> np.ndarray:
    """Rectangle of ``thickness`` around the segment ``a``-``b`` extended by ``extend`` at both ends."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    d = b - a
    ln = float(np.hypot(*d))
    yaw = float(np.arctan2(d[1], d[0]))
    c = 0.5 * (a + b)
    return rect(c[0], c[1], ln + 2 * extend, thickness, yaw)


def bezier2(p0, c, p1, n: int) -> np.ndarray:
    """Quadratic Bezier curve from ``p0`` via control ``c`` to ``p1``, ``n`` points."""
    p0, c, p1 = (np.asarray(v, float) for v in (p0, c, p1))
    u = np.linspace(0.0, 1.0, n)[:, None]
    return (1 - u) ** 2 * p0 + 2 * u * (1 - u) * c + u ** 2 * p1


def point_segment_distance(points: np.ndarray, segs: np.ndarray) -> np.ndarray:
    """Distance from each point (n, 2) to the nearest of the segments (m, 4)."""
    points = np.atleast_2d(points)
    if segs.shape[0] == 0:
        return np.full(points.shape[0], np.inf)
    a = segs[None, :, :2]
    e = segs[None, :, 2:] - segs[None, :, :2]
    p = points[:, None, :]
    ee = np.einsum("...k,...k->...", e, e)
    u = np.clip(np.einsum("...k,...k->...", p - a, e) / np.where(ee > 0, ee, 1.0), 0.0, 1.0)
    q = a + u[..., None] * e
    return np.sqrt(((p - q) ** 2).sum(-1)).min(axis=1)


def sample_boundary(poly: np.ndarray, step: float) -> np.ndarray:
    """Points along a closed polygon's boundary at most ``step`` apart (vertices included)."""
    out = []
    k = len(poly)
    for i in range(k):
        a, b = poly[i], poly[(i + 1) % k]
        n = max(1, int(np.ceil(np.hypot(*(b - a)) / step)))
        u = np.arange(n)[:, None] / n
        out.append(a + u * (b - a))
    return np.vstack(out)


def convex_overlap(p: np.ndarray, q: np.ndarray, gap: float = 0.0) -> bool:
    """Whether convex polygons ``p`` and ``q`` come closer than ``gap`` (separating axes)."""
    for poly in (p, q):
        e = np.roll(poly, -1, axis=0) - poly
        nrm = np.column_stack([e[:, 1], -e[:, 0]])
        nrm /= np.hypot(nrm[:, 0], nrm[:, 1])[:, None]
        pp = p @ nrm.T
        qq = q @ nrm.T
        if np.any((pp.max(0) + gap < qq.min(0)) | (qq.max(0) + gap < pp.min(0))):
            return False
    return True


def point_in_polygon(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Crossing-number test of points (n, 2) against one polygon (numpy, for small inputs)."""
    x, y = points[:, 0:1], points[:, 1:2]
    a = poly
    b = np.roll(poly, -1, axis=0)
    cond = (a[None, :, 1] > y) != (b[None, :, 1] > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        xc = a[None, :, 0] + (y - a[None, :, 1]) * (b[None, :, 0] - a[None, :, 0]) / (
            b[None, :, 1] - a[None, :, 1])
    return (np.sum(cond & (x < xc), axis=1) % 2) == 1


def poses_along(path: np.ndarray, s: np.ndarray, smooth: float = 0.5) -> np.ndarray:
    """Poses ``(x, y, yaw)`` at arc lengths ``s`` of ``path``; yaw from a centred difference."""
    cum = cumlen(path)
    pts, tan = interp(path, cum, s)
    a, _ = interp(path, cum, np.asarray(s) - smooth)
    b, _ = interp(path, cum, np.asarray(s) + smooth)
    d = b - a
    ok = np.hypot(d[..., 0], d[..., 1]) > 0.25 * smooth
    d = np.where(ok[..., None], d, tan)
    yaw = np.arctan2(d[..., 1], d[..., 0])
    return np.concatenate([pts, yaw[..., None]], axis=-1)
