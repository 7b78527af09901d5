"""Tests of the dataset loaders in potmap.io (CARMEN, BHM CSV, KITTI 2-D, CARLA, potmap npz)."""

from __future__ import annotations

import gzip
import logging
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import rankdata

from potmap.data.kernels import KernelParams
from potmap.data.points import LabelledPoints
from potmap.data.scan import Scan, ScanSequence
from potmap.errors import FileFormatError, ValidationError
from potmap.io import (
    FORMATS,
    carmen_beam_angles,
    detect_format,
    load,
    load_bhm_csv,
    load_carla,
    load_carla_params,
    load_carla_points,
    load_carmen,
    load_kitti,
    load_scans,
    save_scans,
)
from potmap.models.kernel_map import KernelMap


# ----------------------------------------------------------------------------- helpers
def flaser(ranges, pose=(0.0, 0.0, 0.0), stamp=1.0, n=None) -> str:
    """One FLASER line with the standard trailing fields."""
    n = len(ranges) if n is None else n
    r = " ".join(str(v) for v in ranges)
    x, y, th = pose
    return f"FLASER {n} {r} {x} {y} {th} {x} {y} {th} {stamp} host {stamp}"


def write(path: Path, text: str, *, gz: bool = False) -> Path:
    if gz:
        path.write_bytes(gzip.compress(text.encode()))
    else:
        path.write_text(text)
    return path


def auc(score: np.ndarray, y: np.ndarray) -> float:
    """Rank-based ROC AUC (Mann-Whitney U), ties counted as half."""
    r = rankdata(score)
    n1 = int(y.sum())
    n0 = y.size - n1
    return float((r[y == 1].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))


def test_auc_helper():
    assert auc(np.array([0.1, 0.2, 0.8, 0.9]), np.array([0, 0, 1, 1])) == 1.0
    assert auc(np.array([0.5, 0.5]), np.array([0, 1])) == 0.5


CARMEN_LOG = "\n".join([
    "# message formats defined: PARAM SYNC ODOM FLASER RLASER",
    "PARAM robot_frontlaser_offset -0.04 1071078718.46 merci 1071078718.46",
    "ODOM 0.0 0.0 0.0 0 0 0 1.0 host 1.0",
    flaser([1.0, 2.0, 81.91, 3.0], pose=(1.0, 2.0, 0.5), stamp=0),
    "NEFF 30.0",
    "",
    "   ",
    flaser([81.91, 1.5, 2.5, 3.5], pose=(1.5, 2.5, -0.5), stamp=0),
    "ODOM 0.1 0.0 0.0 0 0 0 2.0 host 2.0",
    "SYNC 1 2 3",
]) + "\n"


# ----------------------------------------------------------------------------- CARMEN
class TestCarmen:
    def test_basic(self, tmp_path):
        seq = load_carmen(write(tmp_path / "a.log", CARMEN_LOG))
        assert isinstance(seq, ScanSequence) and len(seq) == 2
        np.testing.assert_allclose(seq.poses, [[1.0, 2.0, 0.5], [1.5, 2.5, -0.5]])
        np.testing.assert_array_equal(seq.times, [0.0, 1.0])  # line order, not timestamps
        np.testing.assert_array_equal(seq[0].ranges, [1.0, 2.0, 81.91, 3.0])
        assert seq[0].max_range == 81.91
        assert seq.metadata["format"] == "carmen"
        assert seq.metadata["ipc_timestamps"] == [0.0, 0.0]
        assert seq.metadata["ignored_messages"] == {"PARAM": 1, "ODOM": 2, "NEFF": 1, "SYNC": 1}
        assert seq.source == str(tmp_path / "a.log")

    def test_gzip_equals_plain(self, tmp_path):
        a = load_carmen(write(tmp_path / "a.log", CARMEN_LOG))
        b = load_carmen(write(tmp_path / "a.log.gz", CARMEN_LOG, gz=True))
        for sa, sb in zip(a, b, strict=True):
            np.testing.assert_array_equal(sa.ranges, sb.ranges)
            np.testing.assert_array_equal(sa.pose, sb.pose)
            np.testing.assert_array_equal(sa.angles, sb.angles)

    def test_pose_is_fields_minus_9_to_minus_6(self, tmp_path):
        line = "FLASER 3 1 2 3 10.5 -4.25 0.75 99 98 97 5.0 host 6.0"
        seq = load_carmen(write(tmp_path / "p.log", line + "\n"))
        np.testing.assert_allclose(seq[0].pose, [float(v) for v in line.split()[-9:-6]])

    @pytest.mark.parametrize("n, delta_deg, last", [
        (180, 1.0, 89.0), (181, 1.0, 90.0), (360, 0.5, 89.5), (361, 0.5, 90.0)])
    def test_angle_conventions(self, tmp_path, n, delta_deg, last):
        seq = load_carmen(write(tmp_path / "n.log", flaser([1.0] * n) + "\n"))
        a = np.degrees(seq[0].angles)
        assert a.shape == (n,)
        assert a[0] == pytest.approx(-90.0)
        assert a[-1] == pytest.approx(last)
        np.testing.assert_allclose(np.diff(a), delta_deg)
        np.testing.assert_allclose(seq[0].angles, carmen_beam_angles(n))

    def test_beam_zero_points_right(self, tmp_path):
        # robot at the origin facing +y: beam 0 (the robot's right) must point along +x
        seq = load_carmen(write(tmp_path / "r.log", flaser([2.0] * 181, pose=(0, 0, math.pi / 2))
                                + "\n"))
        np.testing.assert_allclose(seq[0].endpoints()[0], [2.0, 0.0], atol=1e-12)
        np.testing.assert_allclose(seq[0].endpoints()[-1], [-2.0, 0.0], atol=1e-12)

    def test_unusual_beam_count_warns(self, tmp_path, caplog):
        with caplog.at_level(logging.WARNING, logger="potmap.io.carmen"):
            seq = load_carmen(write(tmp_path / "n.log", flaser([1.0] * 7) + "\n"))
        assert "7-beam" in caplog.text
        np.testing.assert_allclose(seq[0].angles[[0, -1]], [-math.pi / 2, math.pi / 2])
        assert carmen_beam_angles(8)[1] - carmen_beam_angles(8)[0] == pytest.approx(math.pi / 8)

    def test_angle_increment_override(self, tmp_path):
        seq = load_carmen(write(tmp_path / "n.log", flaser([1.0] * 4) + "\n"),
                          angle_increment=0.1)
        np.testing.assert_allclose(seq[0].angles, -math.pi / 2 + 0.1 * np.arange(4))

    def test_no_return_is_largest_value(self, tmp_path):
        seq = load_carmen(write(tmp_path / "a.log", CARMEN_LOG))
        assert seq[0].returned.tolist() == [True, True, False, True]
        assert seq[1].returned.tolist() == [False, True, True, True]
        # a no-return beam ends at max_range, not beyond
        assert np.linalg.norm(seq[0].endpoints()[2] - seq[0].origin) == pytest.approx(81.91)
        assert seq.metadata["largest_range"] == 81.91

    def test_no_return_cluster_within_tolerance(self, tmp_path):
        text = (flaser([1.0, 51.16, 51.05, 50.5]) + "\n"
                + flaser([51.1, 2.0, 51.15, 3.0]) + "\n")
        p = write(tmp_path / "c.log", text)
        seq = load_carmen(p)
        assert seq.max_range == 51.05
        assert seq[0].returned.tolist() == [True, False, False, True]
        assert seq[1].returned.tolist() == [False, True, False, True]
        strict = load_carmen(p, no_return_tolerance=0)
        assert strict.max_range == 51.16
        assert strict[0].returned.tolist() == [True, False, True, True]

    def test_explicit_max_range(self, tmp_path):
        seq = load_carmen(write(tmp_path / "a.log", CARMEN_LOG), max_range=2.5)
        assert seq[0].max_range == 2.5
        assert seq[0].returned.tolist() == [True, True, False, False]
        assert seq[1].returned.tolist() == [False, True, False, False]
        assert seq.metadata["max_range_rule"] == "given"
        with pytest.raises(ValidationError, match="max_range"):
            load_carmen(tmp_path / "a.log", max_range=-1)

    def test_zero_range_is_not_a_hit(self, tmp_path):
        seq = load_carmen(write(tmp_path / "z.log", flaser([0.0, 1.0, 30.0]) + "\n"))
        assert seq[0].returned.tolist() == [False, True, False]

    def test_load_dispatch(self, tmp_path):
        for name, gz in (("a.log", False), ("a.LOG.GZ", True)):
            p = write(tmp_path / name, CARMEN_LOG, gz=gz)
            assert detect_format(p) == "carmen"
            seq = load(p)
            assert isinstance(seq, ScanSequence) and len(seq) == 2
        assert load(tmp_path / "a.log", max_range=2.0)[0].max_range == 2.0

    @pytest.mark.parametrize("bad_line, match", [
        ("FLASER 4 1.0 2.0 3.0 4.0 0 0 0 0 0", r"line 3: FLASER line has 11 fields, expected 15"),
        ("FLASER 4 1.0 2.0", "line 3: .*truncated"),
        ("FLASER", "line 3: truncated FLASER line"),
        ("FLASER 5 1.0 2.0 3.0 4.0 0 0 0 0 0 0 1 host 1", r"line 3: .*n = 5 .*does not match"),
        ("FLASER four 1.0 2.0 3.0 4.0 0 0 0 0 0 0 1 host 1", "line 3: .*beam count 'four'"),
        ("FLASER 0 0 0 0 0 0 0 1 host 1", "line 3: .*must be >= 1"),
        ("FLASER 4 1.0 2.x 3.0 4.0 0 0 0 0 0 0 1 host 1", r"line 3: field 4 \('2.x'\)"),
        ("FLASER 4 1.0 2.0 3.0 4.0 0 abc 0 0 0 0 1 host 1", r"line 3: field 8 \('abc'\)"),
        ("FLASER 4 1.0 2.0 3.0 4.0 0 0 0 0 0 0 t host 1", r"line 3: field 13 \('t'\)"),
        ("FLASER 4 1.0 nan 3.0 4.0 0 0 0 0 0 0 1 host 1", "line 3: range r_2 = 'nan'"),
        ("FLASER 4 1.0 -2 3.0 4.0 0 0 0 0 0 0 1 host 1", "line 3: range r_2 = '-2'"),
        ("FLASER 4 1.0 2 3.0 4.0 inf 0 0 0 0 0 1 host 1", "line 3: pose"),
        ("1.0 2.0 3.0", "line 3: not a CARMEN message"),
    ])
    def test_corrupt_lines(self, tmp_path, bad_line, match):
        text = "# comment\n" + flaser([1.0, 2.0, 3.0, 4.0]) + "\n" + bad_line + "\n"
        p = write(tmp_path / "bad.log", text)
        with pytest.raises(FileFormatError, match=match) as exc:
            load_carmen(p)
        assert str(p) in str(exc.value)

    def test_truncated_last_line_of_gzip(self, tmp_path):
        text = flaser([1.0] * 180) + "\n" + flaser([1.0] * 180)[:200]
        p = write(tmp_path / "t.log.gz", text, gz=True)
        with pytest.raises(FileFormatError, match=r"t\.log\.gz, line 2"):
            load_carmen(p)

    def test_truncated_gzip_stream(self, tmp_path):
        data = gzip.compress((CARMEN_LOG * 50).encode())
        p = tmp_path / "cut.log.gz"
        p.write_bytes(data[: len(data) // 2])
        with pytest.raises(FileFormatError, match="corrupt or truncated gzip"):
            load_carmen(p)

    def test_gzip_that_is_not_gzip(self, tmp_path):
        p = write(tmp_path / "fake.log.gz", CARMEN_LOG)
        with pytest.raises(FileFormatError, match="not gzip"):
            load_carmen(p)
        with pytest.raises(FileFormatError, match=r"fake\.log\.gz.*not gzip.*allowed formats"):
            load(p)

    def test_gzip_data_with_plain_name_is_read(self, tmp_path):
        p = write(tmp_path / "a.log", CARMEN_LOG, gz=True)
        assert len(load_carmen(p)) == 2

    @pytest.mark.parametrize("text", ["", "\n\n", "# only comments\n", "ODOM 0 0 0 0 0 0 1 h 1\n"])
    def test_no_flaser_lines(self, tmp_path, text):
        p = write(tmp_path / "empty.log", text)
        with pytest.raises(FileFormatError, match=r"empty\.log: no FLASER lines"):
            load_carmen(p)

    def test_binary_file(self, tmp_path):
        p = tmp_path / "bin.log"
        p.write_bytes(b"FLASER\x00\x01\x02")
        with pytest.raises(FileFormatError, match="binary"):
            load_carmen(p)

    def test_missing_file(self, tmp_path):
        with pytest.raises(FileFormatError, match="no such file"):
            load_carmen(tmp_path / "nope.log")
        with pytest.raises(FileFormatError, match="no such file"):
            load(tmp_path / "nope.log")

    def test_all_zero_ranges(self, tmp_path):
        p = write(tmp_path / "z.log", flaser([0.0, 0.0]) + "\n")
        with pytest.raises(FileFormatError, match="max_range"):
            load_carmen(p)
        assert load_carmen(p, max_range=10)[0].returned.tolist() == [False, False]

    def test_round_trip_through_potmap_file(self, tmp_path):
        seq = load_carmen(write(tmp_path / "a.log", CARMEN_LOG))
        back = load_scans(save_scans(tmp_path / "a.npz", seq))
        np.testing.assert_array_equal(back.poses, seq.poses)
        assert back.metadata["ipc_timestamps"] == seq.metadata["ipc_timestamps"]


# ----------------------------------------------------------------------------- BHM CSV
class TestBhmCsv:
    def test_with_header(self, tmp_path):
        p = write(tmp_path / "a.csv", "t,x,y,occupied\n0,1.0,2.0,1\n0, 0.5 ,1.0,0\n\n3,-3.0,1e1,1.0\n")
        pts = load_bhm_csv(p)
        assert isinstance(pts, LabelledPoints) and len(pts) == 3
        np.testing.assert_allclose(pts.X, [[1, 2], [0.5, 1], [-3, 10]])
        assert pts.y.tolist() == [1, 0, 1]
        assert pts.scan.tolist() == [0, 0, 3]
        assert pts.beam.tolist() == [0, 1, 2]

    def test_without_header(self, tmp_path):
        pts = load_bhm_csv(write(tmp_path / "a.csv", "0,1.0,2.0,1\n1,0.5,1.0,0\n"))
        assert len(pts) == 2 and pts.scan.tolist() == [0, 1]

    def test_fractional_time_is_ranked(self, tmp_path):
        pts = load_bhm_csv(write(tmp_path / "a.csv", "2.5,0,0,1\n0.25,0,0,0\n2.5,1,1,0\n7,1,1,1\n"))
        assert pts.scan.tolist() == [1, 0, 1, 2]

    def test_gzip(self, tmp_path):
        p = write(tmp_path / "a.csv.gz", "t,x,y,occupied\n0,1.0,2.0,1\n", gz=True)
        assert detect_format(p) == "bhm-csv"
        assert len(load(p)) == 1

    def test_load_dispatch(self, tmp_path):
        p = write(tmp_path / "a.csv", "t,x,y,occupied\n0,1.0,2.0,1\n")
        assert detect_format(p) == "bhm-csv"
        assert isinstance(load(p), LabelledPoints)
        assert isinstance(load(p, format="bhm_csv"), LabelledPoints)

    @pytest.mark.parametrize("body, match", [
        ("0,1.0,abc,1\n", r"line 3: column 'y' value 'abc' is not a number"),
        ("0,1.0,2.0\n", "line 3: 3 columns, expected 4"),
        ("0,1.0,2.0,1,5\n", "line 3: 5 columns, expected 4"),
        ("0,1.0,2.0,2\n", r"line 3: label .*'2'.* must be 0 \(free\) or 1"),
        ("0,1.0,2.0,0.5\n", "line 3: label"),
        ("0,1.0,2.0,-1\n", "line 3: label"),
        ("0,nan,2.0,1\n", "line 3: column 'x' value 'nan' is not finite"),
        ("0,1.0,2.0,nan\n", "line 3: column 'occupied' value 'nan' is not finite"),
        ("inf,1.0,2.0,1\n", "line 3: column 't'"),
    ])
    def test_malformed(self, tmp_path, body, match):
        p = write(tmp_path / "bad.csv", "t,x,y,occupied\n0,0,0,1\n" + body)
        with pytest.raises(FileFormatError, match=match) as exc:
            load_bhm_csv(p)
        assert str(p) in str(exc.value)

    @pytest.mark.parametrize("text", ["", "\n", "t,x,y,occupied\n"])
    def test_empty(self, tmp_path, text):
        with pytest.raises(FileFormatError, match="no data rows"):
            load_bhm_csv(write(tmp_path / "e.csv", text))

    def test_bad_header(self, tmp_path):
        with pytest.raises(FileFormatError, match="line 1: header has 2 columns"):
            load_bhm_csv(write(tmp_path / "h.csv", "t,x\n0,1,2,1\n"))


# ----------------------------------------------------------------------------- KITTI
def kitti_arrays(f=3, b=8):
    rng = np.random.default_rng(0)
    ranges = rng.uniform(3, 60, (f, b)).astype(np.float32)
    ranges[0, 1] = np.inf
    ranges[2, 5] = np.inf
    return {
        "ranges": ranges,
        "angles": (-np.pi + (np.arange(b) + 0.5) * 2 * np.pi / b).astype(np.float32),
        "pose_xyyaw": np.column_stack([np.arange(f) * 1.5, np.zeros(f), np.linspace(0, 0.2, f)]),
        "T_world_velo": np.tile(np.eye(4), (f, 1, 1)),
        "frame": np.arange(f, dtype=np.int64),
        "timestamp": np.array([f"2011-09-26 13:10:51.{i:09d}" for i in range(f)]),
        "params": np.array(["derived: test fixture"]),
    }


class TestKitti:
    def test_basic(self, tmp_path):
        arr = kitti_arrays()
        p = tmp_path / "kitti0013_2d_scans.npz"
        np.savez(p, **arr)
        seq = load_kitti(p)
        assert len(seq) == 3 and seq[0].n_beams == 8
        assert seq.max_range == 80.0
        assert seq[0].ranges[1] == 80.0 and not seq[0].returned[1]
        assert seq[0].returned.sum() == 7
        np.testing.assert_allclose(seq[0].ranges[0], arr["ranges"][0, 0])
        np.testing.assert_allclose(seq.times, [0.0, 0.1, 0.2])
        np.testing.assert_allclose(seq.poses, arr["pose_xyyaw"])
        np.testing.assert_allclose(seq[1].angles, arr["angles"].astype(np.float64))
        assert seq.metadata["timestamps"][1] == "2011-09-26 13:10:51.000000001"
        assert seq.metadata["params"] == "derived: test fixture"
        assert detect_format(p) == "kitti"
        assert isinstance(load(p), ScanSequence)

    def test_max_range_and_rate(self, tmp_path):
        p = tmp_path / "k.npz"
        np.savez(p, **kitti_arrays())
        seq = load(p, max_range=30.0, rate_hz=5.0)
        assert seq[0].max_range == 30.0 and seq[0].ranges[1] == 30.0
        assert seq[0].returned.tolist() == (seq[0].ranges < 30.0).tolist()
        np.testing.assert_allclose(seq.times, [0.0, 0.2, 0.4])

    def test_frame_key_optional(self, tmp_path):
        arr = kitti_arrays()
        arr["frame"] = np.array([10, 11, 12])
        p = tmp_path / "k.npz"
        np.savez(p, **arr)
        np.testing.assert_allclose(load_kitti(p).times, [1.0, 1.1, 1.2])
        del arr["frame"], arr["timestamp"], arr["params"]
        np.savez(p, **arr)
        np.testing.assert_allclose(load_kitti(p).times, [0.0, 0.1, 0.2])

    @pytest.mark.parametrize("key", ["ranges", "angles", "pose_xyyaw"])
    def test_missing_key(self, tmp_path, key):
        arr = kitti_arrays()
        del arr[key]
        p = tmp_path / "k.npz"
        np.savez(p, **arr)
        with pytest.raises(FileFormatError, match=f"k.npz: key '{key}' is missing"):
            load_kitti(p)

    @pytest.mark.parametrize("key, value, match", [
        ("angles", np.zeros(7), "key 'angles' must have shape"),
        ("pose_xyyaw", np.zeros((3, 2)), "key 'pose_xyyaw' must have shape"),
        ("pose_xyyaw", np.zeros((2, 3)), "key 'pose_xyyaw' must have shape"),
        ("ranges", np.zeros(8), "key 'ranges' must have shape"),
        ("frame", np.arange(2), "key 'frame' must have shape"),
        ("ranges", np.full((3, 8), np.nan), "key 'ranges' has nan at frame 0"),
        ("ranges", np.full((3, 8), -1.0), "key 'ranges' has -1.0"),
        ("ranges", np.full((3, 8), "a"), "key 'ranges' must be numeric"),
    ])
    def test_bad_arrays(self, tmp_path, key, value, match):
        arr = kitti_arrays()
        arr[key] = value
        p = tmp_path / "k.npz"
        np.savez(p, **arr)
        with pytest.raises(FileFormatError, match=match):
            load_kitti(p)

    def test_object_array_refused(self, tmp_path):
        arr = kitti_arrays()
        arr["ranges"] = np.array([None, 1], dtype=object)
        p = tmp_path / "k.npz"
        np.savez(p, **arr)
        with pytest.raises(FileFormatError, match="key 'ranges' cannot be read without pickle"):
            load_kitti(p)

    def test_not_a_zip(self, tmp_path):
        p = write(tmp_path / "k.npz", "hello")
        with pytest.raises(FileFormatError, match="not an npz file"):
            load_kitti(p)
        with pytest.raises(FileFormatError, match=r"k\.npz: expected an npz.*allowed formats"):
            load(p)


# ----------------------------------------------------------------------------- CARLA
def carla_params(m=5, transfer=False):
    rng = np.random.default_rng(1)
    d = {
        "qhinge_mean": rng.uniform(-10, 10, (m, 2)),
        "qgamma_mean_forward": rng.uniform(0.1, 1, (1, m)).astype(np.float32),
        "qw_mean": rng.normal(0, 3, (m, 1)).astype(np.float32),
        "qw_var": rng.uniform(0, 2, (m, 1)).astype(np.float32),
    }
    if transfer:
        d["t_transfer_idxs"] = np.arange(m, dtype=np.float64) % 3
    return d


def carla_test_set(n=6):
    rng = np.random.default_rng(2)
    X = np.column_stack([np.arange(n) // 2, rng.uniform(-5, 5, (n, 2))]).astype(np.float64)
    y = (np.arange(n) % 2).astype(np.float64)
    # the published files carry pickled None placeholders next to the numeric keys
    none = np.array(None, dtype=object)
    return {"X_test": X, "Y_test": y, "X_train": none, "Y_train": none, "train_poses": none,
            "test_poses": none}


class TestCarla:
    def test_params(self, tmp_path):
        d = carla_params()
        p = tmp_path / "params.npz"
        np.savez(p, **d)
        km = load_carla(p)
        assert isinstance(km, KernelParams) and km.n_kernels == 5 and km.cutoff is None
        assert km.bias_mean == 0.0 and km.bias_var == 0.0 and km.extra == {}
        np.testing.assert_allclose(km.hinges, d["qhinge_mean"])
        np.testing.assert_allclose(km.gammas, d["qgamma_mean_forward"].ravel())
        np.testing.assert_allclose(km.weight_var, d["qw_var"].ravel())
        assert detect_format(p) == "carla"
        assert isinstance(load(p), KernelParams)
        assert isinstance(load_carla_params(p), KernelParams)

    def test_params_predict_matches_authors_rule(self, tmp_path):
        d = carla_params(m=3)
        d["qhinge_mean"] = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
        p = tmp_path / "params.npz"
        np.savez(p, **d)
        km = KernelMap.from_params(load_carla(p))
        x = np.array([[0.3, 0.2]])
        g = d["qgamma_mean_forward"].ravel().astype(np.float64)
        phi = np.exp(-g * ((x - d["qhinge_mean"]) ** 2).sum(1))
        mu = phi @ d["qw_mean"].ravel()
        var = (phi**2) @ d["qw_var"].ravel()
        expected = 1 / (1 + np.exp(-mu / np.sqrt(1 + np.pi * var / 8)))
        assert km.predict_proba(x)[0, 1] == pytest.approx(expected, rel=1e-5)

    def test_params_model_is_the_one_io_built_before(self, tmp_path):
        # before io returned data, load_carla_params built this KernelMap itself
        d = carla_params(transfer=True)
        p = tmp_path / "params.npz"
        np.savez(p, **d)
        old = KernelMap(d["qhinge_mean"], d["qgamma_mean_forward"].reshape(-1),
                        d["qw_mean"].reshape(-1), d["qw_var"].reshape(-1), 0.0, 0.0,
                        extra={"time": d["t_transfer_idxs"]})
        new = KernelMap.from_params(load_carla_params(p))
        assert new.cutoff == old.cutoff
        X = np.random.default_rng(1).uniform(-3, 3, (300, 2))
        np.testing.assert_array_equal(new.predict_proba(X), old.predict_proba(X))
        np.testing.assert_array_equal(new.predict_std(X)[1], old.predict_std(X)[1])
        np.testing.assert_array_equal(new.extra["time"], old.extra["time"])

    def test_params_with_transfer_time(self, tmp_path):
        p = tmp_path / "sparse.npz"
        np.savez(p, **carla_params(transfer=True))
        km = load_carla(p)
        np.testing.assert_array_equal(km.extra["time"], [0, 1, 2, 0, 1])

    @pytest.mark.parametrize("key", ["qgamma_mean_forward", "qw_mean", "qw_var"])
    def test_params_missing_key(self, tmp_path, key):
        d = carla_params()
        del d[key]
        p = tmp_path / "params.npz"
        np.savez(p, **d)
        with pytest.raises(FileFormatError, match=f"key '{key}' is missing"):
            load_carla(p)

    @pytest.mark.parametrize("key, value, match", [
        ("qw_mean", np.zeros((4, 1)), "key 'qw_mean' must hold 5 values"),
        ("qhinge_mean", np.zeros((5, 3)), r"key 'qhinge_mean' must have shape \(M, 2\)"),
        ("qw_var", -np.ones((5, 1)), "weight_var must be >= 0"),
        ("t_transfer_idxs", np.zeros(4), "key 't_transfer_idxs' must have shape"),
    ])
    def test_params_bad_arrays(self, tmp_path, key, value, match):
        d = carla_params()
        d[key] = value
        p = tmp_path / "params.npz"
        np.savez(p, **d)
        with pytest.raises(FileFormatError, match=match):
            load_carla(p)

    def test_test_set_with_object_placeholders(self, tmp_path):
        d = carla_test_set()
        p = tmp_path / "test2k.npz"
        np.savez(p, **d)  # saving object arrays pickles them; loading must not unpickle
        with np.load(p, allow_pickle=False) as z, pytest.raises(ValueError):
            z["X_train"]
        pts = load_carla(p)
        assert isinstance(pts, LabelledPoints) and len(pts) == 6
        np.testing.assert_allclose(pts.X, d["X_test"][:, 1:])
        assert pts.y.tolist() == [0, 1, 0, 1, 0, 1]
        assert pts.scan.tolist() == [0, 0, 1, 1, 2, 2]
        assert pts.beam.tolist() == list(range(6))
        assert detect_format(p) == "carla"
        assert isinstance(load(p), LabelledPoints)
        assert isinstance(load_carla_points(p), LabelledPoints)
        with pytest.raises(FileFormatError, match="key 'X_train' cannot be read without pickle"):
            load_carla_points(p, split="train")

    @pytest.mark.parametrize("key, value, match", [
        ("Y_test", np.full(6, 2.0), "key 'Y_test' has label 2.0 at row 0"),
        ("Y_test", np.zeros(5), r"key 'Y_test' must have shape \(6,\)"),
        ("X_test", np.zeros((6, 2)), r"key 'X_test' must have shape \(n, 3\)"),
        ("X_test", np.full((6, 3), np.nan), "key 'X_test' is not finite at row 0"),
    ])
    def test_test_set_bad_arrays(self, tmp_path, key, value, match):
        d = carla_test_set()
        d[key] = value
        p = tmp_path / "test.npz"
        np.savez(p, **d)
        with pytest.raises(FileFormatError, match=match):
            load_carla(p)

    def test_test_set_missing_labels(self, tmp_path):
        d = carla_test_set()
        del d["Y_test"]
        p = tmp_path / "test.npz"
        np.savez(p, **d)
        with pytest.raises(FileFormatError, match="key 'Y_test' is missing"):
            load_carla(p)

    def test_neither_kind(self, tmp_path):
        p = tmp_path / "other.npz"
        np.savez(p, a=np.zeros(3))
        with pytest.raises(FileFormatError, match="neither a CARLA kernel parameter file"):
            load_carla(p)
        with pytest.raises(FileFormatError, match="match no known format.*allowed formats"):
            load(p)

    def test_both_kinds_need_kind(self, tmp_path):
        p = tmp_path / "both.npz"
        np.savez(p, **carla_params(), **carla_test_set())
        with pytest.raises(FileFormatError, match="kind="):
            load_carla(p)
        assert isinstance(load_carla(p, kind="params"), KernelParams)
        assert isinstance(load_carla(p, kind="test"), LabelledPoints)
        with pytest.raises(ValidationError, match="kind"):
            load_carla(p, kind="train")


# ----------------------------------------------------------------------------- potmap + load()
def small_sequence() -> ScanSequence:
    angles = np.linspace(-1, 1, 5)
    scans = [Scan([i, 0.5 * i, 0.1 * i], angles, [1, 2, 30, 2, 1 + i], 30.0, time=0.5 * i)
             for i in range(4)]
    return ScanSequence(scans, source="synthetic", metadata={"world": {"seed": 3}})


class TestPotmapAndDispatch:
    def test_formats(self):
        assert FORMATS == ("carmen", "bhm-csv", "kitti", "carla", "potmap", "rosbag")

    def test_round_trip(self, tmp_path):
        seq = small_sequence()
        p = save_scans(tmp_path / "scans.npz", seq)
        for back in (load_scans(p), load(p), load(p, format="potmap")):
            assert isinstance(back, ScanSequence) and len(back) == 4
            np.testing.assert_array_equal(back.poses, seq.poses)
            np.testing.assert_array_equal(back.times, seq.times)
            for a, b in zip(seq, back, strict=True):
                np.testing.assert_array_equal(a.ranges, b.ranges)
                np.testing.assert_array_equal(a.angles, b.angles)
                assert a.max_range == b.max_range
            assert back.metadata == {"world": {"seed": 3}}
        assert detect_format(p) == "potmap"

    def test_kitti_round_trip(self, tmp_path):
        p = tmp_path / "k.npz"
        np.savez(p, **kitti_arrays())
        seq = load(p)
        back = load(save_scans(tmp_path / "k_potmap.npz", seq))
        np.testing.assert_array_equal(back[0].ranges, seq[0].ranges)
        assert back.metadata["format"] == "kitti-2d"

    def test_kernel_map_file(self, tmp_path):
        km = KernelMap([[0.0, 0.0]], [1.0], [5.0], [0.1])
        p = km.save(tmp_path / "km.npz")
        assert detect_format(p) == "potmap"
        back = load(p)
        assert isinstance(back, KernelParams) and back.n_kernels == 1

    def test_kernel_map_file_round_trip_is_exact(self, tmp_path):
        # io returns the saved arrays as data; the model built from them predicts like the
        # original, and like KernelMap.load (what io.load returned before it returned data)
        rng = np.random.default_rng(0)
        km = KernelMap(rng.uniform(-5, 5, (40, 2)), rng.uniform(0.5, 2, 40), rng.normal(size=40),
                       rng.uniform(0.01, 1, 40), 0.3, 0.2, 2.5, {"time": np.arange(40)})
        p = km.save(tmp_path / "km.npz")
        params = load(p)
        for name in ("hinges", "gammas", "weight_mean", "weight_var"):
            np.testing.assert_array_equal(getattr(params, name), getattr(km, name))
        assert (params.bias_mean, params.bias_var, params.cutoff) == (0.3, 0.2, 2.5)
        np.testing.assert_array_equal(params.extra["time"], km.extra["time"])
        X = rng.uniform(-6, 6, (500, 2))
        expected = km.predict_proba(X)
        np.testing.assert_array_equal(KernelMap.from_params(params).predict_proba(X), expected)
        np.testing.assert_array_equal(KernelMap.load(p).predict_proba(X), expected)
        from potmap.api import load_dataset

        built = load_dataset(p)
        assert isinstance(built, KernelMap)
        np.testing.assert_array_equal(built.predict_proba(X), expected)

    def test_kernel_params_say_how_to_predict(self):
        params = KernelParams([[0.0, 0.0]], [1.0], [5.0], [0.1])
        with pytest.raises(AttributeError, match=r"KernelMap\.from_params"):
            params.predict_proba([[0.0, 0.0]])
        with pytest.raises(ValidationError, match="gammas must be > 0"):
            KernelParams([[0.0, 0.0]], [0.0], [5.0], [0.1])
        with pytest.raises(ValidationError, match="params must be a KernelParams"):
            KernelMap.from_params({"hinges": [[0.0, 0.0]]})

    def test_explicit_format_overrides_extension(self, tmp_path):
        p = write(tmp_path / "scans.txt", CARMEN_LOG)
        with pytest.raises(FileFormatError, match=r"unknown file extension '\.txt'.*carmen"):
            load(p)
        assert len(load(p, format="carmen")) == 2
        assert len(load(p, format="CARMEN")) == 2

    def test_unknown_format_name(self, tmp_path):
        p = write(tmp_path / "a.log", CARMEN_LOG)
        with pytest.raises(ValidationError, match="format must be one of"):
            load(p, format="pcap")

    def test_potmap_takes_no_options(self, tmp_path):
        p = save_scans(tmp_path / "s.npz", small_sequence())
        with pytest.raises(ValidationError, match="no options"):
            load(p, max_range=3)

    def test_wrong_content_for_format(self, tmp_path):
        p = save_scans(tmp_path / "s.npz", small_sequence())
        with pytest.raises(FileFormatError, match="key 'pose_xyyaw' is missing"):
            load(p, format="kitti")
        csv = write(tmp_path / "a.csv", "0,1,2,1\n")
        with pytest.raises(FileFormatError, match="not an npz"):
            load(csv, format="carla")
        with pytest.raises(FileFormatError, match="line 1: not a CARMEN message"):
            load(csv, format="carmen")
        log = write(tmp_path / "a.log", CARMEN_LOG)
        with pytest.raises(FileFormatError, match="line 1: header has 1 columns"):
            load(log, format="bhm-csv")

    def test_foreign_potmap_kind(self, tmp_path):
        from potmap.io.atomic import save_npz

        p = save_npz(tmp_path / "o.npz", kind="something-else", version=1, meta={},
                     arrays={"a": np.zeros(2)})
        with pytest.raises(FileFormatError, match="'something-else'"):
            load(p)

    def test_corrupt_npz(self, tmp_path):
        p = save_scans(tmp_path / "s.npz", small_sequence())
        data = p.read_bytes()
        p.write_bytes(data[: len(data) // 2])
        with pytest.raises(FileFormatError, match=r"s\.npz"):
            load(p)

    def test_missing_and_directory(self, tmp_path):
        with pytest.raises(FileFormatError, match="no such file"):
            load(tmp_path / "missing.npz")
        with pytest.raises(FileFormatError, match="not a regular file"):
            load(tmp_path)

    def test_import_is_light(self):
        import subprocess
        import sys

        code = ("import sys, potmap.io; "
                "print(sorted(m for m in ('torch', 'matplotlib', 'scipy') if m in sys.modules))")
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                             check=True)
        assert "torch" not in out.stdout and "matplotlib" not in out.stdout


# ----------------------------------------------------------------------------- real data
def real(shared_data: Path, rel: str) -> Path:
    p = shared_data / rel
    if not p.exists():
        pytest.skip(f"{p} not found")
    return p


CARMEN_DIR = "radish-carmen-2d"
CARLA_DIR = "carla-pot-rss2020"


@pytest.mark.shared_data
class TestRealData:
    def test_freiburg_079(self, shared_data):
        p = real(shared_data, f"{CARMEN_DIR}/freiburg-079-corrected.log.gz")
        seq = load(p)
        assert len(seq) == 4791
        assert {s.n_beams for s in seq} == {360}
        assert seq.max_range == pytest.approx(81.91)
        np.testing.assert_array_equal(seq.times, np.arange(4791))
        assert 0.015 < seq.metadata["no_return_fraction"] < 0.03  # README: 2.1%
        lo = seq.poses.min(0)
        hi = seq.poses.max(0)
        assert 30 < hi[0] - lo[0] < 40 and 10 < hi[1] - lo[1] < 20  # README: 36 x 15 m

    def test_csail(self, shared_data):
        seq = load_carmen(real(shared_data, f"{CARMEN_DIR}/csail-corrected.log.gz"))
        assert len(seq) == 406 and {s.n_beams for s in seq} == {361}
        np.testing.assert_allclose(np.degrees(seq[0].angles[[0, 180, -1]]), [-90, 0, 90])
        assert seq.max_range == pytest.approx(81.91)

    def test_every_carmen_log_loads(self, shared_data):
        logs = sorted((shared_data / CARMEN_DIR).glob("*.log.gz"))
        if not logs:
            pytest.skip("no CARMEN logs")
        for p in logs:
            seq = load(p)
            assert len(seq) > 100, p
            assert seq.max_range > 30, p  # every file has a saturation value >= 32.77 m
            assert 0 < seq.metadata["no_return_fraction"] < 0.5, p

    def test_kitti(self, shared_data):
        seq = load(real(shared_data, "kitti-2011_09_26_drive_0013/kitti0013_2d_scans.npz"))
        assert len(seq) == 144 and seq[0].n_beams == 720
        assert seq.max_range == 80.0
        np.testing.assert_allclose(seq.times, np.arange(144) / 10)
        frac = np.mean([s.returned.mean() for s in seq])
        assert 0.95 < frac < 0.99  # README: 97% of bins hold a return
        assert len(seq.metadata["timestamps"]) == 144

    def test_carla_town1_params(self, shared_data):
        km = load(real(shared_data, f"{CARLA_DIR}/carla2d_full_auto.npz"))
        assert isinstance(km, KernelParams) and km.n_kernels == 92372
        assert np.median(km.gammas) == pytest.approx(0.16, abs=0.02)

    def test_carla_test_sets(self, shared_data):
        for name in ("carla2dtown1fullauto_test2k.npz", "carla2dtown2fullauto_test2k.npz"):
            pts = load(real(shared_data, f"{CARLA_DIR}/{name}"))
            assert isinstance(pts, LabelledPoints) and len(pts) == 2000
            assert pts.n_occupied == 1000

    @pytest.mark.parametrize("params, test, expected", [
        ("carla2d_full_auto.npz", "carla2dtown1fullauto_test2k.npz", 0.865),
        ("carla2dtown1town2_full_auto_SPARSE3a.npz", "carla2dtown2fullauto_test2k.npz", 0.888),
    ])
    def test_carla_auc_anchor(self, shared_data, params, test, expected):
        km = KernelMap.from_params(load_carla(real(shared_data, f"{CARLA_DIR}/{params}")))
        pts = load_carla(real(shared_data, f"{CARLA_DIR}/{test}"))
        p_occ = km.predict_proba(pts.X)[:, 1]
        # KernelMap truncates features at 3.5 lengthscales, the reference code does not
        assert auc(p_occ, pts.y) == pytest.approx(expected, abs=0.01)
