"""A map and its uncertainty as a ``foxglove.Grid`` in an MCAP file, for Foxglove.

:func:`write_foxglove_mcap` writes, with the Foxglove SDK's MCAP writer (protobuf messages):

``/map_grid`` (``foxglove.Grid``, frame ``map``)
    One message: the raster's cells with two named float32 fields, ``p_occupied`` (the
    occupancy probability) and ``std`` (its predictive standard deviation; NaN for a model
    without uncertainty). Cell ``[j, i]`` of the raster is cell ``i`` of row ``j`` of the
    grid; rows run from the lower-left corner at the grid's ``pose`` (the raster's
    ``origin``) towards larger ``y``, as in :class:`~potmap.export.MapRaster`. In Foxglove's
    3D panel, the topic's *Color by* setting switches between the two layers.
``/map_kernels`` (``foxglove.PointCloud``, frame ``map``; optional)
    The model's kernels: one point per kernel at its hinge, with float32 fields ``x``, ``y``,
    ``z`` (0), ``weight_mean``, ``weight_std`` and ``lengthscale`` (``1 / sqrt(2 gamma)``).

Unlike ``--format mcap`` (a ``nav_msgs/OccupancyGrid`` of int8 cells for ``ros2 bag play``),
nothing is thresholded: the probability keeps its full resolution and the uncertainty is a
layer of its own. ``docs/foxglove-layout.json`` is a Foxglove layout that shows both
(:func:`foxglove_layout` writes it).

Needs ``foxglove-sdk`` (``pip install "potmap[foxglove]"``).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from ..errors import PotmapError, ValidationError
from .raster import MapRaster

__all__ = ["GRID_TOPIC", "KERNELS_TOPIC", "GRID_FIELDS", "MAP_FRAME", "grid_cells",
           "write_foxglove_mcap", "foxglove_layout"]

#: topic of the map grid
GRID_TOPIC = "/map_grid"
#: topic of the kernels
KERNELS_TOPIC = "/map_kernels"
#: the float32 fields of every grid cell, in their order in the cell
GRID_FIELDS = ("p_occupied", "std")
#: the world frame of the map
MAP_FRAME = "map"
_CELL_STRIDE = 4 * len(GRID_FIELDS)
_KERNEL_FIELDS = ("x", "y", "z", "weight_mean", "weight_std", "lengthscale")


def import_foxglove(what: str = "Foxglove output"):
    """The Foxglove SDK, or a :class:`PotmapError` that says how to install it."""
    try:
        import foxglove
        import foxglove.channels  # noqa: F401
        import foxglove.messages  # noqa: F401
    except ImportError as exc:
        raise PotmapError(
            f"{what} needs the optional dependency foxglove-sdk, which is not installed "
            f"({exc}); install it with: pip install 'potmap[foxglove]'") from None
    return foxglove


def grid_cells(raster: MapRaster) -> bytes:
    """The packed cells of a ``foxglove.Grid``: ``(p_occupied, std)`` as little-endian
    float32 per cell, row by row from the lower-left cell.

    Examples
    --------
    >>> r = MapRaster(np.array([[0.25, 0.75]]), np.array([[0.5, 0.125]]), 1.0, (0, 0))
    >>> np.frombuffer(grid_cells(r), "<f4").tolist()
    [0.25, 0.5, 0.75, 0.125]
    """
    cells = np.stack([raster.probability, raster.std], axis=-1)
    return np.ascontiguousarray(cells, dtype="<f4").tobytes()


def _timestamp(fg, seconds: float):
    return fg.messages.Timestamp.from_epoch_secs(max(0.0, float(seconds)))


def grid_message(fg, raster: MapRaster, *, time: float = 0.0, frame_id: str = MAP_FRAME):
    """``raster`` as a ``foxglove.Grid`` message (see the module docstring)."""
    m = fg.messages
    f32 = m.PackedElementFieldNumericType.Float32
    ox, oy = raster.origin
    return m.Grid(
        timestamp=_timestamp(fg, time), frame_id=frame_id,
        pose=m.Pose(position=m.Vector3(x=ox, y=oy, z=0.0),
                    orientation=m.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)),
        column_count=raster.width,
        cell_size=m.Vector2(x=raster.resolution, y=raster.resolution),
        row_stride=raster.width * _CELL_STRIDE, cell_stride=_CELL_STRIDE,
        fields=[m.PackedElementField(name=n, offset=4 * k, type=f32)
                for k, n in enumerate(GRID_FIELDS)],
        data=grid_cells(raster))


def kernels_message(fg, kernel_map, *, time: float = 0.0, frame_id: str = MAP_FRAME):
    """A kernel map's kernels as a ``foxglove.PointCloud`` (see the module docstring)."""
    m = fg.messages
    f32 = m.PackedElementFieldNumericType.Float32
    H = np.asarray(kernel_map.hinges, dtype=np.float64).reshape(-1, 2)
    cols = np.column_stack([
        H, np.zeros(H.shape[0]), np.asarray(kernel_map.weight_mean, dtype=np.float64),
        np.sqrt(np.maximum(np.asarray(kernel_map.weight_var, dtype=np.float64), 0.0)),
        1.0 / np.sqrt(2.0 * np.asarray(kernel_map.gammas, dtype=np.float64))])
    return m.PointCloud(
        timestamp=_timestamp(fg, time), frame_id=frame_id,
        pose=m.Pose(position=m.Vector3(x=0.0, y=0.0, z=0.0),
                    orientation=m.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)),
        point_stride=4 * len(_KERNEL_FIELDS),
        fields=[m.PackedElementField(name=n, offset=4 * k, type=f32)
                for k, n in enumerate(_KERNEL_FIELDS)],
        data=np.ascontiguousarray(cols, dtype="<f4").tobytes())


def _kernel_map_of(model):
    """The model's kernels (a KernelMap), or None when it has none to show."""
    if model is None:
        return None
    try:
        km = model.to_kernel_map() if hasattr(model, "to_kernel_map") else model
    except Exception:  # a model that cannot be turned into kernels: show the grid only
        return None
    if not all(hasattr(km, a) for a in ("hinges", "gammas", "weight_mean", "weight_var")):
        return None
    return km if len(km) else None


def write_foxglove_mcap(raster: MapRaster, path: str | os.PathLike, *, kernels=None,
                        topic: str = GRID_TOPIC) -> Path:
    """Write ``raster`` as a ``foxglove.Grid`` (``p_occupied``, ``std``) into an MCAP file.

    Parameters
    ----------
    raster : MapRaster
    path : output path (``.mcap`` is appended when missing); replaced atomically
    kernels : a model or KernelMap, optional
        Its kernels go to ``/map_kernels`` as a point cloud (see the module docstring).
    topic : str, default "/map_grid"

    Returns
    -------
    Path

    Raises
    ------
    PotmapError
        foxglove-sdk is not installed, or the file cannot be written (nothing is left behind).

    Examples
    --------
    >>> r = MapRaster(np.array([[0.9, 0.1]]), np.array([[0.05, 0.3]]), 0.05, (-1.0, 2.0))
    >>> write_foxglove_mcap(r, "maps/floor1.mcap")          # doctest: +SKIP
    PosixPath('maps/floor1.mcap')
    """
    from ._files import _write_files

    fg = import_foxglove("--format foxglove")
    if not isinstance(raster, MapRaster):
        raise ValidationError(f"raster must be a MapRaster, got {type(raster).__name__}")
    if not isinstance(topic, str) or not topic.startswith("/"):
        raise ValidationError(f"topic must be a string starting with '/', got {topic!r}")
    path = Path(path)
    if path.suffix.lower() != ".mcap":
        path = path.with_name(path.name + ".mcap")
    km = _kernel_map_of(kernels)
    grid = grid_message(fg, raster)
    cloud = None if km is None else kernels_message(fg, km)

    def write(tmp: Path) -> None:
        ctx = fg.Context()
        writer = fg.open_mcap(tmp, allow_overwrite=True, context=ctx)
        try:
            fg.channels.GridChannel(topic, context=ctx).log(grid, log_time=0)
            if cloud is not None:
                fg.channels.PointCloudChannel(KERNELS_TOPIC, context=ctx).log(cloud, log_time=0)
        finally:
            writer.close()

    return _write_files([(path, write)])[0]


def foxglove_layout() -> str:
    """A Foxglove layout (JSON) for potmap's topics: two 3D panels over the ``map`` frame,
    the grid coloured by ``p_occupied`` (turbo, 0 to 1) and by ``std`` (0 to 0.5), with the
    scans and kernels. ``docs/foxglove-layout.json`` holds its output.

    Examples
    --------
    >>> import json
    >>> layout = json.loads(foxglove_layout())                       # doctest: +SKIP
    >>> layout["content"]["type"]                                    # doctest: +SKIP
    'split'
    """
    import_foxglove("a Foxglove layout")
    import foxglove.layouts as fl

    def panel(title: str, field: str, vmax: float, color_map: str):
        topics = {
            GRID_TOPIC: fl.BaseRendererGridTopicSettings(
                visible=True, color_mode="colormap", color_field=field, color_map=color_map,
                min_value=0.0, max_value=vmax, explicit_alpha=1.0, frame_locked=True),
            "/scan": fl.BaseRendererLaserScanTopicSettings(
                visible=True, point_size=3.0, color_mode="flat", flat_color="#ff3030"),
            KERNELS_TOPIC: fl.BaseRendererPointCloudTopicSettings(visible=False, point_size=4.0),
        }
        return fl.ThreeDeePanel(title=title, config=fl.ThreeDeeConfig(
            follow_tf=MAP_FRAME, fixed_frame=MAP_FRAME, follow_mode="follow-none",
            topics=topics))

    layout = fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(content=panel("P(occupied)", "p_occupied", 1.0, "turbo")),
        fl.SplitItem(content=panel("std of P(occupied)", "std", 0.5, "rainbow")),
    ]))
    return json.dumps(json.loads(layout.to_json()), indent=2) + "\n"
