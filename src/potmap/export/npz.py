"""Versioned npz files of a :class:`MapRaster` and of an :class:`OccupancyGrid`."""

from __future__ import annotations

import os
from pathlib import Path

from ..errors import FileFormatError, ValidationError
from ..io.atomic import load_npz, save_npz
from ._files import _write_files
from .grid import OccupancyGrid
from .raster import MapRaster

_RASTER_KIND, _RASTER_VERSION = "occupancy-raster", 1
_GRID_KIND, _GRID_VERSION = "occupancy-grid", 1


def _raster_meta(raster: MapRaster) -> dict:
    return {"resolution": raster.resolution, "origin": [*raster.origin, 0.0],
            "width": raster.width, "height": raster.height, "rows": "bottom-up"}


def save_raster(raster: MapRaster, path: str | os.PathLike) -> Path:
    """Write a raster as a versioned npz (``probability``, ``std``; row 0 at the bottom).

    Examples
    --------
    >>> save_raster(rasterize(model), "map.npz"); load_raster("map.npz")   # doctest: +SKIP
    """
    arrays = {"probability": raster.probability, "std": raster.std}
    return _write_files([(Path(path), lambda tmp: save_npz(
        tmp, kind=_RASTER_KIND, version=_RASTER_VERSION, meta=_raster_meta(raster),
        arrays=arrays))])[0]


def load_raster(path: str | os.PathLike) -> MapRaster:
    """Read a file written by :func:`save_raster` (FileFormatError for other versions)."""
    meta, arr = load_npz(path, kind=_RASTER_KIND, versions=(_RASTER_VERSION,))
    try:
        return MapRaster(arr["probability"], arr["std"], meta["resolution"],
                         tuple(meta["origin"][:2]))
    except (KeyError, TypeError, ValidationError) as exc:
        raise FileFormatError(f"{path}: bad occupancy-raster file ({exc})") from None


def save_occupancy_grid(grid: OccupancyGrid, path: str | os.PathLike,
                        std_threshold: float | None = None) -> Path:
    """Write an :class:`OccupancyGrid` as a versioned npz (``data`` int8, metadata)."""
    meta = {"resolution": grid.resolution, "width": grid.width, "height": grid.height,
            "origin": list(grid.origin), "std_threshold": std_threshold}
    return _write_files([(Path(path), lambda tmp: save_npz(
        tmp, kind=_GRID_KIND, version=_GRID_VERSION, meta=meta,
        arrays={"data": grid.data}))])[0]


def load_occupancy_grid(path: str | os.PathLike) -> OccupancyGrid:
    """Read a file written by :func:`save_occupancy_grid`."""
    meta, arr = load_npz(path, kind=_GRID_KIND, versions=(_GRID_VERSION,))
    try:
        return OccupancyGrid(arr["data"], meta["resolution"], meta["width"], meta["height"],
                             tuple(meta["origin"]))
    except (KeyError, TypeError, ValidationError) as exc:
        raise FileFormatError(f"{path}: bad occupancy-grid file ({exc})") from None
