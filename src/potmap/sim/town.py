"""The town generator: streets, building lots, kerbs, fences, parked cars, poles and trees.

:class:`TownParams` are its parameters (presets ``town1`` and ``town2`` in
:mod:`potmap.sim.presets`, which documents them).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from ._geometry import (
    band,
    bezier2,
    ccw,
    chamfered_rect,
    convex_overlap,
    cumlen,
    interp,
    point_segment_distance,
    rect,
    regular_polygon,
    sample_boundary,
    sub_path,
    thick_segment,
)
from .world import Road, RoadNetwork

__all__ = ["TownParams"]

_TOWN_FOOTPRINTS = ("rect", "L", "notched", "stepped", "U", "T", "chamfer")


@dataclass(frozen=True)
class TownParams:
    """Parameters of the town generators (all lengths in metres).

    ``spacing_x``/``spacing_y`` are the distances between neighbouring junctions (centreline
    to centreline); a block between kerbs is ``spacing - street_width`` wide. Ranges are
    ``(low, high)`` pairs sampled uniformly.
    """

    spacing_x: tuple[float, ...] = (70.0, 70.0, 70.0, 70.0)
    spacing_y: tuple[float, ...] = (70.0, 70.0, 70.0, 70.0)
    margin: float = 26.0
    street_width: float = 14.0
    lane_width: float = 3.5
    sidewalk_width: float = 4.0
    kerb_width: float = 0.3
    kerb_height: float = 0.15
    setback: tuple[float, float] = (1.0, 5.0)
    frontage: tuple[float, float] = (12.0, 28.0)
    depth: tuple[float, float] = (12.0, 22.0)
    lot_gap: tuple[float, float] = (1.5, 8.0)
    footprints: tuple[str, ...] = ("rect", "L", "notched", "stepped")
    building_height: tuple[float, float] = (8.0, 30.0)
    infill: float = 0.3
    fence_prob: float = 0.6
    fence_height: float = 1.2
    tree_spacing: float = 9.0
    tree_prob: float = 0.85
    tree_radius: tuple[float, float] = (0.2, 0.45)
    tree_sides: int = 12
    pole_spacing: float = 25.0
    pole_radius: float = 0.12
    parked_car_prob: float = 0.5
    car_length: float = 4.5
    car_width: float = 1.9
    t_junctions: int = 0
    curved_roads: int = 0
    perimeter_wall: bool = True
    speed: float = 8.0
    dt: float = 0.1


# ----------------------------------------------------------------------------- towns
class _Placer:
    """Keeps placed convex footprints and rejects overlaps."""

    def __init__(self) -> None:
        self.hulls: list[np.ndarray] = []
        self.boxes = np.zeros((0, 4))

    def free(self, hull: np.ndarray, gap: float) -> bool:
        lo, hi = hull.min(0) - gap, hull.max(0) + gap
        if len(self.hulls):
            b = self.boxes
            cand = np.nonzero((b[:, 0] <= hi[0]) & (b[:, 2] >= lo[0]) & (b[:, 1] <= hi[1])
                              & (b[:, 3] >= lo[1]))[0]
            for i in cand:
                if convex_overlap(hull, self.hulls[i], gap):
                    return False
        return True

    def add(self, hull: np.ndarray) -> None:
        self.hulls.append(hull)
        lo, hi = hull.min(0), hull.max(0)
        self.boxes = np.vstack([self.boxes, [lo[0], lo[1], hi[0], hi[1]]])


def _footprint(style: str, f: float, d: float, rng) -> np.ndarray:
    """A building outline in lot coordinates: u across the frontage, v from the front (0) back."""
    a = 0.5 * f
    U = rng.uniform
    if style == "rect":
        pts = [(-a, 0), (a, 0), (a, d), (-a, d)]
    elif style == "L":
        cx, cy = U(0.35, 0.65) * f, U(0.35, 0.65) * d
        pts = [(-a, 0), (a, 0), (a, cy), (-a + cx, cy), (-a + cx, d), (-a, d)]
    elif style == "notched":
        w, n, c = U(0.2, 0.35) * f, U(0.1, 0.25) * d, U(-0.2, 0.2) * f
        pts = [(-a, 0), (c - w / 2, 0), (c - w / 2, n), (c + w / 2, n), (c + w / 2, 0), (a, 0),
               (a, d), (-a, d)]
    elif style == "stepped":
        b, s = U(-0.25, 0.3) * f, U(0.15, 0.35) * d
        pts = [(-a, 0), (b, 0), (b, s), (a, s), (a, d), (-a, d)]
    elif style == "U":
        w1, w2, c = U(0.25, 0.35) * f, U(0.25, 0.35) * f, U(0.35, 0.6) * d
        pts = [(-a, 0), (a, 0), (a, d), (a - w1, d), (a - w1, c), (-a + w2, c), (-a + w2, d),
               (-a, d)]
    elif style == "T":
        w, c = U(0.35, 0.6) * f, U(0.35, 0.6) * d
        pts = [(-a, 0), (a, 0), (a, c), (w / 2, c), (w / 2, d), (-w / 2, d), (-w / 2, c),
               (-a, c)]
    else:  # chamfer
        c = U(0.2, 0.4) * min(f, d)
        pts = [(-a, 0), (a - c, 0), (a, c), (a, d), (-a, d)]
    out = np.array(pts, dtype=np.float64)
    if rng.random() < 0.5:
        out[:, 0] = -out[:, 0]
        out = out[::-1].copy()
    return out


def _grid_network(p: TownParams, rng) -> tuple[RoadNetwork, float, float]:
    xs = p.margin + np.concatenate([[0.0], np.cumsum(p.spacing_x)])
    ys = p.margin + np.concatenate([[0.0], np.cumsum(p.spacing_y)])
    W, H = float(xs[-1] + p.margin), float(ys[-1] + p.margin)
    nx, ny = len(xs), len(ys)
    idx = {(i, j): j * nx + i for j in range(ny) for i in range(nx)}
    nodes = np.array([[xs[i], ys[j]] for j in range(ny) for i in range(nx)])
    edges: dict[frozenset, np.ndarray] = {}
    for j in range(ny):
        for i in range(nx):
            if i + 1 < nx:
                edges[frozenset((idx[i, j], idx[i + 1, j]))] = None  # type: ignore[assignment]
            if j + 1 < ny:
                edges[frozenset((idx[i, j], idx[i, j + 1]))] = None  # type: ignore[assignment]
    removed: set[int] = set()
    curves = []
    corners = [((nx - 1, ny - 1), (nx - 2, ny - 1), (nx - 1, ny - 2)),
               ((0, 0), (1, 0), (0, 1)),
               ((0, ny - 1), (1, ny - 1), (0, ny - 2)),
               ((nx - 1, 0), (nx - 2, 0), (nx - 1, 1))]
    if nx >= 3 and ny >= 3:
        for k in range(p.curved_roads):
            c, a, b = (idx[v] for v in corners[k])
            edges.pop(frozenset((c, a)), None)
            edges.pop(frozenset((c, b)), None)
            removed.add(c)
            curves.append((a, b, bezier2(nodes[a], nodes[c], nodes[b], 32)))

    def degree(n):
        return sum(1 for e in edges if n in e) + sum(1 for a, b, _ in curves if n in (a, b))

    def connected():
        live = [n for n in range(len(nodes)) if n not in removed]
        adj: dict[int, list[int]] = {n: [] for n in live}
        for e in edges:
            a, b = tuple(e)
            adj[a].append(b)
            adj[b].append(a)
        for a, b, _ in curves:
            adj[a].append(b)
            adj[b].append(a)
        seen = {live[0]}
        dq = deque([live[0]])
        while dq:
            u = dq.popleft()
            for v in adj[u]:
                if v not in seen:
                    seen.add(v)
                    dq.append(v)
        return len(seen) == len(live)

    done = 0
    touched: set[int] = set()
    cands = [e for e in edges if all(degree(n) == 4 for n in e)]
    order = rng.permutation(len(cands))
    for k in order:
        if done >= p.t_junctions:
            break
        e = cands[int(k)]
        if e & touched or e not in edges:
            continue
        edges.pop(e)
        if connected():
            touched |= e
            done += 1
        else:
            edges[e] = None  # type: ignore[assignment]
    keep = [n for n in range(len(nodes)) if n not in removed]
    remap = {n: i for i, n in enumerate(keep)}
    roads = []
    for e in sorted(edges, key=lambda e: tuple(sorted(e))):
        a, b = sorted(e)
        roads.append(Road(remap[a], remap[b], np.vstack([nodes[a], nodes[b]]), p.street_width))
    for a, b, cl in curves:
        roads.append(Road(remap[a], remap[b], cl, p.street_width))
    hw = 0.5 * p.street_width
    net = RoadNetwork(nodes[keep], roads, trim=np.full(len(keep), hw))
    return net, W, H


def _make_town(p: TownParams, rng):
    net, W, H = _grid_network(p, rng)
    hw = 0.5 * p.street_width
    polys: list[np.ndarray] = []
    kinds: list[str] = []
    heights: list[float] = []

    def add(poly, kind, h):
        polys.append(ccw(np.asarray(poly, dtype=np.float64)))
        kinds.append(kind)
        heights.append(float(h))

    cl_all = net.centerline_segments()
    owner = np.concatenate([np.full(len(r.centerline) - 1, i) for i, r in enumerate(net.roads)])
    placer = _Placer()
    front = hw + p.sidewalk_width
    inner = (0.6, 0.6, W - 0.6, H - 0.6)

    def in_map(pts):
        return bool(((pts[:, 0] > inner[0]) & (pts[:, 0] < inner[2]) & (pts[:, 1] > inner[1])
                     & (pts[:, 1] < inner[3])).all())

    def lot_ok(hull, min_dist):
        pts = sample_boundary(hull, 2.5)
        return in_map(pts) and point_segment_distance(pts, cl_all).min() >= min_dist

    trees: list[tuple[float, float, float]] = []
    for ri, road in enumerate(net.roads):
        cl = road.centerline
        cum = cumlen(cl)
        ln = float(cum[-1])
        others = cl_all[owner != ri]
        for side in (1.0, -1.0):
            def frame(s, cl=cl, cum=cum, side=side):
                pt, t = interp(cl, cum, np.array([s]))
                pt, t = pt[0], t[0]
                n = side * np.array([-t[1], t[0]])
                return pt, t, n

            # kerb
            seg = sub_path(cl, hw, ln - hw)
            if len(seg) >= 2:
                add(band(seg, side * hw, side * (hw + p.kerb_width)), "kerb", p.kerb_height)
            # buildings along the frontage, fences in the gaps
            s = front + rng.uniform(0.0, 4.0)
            last_end = None
            while s < ln - front:
                f = rng.uniform(*p.frontage)
                d = rng.uniform(*p.depth)
                sb = rng.uniform(*p.setback)
                if s + f > ln - front:
                    f = ln - front - s
                    if f < p.frontage[0] * 0.6:
                        break
                pt, t, n = frame(s + 0.5 * f)
                off = front + sb
                hull = np.array([pt - 0.5 * f * t + off * n, pt + 0.5 * f * t + off * n,
                                 pt + 0.5 * f * t + (off + d) * n, pt - 0.5 * f * t + (off + d) * n])
                hull = ccw(hull)
                if lot_ok(hull, front + 0.3) and placer.free(hull, 1.0):
                    loc = _footprint(p.footprints[int(rng.integers(len(p.footprints)))], f, d,
                                     rng)
                    world_pts = pt + loc[:, :1] * t + (off + loc[:, 1:]) * n
                    add(world_pts, "building", rng.uniform(*p.building_height))
                    placer.add(hull)
                    if sb > 1.2 and f > 6.0 and rng.random() < 0.5 * p.fence_prob:
                        # a front-garden fence along the lot with a gate in it
                        g = s + rng.uniform(0.3, 0.7) * f
                        fo = front + 0.25
                        for a_, b_ in ((s + 0.4, g - 0.6), (g + 0.6, s + f - 0.4)):
                            if b_ - a_ > 0.5:
                                fpath = sub_path(cl, a_, b_)
                                if len(fpath) >= 2:
                                    add(band(fpath, side * fo, side * (fo + 0.06)), "fence",
                                        p.fence_height)
                    if last_end is not None and s - last_end > 2.0 and rng.random() < p.fence_prob:
                        fpath = sub_path(cl, last_end + 0.3, s - 0.3)
                        fo = front + 0.25
                        if len(fpath) >= 2:
                            fence = band(fpath, side * fo, side * (fo + 0.06))
                            if lot_ok(fence, front + 0.1) and placer.free(fence, 0.2):
                                add(fence, "fence", p.fence_height)
                                placer.add(fence)
                            # a side fence back along the lot line
                            m = 0.5 * (last_end + s)
                            pm, tm, nm = frame(m)
                            side_f = thick_segment(pm + (fo + 0.06) * nm,
                                                   pm + (fo + rng.uniform(6, 14)) * nm, 0.06)
                            if lot_ok(side_f, front) and placer.free(side_f, 0.2):
                                add(side_f, "fence", p.fence_height)
                                placer.add(side_f)
                    last_end = s + f
                    s += f + rng.uniform(*p.lot_gap)
                else:
                    s += 2.0
            # trees on the sidewalk
            s = hw + p.sidewalk_width + rng.uniform(0.5, 3.0)
            while s < ln - hw - p.sidewalk_width:
                pt, t, n = frame(s)
                c = pt + (hw + p.kerb_width + 0.9) * n
                r = rng.uniform(*p.tree_radius)
                if rng.random() < p.tree_prob and in_map(c[None]) and point_segment_distance(
                        c[None], others).min() >= hw + p.sidewalk_width:
                    add(regular_polygon(c[0], c[1], r, p.tree_sides, rng.uniform(0, np.pi)),
                        "tree", rng.uniform(4.0, 12.0))
                    trees.append((c[0], c[1], r))
                s += p.tree_spacing + rng.uniform(-1.0, 1.0)
            # poles (street lights) half-way between trees
            s = hw + p.sidewalk_width + 0.5 * p.pole_spacing * rng.uniform(0.2, 1.0)
            tr = np.array(trees).reshape(-1, 3)
            while s < ln - hw - 1.0:
                pt, t, n = frame(s)
                c = pt + (hw + p.kerb_width + 0.35) * n
                ok = point_segment_distance(c[None], others).min() >= hw + 0.5
                if len(tr):
                    ok = ok and bool((np.hypot(tr[:, 0] - c[0], tr[:, 1] - c[1])
                                      > tr[:, 2] + p.pole_radius + 0.3).all())
                if ok and in_map(c[None]):
                    add(regular_polygon(c[0], c[1], p.pole_radius, 8), "pole", 6.0)
                s += p.pole_spacing
            # parked cars along the kerb, inside the road
            s = front + 3.0 + rng.uniform(0.0, 3.0)
            while s < ln - front - 3.0:
                if rng.random() < p.parked_car_prob:
                    pt, t, n = frame(s + 0.5 * p.car_length)
                    c = pt + (hw - 0.25 - 0.5 * p.car_width) * n
                    yaw = float(np.arctan2(t[1], t[0])) + (0.0 if side < 0 else np.pi)
                    car = chamfered_rect(c[0], c[1], p.car_length * rng.uniform(0.9, 1.08),
                                         p.car_width * rng.uniform(0.92, 1.03),
                                         yaw + rng.normal(0, 0.02), 0.35)
                    if point_segment_distance(car, others).min() >= hw + 0.5:
                        add(car, "parked_car", 1.5)
                s += p.car_length + rng.uniform(0.8, 3.0)
    # infill buildings in the block interiors
    n_try = int(p.infill * W * H / 1000.0)
    for _ in range(n_try):
        f, d = rng.uniform(*p.frontage), rng.uniform(*p.depth)
        c = rng.uniform([0, 0], [W, H])
        yaw = float(rng.choice([0.0, np.pi / 2])) + rng.normal(0, 0.05)
        hull = rect(c[0], c[1], f, d, yaw)
        if lot_ok(hull, front + 2.0) and placer.free(hull, 2.0):
            loc = _footprint(p.footprints[int(rng.integers(len(p.footprints)))], f, d, rng)
            loc = loc - np.array([0.0, 0.5 * d])
            cs, sn = np.cos(yaw), np.sin(yaw)
            pts = np.column_stack([c[0] + cs * loc[:, 0] - sn * loc[:, 1],
                                   c[1] + sn * loc[:, 0] + cs * loc[:, 1]])
            add(pts, "building", rng.uniform(*p.building_height))
            placer.add(hull)
    if p.perimeter_wall:
        t = 0.4
        for a, b in (((0, t / 2), (W, t / 2)), ((W - t / 2, 0), (W - t / 2, H)),
                     ((W, H - t / 2), (0, H - t / 2)), ((t / 2, H), (t / 2, 0))):
            add(thick_segment(a, b, t), "wall", 3.0)
    return polys, kinds, heights, (0.0, 0.0, W, H), net
