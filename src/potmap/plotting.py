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
from .export.raster import DEFAULT_STD_THRESHOLD, MapRaster, unknown_mask
from .io.atomic import atomic_write

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.figure import Figure

__all__ = ["map_raster", "plot_map", "plot_reliability", "default_resolution", "model_bounds",
           "new_figure"]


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


def write_figure(fig, out: str | Path) -> Path:
    out = Path(out)
    fmt = out.suffix.lstrip(".") or "png"
    return atomic_write(out, lambda tmp: fig.savefig(tmp, format=fmt, dpi=110,
                                                     bbox_inches="tight"))


def plot_map(model, out: str | Path, *, area=None, resolution: float | None = None,
             title: str = "", kernels: bool = False, points=None, bounds=UNSET,
             std_threshold: float | None = DEFAULT_STD_THRESHOLD) -> Path:
    """Write a PNG with the occupancy probability and its standard deviation side by side.

    Unknown cells (the export's rule, :func:`~potmap.export.raster.unknown_mask`: a std above
    ``std_threshold`` or P exactly 0.5) are drawn grey in the probability panel, not as a
    colour of its scale.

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
    std_threshold : float or None, default 0.2
        Cells with a larger std are unknown (grey); None: only P == 0.5 is.
    """
    import matplotlib
    from matplotlib.collections import EllipseCollection

    bounds = renamed_keyword("plot_map", "bounds", bounds, "area", area)
    if bounds is None:
        bounds = model_bounds(model)
    res = default_resolution(bounds) if resolution is None else float(resolution)
    p, sd = map_raster(model, bounds, res)
    unknown = unknown_mask(MapRaster(p, sd, res, (bounds[0], bounds[1])), std_threshold)
    shown = np.where(unknown, np.nan, p)
    xmin, ymin, xmax, ymax = bounds
    extent = (xmin, xmax, ymin, ymax)
    aspect = (ymax - ymin) / max(xmax - xmin, 1e-9)
    fig = new_figure(figsize=(13, max(3.5, min(12, 6.2 * aspect)) + 0.6))
    axes = fig.subplots(1, 2)
    panels = [(shown, "occupancy probability P(occupied) (grey: unknown)", "RdYlBu_r", (0, 1)),
              (sd, "standard deviation of P(occupied)", "viridis", (0, None))]
    for ax, (img, label, cmap, (lo, hi)) in zip(axes, panels, strict=True):
        cm = matplotlib.colormaps[cmap].with_extremes(bad="0.6")
        im = ax.imshow(img, origin="lower", extent=extent, cmap=cm, vmin=lo,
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
    return write_figure(fig, out)


def plot_reliability(counts, confidence, frequency, out: str | Path, *, title: str = "",
                     ece: float | None = None) -> Path:
    """Write a reliability diagram: per probability bin, the fraction of test points that
    is occupied against the mean predicted P(occupied) (the diagonal is a calibrated map),
    with the number of points per bin below (:func:`potmap.evaluation.metrics.reliability`).
    """
    counts = np.asarray(counts, dtype=np.float64)
    conf = np.asarray(confidence, dtype=np.float64)
    freq = np.asarray(frequency, dtype=np.float64)
    n_bins = counts.size
    edges = np.linspace(0.0, 1.0, n_bins + 1)
    fig = new_figure(figsize=(5.5, 6.5))
    top, bottom = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [3, 1]})
    top.plot([0, 1], [0, 1], "--", color="0.5", lw=1, label="calibrated")
    k = counts > 0
    top.bar(edges[:-1][k], freq[k], width=1.0 / n_bins, align="edge", alpha=0.35,
            edgecolor="k", label="fraction occupied")
    top.plot(conf[k], freq[k], "o-", ms=3, color="C3", label="at the bin's mean P")
    top.set_ylabel("fraction of test points occupied")
    top.set_xlim(0, 1)
    top.set_ylim(0, 1)
    top.legend(loc="upper left", fontsize=8)
    top.set_title(title + (f"  (ECE {ece:.4f})" if ece is not None else ""), fontsize=9)
    bottom.bar(edges[:-1], counts, width=1.0 / n_bins, align="edge", color="0.5")
    bottom.set_yscale("log")
    bottom.set_xlabel("predicted P(occupied)")
    bottom.set_ylabel("points")
    return write_figure(fig, out)
