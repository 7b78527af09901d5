"""RePOT (refined transport) and evaluate_transfer: training beams only, same splits."""

from __future__ import annotations

import numpy as np
import pytest

from potmap.data.splits import make_holdout
from potmap.errors import NotFittedError, ValidationError
from potmap.evaluation import evaluate_transfer
from potmap.evaluation.runner import EvaluationResult
from potmap.models.kernel_map import KernelMap
from potmap.models.repot import RePOT, point_ids
from potmap.sim import simulate
from potmap.transport import build_atoms


@pytest.fixture(scope="module")
def setup():
    src = simulate("town1", n_scans=40, n_beams=180, seed=0)
    tgt = simulate("town2", n_scans=12, n_beams=180, seed=1)
    atoms = build_atoms([src], n_atoms=6, source_model="bhm", hinge_spacing=1.0)
    return atoms, tgt


def test_repot_never_reads_a_test_beam(setup, monkeypatch):
    atoms, tgt = setup
    import potmap.models.repot as rp

    seen = []
    real = rp.rbf_features

    def spy(X, *a, **k):
        seen.append(np.array(X, copy=True))
        return real(X, *a, **k)

    monkeypatch.setattr(rp, "rbf_features", spy)
    r = evaluate_transfer(tgt, atoms, "repot-batch", "beams", seed=3, measure_query=False)
    hold = make_holdout(tgt, "beams", 3)
    test = hold.test_points(tgt)
    fitted = np.concatenate(seen)
    # not one fitted point is a test point ...
    a = np.round(fitted, 9).view([("x", float), ("y", float)]).ravel()
    b = np.round(test.X, 9).view([("x", float), ("y", float)]).ravel()
    assert not np.isin(b, a).any()
    # ... and RePOT's own record agrees (evaluate_transfer also asserts it)
    assert r["n_train"] == fitted.shape[0]


def test_fitted_id_record_and_assertion(setup):
    atoms, tgt = setup
    from potmap.transport import ParameterTransport

    hold = make_holdout(tgt, "beams", 0)
    train, test = hold.train_points(tgt), hold.test_points(tgt)
    km = ParameterTransport(atoms).fit(hold.train_scans(tgt)[0]).kernel_map_
    rep = RePOT(km).fit(train)
    np.testing.assert_array_equal(rep.fitted_ids_, point_ids(train))
    rep.assert_not_fitted_on(test)
    with pytest.raises(AssertionError, match="test beams"):
        rep.assert_not_fitted_on(train)
    # only the weights change
    out = rep.kernel_map_  # the prior's background lattice refined as kernels, after its own
    base = km.with_lattice_kernels()
    np.testing.assert_array_equal(out.hinges, base.hinges)
    np.testing.assert_array_equal(out.gammas, base.gammas)
    assert not np.array_equal(out.weight_mean, km.weight_mean)
    # refining helps on the held-out beams
    from potmap.evaluation.metrics import compute_metrics

    before = compute_metrics(test.y, km.predict_proba(test.X)[:, 1])
    after = compute_metrics(test.y, rep.predict_proba(test.X)[:, 1])
    assert after.auc > before.auc and after.nll < before.nll


def test_evaluate_transfer_fields_and_protocols(setup):
    atoms, tgt = setup
    fields = set(EvaluationResult.__dataclass_fields__) - {"estimator"}
    pot = evaluate_transfer(tgt, atoms, "pot", "beams", seed=0)
    assert fields <= set(pot) and pot["model"] == "pot" and pot["adapt_ms_per_scan"] > 0
    assert 0.5 < pot["auc"] <= 1.0 and pot["n_kernels"] > 0 and pot["refine_s"] == 0.0
    rep = evaluate_transfer(tgt, atoms, "repot", "beams", seed=0, measure_query=False)
    assert rep["auc"] > pot["auc"] and rep["n_test"] == pot["n_test"]
    blocks = evaluate_transfer(tgt, atoms, "pot", "blocks", seed=1, measure_query=False)
    assert blocks["protocol"] == "blocks" and blocks["n_train_scans"] < len(tgt)
    with pytest.raises(ValidationError, match="model"):
        evaluate_transfer(tgt, atoms, "bhm")


def test_repot_sequential_and_bad_input():
    prior = KernelMap([[0.0, 0.0], [2.0, 0.0]], [2.0, 2.0], [0.0, 0.0], [1.0, 1.0])
    X = np.array([[0.0, 0.0]] * 10 + [[2.0, 0.0]] * 10)
    y = np.r_[np.ones(10), np.zeros(10)]
    seq = RePOT(prior)
    for k in range(0, 20, 5):
        seq.partial_fit(X[k:k + 5], y[k:k + 5], ids=np.arange(k, k + 5))
    p = seq.predict_proba([[0.0, 0.0], [2.0, 0.0]])[:, 1]
    assert p[0] > 0.8 and p[1] < 0.2 and seq.n_points_ == 20
    assert seq.fitted_ids_.tolist() == list(range(20))
    with pytest.raises(NotFittedError):
        RePOT(prior).predict_proba([[0.0, 0.0]])
    with pytest.raises(ValidationError, match="no kernels"):
        RePOT(KernelMap(np.zeros((0, 2)), [], [], [])).fit(X, y)
    with pytest.raises(ValidationError, match="KernelMap"):
        RePOT("map").fit(X, y)
    with pytest.raises(ValidationError):
        RePOT(prior).fit(np.full((2, 2), np.nan), [0, 1])
    with pytest.raises(ValidationError, match="X and y"):
        RePOT(prior).fit(X)


def test_fill_adds_kernels_only_in_the_transport_gaps():
    """``fill_spacing`` covers data the transported kernels do not reach, nowhere else."""
    rng = np.random.default_rng(0)
    # transported kernels cover x < 10 only; the data reach x = 30 (free beyond 10 m)
    hinges = np.stack(np.meshgrid(np.arange(0.0, 10.0), np.arange(0.0, 10.0)), -1).reshape(-1, 2)
    prior = KernelMap(hinges, np.full(len(hinges), 2.0), np.zeros(len(hinges)),
                      np.ones(len(hinges)), extra={"scan": np.zeros(len(hinges), dtype=int)})
    X = rng.uniform([0.0, 0.0], [30.0, 9.0], (3000, 2))
    y = ((X[:, 0] < 10) & (X[:, 1] > 6)).astype(float)  # occupied only inside the covered part
    plain = RePOT(prior).fit(X, y)
    filled = RePOT(prior, fill_spacing=1.0).fit(X, y)
    km = filled.kernel_map_
    added = km.hinges[km.extra["fill"]]
    assert filled.n_fill_ == len(added) > 0 and len(km) == len(prior) + filled.n_fill_
    # no fill kernel within one spacing of a transported hinge, none far from the data
    from scipy.spatial import cKDTree
    assert cKDTree(hinges).query(added)[0].min() > 1.0
    assert cKDTree(X).query(added)[0].max() <= 1.0
    assert (km.extra["scan"][km.extra["fill"]] == -1).all()
    # the transported kernels keep their hinges and gammas
    np.testing.assert_array_equal(km.hinges[: len(prior)], hinges)
    # beyond the transported kernels the filled map learns "free" from its own kernels;
    # without them (and without a bias) nothing is known there
    far = np.array([[20.0, 2.0], [25.0, 7.0]])
    assert (filled.predict_proba(far)[:, 1] < 0.05).all()
    np.testing.assert_allclose(RePOT(prior, bias=False).fit(X, y).predict_proba(far)[:, 1], 0.5)
    # space nobody observed stays unknown: with fill there is no bias by default, and the
    # plain RePOT's bias acts only over the data it was learned on
    unseen = np.array([[60.0, 50.0]])
    assert filled.predict_proba(unseen)[0, 1] == pytest.approx(0.5)
    assert plain.predict_proba(unseen)[0, 1] == pytest.approx(0.5)
    assert len(filled.mean_) == len(km) and len(plain.mean_) == len(prior) + 1
    # "auto": twice the transported kernels' median lengthscale (gamma 2 -> 0.5 m -> 1 m)
    auto = RePOT(prior, fill_spacing="auto").fit(X, y)
    assert auto.fill_spacing_ == pytest.approx(1.0) and auto.n_fill_ == filled.n_fill_
    for bad in (0.0, "coarse"):
        with pytest.raises(ValidationError, match="fill_spacing"):
            RePOT(prior, fill_spacing=bad).fit(X, y)


def test_fill_pads_every_kind_of_metadata():
    """Fill kernels get "not transported" metadata of each extra's own dtype and shape."""
    hinges = np.array([[0.0, 0.0], [1.0, 0.0]])
    extra = {"scan": np.array([3, 4]), "time": np.array([0.5, 1.5]),
             "code": np.array([7, 8], dtype=np.uint8), "flag": np.array([True, False]),
             "source": np.array(["a", "b"]), "xy": np.ones((2, 2))}
    prior = KernelMap(hinges, [2.0, 2.0], [0.0, 0.0], [1.0, 1.0], extra=extra)
    X = np.random.default_rng(0).uniform([0, -1], [8, 1], (400, 2))
    y = (X[:, 0] < 1).astype(float)
    km = RePOT(prior, fill_spacing=1.0).fit(X, y).kernel_map_
    f = km.extra["fill"]
    assert f.dtype == bool and f.sum() > 0 and not f[:2].any()
    for k, v in extra.items():
        assert km.extra[k].dtype == v.dtype and km.extra[k].shape[1:] == v.shape[1:], k
    assert (km.extra["scan"][f] == -1).all() and np.isnan(km.extra["time"][f]).all()
    assert (km.extra["code"][f] == 255).all() and not km.extra["flag"][f].any()
    assert (km.extra["source"][f] == "").all()
    # refining a filled map again keeps the old fill kernels marked
    again = RePOT(km, fill_spacing=1.0).fit(X, y).kernel_map_
    assert again.extra["fill"][: len(km)].tolist() == f.tolist()
    # nothing to fill: the flag is still there, all False
    none = RePOT(prior, fill_spacing=1.0).fit(np.array([[0.0, 0.0], [1.0, 0.0]]), [1, 0])
    assert none.n_fill_ == 0 and none.kernel_map_.extra["fill"].tolist() == [False, False]
    with pytest.raises(ValidationError, match="fill_spacing"):
        RePOT(prior, fill_spacing=True).fit(X, y)
