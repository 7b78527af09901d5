"""ROS bags in (LaserScan + tf / odometry), bags out (potmap convert), maps out as MCAP."""

from __future__ import annotations

import math

import numpy as np
import pytest
from typer.testing import CliRunner

pytest.importorskip("rosbags")

from potmap.cli import app  # noqa: E402
from potmap.data.scan import Scan, ScanSequence  # noqa: E402
from potmap.errors import FileFormatError, PotmapError, ValidationError  # noqa: E402
from potmap.io import detect_format, load, load_carmen, load_rosbag, save_rosbag  # noqa: E402
from potmap.io.rosbag_write import BagWriter, _transform, ros_header  # noqa: E402

runner = CliRunner()
CARMEN = "radish-carmen-2d/csail-corrected.log.gz"
CONTAINERS = [("drive.bag", "mcap"), ("drive.mcap", "mcap"), ("drive_db3", "sqlite3"),
              ("drive_mcap", "mcap")]


def wrap(a):
    return np.angle(np.exp(1j * np.asarray(a)))


def synthetic(n=6, beams=9) -> ScanSequence:
    rng = np.random.default_rng(0)
    angles = np.linspace(-math.pi / 2, math.pi / 2, beams)
    scans = []
    for i in range(n):
        r = rng.uniform(0.5, 20.0, beams).round(2)
        r[i % beams] = 30.0  # a no-return beam
        scans.append(Scan([0.3 * i, -0.2 * i, 0.4 * i - 1], angles, r, 30.0, time=float(i)))
    return ScanSequence(scans, source="synthetic")


def assert_same_scans(back: ScanSequence, seq: ScanSequence) -> None:
    assert len(back) == len(seq)
    for b, s in zip(back, seq, strict=True):
        np.testing.assert_array_equal(b.ranges, s.ranges.astype(np.float32).astype(np.float64))
        np.testing.assert_allclose(b.pose[:2], s.pose[:2], rtol=0, atol=1e-12)
        assert abs(wrap(b.pose[2] - s.pose[2])) < 1e-12
        np.testing.assert_allclose(b.angles, s.angles, rtol=0, atol=1e-6)
        assert b.max_range == float(np.float32(s.max_range))
        assert b.time == s.time
        np.testing.assert_array_equal(b.returned, s.returned)


@pytest.mark.parametrize("name, storage", CONTAINERS)
def test_round_trip_every_container(tmp_path, name, storage):
    seq = synthetic()
    path = save_rosbag(tmp_path / name, seq, storage=storage)
    assert detect_format(path) == "rosbag"
    back = load(path)
    assert_same_scans(back, seq)
    assert back.metadata["scan_topic"] == "/scan"
    assert back.metadata["fixed_frame"] == "map"        # the root of the tf tree
    assert back.metadata["scan_frame"] == "laser"
    assert not list(tmp_path.glob(".*"))                 # no temporary left behind


def test_folder_is_never_overwritten_and_failed_write_leaves_nothing(tmp_path):
    save_rosbag(tmp_path / "b", synthetic())
    with pytest.raises(PotmapError, match="exists already"):
        save_rosbag(tmp_path / "b", synthetic())
    uneven = ScanSequence([Scan([0, 0, 0], [0.0, 0.1, 0.5], [1, 1, 1], 5.0)])
    with pytest.raises(ValidationError, match="evenly spaced"):
        save_rosbag(tmp_path / "u.bag", uneven)
    (tmp_path / "f").write_text("x")
    with pytest.raises(PotmapError, match="cannot write"):
        save_rosbag(tmp_path / "f" / "sub" / "x.bag", synthetic())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b", "f"]


# -- hand-made bags --------------------------------------------------------------------------
def laserscan(store, t, frame, ranges, *, amin=-1.0, ainc=0.5, rmin=0.1, rmax=30.0):
    r = np.asarray(ranges, dtype=np.float32)
    return store.types["sensor_msgs/msg/LaserScan"](
        header=ros_header(store, False, t, frame), angle_min=amin,
        angle_max=amin + (r.size - 1) * ainc, angle_increment=ainc, time_increment=0.0,
        scan_time=0.0, range_min=rmin, range_max=rmax, ranges=r,
        intensities=np.zeros(0, np.float32))


def tf_msg(store, t, parent, child, x, y, yaw):
    return store.types["tf2_msgs/msg/TFMessage"](
        transforms=[_transform(store, False, t, parent, child, x, y, yaw)])


def flipped_tf(store, t, parent, child):
    """``child`` upside down (rolled by pi) under ``parent``."""
    T = store.types
    tr = _transform(store, False, t, parent, child, 0, 0, 0)
    tr.transform.rotation = T["geometry_msgs/msg/Quaternion"](x=1.0, y=0.0, z=0.0, w=0.0)
    return T["tf2_msgs/msg/TFMessage"](transforms=[tr])


def write_bag(path, build):
    bw = BagWriter(path, ros1=False, storage="mcap")
    build(bw, bw.store)
    bw.close()
    return path


def test_rep117_ranges(tmp_path):
    def build(bw, st):
        c = bw.connection("/scan", "sensor_msgs/msg/LaserScan")
        bw.write(c, 1.0, laserscan(st, 1.0, "laser",
                                   [np.inf, -np.inf, np.nan, 0.05, 5.0, 35.0, 30.0]))

    seq = load_rosbag(write_bag(tmp_path / "b", build))
    s = seq[0]
    # -inf, NaN and the reading below range_min are dropped; +inf is no return (= range_max)
    np.testing.assert_allclose(s.angles, [-1.0, 1.0, 1.5, 2.0])
    np.testing.assert_allclose(s.ranges, [30.0, 5.0, 35.0, 30.0])
    assert s.returned.tolist() == [False, True, False, False]
    assert s.max_range == 30.0
    assert seq.metadata["beams"] == {"invalid (NaN)": 1, "too close (-inf)": 1,
                                     "below range_min": 1, "no return (+inf)": 1}
    assert seq.metadata["fixed_frame"] == "laser"        # no tf: the scan frame itself


def chain_bag(tmp_path):
    """map -> odom (static), odom -> base_link (at t = 0 and 2), base_link -> laser (static)."""
    def build(bw, st):
        cs = bw.connection("/tf_static", "tf2_msgs/msg/TFMessage", latched=True)
        ct = bw.connection("/tf", "tf2_msgs/msg/TFMessage")
        c = bw.connection("/scan", "sensor_msgs/msg/LaserScan")
        bw.write(cs, 0.0, tf_msg(st, 0.0, "map", "odom", 10.0, 0.0, math.pi / 2))
        bw.write(cs, 0.0, tf_msg(st, 0.0, "base_link", "laser", 0.5, 0.0, 0.0))
        bw.write(ct, 0.0, tf_msg(st, 0.0, "odom", "base_link", 0.0, 0.0, 0.0))
        bw.write(ct, 2.0, tf_msg(st, 2.0, "odom", "base_link", 2.0, 0.0, 1.0))
        for t in (1.0, 2.0, 3.0):  # the last one lies after every odom -> base_link sample
            bw.write(c, t, laserscan(st, t, "laser", [1.0, 2.0, 3.0]))

    return write_bag(tmp_path / "chain", build)


def test_tf_chain_is_interpolated_and_extrapolation_skipped(tmp_path):
    path = chain_bag(tmp_path)
    seq = load_rosbag(path)
    assert seq.metadata["fixed_frame"] == "map"
    assert len(seq) == 2 and sum(seq.metadata["skipped_scans"].values()) == 1
    # t = 1: base_link at (1, 0) yaw 0.5 in odom; laser 0.5 m ahead; odom turned by pi/2 in map
    yaw = 0.5
    bx, by = 1.0 + 0.5 * math.cos(yaw), 0.5 * math.sin(yaw)
    np.testing.assert_allclose(seq[0].pose, [10.0 - by, bx, yaw + math.pi / 2], atol=1e-12)
    np.testing.assert_allclose(seq[0].time, 1.0)
    odom = load_rosbag(path, fixed_frame="odom")
    np.testing.assert_allclose(odom[0].pose, [bx, by, yaw], atol=1e-12)
    with pytest.raises(FileFormatError, match="fixed_frame 'earth' is not a frame"):
        load_rosbag(path, fixed_frame="earth")


def test_pose_topics(tmp_path):
    def build(bw, st):
        T = st.types
        cs = bw.connection("/tf_static", "tf2_msgs/msg/TFMessage", latched=True)
        co = bw.connection("/odom", "nav_msgs/msg/Odometry")
        cp = bw.connection("/pose", "geometry_msgs/msg/PoseStamped")
        c = bw.connection("/scan", "sensor_msgs/msg/LaserScan")
        bw.write(cs, 0.0, tf_msg(st, 0.0, "base_link", "laser", 0.5, 0.0, 0.0))
        for t, x in ((0.0, 0.0), (2.0, 4.0)):
            pose = T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](x=x, y=1.0, z=0.0),
                orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0))
            cov = np.zeros(36)
            bw.write(co, t, T["nav_msgs/msg/Odometry"](
                header=ros_header(st, False, t, "odom"), child_frame_id="base_link",
                pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov),
                twist=T["geometry_msgs/msg/TwistWithCovariance"](
                    twist=T["geometry_msgs/msg/Twist"](
                        linear=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                        angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)),
                    covariance=cov)))
            bw.write(cp, t, T["geometry_msgs/msg/PoseStamped"](
                header=ros_header(st, False, t, "world"), pose=pose))
        bw.write(c, 1.0, laserscan(st, 1.0, "laser", [1.0, 2.0]))

    path = write_bag(tmp_path / "odom", build)
    odom = load_rosbag(path, pose_topic="/odom")
    np.testing.assert_allclose(odom[0].pose, [2.5, 1.0, 0.0], atol=1e-12)
    assert odom.metadata["fixed_frame"] == "odom" and odom.metadata["pose_source"] == "/odom"
    # a PoseStamped is the pose of the top of the scan frame's tf tree (base_link here)
    ps = load_rosbag(path, pose_topic="pose")
    np.testing.assert_allclose(ps[0].pose, [2.5, 1.0, 0.0], atol=1e-12)
    assert ps.metadata["fixed_frame"] == "world"
    with pytest.raises(FileFormatError, match="pose_topic '/scan' is not"):
        load_rosbag(path, pose_topic="/scan")


def test_scan_topic_choice_and_upside_down_laser(tmp_path):
    def build(bw, st):
        cs = bw.connection("/tf_static", "tf2_msgs/msg/TFMessage", latched=True)
        a = bw.connection("/front", "sensor_msgs/msg/LaserScan")
        b = bw.connection("/rear", "sensor_msgs/msg/LaserScan")
        bw.write(cs, 0.0, flipped_tf(st, 0.0, "base_link", "rear_laser"))
        bw.write(a, 1.0, laserscan(st, 1.0, "front_laser", [1.0, 2.0]))
        bw.write(b, 1.0, laserscan(st, 1.0, "rear_laser", [1.0, 2.0]))

    path = write_bag(tmp_path / "two", build)
    with pytest.raises(FileFormatError, match=r"2 LaserScan topics \['/front', '/rear'\]"):
        load_rosbag(path)
    with pytest.raises(FileFormatError, match="scan_topic '/side' is not"):
        load_rosbag(path, scan_topic="/side")
    front = load_rosbag(path, scan_topic="front")
    np.testing.assert_allclose(front[0].angles, [-1.0, -0.5])
    rear = load_rosbag(path, scan_topic="/rear")
    np.testing.assert_allclose(rear[0].angles, [1.0, 0.5])   # upside down: mirrored
    assert rear.metadata["fixed_frame"] == "base_link"


@pytest.mark.parametrize("name, data", [("junk.bag", b"\x00\x01junk" * 50),
                                        ("head.bag", b"#ROSBAG V2.0\n" + b"\xff" * 300),
                                        ("junk.mcap", b"\x89MCAP0\r\n" + b"\x07" * 300),
                                        ("empty.mcap", b"")])
def test_broken_bags_raise_file_format_error(tmp_path, name, data):
    p = tmp_path / name
    p.write_bytes(data)
    with pytest.raises(FileFormatError, match=name.replace(".", r"\.")):
        load(p)


def test_broken_bag_folders(tmp_path):
    d = tmp_path / "bag"
    d.mkdir()
    (d / "metadata.yaml").write_text("rosbag2_bagfile_information: [1, 2\n")
    with pytest.raises(FileFormatError, match="not a readable ROS bag"):
        load(d)
    (d / "metadata.yaml").write_text("just: text\n")
    with pytest.raises(FileFormatError, match="not a readable ROS bag"):
        load(d)
    with pytest.raises(FileFormatError, match="not a regular file"):
        load(tmp_path)                      # a folder that is no bag


def test_missing_rosbags_names_the_extra(monkeypatch, tmp_path):
    import builtins

    real_import = builtins.__import__

    def no_rosbags(name, *args, **kwargs):
        if name.startswith("rosbags"):
            raise ImportError("No module named 'rosbags'")
        return real_import(name, *args, **kwargs)

    p = save_rosbag(tmp_path / "a.bag", synthetic(2))
    monkeypatch.setattr(builtins, "__import__", no_rosbags)
    with pytest.raises(PotmapError, match=r'pip install "potmap\[ros\]"'):
        load_rosbag(p)


# -- the CLI ---------------------------------------------------------------------------------
def test_cli_convert_fit_and_bag_options(tmp_path):
    from potmap.io import save_scans

    src = save_scans(tmp_path / "s.npz", synthetic())
    r = runner.invoke(app, ["convert", str(src), "--out", str(tmp_path / "d.bag")])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["convert", str(tmp_path / "d.bag"), "--out", str(tmp_path / "d2"),
                            "--storage", "sqlite3", "--scan-topic", "/scan"])
    assert r.exit_code == 0, r.output
    assert_same_scans(load(tmp_path / "d2"), synthetic())
    r = runner.invoke(app, ["fit", str(tmp_path / "d2"), "--out", str(tmp_path / "m.npz"),
                            "--fixed-frame", "map"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["fit", str(src), "--out", str(tmp_path / "x.npz"),
                            "--scan-topic", "/scan"])
    assert r.exit_code == 2 and "apply to ROS bags only" in r.output
    r = runner.invoke(app, ["fit", str(tmp_path / "d.bag"), "--out", str(tmp_path / "x.npz"),
                            "--scan-topic", "/laser"])
    assert r.exit_code == 2 and r.output.startswith("error: ") and "'/laser'" in r.output
    assert not (tmp_path / "x.npz").exists()


@pytest.mark.parametrize("mode", ["trinary", "scale"])
def test_export_mcap_is_an_occupancy_grid(tmp_path, mode):
    from rosbags.highlevel import AnyReader

    from potmap.export import occupancy_values, rasterize
    from potmap.models import KernelMap

    km = KernelMap([[1.0, 1.0], [3.0, 1.0]], [2.0, 2.0], [6.0, -6.0], [0.01, 0.01])
    path = km.save(tmp_path / "km.npz")
    r = runner.invoke(app, ["export", str(path), "--format", "mcap", "--out",
                            str(tmp_path / "map"), "--mode", mode, "--area", "0", "0", "4", "2",
                            "--resolution", "0.25"])
    assert r.exit_code == 0, r.output
    out = tmp_path / "map.mcap"
    with AnyReader([out]) as reader:
        assert list(reader.topics) == ["/map"]
        (conn, _, raw), = list(reader.messages())
        assert conn.msgtype == "nav_msgs/msg/OccupancyGrid"
        msg = reader.deserialize(raw, conn.msgtype)
    assert (msg.info.width, msg.info.height) == (16, 8)
    assert msg.info.resolution == 0.25 and msg.header.frame_id == "map"
    assert (msg.info.origin.position.x, msg.info.origin.position.y) == (0.0, 0.0)
    expected = occupancy_values(rasterize(km, resolution=0.25, area=(0, 0, 4, 2)), mode=mode)
    np.testing.assert_array_equal(msg.data, expected)
    assert {0, 100} <= set(np.unique(msg.data).tolist())
    assert (-1 in msg.data) == (mode == "trinary")   # between the thresholds
    assert ((msg.data >= -1) & (msg.data <= 100)).all()


def test_occupancy_values_follow_map_server():
    from potmap.export import MapRaster, occupancy_values

    p = np.array([[0.0, 0.196, 0.3, 0.65, 0.66, 1.0, 0.5]])
    r = MapRaster(p, np.zeros_like(p), 1.0, (0, 0))
    assert occupancy_values(r).tolist() == [0, -1, -1, -1, 100, 100, -1]
    # scale: 99 (p - free) / (occ - free) between the thresholds; p == 0.5 exactly is unknown
    assert occupancy_values(r, mode="scale").tolist() == [0, 0, 23, 99, 100, 100, -1]


# -- bags built from the shared logs ---------------------------------------------------------
@pytest.mark.shared_data
@pytest.mark.parametrize("name, storage", CONTAINERS)
def test_carmen_to_bag_round_trip_is_exact_to_float32(tmp_path, shared_data, name, storage):
    log = shared_data / CARMEN
    if not log.exists():
        pytest.skip(f"{log} not found")
    seq = load_carmen(log)[:60]
    r = runner.invoke(app, ["convert", str(log), "--out", str(tmp_path / "all.bag")])
    assert r.exit_code == 0, r.output
    assert_same_scans(load(tmp_path / "all.bag")[:60], seq)
    path = save_rosbag(tmp_path / name, seq, storage=storage)
    assert_same_scans(load_rosbag(path), seq)


@pytest.mark.shared_data
def test_a_bag_maps_as_its_source_log(tmp_path, shared_data):
    from potmap.api import fit_dataset
    from potmap.export import rasterize

    log = shared_data / CARMEN
    if not log.exists():
        pytest.skip(f"{log} not found")
    seq = load_carmen(log)[:25]
    bag = load(save_rosbag(tmp_path / "csail.mcap", seq))
    # the same scans with float32 ranges, as the bag stores them
    f32 = ScanSequence([Scan(s.pose, s.angles, s.ranges.astype(np.float32), s.max_range, s.time)
                        for s in seq])
    area = seq.bounds(max_range=10.0)
    maps = [rasterize(fit_dataset(ds, "bhm", random_state=0), resolution=0.5, area=area)
            for ds in (f32, bag)]
    np.testing.assert_allclose(maps[0].probability, maps[1].probability, rtol=0, atol=1e-4)
