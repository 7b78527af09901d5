"""One call from a preset name to a :class:`~potmap.data.ScanSequence`."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any

import numpy as np

from .._validation import check_int, check_positive
from ..data.scan import ScanSequence
from ..errors import ValidationError
from ._geometry import TAU
from .lidar import Lidar
from .presets import PRESETS, make_world
from .route import make_route
from .world import World

__all__ = ["simulate", "world_from_metadata", "default_lidar", "SIM_FORMAT"]

#: metadata["generator"] of simulated sequences
SIM_FORMAT = "potmap.sim"


def default_lidar(world: str = "town1") -> Lidar:
    """The preset's LIDAR: 360 beams over 360 deg to 50 m in towns, 360 over 270 deg to 30 m
    indoors; 1 cm range noise."""
    if world == "indoor":
        return Lidar(n_beams=360, fov=np.radians(270.0), max_range=30.0)
    return Lidar(n_beams=360, fov=TAU, max_range=50.0)


def simulate(world: str | World = "town1", n_scans: int = 200, n_beams: int | None = None,
             seed: int = 0, dynamic: int = 0, lidar: Lidar | None = None, *,
             dt: float | None = None, speed: float | None = None,
             **overrides) -> ScanSequence:
    """Drive a LIDAR through a simulated world and return its scans.

    Parameters
    ----------
    world : str or World
        A preset name (``"town1"``, ``"town2"``, ``"indoor"``) or a :class:`World` with a
        road network.
    n_scans : int
        Number of scans (one per route pose), >= 1.
    n_beams : int, optional
        Beams per scan (overrides the LIDAR's).
    seed : int
        Seeds the world, the route, the agents and the noise: same seed, same scans.
    dynamic : int
        Moving agents to add (cars and pedestrians).
    lidar : Lidar, optional
        Default :func:`default_lidar` of the preset.
    dt, speed : float, optional
        Seconds between scans and route speed (default: the preset's).
    **overrides
        World parameters (fields of :class:`~potmap.sim.presets.TownParams` or
        :class:`~potmap.sim.presets.IndoorParams`).

    Returns
    -------
    ScanSequence
        ``metadata`` holds ``generator``, ``world`` (the preset name; None for a custom world),
        ``seed``, ``world_seed``, ``dynamic``, ``horizon``, ``params``, ``lidar``, ``route``
        (all JSON-serialisable): :func:`world_from_metadata` rebuilds the world from it.

    Examples
    --------
    >>> seq = simulate("town1", n_scans=5, n_beams=90, seed=0)
    >>> len(seq), seq[0].n_beams, seq.metadata["world"]
    (5, 90, 'town1')
    """
    n_scans = check_int("n_scans", n_scans, minimum=1)
    seed = check_int("seed", seed, minimum=0)
    dynamic = check_int("dynamic", dynamic, minimum=0)
    if isinstance(world, World):
        if overrides:
            raise ValidationError(
                f"world parameter overrides {sorted(overrides)} need a preset name, not a World")
        w = world
        name = w.name if w.name in PRESETS and w.seed is not None else None
        if dynamic:
            dt_ = check_positive("dt", w.params.get("dt", 0.1) if dt is None else dt)
            horizon = max(600.0, n_scans * dt_ + 10.0)
            if name is not None and not w.agents:
                w = make_world(name, w.seed, dynamic=dynamic, horizon=horizon, **w.params)
            else:
                from .agents import make_agents

                w = w.with_agents(list(w.agents) + make_agents(
                    w, dynamic, np.random.default_rng([seed, 2]), horizon=horizon))
                name = None  # these agents can't be regenerated from the metadata
    elif isinstance(world, str):
        if world not in PRESETS:
            raise ValidationError(f"world must be one of {tuple(PRESETS)}, got {world!r}")
        name = world
        prm = PRESETS[world]
        dt_ = check_positive("dt", prm.dt if dt is None else dt)
        horizon = max(600.0, n_scans * dt_ + 10.0)
        w = make_world(world, seed, dynamic=dynamic, horizon=horizon, **overrides)
    else:
        raise ValidationError(
            f"world must be a preset name {tuple(PRESETS)} or a World, got {type(world).__name__}")
    if lidar is None:
        lidar = default_lidar(w.name or "town1")
    elif not isinstance(lidar, Lidar):
        raise ValidationError(f"lidar must be a potmap.sim.Lidar, got {type(lidar).__name__}")
    if n_beams is not None:
        lidar = dataclasses.replace(lidar, n_beams=check_int("n_beams", n_beams, minimum=1))
    route = make_route(w, n_scans, dt=dt, speed=speed,
                       random_state=np.random.default_rng([seed, 1]))
    noise = np.random.default_rng([seed, 3])
    scans = [lidar.scan(w, pose, float(t), noise) for pose, t in zip(route.poses, route.times,
                                                                     strict=True)]
    meta: dict[str, Any] = {
        "generator": SIM_FORMAT,
        "sim_version": 1,
        "world": name,
        "seed": seed,
        "world_seed": w.seed,
        "dynamic": len(w.agents),
        "horizon": float(w.horizon if w.horizon is not None else 600.0),
        "params": dict(w.params),
        "lidar": lidar.to_dict(),
        "route": route.to_dict(),
        "n_segments": w.n_segments,
        "bounds": list(w.bounds),
    }
    src = f"potmap.sim:{name}(seed={seed}, dynamic={len(w.agents)})"
    return ScanSequence(scans, source=src, metadata=meta)


def world_from_metadata(meta: Mapping[str, Any] | ScanSequence) -> World:
    """Rebuild the world a simulated sequence was made in (from its ``metadata``).

    Examples
    --------
    >>> seq = simulate("indoor", n_scans=3, seed=2)
    >>> world_from_metadata(seq.metadata).n_segments == seq.metadata["n_segments"]
    True
    """
    if isinstance(meta, ScanSequence):
        meta = meta.metadata
    if not isinstance(meta, Mapping):
        raise ValidationError(f"meta must be a dict, got {type(meta).__name__}")
    name = meta.get("world")
    if meta.get("generator") != SIM_FORMAT or name not in PRESETS:
        raise ValidationError(
            "metadata does not describe a potmap.sim preset world (needs generator="
            f"{SIM_FORMAT!r} and world in {tuple(PRESETS)}, got generator="
            f"{meta.get('generator')!r}, world={name!r})")
    params = dict(meta.get("params", {}))
    seed = meta.get("world_seed", meta.get("seed", 0))
    return make_world(name, int(seed), dynamic=int(meta.get("dynamic", 0)),
                      horizon=float(meta.get("horizon", 600.0)), **params)
