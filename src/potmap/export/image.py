"""PNG export of a raster's occupancy probability."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ._files import _write_files
from .raster import DEFAULT_STD_THRESHOLD, MapRaster, unknown_mask


def write_png(raster: MapRaster, path: str | os.PathLike, *,
              std_threshold: float | None = DEFAULT_STD_THRESHOLD, colorbar: bool = True,
              title: str = "") -> Path:
    """Write the probability as a PNG, atomically; unknown cells grey.

    ``colorbar=True``: a figure in metres with a colour bar (matplotlib); ``colorbar=False``:
    a plain RGB image, one pixel per cell, image row 0 at the top.

    Examples
    --------
    >>> write_png(rasterize(model), "map.png")   # doctest: +SKIP
    """
    path = Path(path)
    unknown = unknown_mask(raster, std_threshold)
    prob = np.ma.masked_array(raster.probability, mask=unknown)
    if not colorbar:
        import matplotlib

        rgba = matplotlib.colormaps["RdYlBu_r"].with_extremes(bad=(0.6, 0.6, 0.6, 1.0))(
            prob, bytes=True)
        img = np.ascontiguousarray(rgba[::-1, :, :3])

        def _plain(tmp: Path) -> None:
            from PIL import Image

            Image.fromarray(img).save(tmp, format="PNG")

        return _write_files([(path, _plain)])[0]

    import matplotlib
    from matplotlib.figure import Figure  # no pyplot: the user's backend is left alone

    xmin, ymin, xmax, ymax = raster.extent
    aspect = (ymax - ymin) / max(xmax - xmin, 1e-9)
    fig = Figure(figsize=(7.5, max(3.0, min(12.0, 6.5 * aspect)) + 0.6))
    ax = fig.add_subplot(1, 1, 1)
    cmap = matplotlib.colormaps["RdYlBu_r"].with_extremes(bad=(0.6, 0.6, 0.6, 1.0))
    im = ax.imshow(prob, origin="lower", extent=(xmin, xmax, ymin, ymax), cmap=cmap, vmin=0,
                   vmax=1, interpolation="nearest")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal")
    ax.set_title(title or "occupancy probability P(occupied) (grey: unknown)")
    fig.colorbar(im, ax=ax, shrink=0.8, label="P(occupied)")
    return _write_files([(path, lambda tmp: fig.savefig(tmp, format="png", dpi=110,
                                                         bbox_inches="tight"))])[0]
