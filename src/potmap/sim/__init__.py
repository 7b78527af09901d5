"""potmap.sim: simulated worlds, routes, moving agents and a 2-D LIDAR.

Worlds are polygons (buildings, walls, kerbs, fences, parked cars, poles, trees, furniture)
with a road or corridor network, made by seeded generators with named presets (``town1``,
``town2``, ``indoor``) whose parameters can all be overridden. A :class:`Lidar` casts exact
rays against them with a grid-accelerated caster (:class:`RayCaster`) and returns the same
:class:`potmap.data.Scan` objects as the file loaders, so every model runs on simulated and
real data alike.

Examples
--------
>>> from potmap.sim import simulate
>>> seq = simulate("town1", n_scans=10, n_beams=180, seed=0)
>>> len(seq), seq[0].n_beams
(10, 180)
"""

from .agents import Agent, car_footprint, make_agents, pedestrian_footprint
from .lidar import Lidar
from .plot import plot_world
from .presets import PRESETS, IndoorParams, TownParams, make_world, preset_params
from .raycast import RayCaster, brute_force_cast
from .route import Route, check_route, make_route, route_from_waypoints
from .simulate import default_lidar, simulate, world_from_metadata
from .world import DEFAULT_SCAN_HEIGHT, Road, RoadNetwork, World

__all__ = [
    "World",
    "Road",
    "RoadNetwork",
    "DEFAULT_SCAN_HEIGHT",
    "make_world",
    "preset_params",
    "PRESETS",
    "TownParams",
    "IndoorParams",
    "Lidar",
    "default_lidar",
    "RayCaster",
    "brute_force_cast",
    "Route",
    "make_route",
    "route_from_waypoints",
    "check_route",
    "Agent",
    "make_agents",
    "car_footprint",
    "pedestrian_footprint",
    "simulate",
    "world_from_metadata",
    "plot_world",
]
