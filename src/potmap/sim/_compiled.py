"""The simulator compiled with numba (private): grid build, DDA ray casting, point in polygon.

All functions are serial (no ``parallel=True``) and cached on disk (``cache=True``), so the JIT
cost is paid once per machine. The ray-segment test below is written in exactly the same
floating-point operation order as :func:`potmap.sim.raycast.brute_force_cast`, so the grid
caster and the numpy reference agree bit for bit whenever they test the same segment.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ._geometry import U_TOL


@njit(cache=True, nogil=True)
def _hit(ox, oy, dx, dy, ax, ay, bx, by):  # pragma: no cover - compiled
    ex = bx - ax
    ey = by - ay
    denom = dx * ey - dy * ex
    if denom == 0.0:
        return np.inf
    qx = ax - ox
    qy = ay - oy
    t = (qx * ey - qy * ex) / denom
    u = (qx * dy - qy * dx) / denom
    if t >= 0.0 and u >= -U_TOL and u <= 1.0 + U_TOL:
        return t
    return np.inf


@njit(cache=True, nogil=True)
def build_grid(seg, x0, y0, cell, nx, ny, pad):  # pragma: no cover - compiled
    """CSR lists of the segments overlapping each (padded) cell: ``(start, items)``."""
    m = seg.shape[0]
    counts = np.zeros(nx * ny + 1, dtype=np.int64)
    items = np.empty(0, dtype=np.int32)
    fill = np.empty(0, dtype=np.int64)
    for rep in range(2):
        if rep == 1:
            for c in range(nx * ny):
                counts[c + 1] += counts[c]
            items = np.empty(counts[nx * ny], dtype=np.int32)
            fill = counts[:-1].copy()
        for k in range(m):
            ax, ay, bx, by = seg[k, 0], seg[k, 1], seg[k, 2], seg[k, 3]
            lo_x, hi_x = min(ax, bx), max(ax, bx)
            lo_y, hi_y = min(ay, by), max(ay, by)
            i0 = max(0, int(np.floor((lo_x - pad - x0) / cell)))
            i1 = min(nx - 1, int(np.floor((hi_x + pad - x0) / cell)))
            j0 = max(0, int(np.floor((lo_y - pad - y0) / cell)))
            j1 = min(ny - 1, int(np.floor((hi_y + pad - y0) / cell)))
            ex = bx - ax
            ey = by - ay
            for j in range(j0, j1 + 1):
                cy0 = y0 + j * cell - pad
                cy1 = y0 + (j + 1) * cell + pad
                for i in range(i0, i1 + 1):
                    cx0 = x0 + i * cell - pad
                    cx1 = x0 + (i + 1) * cell + pad
                    # the segment's line separates the padded cell's corners?
                    s1 = ex * (cy0 - ay) - ey * (cx0 - ax)
                    s2 = ex * (cy0 - ay) - ey * (cx1 - ax)
                    s3 = ex * (cy1 - ay) - ey * (cx0 - ax)
                    s4 = ex * (cy1 - ay) - ey * (cx1 - ax)
                    if (s1 > 0 and s2 > 0 and s3 > 0 and s4 > 0) or (
                            s1 < 0 and s2 < 0 and s3 < 0 and s4 < 0):
                        continue
                    c = j * nx + i
                    if rep == 0:
                        counts[c + 1] += 1
                    else:
                        items[fill[c]] = k
                        fill[c] += 1
    return counts, items


@njit(cache=True, nogil=True)
def cast_grid(ox, oy, dx, dy, rmax, cseg, x0, y0, cell, nx, ny, cstart, extra,
              out):  # pragma: no cover - compiled
    """Nearest hit of each beam against the gridded segments and the loose ``extra`` ones.

    ``cseg[cstart[c]:cstart[c + 1]]`` are the segments of cell ``c`` (copied in cell order, so
    a beam reads memory sequentially).
    """
    n = ox.shape[0]
    gx1 = x0 + nx * cell
    gy1 = y0 + ny * cell
    inv = 1.0 / cell
    n_extra = extra.shape[0]
    for b in range(n):
        px = ox[b]
        py = oy[b]
        vx = dx[b]
        vy = dy[b]
        best = rmax
        for k in range(n_extra):
            t = _hit(px, py, vx, vy, extra[k, 0], extra[k, 1], extra[k, 2], extra[k, 3])
            if t < best:
                best = t
        # clip the ray to the grid box (slabs)
        t0 = 0.0
        t1 = best
        if vx != 0.0:
            ta = (x0 - px) / vx
            tb = (gx1 - px) / vx
            if ta > tb:
                ta, tb = tb, ta
            t0 = max(t0, ta)
            t1 = min(t1, tb)
        elif px < x0 or px > gx1:
            t1 = -1.0
        if vy != 0.0:
            ta = (y0 - py) / vy
            tb = (gy1 - py) / vy
            if ta > tb:
                ta, tb = tb, ta
            t0 = max(t0, ta)
            t1 = min(t1, tb)
        elif py < y0 or py > gy1:
            t1 = -1.0
        if t0 > t1:
            out[b] = best
            continue
        ix = int(np.floor((px + vx * t0 - x0) * inv))
        iy = int(np.floor((py + vy * t0 - y0) * inv))
        ix = min(max(ix, 0), nx - 1)
        iy = min(max(iy, 0), ny - 1)
        sx = 1 if vx > 0.0 else -1
        sy = 1 if vy > 0.0 else -1
        # distance to the next vertical / horizontal cell boundary, and between boundaries
        if vx > 0.0:
            tx = (x0 + (ix + 1) * cell - px) / vx
            dtx = cell / vx
        elif vx < 0.0:
            tx = (x0 + ix * cell - px) / vx
            dtx = -cell / vx
        else:
            tx = np.inf
            dtx = np.inf
        if vy > 0.0:
            ty = (y0 + (iy + 1) * cell - py) / vy
            dty = cell / vy
        elif vy < 0.0:
            ty = (y0 + iy * cell - py) / vy
            dty = -cell / vy
        else:
            ty = np.inf
            dty = np.inf
        while True:
            c = iy * nx + ix
            for q in range(cstart[c], cstart[c + 1]):
                t = _hit(px, py, vx, vy, cseg[q, 0], cseg[q, 1], cseg[q, 2], cseg[q, 3])
                if t < best:
                    best = t
            t_exit = min(tx, ty)
            if best <= t_exit or t_exit >= rmax:
                break
            if tx < ty:
                ix += sx
                tx += dtx
                if ix < 0 or ix >= nx:
                    break
            else:
                iy += sy
                ty += dty
                if iy < 0 or iy >= ny:
                    break
        out[b] = best


@njit(cache=True, nogil=True)
def cast_brute(ox, oy, dx, dy, rmax, seg, out):  # pragma: no cover - compiled
    """Every beam against every segment (compiled reference, for the benchmark)."""
    for b in range(ox.shape[0]):
        best = rmax
        for k in range(seg.shape[0]):
            t = _hit(ox[b], oy[b], dx[b], dy[b], seg[k, 0], seg[k, 1], seg[k, 2], seg[k, 3])
            if t < best:
                best = t
        out[b] = best


@njit(cache=True, nogil=True)
def points_in_polygons(px, py, verts, vstart, bbox, active, x0, y0, cell, nx, ny, cstart,
                       citems, out):  # pragma: no cover - compiled
    """``out[i] = True`` where point i lies inside an active polygon (crossing number)."""
    for i in range(px.shape[0]):
        x = px[i]
        y = py[i]
        ix = int(np.floor((x - x0) / cell))
        iy = int(np.floor((y - y0) / cell))
        if ix < 0 or iy < 0 or ix >= nx or iy >= ny:
            continue
        c = iy * nx + ix
        for q in range(cstart[c], cstart[c + 1]):
            p = citems[q]
            if not active[p]:
                continue
            if x < bbox[p, 0] or x > bbox[p, 2] or y < bbox[p, 1] or y > bbox[p, 3]:
                continue
            a = vstart[p]
            e = vstart[p + 1]
            inside = False
            j = e - 1
            for k in range(a, e):
                xk, yk = verts[k, 0], verts[k, 1]
                xj, yj = verts[j, 0], verts[j, 1]
                if (yk > y) != (yj > y):
                    xc = xk + (y - yk) * (xj - xk) / (yj - yk)
                    if x < xc:
                        inside = not inside
                j = k
            if inside:
                out[i] = True
                break


@njit(cache=True, nogil=True)
def bin_boxes(bbox, x0, y0, cell, nx, ny):  # pragma: no cover - compiled
    """CSR lists of the boxes (polygon bounding boxes) overlapping each cell."""
    m = bbox.shape[0]
    counts = np.zeros(nx * ny + 1, dtype=np.int64)
    items = np.empty(0, dtype=np.int32)
    fill = np.empty(0, dtype=np.int64)
    for rep in range(2):
        if rep == 1:
            for c in range(nx * ny):
                counts[c + 1] += counts[c]
            items = np.empty(counts[nx * ny], dtype=np.int32)
            fill = counts[:-1].copy()
        for k in range(m):
            i0 = max(0, int(np.floor((bbox[k, 0] - x0) / cell)))
            i1 = min(nx - 1, int(np.floor((bbox[k, 2] - x0) / cell)))
            j0 = max(0, int(np.floor((bbox[k, 1] - y0) / cell)))
            j1 = min(ny - 1, int(np.floor((bbox[k, 3] - y0) / cell)))
            for j in range(j0, j1 + 1):
                for i in range(i0, i1 + 1):
                    c = j * nx + i
                    if rep == 0:
                        counts[c + 1] += 1
                    else:
                        items[fill[c]] = k
                        fill[c] += 1
    return counts, items
