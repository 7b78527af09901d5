"""Rasters of a fitted map: :func:`rasterize` and :func:`unknown_mask`.

:class:`MapRaster` and the cell convention live in :mod:`potmap.data.raster` (re-exported here).
"""

from __future__ import annotations

import math

import numpy as np

from .._validation import check_positive
from ..data.raster import MapRaster, check_area, default_resolution, grid_shape, model_bounds
from ..data.raster import cell_centres as _cell_centres
from ..errors import ValidationError

_check_area = check_area  # the old private name (mapping.tiles used it)

__all__ = ["DEFAULT_STD_THRESHOLD", "MapRaster", "rasterize", "unknown_mask"]

#: predictive standard deviation of P(occupied) above which a cell is unknown. Unobserved
#: space of a BHM with the default prior (``prior_var=10``) has a std of about 0.35, observed
#: space mostly below 0.1.
DEFAULT_STD_THRESHOLD = 0.2

_MAX_CELLS = 100_000_000
_PREDICT_CHUNK = 1_000_000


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
        Cell size in metres; default :func:`potmap.data.raster.default_resolution` of the area.
    area : (xmin, ymin, xmax, ymax), optional
        Default :func:`potmap.data.raster.model_bounds`. The raster starts at ``(xmin, ymin)``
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
    bounds = check_area(model_bounds(model) if area is None else area)
    res = default_resolution(bounds) if resolution is None else check_positive(
        "resolution", resolution)
    xmin, ymin, xmax, ymax = bounds
    ny, nx = grid_shape(bounds, res)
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
