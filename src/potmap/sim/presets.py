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
from dataclasses import fields
from typing import Any

import numpy as np

from .._validation import check_int, check_positive
from ..errors import ValidationError
from .indoor import (
    IndoorParams,
    _make_indoor,
)
from .town import (
    _TOWN_FOOTPRINTS,
    TownParams,
    _make_town,
)
from .world import World

__all__ = ["TownParams", "IndoorParams", "PRESETS", "make_world", "preset_params"]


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


