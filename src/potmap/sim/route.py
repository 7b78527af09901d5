"""Routes: poses at a fixed rate along the road (or corridor) network.

A vehicle route is a random drive over the world's :class:`~potmap.sim.world.RoadNetwork`:
it keeps to the lane on the right of the centreline (``lane_offset < 0``), leaves a road
``trim`` metres before each junction and turns into the next road along a smooth curve
(a quadratic Bezier whose control point is where the two lanes' lines meet). It never turns
back unless it reaches a dead end (a room, indoors, where a walker turns on the spot).

Poses are sampled every ``speed * dt`` metres of path; the heading is the direction of travel.
Every pose must lie inside the map and outside every static polygon, or
:class:`~potmap.errors.ValidationError` says which pose left the map.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from .._validation import UNSET, check_int, check_positive, check_random_state, renamed_keyword
from ..errors import ValidationError
from ._geometry import bezier2, cumlen, dedupe, offset, poses_along, sub_path
from .world import RoadNetwork, World

__all__ = ["Route", "make_route", "route_from_waypoints", "check_route", "walk_path",
           "poses_along"]


@dataclass(frozen=True, eq=False)
class Route:
    """Poses along a path at a fixed rate.

    Attributes
    ----------
    poses : ndarray of shape (n, 3)
        ``(x, y, yaw)`` of the vehicle (or walker) at each time.
    times : ndarray of shape (n,)
        ``i * dt`` seconds.
    path : ndarray of shape (k, 2)
        The dense path the poses were sampled from.
    speed, dt : float
    """

    poses: np.ndarray
    times: np.ndarray
    path: np.ndarray
    speed: float
    dt: float

    def __len__(self) -> int:
        return int(self.poses.shape[0])

    @property
    def length(self) -> float:
        """Distance travelled from the first to the last pose (m)."""
        return float(self.speed * self.dt * max(len(self) - 1, 0))

    def to_dict(self) -> dict[str, Any]:
        return {"speed": self.speed, "dt": self.dt, "n_poses": len(self)}


def _join(p: np.ndarray, dp: np.ndarray, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
    """Points strictly between ``p`` (heading ``dp``) and ``q`` (heading ``dq``): a smooth turn."""
    cross = dp[0] * dq[1] - dp[1] * dq[0]
    dot = float(dp @ dq)
    gap = float(np.hypot(*(q - p)))
    if gap < 1e-9:
        return np.zeros((0, 2))
    if dot < -0.5 and abs(cross) < 0.5:
        # U-turn (dead end with a lane offset): half circle forward then round
        c = 0.5 * (p + q)
        v = p - c
        side = np.sign(v[0] * dp[1] - v[1] * dp[0]) or 1.0
        th = -side * np.linspace(0.0, np.pi, 18)[1:-1]
        cs, sn = np.cos(th), np.sin(th)
        return np.column_stack([c[0] + cs * v[0] - sn * v[1], c[1] + sn * v[0] + cs * v[1]])
    if abs(cross) < 0.05:
        return np.zeros((0, 2))
    # p + a dp = q - b dq
    m = np.column_stack([dp, dq])
    try:
        a, b = np.linalg.solve(m, q - p)
    except np.linalg.LinAlgError:
        return np.zeros((0, 2))
    if a <= 0 or b <= 0:
        return np.zeros((0, 2))
    ctrl = p + a * dp
    n = int(np.clip(np.degrees(np.arccos(np.clip(dot, -1, 1))) / 6, 4, 24))
    return bezier2(p, ctrl, q, n + 2)[1:-1]


def _end_dirs(piece: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d0 = piece[1] - piece[0]
    d1 = piece[-1] - piece[-2]
    return d0 / np.hypot(*d0), d1 / np.hypot(*d1)


def walk_path(net: RoadNetwork, length: float, rng, *, lane_offset: float = 0.0,
              extra_trim: float = 0.0, kinds: tuple[str, ...] | None = None,
              kind_weights: Mapping[str, float] | None = None,
              start_road: int | None = None) -> np.ndarray:
    """A random drive of at least ``length`` metres over ``net``: a dense ``(k, 2)`` path.

    Parameters
    ----------
    net : RoadNetwork
    length : float
        Minimum path length (m).
    rng : numpy Generator
    lane_offset : float
        Sideways offset from the centreline, positive to the left of travel.
    extra_trim : float
        Added to each node's trim (pedestrians on a sidewalk turn further out).
    kinds : tuple of str, optional
        Only roads of these kinds are used (default: all).
    kind_weights : dict, optional
        Relative probability of taking a road of each kind at a junction (default 1).
    start_road : int, optional
        Road to start on (default: a random one); the start point along it is random.
    """
    allowed = [i for i, r in enumerate(net.roads) if kinds is None or r.kind in kinds]
    if not allowed:
        raise ValidationError(f"the road network has no roads of kinds {kinds!r} to drive on")
    weights = dict(kind_weights or {})
    road = int(rng.choice(allowed)) if start_road is None else int(start_road)
    r0 = net.roads[road]
    node = r0.start if rng.random() < 0.5 else r0.end
    allowed_set = set(allowed)
    pieces: list[np.ndarray] = []
    total = 0.0
    first = True
    for _ in range(100000):
        center = net.oriented(road, node)
        nxt = net.other_end(road, node)
        lane = offset(center, lane_offset) if lane_offset != 0.0 else center
        ln = float(cumlen(lane)[-1])
        t0 = 0.0 if net.degree(node) <= 1 else net.trim[node] + extra_trim
        t1 = 0.0 if net.degree(nxt) <= 1 else net.trim[nxt] + extra_trim
        if t0 + t1 > 0.9 * ln:
            f = 0.9 * ln / (t0 + t1)
            t0, t1 = t0 * f, t1 * f
        if first:
            t0 = t0 + rng.uniform(0.0, 0.6) * max(ln - t0 - t1, 0.0)
            first = False
        piece = sub_path(lane, t0, ln - t1)
        if len(piece) >= 2:
            if pieces:
                p, q = pieces[-1][-1], piece[0]
                _, dp = _end_dirs(pieces[-1])
                dq, _ = _end_dirs(piece)
                mid = _join(p, dp, q, dq)
                if len(mid):
                    pieces.append(mid)
                    total += float(cumlen(np.vstack([p, mid, q]))[-1])
                else:
                    total += float(np.hypot(*(q - p)))
            pieces.append(piece)
            total += float(cumlen(piece)[-1])
        if total >= length:
            break
        options = [i for i in net.incident(nxt) if i != road and i in allowed_set]
        if not options:
            options = [road]  # dead end: turn back
        w = np.array([weights.get(net.roads[i].kind, 1.0) for i in options], dtype=np.float64)
        if w.sum() <= 0:
            w = np.ones(len(options))
        road = int(options[int(rng.choice(len(options), p=w / w.sum()))])
        node = nxt
    return dedupe(np.vstack(pieces))


def check_route(world: World, poses, *, what: str = "route") -> None:
    """Raise :class:`ValidationError` unless every pose is inside the map and off obstacles."""
    p = np.asarray(poses, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] not in (2, 3):
        raise ValidationError(f"{what} poses must have shape (n, 3), got {p.shape}")
    if not np.isfinite(p).all():
        raise ValidationError(f"{what} poses must be finite")
    inside = world.inside_bounds(p[:, :2])
    if not inside.all():
        i = int(np.argmin(inside))
        x0, y0, x1, y1 = world.bounds
        raise ValidationError(
            f"{what} leaves the map: pose {i} at ({p[i, 0]:.3f}, {p[i, 1]:.3f}) is outside the "
            f"world bounds x in ({x0:.3f}, {x1:.3f}), y in ({y0:.3f}, {y1:.3f})")
    hit = world.occupied(p[:, :2], height=0.0, dynamic=False)
    if hit.any():
        i = int(np.argmax(hit))
        raise ValidationError(
            f"{what} runs into an obstacle: pose {i} at ({p[i, 0]:.3f}, {p[i, 1]:.3f}) lies "
            "inside a static polygon; poses must be in free space")


def _route_defaults(world: World, dt, speed) -> tuple[float, float]:
    prm = world.params or {}
    dt = prm.get("dt", 0.1) if dt is None else dt
    speed = prm.get("speed", 5.0) if speed is None else speed
    return check_positive("dt", dt), check_positive("speed", speed)


def make_route(world: World, n_poses: int, *, dt: float | None = None,
               speed: float | None = None, random_state=0, lane_offset: float | None = None,
               room_visit_prob: float | None = None, seed=UNSET) -> Route:
    """A random route over the world's road network with ``n_poses`` poses ``dt`` apart.

    Parameters
    ----------
    world : World
        Must have a road network (the presets do).
    n_poses : int
        Number of poses, >= 1.
    dt : float, optional
        Seconds between poses (default: the preset's, 0.1 s in towns).
    speed : float, optional
        Metres per second (default: the preset's, 8 m/s in towns, 1 m/s indoors).
    random_state : None, int or Generator, default 0
    lane_offset : float, optional
        Sideways offset from the road centreline, positive to the left (default: right-hand
        lane centre in towns, the corridor centre indoors).
    room_visit_prob : float, optional
        Indoors, the weight of turning into a room at a doorway (default: the preset's).
    seed : deprecated name of ``random_state``

    Returns
    -------
    Route

    Examples
    --------
    >>> from potmap.sim import make_world
    >>> r = make_route(make_world("town1", seed=0), 50, random_state=1)
    >>> r.poses.shape, float(r.times[-1])
    ((50, 3), 4.9)
    """
    if not isinstance(world, World):
        raise ValidationError(f"world must be a potmap.sim.World, got {type(world).__name__}")
    n = check_int("n_poses", n_poses, minimum=1)
    dt, speed = _route_defaults(world, dt, speed)
    if world.roads is None or not world.roads.roads:
        raise ValidationError("world has no road network: use route_from_waypoints instead")
    rng = check_random_state(renamed_keyword("make_route", "seed", seed, "random_state",
                                             random_state, 0))
    prm = world.params or {}
    if lane_offset is None:
        lane_offset = -0.5 * float(prm.get("lane_width", 0.0))
    kinds = tuple(sorted({r.kind for r in world.roads.roads}))
    weights = {"door": float(prm.get("room_visit_prob", 0.3) if room_visit_prob is None
                             else room_visit_prob)}
    step = speed * dt
    need = step * (n - 1) + 1.0
    path = walk_path(world.roads, need, rng, lane_offset=float(lane_offset), kinds=kinds,
                     kind_weights=weights)
    s = step * np.arange(n)
    poses = poses_along(path, s)
    check_route(world, poses)
    return Route(poses, dt * np.arange(n), path, speed, dt)


def route_from_waypoints(world: World, waypoints, *, n_poses: int | None = None,
                         dt: float = 0.1, speed: float = 5.0) -> Route:
    """Poses along the polyline ``waypoints`` (k >= 2 points) at ``speed`` every ``dt`` s.

    By default as many poses as fit on the polyline. Raises :class:`ValidationError` if the
    route leaves the map or passes through a static obstacle.

    Examples
    --------
    >>> from potmap.sim import World
    >>> w = World([[[0, 0], [1, 0], [1, 1], [0, 1]]], bounds=(-5, -5, 5, 5))
    >>> route_from_waypoints(w, [[-4, -3], [4, -3]], speed=2.0, dt=0.5).poses.shape
    (9, 3)
    """
    dt = check_positive("dt", dt)
    speed = check_positive("speed", speed)
    wp = np.asarray(waypoints, dtype=np.float64)
    if wp.ndim != 2 or wp.shape[1] != 2 or wp.shape[0] < 2:
        raise ValidationError(f"waypoints must have shape (k, 2) with k >= 2, got {wp.shape}")
    if not np.isfinite(wp).all():
        raise ValidationError("waypoints must be finite")
    path = dedupe(wp)
    if len(path) < 2:
        raise ValidationError("waypoints must not all be the same point")
    ln = float(cumlen(path)[-1])
    step = speed * dt
    n = int(np.floor(ln / step + 1e-9)) + 1 if n_poses is None else check_int(
        "n_poses", n_poses, minimum=1)
    poses = poses_along(path, step * np.arange(n))
    if step * (n - 1) > ln + 1e-9:
        raise ValidationError(
            f"n_poses={n} at speed*dt={step:.3g} m needs {step * (n - 1):.3g} m of path, but "
            f"the waypoints are only {ln:.3g} m long")
    check_route(world, poses)
    return Route(poses, dt * np.arange(n), path, speed, dt)
