"""The scan driver (potmap.models.driver.drive): every feed form, checkpoints, hooks, timings,
its fronts (map_scans, evaluate) and its errors."""

from __future__ import annotations

import time

import numpy as np
import pytest

from conftest import no_return_scans
from potmap.data import LabelledPoints, scan_to_points, scans_to_points
from potmap.data.splits import make_plan
from potmap.errors import ValidationError
from potmap.evaluation.runner import evaluate
from potmap.evaluation.runs import run_sequential
from potmap.models import BayesianHilbertMap
from potmap.models.driver import ScanStream, Step, drive, feed_form
from potmap.models.knn import KNNVote
from potmap.models.pipeline import map_scans
from potmap.sim import simulate


@pytest.fixture(scope="module")
def scans():
    return simulate("indoor", n_scans=6, n_beams=90, seed=3)


class Points:
    """partial_fit(X, y): records the sizes it was given."""

    def __init__(self):
        self.sizes = []

    def partial_fit(self, X, y):
        self.sizes.append(len(X))
        return self

    def predict_proba(self, X):
        return np.tile([0.5, 0.5], (len(X), 1))


class ScanOnly:
    def __init__(self):
        self.scans = []

    def partial_fit(self, scan):
        self.scans.append(scan)
        return self


class ScanIndex:
    def __init__(self):
        self.calls = []

    def partial_fit(self, scan, scan_index=None):
        self.calls.append((scan, scan_index))
        return self


class Both:
    """partial_fit(scan, X, y, scan_index=): the form of OnlineRePOT."""

    def __init__(self):
        self.calls = []

    def partial_fit(self, scan, X=None, y=None, *, scan_index=None):
        self.calls.append((scan, None if X is None else len(X), scan_index))
        return self


class BothRequired(Both):
    """partial_fit(scan, X, y): the points are not optional."""

    def partial_fit(self, scan, X, y, *, scan_index=None):
        return super().partial_fit(scan, X, y, scan_index=scan_index)


class Counter:
    """partial_fit(scan): counts; its checkpoint score is the count when scored."""

    def __init__(self):
        self.n = 0

    def partial_fit(self, scan):
        self.n += 1
        return self


def test_feed_forms(scans):
    assert feed_form(BayesianHilbertMap()) == "points" and feed_form(KNNVote()) == "points"
    assert feed_form(ScanOnly()) == "scan" and feed_form(ScanIndex()) == "scan"
    assert feed_form(Both()) == "both"
    from potmap.transport import OnlineRePOT, ParameterTransport

    assert feed_form(OnlineRePOT.__new__(OnlineRePOT)) == "both"
    assert feed_form(ParameterTransport.__new__(ParameterTransport)) == "scan"


def test_points_form_samples_with_one_generator_and_skips_empty_steps():
    seq = no_return_scans(3)
    # free_range=0 drops the no-return beams; a scan of only such beams gives no point
    seq.insert(1, type(seq[0])([0, 0, 0], [0.5, 0.6], [20.0, 20.0], max_range=20.0))
    m = Points()
    r = drive(m, seq, random_state=4, free_range=0.0)
    assert r.n_steps == 4 and len(m.sizes) == 3  # the empty step fed nothing
    rng = np.random.default_rng(4)
    want = [len(scan_to_points(s, free_range=0.0, scan_index=i, random_state=rng))
            for i, s in enumerate(seq)]
    assert want[1] == 0 and m.sizes == [w for w in want if w]
    assert r.n_train == sum(want)


def test_given_points_are_fed_as_they_are(scans):
    pts = [scans_to_points(scans[i:i + 1], random_state=i) for i in range(3)]
    m = Points()
    r = drive(m, ScanStream(points=pts, index=[7, 8, 9]))
    assert m.sizes == [len(p) for p in pts] and r.n_train == sum(m.sizes)


def test_scan_forms_get_the_scan_and_its_index(scans):
    a = ScanOnly()
    r = drive(a, scans)
    assert a.scans == list(scans) and r.n_train == sum(s.n_beams for s in scans)
    b = ScanIndex()
    drive(b, ScanStream(scans, index=[10, 11, 12, 13, 14, 15]))
    assert [i for _, i in b.calls] == list(range(10, 16))
    assert all(s is scans[k] for k, (s, _) in enumerate(b.calls))
    c = ScanIndex()
    drive(c, scans)  # a plain sequence: the index is the position
    assert [i for _, i in c.calls] == list(range(len(scans)))


def test_both_form_gets_scan_points_and_index(scans):
    pts = [scans_to_points(scans[i:i + 1], random_state=i) for i in range(len(scans))]
    m = Both()
    r = drive(m, ScanStream(scans, pts, index=range(5, 11)))
    assert [(s is scans[k], n, i) for k, (s, n, i) in enumerate(m.calls)] == [
        (True, len(p), 5 + k) for k, p in enumerate(pts)]
    assert r.n_train == sum(len(p) for p in pts)
    sampled = BothRequired()  # no points given: the driver samples them from the scans
    drive(sampled, scans, random_state=0)
    rng = np.random.default_rng(0)
    assert [n for _, n, _ in sampled.calls] == [
        len(scan_to_points(s, scan_index=i, random_state=rng)) for i, s in enumerate(scans)]
    own = Both()  # optional points: the model gets the scan alone and draws them itself
    drive(own, scans, random_state=0)
    assert [(s is scans[i], n, j) for i, (s, n, j) in enumerate(own.calls)] == [
        (True, None, i) for i in range(len(scans))]


def test_checkpoints_are_scored_before_their_step_and_after_the_last(scans):
    seen = []
    r = drive(Counter(), scans, checkpoints=[(0, "a"), (2, "b"), (2, "c"), (6, "d")],
              score=lambda m, target: (target, m.n),
              on_step=lambda i, step, m, ms: seen.append((i, m.n, step.index, ms >= 0)))
    assert r.scores == [("a", 0), ("b", 2), ("c", 2), ("d", 6)]
    assert seen == [(i, i + 1, i, True) for i in range(6)]


def test_default_score_progress_and_timings(scans):
    test = scans_to_points(scans, random_state=1)
    prog = []
    r = drive(KNNVote(), scans, checkpoints=[(3, test), (6, test)], random_state=0,
              progress=lambda d, t: prog.append((d, t)))
    assert prog == [(k, 6) for k in range(1, 7)]
    assert len(r.scores) == 2 and r.scores[0].shape == (len(test),)
    assert not np.array_equal(r.scores[0], r.scores[1])  # three more scans changed the map
    assert r.times_ms.shape == (6,) and (r.times_ms > 0).all()
    assert r.fit_s == pytest.approx(r.times_ms.sum() / 1e3)


def test_the_time_of_a_step_includes_drawing_its_points(scans):
    def slow_points():
        for i in range(3):
            time.sleep(0.02)
            yield scans_to_points(scans[i:i + 1], random_state=i)

    r = drive(Points(), ScanStream(points=slow_points(), n=3))
    assert (r.times_ms >= 19).all()


def test_map_scans_is_the_driver(scans):
    X = np.random.default_rng(0).uniform(-8, 8, (300, 2))
    area = scans.bounds()
    a = map_scans(BayesianHilbertMap(area=area), scans, random_state=7, free_density=1.5)
    b = BayesianHilbertMap(area=area)
    drive(b, scans, random_state=7, free_density=1.5)
    np.testing.assert_array_equal(a.mean_, b.mean_)
    np.testing.assert_array_equal(a.predict_proba(X), b.predict_proba(X))
    # labelled points: one step per scan id, in increasing order of the id
    pts = scans_to_points(scans, random_state=0)
    perm = np.random.default_rng(2).permutation(len(pts))
    shuffled = LabelledPoints(pts.X[perm], pts.y[perm], pts.scan[perm], pts.beam[perm])
    c, d = Points(), Points()
    map_scans(c, shuffled)
    drive(d, ScanStream.of_points(shuffled))
    assert c.sizes == d.sizes == [int((pts.scan == i).sum()) for i in range(len(scans))]
    assert [s.index for s in ScanStream.of_points(shuffled)] == list(range(len(scans)))


def _old_evaluate_loop(plan, est, scans_input: bool):
    """evaluate's sequential loop before the driver: absorb the stream, score at checkpoints."""
    it = plan.iter_train_points()

    def absorb(i):
        if scans_input:
            est.partial_fit(plan.train_scans[i])
            return int(plan.train_scans[i].n_beams)
        pts = next(it)
        if len(pts):
            est.partial_fit(pts.X, pts.y)
        return len(pts)

    with pytest.warns(DeprecationWarning, match="run_sequential is deprecated"):
        p, _, _, n = run_sequential(plan, absorb, lambda t: est.predict_proba(t.X)[:, 1])
    return p, n


@pytest.mark.parametrize("model", ["bhm", "knn", "octomap"])
def test_evaluate_gives_what_the_old_loop_gave(scans, model):
    if model == "octomap":
        pytest.importorskip("octomap")
    seq = simulate("indoor", n_scans=12, n_beams=90, seed=2)
    for protocol, kw in (("forward", {"horizon": 3, "checkpoints": 3}), ("sparse", {})):
        r = evaluate(seq, model, protocol=protocol, seed=1, measure_query=False, **kw)
        plan = make_plan(seq, protocol, 1, **kw)
        if model == "bhm":
            est = BayesianHilbertMap(area=plan.train_scans.bounds())
        elif model == "knn":
            est = KNNVote()
        else:
            from potmap.models.octomap import OctoMapBaseline

            est = OctoMapBaseline()
        p, n_train = _old_evaluate_loop(plan, est, model == "octomap")
        assert r.n_train == n_train and len(r.per_checkpoint) == len(p)
        y = np.concatenate([t.y for t in plan.tests])
        from potmap.evaluation import compute_metrics

        m = compute_metrics(y, np.concatenate(p), balance_seed=plan.seed)
        assert abs(r.auc - m.auc) < 1e-9 and abs(r.nll - m.nll) < 1e-9, (model, protocol)
        assert abs(r.acc - m.acc) < 1e-9


def test_evaluate_point_data_gives_what_the_old_loop_gave(scans):
    pts = scans_to_points(scans, random_state=0)
    r = evaluate(pts, "bhm", protocol="beams", seed=1, measure_query=False)
    plan = make_plan(pts, "beams", 1)
    est = BayesianHilbertMap(area=tuple(np.r_[pts.X.min(0), pts.X.max(0)]))
    p, n = _old_evaluate_loop(plan, est, False)
    np.testing.assert_allclose(r.estimator.predict_proba(pts.X), est.predict_proba(pts.X),
                               rtol=0, atol=1e-12)
    assert r.n_train == n


def test_bad_input_is_refused_before_any_work(scans):
    m = Counter()
    with pytest.raises(ValidationError, match="must have a partial_fit method"):
        drive(object(), scans)
    with pytest.raises(ValidationError, match="steps must have a length"):
        drive(m, iter(scans))
    with pytest.raises(ValidationError, match=r"in \[0, 6\].*got 7"):
        drive(m, scans, checkpoints=[(7, None)])
    with pytest.raises(ValidationError, match="non-decreasing.*got 2 after 4"):
        drive(m, scans, checkpoints=[(4, None), (2, None)])
    with pytest.raises(ValidationError, match="at must be an int"):
        drive(m, scans, checkpoints=[(1.5, None)])
    with pytest.raises(ValidationError, match=r"checkpoints must be \(at, target\) pairs"):
        drive(m, scans, checkpoints=[3])
    with pytest.raises(ValidationError, match=r"\['margin'\] must be None for Counter"):
        drive(m, scans, margin=0.1)
    with pytest.raises(ValidationError, match="random_state"):
        drive(Points(), scans, random_state="x")
    with pytest.raises(ValidationError, match="feed must be callable"):
        drive(m, scans, feed=3)
    assert m.n == 0  # none of these fed a scan
    with pytest.raises(ValidationError, match="Scan objects, got a int at position 1"):
        drive(m, [scans[0], 3])
    with pytest.raises(ValidationError, match="step 0 has no scan"):
        drive(ScanOnly(), ScanStream(points=[scans_to_points(scans[:1])], n=1))
    with pytest.raises(ValidationError, match="step 0 must have points or a Scan"):
        drive(Points(), [Step()])
    with pytest.raises(ValidationError, match="lengths of a ScanStream's parts must agree"):
        ScanStream(scans, index=[1, 2])
    with pytest.raises(ValidationError, match="needs scans, index or n"):
        ScanStream(points=iter([]))
    with pytest.raises(ValidationError, match="n must be an integer"):
        ScanStream(n=-1)


def test_feed_replaces_partial_fit(scans):
    fed = []
    r = drive(None, ScanStream(n=4), feed=lambda model, step, i: fed.append(i) or 2,
              checkpoints=[(4, None)], score=lambda model, t: len(fed))
    assert fed == [0, 1, 2, 3] and r.n_train == 8 and r.scores == [4]
