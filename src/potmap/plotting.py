"""Map figures: occupancy probability and its standard deviation in world coordinates.

matplotlib is imported lazily and figures are :class:`matplotlib.figure.Figure` objects on an
Agg canvas (no pyplot), so ``import potmap`` never needs a display and drawing a figure never
changes the caller's matplotlib backend. Rasters follow :mod:`potmap.data.raster`.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ._validation import UNSET, renamed_keyword
from .data.raster import default_resolution, model_bounds, raster
from .io.atomic import atomic_write

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.figure import Figure

__all__ = ["map_raster", "plot_map", "default_resolution", "model_bounds", "new_figure"]


def new_figure(figsize: tuple[float, float] | None = None, **kwargs) -> Figure:
    """A headless :class:`~matplotlib.figure.Figure` on an Agg canvas (pyplot is not used).

    Parameters
    ----------
    figsize : (width, height) in inches, optional
    **kwargs
        Passed to :class:`~matplotlib.figure.Figure`.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, **kwargs)
    FigureCanvasAgg(fig)
    return fig


def map_raster(model, bounds, resolution: float):
    """Probability and standard deviation rasters ``(ny, nx)`` over ``bounds``."""
    pts, shape = raster(bounds, resolution)
    if hasattr(model, "predict_std"):
        p, sd = model.predict_std(pts)
    else:
        p = model.predict_proba(pts)[:, 1]
        sd = np.full_like(p, np.nan)
    return p.reshape(shape), sd.reshape(shape)


def _savefig(fig, out: str | Path) -> Path:
    out = Path(out)
    fmt = out.suffix.lstrip(".") or "png"
    return atomic_write(out, lambda tmp: fig.savefig(tmp, format=fmt, dpi=110,
                                                     bbox_inches="tight"))


def plot_map(model, out: str | Path, *, area=None, resolution: float | None = None,
             title: str = "", kernels: bool = False, points=None, bounds=UNSET) -> Path:
    """Write a PNG with the occupancy probability and its standard deviation side by side.

    Parameters
    ----------
    model : a fitted model with ``predict_proba`` (and ``predict_std`` for the second panel)
    out : path of the PNG
    area : (xmin, ymin, xmax, ymax), default the model's own bounds
        The rectangle to draw (``area``, as in ``rasterize`` and ``BayesianHilbertMap``).
    resolution : raster cell size in metres (default: fine enough, at most 1.5 M cells)
    kernels : draw kernel centres and widths (for kernel maps)
    points : optional (n, 2) array drawn as small dots (e.g. LIDAR hits)
    bounds : deprecated name of ``area``
    """
    from matplotlib.collections import EllipseCollection

    bounds = renamed_keyword("plot_map", "bounds", bounds, "area", area)
    if bounds is None:
        bounds = model_bounds(model)
    res = default_resolution(bounds) if resolution is None else float(resolution)
    p, sd = map_raster(model, bounds, res)
    xmin, ymin, xmax, ymax = bounds
    extent = (xmin, xmax, ymin, ymax)
    aspect = (ymax - ymin) / max(xmax - xmin, 1e-9)
    fig = new_figure(figsize=(13, max(3.5, min(12, 6.2 * aspect)) + 0.6))
    axes = fig.subplots(1, 2)
    panels = [(p, "occupancy probability P(occupied)", "RdYlBu_r", (0, 1)),
              (sd, "standard deviation of P(occupied)", "viridis", (0, None))]
    for ax, (img, label, cmap, (lo, hi)) in zip(axes, panels, strict=True):
        im = ax.imshow(img, origin="lower", extent=extent, cmap=cmap, vmin=lo,
                       vmax=hi if hi is not None else np.nanmax(img) if np.isfinite(img).any()
                       else 1, interpolation="nearest")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_title(label)
        ax.set_aspect("equal")
        fig.colorbar(im, ax=ax, shrink=0.8)
    if kernels and hasattr(model, "hinges"):
        from .features import gamma_to_lengthscale

        ls = gamma_to_lengthscale(model.gammas)
        ec = EllipseCollection(2 * ls, 2 * ls, np.zeros_like(ls), units="xy",
                               offsets=model.hinges, offset_transform=axes[0].transData,
                               facecolors="none", edgecolors="k", linewidths=0.25, alpha=0.35)
        axes[0].add_collection(ec)
    if points is not None:
        pts = np.asarray(points)
        axes[0].plot(pts[:, 0], pts[:, 1], ",", color="k", alpha=0.3)
    if title:
        fig.suptitle(title)
    return _savefig(fig, out)
