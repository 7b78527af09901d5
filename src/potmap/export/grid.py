"""The ``nav_msgs/OccupancyGrid``-shaped map: :class:`OccupancyGrid` (int8 0..100, -1 unknown)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .._validation import check_positive
from ..errors import ValidationError
from .raster import DEFAULT_STD_THRESHOLD, MapRaster, rasterize, unknown_mask


@dataclass(frozen=True, eq=False)
class OccupancyGrid:
    """A ``nav_msgs/OccupancyGrid``-shaped map.

    Attributes
    ----------
    data : (width * height,) int8
        Occupancy in percent (0..100), -1 unknown; row-major starting at the lower-left, so
        ``data[0]`` is the cell at ``origin`` and ``data[i * width + j]`` the cell ``j``
        columns right of and ``i`` rows above it.
    resolution : float
        Metres per cell.
    width, height : int
        Cells along x and y.
    origin : (x, y, yaw)
        Pose of the lower-left corner of cell 0 (``yaw`` is always 0 here).

    Examples
    --------
    >>> import numpy as np
    >>> g = OccupancyGrid(np.array([0, 100, -1, 50], np.int8), 0.5, 2, 2, (0.0, 0.0, 0.0))
    >>> g.as_2d()[1].tolist()          # the upper row
    [-1, 50]
    >>> g.cell_of(0.75, 0.25)          # (row, column) of a point
    (0, 1)
    """

    data: np.ndarray
    resolution: float
    width: int
    height: int
    origin: tuple[float, float, float]

    def __post_init__(self) -> None:
        d = np.asarray(self.data)
        if d.dtype != np.int8:
            raise ValidationError(f"data must be int8, got {d.dtype}")
        d = d.reshape(-1)
        if d.size != int(self.width) * int(self.height):
            raise ValidationError(
                f"data must have width * height = {int(self.width) * int(self.height)} values, "
                f"got {d.size}")
        if ((d < -1) | (d > 100)).any():
            raise ValidationError("data values must be -1 (unknown) or 0..100")
        object.__setattr__(self, "data", d)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))
        object.__setattr__(self, "resolution", check_positive("resolution", self.resolution))
        o = tuple(float(v) for v in self.origin)
        if len(o) == 2:
            o = (*o, 0.0)
        if len(o) != 3:
            raise ValidationError(f"origin must be (x, y, yaw), got {self.origin!r}")
        object.__setattr__(self, "origin", o)

    def as_2d(self) -> np.ndarray:
        """``(height, width)`` view; row 0 is the bottom row (``y`` nearest ``origin[1]``)."""
        return self.data.reshape(self.height, self.width)

    def cell_of(self, x: float, y: float) -> tuple[int, int]:
        """``(row, column)`` of the cell holding the point ``(x, y)`` (yaw 0)."""
        j = math.floor((x - self.origin[0]) / self.resolution)
        i = math.floor((y - self.origin[1]) / self.resolution)
        return i, j


def occupancy_grid(source, *, resolution: float | None = None, area=None,
                   std_threshold: float | None = DEFAULT_STD_THRESHOLD) -> OccupancyGrid:
    """An :class:`OccupancyGrid` of a model or a :class:`MapRaster`.

    Cells hold ``rint(100 * P(occupied))``; unknown cells (see :func:`unknown_mask`) hold -1.

    Examples
    --------
    >>> from potmap.models import KernelMap
    >>> km = KernelMap([[0.25, 0.25]], [50.0], [6.0], [0.01])
    >>> g = occupancy_grid(km, area=(0, 0, 1, 0.5), resolution=0.5)
    >>> g.data.tolist()                # the kernel's cell, then a cell it never reaches
    [100, -1]
    """
    raster = source if isinstance(source, MapRaster) else rasterize(
        source, resolution=resolution, area=area)
    unknown = unknown_mask(raster, std_threshold)
    p = np.where(unknown, 0.0, raster.probability)
    data = np.rint(np.clip(p, 0.0, 1.0) * 100.0).astype(np.int8)
    data[unknown] = -1
    return OccupancyGrid(data.reshape(-1), raster.resolution, raster.width, raster.height,
                         (*raster.origin, 0.0))
