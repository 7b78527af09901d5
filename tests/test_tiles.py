"""Tile store: same predictions as the single kernel map (tile borders included), only the
tiles a query needs are read, idempotent resume, atomic commits, format checks."""

from __future__ import annotations

import errno
import json
import shutil

import numpy as np
import pytest

import potmap.io.atomic as atomic_mod
from potmap.errors import FileFormatError, PotmapError, ValidationError
from potmap.features import gamma_to_lengthscale
from potmap.io.atomic import load_npz, save_npz
from potmap.mapping import TileInfo, TileStore
from potmap.mapping.tiles import MANIFEST
from potmap.models import KernelMap

TILE = 5.0


@pytest.fixture(scope="module")
def random_map() -> KernelMap:
    """Kernels of mixed widths (radius 0.35..1.75 m) over 4 x 4 tiles of 5 m, many of them
    reaching across tile borders; a bias; per-kernel time and scan ids (10 scans)."""
    rng = np.random.default_rng(0)
    m = 600
    H = rng.uniform(-10, 10, (m, 2))
    H[:40, 0] = rng.choice([-5.0, 0.0, 5.0], 40)               # hinges exactly on borders
    gammas = rng.uniform(2.0, 50.0, m)
    return KernelMap(H, gammas, rng.normal(0, 3, m), rng.uniform(0.01, 2, m), 0.3, 0.2,
                     extra={"time": rng.uniform(0, 100, m), "scan": np.arange(m) % 10})


def _border_points(rng) -> np.ndarray:
    u = rng.uniform(-11, 11, 400)
    b = rng.choice([-5.0, 0.0, 5.0], 400)
    eps = rng.choice([0.0, 1e-9, -1e-9, 0.3, -0.3], 400)
    corners = np.array([[x, y] for x in (-5.0, 0.0, 5.0) for y in (-5.0, 0.0, 5.0)])
    return np.r_[np.column_stack([b + eps, u]), np.column_stack([u, b + eps]), corners]


def _points(seed=1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.r_[rng.uniform(-12, 12, (3000, 2)), _border_points(rng)]


def _fill(store: TileStore, km: KernelMap, scans=range(10)) -> None:
    scan = km.extra["scan"]
    for s in scans:
        store.add(km.select(scan == s), scan_ids=[s])


def test_predictions_equal_the_single_map_everywhere(random_map, tmp_path):
    store = TileStore(tmp_path / "s", tile_size=TILE)
    _fill(store, random_map)
    assert len(store) == len(random_map) and store.done_scans() == frozenset(range(10))
    tiles = store.tiles()
    assert {t.index for t in tiles} == {(i, j) for i in range(-2, 2) for j in range(-2, 2)}
    assert all(isinstance(t, TileInfo) for t in tiles)
    assert sum(t.n_kernels for t in tiles) == len(random_map)
    X = np.r_[_points(), [[60.0, 0.0], [500.0, 500.0]]]
    # the store predicts like its kernels with the prior where none reaches (the background)
    whole = random_map.with_background()
    m1, v1 = whole.predict_logit(X)
    fresh = TileStore(tmp_path / "s")                       # reopened from disk
    m2, v2 = fresh.predict_logit(X)
    np.testing.assert_allclose(m2, m1, rtol=0, atol=1e-12)
    np.testing.assert_allclose(v2, v1, rtol=0, atol=1e-10)
    assert (v2[-2:] > 1.7).all()
    np.testing.assert_allclose(fresh.predict_proba(X), whole.predict_proba(X), rtol=0,
                               atol=1e-12)
    # the border really matters: tiles alone (no neighbours) would predict differently
    own = np.floor(X / TILE)
    for t in tiles[:3]:
        sel = (own == t.index).all(1)
        alone = fresh._load_tile(t).predict_logit(X[sel])[0] + random_map.bias_mean
        assert np.abs(alone - m1[sel]).max() > 1e-3
    # to_kernel_map: everything, or what reaches an area
    whole = fresh.to_kernel_map()
    assert len(whole) == len(random_map) and set(whole.extra) == {"time", "scan"}
    np.testing.assert_allclose(whole.predict_logit(X)[0], m1, rtol=0, atol=1e-12)
    part = fresh.to_kernel_map(area=(-1.0, -1.0, 1.0, 1.0))
    inside = X[(np.abs(X) <= 1.0).all(1)]
    assert len(part) < len(random_map) / 4
    np.testing.assert_allclose(part.predict_logit(inside)[0], random_map.predict_logit(inside)[0],
                               rtol=0, atol=1e-12)


def test_only_the_needed_tiles_are_read(tmp_path):
    # hinges every 0.5 m over [0, 40)^2, radius 3.5 * 0.25 = 0.875 m; 4 tiles of 20 m. A query
    # reads the tiles whose kernels reach it, and those with kernels within 9 m of it (which
    # decide where the background prior is: 2 x 3.5 lengthscales of 1 m, and a 2 m spacing)
    s = np.arange(0.0, 40.0, 0.5)
    gx, gy = np.meshgrid(s, s)
    H = np.column_stack([gx.ravel(), gy.ravel()])
    km = KernelMap(H, np.full(len(H), 8.0), np.ones(len(H)), np.full(len(H), 0.1))
    assert gamma_to_lengthscale(8.0) * km.cutoff == pytest.approx(0.875)
    TileStore(tmp_path / "s", tile_size=20.0).add(km, scan_ids=0)
    store = TileStore(tmp_path / "s", cache_tiles=0)
    assert len(store.tiles()) == 4

    def loads(points) -> int:
        before = store.tile_loads
        p = store.predict_proba(points)
        np.testing.assert_allclose(p, km.with_background().predict_proba(points), rtol=0,
                                   atol=1e-12)
        return store.tile_loads - before

    assert loads([[10.0, 10.0]]) == 1 + 1           # middle of a tile
    assert loads([[10.0, 10.5]]) == 1 + 1           # 9.5 m from the next tile's hinges
    assert loads([[10.0, 18.9]]) == 1 + 2           # 1.1 m: only the background reads it
    assert loads([[10.0, 19.5]]) == 2 + 2           # 0.5 m: its kernels reach across
    assert loads([[19.9, 19.9]]) == 4 + 4           # the corner of four tiles
    assert loads([[400.0, 400.0]]) == 0             # far outside: no tile at all
    assert loads(np.empty((0, 2))) == 0
    assert loads([[2.5, 2.5], [7.5, 7.5]]) == 2
    cached = TileStore(tmp_path / "s", cache_tiles=8)
    cached.predict_proba([[2.5, 2.5]])
    cached.predict_proba([[2.5, 2.6]])
    assert cached.tile_loads == 1


def test_resume_is_idempotent(random_map, tmp_path):
    path = tmp_path / "s"
    store = TileStore(path, tile_size=TILE)
    _fill(store, random_map, scans=range(5))                # a run interrupted after 5 scans
    n5 = len(store)
    files5 = sorted(p.name for p in (path / "tiles").iterdir())
    resumed = TileStore(path)
    assert resumed.done_scans() == frozenset(range(5))
    for s in range(5):                                      # the same scans again: no-ops
        assert resumed.add(random_map.select(random_map.extra["scan"] == s), scan_ids=s) == 0
    assert len(resumed) == n5 and sorted(p.name for p in (path / "tiles").iterdir()) == files5
    # the whole map again, with per-kernel scan ids: only scans 5..9 are added
    added = resumed.add(random_map)
    assert added == len(random_map) - n5 and len(resumed) == len(random_map)
    assert resumed.add(random_map) == 0
    X = _points(2)
    np.testing.assert_allclose(TileStore(path).predict_logit(X)[0],
                               random_map.predict_logit(X)[0], rtol=0, atol=1e-12)
    # without per-kernel ids a map mixing done and new scans is ambiguous
    plain = KernelMap(random_map.hinges[:5], random_map.gammas[:5], random_map.weight_mean[:5],
                      random_map.weight_var[:5], 0.3, 0.2,
                      extra={"time": random_map.extra["time"][:5],
                             "scan": np.full(5, 99)})
    plain.extra.pop("scan")
    with pytest.raises(ValidationError, match="already done"):
        resumed.add(plain, scan_ids=[3, 42])


def test_interrupted_add_leaves_the_store_as_it_was(random_map, tmp_path, monkeypatch):
    path = tmp_path / "s"
    store = TileStore(path, tile_size=TILE)
    _fill(store, random_map, scans=range(3))
    manifest = (path / MANIFEST).read_text()
    files = sorted(p.name for p in (path / "tiles").iterdir())

    def killed(state):
        raise KeyboardInterrupt

    monkeypatch.setattr(TileStore, "_write_manifest", lambda self, state: killed(state))
    with pytest.raises(KeyboardInterrupt):
        store.add(random_map.select(random_map.extra["scan"] == 3), scan_ids=3)
    monkeypatch.undo()
    assert (path / MANIFEST).read_text() == manifest
    assert sorted(p.name for p in (path / "tiles").iterdir()) == files
    assert 3 not in TileStore(path).done_scans()
    # a hard kill leaves unreferenced new tile files: ignored, then swept by the next add
    t = store.tiles()[0]
    orphan = path / "tiles" / f"tile_{t.index[0]}_{t.index[1]}_g99.npz"
    shutil.copy(path / t.file, orphan)
    (path / "tiles" / ".tile_0_0_g99.npz.abc.tmp").write_bytes(b"partial")
    again = TileStore(path)
    X = _points(3)
    np.testing.assert_allclose(again.predict_logit(X)[0],
                               random_map.select(random_map.extra["scan"] < 3)
                               .predict_logit(X)[0], rtol=0, atol=1e-12)
    _fill(again, random_map, scans=range(3, 10))
    assert not orphan.exists() and not any(p.name.endswith(".tmp")
                                           for p in (path / "tiles").iterdir())
    np.testing.assert_allclose(TileStore(path).predict_logit(X)[0],
                               random_map.predict_logit(X)[0], rtol=0, atol=1e-12)


def test_full_disk_clear_error_nothing_half_written(random_map, tmp_path, monkeypatch):
    path = tmp_path / "s"
    store = TileStore(path, tile_size=TILE)
    _fill(store, random_map, scans=range(2))
    snapshot = {p.relative_to(path): p.read_bytes() for p in path.rglob("*") if p.is_file()}
    calls = {"n": 0}
    real_fsync = atomic_mod.os.fsync

    def fsync(fd):
        calls["n"] += 1
        if calls["n"] == 3:                                  # the third file of this add
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_fsync(fd)

    monkeypatch.setattr(atomic_mod.os, "fsync", fsync)
    with pytest.raises(PotmapError, match=r"No space left on device.*unchanged") as err:
        store.add(random_map.select(random_map.extra["scan"] == 2), scan_ids=2)
    assert str(path) in str(err.value)
    monkeypatch.undo()
    after = {p.relative_to(path): p.read_bytes() for p in path.rglob("*") if p.is_file()}
    assert after == snapshot
    assert store.done_scans() == frozenset({0, 1})
    assert store.add(random_map.select(random_map.extra["scan"] == 2), scan_ids=2) > 0


def test_read_only_store(random_map, tmp_path, monkeypatch):
    path = tmp_path / "s"
    store = TileStore(path, tile_size=TILE)
    _fill(store, random_map, scans=range(2))
    X = _points(4)
    expect = store.predict_logit(X)[0]
    for d in (path, path / "tiles"):
        d.chmod(0o555)
    probe = path / ".probe"
    try:
        probe.write_bytes(b"")
        probe.unlink()
        as_root = True
    except PermissionError:
        as_root = False
    if as_root:                                              # root ignores file modes
        def refuse(*args, **kwargs):
            raise PermissionError(errno.EACCES, "Permission denied")

        monkeypatch.setattr(atomic_mod.tempfile, "mkstemp", refuse)
    try:
        ro = TileStore(path)
        np.testing.assert_array_equal(ro.predict_logit(X)[0], expect)   # reading works
        with pytest.raises(PotmapError, match="Permission denied.*unchanged") as err:
            ro.add(random_map.select(random_map.extra["scan"] == 5), scan_ids=5)
        assert str(path) in str(err.value)
        with pytest.raises(PotmapError, match="cannot create the tile store"):
            TileStore(path / "tiles" / "new" / "store")
        assert not (path / "tiles" / "new").exists()
    finally:
        for d in (path, path / "tiles"):
            d.chmod(0o755)
    assert TileStore(path).done_scans() == frozenset({0, 1})


def test_format_versions_are_checked(random_map, tmp_path):
    path = tmp_path / "s"
    store = TileStore(path, tile_size=TILE)
    _fill(store, random_map, scans=range(1))
    doc = json.loads((path / MANIFEST).read_text())
    good = json.dumps(doc)
    doc["version"] = 0
    (path / MANIFEST).write_text(json.dumps(doc))
    with pytest.raises(FileFormatError, match="version 0 is not supported"):
        TileStore(path)
    (path / MANIFEST).write_text(json.dumps({"kind": "something-else", "version": 1}))
    with pytest.raises(FileFormatError, match="expected a potmap 'potmap-tile-store'"):
        TileStore(path)
    (path / MANIFEST).write_text("{not json")
    with pytest.raises(FileFormatError, match="corrupt"):
        TileStore(path)
    (path / MANIFEST).write_text(good)
    # a tile written by an older format version
    t = store.tiles()[0]
    meta, arr = load_npz(path / t.file, kind="kernel-map-tile", versions=(1,))
    save_npz(path / t.file, kind="kernel-map-tile", version=0, meta=meta, arrays=arr)
    lo, hi = np.array(t.bounds[:2]), np.array(t.bounds[2:])
    with pytest.raises(FileFormatError, match="version 0"):
        TileStore(path).predict_proba([(lo + hi) / 2])
    (path / t.file).unlink()
    with pytest.raises(FileFormatError, match="missing"):
        TileStore(path).predict_proba([(lo + hi) / 2])


def test_parameters_and_compatibility(random_map, tmp_path):
    store = TileStore(tmp_path / "s", tile_size=TILE)
    with pytest.raises(ValidationError, match="tile_size=10.0 does not match"):
        TileStore(tmp_path / "s", tile_size=10.0)
    with pytest.raises(ValidationError, match="tile_size must be > 0"):
        TileStore(tmp_path / "t", tile_size=0)
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("x")
    with pytest.raises(FileFormatError, match="not a tile store"):
        TileStore(tmp_path / "other")
    store.add(random_map.select(random_map.extra["scan"] == 0), scan_ids=0)
    one = random_map.select(random_map.extra["scan"] == 1)
    wide = KernelMap(one.hinges, one.gammas, one.weight_mean, one.weight_var, 0.3, 0.2,
                     cutoff=5.0, extra=one.extra)
    with pytest.raises(ValidationError, match="cutoff=5.0 .* allowed: 3.5"):
        store.add(wide, scan_ids=1)
    with pytest.raises(ValidationError, match="extra keys"):
        store.add(KernelMap(one.hinges, one.gammas, one.weight_mean, one.weight_var, 0.3, 0.2),
                  scan_ids=1)
    with pytest.raises(ValidationError, match="scan ids must be integers or strings"):
        store.add(one, scan_ids=[1.5])
    with pytest.raises(ValidationError, match="KernelMap"):
        store.add("not a map", scan_ids=1)
    assert store.done_scans() == frozenset({0})
    other = TileStore(tmp_path / "s")                       # a second writer
    other.add(one, scan_ids=1)
    with pytest.raises(PotmapError, match="changed on disk"):
        store.add(random_map.select(random_map.extra["scan"] == 2), scan_ids=2)
    store.refresh()
    assert store.done_scans() == frozenset({0, 1})
    assert store.add(random_map.select(random_map.extra["scan"] == 2), scan_ids=2) > 0
    empty = TileStore(tmp_path / "e")
    assert empty.tile_size == 50.0 and len(empty.to_kernel_map()) == 0
    assert empty.predict_proba([[0.0, 0.0]])[0, 1] == 0.5


def test_fitted_bhm_through_the_store_and_export(tmp_path):
    from potmap.api import fit_dataset
    from potmap.export import export_map, read_ros_map
    from potmap.sim import simulate

    km = fit_dataset(simulate("indoor", n_scans=20, seed=0), "bhm").to_kernel_map()
    store = TileStore(tmp_path / "s", tile_size=4.0)
    halves = np.arange(len(km)) % 2
    store.add(km.select(halves == 0), scan_ids="a")
    store.add(km.select(halves == 1), scan_ids="b")
    assert store.add(km.select(halves == 1), scan_ids="b") == 0
    assert store.done_scans() == frozenset({"a", "b"})
    x0, y0, x1, y1 = km.bounds()
    g = np.mgrid[x0:x1:0.07, y0:y1:0.07].reshape(2, -1).T
    np.testing.assert_allclose(store.predict_logit(g)[0], km.predict_logit(g)[0], rtol=0,
                               atol=1e-12)
    a = export_map(km, tmp_path / "single", "pgm", resolution=0.1)
    b = export_map(TileStore(tmp_path / "s"), tmp_path / "tiled", "pgm", resolution=0.1)
    assert a[0].read_bytes() == b[0].read_bytes()
    np.testing.assert_array_equal(read_ros_map(a[1])[0], read_ros_map(b[1])[0])
