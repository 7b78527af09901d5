"""Rasters: the one cell convention of potmap, and the :class:`MapRaster` container.

Every raster in potmap (map figures, exported maps, query-time measurements, the tile
store's area queries) is laid out the same way:

* it starts at the lower-left corner ``(xmin, ymin)`` of its area;
* cell ``[j, i]`` (row ``j`` from the bottom, column ``i`` from the left) is the square
  ``[xmin + i * res, xmin + (i + 1) * res) x [ymin + j * res, ymin + (j + 1) * res)`` and is
  predicted at its centre;
* it has ``ceil((xmax - xmin) / res)`` columns and ``ceil((ymax - ymin) / res)`` rows (at
  least one of each), so it covers the whole area and may reach up to one cell beyond
  ``xmax`` / ``ymax``.

This module is at the bottom of the layers (it imports only numpy and the validation
helpers): models, mapping, evaluation, plots and export all use it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .._validation import check_positive
from ..errors import ValidationError

__all__ = ["MapRaster", "cell_centres", "check_area", "grid_shape", "raster",
           "default_resolution", "model_bounds"]


@dataclass(frozen=True, eq=False)
class MapRaster:
    """Occupancy probability and its standard deviation on a regular raster.

    Attributes
    ----------
    probability, std : (height, width) float64 arrays
        ``P(occupied)`` and its standard deviation at the cell centres; row 0 is the bottom
        row. ``std`` is NaN for models that give no uncertainty.
    resolution : float
        Cell size in metres.
    origin : (x, y)
        Lower-left corner of the lower-left cell (cell ``[0, 0]``), in metres.

    Examples
    --------
    >>> import numpy as np
    >>> r = MapRaster(np.full((2, 3), 0.5), np.zeros((2, 3)), 0.1, (0.0, 0.0))
    >>> r.width, r.height
    (3, 2)
    """

    probability: np.ndarray
    std: np.ndarray
    resolution: float
    origin: tuple[float, float]

    def __post_init__(self) -> None:
        p = np.asarray(self.probability, dtype=np.float64)
        s = np.asarray(self.std, dtype=np.float64)
        if p.ndim != 2 or p.shape[0] < 1 or p.shape[1] < 1:
            raise ValidationError(f"probability must be a non-empty 2-D array, got shape {p.shape}")
        if s.shape != p.shape:
            raise ValidationError(f"std must have the shape of probability {p.shape}, got {s.shape}")
        object.__setattr__(self, "probability", p)
        object.__setattr__(self, "std", s)
        object.__setattr__(self, "resolution", check_positive("resolution", self.resolution))
        ox, oy = (float(v) for v in self.origin)
        if not (math.isfinite(ox) and math.isfinite(oy)):
            raise ValidationError(f"origin must be finite, got {self.origin!r}")
        object.__setattr__(self, "origin", (ox, oy))

    @property
    def height(self) -> int:
        return int(self.probability.shape[0])

    @property
    def width(self) -> int:
        return int(self.probability.shape[1])

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """``(xmin, ymin, xmax, ymax)`` of the raster's outer edges."""
        x0, y0 = self.origin
        return (x0, y0, x0 + self.width * self.resolution, y0 + self.height * self.resolution)

    def cell_centres(self) -> np.ndarray:
        """``(height * width, 2)`` cell centres, row-major from the lower-left."""
        return cell_centres(self.origin, self.resolution, self.width, self.height)


def cell_centres(origin, res: float, nx: int, ny: int) -> np.ndarray:
    """``(ny * nx, 2)`` centres of the cells of a raster with lower-left corner ``origin``,
    row-major from the lower-left (cell ``[j, i]`` is centred on ``origin + (i + .5, j + .5) * res``)."""
    xs = origin[0] + (np.arange(nx) + 0.5) * res
    ys = origin[1] + (np.arange(ny) + 0.5) * res
    gx, gy = np.meshgrid(xs, ys)
    return np.column_stack([gx.ravel(), gy.ravel()])


def check_area(area) -> tuple[float, float, float, float]:
    """``area`` as four finite floats ``(xmin, ymin, xmax, ymax)`` with positive extent."""
    try:
        vals = tuple(float(v) for v in area)
    except (TypeError, ValueError):
        raise ValidationError(
            f"area must be four numbers (xmin, ymin, xmax, ymax), got {area!r}") from None
    if len(vals) != 4 or not all(math.isfinite(v) for v in vals):
        raise ValidationError(
            f"area must be four finite numbers (xmin, ymin, xmax, ymax), got {area!r}")
    xmin, ymin, xmax, ymax = vals
    if not (xmax > xmin and ymax > ymin):
        raise ValidationError(
            f"area must have xmax > xmin and ymax > ymin, got {area!r}")
    return vals


def grid_shape(bounds, resolution: float) -> tuple[int, int]:
    """``(ny, nx)``: rows and columns of the raster over ``bounds`` at ``resolution``."""
    xmin, ymin, xmax, ymax = bounds
    nx = max(1, math.ceil((xmax - xmin) / resolution - 1e-9))
    ny = max(1, math.ceil((ymax - ymin) / resolution - 1e-9))
    return ny, nx


def raster(bounds, resolution: float) -> tuple[np.ndarray, tuple[int, int]]:
    """Cell centres of the raster over ``bounds = (xmin, ymin, xmax, ymax)``.

    Returns
    -------
    points : ndarray of shape (ny * nx, 2)
        Row-major from the lower-left.
    shape : (ny, nx)

    Examples
    --------
    >>> pts, shape = raster((0.0, 0.0, 1.0, 0.5), 0.5)
    >>> shape, pts.tolist()
    ((1, 2), [[0.25, 0.25], [0.75, 0.25]])
    """
    res = check_positive("resolution", resolution)
    xmin, ymin = float(bounds[0]), float(bounds[1])
    ny, nx = grid_shape(bounds, res)
    return cell_centres((xmin, ymin), res, nx, ny), (ny, nx)


#: cell sizes a default resolution is rounded up to, times a power of ten (0.05, 0.1, 0.2,
#: 0.25, 0.5, 1, 2, 2.5, 5, 10 ... m)
READABLE_STEPS = (1.0, 2.0, 2.5, 5.0, 10.0)


def readable_step(value: float) -> float:
    """The smallest of 1, 2, 2.5 and 5 times a power of ten that is >= ``value`` (> 0).

    Examples
    --------
    >>> readable_step(0.0880795), readable_step(0.05), readable_step(0.21), readable_step(3)
    (0.1, 0.05, 0.25, 5.0)
    """
    value = check_positive("value", value)
    exp = math.floor(math.log10(value))
    for step in READABLE_STEPS:
        # round() so that 0.05 stays 0.05 (not 0.05000000000000001 -> 0.1)
        candidate = round(step * 10.0 ** exp, 12 - exp if exp < 0 else 12)
        if candidate >= value * (1 - 1e-12):
            return float(candidate)
    return float(10.0 ** (exp + 1))  # pragma: no cover - 10 * 10^exp is always >= value


def default_resolution(bounds, max_cells: int = 1_500_000, finest: float = 0.05) -> float:
    """The finest readable cell size (:func:`readable_step`: 0.05, 0.1, 0.2, 0.25, 0.5 ... m,
    at least ``finest`` m) that keeps ``bounds`` under ``max_cells``.

    Examples
    --------
    >>> default_resolution((0, 0, 100, 130))       # 0.0931 m would give exactly 1.5 M cells
    0.1
    """
    xmin, ymin, xmax, ymax = bounds
    area = max((xmax - xmin) * (ymax - ymin), 1e-9)
    return readable_step(max(finest, float(np.sqrt(area / max_cells))))


#: how far beyond its data's extent a map's default area reaches [m] (plots and exports)
MAP_MARGIN = 2.0


def _data_extent(model):
    """The extent of the data a fitted model learned from, where it knows it (else None)."""
    for obj in (model, getattr(model, "bhm_", None), getattr(model, "kernel_map_", None)):
        if obj is None:
            continue
        for name in ("extent_", "bias_extent"):
            ext = getattr(obj, name, None)  # NotFittedError is an AttributeError: None
            if ext is not None:
                return ext
    return None


def model_bounds(model) -> tuple[float, float, float, float]:
    """The area a fitted model covers: the extent of its data plus :data:`MAP_MARGIN` where the
    model knows it (BHM, ABHM, online RePOT, a kernel map with a bias), else its hinge grid's
    extent, else its ``bounds()``."""
    ext = _data_extent(model)
    if ext is not None:
        e = np.asarray(ext, dtype=np.float64)
        return (float(e[0] - MAP_MARGIN), float(e[1] - MAP_MARGIN), float(e[2] + MAP_MARGIN),
                float(e[3] + MAP_MARGIN))
    if hasattr(model, "grid_"):
        g = model.grid_
        lo = np.asarray(g.origin)
        hi = lo + (np.asarray(g.shape) - 1) * g.spacing
        return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])
    if hasattr(model, "bounds"):
        return model.bounds()
    raise ValidationError("cannot tell this model's area; pass area=(xmin, ymin, xmax, ymax)")
