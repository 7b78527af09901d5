"""ROS map_server maps: the PGM/PNG image + YAML writer and a reader by map_server's rules."""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from .._validation import check_in, check_positive
from ..errors import FileFormatError, ValidationError
from ._files import _write_files
from .raster import DEFAULT_STD_THRESHOLD, MapRaster, unknown_mask

#: map_server modes this module writes
MODES = ("trinary", "scale")
# map_saver's trinary pixel values
_PIX_OCCUPIED, _PIX_FREE, _PIX_UNKNOWN = 0, 254, 205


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
