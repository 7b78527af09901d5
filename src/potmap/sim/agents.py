"""Moving agents: cars on the roads and pedestrians on the sidewalks (or corridors).

:func:`make_agents` places them on a world's road network. The :class:`Agent` class itself
lives in :mod:`potmap.sim.world` (a world holds agents; this module only re-exports it).
An :class:`Agent` is a rigid footprint (a polygon in its own frame, ``x`` forward) that moves
along a path at constant speed: at time ``t`` it is ``s0 + speed * t`` metres along the path,
facing the direction of travel. A scan at time ``t`` and :meth:`World.occupied(points, t)
<potmap.sim.world.World.occupied>` see every agent where it is at ``t``.
"""

from __future__ import annotations

from .._validation import UNSET, check_int, check_positive, check_random_state, renamed_keyword
from ..errors import ValidationError
from .route import walk_path
from .world import Agent, World, car_footprint, pedestrian_footprint

__all__ = ["Agent", "car_footprint", "pedestrian_footprint", "make_agents"]


def make_agents(world: World, n: int, random_state=0, *, horizon: float = 600.0,
                car_fraction: float | None = None, seed=UNSET) -> list[Agent]:
    """``n`` random agents for ``world``: cars in the lanes, pedestrians on the sidewalks.

    Indoors (corridor networks) every agent is a pedestrian walking the corridors, keeping
    right. Each agent's path is long enough for ``horizon`` seconds at its speed.

    Parameters
    ----------
    world : World
        With a road network.
    n : int
        Number of agents, >= 0.
    random_state : None, int or Generator, default 0
    horizon : float
        Seconds of motion to plan for; after that an agent stops at the end of its path.
    car_fraction : float, optional
        Share of cars on streets (default 0.6); the rest are pedestrians.
    seed : deprecated name of ``random_state``
    """
    random_state = renamed_keyword("make_agents", "seed", seed, "random_state", random_state, 0)
    n = check_int("dynamic", n, minimum=0)
    horizon = check_positive("horizon", horizon)
    if n == 0:
        return []
    if world.roads is None or not world.roads.roads:
        raise ValidationError("dynamic agents need a world with a road network")
    rng = check_random_state(random_state)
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
