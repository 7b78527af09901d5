"""Map exports: ROS map_server PGM/YAML (round trip through a reader of the format), the
OccupancyGrid array, PNG and npz; atomic writes and parameter checks."""

from __future__ import annotations

import errno
import os
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

import potmap.io.atomic as atomic_mod
from potmap.errors import FileFormatError, PotmapError, ValidationError
from potmap.export import (
    MapRaster,
    export_map,
    load_occupancy_grid,
    load_raster,
    occupancy_grid,
    rasterize,
    read_ros_map,
    ros_map_image,
    unknown_mask,
    write_ros_map,
)
from potmap.io.atomic import save_npz
from potmap.models import KernelMap

AREA = (0.0, 0.0, 4.0, 4.0)
RES = 0.1


@pytest.fixture(scope="module")
def quadrant_map() -> KernelMap:
    """A 4 m x 4 m map: an obstacle only in the top-left quadrant (a disc around (1, 3)), free
    space elsewhere, no kernels in the bottom-right corner (P exactly 0.5) and very uncertain
    weights in the bottom-left corner (high std)."""
    s = np.arange(0.0, 4.0 + 1e-9, 0.25)
    gx, gy = np.meshgrid(s, s)
    H = np.column_stack([gx.ravel(), gy.ravel()])
    keep = ~((H[:, 0] > 2.9) & (H[:, 1] < 1.1))           # bottom-right: no kernels
    H = H[keep]
    occupied = np.hypot(H[:, 0] - 1.0, H[:, 1] - 3.0) <= 0.5
    uncertain = (H[:, 0] < 1.1) & (H[:, 1] < 1.1)          # bottom-left
    mean = np.where(occupied, 8.0, np.where(uncertain, -1.0, -8.0))
    var = np.where(uncertain, 100.0, 0.01)
    return KernelMap(H, np.full(len(H), 32.0), mean, var)


@pytest.fixture(scope="module")
def raster(quadrant_map) -> MapRaster:
    return rasterize(quadrant_map, resolution=RES, area=AREA)


def _expected_trinary(raster: MapRaster, occ=0.65, free=0.196, std_threshold=0.2) -> np.ndarray:
    p = raster.probability
    unk = unknown_mask(raster, std_threshold)
    return np.where(unk, -1, np.where(p > occ, 100, np.where(p < free, 0, -1))).astype(np.int8)


def _cell_centres(shape, origin, res):
    ny, nx = shape
    xs = origin[0] + (np.arange(nx) + 0.5) * res
    ys = origin[1] + (np.arange(ny) + 0.5) * res
    return np.meshgrid(xs, ys)


def _block_writes(monkeypatch, folder: Path) -> None:
    """Make ``folder`` read-only; as root (which ignores modes) also refuse temp files."""
    folder.chmod(0o555)
    probe = folder / ".probe"
    try:
        probe.write_bytes(b"")
    except PermissionError:
        return
    probe.unlink()

    def refuse(*args, **kwargs):
        raise PermissionError(errno.EACCES, "Permission denied", str(kwargs.get("dir", "")))

    monkeypatch.setattr(atomic_mod.tempfile, "mkstemp", refuse)


def test_fixture_map_has_the_intended_regions(raster):
    p, sd = raster.probability, raster.std
    gx, gy = _cell_centres(p.shape, raster.origin, RES)
    assert raster.origin == (0.0, 0.0) and p.shape == (40, 40)
    assert (p > 0.65).any() and ((p > 0.65) <= ((gx < 2) & (gy > 2))).all()
    assert (p[(gx > 3.5) & (gy < 0.5)] == 0.5).all()
    assert (sd[(gx < 0.5) & (gy < 0.5)] > 0.2).all()


# ---------------------------------------------------------------------------- PGM + YAML
def test_pgm_round_trip_keeps_orientation_and_origin(quadrant_map, raster, tmp_path):
    files = export_map(quadrant_map, tmp_path / "map", "pgm", resolution=RES, area=AREA)
    assert files == [tmp_path / "map.pgm", tmp_path / "map.yaml"]
    raw = (tmp_path / "map.pgm").read_bytes()
    assert raw.startswith(b"P5\n40 40\n255\n") and len(raw) == len(b"P5\n40 40\n255\n") + 1600

    grid, res, origin = read_ros_map(tmp_path / "map.yaml")
    assert grid.dtype == np.int8 and grid.shape == (40, 40)
    assert res == RES and origin == (0.0, 0.0, 0.0)
    # the obstacle comes back in the top-left quadrant, in world coordinates
    gx, gy = _cell_centres(grid.shape, origin, res)
    occ = grid == 100
    assert occ.any() and (gx[occ] < 2).all() and (gy[occ] > 2).all()
    i, j = int((3.0 - origin[1]) / res), int((1.0 - origin[0]) / res)
    assert grid[i, j] == 100                                 # the cell holding (1, 3)
    # image row 0 is the top: the obstacle's pixels lie in the upper-left of the picture
    img = np.frombuffer(raw[len(b"P5\n40 40\n255\n"):], np.uint8).reshape(40, 40)
    assert img[39 - i, j] == 0
    rows, cols = np.nonzero(img == 0)
    assert (rows < 20).all() and (cols < 20).all()
    # cell by cell what the thresholds and the unknown rule say
    np.testing.assert_array_equal(grid, _expected_trinary(raster))
    assert set(np.unique(img).tolist()) == {0, 205, 254}
    # unknown: bottom-right (P exactly 0.5) and bottom-left (high std)
    assert (grid[(gx > 3.5) & (gy < 0.5)] == -1).all()
    assert (grid[(gx < 0.5) & (gy < 0.5)] == -1).all()


def test_yaml_names_its_image_relative_to_itself(quadrant_map, tmp_path):
    files = export_map(quadrant_map, tmp_path / "sub" / "floor.pgm", "pgm", resolution=0.2,
                       area=AREA)
    assert [f.name for f in files] == ["floor.pgm", "floor.yaml"]
    text = files[1].read_text()
    assert "image: floor.pgm\n" in text and str(tmp_path) not in text
    for key in ("resolution: 0.2", "origin: [0.0, 0.0, 0.0]", "negate: 0",
                "occupied_thresh: 0.65", "free_thresh: 0.196", "mode: trinary"):
        assert key in text
    moved = tmp_path / "elsewhere"
    shutil.copytree(tmp_path / "sub", moved)
    shutil.rmtree(tmp_path / "sub")
    grid, res, _ = read_ros_map(moved / "floor.yaml")
    assert grid.shape == (20, 20) and res == 0.2


def test_negate_inverts_pixels_not_occupancy(quadrant_map, raster, tmp_path):
    f0 = write_ros_map(raster, tmp_path / "a")
    f1 = write_ros_map(raster, tmp_path / "b", negate=True)
    a, b = f0[0].read_bytes(), f1[0].read_bytes()
    hdr = len(b"P5\n40 40\n255\n")
    np.testing.assert_array_equal(np.frombuffer(a[hdr:], np.uint8),
                                  255 - np.frombuffer(b[hdr:], np.uint8))
    assert "negate: 1" in f1[1].read_text()
    np.testing.assert_array_equal(read_ros_map(f0[1])[0], read_ros_map(f1[1])[0])


def test_custom_thresholds_still_read_unknown_as_unknown(raster, tmp_path):
    # with free_thresh 0.3, map_saver's grey 205 (occupancy 0.196) would read as free
    files = write_ros_map(raster, tmp_path / "t", occupied_thresh=0.8, free_thresh=0.3)
    grid, _, _ = read_ros_map(files[1])
    np.testing.assert_array_equal(grid, _expected_trinary(raster, occ=0.8, free=0.3))
    with pytest.raises(ValidationError, match="no pixel value"):
        write_ros_map(raster, tmp_path / "u", occupied_thresh=0.5, free_thresh=0.499)


def test_scale_mode_round_trip(raster, tmp_path):
    files = write_ros_map(raster, tmp_path / "s", mode="scale")
    assert [f.name for f in files] == ["s.png", "s.yaml"]
    assert "mode: scale" in files[1].read_text()
    from PIL import Image

    with Image.open(files[0]) as im:
        assert im.mode == "RGBA"
        pix = np.asarray(im)
    unk = unknown_mask(raster)
    np.testing.assert_array_equal(pix[::-1, :, 3] == 0, unk)   # unknown = transparent
    grey = pix[::-1, :, 0].astype(float)
    occ_q = (255.0 - grey) / 255.0                              # map_server's formula
    assert np.abs(occ_q - raster.probability)[~unk].max() <= 0.5 / 255 + 1e-12
    ratio = (occ_q - 0.196) / (0.65 - 0.196)
    expect = np.where(occ_q > 0.65, 100, np.where(occ_q < 0.196, 0,
                                                  (1 + 98 * ratio).astype(int)))
    expect = np.where(unk, -1, expect)
    grid, _, _ = read_ros_map(files[1])
    np.testing.assert_array_equal(grid, expect)
    assert ((grid > 0) & (grid < 100)).any()                    # a real grey scale
    # Nav2's loader: rint(100 ratio) in between, the same unknown cells
    nav2, _, _ = read_ros_map(files[1], loader="nav2")
    expect2 = np.where(occ_q > 0.65, 100, np.where(occ_q < 0.196, 0, np.rint(100 * ratio)))
    np.testing.assert_array_equal(nav2, np.where(unk, -1, expect2))


def test_ros_map_image_flips_rows():
    r = MapRaster(np.array([[0.9, 0.1], [0.5, 0.3]]), np.zeros((2, 2)), 1.0, (0.0, 0.0))
    np.testing.assert_array_equal(ros_map_image(r), [[205, 205], [0, 254]])


def test_reader_follows_map_server_rules(tmp_path):
    # a hand-written map: comments in the PGM header and the YAML, absolute image path
    img = np.array([[0, 128, 254], [10, 205, 255]], np.uint8)   # image rows, top first
    pgm = tmp_path / "hand.pgm"
    pgm.write_bytes(b"P5\n# CREATOR: test\n3 2\n255\n" + img.tobytes())
    yml = tmp_path / "hand.yaml"
    yml.write_text(f"# a map\nimage: {pgm}\nresolution: 0.5  # m/pixel\n"
                   "origin: [-1.5, 2.0, 0.0]\nnegate: 0\noccupied_thresh: 0.65\n"
                   "free_thresh: 0.196\n")
    grid, res, origin = read_ros_map(yml)
    assert res == 0.5 and origin == (-1.5, 2.0, 0.0)
    # bottom image row first; occ = (255 - x) / 255
    np.testing.assert_array_equal(grid, [[100, -1, 0], [100, -1, 0]])
    # the same through the fallback parser (no PyYAML)
    import potmap.export as ex

    saved = sys.modules.get("yaml")
    sys.modules["yaml"] = None  # type: ignore[assignment]
    try:
        assert ex._load_flat_yaml(yml.read_text())["origin"] == [-1.5, 2.0, 0.0]
        np.testing.assert_array_equal(read_ros_map(yml)[0], grid)
    finally:
        if saved is None:
            del sys.modules["yaml"]
        else:
            sys.modules["yaml"] = saved
    yml.write_text("image: hand.pgm\nresolution: 0.5\nnegate: 0\n")
    with pytest.raises(FileFormatError, match="'origin'"):
        read_ros_map(yml)


# ---------------------------------------------------------------------------- OccupancyGrid
def test_occupancy_grid_layout_and_unknown(quadrant_map, raster, tmp_path):
    g = occupancy_grid(quadrant_map, resolution=RES, area=AREA)
    assert g.data.dtype == np.int8 and g.data.shape == (1600,)
    assert (g.width, g.height, g.resolution, g.origin) == (40, 40, RES, (0.0, 0.0, 0.0))
    assert set(np.unique(g.data)) <= set(range(-1, 101))
    unk = unknown_mask(raster, 0.2)
    expect = np.where(unk, -1, np.rint(100 * raster.probability)).astype(np.int8)
    np.testing.assert_array_equal(g.as_2d(), expect)
    # data[0] is the cell at the origin (lower-left): here in the high-std corner
    assert g.data[0] == -1 and g.cell_of(0.05, 0.05) == (0, 0)
    i, j = g.cell_of(1.0, 3.0)
    assert g.data[i * g.width + j] == 100
    # high std is what makes the bottom-left unknown
    gx, gy = _cell_centres((40, 40), (0, 0), RES)
    corner = (gx < 0.5) & (gy < 0.5)
    assert (g.as_2d()[corner] == -1).all()
    loose = occupancy_grid(raster, std_threshold=None)
    assert (loose.as_2d()[corner] >= 0).all()
    assert (loose.as_2d()[(gx > 3.5) & (gy < 0.5)] == -1).all()   # P == 0.5 stays unknown
    # the grid file
    files = export_map(quadrant_map, tmp_path / "grid", "grid", resolution=RES, area=AREA)
    assert files == [tmp_path / "grid.npz"]
    back = load_occupancy_grid(files[0])
    np.testing.assert_array_equal(back.data, g.data)
    assert (back.width, back.height, back.origin) == (40, 40, (0.0, 0.0, 0.0))


# ---------------------------------------------------------------------------- png and npz
def test_npz_and_png_exports(quadrant_map, raster, tmp_path):
    f = export_map(quadrant_map, tmp_path / "r", "npz", resolution=RES, area=AREA)
    assert f == [tmp_path / "r.npz"]
    back = load_raster(f[0])
    np.testing.assert_array_equal(back.probability, raster.probability)
    np.testing.assert_array_equal(back.std, raster.std)
    assert back.resolution == RES and back.origin == (0.0, 0.0)
    save_npz(tmp_path / "old.npz", kind="occupancy-raster", version=0, meta={}, arrays={})
    with pytest.raises(FileFormatError, match="version 0"):
        load_raster(tmp_path / "old.npz")

    png = export_map(quadrant_map, tmp_path / "p.png", "png", resolution=RES, area=AREA)
    assert png == [tmp_path / "p.png"]
    assert png[0].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    from potmap.export import write_png

    plain = write_png(raster, tmp_path / "plain.png", colorbar=False)
    from PIL import Image

    with Image.open(plain) as im:
        assert im.size == (40, 40)


# ---------------------------------------------------------------------------- faults
@pytest.mark.parametrize("fmt", ["pgm", "png", "npz", "grid"])
def test_read_only_folder_clear_error_no_files(quadrant_map, tmp_path, monkeypatch, fmt):
    out = tmp_path / "ro"
    out.mkdir()
    _block_writes(monkeypatch, out)
    try:
        with pytest.raises(PotmapError, match="cannot write .*ro"):
            export_map(quadrant_map, out / "map", fmt, resolution=0.2, area=AREA)
    finally:
        out.chmod(0o755)
    assert list(out.iterdir()) == []


def test_failure_midway_keeps_old_files_and_leaves_no_strays(quadrant_map, tmp_path,
                                                              monkeypatch):
    old = export_map(quadrant_map, tmp_path / "map", "pgm", resolution=0.2, area=AREA)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    import potmap.export.ros as ex  # write_ros_map looks _write_pgm up there

    def full(tmp, img):
        Path(tmp).write_bytes(b"P5\n")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(ex, "_write_pgm", full)
    with pytest.raises(PotmapError, match="No space left"):
        export_map(quadrant_map, tmp_path / "map", "pgm", resolution=0.1, area=AREA)
    with pytest.raises(PotmapError, match=r"new\.pgm"):
        export_map(quadrant_map, tmp_path / "new", "pgm", resolution=0.1, area=AREA)
    monkeypatch.undo()
    after = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    assert after == before and [p.name for p in old] == ["map.pgm", "map.yaml"]

    # the YAML fails after the image went into place: the new image is removed again
    real_replace = os.replace

    def replace(src, dst):
        if str(dst).endswith(".yaml"):
            raise OSError(errno.EIO, "Input/output error")
        return real_replace(src, dst)

    monkeypatch.setattr(atomic_mod.os, "replace", replace)
    with pytest.raises(PotmapError, match=r"new2\.yaml"):
        export_map(quadrant_map, tmp_path / "deep" / "new2", "pgm", resolution=0.1, area=AREA)
    monkeypatch.undo()
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before


@pytest.mark.parametrize("kwargs, names", [
    ({"format": "jpg"}, ["format", "'jpg'", "pgm"]),
    ({"mode": "raw"}, ["mode", "'raw'", "trinary"]),
    ({"resolution": -1.0}, ["resolution", "-1.0", "> 0"]),
    ({"resolution": "fine"}, ["resolution", "'fine'", "number"]),
    ({"area": (0, 0, -1, 4)}, ["area", "xmax > xmin"]),
    ({"area": (0, 0, 4)}, ["area", "four"]),
    ({"std_threshold": -0.1}, ["std_threshold", "-0.1", ">= 0"]),
    ({"occupied_thresh": 1.2}, ["occupied_thresh", "1.2", "< 1"]),
    ({"free_thresh": 0.7}, ["free_thresh", "0.7", "occupied_thresh"]),
])
def test_bad_parameters_name_parameter_value_allowed(quadrant_map, tmp_path, kwargs, names):
    with pytest.raises(ValidationError) as err:
        export_map(quadrant_map, tmp_path / "m", **kwargs)
    for n in names:
        assert n in str(err.value)
    assert list(tmp_path.iterdir()) == []


def test_fitted_bhm_export_round_trip(tmp_path):
    from potmap.api import fit_dataset
    from potmap.sim import simulate

    model = fit_dataset(simulate("indoor", n_scans=20, seed=0), "bhm")
    files = export_map(model, tmp_path / "indoor", "pgm", resolution=0.1)
    grid, res, origin = read_ros_map(files[1])
    r = rasterize(model, resolution=0.1)
    assert origin[:2] == r.origin and res == 0.1 and grid.shape == r.probability.shape
    np.testing.assert_array_equal(grid, _expected_trinary(r))
    assert (grid == 100).sum() > 50 and (grid == 0).sum() > 500 and (grid == -1).any()
