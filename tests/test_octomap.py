"""OctoMapBaseline: the OctoMap occupancy-grid baseline (needs the optional octomap binding)."""

from __future__ import annotations

import importlib
import pickle
import sys

import numpy as np
import pytest

from potmap.data import Scan, ScanSequence
from potmap.errors import NotFittedError, ValidationError
from potmap.models.octomap import OctoMapBaseline

HALF = 5.05  # room walls at x, y = +-5.05: in the middle of a 0.1 m cell, away from cell edges
N_BEAMS = 360
ANGLES = np.linspace(-np.pi, np.pi, N_BEAMS, endpoint=False)


@pytest.fixture
def octomap():
    return pytest.importorskip("octomap")


def room_ranges(pose, angles=ANGLES, half=HALF):
    """Exact ranges from ``pose`` to the walls of the square room ``[-half, half]^2``."""
    x, y, theta = pose
    a = angles + theta
    c, s = np.cos(a), np.sin(a)
    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.where(c > 0, (half - x) / c, np.where(c < 0, (-half - x) / c, np.inf))
        ty = np.where(s > 0, (half - y) / s, np.where(s < 0, (-half - y) / s, np.inf))
    return np.minimum(tx, ty)


def room_scans(poses=((0.0, 0.0, 0.0), (1.0, -0.5, 0.3), (-1.2, 0.8, -1.0), (0.4, 1.1, 2.0))):
    return ScanSequence([Scan(p, ANGLES, room_ranges(p), max_range=20.0, time=i)
                         for i, p in enumerate(poses)], source="synthetic room")


def wall_points(t=np.linspace(-1.5, 1.5, 31)):
    """Points on the central part of the four walls."""
    h = np.full_like(t, HALF)
    return np.vstack([np.column_stack([h, t]), np.column_stack([-h, t]),
                      np.column_stack([t, h]), np.column_stack([t, -h])])


def grid(lo, hi, n):
    g = np.linspace(lo, hi, n)
    xx, yy = np.meshgrid(g, g)
    return np.column_stack([xx.ravel(), yy.ravel()])


def test_room_walls_occupied_interior_free_outside_unknown(octomap):
    m = OctoMapBaseline(resolution=0.1).fit(room_scans())
    assert m.n_scans_ == 4
    assert m.n_leaves_ > 0 and m.n_nodes_ >= m.n_leaves_
    assert m.z_ == pytest.approx(0.05)

    walls = m.predict_proba(wall_points())
    assert walls.shape == (124, 2)
    assert (walls[:, 1] > 0.5).all()
    np.testing.assert_allclose(walls.sum(axis=1), 1.0)

    middle = m.predict_proba(grid(-3.0, 3.0, 41))[:, 1]
    assert (middle < 0.5).all()

    outside = np.vstack([grid(6.0, 9.0, 7), grid(-9.0, -6.0, 7), [[0.0, 7.5], [1e4, -1e4]]])
    np.testing.assert_array_equal(m.predict_proba(outside)[:, 1], 0.5)


def test_unknown_value_is_used_for_unobserved_cells(octomap):
    m = OctoMapBaseline(unknown=0.2).fit(room_scans())
    np.testing.assert_array_equal(m.predict_proba([[8.0, 8.0], [-7.0, 0.0]]),
                                  [[0.8, 0.2], [0.8, 0.2]])


def test_probabilities_follow_octomap_log_odds_and_clamping(octomap):
    # one scan: a hit cell has prob_hit, a crossed cell prob_miss
    scan = room_scans()[0]
    m = OctoMapBaseline(prob_hit=0.8, prob_miss=0.3).fit([scan])
    assert m.predict_proba([[HALF, 0.0]])[0, 1] == pytest.approx(0.8, abs=1e-6)
    assert m.predict_proba([[1.0, 0.0]])[0, 1] == pytest.approx(0.3, abs=1e-6)
    # many identical scans: clamped at the thresholds
    m = OctoMapBaseline(clamping_thresh_min=0.2, clamping_thresh_max=0.9).fit([scan] * 30)
    assert m.predict_proba([[HALF, 0.0]])[0, 1] == pytest.approx(0.9, abs=1e-6)
    assert m.predict_proba([[1.0, 0.0]])[0, 1] == pytest.approx(0.2, abs=1e-6)


def test_defaults_match_the_binding(octomap):
    tree = octomap.OcTree(0.1)
    m = OctoMapBaseline()
    assert m.prob_hit == pytest.approx(tree.getProbHit(), abs=1e-6)
    assert m.prob_miss == pytest.approx(tree.getProbMiss(), abs=1e-6)
    assert m.clamping_thresh_min == pytest.approx(tree.getClampingThresMin(), abs=1e-6)
    assert m.clamping_thresh_max == pytest.approx(tree.getClampingThresMax(), abs=1e-6)
    m.fit(room_scans()[:1])
    assert m.tree_.getResolution() == pytest.approx(0.1)


def test_partial_fit_equals_fit(octomap):
    scans = room_scans()
    full = OctoMapBaseline(resolution=0.1).fit(scans)
    inc = OctoMapBaseline(resolution=0.1)
    for s in scans:
        assert inc.partial_fit(s) is inc
    assert inc.n_scans_ == full.n_scans_ == len(scans)
    assert inc.n_nodes_ == full.n_nodes_
    X = grid(-6.0, 6.0, 121)
    np.testing.assert_array_equal(inc.predict_proba(X), full.predict_proba(X))
    # fit restarts the map; partial_fit continues it
    again = OctoMapBaseline().fit(scans[:2]).fit(scans[2:])
    np.testing.assert_array_equal(again.predict_proba(X),
                                  OctoMapBaseline().fit(scans[2:]).predict_proba(X))
    cont = OctoMapBaseline().fit(scans[:2]).partial_fit(scans[2]).partial_fit(scans[3])
    np.testing.assert_array_equal(cont.predict_proba(X), full.predict_proba(X))


def test_fit_accepts_iterables_and_a_single_scan(octomap):
    scans = room_scans()
    X = grid(-6.0, 6.0, 25)
    ref = OctoMapBaseline().fit(scans).predict_proba(X)
    np.testing.assert_array_equal(OctoMapBaseline().fit(list(scans)).predict_proba(X), ref)
    np.testing.assert_array_equal(OctoMapBaseline().fit(s for s in scans).predict_proba(X), ref)
    one = OctoMapBaseline().fit(scans[0])
    assert one.n_scans_ == 1


def test_search_and_table_queries_agree(octomap):
    m = OctoMapBaseline().fit(room_scans())
    small = np.vstack([wall_points()[::10], [[0.0, 0.0], [9.0, 9.0], [5.0, 5.0], [-5.0, 5.04]]])
    assert m._table is None
    by_search = m.predict_proba(small)  # few points: OcTree.search per point
    assert m._table is None
    big = grid(-6.0, 6.0, 201)
    m.predict_proba(big)  # many points: builds the cell table
    assert m._table is not None
    by_table = m.predict_proba(small)
    np.testing.assert_array_equal(by_search, by_table)
    # cell edges: both routes use OctoMap's single-precision key rule
    edges = np.column_stack([np.arange(-50, 51) * 0.1, np.full(101, 0.3)])
    fresh = OctoMapBaseline().fit(room_scans())
    np.testing.assert_array_equal(fresh.predict_proba(edges), m.predict_proba(edges))


def test_dense_and_sparse_cell_tables_agree(octomap, monkeypatch):
    import potmap.models.octomap as mod

    X = np.vstack([grid(-7.0, 7.0, 141), [[1e4, 1e4], [-3e3, 2.0]]])
    m = OctoMapBaseline().fit(room_scans())
    dense = m.predict_proba(X)
    assert isinstance(m._table, mod._DenseCells)
    monkeypatch.setattr(mod, "_DENSE_MIN_CELLS", 0)
    monkeypatch.setattr(mod, "_DENSE_MAX_FILL", 0)
    m = OctoMapBaseline().fit(room_scans())
    sparse = m.predict_proba(X)
    assert isinstance(m._table, mod._SparseCells)
    np.testing.assert_array_equal(sparse, dense)


def test_no_return_beams_mark_free_cells_only(octomap):
    scan = Scan([1.0, 2.0, 0.5], ANGLES, np.full(N_BEAMS, 3.0), max_range=3.0)
    assert not scan.returned.any()
    # by default a scan without a single return credits no free space (nothing verifies it)
    assert OctoMapBaseline().fit([scan]).n_leaves_ == 0
    m = OctoMapBaseline(free_range=np.inf).fit([scan])
    values = [it.getValue() for it in m.tree_.begin_leafs()]
    assert len(values) > 0 and max(values) < 0  # every observed cell is free
    centre = np.array([1.0, 2.0])
    d = np.column_stack([np.cos(ANGLES), np.sin(ANGLES)])
    assert (m.predict_proba(centre + 1.0 * d)[:, 1] < 0.5).all()
    assert (m.predict_proba(centre + 2.5 * d)[:, 1] < 0.5).all()
    np.testing.assert_array_equal(m.predict_proba(centre + 3.5 * d)[:, 1], 0.5)

    short = OctoMapBaseline(free_range=1.5).fit([scan])
    assert (short.predict_proba(centre + 1.0 * d)[:, 1] < 0.5).all()
    np.testing.assert_array_equal(short.predict_proba(centre + 2.0 * d)[:, 1], 0.5)
    assert max(it.getValue() for it in short.tree_.begin_leafs()) < 0

    dropped = OctoMapBaseline(free_range=0).fit([scan])
    assert dropped.n_leaves_ == 0
    np.testing.assert_array_equal(dropped.predict_proba(centre + 1.0 * d)[:, 1], 0.5)


def test_mixed_scan_and_max_range_cut(octomap):
    # half of the beams return at 2 m, the others see nothing out to 10 m
    ranges = np.where(np.arange(N_BEAMS) % 2 == 0, 2.0, 10.0)
    scan = Scan([0.0, 0.0, 0.0], ANGLES, ranges, max_range=10.0)
    d = np.column_stack([np.cos(ANGLES), np.sin(ANGLES)])
    m = OctoMapBaseline(free_range=np.inf).fit([scan])
    assert (m.predict_proba(2.0 * d[::2])[:, 1] > 0.5).all()
    assert (m.predict_proba(6.0 * d[1::2])[:, 1] < 0.5).all()
    np.testing.assert_array_equal(m.predict_proba(10.5 * d)[:, 1], 0.5)
    # by default the no-return beams are free only as far as the scan's returns reach (2 m)
    m = OctoMapBaseline().fit([scan])
    assert (m.predict_proba(1.0 * d[1::2])[:, 1] < 0.5).all()
    np.testing.assert_array_equal(m.predict_proba(3.5 * d[1::2])[:, 1], 0.5)
    # free_range shorter than max_range: no-return beams go in a separate batch
    m = OctoMapBaseline(free_range=4.0).fit([scan])
    assert (m.predict_proba(2.0 * d[::2])[:, 1] > 0.5).all()
    assert (m.predict_proba(3.5 * d[1::2])[:, 1] < 0.5).all()
    np.testing.assert_array_equal(m.predict_proba(6.0 * d[1::2])[:, 1], 0.5)
    # max_range below the returns: they are cut there and mark free cells only
    m = OctoMapBaseline(max_range=1.5).fit([scan])
    assert max(it.getValue() for it in m.tree_.begin_leafs()) < 0
    assert (m.predict_proba(1.0 * d)[:, 1] < 0.5).all()
    np.testing.assert_array_equal(m.predict_proba(2.0 * d)[:, 1], 0.5)


def test_z_plane(octomap):
    scans = room_scans()
    X = grid(-6.0, 6.0, 61)
    ref = OctoMapBaseline().fit(scans).predict_proba(X)
    m = OctoMapBaseline(z=1.23).fit(scans)
    assert m.z_ == pytest.approx(1.25)
    np.testing.assert_array_equal(m.predict_proba(X), ref)
    assert all(abs(it.getZ() - 1.25) < 1e-6 for it in m.tree_.begin_leafs())


def test_pickle_round_trip(octomap):
    m = OctoMapBaseline(prob_hit=0.8, clamping_thresh_max=0.95).fit(room_scans()[:2])
    X = grid(-6.0, 6.0, 51)
    m2 = pickle.loads(pickle.dumps(m))
    np.testing.assert_array_equal(m2.predict_proba(X), m.predict_proba(X))
    assert m2.tree_.getProbHit() == pytest.approx(0.8)
    # both continue identically
    s = room_scans()[2]
    np.testing.assert_array_equal(m2.partial_fit(s).predict_proba(X),
                                  m.partial_fit(s).predict_proba(X))


def test_not_fitted(octomap):
    m = OctoMapBaseline()
    with pytest.raises(NotFittedError, match="not fitted"):
        m.predict_proba([[0.0, 0.0]])
    with pytest.raises(NotFittedError):
        _ = m.n_nodes_
    assert not hasattr(m, "n_nodes_")  # NotFittedError is an AttributeError


@pytest.mark.parametrize("kwargs, match", [
    (dict(resolution=0), "resolution"),
    (dict(resolution=-0.1), "resolution"),
    (dict(resolution=float("nan")), "resolution"),
    (dict(resolution="fine"), "resolution"),
    (dict(max_range=0), "max_range"),
    (dict(max_range=float("inf")), "max_range"),
    (dict(free_range=-1.0), "free_range"),
    (dict(prob_hit=0.4), "prob_hit"),
    (dict(prob_hit=1.0), "prob_hit"),
    (dict(prob_miss=0.5), "prob_miss"),
    (dict(prob_miss=0.0), "prob_miss"),
    (dict(clamping_thresh_min=0.0), "clamping_thresh_min"),
    (dict(clamping_thresh_max=1.0), "clamping_thresh_max"),
    (dict(clamping_thresh_min=0.9, clamping_thresh_max=0.8), "clamping_thresh_min"),
    (dict(unknown=1.5), "unknown"),
    (dict(unknown=float("nan")), "unknown"),
    (dict(z=float("nan")), "z"),
    (dict(z=1e9), "z"),
])
def test_bad_parameters(octomap, kwargs, match):
    m = OctoMapBaseline(**kwargs)  # __init__ only stores
    with pytest.raises(ValidationError, match=match):
        m.fit(room_scans())
    with pytest.raises(ValidationError, match=match):
        OctoMapBaseline(**kwargs).partial_fit(room_scans()[0])


def test_bad_inputs(octomap):
    with pytest.raises(ValidationError, match="empty"):
        OctoMapBaseline().fit([])
    with pytest.raises(ValidationError, match=r"scans\[1\] must be a Scan"):
        OctoMapBaseline().fit([room_scans()[0], np.zeros(3)])
    with pytest.raises(ValidationError, match="iterable"):
        OctoMapBaseline().fit(3)
    with pytest.raises(ValidationError, match="scan must be a Scan"):
        OctoMapBaseline().partial_fit([room_scans()[0]])
    far = Scan([1e4, 0.0, 0.0], ANGLES, np.full(N_BEAMS, 1.0), max_range=5.0)
    with pytest.raises(ValidationError, match="extent"):
        OctoMapBaseline(resolution=0.1).fit([far])
    OctoMapBaseline(resolution=1.0).fit([far])  # fine at a coarser resolution

    m = OctoMapBaseline().fit(room_scans()[:1])
    with pytest.raises(ValidationError, match="shape"):
        m.predict_proba(np.zeros((4, 3)))
    with pytest.raises(ValidationError, match="non-finite"):
        m.predict_proba([[0.0, np.nan]])
    assert m.predict_proba(np.zeros((0, 2))).shape == (0, 2)
    assert m.predict_proba([1.0, 0.0]).shape == (1, 2)

    # settings that define the tree cannot change between partial_fit calls
    m.resolution = 0.05
    with pytest.raises(ValidationError, match="call fit"):
        m.partial_fit(room_scans()[1])
    m.fit(room_scans()[1:])  # fit rebuilds with the new resolution
    assert m.tree_.getResolution() == pytest.approx(0.05)


def test_failed_fit_keeps_previous_map(octomap):
    m = OctoMapBaseline().fit(room_scans())
    X = grid(-6.0, 6.0, 31)
    before = m.predict_proba(X)
    with pytest.raises(ValidationError):
        m.fit([room_scans()[0], "not a scan"])
    np.testing.assert_array_equal(m.predict_proba(X), before)
    assert m.n_scans_ == 4


def test_missing_binding_gives_install_hint(monkeypatch):
    monkeypatch.setitem(sys.modules, "octomap", None)  # makes `import octomap` fail
    with pytest.raises(ImportError, match=r'pip install "potmap\[octomap\]"'):
        OctoMapBaseline().fit(room_scans())
    with pytest.raises(ImportError, match=r'pip install "potmap\[octomap\]"'):
        OctoMapBaseline().partial_fit(room_scans()[0])
    # the module itself imports without the binding
    monkeypatch.delitem(sys.modules, "potmap.models.octomap")
    mod = importlib.import_module("potmap.models.octomap")
    assert mod.OctoMapBaseline().resolution == 0.1
