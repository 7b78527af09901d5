"""A map as a ``nav_msgs/OccupancyGrid`` in a ROS 2 MCAP file (Foxglove, ``ros2 bag play``).

One message on ``/map`` (frame ``map``, stamp 0, QoS *reliable* + *transient local* with
depth 1, like map_server's latched map). The cell values follow map_server's rules for a
map image:

* ``mode="trinary"``: 100 where ``P(occupied) > occupied_thresh``, 0 where
  ``P < free_thresh``, -1 (unknown) elsewhere;
* ``mode="scale"``: 100 and 0 as in trinary, ``rint(99 (P - free) / (occupied - free))``
  between the thresholds;

and -1 wherever the model has no information (see :func:`~potmap.export.unknown_mask`).
Data run row by row from the lower-left cell at ``info.origin``, as in every OccupancyGrid.

Needs ``rosbags`` (``pip install "potmap[ros]"``).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .._validation import check_in
from .raster import DEFAULT_STD_THRESHOLD, MapRaster, unknown_mask
from .ros import MODES, _check_thresholds

__all__ = ["occupancy_values", "write_occupancy_mcap"]

_GRID = "nav_msgs/msg/OccupancyGrid"


def occupancy_values(raster: MapRaster, *, mode: str = "trinary", occupied_thresh: float = 0.65,
                     free_thresh: float = 0.196,
                     std_threshold: float | None = DEFAULT_STD_THRESHOLD) -> np.ndarray:
    """OccupancyGrid cell values (int8, -1 or 0..100) of a raster by map_server's rules.

    Examples
    --------
    >>> r = MapRaster(np.array([[0.9, 0.1, 0.4]]), np.zeros((1, 3)), 1.0, (0, 0))
    >>> occupancy_values(r).tolist(), occupancy_values(r, mode="scale").tolist()
    ([100, 0, -1], [100, 0, 44])
    """
    mode = check_in("mode", mode, MODES)
    occ, free = _check_thresholds(occupied_thresh, free_thresh)
    p = np.asarray(raster.probability, dtype=np.float64)
    unknown = unknown_mask(raster, std_threshold) | ~np.isfinite(p)
    pc = np.where(unknown, 0.5, p)
    if mode == "trinary":
        out = np.full(p.shape, -1, dtype=np.int8)
    else:
        out = np.rint(99.0 * np.clip((pc - free) / (occ - free), 0.0, 1.0)).astype(np.int8)
    out[pc > occ] = 100
    out[pc < free] = 0
    out[unknown] = -1
    return out.reshape(-1)


def write_occupancy_mcap(raster: MapRaster, path: str | os.PathLike, *, mode: str = "trinary",
                         occupied_thresh: float = 0.65, free_thresh: float = 0.196,
                         std_threshold: float | None = DEFAULT_STD_THRESHOLD,
                         topic: str = "/map", frame_id: str = "map") -> Path:
    """Write ``raster`` as one ``nav_msgs/OccupancyGrid`` message into a ROS 2 MCAP file.

    The file is replaced atomically (``.mcap`` is appended to ``path`` when missing).

    Examples
    --------
    >>> r = MapRaster(np.array([[0.9, 0.1]]), np.zeros((1, 2)), 0.05, (-1.0, 2.0))
    >>> write_occupancy_mcap(r, "maps/floor1.mcap")          # doctest: +SKIP
    PosixPath('maps/floor1.mcap')
    """
    from ..io.rosbag import import_rosbags
    from ..io.rosbag_write import BagWriter, latched_qos, ros_header, write_output

    data = occupancy_values(raster, mode=mode, occupied_thresh=occupied_thresh,
                            free_thresh=free_thresh, std_threshold=std_threshold)
    import_rosbags()
    path = Path(path)
    if path.suffix.lower() != ".mcap":
        path = path.with_name(path.name + ".mcap")

    def write(tmp: Path) -> None:
        bw = BagWriter(tmp, ros1=False, storage="mcap")
        T = bw.store.types
        conn = bw.w.add_connection(topic, _GRID, typestore=bw.store,
                                   offered_qos_profiles=latched_qos())
        ox, oy = (float(v) for v in raster.origin[:2])
        info = T["nav_msgs/msg/MapMetaData"](
            map_load_time=T["builtin_interfaces/msg/Time"](sec=0, nanosec=0),
            resolution=float(raster.resolution), width=int(raster.width),
            height=int(raster.height),
            origin=T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](x=ox, y=oy, z=0.0),
                orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)))
        msg = T[_GRID](header=ros_header(bw.store, False, 0.0, frame_id), info=info, data=data)
        bw.write(conn, 0.0, msg)
        bw.close()

    return write_output(path, write)
