"""Metrics, the evaluation runner and end-to-end accuracy on simulated and real data."""

import numpy as np
import pytest

from potmap.data import Scan, ScanSequence, scans_to_points
from potmap.errors import ValidationError
from potmap.evaluation import compute_metrics, roc_auc
from potmap.evaluation.runner import evaluate
from potmap.sim import simulate


def test_metrics_known_values():
    m = compute_metrics([0, 0, 1, 1], [0.1, 0.6, 0.4, 0.9])
    assert m.acc == 0.5 and m.auc == 0.75
    expected = -np.mean(np.log([0.9, 0.4, 0.4, 0.9]))
    assert m.nll == pytest.approx(expected)
    assert (m.n, m.n_occupied, m.n_free) == (4, 2, 2)


def test_auc_ties_and_one_class():
    assert roc_auc([0, 1], [0.5, 0.5]) == 0.5
    assert np.isnan(roc_auc([1, 1], [0.2, 0.3]))


def test_nll_is_clipped():
    m = compute_metrics([1, 0], [0.0, 1.0])
    assert np.isfinite(m.nll) and m.nll == pytest.approx(-np.log(1e-15), rel=1e-3)


def test_metrics_bad_input():
    with pytest.raises(ValidationError, match="probabilities"):
        compute_metrics([0, 1], [0.5, np.nan])
    with pytest.raises(ValidationError, match="only 0"):
        compute_metrics([0, 3], [0.5, 0.5])
    with pytest.raises(ValidationError, match="no test points"):
        compute_metrics([], [])


@pytest.fixture(scope="module")
def indoor():
    return simulate("indoor", n_scans=60, seed=1)


def test_evaluate_bhm_indoor_beams(indoor):
    r = evaluate(indoor, "bhm", protocol="beams", seed=0)
    assert r.auc > 0.97 and r.acc > 0.9 and r.nll < 0.2
    assert r.n_train > r.n_test > 0 and r.n_train_scans == 60
    assert r.fit_ms_per_scan > 0 and r.query_us_per_point > 0
    d = r.as_dict()
    for key in ("model", "protocol", "seed", "acc", "auc", "nll", "n_train", "n_test",
                "fit_ms_per_scan", "query_us_per_point"):
        assert key in d


def test_bhm_beats_octomap_on_same_split(indoor):
    pytest.importorskip("octomap")
    b = evaluate(indoor, "bhm", protocol="beams", seed=0, measure_query=False)
    o = evaluate(indoor, "octomap", protocol="beams", seed=0, measure_query=False)
    assert b.n_test == o.n_test
    assert b.nll < o.nll
    assert b.auc >= o.auc - 0.005


def test_evaluate_point_data():
    seq = simulate("indoor", n_scans=30, seed=2)
    pts = scans_to_points(seq, random_state=0)
    r = evaluate(pts, "bhm", protocol="blocks", seed=0, measure_query=False)
    assert r.auc > 0.9
    with pytest.raises(ValidationError, match="needs scans"):
        evaluate(pts, "octomap")


def test_evaluate_bad_model(indoor):
    with pytest.raises(ValidationError, match="model must be one of"):
        evaluate(indoor, "gp")


def test_evaluate_empty():
    with pytest.raises(ValidationError):
        evaluate(ScanSequence([]), "bhm")


def test_scans_without_a_single_return_are_refused():
    a = np.linspace(-np.pi, np.pi, 180, endpoint=False)
    seq = ScanSequence([Scan([0, 0, 0], a, np.full(180, 10.0), 10.0, t) for t in range(5)])
    with pytest.raises(ValidationError, match="no return.*nothing to map"):
        evaluate(seq, "bhm", protocol="beams", seed=0, measure_query=False)


def test_all_free_test_points_score_free():
    # one wall beam per scan gives the scans a reach; every test beam is free space
    a = np.linspace(-np.pi, np.pi, 180, endpoint=False)
    r = np.full(180, 10.0)
    r[0] = 8.0
    seq = ScanSequence([Scan([0, 0, 0], a, r, 10.0, t) for t in range(5)])
    res = evaluate(seq, "bhm", protocol="beams", seed=0, measure_query=False)
    assert res.acc > 0.95


@pytest.mark.shared_data
def test_end_to_end_real_log(shared_data):
    from potmap.io import load_carmen

    path = shared_data / "radish-carmen-2d" / "csail-corrected.log.gz"
    if not path.exists():
        pytest.skip(f"{path} absent")
    scans = load_carmen(path)
    r = evaluate(scans, "bhm", protocol="blocks", seed=0, measure_query=False)
    assert r.auc > 0.96 and r.nll < 0.3
