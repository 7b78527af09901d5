"""Seeded procedural worlds: ``town1``, ``town2`` and ``indoor``.

* ``town1`` — like CARLA Town 1: a regular 5 x 5 grid of junctions 70 m apart (blocks of
  56 m between kerbs), straight 14 m streets, 332 m x 332 m. Buildings with
  irregular footprints (rectangles, L-shapes, notched and stepped fronts) set back from the
  sidewalk, fences in the gaps, trees and poles on the sidewalks, cars parked along the kerbs,
  a perimeter wall.
* ``town2`` — like CARLA Town 2: blocks of different sizes (48 to 90 m), narrower 12 m
  streets, three T-junctions, a curved road round one corner and smaller houses (U- and
  T-shaped, chamfered) closer together.
* ``indoor`` — an office floor, 44 m x 30 m: a ring corridor 2 m wide with a cross corridor,
  rooms 4-8 m wide along the facade and in the core, 0.9 m doorways, closed stair cores in the
  corners and furniture (desks, cabinets, shelves, tables, sofas, plants) along the walls.

:func:`make_world` builds one from a name, a seed and any parameter overrides; the same
arguments always give the same world.
"""

from __future__ import annotations

import dataclasses
import functools
from collections import deque
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from .._validation import check_int, check_positive
from ..errors import ValidationError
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
from .world import Road, RoadNetwork, World

__all__ = ["TownParams", "IndoorParams", "PRESETS", "make_world", "preset_params"]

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


_TOWN2 = TownParams(
    spacing_x=(52.0, 88.0, 64.0, 80.0), spacing_y=(70.0, 48.0, 90.0, 60.0), margin=20.0,
    street_width=12.0, lane_width=3.25, sidewalk_width=3.5, setback=(0.5, 3.0),
    frontage=(8.0, 16.0), depth=(8.0, 15.0), lot_gap=(1.0, 5.0),
    footprints=("rect", "L", "U", "T", "chamfer"), building_height=(5.0, 14.0), infill=0.5,
    fence_prob=0.7, tree_spacing=11.0, tree_prob=0.7, parked_car_prob=0.35, t_junctions=3,
    curved_roads=1, speed=7.0)

#: name -> default parameters
PRESETS: dict[str, Any] = {"town1": TownParams(), "town2": _TOWN2, "indoor": IndoorParams()}


def preset_params(name: str, **overrides) -> TownParams | IndoorParams:
    """The parameters of preset ``name`` with ``overrides`` applied (and checked)."""
    if name not in PRESETS:
        raise ValidationError(f"world must be one of {tuple(PRESETS)}, got {name!r}")
    base = PRESETS[name]
    names = {f.name: f for f in fields(base)}
    clean: dict[str, Any] = {}
    for k, v in overrides.items():
        if k not in names:
            raise ValidationError(
                f"unknown parameter {k!r} for world {name!r}; allowed: {sorted(names)}")
        default = getattr(base, k)
        clean[k] = _coerce(k, v, default)
    p = dataclasses.replace(base, **clean)
    _check_params(p)
    return p


def _coerce(k: str, v: Any, default: Any) -> Any:
    if isinstance(default, bool):
        if not isinstance(v, (bool, np.bool_)):
            raise ValidationError(f"{k} must be True or False, got {v!r}")
        return bool(v)
    if isinstance(default, tuple):
        if isinstance(v, (str, bytes)) or not hasattr(v, "__len__"):
            raise ValidationError(f"{k} must be a sequence like {default!r}, got {v!r}")
        if k == "footprints":
            out = tuple(str(x) for x in v)
            bad = [x for x in out if x not in _TOWN_FOOTPRINTS]
            if bad or not out:
                raise ValidationError(
                    f"footprints must be a non-empty subset of {_TOWN_FOOTPRINTS}, got {v!r}")
            return out
        if isinstance(default[0], int) and not isinstance(default[0], bool):
            return tuple(check_int(k, x, minimum=0) for x in v)
        return tuple(check_positive(k, x, strict=False) for x in v)
    if isinstance(default, int):
        return check_int(k, v, minimum=0)
    return check_positive(k, v, strict=False)


def _check_range(name: str, r: tuple, positive: bool = True) -> None:
    if len(r) != 2 or r[0] > r[1] or (positive and r[0] <= 0):
        raise ValidationError(
            f"{name} must be a (low, high) pair with {'0 < ' if positive else ''}low <= high, "
            f"got {r!r}")


def _check_params(p) -> None:
    if isinstance(p, TownParams):
        for k in ("spacing_x", "spacing_y"):
            s = getattr(p, k)
            if len(s) < 1:
                raise ValidationError(f"{k} must have at least one spacing, got {s!r}")
            if min(s) < 2 * (p.street_width + p.sidewalk_width):
                raise ValidationError(
                    f"{k} must be >= 2 * (street_width + sidewalk_width) = "
                    f"{2 * (p.street_width + p.sidewalk_width):.3g} m, got {s!r}")
        for k in ("street_width", "lane_width", "sidewalk_width", "kerb_width", "kerb_height",
                  "car_length", "car_width", "tree_spacing", "pole_spacing", "pole_radius",
                  "fence_height", "speed", "dt", "margin"):
            if not getattr(p, k) > 0:
                raise ValidationError(f"{k} must be > 0, got {getattr(p, k)!r}")
        if p.lane_width * 2 > p.street_width:
            raise ValidationError(
                f"lane_width must be <= street_width / 2 = {p.street_width / 2:.3g}, "
                f"got {p.lane_width!r}")
        for k in ("setback", "lot_gap"):
            _check_range(k, getattr(p, k), positive=False)
        for k in ("frontage", "depth", "building_height", "tree_radius"):
            _check_range(k, getattr(p, k))
        for k in ("fence_prob", "tree_prob", "parked_car_prob"):
            if not 0 <= getattr(p, k) <= 1:
                raise ValidationError(f"{k} must be in [0, 1], got {getattr(p, k)!r}")
        if p.curved_roads > 4:
            raise ValidationError(f"curved_roads must be in 0..4, got {p.curved_roads!r}")
        if p.tree_sides < 3:
            raise ValidationError(f"tree_sides must be >= 3, got {p.tree_sides!r}")
    else:
        for k in ("width", "height", "room_depth", "corridor_width", "door_width",
                  "wall_thickness", "outer_wall_thickness", "wall_height", "speed", "dt"):
            if not getattr(p, k) > 0:
                raise ValidationError(f"{k} must be > 0, got {getattr(p, k)!r}")
        _check_range("room_width", p.room_width)
        if p.furniture[0] > p.furniture[1] or len(p.furniture) != 2:
            raise ValidationError(f"furniture must be a (low, high) pair, got {p.furniture!r}")
        if p.door_width + 0.6 > p.room_width[0]:
            raise ValidationError(
                f"door_width must be <= room_width[0] - 0.6 = {p.room_width[0] - 0.6:.3g}, "
                f"got {p.door_width!r}")
        if p.corridor_width < 0.8:
            raise ValidationError(f"corridor_width must be >= 0.8, got {p.corridor_width!r}")
        core_h = p.height - 2 * (p.room_depth + p.corridor_width)
        core_w = p.width - 2 * (p.room_depth + p.corridor_width) - p.cross_corridors * (
            p.corridor_width)
        if core_h < p.room_width[0] or core_w < p.room_width[0] * (p.cross_corridors + 1):
            raise ValidationError(
                f"width={p.width!r} x height={p.height!r} is too small for rooms of depth "
                f"{p.room_depth!r} around a {p.corridor_width!r} m ring corridor with "
                f"{p.cross_corridors} cross corridor(s)")
        if not 0 <= p.room_visit_prob:
            raise ValidationError(f"room_visit_prob must be >= 0, got {p.room_visit_prob!r}")


def make_world(name: str = "town1", seed: int = 0, *, dynamic: int = 0,
               horizon: float = 600.0, **overrides) -> World:
    """Generate the preset world ``name`` with ``seed`` (and ``dynamic`` moving agents).

    Parameters
    ----------
    name : {"town1", "town2", "indoor"}
    seed : int
        The same seed (and parameters) always gives the same world.
    dynamic : int
        Number of moving agents (cars and pedestrians in towns, pedestrians indoors).
    horizon : float
        Seconds of motion planned for the agents.
    **overrides
        Any field of :class:`TownParams` (towns) or :class:`IndoorParams` (indoor).

    Returns
    -------
    World

    Examples
    --------
    >>> w = make_world("town1", seed=0)
    >>> w.n_segments > 5000
    True
    >>> make_world("indoor", seed=3, room_width=(5.0, 7.0)).name
    'indoor'
    """
    if not isinstance(name, str):
        raise ValidationError(f"world must be one of {tuple(PRESETS)}, got {name!r}")
    seed = check_int("seed", seed, minimum=0)
    dynamic = check_int("dynamic", dynamic, minimum=0)
    horizon = check_positive("horizon", horizon)
    p = preset_params(name, **overrides)
    polys, kinds, heights, bounds, net = _generate(p, seed)
    params = _jsonable(dataclasses.asdict(p))
    world = World(polys, kinds, heights, bounds=bounds, roads=net, name=name, seed=seed,
                  params=params, horizon=horizon)
    if dynamic:
        from .agents import make_agents

        for a in make_agents(world, dynamic, np.random.default_rng([seed, 2]), horizon=horizon):
            world.add_agent(a)
    return world


@functools.lru_cache(maxsize=8)
def _generate(p: TownParams | IndoorParams, seed: int):
    """The static geometry of a preset (deterministic, so cached; arrays are read-only)."""
    rng = np.random.default_rng(seed)
    if isinstance(p, TownParams):
        polys, kinds, heights, bounds, net = _make_town(p, rng)
    else:
        polys, kinds, heights, bounds, net = _make_indoor(p, rng)
    for a in polys:
        a.setflags(write=False)
    return tuple(polys), tuple(kinds), tuple(heights), bounds, net


def _jsonable(d: dict) -> dict:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}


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
