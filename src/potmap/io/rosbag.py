"""ROS bags: ``sensor_msgs/LaserScan`` scans with their poses in, LaserScan + tf out.

Needs the optional dependency ``rosbags`` (pure Python; ``pip install "potmap[ros]"``), imported
only when a bag is read or written. Three containers are read and written:

=====================  ======================================================================
path                   container
=====================  ======================================================================
``NAME.bag``           ROS 1 bag (format 2.0)
a folder               ROS 2 bag folder (``metadata.yaml`` + sqlite3 ``.db3`` or ``.mcap``)
``NAME.mcap``          a bare ROS 2 MCAP file
=====================  ======================================================================

Reading (:func:`load_rosbag`)
-----------------------------
* **Scans**: the messages of one ``sensor_msgs/LaserScan`` topic (``scan_topic``; when the bag
  has exactly one LaserScan topic it is used without asking), in recording order. Beam ``i``
  is at ``angle_min + i * angle_increment`` in the scan's ``header.frame_id``; ``time`` is the
  header stamp in seconds.
* **Ranges** follow REP 117: ``+inf`` is *no return* (stored as ``range_max``, potmap's
  no-return convention ``range >= max_range``); ``-inf`` (too close), ``NaN`` (invalid) and
  finite readings below ``range_min`` carry no usable information and are **dropped** from the
  scan; finite readings ``>= range_max`` are kept and count as no return (``max_range`` of the
  scan is the message's ``range_max``). The counts are in ``metadata["beams"]``.
* **Poses** come from ``/tf`` and ``/tf_static`` (``tf2_msgs/TFMessage``, or the old ROS 1
  ``tf/tfMessage``): the transform chain
  from ``fixed_frame`` to the scan's frame (for example ``map -> base_link -> laser``) at the
  scan's stamp, each dynamic transform interpolated between its two neighbouring samples
  (linear in translation, slerp in rotation). The default ``fixed_frame`` is the root of the
  tf tree holding the scan frame. A scan whose stamp lies outside a dynamic transform's time
  range cannot be placed (tf2 would refuse to extrapolate) and is skipped; the count is in
  ``metadata["skipped_scans"]``.
* Or from a ``nav_msgs/Odometry`` or ``geometry_msgs/PoseStamped`` topic (``pose_topic``): it
  stands for the transform ``header.frame_id -> body`` where ``body`` is the odometry's
  ``child_frame_id`` when tf links it to the scan frame, else the top of the scan frame's tf
  tree (``base_link`` when ``/tf_static`` holds ``base_link -> laser``; the scan frame itself
  in a bag without tf). It replaces any tf transform into ``body``.
* The 3-D sensor pose becomes ``(x, y, yaw)``: ``yaw`` is the heading of the sensor's x axis;
  a sensor mounted upside down (z axis pointing down) has its beam angles negated; a sensor
  tilted by more than 60 degrees is not a 2-D scanner and its scans are skipped.

Writing (:func:`potmap.io.rosbag_write.save_rosbag`)
-----------------------------
Each scan becomes a ``/tf`` message ``map -> base_link`` (the pose, at the scan's time) and a
``/scan`` LaserScan in frame ``laser``; ``/tf_static`` holds the identity ``base_link ->
laser``. Ranges are written as they are (float32; readings ``>= max_range`` are no return, as
in potmap), ``range_min`` is 0 and ``range_max`` the scan's ``max_range``, so reading the bag
back gives the same scans to float32 precision.

Errors: every unusable bag raises :class:`~potmap.errors.FileFormatError` naming the path;
errors from inside ``rosbags`` (junk bytes, truncated files, broken metadata) are converted.
"""

from __future__ import annotations

import logging
import math
import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..data.scan import Scan, ScanSequence
from ..errors import FileFormatError, PotmapError, ValidationError

__all__ = ["load_rosbag", "is_rosbag_path", "BAG_SUFFIXES"]

logger = logging.getLogger(__name__)

#: file suffixes read as bags (a folder with ``metadata.yaml`` is a ROS 2 bag too)
BAG_SUFFIXES = (".bag", ".mcap", ".db3")
_LASERSCAN = "sensor_msgs/msg/LaserScan"
_TFMESSAGE = "tf2_msgs/msg/TFMessage"
_TF_TYPES = (_TFMESSAGE, "tf/msg/tfMessage")  # the second: old ROS 1 bags (before tf2)
_ODOMETRY = "nav_msgs/msg/Odometry"
_POSESTAMPED = "geometry_msgs/msg/PoseStamped"
_POSE_TYPES = (_ODOMETRY, _POSESTAMPED)
_TF_MSG_ROS1 = "geometry_msgs/TransformStamped[] transforms\n"
_MAX_TILT_COS = 0.5  # |z axis . world z| below this: the scanner is tilted > 60 degrees
STORAGES = ("mcap", "sqlite3")


def import_rosbags():
    try:
        import rosbags.highlevel  # noqa: F401
        import rosbags.rosbag1  # noqa: F401
        import rosbags.rosbag2  # noqa: F401
        import rosbags.typesys  # noqa: F401
    except ImportError as exc:
        raise PotmapError(
            f"reading and writing ROS bags needs the optional dependency rosbags, which is not "
            f'installed ({exc}); install it with: pip install "potmap[ros]"') from None
    import rosbags

    return rosbags


def is_rosbag_path(path: str | os.PathLike) -> bool:
    """Whether ``path`` names a bag: a ``.bag``, ``.mcap`` or ``.db3`` file or a ROS 2 bag folder.

    Examples
    --------
    >>> is_rosbag_path("drive.bag"), is_rosbag_path("drive.mcap"), is_rosbag_path("scans.log")
    (True, True, False)
    """
    p = Path(path)
    if p.is_dir():
        return (p / "metadata.yaml").is_file()
    return p.suffix.lower() in BAG_SUFFIXES


def _typestore(ros1: bool):
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    if not ros1:
        return get_typestore(Stores.ROS2_HUMBLE)
    store = get_typestore(Stores.ROS1_NOETIC)
    if _TFMESSAGE not in store.types:
        store.register(get_types_from_msg(_TF_MSG_ROS1, _TFMESSAGE))
    return store


# -- rigid transforms ----------------------------------------------------------------------
def _quat_to_matrix(q: np.ndarray) -> np.ndarray:
    x, y, z, w = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _homogeneous(t: np.ndarray, q: np.ndarray) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = _quat_to_matrix(q)
    m[:3, 3] = t
    return m


def _slerp(q0: np.ndarray, q1: np.ndarray, u: float) -> np.ndarray:
    d = float(np.dot(q0, q1))
    if d < 0:
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + u * (q1 - q0)
        return q / np.linalg.norm(q)
    th = math.acos(min(d, 1.0))
    s = math.sin(th)
    return (math.sin((1 - u) * th) * q0 + math.sin(u * th) * q1) / s


@dataclass
class _Edge:
    parent: str
    static: bool
    times: list[float] = field(default_factory=list)
    trans: list[np.ndarray] = field(default_factory=list)
    quats: list[np.ndarray] = field(default_factory=list)
    _sorted: tuple | None = None

    def add(self, t: float, trans: np.ndarray, quat: np.ndarray) -> None:
        self.times.append(t)
        self.trans.append(trans)
        self.quats.append(quat)
        self._sorted = None

    def at(self, t: float) -> np.ndarray | None:
        """The transform at time ``t`` (4 x 4), or None when ``t`` is outside the samples."""
        if self.static:
            return _homogeneous(self.trans[-1], self.quats[-1])
        if self._sorted is None:
            order = np.argsort(np.asarray(self.times), kind="stable")
            self._sorted = (np.asarray(self.times)[order], np.asarray(self.trans)[order],
                            np.asarray(self.quats)[order])
        ts, tr, qs = self._sorted
        i = int(np.searchsorted(ts, t, side="left"))
        if i < len(ts) and ts[i] == t:
            return _homogeneous(tr[i], qs[i])
        if i == 0 or i == len(ts):
            return None
        u = (t - ts[i - 1]) / (ts[i] - ts[i - 1])
        return _homogeneous(tr[i - 1] + u * (tr[i] - tr[i - 1]), _slerp(qs[i - 1], qs[i], u))


class _TfTree:
    """Transforms ``parent -> child`` keyed by child frame (a tf tree)."""

    def __init__(self) -> None:
        self.edges: dict[str, _Edge] = {}
        self.conflicts: Counter[str] = Counter()

    def add(self, parent: str, child: str, static: bool, t: float, trans, quat) -> None:
        e = self.edges.get(child)
        if e is None:
            e = self.edges[child] = _Edge(parent, static)
        elif e.parent != parent:
            self.conflicts[child] += 1  # tf2 keeps one parent per frame: keep the first
            return
        e.add(t, trans, quat)

    def ancestors(self, frame: str) -> list[str]:
        """``frame``, its parent, ..., the root."""
        out, seen = [frame], {frame}
        while frame in self.edges:
            frame = self.edges[frame].parent
            if frame in seen:
                break  # a loop: stop at the repeated frame
            out.append(frame)
            seen.add(frame)
        return out

    def to_root(self, frame: str, t: float) -> np.ndarray | None:
        m = np.eye(4)
        for child in self.ancestors(frame)[:-1]:
            e = self.edges[child].at(t)
            if e is None:
                return None
            m = e @ m
        return m


def _stamp(header) -> float:
    return float(header.stamp.sec) + float(header.stamp.nanosec) / 1e9


def _frame(name: str) -> str:
    return str(name).strip().lstrip("/")


def _vec(v) -> np.ndarray:
    return np.array([float(v.x), float(v.y), float(v.z)])


def _quat(q) -> np.ndarray:
    a = np.array([float(q.x), float(q.y), float(q.z), float(q.w)])
    n = np.linalg.norm(a)
    return a / n if n > 0 and np.isfinite(n) else a


# -- reading -------------------------------------------------------------------------------
def _check_bag_path(path: Path) -> None:
    if not path.exists():
        raise FileFormatError(f"{path}: no such file or folder (expected a ROS bag: a .bag file, "
                              "a ROS 2 bag folder or an .mcap file)")
    if path.is_dir():
        if not (path / "metadata.yaml").is_file():
            raise FileFormatError(f"{path}: a folder without metadata.yaml, so not a ROS 2 bag "
                                  "folder (expected a .bag file, a ROS 2 bag folder or an .mcap "
                                  "file)")
    elif not path.is_file():
        raise FileFormatError(f"{path}: not a regular file (expected a ROS bag)")
    elif path.suffix.lower() not in BAG_SUFFIXES:
        raise FileFormatError(f"{path}: not a ROS bag (allowed: .bag, .mcap, .db3 or a ROS 2 "
                              "bag folder)")


def _topics_of(topics: dict, msgtype: str) -> list[str]:
    return sorted(name for name, info in topics.items() if info.msgtype == msgtype)


def _pick_scan_topic(path: Path, topics: dict, scan_topic: str | None) -> str:
    scans = _topics_of(topics, _LASERSCAN)
    if scan_topic is not None:
        if scan_topic in topics and topics[scan_topic].msgtype == _LASERSCAN:
            return scan_topic
        alt = "/" + scan_topic.lstrip("/")
        if alt in scans:
            return alt
        raise FileFormatError(
            f"{path}: scan_topic {scan_topic!r} is not a sensor_msgs/LaserScan topic of the bag "
            f"(LaserScan topics: {scans or 'none'}; all topics: {sorted(topics)[:20]})")
    if not scans:
        raise FileFormatError(f"{path}: no sensor_msgs/LaserScan topic (topics: "
                              f"{ {k: v.msgtype for k, v in sorted(topics.items())[:20]} })")
    if len(scans) > 1:
        raise FileFormatError(f"{path}: {len(scans)} LaserScan topics {scans}; choose one with "
                              "scan_topic= (--scan-topic)")
    return scans[0]


def _read_bag(path: Path, scan_topic: str | None, pose_topic: str | None):
    """The raw contents needed: (scan topic, scan messages, tf tree, pose messages, is_ros1)."""
    from rosbags.highlevel import AnyReader

    ros1 = path.is_file() and path.suffix.lower() == ".bag"
    scans, poses = [], []
    tree = _TfTree()
    with AnyReader([path], default_typestore=_typestore(ros1)) as reader:
        topics = reader.topics
        topic = _pick_scan_topic(path, topics, scan_topic)
        if pose_topic is not None:
            if pose_topic not in topics and "/" + pose_topic.lstrip("/") in topics:
                pose_topic = "/" + pose_topic.lstrip("/")
            if pose_topic not in topics or topics[pose_topic].msgtype not in _POSE_TYPES:
                raise FileFormatError(
                    f"{path}: pose_topic {pose_topic!r} is not a nav_msgs/Odometry or "
                    "geometry_msgs/PoseStamped topic of the bag (those topics: "
                    f"{sorted(_topics_of(topics, _ODOMETRY) + _topics_of(topics, _POSESTAMPED))})")
        wanted = {topic} | ({pose_topic} if pose_topic else set())
        conns = [c for c in reader.connections
                 if c.topic in wanted or c.msgtype in _TF_TYPES]
        for conn, _, raw in reader.messages(connections=conns):
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == topic:
                scans.append((_stamp(msg.header), _frame(msg.header.frame_id),
                              float(msg.angle_min), float(msg.angle_increment),
                              float(msg.range_min), float(msg.range_max),
                              np.asarray(msg.ranges, dtype=np.float32).astype(np.float64)))
            elif conn.topic == pose_topic:
                if conn.msgtype == _ODOMETRY:
                    child, pose = _frame(msg.child_frame_id), msg.pose.pose
                else:
                    child, pose = "", msg.pose
                poses.append((_stamp(msg.header), _frame(msg.header.frame_id), child,
                              _vec(pose.position), _quat(pose.orientation)))
            else:
                static = conn.topic.strip("/") == "tf_static"
                for tf in msg.transforms:
                    tree.add(_frame(tf.header.frame_id), _frame(tf.child_frame_id), static,
                             _stamp(tf.header), _vec(tf.transform.translation),
                             _quat(tf.transform.rotation))
    return topic, scans, tree, poses, ros1


def _add_pose_topic(path: Path, tree: _TfTree, poses: list, scan_frame: str,
                    pose_topic: str) -> str:
    """Put the pose topic into ``tree`` as the transform into its body frame; returns the body."""
    if not poses:
        raise FileFormatError(f"{path}: pose_topic {pose_topic!r} has no messages")
    parents = {p[1] for p in poses}
    if len(parents) > 1:
        raise FileFormatError(f"{path}: pose_topic {pose_topic!r} has poses in several frames "
                              f"{sorted(parents)}; expected one header.frame_id")
    chain = tree.ancestors(scan_frame)
    child = poses[0][2]
    body = child if child and child in chain else chain[-1]
    if child and child != body:
        logger.info("%s: the odometry's child frame %r is not linked to the scan frame %r by "
                    "tf; taking its pose as the pose of %r", path, child, scan_frame, body)
    parent = poses[0][1]
    if parent == body:
        raise FileFormatError(f"{path}: pose_topic {pose_topic!r} gives frame {body!r} relative "
                              "to itself")
    # the pose topic replaces the tf transforms into body (and so body's ancestors)
    tree.edges.pop(body, None)
    edge = tree.edges[body] = _Edge(parent, static=False)
    for t, _, _, trans, quat in poses:
        edge.add(t, trans, quat)
    if body in tree.ancestors(parent):
        raise FileFormatError(f"{path}: pose_topic {pose_topic!r} makes a loop in the tf tree "
                              f"({parent!r} is below {body!r})")
    return body


def load_rosbag(path: str | os.PathLike, *, scan_topic: str | None = None,
                pose_topic: str | None = None, fixed_frame: str | None = None,
                max_range: float | None = None) -> ScanSequence:
    """Read the LaserScan scans of a ROS bag, each at its sensor pose.

    Parameters
    ----------
    path : str or Path
        A ROS 1 ``.bag``, a ROS 2 bag folder (sqlite3 or MCAP storage) or a bare ``.mcap``.
    scan_topic : str, optional
        The ``sensor_msgs/LaserScan`` topic; needed only when the bag has several.
    pose_topic : str, optional
        A ``nav_msgs/Odometry`` or ``geometry_msgs/PoseStamped`` topic giving the poses; by
        default they come from ``/tf`` and ``/tf_static``.
    fixed_frame : str, optional
        The world frame of the poses; default: the root of the tf tree holding the scan frame.
    max_range : float, optional
        Override every message's ``range_max`` (needed when a driver writes 0 or inf there).

    Returns
    -------
    ScanSequence
        One scan per LaserScan message that could be placed; ``time`` = header stamp in
        seconds. ``metadata`` holds ``format`` ("rosbag"), ``scan_topic``, ``pose_source``,
        ``fixed_frame``, ``scan_frame``, ``skipped_scans`` and ``beams`` (counts per REP 117
        class).

    Raises
    ------
    FileFormatError
        For a missing or unreadable bag, a missing or ambiguous scan topic, no way to place
        the scans, or a bad ``range_max``; the message names the bag.
    PotmapError
        When ``rosbags`` is not installed.

    Examples
    --------
    >>> seq = load_rosbag("drive.bag", fixed_frame="map")          # doctest: +SKIP
    >>> seq.metadata["scan_topic"], len(seq)                        # doctest: +SKIP
    ('/scan', 406)
    """
    path = Path(path)
    if max_range is not None:
        from .._validation import check_positive

        max_range = check_positive("max_range", max_range)
    _check_bag_path(path)
    import_rosbags()
    try:
        topic, raw_scans, tree, poses, ros1 = _read_bag(path, scan_topic, pose_topic)
    except PotmapError:
        raise
    except Exception as exc:  # anything rosbags raises on a broken bag
        raise FileFormatError(f"{path}: not a readable ROS bag ({type(exc).__name__}: {exc})"
                              ) from None
    if not raw_scans:
        raise FileFormatError(f"{path}: the LaserScan topic {topic!r} has no messages")
    frames = {s[1] for s in raw_scans}
    if pose_topic is not None:
        for f in frames:
            _add_pose_topic(path, tree, poses, f, pose_topic)
    roots = {tree.ancestors(f)[-1] for f in frames}
    if fixed_frame is None:
        if len(roots) > 1:
            raise FileFormatError(f"{path}: the scan frames {sorted(frames)} hang in different tf "
                                  f"trees (roots {sorted(roots)}); pass fixed_frame=")
        fixed = roots.pop()
    else:
        fixed = _frame(fixed_frame)
        if fixed not in tree.edges and fixed not in {e.parent for e in tree.edges.values()} \
                and fixed not in frames:
            known = sorted(set(tree.edges) | {e.parent for e in tree.edges.values()} | frames)
            raise FileFormatError(f"{path}: fixed_frame {fixed_frame!r} is not a frame of the "
                                  f"bag (frames: {known[:20]})")
        if tree.ancestors(fixed)[-1] not in roots or len(roots) > 1:
            raise FileFormatError(f"{path}: fixed_frame {fixed!r} is not linked by tf to the "
                                  f"scan frames {sorted(frames)}")
    if all(tree.ancestors(f)[-1] == f for f in frames) and fixed in frames and not tree.edges:
        logger.warning("%s: no /tf and no pose topic: every scan is at the origin of %r", path,
                       fixed)
    scans: list[Scan] = []
    skipped: Counter[str] = Counter()
    beams: Counter[str] = Counter()
    for stamp, frame, amin, ainc, rmin, rmax, r in raw_scans:
        mr = max_range if max_range is not None else rmax
        if not (math.isfinite(mr) and mr > 0):
            raise FileFormatError(
                f"{path}: topic {topic!r} has range_max = {rmax!r} (allowed: a finite number "
                "> 0); pass max_range= to set the sensor range")
        if not (math.isfinite(amin) and math.isfinite(ainc) and math.isfinite(stamp)):
            raise FileFormatError(f"{path}: topic {topic!r} has a message with non-finite "
                                  f"angle_min / angle_increment / stamp ({amin}, {ainc}, {stamp})")
        m_root = tree.to_root(frame, stamp)
        m_fixed = tree.to_root(fixed, stamp)
        if m_root is None or m_fixed is None:
            skipped["no transform at the scan's stamp (extrapolation)"] += 1
            continue
        m = np.linalg.solve(m_fixed, m_root) if fixed != tree.ancestors(fixed)[-1] else m_root
        if not np.isfinite(m).all():
            raise FileFormatError(f"{path}: non-finite transform to frame {frame!r} at "
                                  f"t = {stamp}")
        rz = m[2, 2]
        if abs(rz) < _MAX_TILT_COS:
            skipped["scanner tilted more than 60 degrees"] += 1
            continue
        sign = 1.0 if rz > 0 else -1.0
        pose = (m[0, 3], m[1, 3], math.atan2(m[1, 0], m[0, 0]))
        angles = sign * (amin + np.arange(r.size) * ainc)
        nan, ninf, pinf = np.isnan(r), np.isneginf(r), np.isposinf(r)
        below = np.isfinite(r) & ((r < rmin) | (r < 0))
        keep = ~(nan | ninf | below)
        beams["invalid (NaN)"] += int(nan.sum())
        beams["too close (-inf)"] += int(ninf.sum())
        beams["below range_min"] += int(below.sum())
        beams["no return (+inf)"] += int(pinf.sum())
        if not keep.any():
            skipped["no valid beam"] += 1
            continue
        rr = np.where(pinf, mr, r)[keep]
        try:
            scans.append(Scan(pose, angles[keep], rr, mr, stamp))
        except ValidationError as exc:
            raise FileFormatError(f"{path}: invalid scan at t = {stamp}: {exc}") from None
    if tree.conflicts:
        logger.warning("%s: frames with transforms from several parents (kept the first): %s",
                       path, dict(tree.conflicts))
    if skipped:
        logger.warning("%s: skipped %d of %d scans: %s", path, sum(skipped.values()),
                       len(raw_scans), dict(skipped))
    if not scans:
        raise FileFormatError(f"{path}: none of the {len(raw_scans)} scans on {topic!r} could be "
                              f"placed in frame {fixed!r} ({dict(skipped)})")
    metadata: dict[str, Any] = {
        "format": "rosbag-1" if ros1 else "rosbag-2",
        "scan_topic": topic,
        "pose_source": pose_topic if pose_topic is not None else "tf",
        "fixed_frame": fixed,
        "scan_frame": sorted(frames)[0] if len(frames) == 1 else sorted(frames),
        "n_messages": len(raw_scans),
        "skipped_scans": dict(skipped),
        "beams": dict(beams),
        "time": "LaserScan header stamp [s]",
    }
    logger.info("%s: %d scans from %s in frame %r", path, len(scans), topic, fixed)
    return ScanSequence(scans, source=str(path), metadata=metadata)


# -- writing -------------------------------------------------------------------------------
