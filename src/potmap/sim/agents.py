"""Moving agents: cars on the roads and pedestrians on the sidewalks (or corridors).

An :class:`Agent` is a rigid footprint (a polygon in its own frame, ``x`` forward) that moves
along a path at constant speed: at time ``t`` it is ``s0 + speed * t`` metres along the path,
facing the direction of travel. A scan at time ``t`` and :meth:`World.occupied(points, t)
<potmap.sim.world.World.occupied>` see every agent where it is at ``t``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from .._validation import check_int, check_positive, check_random_state
from ..errors import ValidationError
from ._geometry import chamfered_rect, cumlen, ellipse, transform
from .route import poses_along, walk_path

if TYPE_CHECKING:  # pragma: no cover
    from .world import World

__all__ = ["Agent", "car_footprint", "pedestrian_footprint", "make_agents"]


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


def make_agents(world: World, n: int, seed=0, *, horizon: float = 600.0,
                car_fraction: float | None = None) -> list[Agent]:
    """``n`` random agents for ``world``: cars in the lanes, pedestrians on the sidewalks.

    Indoors (corridor networks) every agent is a pedestrian walking the corridors, keeping
    right. Each agent's path is long enough for ``horizon`` seconds at its speed.

    Parameters
    ----------
    world : World
        With a road network.
    n : int
        Number of agents, >= 0.
    seed : None, int or Generator
    horizon : float
        Seconds of motion to plan for; after that an agent stops at the end of its path.
    car_fraction : float, optional
        Share of cars on streets (default 0.6); the rest are pedestrians.
    """
    n = check_int("dynamic", n, minimum=0)
    horizon = check_positive("horizon", horizon)
    if n == 0:
        return []
    if world.roads is None or not world.roads.roads:
        raise ValidationError("dynamic agents need a world with a road network")
    rng = check_random_state(seed)
    prm = world.params or {}
    streets = any(r.kind == "street" for r in world.roads.roads)
    frac = (0.6 if streets else 0.0) if car_fraction is None else float(car_fraction)
    if not 0.0 <= frac <= 1.0:
        raise ValidationError(f"car_fraction must be in [0, 1], got {car_fraction!r}")
    out = []
    for _ in range(n):
        is_car = streets and rng.random() < frac
        if is_car:
            speed = float(rng.uniform(4.0, 10.0))
            off = -0.5 * float(prm.get("lane_width", 3.5))
            path = walk_path(world.roads, speed * horizon + 10.0, rng, lane_offset=off,
                             kinds=("street",))
            out.append(Agent(car_footprint(float(rng.uniform(4.0, 4.9)),
                                           float(rng.uniform(1.7, 2.0))),
                             path, speed, kind="car", height=1.5))
        else:
            speed = float(rng.uniform(0.8, 1.5))
            if streets:
                hw = 0.5 * float(prm.get("street_width", 14.0))
                side = float(hw + prm.get("kerb_width", 0.3) + 2.2)
                off = side if rng.random() < 0.5 else -side
                path = walk_path(world.roads, speed * horizon + 10.0, rng, lane_offset=off,
                                 extra_trim=abs(off) - hw + 2.0, kinds=("street",))
            else:
                off = -0.4
                path = walk_path(world.roads, speed * horizon + 10.0, rng, lane_offset=off,
                                 kinds=("corridor",))
            out.append(Agent(pedestrian_footprint(), path, speed, kind="pedestrian",
                             height=1.7))
    return out
