"""BayesianHilbertMap.set_prior: a prior for weights still at the plain prior, never over data."""

from __future__ import annotations

import numpy as np
import pytest

from potmap.errors import ValidationError
from potmap.models.bhm import BayesianHilbertMap


def _weight_at(m: BayesianHilbertMap, x) -> tuple[float, float]:
    g = m.grid_
    i, j = np.rint((np.asarray(x) - np.asarray(g.origin)) / g.spacing).astype(int)
    k = i * g.shape[1] + j
    return float(m.mean_[k]), float(m.var_[k])


def test_set_prior_sets_unseen_weights_once_and_never_overwrites_data():
    m = BayesianHilbertMap(hinge_spacing=0.5, area=(0, 0, 10, 10), coarse_spacing=None, bias=False)
    # an unfitted map is initialised by set_prior; the node nearest each point gets the prior
    assert m.set_prior([[2.0, 2.0], [2.1, 1.9]], [3.0, 5.0], [0.5, 1.5]) == 1
    mean, var = _weight_at(m, (2.0, 2.0))
    assert (mean, var) == pytest.approx((4.0, 1.0))   # averaged over the points naming it
    assert m.predict_proba([[2.0, 2.0]])[0, 1] > 0.85
    # a second call does not change a weight that is no longer at the plain prior
    assert m.set_prior([[2.0, 2.0]], [-7.0], [0.1]) == 0
    assert _weight_at(m, (2.0, 2.0)) == pytest.approx((4.0, 1.0))
    # data absorbed by partial_fit are never overwritten by a later prior
    rng = np.random.default_rng(0)
    X = rng.uniform(6, 8, (200, 2))
    m.partial_fit(X, np.zeros(200))
    before = _weight_at(m, (7.0, 7.0))
    assert before[0] < 0
    assert m.set_prior([[7.0, 7.0], [9.0, 1.0]], [10.0, 2.0], [1.0, 1.0]) == 1
    assert _weight_at(m, (7.0, 7.0)) == pytest.approx(before)
    assert _weight_at(m, (9.0, 1.0)) == pytest.approx((2.0, 1.0))
    # and the prior is a prior: data that contradict it win
    m.partial_fit(np.tile([[9.0, 1.0]], (60, 1)), np.zeros(60))
    assert m.predict_proba([[9.0, 1.0]])[0, 1] < 0.3


def test_set_prior_grows_the_lattice_and_checks_its_input():
    m = BayesianHilbertMap(hinge_spacing=0.5)
    m.partial_fit(np.array([[0.0, 0.0], [1.0, 1.0]]), np.array([1, 0]))
    assert m.set_prior([[40.0, -30.0]], [2.0], [1.0]) == 1
    assert _weight_at(m, (40.0, -30.0)) == pytest.approx((2.0, 1.0))
    assert m.set_prior(np.zeros((0, 2)), [], []) == 0
    with pytest.raises(ValidationError, match="one mean and one var"):
        m.set_prior([[0.0, 0.0]], [1.0, 2.0], [1.0])
    with pytest.raises(ValidationError, match="var finite and > 0"):
        m.set_prior([[0.0, 0.0]], [1.0], [0.0])
    with pytest.raises(ValidationError, match="finite"):
        m.set_prior([[0.0, 0.0]], [np.nan], [1.0])
    with pytest.raises(ValidationError, match="covariance='diag'"):
        BayesianHilbertMap(covariance="full", area=(0, 0, 2, 2)).set_prior(
            [[0.0, 0.0]], [1.0], [1.0])
