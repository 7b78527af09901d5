"""Rasters of a fitted map: :class:`MapRaster`, :func:`rasterize` and :func:`unknown_mask`."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .._validation import check_positive
from ..errors import ValidationError

#: predictive standard deviation of P(occupied) above which a cell is unknown. Unobserved
#: space of a BHM with the default prior (``prior_var=10``) has a std of about 0.35, observed
#: space mostly below 0.1.
DEFAULT_STD_THRESHOLD = 0.2

_MAX_CELLS = 100_000_000
_PREDICT_CHUNK = 1_000_000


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
        return _cell_centres(self.origin, self.resolution, self.width, self.height)


def _cell_centres(origin, res: float, nx: int, ny: int) -> np.ndarray:
    xs = origin[0] + (np.arange(nx) + 0.5) * res
    ys = origin[1] + (np.arange(ny) + 0.5) * res
    gx, gy = np.meshgrid(xs, ys)
    return np.column_stack([gx.ravel(), gy.ravel()])


def _check_area(area) -> tuple[float, float, float, float]:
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


def _predict_p_std(model, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if hasattr(model, "predict_std"):
        p, sd = model.predict_std(pts)
    elif hasattr(model, "predict_logit"):
        from ..models.predictive import probability_mean_std

        p, sd = probability_mean_std(*model.predict_logit(pts))
    elif hasattr(model, "predict_proba"):
        p = np.asarray(model.predict_proba(pts))[:, 1]
        sd = np.full_like(p, np.nan, dtype=np.float64)
    else:
        raise ValidationError(
            f"model must have predict_std, predict_logit or predict_proba; got "
            f"{type(model).__name__}")
    return np.asarray(p, dtype=np.float64), np.asarray(sd, dtype=np.float64)


def rasterize(model, *, resolution: float | None = None, area=None) -> MapRaster:
    """Predict a model's occupancy probability and its std on a raster.

    Parameters
    ----------
    model : a fitted model (BayesianHilbertMap, KernelMap, TileStore, ...)
        Uses ``predict_std`` when present, else ``predict_logit`` (std by quadrature), else
        ``predict_proba`` (std NaN).
    resolution : float, optional
        Cell size in metres; default :func:`potmap.plotting.default_resolution` of the area.
    area : (xmin, ymin, xmax, ymax), optional
        Default :func:`potmap.plotting.model_bounds`. The raster starts at ``(xmin, ymin)``
        and has ``ceil((xmax - xmin) / resolution)`` columns (likewise rows), so it may reach
        up to one cell beyond ``xmax`` / ``ymax``.

    Examples
    --------
    >>> from potmap.models import KernelMap
    >>> km = KernelMap([[1.0, 1.0]], [2.0], [6.0], [0.01])
    >>> r = rasterize(km, area=(0, 0, 2, 1), resolution=0.5)
    >>> r.probability.shape, r.origin
    ((2, 4), (0.0, 0.0))
    """
    from ..plotting import default_resolution, model_bounds

    bounds = _check_area(model_bounds(model) if area is None else area)
    res = default_resolution(bounds) if resolution is None else check_positive(
        "resolution", resolution)
    xmin, ymin, xmax, ymax = bounds
    nx = max(1, math.ceil((xmax - xmin) / res - 1e-9))
    ny = max(1, math.ceil((ymax - ymin) / res - 1e-9))
    if nx * ny > _MAX_CELLS:
        raise ValidationError(
            f"resolution={resolution!r} gives {nx} x {ny} = {nx * ny} cells over area {bounds}; "
            f"allowed at most {_MAX_CELLS}: use a coarser resolution or a smaller area")
    pts = _cell_centres((xmin, ymin), res, nx, ny)
    p = np.empty(pts.shape[0])
    sd = np.empty(pts.shape[0])
    for s in range(0, pts.shape[0], _PREDICT_CHUNK):
        p[s:s + _PREDICT_CHUNK], sd[s:s + _PREDICT_CHUNK] = _predict_p_std(
            model, pts[s:s + _PREDICT_CHUNK])
    return MapRaster(p.reshape(ny, nx), sd.reshape(ny, nx), res, (xmin, ymin))


def _check_std_threshold(std_threshold) -> float:
    if std_threshold is None:
        return math.inf
    return check_positive("std_threshold", std_threshold, strict=False, allow_inf=True)


def unknown_mask(raster: MapRaster, std_threshold: float | None = DEFAULT_STD_THRESHOLD
                 ) -> np.ndarray:
    """Cells the model knows nothing about: ``std > std_threshold`` or ``p == 0.5`` exactly.

    A NaN std (a model without uncertainty) never makes a cell unknown; ``std_threshold=None``
    turns the std rule off. Non-finite probabilities are unknown.

    Examples
    --------
    >>> import numpy as np
    >>> r = MapRaster(np.array([[0.5, 0.9, 0.9]]), np.array([[0.0, 0.01, 0.3]]), 1.0, (0, 0))
    >>> unknown_mask(r, 0.2).tolist()
    [[True, False, True]]
    """
    thr = _check_std_threshold(std_threshold)
    p, sd = raster.probability, raster.std
    with np.errstate(invalid="ignore"):
        high = np.where(np.isnan(sd), False, sd > thr)
    return (p == 0.5) | high | ~np.isfinite(p)
