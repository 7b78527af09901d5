"""Protocols sparse and forward, the kNN floor, balanced metrics and the test-train distance."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from potmap.cli import app
from potmap.data.splits import (
    check_protocol_options,
    forward_checkpoints,
    make_holdout,
    make_plan,
    split_points,
)
from potmap.errors import NotFittedError, ValidationError
from potmap.evaluation import balanced_subsample, compute_metrics
from potmap.evaluation.runner import evaluate
from potmap.io import load_carmen
from potmap.models.knn import KNNVote
from potmap.sim import simulate

runner = CliRunner()

KEYS = ("auc", "nll", "acc", "acc_balanced", "nll_balanced", "test_train_distance_median_m",
        "n_test", "n_test_occupied", "n_test_free", "fit_ms_per_scan")


@pytest.fixture(scope="module")
def indoor():
    return simulate("indoor", n_scans=40, seed=1)


# ----------------------------------------------------------------------------- floor
def test_knn_votes_and_clips():
    X = [[0, 0], [0, 0.1], [0.1, 0], [5, 5], [5, 5.1], [5.1, 5], [5, 4.9]]
    knn = KNNVote(n_neighbors=3).fit(X, [1, 1, 1, 0, 0, 0, 0])
    p = knn.predict_proba([[0.05, 0.05], [5, 5]])[:, 1]
    assert p[0] == pytest.approx(0.98) and p[1] == pytest.approx(0.02)
    assert knn.predict_proba([[0.05, 0.05]]).shape == (1, 2)
    # a 2-2 split vote is 0.5 whatever the clip
    p = KNNVote(n_neighbors=2, clip=0.0).fit([[0, 0], [1, 0]], [1, 0]).predict_proba([[0.5, 0]])
    assert p[0, 1] == pytest.approx(0.5)


def test_knn_partial_fit_equals_fit():
    rng = np.random.default_rng(0)
    X, y = rng.uniform(0, 5, (300, 2)), rng.integers(0, 2, 300)
    a = KNNVote().fit(X, y)
    b = KNNVote()
    for k in range(0, 300, 50):
        b.partial_fit(X[k:k + 50], y[k:k + 50])
    Q = rng.uniform(0, 5, (50, 2))
    np.testing.assert_array_equal(a.predict_proba(Q), b.predict_proba(Q))
    assert b.n_scans_ == 6


def test_knn_errors():
    with pytest.raises(NotFittedError):
        KNNVote().predict_proba([[0, 0]])
    with pytest.raises(ValidationError, match="n_neighbors"):
        KNNVote(n_neighbors=0).fit([[0, 0]], [1])
    with pytest.raises(ValidationError, match="clip"):
        KNNVote(clip=0.5).fit([[0, 0]], [1])
    with pytest.raises(ValidationError, match="unknown parameter"):
        KNNVote().set_params(k=3)


# ----------------------------------------------------------------------------- metrics
def test_balanced_subsample_and_metrics():
    y = np.r_[np.ones(10), np.zeros(90)].astype(int)
    idx = balanced_subsample(y, seed=3)
    assert idx.size == 20 and y[idx].sum() == 10
    np.testing.assert_array_equal(idx, balanced_subsample(y, seed=3))
    # "free everywhere" scores 0.9 plain accuracy but 0.5 balanced
    m = compute_metrics(y, np.full(100, 0.1))
    assert m.acc == pytest.approx(0.9) and m.acc_balanced == pytest.approx(0.5)
    assert m.nll_balanced > m.nll
    assert np.isnan(compute_metrics([1, 1], [0.9, 0.8]).acc_balanced)


# ----------------------------------------------------------------------------- protocols
def test_sparse_keeps_the_beams_test_set(indoor):
    beams = make_holdout(indoor, "beams", seed=4)
    sparse = make_holdout(indoor, "sparse", seed=4, keep_every=3)
    for tb, ts, tr in zip(beams.test_masks, sparse.test_masks, sparse.train_masks, strict=True):
        np.testing.assert_array_equal(tb, ts)
        assert not (tr & ts).any()
        rest = np.flatnonzero(~ts)
        np.testing.assert_array_equal(np.flatnonzero(tr), rest[::3])
    a = beams.test_points(indoor)
    b = sparse.test_points(indoor)
    np.testing.assert_array_equal(a.X, b.X)
    np.testing.assert_array_equal(a.y, b.y)
    n_b = sum(int(s.n_beams) for s in beams.train_scans(indoor)[0])
    n_s = sum(int(s.n_beams) for s in sparse.train_scans(indoor)[0])
    assert n_s == pytest.approx(n_b / 3, rel=0.05)


def test_forward_checkpoints_and_windows(indoor):
    ts = forward_checkpoints(40, horizon=5, checkpoints=7)
    assert ts[-1] == 35 and ts[0] >= 1 and np.all(np.diff(ts) > 0)
    plan = make_plan(indoor, "forward", seed=0, horizon=5, checkpoints=7)
    assert plan.stream_lengths == ts.tolist() and len(plan) == 35
    for t, test in zip(plan.stream_lengths, plan.tests, strict=True):
        # scored before it sees them: every test point comes from scans [t, t + H)
        assert test.scan.min() == t and test.scan.max() == t + 4
    with pytest.raises(ValidationError, match="at least checkpoints \\+ horizon = 50 scans"):
        make_plan(indoor, "forward", horizon=10, checkpoints=40)


def test_protocol_option_errors():
    with pytest.raises(ValidationError, match="horizon applies to protocol 'forward' only"):
        check_protocol_options("beams", horizon=3)
    with pytest.raises(ValidationError, match="keep_every must be an integer >= 1, got 0"):
        check_protocol_options("sparse", keep_every=0)
    with pytest.raises(ValidationError, match="checkpoints must be an integer >= 1"):
        check_protocol_options("forward", checkpoints=-2)
    with pytest.raises(ValidationError, match="protocol must be one of"):
        check_protocol_options("future")


def test_point_data_sparse_and_forward(indoor):
    from potmap.data import scans_to_points

    pts = scans_to_points(indoor, random_state=0)
    train_b, test_b = split_points(pts, "beams", seed=2)
    train_s, test_s = split_points(pts, "sparse", seed=2, keep_every=4)
    np.testing.assert_array_equal(test_b.X, test_s.X)
    assert len(train_s) == pytest.approx(len(train_b) / 4, rel=0.05)
    r = evaluate(pts, "bhm", protocol="forward", horizon=4, checkpoints=3, measure_query=False)
    assert r.n_checkpoints == 3 and 0.5 < r.auc <= 1.0


# ----------------------------------------------------------------------------- runner
@pytest.mark.parametrize("protocol", ["beams", "sparse", "forward"])
def test_bhm_and_knn_results_carry_every_key(indoor, protocol):
    kw = {"horizon": 5, "checkpoints": 4} if protocol == "forward" else {}
    for model in ("knn", "bhm"):
        r = evaluate(indoor, model, protocol=protocol, seed=0, measure_query=False, **kw).as_dict()
        for k in KEYS:
            assert k in r and r[k] is not None, k
        assert r["n_test"] == r["n_test_occupied"] + r["n_test_free"]
        assert r["auc"] > 0.8 and np.isfinite(r["nll_balanced"])


def test_forward_is_not_interpolation(indoor):
    """Test points of forward lie farther from training points than those of beams."""
    b = evaluate(indoor, "knn", protocol="beams", measure_query=False)
    f = evaluate(indoor, "knn", protocol="forward", horizon=5, checkpoints=5, measure_query=False)
    s = evaluate(indoor, "knn", protocol="sparse", measure_query=False)
    assert f.test_train_distance_median_m > 1.5 * b.test_train_distance_median_m
    assert s.test_train_distance_median_m > b.test_train_distance_median_m
    assert s.n_test == b.n_test


def test_abhm_forward_refits_per_checkpoint():
    seq = simulate("indoor", n_scans=14, seed=2, n_beams=60)
    r = evaluate(seq, "abhm", protocol="forward", horizon=3, checkpoints=2, measure_query=False,
                 params={"n_steps": 20, "tol": None})
    assert r.n_fits == 2 and r.n_checkpoints == 2 and r.auc > 0.6


# ----------------------------------------------------------------------------- CLI
def test_cli_evaluate_json_and_errors(tmp_path, indoor):
    from potmap.io import save_scans

    f = save_scans(tmp_path / "s.npz", indoor)
    r = runner.invoke(app, ["evaluate", str(f), "--model", "knn", "--protocol", "forward",
                            "--horizon", "5", "--checkpoints", "3", "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout.strip().splitlines()[-1])
    assert d["model"] == "knn" and d["protocol_options"] == {"horizon": 5, "checkpoints": 3}
    for k in KEYS:
        assert k in d
    bad = [["--protocol", "beams", "--horizon", "3"], ["--protocol", "sparse", "--keep-every", "0"],
           ["--protocol", "forward", "--checkpoints", "0"],
           ["--protocol", "forward", "--horizon", "30", "--checkpoints", "30"]]
    for args in bad:
        r = runner.invoke(app, ["evaluate", str(f), *args])
        assert r.exit_code == 2, (args, r.output)
        errors = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
        assert len(errors) == 1 and "Traceback" not in r.output, r.output


# ----------------------------------------------------------------------------- real logs
@pytest.mark.shared_data
def test_forward_distance_on_a_real_log(shared_data):
    seq = load_carmen(shared_data / "radish-carmen-2d" / "csail-corrected.log.gz")[:120]
    b = evaluate(seq, "knn", protocol="beams", measure_query=False)
    f = evaluate(seq, "knn", protocol="forward", measure_query=False)
    s = evaluate(seq, "knn", protocol="sparse", measure_query=False)
    assert f.test_train_distance_median_m > 1.5 * b.test_train_distance_median_m
    assert s.n_test == b.n_test


def test_result_carries_the_scored_estimator(indoor):
    """The estimator a result carries is the model that was scored (the demo draws it)."""
    r = evaluate(indoor, "bhm", protocol="beams", seed=5, measure_query=False)
    test = make_plan(indoor, "beams", seed=5).tests[0]
    p = r.estimator.predict_proba(test.X)[:, 1]
    assert compute_metrics(test.y, p).nll == pytest.approx(r.nll, rel=1e-12)
    assert "estimator" not in r.as_dict()
    json.dumps(r.as_dict())
