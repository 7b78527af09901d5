"""Writing ROS bags: potmap scans as ``sensor_msgs/LaserScan`` on ``/scan`` with their poses on
``/tf`` (map -> base_link) and an identity ``/tf_static`` (base_link -> laser), in a ROS 1
``.bag``, a ROS 2 bag folder (MCAP or sqlite3 storage) or a bare ``.mcap``. Reading is
:mod:`potmap.io.rosbag`; see ``docs/ros.md``.
"""

from __future__ import annotations

import logging
import math
import os
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from ..data.scan import Scan, ScanSequence
from ..errors import PotmapError, ValidationError
from .rosbag import (
    _LASERSCAN,
    _TFMESSAGE,
    STORAGES,
    _frame,
    _typestore,
    import_rosbags,
)

__all__ = ["save_rosbag"]

logger = logging.getLogger("potmap.io.rosbag")


def _even_spacing(s: Scan, i: int) -> tuple[float, float]:
    a = s.angles
    if a.size == 1:
        return float(a[0]), 0.0
    inc = (float(a[-1]) - float(a[0])) / (a.size - 1)
    if not np.allclose(np.diff(a), inc, rtol=0, atol=1e-6):
        raise ValidationError(f"scans[{i}]: the beam angles are not evenly spaced, which a "
                              "LaserScan (angle_min + i * angle_increment) cannot hold")
    return float(a[0]), inc


def _float32_ranges(r: np.ndarray) -> np.ndarray:
    """Ranges as float32; readings too large for float32 become +inf (REP 117: no return)."""
    big = r > np.finfo(np.float32).max
    out = np.where(big, 0.0, r).astype(np.float32)
    out[big] = np.inf
    return out


def _stamps(scans: ScanSequence) -> np.ndarray:
    t = scans.times
    if len(t) and (t >= 0).all() and (t < 2.0**31).all() and (np.diff(t) > 0).all():
        return t
    logger.warning("scan times are not increasing, non-negative seconds below 2**31; the bag's "
                   "stamps are the scan indices (0, 1, 2, ... s)")
    return np.arange(len(t), dtype=np.float64)


def _atomic_output(path: Path, write: Callable[[Path], None]) -> Path:
    """``write(tmp)`` a file or folder, then move it onto ``path``; nothing left on failure."""
    parent = path.parent
    created = []
    d = parent
    while not d.exists() and d != d.parent:
        created.append(d)
        d = d.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        tmpdir = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=parent))
    except OSError as exc:
        raise PotmapError(f"cannot write {path}: {exc.strerror or exc}") from None
    try:
        tmp = tmpdir / path.name
        write(tmp)
        src = tmp
        if path.suffix.lower() == ".mcap" and tmp.is_dir():
            src = tmp / f"{tmp.name}.mcap"  # a bare MCAP file: the storage file of the folder
        if src.is_dir() and path.exists():
            raise PotmapError(f"cannot write {path}: it exists already (a ROS 2 bag folder is "
                              "never overwritten; remove it or choose another path)")
        os.replace(src, path)
    except OSError as exc:
        for d in reversed(created):
            shutil.rmtree(d, ignore_errors=True)
        raise PotmapError(f"cannot write {path}: {exc.strerror or exc}") from None
    except BaseException:
        for d in reversed(created):
            shutil.rmtree(d, ignore_errors=True)
        raise
    finally:
        shutil.rmtree(tmpdir, ignore_errors=True)
    return path


def _ros_time(store, t: float):
    ns = int(round(t * 1e9))
    return store.types["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)


def ros_header(store, ros1: bool, t: float, frame: str, seq: int = 0):
    H = store.types["std_msgs/msg/Header"]
    if ros1:
        return H(seq=seq, stamp=_ros_time(store, t), frame_id=frame)
    return H(stamp=_ros_time(store, t), frame_id=frame)


def _transform(store, ros1: bool, t: float, parent: str, child: str, x: float, y: float,
               yaw: float):
    T = store.types
    return T["geometry_msgs/msg/TransformStamped"](
        header=ros_header(store, ros1, t, parent), child_frame_id=child,
        transform=T["geometry_msgs/msg/Transform"](
            translation=T["geometry_msgs/msg/Vector3"](x=float(x), y=float(y), z=0.0),
            rotation=T["geometry_msgs/msg/Quaternion"](
                x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2))))


def latched_qos():
    from rosbags.interfaces import (
        Qos,
        QosDurability,
        QosHistory,
        QosLiveliness,
        QosReliability,
        QosTime,
    )

    zero = QosTime(0, 0)
    return [Qos(QosHistory.KEEP_LAST, 1, QosReliability.RELIABLE, QosDurability.TRANSIENT_LOCAL,
                zero, zero, QosLiveliness.AUTOMATIC, zero, False)]


class BagWriter:
    """One interface over the ROS 1 and ROS 2 writers of rosbags."""

    def __init__(self, tmp: Path, ros1: bool, storage: str) -> None:
        self.ros1 = ros1
        self.store = _typestore(ros1)
        if ros1:
            from rosbags.rosbag1 import Writer

            self.w = Writer(tmp)
        else:
            from rosbags.rosbag2 import StoragePlugin, Writer

            plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
            self.w = Writer(tmp, version=9, storage_plugin=plugin)
        self.w.open()

    def connection(self, topic: str, msgtype: str, latched: bool = False):
        if self.ros1:
            return self.w.add_connection(topic, msgtype, typestore=self.store,
                                         latching=1 if latched else None)
        qos = latched_qos() if latched else ()
        return self.w.add_connection(topic, msgtype, typestore=self.store,
                                     offered_qos_profiles=qos)

    def write(self, conn, t: float, msg) -> None:
        data = (self.store.serialize_ros1(msg, conn.msgtype) if self.ros1
                else self.store.serialize_cdr(msg, conn.msgtype))
        self.w.write(conn, int(round(t * 1e9)), data)

    def close(self) -> None:
        self.w.close()


def save_rosbag(path: str | os.PathLike, scans: ScanSequence, *, storage: str = "mcap",
                scan_topic: str = "/scan", fixed_frame: str = "map",
                base_frame: str = "base_link", laser_frame: str = "laser") -> Path:
    """Write ``scans`` as a ROS bag of LaserScan messages with their poses on ``/tf``.

    Parameters
    ----------
    path : str or Path
        ``NAME.bag`` writes a ROS 1 bag, ``NAME.mcap`` a bare ROS 2 MCAP file, any other path a
        ROS 2 bag folder (which must not exist yet). Files are replaced atomically.
    scans : ScanSequence
        Every scan's beam angles must be evenly spaced (a LaserScan's
        ``angle_min + i * angle_increment``).
    storage : {"mcap", "sqlite3"}, default "mcap"
        Storage of a ROS 2 bag folder.
    scan_topic, fixed_frame, base_frame, laser_frame : str
        Names of the scan topic and of the frames ``fixed -> base (pose) -> laser (identity)``.

    Returns
    -------
    Path
        ``path``.

    Raises
    ------
    ValidationError
        An empty sequence, unevenly spaced beams or a bad ``storage``.
    PotmapError
        The bag could not be written (nothing is left behind), or rosbags is missing.

    Examples
    --------
    >>> from potmap.sim import simulate
    >>> save_rosbag("drive.bag", simulate("town1", n_scans=5))    # doctest: +SKIP
    PosixPath('drive.bag')
    """
    path = Path(path)
    if storage not in STORAGES:
        raise ValidationError(f"storage must be one of {STORAGES}, got {storage!r}")
    if not isinstance(scans, ScanSequence) or len(scans) == 0:
        raise ValidationError("scans must be a non-empty ScanSequence")
    spacing = [_even_spacing(s, i) for i, s in enumerate(scans)]
    import_rosbags()
    stamps = _stamps(scans)
    ros1 = path.suffix.lower() == ".bag"
    if not ros1 and path.suffix.lower() != ".mcap" and path.exists():
        raise PotmapError(f"cannot write {path}: it exists already (a ROS 2 bag folder is never "
                          "overwritten; remove it or choose another path)")
    fr = [_frame(f) for f in (fixed_frame, base_frame, laser_frame)]

    def write(tmp: Path) -> None:
        bw = BagWriter(tmp, ros1, "mcap" if path.suffix.lower() == ".mcap" else storage)
        try:
            T = bw.store.types
            c_static = bw.connection("/tf_static", _TFMESSAGE, latched=True)
            c_tf = bw.connection("/tf", _TFMESSAGE)
            c_scan = bw.connection(scan_topic, _LASERSCAN)
            bw.write(c_static, stamps[0], T[_TFMESSAGE](
                transforms=[_transform(bw.store, ros1, stamps[0], fr[1], fr[2], 0, 0, 0)]))
            for i, (s, t, (amin, ainc)) in enumerate(zip(scans, stamps, spacing, strict=True)):
                x, y, yaw = (float(v) for v in s.pose)
                bw.write(c_tf, t, T[_TFMESSAGE](
                    transforms=[_transform(bw.store, ros1, t, fr[0], fr[1], x, y, yaw)]))
                n = s.n_beams
                msg = T[_LASERSCAN](
                    header=ros_header(bw.store, ros1, t, fr[2], seq=i),
                    angle_min=amin, angle_max=amin + (n - 1) * ainc, angle_increment=ainc,
                    time_increment=0.0, scan_time=0.0, range_min=0.0,
                    range_max=float(s.max_range),
                    ranges=_float32_ranges(s.ranges),
                    intensities=np.zeros(0, dtype=np.float32))
                bw.write(c_scan, t, msg)
        except BaseException:
            try:
                bw.w.abort() if hasattr(bw.w, "abort") else None
            except Exception:  # noqa: BLE001 - the first error is the one to report
                pass
            raise
        bw.close()

    return write_output(path, write, "the bag ")


def write_output(path: Path, write: Callable[[Path], None], what: str = "") -> Path:
    """:func:`_atomic_output`, with rosbags' own errors turned into one PotmapError."""
    try:
        return _atomic_output(path, write)
    except PotmapError:
        raise
    except Exception as exc:  # rosbags' WriterError and the like
        raise PotmapError(f"cannot write {what}{path}: {type(exc).__name__}: {exc}") from None
