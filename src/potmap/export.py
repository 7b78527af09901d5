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

import math
import os
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ._validation import check_in, check_positive
from .errors import FileFormatError, PotmapError, ValidationError
from .io.atomic import atomic_write, load_npz, save_npz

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
]

#: formats of :func:`export_map`
FORMATS = ("pgm", "png", "npz", "grid")
#: map_server modes this module writes
MODES = ("trinary", "scale")
#: predictive standard deviation of P(occupied) above which a cell is unknown. Unobserved
#: space of a BHM with the default prior (``prior_var=10``) has a std of about 0.35, observed
#: space mostly below 0.1.
DEFAULT_STD_THRESHOLD = 0.2

_MAX_CELLS = 100_000_000
_RASTER_KIND, _RASTER_VERSION = "occupancy-raster", 1
_GRID_KIND, _GRID_VERSION = "occupancy-grid", 1
# map_saver's trinary pixel values
_PIX_OCCUPIED, _PIX_FREE, _PIX_UNKNOWN = 0, 254, 205
_PREDICT_CHUNK = 1_000_000


# ---------------------------------------------------------------------------- rasters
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
        from .models.predictive import probability_mean_std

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
    from .plotting import default_resolution, model_bounds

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


# ---------------------------------------------------------------------------- OccupancyGrid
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


# ---------------------------------------------------------------------------- map_server
def _check_thresholds(occupied_thresh, free_thresh) -> tuple[float, float]:
    occ = check_positive("occupied_thresh", occupied_thresh)
    free = check_positive("free_thresh", free_thresh)
    if not occ < 1.0:
        raise ValidationError(f"occupied_thresh must be < 1 (allowed: 0 < free_thresh < "
                              f"occupied_thresh < 1), got {occupied_thresh!r}")
    if not free < occ:
        raise ValidationError(
            f"free_thresh must be < occupied_thresh={occ!r} (allowed: 0 < free_thresh < "
            f"occupied_thresh < 1), got {free_thresh!r}")
    return occ, free


def _unknown_pixel(occ: float, free: float, *, prefer_205: bool) -> int:
    """A grey level map_server reads as neither occupied nor free (before ``negate``)."""
    def ok(x: int) -> bool:
        o = (255 - x) / 255.0
        return free <= o <= occ
    if prefer_205 and ok(_PIX_UNKNOWN):
        return _PIX_UNKNOWN
    x = int(np.rint(255.0 * (1.0 - 0.5 * (occ + free))))
    if ok(x):
        return x
    for x in range(256):
        if ok(x):
            return x
    raise ValidationError(
        f"occupied_thresh={occ!r} and free_thresh={free!r} are closer than one grey level "
        "(1/255): no pixel value would read back as unknown; allowed: occupied_thresh - "
        "free_thresh >= 1/255")


def ros_map_image(raster: MapRaster, *, mode: str = "trinary", negate: bool = False,
                  occupied_thresh: float = 0.65, free_thresh: float = 0.196,
                  std_threshold: float | None = DEFAULT_STD_THRESHOLD) -> np.ndarray:
    """The map_server image of a raster, image row 0 at the top (largest ``y``).

    ``mode="trinary"``: ``(height, width)`` uint8 with occupied 0 (``p > occupied_thresh``),
    free 254 (``p < free_thresh``) and 205 otherwise and where unknown (map_saver's values).
    ``mode="scale"``: ``(height, width, 4)`` uint8 RGBA, grey level ``rint(255 (1 - p))`` (so
    map_server's ``(255 - x) / 255`` gives back ``p`` to within 1/510), unknown cells fully
    transparent (alpha 0, grey between the thresholds). With ``negate`` the grey levels are
    ``255 - x``.

    Examples
    --------
    >>> import numpy as np
    >>> r = MapRaster(np.array([[0.9, 0.1], [0.5, 0.3]]), np.zeros((2, 2)), 1.0, (0, 0))
    >>> ros_map_image(r).tolist()      # top row first: the raster's row 1
    [[205, 205], [0, 254]]
    """
    mode = check_in("mode", mode, MODES)
    occ, free = _check_thresholds(occupied_thresh, free_thresh)
    unknown = unknown_mask(raster, std_threshold)
    p = raster.probability
    if mode == "trinary":
        grey = np.full(p.shape, _unknown_pixel(occ, free, prefer_205=True), dtype=np.uint8)
        with np.errstate(invalid="ignore"):
            grey[(p > occ) & ~unknown] = _PIX_OCCUPIED
            free_pix = _PIX_FREE if 1.0 / 255.0 < free else 255
            grey[(p < free) & ~unknown] = free_pix
        if negate:
            grey = 255 - grey
        return np.ascontiguousarray(grey[::-1])
    grey = np.rint(255.0 * (1.0 - np.clip(np.where(unknown, 0.5, p), 0.0, 1.0))).astype(np.uint8)
    grey[unknown] = _unknown_pixel(occ, free, prefer_205=False)
    if negate:
        grey = 255 - grey
    alpha = np.where(unknown, 0, 255).astype(np.uint8)
    rgba = np.stack([grey, grey, grey, alpha], axis=-1)
    return np.ascontiguousarray(rgba[::-1])


def _write_pgm(path: Path, img: np.ndarray) -> None:
    h, w = img.shape
    with open(path, "wb") as fh:
        fh.write(b"P5\n%d %d\n255\n" % (w, h))
        fh.write(np.ascontiguousarray(img, dtype=np.uint8).tobytes())


def _write_png_pixels(path: Path, img: np.ndarray) -> None:
    from PIL import Image

    Image.fromarray(np.ascontiguousarray(img, dtype=np.uint8)).save(path, format="PNG")


_SAFE_YAML = re.compile(r"^[A-Za-z0-9_./+-][A-Za-z0-9_ ./+-]*$")


def _yaml_str(s: str) -> str:
    if _SAFE_YAML.match(s) and not s.endswith(" "):
        return s
    import json

    return json.dumps(s)  # a JSON string is a valid YAML double-quoted scalar


def _ros_yaml(image_name: str, resolution: float, origin, negate: bool, occ: float,
              free: float, mode: str) -> str:
    ox, oy = (float(v) for v in origin[:2])
    return (f"image: {_yaml_str(image_name)}\n"
            f"mode: {mode}\n"
            f"resolution: {float(resolution)!r}\n"
            f"origin: [{ox!r}, {oy!r}, 0.0]\n"
            f"negate: {int(bool(negate))}\n"
            f"occupied_thresh: {float(occ)!r}\n"
            f"free_thresh: {float(free)!r}\n")


def _ros_paths(path: str | os.PathLike, mode: str) -> tuple[Path, Path]:
    base = Path(path)
    if base.suffix.lower() in (".pgm", ".yaml", ".yml", ".png"):
        base = base.with_suffix("")
    ext = ".png" if mode == "scale" else ".pgm"
    return base.with_name(base.name + ext), base.with_name(base.name + ".yaml")


def write_ros_map(raster: MapRaster, path: str | os.PathLike, *, mode: str = "trinary",
                  negate: bool = False, occupied_thresh: float = 0.65, free_thresh: float = 0.196,
                  std_threshold: float | None = DEFAULT_STD_THRESHOLD) -> list[Path]:
    """Write a ROS map_server map: image + YAML side by side, atomically.

    ``path`` is the common stem (a ``.pgm``/``.yaml`` suffix is dropped): ``mode="trinary"``
    writes ``PATH.pgm`` (binary P5, 8-bit grey), ``mode="scale"`` writes ``PATH.png`` (RGBA:
    unknown cells are transparent; PGM has no alpha channel). The YAML names the image by
    its file name, relative to the YAML. See :func:`ros_map_image` for the pixel values.

    Returns ``[image_path, yaml_path]``.

    Examples
    --------
    >>> import numpy as np
    >>> r = MapRaster(np.array([[0.9, 0.1]]), np.zeros((1, 2)), 0.05, (-1.0, 2.0))
    >>> files = write_ros_map(r, "maps/floor1")               # doctest: +SKIP
    >>> grid, res, origin = read_ros_map(files[1])             # doctest: +SKIP
    >>> grid.tolist(), res, origin                             # doctest: +SKIP
    ([[100, 0]], 0.05, (-1.0, 2.0, 0.0))
    """
    mode = check_in("mode", mode, MODES)
    occ, free = _check_thresholds(occupied_thresh, free_thresh)
    img = ros_map_image(raster, mode=mode, negate=negate, occupied_thresh=occ,
                        free_thresh=free, std_threshold=std_threshold)
    image_path, yaml_path = _ros_paths(path, mode)
    text = _ros_yaml(image_path.name, raster.resolution, raster.origin, negate, occ, free, mode)
    writer = _write_pgm if mode == "trinary" else _write_png_pixels
    # the YAML (the entry point) is replaced last
    return _write_files([(image_path, lambda tmp: writer(tmp, img)),
                         (yaml_path, lambda tmp: tmp.write_text(text))])


# -- reading -----------------------------------------------------------------------------
def _parse_scalar(v: str) -> Any:
    v = v.strip()
    if not v:
        return None
    if v[0] in "\"'":
        q = v[0]
        end = v.find(q, 1)
        if end < 0:
            raise ValueError(f"unterminated quoted string {v!r}")
        inner = v[1:end]
        if q == '"':
            import json

            return json.loads(v[:end + 1])
        return inner.replace("''", "'")
    if v.startswith("["):
        if not v.endswith("]"):
            raise ValueError(f"unterminated list {v!r}")
        body = v[1:-1].strip()
        return [] if not body else [_parse_scalar(x) for x in body.split(",")]
    low = v.lower()
    if low in ("true", "yes", "on"):
        return True
    if low in ("false", "no", "off"):
        return False
    try:
        return int(v)
    except ValueError:
        pass
    try:
        return float(v)
    except ValueError:
        return v


def _strip_comment(line: str) -> str:
    out, quote = [], None
    for i, ch in enumerate(line):
        if quote:
            if ch == quote:
                quote = None
        elif ch in "\"'":
            quote = ch
        elif ch == "#" and (i == 0 or line[i - 1].isspace()):
            break
        out.append(ch)
    return "".join(out)


def _load_flat_yaml(text: str) -> dict[str, Any]:
    """The flat ``key: value`` subset of YAML that map_server files use (PyYAML if present)."""
    try:
        import yaml
    except ImportError:
        yaml = None
    if yaml is not None:
        doc = yaml.safe_load(text)
        if not isinstance(doc, dict):
            raise ValueError("the YAML document is not a mapping")
        return doc
    doc: dict[str, Any] = {}
    for raw in text.splitlines():
        line = _strip_comment(raw).rstrip()
        if not line.strip() or line.strip() in ("---", "..."):
            continue
        key, sep, value = line.partition(":")
        if not sep:
            raise ValueError(f"cannot parse line {raw!r}")
        doc[key.strip()] = _parse_scalar(value)
    return doc


def _read_pgm(path: Path) -> np.ndarray:
    data = path.read_bytes()
    if data[:2] not in (b"P5", b"P2"):
        raise FileFormatError(f"{path}: not a PGM file (magic {data[:2]!r})")
    fields: list[bytes] = []
    pos = 2
    while len(fields) < 3:
        while pos < len(data) and data[pos:pos + 1].isspace():
            pos += 1
        if pos < len(data) and data[pos:pos + 1] == b"#":
            while pos < len(data) and data[pos:pos + 1] not in (b"\n", b"\r"):
                pos += 1
            continue
        start = pos
        while pos < len(data) and not data[pos:pos + 1].isspace():
            pos += 1
        if start == pos:
            raise FileFormatError(f"{path}: truncated PGM header")
        fields.append(data[start:pos])
    try:
        w, h, maxval = (int(f) for f in fields)
    except ValueError:
        raise FileFormatError(f"{path}: bad PGM header {fields!r}") from None
    if not (w > 0 and h > 0 and 0 < maxval <= 255):
        raise FileFormatError(
            f"{path}: PGM {w}x{h} with maxval {maxval} is not supported (8-bit only)")
    if data[:2] == b"P5":
        body = data[pos + 1:pos + 1 + w * h]
        if len(body) != w * h:
            raise FileFormatError(f"{path}: truncated PGM: {len(body)} of {w * h} pixels")
        img = np.frombuffer(body, dtype=np.uint8).reshape(h, w)
    else:
        vals = data[pos:].split()
        if len(vals) < w * h:
            raise FileFormatError(f"{path}: truncated PGM: {len(vals)} of {w * h} pixels")
        img = np.array([int(v) for v in vals[:w * h]], dtype=np.int64).reshape(h, w)
    if maxval != 255:
        img = np.rint(img.astype(np.float64) * 255.0 / maxval)
    return np.asarray(img, dtype=np.uint8)[:, :, None]


def _read_image(path: Path) -> np.ndarray:
    """``(h, w, channels)`` uint8 as SDL_image hands it to map_server: grey 1 channel,
    grey+alpha expanded to RGBA, RGB 3, RGBA 4 (palettes resolved)."""
    if not path.exists():
        raise FileFormatError(f"{path}: no such image file")
    with open(path, "rb") as fh:
        magic = fh.read(2)
    if magic in (b"P5", b"P2"):
        return _read_pgm(path)
    try:
        from PIL import Image

        with Image.open(path) as im:
            im.load()
            if im.mode == "P":
                im = im.convert("RGBA" if "transparency" in im.info else "RGB")
            if im.mode == "LA":
                im = im.convert("RGBA")
            if im.mode == "1":
                im = im.convert("L")
            if im.mode not in ("L", "RGB", "RGBA"):
                raise FileFormatError(f"{path}: image mode {im.mode!r} is not supported "
                                      "(8-bit grey, grey+alpha, RGB or RGBA)")
            arr = np.asarray(im, dtype=np.uint8)
    except FileFormatError:
        raise
    except Exception as exc:  # PIL raises many kinds
        raise FileFormatError(f"{path}: cannot read the image ({exc})") from None
    return arr[:, :, None] if arr.ndim == 2 else arr


def _map_server_values(pix: np.ndarray, *, negate: bool, occ_th: float, free_th: float,
                       mode: str, loader: str) -> np.ndarray:
    """map_server's pixel rules on ``(h, w, c)`` pixels (image rows top-down)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return _map_server_values_(pix, negate=negate, occ_th=occ_th, free_th=free_th,
                                   mode=mode, loader=loader)


def _map_server_values_(pix: np.ndarray, *, negate: bool, occ_th: float, free_th: float,
                        mode: str, loader: str) -> np.ndarray:
    n = pix.shape[2]
    has_alpha = n == 4
    if loader == "map_server":
        # ROS 1 map_server (image_loader.cpp)
        avg = n if (mode == "trinary" or not has_alpha) else n - 1
        color_avg = pix[:, :, :avg].astype(np.int64).sum(-1) / float(avg)
        alpha = np.ones(pix.shape[:2]) if n == 1 else pix[:, :, -1].astype(np.float64)
        if negate:
            color_avg = 255.0 - color_avg
        if mode == "raw":
            return color_avg.astype(np.uint8).view(np.int8)
        occ = (255.0 - color_avg) / 255.0
        ratio = (occ - free_th) / (occ_th - free_th)
        scaled = np.nan_to_num(1.0 + 98.0 * ratio).astype(np.int64)  # C truncation
        mid = np.where((mode == "trinary") | (alpha < 1.0), -1, scaled)
        return np.where(occ > occ_th, 100, np.where(occ < free_th, 0, mid)).astype(np.int8)
    # Nav2 map_server (map_io.cpp)
    rgb = np.repeat(pix[:, :, :1], 3, axis=2) if n == 1 else pix[:, :, :3]
    channels = rgb.astype(np.float64)
    if mode == "trinary" and has_alpha:
        channels = np.concatenate([channels, pix[:, :, 3:4].astype(np.float64)], axis=2)
    shade = channels.mean(-1) / 255.0
    occ = shade if negate else 1.0 - shade
    if mode == "raw":
        v = np.round(shade * 255.0)
        return np.where((v >= 0) & (v <= 100), v, -1).astype(np.int8)
    if mode == "trinary":
        return np.where(occ_th < occ, 100, np.where(occ < free_th, 0, -1)).astype(np.int8)
    opaque = np.ones(pix.shape[:2], bool) if not has_alpha else pix[:, :, 3] == 255
    scaled = np.nan_to_num(np.rint((occ - free_th) / (occ_th - free_th) * 100.0))
    val = np.where(occ_th < occ, 100, np.where(occ < free_th, 0, scaled))
    return np.where(opaque, val, -1).astype(np.int8)


def read_ros_map(yaml_path: str | os.PathLike, *, loader: str = "map_server"
                 ) -> tuple[np.ndarray, float, tuple[float, float, float]]:
    """Load a map_server map (YAML + image) by map_server's own rules.

    Parameters
    ----------
    yaml_path : path of the YAML file; a relative ``image`` is relative to the YAML's folder.
    loader : {"map_server", "nav2"}
        ``"map_server"``: ROS 1 ``map_server/image_loader.cpp`` (channel mean, alpha averaged
        in for trinary, scale ``1 + 98 * ratio`` truncated, unknown in scale mode only for
        fully transparent pixels between the thresholds). ``"nav2"``:
        ``nav2_map_server/map_io.cpp`` (scale ``rint(100 * ratio)``, any transparency
        unknown).

    Returns
    -------
    grid : (height, width) int8
        The OccupancyGrid data as map_server fills it, reshaped: ``grid[0]`` is the bottom
        image row, ``grid[i, j]`` the cell with lower-left corner
        ``origin + (j, i) * resolution``. 100 occupied, 0 free, -1 unknown, 1..99 (scale).
    resolution : float
    origin : (x, y, yaw) of the lower-left pixel

    Examples
    --------
    >>> grid, res, origin = read_ros_map("maps/floor1.yaml")   # doctest: +SKIP
    """
    loader = check_in("loader", loader, ("map_server", "nav2"))
    yaml_path = Path(yaml_path)
    try:
        text = yaml_path.read_text()
    except FileNotFoundError:
        raise FileFormatError(f"{yaml_path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise FileFormatError(f"{yaml_path}: cannot read ({exc})") from None
    try:
        doc = _load_flat_yaml(text)
    except Exception as exc:
        raise FileFormatError(f"{yaml_path}: not a map_server YAML file ({exc})") from None

    def need(key: str) -> Any:
        if key not in doc or doc[key] is None:
            raise FileFormatError(f"{yaml_path}: map_server YAML lacks the {key!r} field")
        return doc[key]

    try:
        image = str(need("image"))
        if not image:
            raise FileFormatError(f"{yaml_path}: the 'image' field is empty")
        res = float(need("resolution"))
        origin = tuple(float(v) for v in need("origin"))
        occ_th = float(need("occupied_thresh"))
        free_th = float(need("free_thresh"))
        negate = bool(int(need("negate")))
        mode = str(doc.get("mode") or "trinary").lower()
    except (TypeError, ValueError) as exc:
        raise FileFormatError(f"{yaml_path}: bad map_server YAML value ({exc})") from None
    if len(origin) != 3:
        raise FileFormatError(
            f"{yaml_path}: 'origin' must have 3 elements [x, y, yaw], got {len(origin)}")
    if mode not in ("trinary", "scale", "raw"):
        raise FileFormatError(
            f"{yaml_path}: mode {mode!r} is not one of ('trinary', 'scale', 'raw')")
    img_path = Path(image) if os.path.isabs(image) else yaml_path.parent / image
    pix = _read_image(img_path)
    vals = _map_server_values(pix, negate=negate, occ_th=occ_th, free_th=free_th, mode=mode,
                              loader=loader)
    return np.ascontiguousarray(vals[::-1]), res, origin  # type: ignore[return-value]


# ---------------------------------------------------------------------------- png and npz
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


# ---------------------------------------------------------------------------- writing
def _write_files(items: Sequence[tuple[Path, Callable[[Path], Any]]]) -> list[Path]:
    """Write several files, each atomically, the last one replaced last.

    All temporary files are written first (nested :func:`atomic_write` calls), then moved
    into place from the first to the last. On any failure, no temporary file remains and files
    this call created are removed again (as are folders it created); an ``OSError`` becomes a
    :class:`PotmapError` naming the path.
    """
    paths = [Path(p) for p, _ in items]
    made_dirs: list[Path] = []
    for parent in {p.parent for p in paths}:
        missing = []
        d = parent
        while not d.exists() and d != d.parent:
            missing.append(d)
            d = d.parent
        made_dirs.extend(reversed(missing))
    existed = [p.exists() for p in paths]
    created: list[Path] = []
    current = [paths[0]]

    def nest(k: int) -> None:
        path, write = paths[k], items[k][1]
        current[0] = path

        def _w(tmp: Path) -> None:
            write(tmp)
            if k > 0:
                nest(k - 1)  # earlier files go into place before this one
            current[0] = path

        atomic_write(path, _w)
        if not existed[k]:
            created.append(path)

    try:
        for d in made_dirs:
            current[0] = d
            d.mkdir(exist_ok=True)
        nest(len(items) - 1)
    except BaseException as exc:
        for p in created:
            try:
                p.unlink(missing_ok=True)
            except OSError:
                pass
        for d in reversed(made_dirs):
            try:
                d.rmdir()
            except OSError:
                pass
        if isinstance(exc, OSError):
            reason = exc.strerror or str(exc)
            raise PotmapError(f"cannot write {current[0]}: {reason}") from exc
        raise
    return paths


def _with_ext(path: str | os.PathLike, ext: str) -> Path:
    p = Path(path)
    return p if p.suffix.lower() == ext else p.with_name(p.name + ext)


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
        ``PATH`` (``.npz`` appended when missing).
    format : {"pgm", "png", "npz", "grid"}
    resolution : float, optional
        Cell size in metres (default: fine enough, at most 1.5 M cells).
    area : (xmin, ymin, xmax, ymax), optional
        Default: the model's bounds. The YAML's ``origin`` is ``(xmin, ymin, 0)``.
    std_threshold : float or None, default 0.2
        Cells whose predictive std of P(occupied) exceeds this are unknown (and always cells
        with P exactly 0.5); None turns the std rule off.
    occupied_thresh, free_thresh : float
        map_server thresholds (``pgm`` only).
    mode : {"trinary", "scale"}
        map_server mode (``pgm`` only).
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
    format = check_in("format", format, FORMATS)
    mode = check_in("mode", mode, MODES)
    _check_std_threshold(std_threshold)
    if format == "pgm":
        occupied_thresh, free_thresh = _check_thresholds(occupied_thresh, free_thresh)
        _unknown_pixel(occupied_thresh, free_thresh, prefer_205=False)
    if not isinstance(negate, (bool, np.bool_, int)):
        raise ValidationError(f"negate must be a bool, got {negate!r}")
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
    grid = occupancy_grid(raster, std_threshold=std_threshold)
    thr = None if std_threshold is None else float(std_threshold)
    return [save_occupancy_grid(grid, _with_ext(path, ".npz"), std_threshold=thr)]
