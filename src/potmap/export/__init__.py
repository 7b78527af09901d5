"""Map exports for the robotics ecosystem: ROS map_server, OccupancyGrid, PNG and npz.

Every export starts from a :class:`MapRaster`: the occupancy probability and its standard
deviation at the centres of a regular raster of square cells. Row 0 of a raster is the
*bottom* row (``y = origin[1] + resolution / 2``), like ``nav_msgs/OccupancyGrid``; image files
are flipped on write so that image row 0 is the *top* (largest ``y``), as map_server expects.

A cell is **unknown** where the predictive standard deviation exceeds ``std_threshold``, or where
the probability is exactly 0.5 (a logit of exactly 0: no kernel reaches the cell, the model has
no information there).

============  =======================================================================
format        files written by :func:`export_map`
============  =======================================================================
``pgm``       ``PATH.pgm`` + ``PATH.yaml`` (ROS map_server; ``mode="scale"`` writes
              ``PATH.png`` instead of ``PATH.pgm``: scale mode needs an alpha channel
              for unknown cells, which PGM lacks)
``png``       ``PATH.png``: probability image with a colour bar, unknown cells grey
``npz``       ``PATH.npz``: probability, std, resolution, origin (potmap versioned npz)
``grid``      ``PATH.npz``: the :class:`OccupancyGrid` (int8 0..100, -1 unknown)
``mcap``      ``PATH.mcap``: a ``nav_msgs/OccupancyGrid`` on ``/map`` in a ROS 2 MCAP file
              (Foxglove, ``ros2 bag play``; values by map_server's ``mode`` rules;
              needs ``potmap[ros]``)
``foxglove``  ``PATH.mcap``: a ``foxglove.Grid`` on ``/map_grid`` with float32 fields
              ``p_occupied`` and ``std``, and the kernels on ``/map_kernels``
              (:mod:`potmap.export.foxglove_mcap`; needs ``potmap[foxglove]``)
============  =======================================================================

Every file is written atomically; when a call fails, no file it would have written is left
behind (a read-only folder or a full disk raises :class:`~potmap.errors.PotmapError` naming
the path).

Examples
--------
>>> from potmap.models import KernelMap
>>> km = KernelMap([[1.0, 1.0]], [2.0], [6.0], [0.01])
>>> files = export_map(km, "out/map", area=(0, 0, 2, 2), resolution=0.5)  # doctest: +SKIP
>>> [f.name for f in files]                                                # doctest: +SKIP
['map.pgm', 'map.yaml']
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .._validation import check_in, check_positive
from ..errors import ValidationError
from .foxglove_mcap import foxglove_layout, write_foxglove_mcap
from .grid import OccupancyGrid, occupancy_grid
from .image import write_png
from .mcap import occupancy_values, write_occupancy_mcap
from .npz import load_occupancy_grid, load_raster, save_occupancy_grid, save_raster
from .raster import (
    DEFAULT_STD_THRESHOLD,
    MapRaster,
    _check_area,
    _check_std_threshold,
    rasterize,
    unknown_mask,
)
from .ros import (
    MODES,
    _check_thresholds,
    _unknown_pixel,
    read_ros_map,
    ros_map_image,
    write_ros_map,
)
from .ros import _load_flat_yaml as _load_flat_yaml  # re-exported: tests use it from here

__all__ = [
    "FORMATS",
    "MODES",
    "DEFAULT_STD_THRESHOLD",
    "MapRaster",
    "OccupancyGrid",
    "rasterize",
    "unknown_mask",
    "occupancy_grid",
    "ros_map_image",
    "write_ros_map",
    "read_ros_map",
    "write_png",
    "save_raster",
    "load_raster",
    "save_occupancy_grid",
    "load_occupancy_grid",
    "export_map",
    "check_export_options",
    "occupancy_values",
    "write_occupancy_mcap",
    "write_foxglove_mcap",
    "foxglove_layout",
]

#: formats of :func:`export_map`
FORMATS = ("pgm", "png", "npz", "grid", "mcap", "foxglove")


def _with_ext(path: str | os.PathLike, ext: str) -> Path:
    p = Path(path)
    return p if p.suffix.lower() == ext else p.with_name(p.name + ext)


def check_export_options(format: str = "pgm", *, resolution: float | None = None, area=None,
                         std_threshold: float | None = DEFAULT_STD_THRESHOLD,
                         mode: str = "trinary") -> None:
    """Check the options of :func:`export_map` without a model (``potmap export`` checks them
    before it reads the map): a ``ValidationError`` names the first bad one.

    Examples
    --------
    >>> check_export_options("png", resolution=0.1)
    >>> check_export_options("tiff")
    Traceback (most recent call last):
    ...
    potmap.errors.ValidationError: format must be one of ('pgm', 'png', 'npz', 'grid', 'mcap', 'foxglove'), got 'tiff'
    """
    check_in("format", format, FORMATS)
    check_in("mode", mode, MODES)
    _check_std_threshold(std_threshold)
    if area is not None:
        _check_area(area)
    if resolution is not None:
        check_positive("resolution", resolution)


def export_map(model, path: str | os.PathLike, format: str = "pgm", *,
               resolution: float | None = None, area=None,
               std_threshold: float | None = DEFAULT_STD_THRESHOLD,
               occupied_thresh: float = 0.65, free_thresh: float = 0.196,
               mode: str = "trinary", negate: bool = False) -> list[Path]:
    """Export a fitted map; the one-call equivalent of ``potmap export``.

    Parameters
    ----------
    model : a fitted model (BayesianHilbertMap, KernelMap, TileStore, ...) or a MapRaster
    path : output path
        ``pgm``: the common stem of ``PATH.pgm`` and ``PATH.yaml`` (``PATH.png`` in scale
        mode); ``png``: ``PATH`` (``.png`` appended when missing); ``npz`` and ``grid``:
        ``PATH`` (``.npz`` appended when missing); ``mcap`` and ``foxglove``: ``PATH``
        (``.mcap`` appended).
    format : {"pgm", "png", "npz", "grid", "mcap", "foxglove"}
    resolution : float, optional
        Cell size in metres (default: fine enough, at most 1.5 M cells).
    area : (xmin, ymin, xmax, ymax), optional
        Default: the model's bounds. The YAML's ``origin`` is ``(xmin, ymin, 0)``.
    std_threshold : float or None, default 0.2
        Cells whose predictive std of P(occupied) exceeds this are unknown (and always cells
        with P exactly 0.5); None turns the std rule off.
    occupied_thresh, free_thresh : float
        map_server thresholds (``pgm`` and ``mcap``).
    mode : {"trinary", "scale"}
        map_server mode (``pgm`` and ``mcap``).
    negate : bool
        map_server's ``negate`` (``pgm`` only).

    Returns
    -------
    list of Path
        The files written (``pgm``: ``[image, yaml]``).

    Raises
    ------
    ValidationError
        A bad parameter (the message names it, its value and what is allowed).
    PotmapError
        A file could not be written (read-only folder, full disk); nothing is left behind.

    Examples
    --------
    >>> from potmap.models import KernelMap
    >>> km = KernelMap([[1.0, 1.0]], [2.0], [6.0], [0.01])
    >>> export_map(km, "out/map", "pgm", resolution=0.05)     # doctest: +SKIP
    [PosixPath('out/map.pgm'), PosixPath('out/map.yaml')]
    """
    check_export_options(format, mode=mode, std_threshold=std_threshold)
    if format in ("pgm", "mcap"):
        occupied_thresh, free_thresh = _check_thresholds(occupied_thresh, free_thresh)
    if format == "pgm":
        _unknown_pixel(occupied_thresh, free_thresh, prefer_205=False)
    if not isinstance(negate, (bool, np.bool_, int)):
        raise ValidationError(f"negate must be a bool, got {negate!r}")
    if format == "foxglove":
        from .foxglove_mcap import import_foxglove

        import_foxglove("--format foxglove")  # before the raster is predicted
    if isinstance(model, MapRaster):
        if resolution is not None or area is not None:
            raise ValidationError("resolution and area must be None when model is a MapRaster")
        raster = model
    else:
        if area is not None:
            area = _check_area(area)
        if resolution is not None:
            resolution = check_positive("resolution", resolution)
        raster = rasterize(model, resolution=resolution, area=area)
    if format == "pgm":
        return write_ros_map(raster, path, mode=mode, negate=bool(negate),
                             occupied_thresh=occupied_thresh, free_thresh=free_thresh,
                             std_threshold=std_threshold)
    if format == "png":
        return [write_png(raster, _with_ext(path, ".png"), std_threshold=std_threshold)]
    if format == "npz":
        return [save_raster(raster, _with_ext(path, ".npz"))]
    if format == "foxglove":
        return [write_foxglove_mcap(raster, _with_ext(path, ".mcap"),
                                    kernels=None if model is raster else model)]
    if format == "mcap":
        return [write_occupancy_mcap(raster, _with_ext(path, ".mcap"), mode=mode,
                                     occupied_thresh=occupied_thresh, free_thresh=free_thresh,
                                     std_threshold=std_threshold)]
    grid = occupancy_grid(raster, std_threshold=std_threshold)
    thr = None if std_threshold is None else float(std_threshold)
    return [save_occupancy_grid(grid, _with_ext(path, ".npz"), std_threshold=thr)]
