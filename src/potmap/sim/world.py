"""Simulated worlds: static polygons, a road (or corridor) network and moving agents.

A :class:`World` holds

* static polygons (buildings, walls, kerbs, fences, parked cars, poles, trees, furniture),
  each with a *kind* label and a *height* in metres;
* a :class:`RoadNetwork` (junction nodes and road centrelines with their widths) that routes
  and agents drive or walk along;
* moving :class:`Agent` objects (rigid footprints moving along a path at constant speed:
  at time ``t`` an agent is ``s0 + speed * t`` metres along its path, facing the direction
  of travel) whose footprints depend on time; :func:`potmap.sim.agents.make_agents` places
  them on a world's roads.

A 2-D LIDAR scans a horizontal plane at some height above the ground: polygons no taller
than that plane (a 0.15 m kerb under a sensor at 0.5 m) are invisible to it, and the ground
truth :meth:`World.occupied` uses the same rule.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from .._validation import check_points, check_positive
from ..errors import ValidationError
from ._geometry import chamfered_rect, cumlen, ellipse, poly_segments, poses_along, transform

if TYPE_CHECKING:  # pragma: no cover
    from .raycast import RayCaster

__all__ = ["World", "RoadNetwork", "Road", "Agent", "car_footprint", "pedestrian_footprint",
           "DEFAULT_SCAN_HEIGHT", "KINDS"]

#: height of the scan plane above the ground (m) used when none is given
DEFAULT_SCAN_HEIGHT = 0.5

#: the kind labels the generators use (any string is accepted for a custom world)
KINDS = ("building", "wall", "kerb", "fence", "parked_car", "pole", "tree", "furniture",
         "obstacle", "car", "pedestrian")


@dataclass(frozen=True)
class Road:
    """One edge of a :class:`RoadNetwork`.

    Parameters
    ----------
    start, end : int
        Node indices; ``centerline[0]`` is at node ``start`` and ``centerline[-1]`` at ``end``.
    centerline : ndarray of shape (k, 2)
    width : float
        Drivable (kerb-to-kerb) or walkable width in metres.
    kind : str
        ``"street"``, ``"corridor"`` or ``"door"`` (a stub from a corridor into a room).
    """

    start: int
    end: int
    centerline: np.ndarray
    width: float
    kind: str = "street"

    @property
    def length(self) -> float:
        return float(cumlen(self.centerline)[-1])


@dataclass
class RoadNetwork:
    """Junction nodes and the roads between them.

    Parameters
    ----------
    nodes : ndarray of shape (N, 2)
    roads : list of Road
    trim : ndarray of shape (N,)
        Distance from each node at which a route leaves a road to turn into the next one
        (about half the junction size).
    """

    nodes: np.ndarray
    roads: list[Road]
    trim: np.ndarray = field(default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        self.nodes = np.asarray(self.nodes, dtype=np.float64).reshape(-1, 2)
        if self.trim is None:
            self.trim = np.zeros(len(self.nodes))
        self.trim = np.asarray(self.trim, dtype=np.float64)
        self._incident: list[list[int]] = [[] for _ in range(len(self.nodes))]
        for i, r in enumerate(self.roads):
            if not (0 <= r.start < len(self.nodes) and 0 <= r.end < len(self.nodes)):
                raise ValidationError(f"road {i} joins unknown nodes {r.start} and {r.end}")
            self._incident[r.start].append(i)
            if r.end != r.start:
                self._incident[r.end].append(i)

    def incident(self, node: int) -> list[int]:
        """Indices of the roads that meet at ``node``."""
        return list(self._incident[node])

    def degree(self, node: int) -> int:
        return len(self._incident[node])

    def other_end(self, road: int, node: int) -> int:
        r = self.roads[road]
        return r.end if r.start == node else r.start

    def oriented(self, road: int, from_node: int) -> np.ndarray:
        """The road's centreline running away from ``from_node``."""
        r = self.roads[road]
        return r.centerline if r.start == from_node else r.centerline[::-1]

    def centerline_segments(self, kinds: Iterable[str] | None = None) -> np.ndarray:
        """All centreline pieces as ``(m, 4)`` segments (optionally of some road kinds)."""
        kinds = None if kinds is None else set(kinds)
        parts = [np.hstack([r.centerline[:-1], r.centerline[1:]]) for r in self.roads
                 if kinds is None or r.kind in kinds]
        return np.vstack(parts) if parts else np.zeros((0, 4))

    def to_dict(self) -> dict[str, Any]:
        return {"nodes": self.nodes.tolist(),
                "roads": [{"start": r.start, "end": r.end, "width": r.width, "kind": r.kind,
                           "centerline": r.centerline.tolist()} for r in self.roads]}


class _PolygonIndex:
    """Grid over polygon bounding boxes for fast point-in-polygon queries."""

    def __init__(self, polygons: Sequence[np.ndarray]) -> None:
        from . import _compiled

        self.verts = np.ascontiguousarray(np.vstack(polygons))
        self.vstart = np.concatenate([[0], np.cumsum([len(p) for p in polygons])]).astype(np.int64)
        self.bbox = np.array([[p[:, 0].min(), p[:, 1].min(), p[:, 0].max(), p[:, 1].max()]
                              for p in polygons])
        lo = self.bbox[:, :2].min(0)
        hi = self.bbox[:, 2:].max(0)
        ext = np.maximum(hi - lo, 1e-3)
        cell = float(np.clip(np.sqrt(ext[0] * ext[1] / len(polygons)), 0.5, 50.0))
        while np.prod(np.ceil(ext / cell) + 1) > 2e6:
            cell *= 1.5
        self.cell = cell
        self.x0, self.y0 = float(lo[0]), float(lo[1])
        self.nx = int(np.ceil(ext[0] / cell)) + 1
        self.ny = int(np.ceil(ext[1] / cell)) + 1
        self.cstart, self.citems = _compiled.bin_boxes(self.bbox, self.x0, self.y0, cell,
                                                      self.nx, self.ny)

    def contains(self, points: np.ndarray, active: np.ndarray) -> np.ndarray:
        from . import _compiled

        out = np.zeros(points.shape[0], dtype=np.bool_)
        _compiled.points_in_polygons(
            np.ascontiguousarray(points[:, 0]), np.ascontiguousarray(points[:, 1]), self.verts,
            self.vstart, self.bbox, active, self.x0, self.y0, self.cell, self.nx, self.ny,
            self.cstart, self.citems, out)
        return out


def car_footprint(length: float = 4.5, width: float = 1.9) -> np.ndarray:
    """A car's outline in its own frame (an octagon with cut corners)."""
    return chamfered_rect(0.0, 0.0, length, width, 0.0, 0.35)


def pedestrian_footprint(depth: float = 0.35, width: float = 0.55) -> np.ndarray:
    """A pedestrian's outline at leg/hip height in its own frame (an 8-sided ellipse)."""
    return ellipse(0.0, 0.0, 0.5 * depth, 0.5 * width, 0.0, 8)


@dataclass(eq=False)
class Agent:
    """A rigid shape moving along a path at constant speed.

    Parameters
    ----------
    footprint : array-like of shape (k, 2)
        Outline in the agent's frame (x forward, metres).
    path : array-like of shape (m, 2), m >= 2
        The path it follows (world frame).
    speed : float
        Metres per second, >= 0.
    s0 : float
        Distance along the path at ``t = 0``.
    kind : str
        ``"car"`` or ``"pedestrian"`` (any label is allowed).
    height : float
        Height above the ground (m); a scan plane above it does not see the agent.
    loop : bool
        Wrap around to the start at the end of the path (otherwise stop at its end).

    Examples
    --------
    >>> a = Agent(car_footprint(), [[0, 0], [100, 0]], speed=10.0)
    >>> a.pose(2.0).round(6).tolist()
    [20.0, 0.0, 0.0]
    """

    footprint: np.ndarray
    path: np.ndarray
    speed: float
    s0: float = 0.0
    kind: str = "car"
    height: float = 1.5
    loop: bool = False

    def __post_init__(self) -> None:
        fp = np.asarray(self.footprint, dtype=np.float64)
        if fp.ndim != 2 or fp.shape[1] != 2 or fp.shape[0] < 3 or not np.isfinite(fp).all():
            raise ValidationError(f"footprint must be a finite (k, 2) array with k >= 3, got "
                                  f"shape {fp.shape}")
        path = np.asarray(self.path, dtype=np.float64)
        if path.ndim != 2 or path.shape[1] != 2 or path.shape[0] < 2 or not np.isfinite(
                path).all():
            raise ValidationError(f"path must be a finite (m, 2) array with m >= 2, got shape "
                                  f"{path.shape}")
        self.footprint = fp
        self.path = path
        self._cum = cumlen(path)
        if self._cum[-1] <= 0:
            raise ValidationError("path must have positive length")
        self.speed = check_positive("speed", self.speed, strict=False)
        self.s0 = float(self.s0)
        self.height = check_positive("height", self.height)

    @property
    def length(self) -> float:
        """Path length (m)."""
        return float(self._cum[-1])

    def distance(self, t: float) -> float:
        """Distance along the path at time ``t``."""
        s = self.s0 + self.speed * float(t)
        if self.loop:
            return float(s % self.length)
        return float(min(max(s, 0.0), self.length))

    def pose(self, t: float = 0.0) -> np.ndarray:
        """``(x, y, yaw)`` at time ``t``."""
        return poses_along(self.path, np.array([self.distance(t)]), smooth=0.5)[0]

    def polygon(self, t: float = 0.0) -> np.ndarray:
        """The footprint placed at the pose at time ``t``, ``(k, 2)``."""
        x, y, yaw = self.pose(t)
        return transform(self.footprint, x, y, yaw)

    @property
    def radius(self) -> float:
        """Distance from the agent's origin to its farthest footprint vertex."""
        return float(np.hypot(self.footprint[:, 0], self.footprint[:, 1]).max())


class World:
    """A 2-D world of polygons, a road network and moving agents.

    Parameters
    ----------
    polygons : sequence of array-like (k, 2), k >= 3
        Static obstacle outlines (any vertex order; not closed).
    kinds : sequence of str, optional
        One label per polygon (default ``"obstacle"``).
    heights : sequence of float, optional
        Height of each polygon above the ground in metres (default 2.0).
    bounds : (xmin, ymin, xmax, ymax), optional
        The map's extent; routes must stay inside. Default: the polygons' bounding box.
    roads : RoadNetwork, optional
    agents : sequence of Agent, optional
    name, seed, params, horizon : optional
        Set by :func:`potmap.sim.make_world` so the world can be regenerated (``horizon`` is
        the seconds of agent motion it planned).

    Examples
    --------
    >>> import numpy as np
    >>> w = World([[[0, 0], [4, 0], [4, 4], [0, 4]]], kinds=["building"], heights=[10.0])
    >>> w.occupied([[2.0, 2.0], [5.0, 5.0]]).tolist()
    [True, False]
    >>> w.n_segments
    4
    """

    def __init__(self, polygons: Sequence, kinds: Sequence[str] | None = None,
                 heights: Sequence[float] | None = None,
                 bounds: tuple[float, float, float, float] | None = None,
                 roads: RoadNetwork | None = None, agents: Sequence[Agent] = (),
                 name: str | None = None, seed: int | None = None,
                 params: dict[str, Any] | None = None, horizon: float | None = None) -> None:
        polys = []
        for i, p in enumerate(polygons):
            try:
                a = np.asarray(p, dtype=np.float64)
            except (TypeError, ValueError):
                raise ValidationError(f"polygons[{i}] must be a numeric (k, 2) array") from None
            if a.ndim != 2 or a.shape[1] != 2 or a.shape[0] < 3:
                raise ValidationError(
                    f"polygons[{i}] must have shape (k, 2) with k >= 3 vertices, got {a.shape}")
            if not np.isfinite(a).all():
                raise ValidationError(f"polygons[{i}] has non-finite vertices")
            a = a.copy()
            a.setflags(write=False)
            polys.append(a)
        if not polys:
            raise ValidationError(
                "polygons is empty: a world needs at least one polygon (an empty world has "
                "nothing for a LIDAR to see)")
        n = len(polys)
        kinds = ["obstacle"] * n if kinds is None else [str(k) for k in kinds]
        if len(kinds) != n:
            raise ValidationError(f"kinds must have one label per polygon ({n}), got {len(kinds)}")
        h = np.full(n, 2.0) if heights is None else np.asarray(heights, dtype=np.float64)
        if h.shape != (n,):
            raise ValidationError(f"heights must have shape ({n},), got {h.shape}")
        if not np.isfinite(h).all() or (h <= 0).any():
            raise ValidationError("heights must be finite and > 0")
        self.polygons: list[np.ndarray] = polys
        self.kinds: list[str] = kinds
        self.heights: np.ndarray = h
        self.heights.setflags(write=False)
        allv = np.vstack(polys)
        if bounds is None:
            lo, hi = allv.min(0), allv.max(0)
            bounds = (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))
        b = tuple(float(v) for v in bounds)
        if len(b) != 4 or not (b[0] < b[2] and b[1] < b[3]) or not np.isfinite(b).all():
            raise ValidationError(
                f"bounds must be (xmin, ymin, xmax, ymax) with xmin < xmax and ymin < ymax, "
                f"got {bounds!r}")
        self.bounds: tuple[float, float, float, float] = b  # type: ignore[assignment]
        self.roads = roads
        self.agents: list[Agent] = list(agents)
        self.name = name
        self.seed = seed
        self.params = dict(params) if params else {}
        self.horizon = None if horizon is None else float(horizon)
        self._seg_all = np.vstack([poly_segments(p) for p in polys])
        self._seg_owner = np.repeat(np.arange(n), [len(p) for p in polys])
        self._casters: dict[float, RayCaster] = {}
        self._index: _PolygonIndex | None = None

    # ------------------------------------------------------------------ geometry
    @property
    def n_polygons(self) -> int:
        return len(self.polygons)

    @property
    def n_segments(self) -> int:
        """Number of static polygon edges (all heights)."""
        return int(self._seg_all.shape[0])

    def visible(self, height: float = DEFAULT_SCAN_HEIGHT) -> np.ndarray:
        """Boolean mask of the polygons taller than a scan plane at ``height``."""
        height = check_positive("height", height, strict=False)
        return self.heights > height

    def static_segments(self, height: float = DEFAULT_SCAN_HEIGHT) -> np.ndarray:
        """Edges ``(m, 4)`` of the static polygons taller than ``height``."""
        return self._seg_all[self.visible(height)[self._seg_owner]]

    def agent_polygons(self, t: float = 0.0) -> list[np.ndarray]:
        """Footprints of the moving agents at time ``t``."""
        return [a.polygon(t) for a in self.agents]

    def segments(self, t: float = 0.0, height: float = DEFAULT_SCAN_HEIGHT,
                 dynamic: bool = True) -> np.ndarray:
        """All edges ``(m, 4)`` a scan plane at ``height`` meets at time ``t``."""
        parts = [self.static_segments(height)]
        if dynamic:
            parts += [poly_segments(a.polygon(t)) for a in self.agents if a.height > height]
        return np.vstack(parts)

    def caster(self, height: float = DEFAULT_SCAN_HEIGHT) -> RayCaster:
        """The (cached) :class:`RayCaster` over the static polygons taller than ``height``."""
        from .raycast import RayCaster

        key = float(height)
        if key not in self._casters:
            seg = self.static_segments(key)
            if seg.shape[0] == 0:
                raise ValidationError(
                    f"no polygon is taller than the scan plane at height={height!r} m "
                    f"(tallest is {self.heights.max():.3g} m): nothing to cast rays against")
            self._casters[key] = RayCaster(seg)
        return self._casters[key]

    def occupied(self, points, t: float = 0.0, height: float = DEFAULT_SCAN_HEIGHT,
                 dynamic: bool = True) -> np.ndarray:
        """Ground truth: whether each point lies inside an obstacle at time ``t``.

        Parameters
        ----------
        points : array-like of shape (n, 2)
        t : float
            Time in seconds (moves the agents).
        height : float
            Scan-plane height: only polygons taller than this count (0 counts all).
        dynamic : bool
            Whether the moving agents count.

        Returns
        -------
        ndarray of bool, shape (n,)
        """
        pts = check_points("points", points)
        if self._index is None:
            self._index = _PolygonIndex(self.polygons)
        out = self._index.contains(pts, self.visible(height))
        if dynamic and self.agents:
            from ._geometry import point_in_polygon

            for a in self.agents:
                if a.height <= height:
                    continue
                poly = a.polygon(t)
                lo, hi = poly.min(0), poly.max(0)
                near = ((pts >= lo) & (pts <= hi)).all(axis=1) & ~out
                if near.any():
                    out[near] = point_in_polygon(pts[near], poly)
        return out

    def inside_bounds(self, points, margin: float = 0.0) -> np.ndarray:
        """Whether each point lies inside the map bounds shrunk by ``margin``."""
        pts = check_points("points", points)
        x0, y0, x1, y1 = self.bounds
        return ((pts[:, 0] > x0 + margin) & (pts[:, 0] < x1 - margin)
                & (pts[:, 1] > y0 + margin) & (pts[:, 1] < y1 - margin))

    def add_agent(self, agent: Agent) -> None:
        """Add one moving agent (it is seen by scans and by :meth:`occupied`)."""
        if not isinstance(agent, Agent):
            raise ValidationError(f"agent must be a potmap.sim.Agent, got {type(agent).__name__}")
        self.agents.append(agent)

    def with_agents(self, agents: Sequence[Agent]) -> World:
        """A copy of this world (sharing its static geometry) with ``agents`` instead."""
        import copy

        for i, a in enumerate(agents):
            if not isinstance(a, Agent):
                raise ValidationError(
                    f"agents[{i}] must be a potmap.sim.Agent, got {type(a).__name__}")
        new = copy.copy(self)
        new.agents = list(agents)
        return new

    def kind_counts(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for k in self.kinds:
            out[k] = out.get(k, 0) + 1
        return out

    def describe(self) -> dict[str, Any]:
        """JSON-serialisable description; with ``name`` and ``seed`` it regenerates the world."""
        return {"world": self.name, "seed": self.seed, "params": self.params,
                "dynamic": len(self.agents), "horizon": self.horizon, "bounds": list(self.bounds),
                "n_polygons": self.n_polygons, "n_segments": self.n_segments,
                "kinds": self.kind_counts()}

    def __repr__(self) -> str:
        return (f"World(name={self.name!r}, n_polygons={self.n_polygons}, "
                f"n_segments={self.n_segments}, n_agents={len(self.agents)}, "
                f"bounds={tuple(round(v, 2) for v in self.bounds)})")
