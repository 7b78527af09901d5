"""Online RePOT: the transport as the prior of the sequential BHM update."""

from __future__ import annotations

import numpy as np
import pytest

from potmap.data import Scan
from potmap.data.splits import make_holdout
from potmap.errors import FileFormatError, NotFittedError, ValidationError
from potmap.evaluation import evaluate_transfer
from potmap.evaluation.runner import evaluate
from potmap.models.bhm import BayesianHilbertMap
from potmap.models.kernel_map import KernelMap
from potmap.transport import OnlineRePOT, transfer


def _wall_prior():
    return KernelMap([[5.0, 5.0]], [8.0], [4.0], [0.01])


def test_transported_prior_where_no_data_and_data_win_where_they_disagree():
    X = np.random.default_rng(0).uniform(0, 2, (300, 2))
    y = np.zeros(300)
    rep = OnlineRePOT(None, hinge_spacing=0.25, bias=False)
    rep.absorb(_wall_prior(), X, y)
    plain = BayesianHilbertMap(hinge_spacing=0.25, bias=False).partial_fit(X, y)
    # the transported wall is predicted where no data were seen (through the uncertainty of
    # the coarse lattice's prior under it); plain BHM says "free", what its coarse kernels saw
    assert rep.predict_proba([[5.0, 5.0]])[0, 1] > 0.7
    assert plain.predict_proba([[5.0, 5.0]])[0, 1] < 0.5
    # the same kernels again (an identical scan) leave the prior as it is
    n = rep.n_primed_
    rep.absorb(_wall_prior(), np.zeros((0, 2)), np.zeros(0))
    assert rep.n_primed_ == n
    # the data of the next scans overrule a wrong prior
    for _ in range(3):
        rep.absorb(_wall_prior(), np.tile([[5.0, 5.0]], (40, 1)), np.zeros(40))
    assert rep.predict_proba([[5.0, 5.0]])[0, 1] < 0.3
    # both projections put the wall in place
    for proj in ("snap", "sample"):
        r = OnlineRePOT(None, projection=proj, var_scale=1.0, prior_var=10.0,
                        bias=False).absorb(
            _wall_prior(), X, y)
        assert r.predict_proba([[5.0, 5.0]])[0, 1] > 0.7


def test_estimator_conventions_and_files(town_transfer, tmp_path):
    atoms, tgt = town_transfer
    rep = OnlineRePOT(atoms, bias=True)
    with pytest.raises(NotFittedError):
        rep.predict_proba([[0.0, 0.0]])
    assert rep.get_params()["bias"] is True and "atoms" in rep.get_params()
    assert rep.fit(tgt[:6]) is rep
    assert rep.n_scans_ == 6 and 1 <= rep.n_transported_ <= 6 and rep.n_primed_ > 0
    Q = tgt[5].hits()[::5]
    p = rep.predict_proba(Q)
    assert p.shape == (len(Q), 2) and np.allclose(p.sum(1), 1.0) and np.isfinite(p).all()
    path = rep.save(tmp_path / "rep.npz")
    back = OnlineRePOT.load(path)
    np.testing.assert_allclose(back.predict_proba(Q), p)
    with pytest.raises(ValidationError, match="no atoms"):
        back.partial_fit(tgt[6])
    OnlineRePOT.load(path, atoms=atoms).partial_fit(tgt[6])   # with atoms it goes on
    rep.bhm_.save(tmp_path / "bhm.npz")
    with pytest.raises(FileFormatError):
        OnlineRePOT.load(tmp_path / "bhm.npz")
    for bad, match in (({"projection": "nearest"}, "projection"), ({"var_scale": 0}, "var_scale"),
                       ({"min_var": 100.0}, "min_var"), ({"hinge_spacing": -1}, "hinge_spacing")):
        with pytest.raises(ValidationError, match=match):
            OnlineRePOT(atoms, **bad).fit(tgt[:2])
    with pytest.raises(ValidationError, match="AtomDictionary"):
        OnlineRePOT("atoms.npz").fit(tgt[:2])


def test_the_transported_kernels_cost_little_where_the_map_has_not_looked_yet(town_transfer):
    """``forward`` (the next scans, before the map sees them): online RePOT is BHM (its own
    lattices, prior and points) plus the transported kernels, and those kernels cost the map
    little AUC and NLL there, where a wrong prior would show; the single-lattice BHM is below
    both on NLL. Measured, not a law: on the shared logs RePOT is about BHM's equal, not above
    it (docs/transport.md)."""
    from potmap.models.bhm import SINGLE_SCALE

    atoms, tgt = town_transfer
    kw = {"horizon": 3, "checkpoints": 3}
    rep = evaluate_transfer(tgt, atoms, "repot", "forward", seed=0, measure_query=False,
                            repot_params={"hinge_spacing": 1.0}, **kw)
    same = evaluate(tgt, "bhm", protocol="forward", seed=0, measure_query=False,
                    params={"hinge_spacing": 1.0}, **kw)
    single = evaluate(tgt, "bhm", protocol="forward", seed=0, measure_query=False,
                      params={**SINGLE_SCALE, "hinge_spacing": 1.0}, **kw)
    assert rep["n_train"] == same.n_train          # exactly BHM's training points
    assert rep["auc"] >= same.auc - 0.002, (rep["auc"], same.auc)
    assert rep["nll"] <= same.nll + 0.005, (rep["nll"], same.nll)
    assert max(rep["nll"], same.nll) < single.nll
    assert 0 < rep["n_transported_scans"] < len(tgt) and rep["n_primed"] > 0


def test_online_repot_never_sees_a_test_beam(town_transfer, monkeypatch):
    atoms, tgt = town_transfer
    seen = []
    real = BayesianHilbertMap.partial_fit

    def spy(self, X, y):
        seen.append(np.array(X, copy=True))
        return real(self, X, y)

    monkeypatch.setattr(BayesianHilbertMap, "partial_fit", spy)
    r = evaluate_transfer(tgt, atoms, "repot", "beams", seed=3, measure_query=False)
    test = make_holdout(tgt, "beams", 3).test_points(tgt)
    fitted = np.concatenate(seen)
    a = np.round(fitted, 9).view([("x", float), ("y", float)]).ravel()
    b = np.round(test.X, 9).view([("x", float), ("y", float)]).ravel()
    assert not np.isin(b, a).any()
    assert r["n_train"] == fitted.shape[0]


def test_transfer_refine_is_online_and_bad_scans_never_give_nan(town_transfer):
    atoms, tgt = town_transfer
    km = transfer(tgt[:4], atoms, refine=True)
    assert len(km) > 0 and np.isfinite(km.weight_mean).all()
    # a target of one scan, and a scan with no return at all: a map, never NaN
    blind = Scan(tgt[0].pose, tgt[0].angles, np.full(tgt[0].n_beams, tgt[0].max_range),
                 tgt[0].max_range)
    for seq in ([tgt[0]], [blind], [blind, tgt[1]]):
        rep = OnlineRePOT(atoms).fit(seq)
        p = rep.predict_proba(tgt[1].hits()[::7])
        assert np.isfinite(p).all()
    # far from everything: the prior, with its bias (which acts only over its data) or without
    assert OnlineRePOT(atoms).fit([blind, tgt[1]]).predict_proba([[1e4, 1e4]])[0, 1] == \
        pytest.approx(0.5)
    assert np.allclose(OnlineRePOT(atoms, bias=False).fit([blind]).predict_proba([[1e4, 1e4]]),
                       0.5)
    with pytest.raises(ValidationError, match="pose must be finite"):
        Scan([np.nan, 0, 0], tgt[0].angles, tgt[0].ranges, tgt[0].max_range)
    with pytest.raises(ValidationError, match="no scans"):
        OnlineRePOT(atoms).fit([])
    with pytest.raises(ValidationError, match="Scan"):
        OnlineRePOT(atoms).partial_fit("scan")
