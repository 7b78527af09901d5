"""The indoor generator: corridors with rooms, doors and furniture.

:class:`IndoorParams` are its parameters (preset ``indoor`` in :mod:`potmap.sim.presets`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._geometry import (
    ccw,
    convex_overlap,
    point_segment_distance,
    rect,
    regular_polygon,
    sample_boundary,
    thick_segment,
)
from .world import Road, RoadNetwork

__all__ = ["IndoorParams"]


@dataclass(frozen=True)
class IndoorParams:
    """Parameters of the indoor (office floor) generator (lengths in metres)."""

    width: float = 44.0
    height: float = 30.0
    room_depth: float = 6.5
    corridor_width: float = 2.0
    room_width: tuple[float, float] = (4.0, 8.0)
    door_width: float = 0.9
    wall_thickness: float = 0.15
    outer_wall_thickness: float = 0.3
    wall_height: float = 2.7
    cross_corridors: int = 1
    furniture: tuple[int, int] = (1, 4)
    room_visit_prob: float = 0.35
    speed: float = 1.0
    dt: float = 0.2

# ----------------------------------------------------------------------------- indoor
def _partition(length: float, lo: float, hi: float, rng) -> list[float]:
    """Widths in [lo, hi] that add up to ``length`` (one room if it is shorter than lo)."""
    if length < lo:
        return [length]
    n_min = int(np.ceil(length / hi - 1e-9))
    n_max = max(n_min, int(np.floor(length / lo + 1e-9)))
    n = int(rng.integers(n_min, n_max + 1))
    w = np.full(n, length / n)
    for _ in range(4 * n):
        i, j = rng.integers(n, size=2)
        if i == j:
            continue
        dlt = rng.uniform(-0.25, 0.25) * length / n
        if lo <= w[i] + dlt <= hi and lo <= w[j] - dlt <= hi:
            w[i] += dlt
            w[j] -= dlt
    return w.tolist()


def _union(intervals: list[tuple[float, float]]) -> list[list[float]]:
    out: list[list[float]] = []
    for a, b in sorted(intervals):
        if out and a <= out[-1][1] + 1e-9:
            out[-1][1] = max(out[-1][1], b)
        else:
            out.append([a, b])
    return out


def _make_indoor(p: IndoorParams, rng):
    W, H, d, cw = p.width, p.height, p.room_depth, p.corridor_width
    lo_w, hi_w = p.room_width
    polys: list[np.ndarray] = []
    kinds: list[str] = []
    heights: list[float] = []

    def add(poly, kind, h):
        polys.append(ccw(np.asarray(poly, dtype=np.float64)))
        kinds.append(kind)
        heights.append(float(h))

    # rooms: (x0, y0, x1, y1, door side) with door side in "N","S","E","W" or None (closed)
    rooms: list[tuple[float, float, float, float, str | None]] = []
    x = d
    for wdt in _partition(W - 2 * d, lo_w, hi_w, rng):
        rooms.append((x, 0.0, x + wdt, d, "N"))
        x += wdt
    x = d
    for wdt in _partition(W - 2 * d, lo_w, hi_w, rng):
        rooms.append((x, H - d, x + wdt, H, "S"))
        x += wdt
    y = d
    for hgt in _partition(H - 2 * d, lo_w, hi_w, rng):
        rooms.append((0.0, y, d, y + hgt, "E"))
        y += hgt
    y = d
    for hgt in _partition(H - 2 * d, lo_w, hi_w, rng):
        rooms.append((W - d, y, W, y + hgt, "W"))
        y += hgt
    for cx0, cy0 in ((0, 0), (W - d, 0), (0, H - d), (W - d, H - d)):
        rooms.append((cx0, cy0, cx0 + d, cy0 + d, None))  # stair / service cores
    ci0, ci1 = d + cw, W - d - cw  # core x range
    cj0, cj1 = d + cw, H - d - cw  # core y range
    n_cross = p.cross_corridors
    core_w = (ci1 - ci0 - n_cross * cw) / (n_cross + 1)
    cross_x = [ci0 + (k + 1) * core_w + k * cw + 0.5 * cw for k in range(n_cross)]
    two_rows = (cj1 - cj0) >= 2 * lo_w
    ymid = 0.5 * (cj0 + cj1) if two_rows else cj1
    for k in range(n_cross + 1):
        xa = ci0 + k * (core_w + cw)
        xb = xa + core_w
        x = xa
        for wdt in _partition(xb - xa, lo_w, hi_w, rng):
            rooms.append((x, cj0, x + wdt, ymid, "S"))
            x += wdt
        if two_rows:
            x = xa
            for wdt in _partition(xb - xa, lo_w, hi_w, rng):
                rooms.append((x, ymid, x + wdt, cj1, "N"))
                x += wdt

    # walls: union of room edges per line, minus the doorways
    lines: dict[tuple[str, float], list[tuple[float, float]]] = {}
    doors: dict[tuple[str, float], list[tuple[float, float]]] = {}
    door_info = []  # (door point, outward normal into the corridor, room index)
    dw = p.door_width
    for ri, (x0, y0, x1, y1, side) in enumerate(rooms):
        lines.setdefault(("h", round(y0, 9)), []).append((x0, x1))
        lines.setdefault(("h", round(y1, 9)), []).append((x0, x1))
        lines.setdefault(("v", round(x0, 9)), []).append((y0, y1))
        lines.setdefault(("v", round(x1, 9)), []).append((y0, y1))
        if side is None:
            continue
        if side in ("N", "S"):
            u = rng.uniform(x0 + 0.3 + dw / 2, x1 - 0.3 - dw / 2)
            yy = y1 if side == "N" else y0
            doors.setdefault(("h", round(yy, 9)), []).append((u - dw / 2, u + dw / 2))
            door_info.append((np.array([u, yy]), np.array([0.0, 1.0 if side == "N" else -1.0]),
                              ri))
        else:
            u = rng.uniform(y0 + 0.3 + dw / 2, y1 - 0.3 - dw / 2)
            xx = x1 if side == "E" else x0
            doors.setdefault(("v", round(xx, 9)), []).append((u - dw / 2, u + dw / 2))
            door_info.append((np.array([xx, u]), np.array([1.0 if side == "E" else -1.0, 0.0]),
                              ri))
    for (orient, c), ivs in sorted(lines.items()):
        outer = (orient == "h" and (abs(c) < 1e-9 or abs(c - H) < 1e-9)) or (
            orient == "v" and (abs(c) < 1e-9 or abs(c - W) < 1e-9))
        th = p.outer_wall_thickness if outer else p.wall_thickness
        pieces = _union(ivs)
        for gap in sorted(doors.get((orient, c), [])):
            nxt = []
            for a, b in pieces:
                if gap[1] <= a or gap[0] >= b:
                    nxt.append([a, b])
                    continue
                if gap[0] > a:
                    nxt.append([a, gap[0]])
                if gap[1] < b:
                    nxt.append([gap[1], b])
            pieces = nxt
        for a, b in pieces:
            if b - a < 1e-6:
                continue
            pa, pb = ((a, c), (b, c)) if orient == "h" else ((c, a), (c, b))
            add(thick_segment(pa, pb, th, extend=th / 2), "wall", p.wall_height)

    # corridor network
    xl, xr = d + cw / 2, W - d - cw / 2
    yb, yt = d + cw / 2, H - d - cw / 2
    pts: list[np.ndarray] = []
    trims: list[float] = []

    def node(pt, trim):
        pt = np.asarray(pt, dtype=np.float64)
        for i, q in enumerate(pts):
            if np.hypot(*(q - pt)) < 0.3:
                return i
        pts.append(pt)
        trims.append(trim)
        return len(pts) - 1

    corner = [node((xl, yb), 0.7), node((xr, yb), 0.7), node((xr, yt), 0.7), node((xl, yt), 0.7)]
    line_nodes: dict[str, list[int]] = {"b": [corner[0], corner[1]], "t": [corner[3], corner[2]],
                                        "l": [corner[0], corner[3]], "r": [corner[1], corner[2]]}
    for xc in cross_x:
        line_nodes["b"].append(node((xc, yb), 0.7))
        line_nodes["t"].append(node((xc, yt), 0.7))
    stubs = []
    for dp, nrm, ri in door_info:
        x0, y0, x1, y1, _ = rooms[ri]
        centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
        if nrm[1] != 0:  # door in a horizontal wall: corridor line below or above
            ycor = yb if abs(dp[1] - yb) < cw else yt
            key = "b" if ycor == yb else "t"
            cp = np.array([dp[0], ycor])
        else:
            xcor = xl if abs(dp[0] - xl) < cw else xr
            key = "l" if xcor == xl else "r"
            cp = np.array([xcor, dp[1]])
        ni = node(cp, 0.5)
        line_nodes[key].append(ni)
        stubs.append((ni, np.vstack([cp, dp, centre]), ri))
    roads: list[Road] = []
    P = np.array(pts)
    for key, ids in line_nodes.items():
        ax = 0 if key in ("b", "t") else 1
        ids = sorted(set(ids), key=lambda i: P[i, ax])
        for a, b in zip(ids[:-1], ids[1:], strict=True):
            roads.append(Road(a, b, np.vstack([P[a], P[b]]), cw, "corridor"))
    for xc in cross_x:
        a, b = node((xc, yb), 0.7), node((xc, yt), 0.7)
        roads.append(Road(a, b, np.vstack([P[a], P[b]]), cw, "corridor"))
    room_nodes = {}
    for ni, cl, ri in stubs:
        rn = len(pts)
        pts.append(cl[-1])
        trims.append(0.0)
        room_nodes[ri] = rn
        roads.append(Road(ni, rn, cl, dw, "door"))
    net = RoadNetwork(np.array(pts), roads, trim=np.array(trims))

    # furniture along the room walls, clear of the walk from the door to the room centre
    items = [("desk", 1.4, 0.7, 0.75), ("cabinet", 0.9, 0.45, 1.9), ("shelf", 1.8, 0.35, 2.0),
             ("sofa", 1.9, 0.85, 0.8), ("table", 1.0, 1.0, 0.75), ("plant", 0.5, 0.5, 1.0)]
    half = p.wall_thickness / 2
    for dp, nrm, ri in door_info:
        x0, y0, x1, y1, _ = rooms[ri]
        ix0, iy0, ix1, iy1 = x0 + half, y0 + half, x1 - half, y1 - half
        centre = np.array([(x0 + x1) / 2, (y0 + y1) / 2])
        walk = np.array([[dp[0], dp[1], centre[0], centre[1]]])
        placed: list[np.ndarray] = []
        n_items = int(rng.integers(p.furniture[0], p.furniture[1] + 1))
        for _ in range(n_items):
            for _try in range(25):
                name, L, D, h = items[int(rng.integers(len(items)))]
                if name in ("table", "plant"):
                    c = rng.uniform([ix0 + L, iy0 + L], [ix1 - L, iy1 - L])
                    poly = regular_polygon(c[0], c[1], L / 2, 10 if name == "table" else 8,
                                           rng.uniform(0, 1))
                else:
                    wall = int(rng.integers(4))
                    if wall in (0, 1):  # south / north wall, item along x
                        u = rng.uniform(ix0 + L / 2 + 0.05, ix1 - L / 2 - 0.05)
                        v = iy0 + 0.03 + D / 2 if wall == 0 else iy1 - 0.03 - D / 2
                        poly = rect(u, v, L, D, 0.0)
                    else:  # west / east wall, item along y
                        u = rng.uniform(iy0 + L / 2 + 0.05, iy1 - L / 2 - 0.05)
                        v = ix0 + 0.03 + D / 2 if wall == 2 else ix1 - 0.03 - D / 2
                        poly = rect(v, u, L, D, np.pi / 2)
                inside = ((poly[:, 0] > ix0) & (poly[:, 0] < ix1) & (poly[:, 1] > iy0)
                          & (poly[:, 1] < iy1)).all()
                if not inside:
                    continue
                bnd = sample_boundary(poly, 0.2)
                if point_segment_distance(bnd, walk).min() < 0.6:
                    continue
                if np.hypot(*(bnd - centre).T).min() < 0.9:
                    continue
                if np.hypot(*(bnd - dp).T).min() < dw / 2 + 0.6:
                    continue
                if any(convex_overlap(poly, q, 0.3) for q in placed):
                    continue
                placed.append(poly)
                add(poly, "furniture", h)
                break
    t = p.outer_wall_thickness
    return polys, kinds, heights, (-t, -t, W + t, H + t), net
