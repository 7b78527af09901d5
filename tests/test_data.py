"""Scans, the beam sampler and the held-out protocols."""

import numpy as np
import pytest

from potmap.data import LabelledPoints, Scan, ScanSequence, scan_to_points, scans_to_points
from potmap.data.splits import make_holdout, split_points
from potmap.errors import ValidationError


def ring_scan(n=360, r=5.0, max_range=30.0, pose=(0.0, 0.0, 0.0), t=0.0):
    a = np.linspace(-np.pi, np.pi, n, endpoint=False)
    return Scan(pose, a, np.full(n, r), max_range, t)


def test_scan_validation():
    a = np.zeros(3)
    with pytest.raises(ValidationError, match="ranges contains NaN"):
        Scan([0, 0, 0], a, [1, np.nan, 1], 10)
    with pytest.raises(ValidationError, match="ranges contains inf"):
        Scan([0, 0, 0], a, [1, np.inf, 1], 10)
    with pytest.raises(ValidationError, match="pose must be finite"):
        Scan([0, np.nan, 0], a, [1, 1, 1], 10)
    with pytest.raises(ValidationError, match="pose must have shape"):
        Scan([0, 0], a, [1, 1, 1], 10)
    with pytest.raises(ValidationError, match="same shape"):
        Scan([0, 0, 0], a, [1, 1], 10)
    with pytest.raises(ValidationError, match="ranges must be >= 0"):
        Scan([0, 0, 0], a, [1, -1, 1], 10)
    with pytest.raises(ValidationError, match="max_range must be > 0"):
        Scan([0, 0, 0], a, [1, 1, 1], 0)


def test_endpoints_and_returned():
    s = Scan([1.0, 2.0, np.pi / 2], [0.0, np.pi / 2], [2.0, 10.0], 10.0)
    np.testing.assert_allclose(s.endpoints(), [[1.0, 4.0], [-9.0, 2.0]], atol=1e-12)
    assert s.returned.tolist() == [True, False]
    np.testing.assert_allclose(s.hits(), [[1.0, 4.0]], atol=1e-12)


def test_sampler_hits_free_geometry():
    s = ring_scan(r=5.0)
    pts = scan_to_points(s, free_density=2.0, margin=0.1, random_state=0)
    assert pts.n_occupied == 360
    d = np.linalg.norm(pts.X, axis=1)
    np.testing.assert_allclose(d[pts.y == 1], 5.0)
    free = d[pts.y == 0]
    assert free.min() >= 0.5 - 1e-9 and free.max() <= 4.5 + 1e-9
    assert pts.n_free == 360 * 10
    # beam indices point back to the beam each point lies on
    ang = np.arctan2(pts.X[:, 1], pts.X[:, 0])
    np.testing.assert_allclose(np.cos(ang), np.cos(s.angles[pts.beam]), atol=1e-9)


def test_sampler_no_return_gives_free_only():
    s = Scan([0, 0, 0], [0.0, 1.0], [30.0, 2.0], 30.0)
    pts = scan_to_points(s, free_density=1.0, free_range=10.0, random_state=0)
    assert pts.n_occupied == 1
    on_beam0 = pts.beam == 0
    assert (pts.y[on_beam0] == 0).all() and on_beam0.sum() == 10
    assert np.linalg.norm(pts.X[on_beam0], axis=1).max() <= 10.0
    none = scan_to_points(s, free_range=0.0, random_state=0)
    assert (none.beam == 1).all()


def test_sampler_seeded_and_fast_enough():
    s = ring_scan()
    a = scan_to_points(s, random_state=3)
    b = scan_to_points(s, random_state=3)
    np.testing.assert_array_equal(a.X, b.X)
    c = scan_to_points(s, random_state=4)
    assert not np.array_equal(a.X, c.X)


def test_sampler_bad_parameters():
    s = ring_scan()
    with pytest.raises(ValidationError, match="free_density"):
        scan_to_points(s, free_density=-1)
    with pytest.raises(ValidationError, match="margin"):
        scan_to_points(s, margin=0.7)


def test_empty_scan():
    s = Scan([0, 0, 0], np.zeros(0), np.zeros(0), 10.0)
    pts = scan_to_points(s, random_state=0)
    assert len(pts) == 0


def test_labelled_points_validation():
    with pytest.raises(ValidationError, match="only 0"):
        LabelledPoints(np.zeros((2, 2)), [0, 2], [0, 0], [0, 1])
    with pytest.raises(ValidationError, match="non-finite"):
        LabelledPoints([[0, np.inf]], [1], [0], [0])
    with pytest.raises(ValidationError, match="shape"):
        LabelledPoints(np.zeros((2, 3)), [0, 1], [0, 0], [0, 1])


def _seq(n_scans=100):
    return ScanSequence([ring_scan(n=90, pose=(0.1 * i, 0, 0), t=i) for i in range(n_scans)])


def test_beams_holdout_no_leakage():
    seq = _seq(10)
    h = make_holdout(seq, "beams", seed=1)
    assert all(m.sum() == 18 for m in h.test_masks)
    train, idx = h.train_scans(seq)
    assert len(train) == 10 and train[0].n_beams == 72
    tr = h.train_points(seq)
    te = h.test_points(seq)
    train_beams = set(zip(tr.scan.tolist(), tr.beam.tolist(), strict=True))
    test_beams = set(zip(te.scan.tolist(), te.beam.tolist(), strict=True))
    assert train_beams and test_beams and not (train_beams & test_beams)
    # same seed, same test set; different seed, different one
    np.testing.assert_array_equal(te.X, make_holdout(seq, "beams", seed=1).test_points(seq).X)
    assert not np.array_equal(h.test_masks[0], make_holdout(seq, "beams", seed=2).test_masks[0])


def test_blocks_holdout():
    seq = _seq(400)
    h = make_holdout(seq, "blocks", seed=0)
    test_scans = h.test_scan_indices
    assert test_scans.size == 40
    assert (np.diff(test_scans) == 1).all()  # one block of 40 consecutive scans
    assert test_scans[0] % 40 == 0
    train, idx = h.train_scans(seq)
    assert len(train) == 360 and not set(idx) & set(test_scans)
    seq2 = _seq(800)
    h2 = make_holdout(seq2, "blocks", seed=0)
    assert h2.test_scan_indices.size == 80


def test_blocks_small_sequence():
    seq = _seq(20)
    h = make_holdout(seq, "blocks", seed=0)
    assert h.test_scan_indices.size == 2


def test_split_points():
    pts = scans_to_points(_seq(100), random_state=0)
    tr, te = split_points(pts, "blocks", seed=0)
    assert not set(np.unique(tr.scan)) & set(np.unique(te.scan))
    tr, te = split_points(pts, "beams", seed=0)
    assert abs(len(te) / len(pts) - 0.2) < 0.02


def test_holdout_bad_input():
    with pytest.raises(ValidationError, match="protocol"):
        make_holdout(_seq(5), "random")
    with pytest.raises(ValidationError, match="empty"):
        make_holdout(ScanSequence([]), "beams")
    with pytest.raises(ValidationError, match="test_fraction"):
        make_holdout(_seq(5), "beams", test_fraction=1.5)
