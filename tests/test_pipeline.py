"""The one scan-by-scan fit loop (potmap.models.pipeline.map_scans) and the code that uses it:
the same seeds give the same maps as the hand-written loops it replaced."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from conftest import no_return_scans
from potmap.api import fit_dataset
from potmap.data import Scan, ScanSequence, scan_to_points, scans_to_points
from potmap.data.sampling import DEFAULT_FREE_DENSITY, DEFAULT_MARGIN
from potmap.errors import ValidationError
from potmap.models import BayesianHilbertMap, KernelMap
from potmap.models.knn import KNNVote
from potmap.models.pipeline import map_scans, takes_points
from potmap.sim import simulate


@pytest.fixture(scope="module")
def scans():
    return simulate("indoor", n_scans=6, n_beams=90, seed=3)


def _old_bhm_loop(est, scans, random_state, free_density=DEFAULT_FREE_DENSITY):
    """The loop of BayesianHilbertMap.fit_scans / api.fit_dataset before map_scans."""
    rng = np.random.default_rng(random_state)
    for i, s in enumerate(scans):
        pts = scan_to_points(s, free_density=free_density, margin=DEFAULT_MARGIN,
                             scan_index=i, random_state=rng)
        est.partial_fit(pts.X, pts.y)
    return est


def _same_bhm(a: BayesianHilbertMap, b: BayesianHilbertMap, X) -> None:
    np.testing.assert_array_equal(a.mean_, b.mean_)
    np.testing.assert_array_equal(a.predict_proba(X), b.predict_proba(X))
    assert a.n_scans_ == b.n_scans_


class Recorder:
    """A scan estimator that records what it was given."""

    def __init__(self):
        self.calls = []

    def partial_fit(self, scan, scan_index=None):
        self.calls.append((scan, scan_index))
        return self


class NoIndex:
    def __init__(self):
        self.scans = []

    def partial_fit(self, scan):
        self.scans.append(scan)
        return self


def test_bhm_matches_the_old_loop_and_fit_scans(scans):
    X = np.random.default_rng(0).uniform(-8, 8, (400, 2))
    area = scans.bounds()
    new = map_scans(BayesianHilbertMap(area=area), scans, random_state=7)
    _same_bhm(new, _old_bhm_loop(BayesianHilbertMap(area=area), scans, 7), X)
    _same_bhm(new, BayesianHilbertMap(area=area).fit_scans(scans, random_state=7), X)
    # a different seed draws different free points, so the test can fail
    other = map_scans(BayesianHilbertMap(area=area), scans, random_state=8)
    assert not np.array_equal(new.mean_, other.mean_)
    # random_state=None: the estimator's own, as fit_scans does
    _same_bhm(map_scans(BayesianHilbertMap(area=area, random_state=7), scans),
              new, X)
    # free_density reaches the sampler
    dense = map_scans(BayesianHilbertMap(area=area), scans, random_state=7, free_density=2.0)
    _same_bhm(dense, _old_bhm_loop(BayesianHilbertMap(area=area), scans, 7, 2.0), X)


def test_fit_dataset_gives_the_maps_it_gave_before(scans):
    X = np.random.default_rng(1).uniform(-8, 8, (400, 2))
    # scans: what fit_dataset did before (est.area from the data, est.fit_scans)
    old = BayesianHilbertMap(area=scans.bounds()).fit_scans(scans, random_state=0)
    _same_bhm(fit_dataset(scans, "bhm"), old, X)
    # points: the old hand loop, one partial_fit per scan id in increasing order
    pts = scans_to_points(scans, random_state=0)
    perm = np.random.default_rng(2).permutation(len(pts))
    shuffled = type(pts)(pts.X[perm], pts.y[perm], pts.scan[perm], pts.beam[perm])
    old = BayesianHilbertMap(area=(*shuffled.X.min(0), *shuffled.X.max(0)))
    order = np.argsort(shuffled.scan, kind="stable")
    ids, starts = np.unique(shuffled.scan[order], return_index=True)
    for a, b in zip(starts, np.r_[starts[1:], order.size], strict=True):
        old.partial_fit(shuffled.X[order[a:b]], shuffled.y[order[a:b]])
    _same_bhm(fit_dataset(shuffled, "bhm"), old, X)


def test_progress_and_deprecated_callback(scans):
    seen = []
    fit_dataset(scans[:3], "bhm", progress=lambda d, t: seen.append((d, t)))
    assert seen == [(1, 3), (2, 3), (3, 3)]
    got = []
    with pytest.warns(DeprecationWarning, match="use progress="):
        fit_dataset(scans[:3], "bhm", callback=lambda i, s: got.append((i, s)))
    assert [i for i, _ in got] == [0, 1, 2]
    assert all(s is scans[i] for i, s in got)
    pts = scans_to_points(scans[:3], random_state=0)
    ids = []
    with pytest.warns(DeprecationWarning):
        fit_dataset(pts, "bhm", callback=lambda i, sid: ids.append((i, sid)))
    assert ids == [(0, 0), (1, 1), (2, 2)]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        fit_dataset(scans[:2], "bhm")  # no callback, no warning


def test_scan_estimators_get_the_scan_and_its_index(scans):
    rec = map_scans(Recorder(), scans, progress=None)
    assert [i for _, i in rec.calls] == list(range(len(scans)))
    assert all(s is scans[i] for s, i in rec.calls)
    assert map_scans(NoIndex(), iter(list(scans))).scans == list(scans)
    seen = []
    map_scans(NoIndex(), scans, progress=lambda d, t: seen.append((d, t)))
    assert seen[-1] == (len(scans), len(scans)) and len(seen) == len(scans)
    assert takes_points(KNNVote()) and not takes_points(Recorder())


def test_parameter_transport_matches_the_old_demo_loop():
    from potmap.transport import ParameterTransport, build_atoms

    source = simulate("town1", n_scans=12, n_beams=120, seed=0)
    target = simulate("town2", n_scans=3, n_beams=120, seed=1)
    atoms = build_atoms([source], source_model="bhm", random_state=0)
    old = ParameterTransport(atoms, random_state=0)
    for i, s in enumerate(target):
        old.partial_fit(s, scan_index=i)
    new = map_scans(ParameterTransport(atoms, random_state=0), target)
    a, b = old.kernel_map_, new.kernel_map_
    assert isinstance(b, KernelMap) and len(b) == len(a) > 0
    np.testing.assert_array_equal(a.hinges, b.hinges)
    np.testing.assert_array_equal(a.weight_mean, b.weight_mean)
    np.testing.assert_array_equal(a.extra["scan"], b.extra["scan"])


def test_bad_input_names_the_parameter(scans):
    with pytest.raises(ValidationError, match=r"\['free_density'\] must be None for Recorder"):
        map_scans(Recorder(), scans, free_density=1.0)
    pts = scans_to_points(scans[:2], random_state=0)
    with pytest.raises(ValidationError, match="scans must be scans for Recorder"):
        map_scans(Recorder(), pts)
    with pytest.raises(ValidationError, match=r"\['margin'\] must be None for labelled points"):
        map_scans(BayesianHilbertMap(), pts, margin=0.1)
    with pytest.raises(ValidationError, match="must have a partial_fit method"):
        map_scans(object(), scans)
    with pytest.raises(ValidationError, match="Scan objects, got a int at position 1"):
        map_scans(Recorder(), [scans[0], 3])
    with pytest.raises(ValidationError, match="random_state"):
        map_scans(BayesianHilbertMap(area=scans.bounds()), scans, random_state="x")
    assert isinstance(scans[0], Scan)


def test_free_range_bounds_the_free_space_of_beams_without_a_return():
    seq = no_return_scans()
    far = np.array([[0.0, 14.0], [2.0, 15.0]])   # 14-15 m out along no-return beams
    near = np.array([[0.0, 4.0], [0.5, 5.0]])    # 4-5 m out along the same beams
    area = (-20.0, -20.0, 20.0, 20.0)
    full = BayesianHilbertMap(area=area).fit_scans(seq, random_state=0)
    capped = BayesianHilbertMap(area=area).fit_scans(seq, free_range=6.0, random_state=0)
    # the default credits free space out to max_range; capped at 6 m the far points stay
    # unobserved (at the learned bias, not free), the near ones free
    assert (full.predict_proba(far)[:, 1] < 0.3).all()
    assert (capped.predict_proba(far)[:, 1] > full.predict_proba(far)[:, 1] + 0.15).all()
    assert (capped.predict_proba(near)[:, 1] < 0.3).all()
    # fewer labelled points: the free_range reaches the sampler (map_scans and fit_dataset)
    counts = []
    for fr in (None, 6.0, 0.0):
        knn = map_scans(KNNVote(), seq, free_range=fr, random_state=0)
        counts.append(knn.y_.size)
    assert counts[0] > counts[1] > counts[2] > 0
    ref = map_scans(BayesianHilbertMap(area=area), seq, free_range=6.0, random_state=0)
    _same_bhm(fit_dataset(ScanSequence(seq), "bhm",
                          params={"area": area}, free_range=6.0, random_state=0), ref, far)


def test_free_range_is_refused_where_nothing_is_sampled(scans):
    pts = scans_to_points(scans, random_state=0)
    with pytest.raises(ValidationError, match="free_range"):
        map_scans(BayesianHilbertMap(), pts, free_range=5.0)
    with pytest.raises(ValidationError, match="free_range"):
        map_scans(Recorder(), scans, free_range=5.0)
    with pytest.raises(ValidationError, match="free_range=5.0"):
        fit_dataset(pts, "bhm", free_range=5.0)
    with pytest.raises(ValidationError, match="free_range"):
        BayesianHilbertMap().fit_scans(no_return_scans(), free_range=-1.0)


def test_abhm_fit_takes_free_density_and_free_range():
    seq = ScanSequence(no_return_scans(3))
    n = {}
    for kw in ({}, {"free_range": 0.0}, {"free_density": 2.0}):
        m = fit_dataset(seq, "abhm", params={"n_steps": 3}, random_state=0, **kw)
        n[tuple(kw)] = sum(t["n_points"] for t in m.tiles_)
    # free_range 0 drops the beams without a return; a higher density samples more
    assert n[("free_range",)] < n[()] < n[("free_density",)]


def test_bad_sampling_options_are_named_before_any_scan(scans):
    pts = scans_to_points(scans, random_state=0)
    with pytest.raises(ValidationError, match="free_density"):
        fit_dataset(pts, "bhm", free_density=1.0)
    with pytest.raises(ValidationError, match="free_range"):
        map_scans(BayesianHilbertMap(), [], free_range=-1.0)   # no scan to sample, still refused
    with pytest.raises(ValidationError, match="margin"):
        map_scans(BayesianHilbertMap(), scans, margin="x")
    with pytest.raises(ValidationError, match="free_range"):
        fit_dataset(ScanSequence(no_return_scans(2)), "abhm", free_range=float("nan"))
    # inf is allowed: capped at each scan's max_range, like every value above it
    scans2 = no_return_scans(2)
    a = map_scans(KNNVote(), scans2, free_range=np.inf, random_state=0)
    b = map_scans(KNNVote(), scans2, free_range=scans2[0].max_range, random_state=0)
    np.testing.assert_array_equal(a.y_, b.y_)
