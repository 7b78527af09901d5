"""``forward`` with explicit checkpoints (``at``), per-checkpoint scores, and the checks of
``sparse``'s ``keep_every`` against the data."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from potmap.cli import app
from potmap.data import LabelledPoints, Scan, ScanSequence
from potmap.data import splits as splits_module
from potmap.data.splits import (
    check_at,
    check_protocol_options,
    forward_checkpoints,
    make_holdout,
    make_plan,
    split_points,
)
from potmap.errors import ValidationError
from potmap.evaluation import compute_metrics
from potmap.evaluation.runner import evaluate
from potmap.evaluation.runs import run_sequential
from potmap.io import save_scans
from potmap.models.knn import KNNVote
from potmap.sim import simulate

runner = CliRunner()
SCORES = ("acc", "auc", "nll", "ece")


@pytest.fixture(scope="module")
def seq():
    return simulate("indoor", n_scans=20, seed=1, n_beams=90)


def _knn_by_hand(plan):
    """KNN fitted from scratch on each checkpoint's stream prefix: (y, p) per checkpoint."""
    out = []
    for k, test in zip(plan.stream_lengths, plan.tests, strict=True):
        train = plan.train_points(k)
        out.append((test.y, KNNVote().fit(train.X, train.y).predict_proba(test.X)[:, 1]))
    return out


# ----------------------------------------------------------------------------- the plan
def test_plan_checkpoints_are_at(seq):
    plan = make_plan(seq, "forward", seed=3, horizon=3, at=[1, 2, 4, 8])
    assert plan.stream_lengths == [1, 2, 4, 8]
    assert plan.options == {"horizon": 3, "at": [1, 2, 4, 8]}
    assert len(plan) == 8 and plan.train_index.tolist() == list(range(8))
    for t, test in zip(plan.stream_lengths, plan.tests, strict=True):
        # scored on the next horizon scans, which the map has not seen
        assert test.scan.min() == t and test.scan.max() == t + 2
    # numpy integers and tuples are accepted
    assert make_plan(seq, "forward", horizon=3, at=(np.int64(1), 5)).stream_lengths == [1, 5]
    assert forward_checkpoints(20, 3, at=[1, 17]).tolist() == [1, 17]


def test_each_checkpoint_has_seen_exactly_at_scans(seq):
    plan = make_plan(seq, "forward", horizon=3, at=[1, 2, 5])
    absorbed: list[int] = []
    seen_at_scoring: list[list[int]] = []

    def absorb(i: int) -> int:
        absorbed.append(int(plan.train_index[i]))
        return 1

    def predict(test):
        seen_at_scoring.append(list(absorbed))
        return np.full(len(test), 0.5)

    with pytest.warns(DeprecationWarning, match="run_sequential is deprecated"):
        run_sequential(plan, absorb, predict)
    assert seen_at_scoring == [[0], [0, 1], [0, 1, 2, 3, 4]]
    # the stream prefix of each checkpoint: the training points of exactly those scans
    for k in plan.stream_lengths:
        assert np.unique(plan.train_points(k).scan).tolist() == list(range(k))
    # the model scored at the last checkpoint has absorbed exactly at[-1] scans
    r = evaluate(seq, "knn", protocol="forward", horizon=3, at=[1], measure_query=False)
    assert r.estimator.n_scans_ == 1 and r.n_train_scans == 1


def test_point_data_at(seq):
    from potmap.data import scans_to_points

    pts = scans_to_points(seq, random_state=0)
    plan = make_plan(pts, "forward", horizon=2, at=[1, 3])
    assert plan.stream_lengths == [1, 3]
    assert np.unique(plan.train_points(1).scan).tolist() == [0]
    assert np.unique(plan.train_points(3).scan).tolist() == [0, 1, 2]
    assert np.unique(plan.tests[1].scan).tolist() == [3, 4]


# ----------------------------------------------------------------------------- scores
def test_per_checkpoint_scores_match_each_checkpoint(seq):
    r = evaluate(seq, "knn", protocol="forward", seed=2, horizon=3, at=[1, 2, 4, 8],
                 measure_query=False)
    plan = make_plan(seq, "forward", seed=2, horizon=3, at=[1, 2, 4, 8])
    assert [c["at"] for c in r.per_checkpoint] == [1, 2, 4, 8]
    assert r.n_checkpoints == 4 and r.protocol_options == {"horizon": 3, "at": [1, 2, 4, 8]}
    assert sum(c["n_test"] for c in r.per_checkpoint) == r.n_test
    by_hand = _knn_by_hand(plan)
    for c, (y, p) in zip(r.per_checkpoint, by_hand, strict=True):
        m = compute_metrics(y, p, balance_seed=2)
        assert c["n_test"] == m.n and c["n_test_occupied"] + c["n_test_free"] == m.n
        for k in SCORES:
            assert c[k] == pytest.approx(getattr(m, k), rel=1e-12), k
    # the pooled scores are over every checkpoint's test points together
    pooled = compute_metrics(np.concatenate([y for y, _ in by_hand]),
                             np.concatenate([p for _, p in by_hand]), balance_seed=2)
    assert r.auc == pytest.approx(pooled.auc, rel=1e-12)
    assert r.nll == pytest.approx(pooled.nll, rel=1e-12)
    # a map that has seen more scans predicts the next ones better (cold start)
    assert r.per_checkpoint[-1]["nll"] < r.per_checkpoint[0]["nll"]
    d = r.as_dict()
    json.loads(json.dumps(d["per_checkpoint"], allow_nan=False))
    d["per_checkpoint"][0]["acc"] = -1.0  # as_dict is a copy
    assert r.per_checkpoint[0]["acc"] >= 0


def test_default_checkpoints_pooled_is_unchanged(seq):
    """The evenly spaced path: pooled scores over the same checkpoints and test points as
    before; ``at`` naming those same checkpoints gives the very same scores."""
    r = evaluate(seq, "knn", protocol="forward", seed=1, horizon=4, checkpoints=3,
                 measure_query=False)
    plan = make_plan(seq, "forward", seed=1, horizon=4, checkpoints=3)
    assert plan.stream_lengths == [5, 10, 16] == forward_checkpoints(20, 4, 3).tolist()
    assert r.protocol_options == {"horizon": 4, "checkpoints": 3}
    by_hand = _knn_by_hand(plan)
    y = np.concatenate([y for y, _ in by_hand])
    p = np.concatenate([p for _, p in by_hand])
    pooled = compute_metrics(y, p, balance_seed=1)
    for k in ("acc", "auc", "nll", "ece", "acc_balanced", "nll_balanced"):
        assert getattr(r, k) == pytest.approx(getattr(pooled, k), rel=1e-12), k
    assert [c["at"] for c in r.per_checkpoint] == [5, 10, 16]
    same = evaluate(seq, "knn", protocol="forward", seed=1, horizon=4, at=[5, 10, 16],
                    measure_query=False)
    for k in ("acc", "auc", "nll", "ece", "n_test", "test_train_distance_median_m"):
        assert getattr(same, k) == getattr(r, k), k
    assert same.per_checkpoint == r.per_checkpoint


@pytest.mark.parametrize("protocol", ["beams", "sparse"])
def test_other_protocols_have_one_checkpoint_equal_to_pooled(seq, protocol):
    r = evaluate(seq, "bhm", protocol=protocol, measure_query=False)
    assert len(r.per_checkpoint) == 1 == r.n_checkpoints
    c = r.per_checkpoint[0]
    assert c["at"] == r.n_train_scans and c["n_test"] == r.n_test
    for k in SCORES:
        assert c[k] == pytest.approx(getattr(r, k), rel=1e-12), k


def test_auc_of_a_one_class_checkpoint_is_null():
    rng = np.random.default_rng(0)
    n = 40
    scan = np.repeat(np.arange(4), n)
    X = rng.uniform(0, 5, (scan.size, 2))
    y = rng.integers(0, 2, scan.size)
    y[scan == 1] = 0  # the test window of the first checkpoint is all free
    pts = LabelledPoints(X, y, scan, np.arange(scan.size))
    r = evaluate(pts, "knn", protocol="forward", horizon=1, at=[1, 2], measure_query=False)
    first, second = r.per_checkpoint
    assert first["auc"] is None and first["n_test_occupied"] == 0
    assert second["auc"] is not None and np.isfinite(second["auc"])
    text = json.dumps(r.as_dict()["per_checkpoint"], allow_nan=False)
    assert json.loads(text)[0]["auc"] is None


# ----------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("at, match", [
    ([2, 1], r"at must be strictly increasing, got \[2, 1\] \(2 then 1\)"),
    ([1, 3, 3], r"strictly increasing, got \[1, 3, 3\] \(3 then 3\)"),
    ([0, 1], r"at must hold integers >= 1 .*got 0 in \[0, 1\]"),
    ([-2, 1], r"integers >= 1 .*got -2"),
    ([1.5, 2], r"at must hold integers .*got 1.5"),
    (["1"], r"at must hold integers .*got '1'"),
    ([True], r"at must hold integers .*got True"),
    ([], r"at must name at least one checkpoint"),
    ("1,2", r"at must be a sequence of integers .*got '1,2'"),
    (3, r"at must be a sequence of integers .*got 3"),
])
def test_bad_at(at, match):
    with pytest.raises(ValidationError, match=match):
        check_at(at)
    with pytest.raises(ValidationError, match=match):
        check_protocol_options("forward", at=at)


def test_at_beyond_the_log_says_how_to_fix(seq, monkeypatch):
    # raised before any point is sampled
    def no_sampling(*args, **kwargs):
        raise AssertionError("sampled before the options were checked")

    monkeypatch.setattr(splits_module, "scan_to_points", no_sampling)
    msg = (r"at=\[1, 2, 18\] reaches beyond the log: the last checkpoint 18 is scored on scans "
           r"\[18, 21\) \(horizon 3\), the data has 20 scans; every checkpoint needs at \+ "
           r"horizon <= 20: drop the checkpoints above 17 \(keeping \[1, 2\]\) or lower horizon")
    with pytest.raises(ValidationError, match=msg):
        make_plan(seq, "forward", horizon=3, at=[1, 2, 18])
    with pytest.raises(ValidationError, match="at=\\[1\\] reaches beyond the log.*lower horizon"):
        make_plan(seq, "forward", at=[1], horizon=20)
    with pytest.raises(ValidationError, match="at=\\[18\\].*use checkpoints <= 17"):
        evaluate(seq, "knn", protocol="forward", horizon=3, at=[18])


@pytest.mark.parametrize("protocol", ["beams", "blocks", "sparse"])
def test_at_only_with_forward(seq, protocol):
    with pytest.raises(ValidationError,
                       match=f"at applies to protocol 'forward' only, not to protocol "
                             f"'{protocol}'"):
        make_plan(seq, protocol, at=[1, 2])


def test_at_and_checkpoints_are_exclusive(seq):
    match = r"at and checkpoints are exclusive: at=\[1, 2\] .*checkpoints=3"
    with pytest.raises(ValidationError, match=match):
        check_protocol_options("forward", at=[1, 2], checkpoints=3)
    with pytest.raises(ValidationError, match=match):
        forward_checkpoints(20, 3, 3, at=[1, 2])
    with pytest.raises(ValidationError, match=match):
        evaluate(seq, "knn", protocol="forward", at=[1, 2], checkpoints=3)


# ----------------------------------------------------------------------------- sparse
def test_keep_every_above_the_beams_per_scan(seq, monkeypatch):
    assert make_holdout(seq, "sparse", keep_every=90).train_masks[0].sum() == 1
    monkeypatch.setattr(splits_module, "scan_to_points", lambda *a, **k: 1 / 0)
    with pytest.raises(ValidationError, match="keep_every=91 is above the 90 beams per scan of "
                                              "the data.*use 1 <= keep_every <= 90"):
        make_plan(seq, "sparse", keep_every=91)
    for bad in (0, -3):
        with pytest.raises(ValidationError, match=f"keep_every must be an integer >= 1, got "
                                                  f"{bad}"):
            make_plan(seq, "sparse", keep_every=bad)
    mixed = ScanSequence([Scan([0, 0, 0], np.linspace(-1, 1, n), np.ones(n), 5.0)
                          for n in (10, 30)])
    with pytest.raises(ValidationError, match=r"keep_every=31 is above the most beams in one "
                                              r"scan \(30\)"):
        make_holdout(mixed, "sparse", keep_every=31)


def test_keep_every_above_the_points_per_scan():
    pts = LabelledPoints(np.zeros((20, 2)), np.r_[np.ones(10), np.zeros(10)].astype(int),
                         np.repeat([0, 1], 10), np.arange(20))
    with pytest.raises(ValidationError, match="keep_every=11 is above the 10 points per scan"):
        split_points(pts, "sparse", keep_every=11)
    train, _ = split_points(pts, "sparse", keep_every=10)
    assert len(train) == 2


# ----------------------------------------------------------------------------- CLI
@pytest.fixture(scope="module")
def tiny_log(tmp_path_factory):
    f = tmp_path_factory.mktemp("log") / "tiny.npz"
    return save_scans(f, simulate("indoor", n_scans=8, seed=2, n_beams=60))


def test_cli_forward_at_json(tiny_log, tmp_path):
    r = runner.invoke(app, ["evaluate", str(tiny_log), "--model", "knn", "--protocol", "forward",
                            "--horizon", "3", "--at", "1,2", "--json"])
    assert r.exit_code == 0, r.output
    out = tmp_path / "out.json"
    out.write_text(r.stdout.strip().splitlines()[-1])
    d = json.loads(out.read_text())
    assert d["protocol_options"] == {"horizon": 3, "at": [1, 2]}
    assert [c["at"] for c in d["per_checkpoint"]] == [1, 2]
    assert d["n_checkpoints"] == 2 and d["n_train_scans"] == 2
    assert sum(c["n_test"] for c in d["per_checkpoint"]) == d["n_test"]
    for c in d["per_checkpoint"]:
        assert 0.5 < c["auc"] <= 1 and c["nll"] > 0
    text = runner.invoke(app, ["evaluate", str(tiny_log), "--model", "knn", "--protocol",
                               "forward", "--horizon", "3", "--at", "1, 2"])
    assert text.exit_code == 0, text.output
    assert "after 1 scans: ACC" in text.stdout and "after 2 scans: ACC" in text.stdout


@pytest.mark.parametrize("args, message", [
    (["--at", "2,1"], "at must be strictly increasing, got [2, 1]"),
    (["--at", "1,x"], "--at takes comma-separated integers (e.g. 1,2,4,8), got '1,x' ('x' is "
                      "not an integer)"),
    (["--at", "1,,2"], "(an empty entry)"),
    (["--at", "0,1"], "at must hold integers >= 1"),
    (["--at", "1,6"], "at=[1, 6] reaches beyond the log"),
    (["--at", "1,2", "--checkpoints", "2"], "at and checkpoints are exclusive"),
])
def test_cli_at_errors(tiny_log, args, message):
    r = runner.invoke(app, ["evaluate", str(tiny_log), "--model", "knn", "--protocol", "forward",
                            "--horizon", "3", *args])
    assert r.exit_code == 2, r.output
    errors = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and "Traceback" not in r.output, r.output
    assert message in errors[0]


def test_cli_at_and_keep_every_with_other_protocols(tiny_log):
    r = runner.invoke(app, ["evaluate", str(tiny_log), "--model", "knn", "--at", "1"])
    assert r.exit_code == 2 and "at applies to protocol 'forward' only" in r.output
    r = runner.invoke(app, ["evaluate", str(tiny_log), "--model", "knn", "--protocol", "sparse",
                            "--keep-every", "61"])
    assert r.exit_code == 2, r.output
    assert "keep_every=61 is above the 60 beams per scan" in r.output
