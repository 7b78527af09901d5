"""Barycentric and out-of-sample maps, and the ot.da-style SinkhornTransport."""

from __future__ import annotations

import numpy as np
import pytest

from potmap.errors import NotFittedError, ValidationError
from potmap.transport.displacement import (
    SinkhornTransport,
    knn_displacement,
    nearest_displacement,
    out_of_sample_map,
)

ot = pytest.importorskip("ot")


def _clouds(seed=0, n=50, m=60):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n, 2)), rng.normal(size=(m, 2)) * 0.8 + [2.0, -1.0]


@pytest.mark.parametrize("norm,reg", [(None, 0.5), ("max", 1e-2), ("max", 2e-3)])
def test_matches_pot_sinkhorn_transport(norm, reg):
    Xs, Xt = _clouds(1)
    ref = ot.da.SinkhornTransport(reg_e=reg, method="sinkhorn_log", max_iter=100_000, tol=1e-13,
                                  norm=norm, out_of_sample_map="ferradans")
    ref.fit(Xs=Xs, Xt=Xt)
    st = SinkhornTransport(reg_e=reg, norm=norm, tol=1e-12, max_iter=100_000).fit(Xs, Xt)
    np.testing.assert_allclose(st.coupling_, ref.coupling_, atol=1e-10)
    np.testing.assert_allclose(st.cost_, ref.cost_, rtol=1e-10, atol=1e-12)
    assert st.transport_cost_ == pytest.approx(float((ref.cost_ * ref.coupling_).sum()), rel=1e-7)
    # in-sample: the barycentric map
    np.testing.assert_allclose(st.transform(Xs), ref.transform(Xs=Xs), atol=1e-8)
    # out of sample: Ferradans' nearest-sample displacement, as POT's 'ferradans' map
    H = np.random.default_rng(2).normal(size=(30, 2))
    np.testing.assert_allclose(st.transform(H), ref.transform(Xs=H), atol=1e-8)
    assert st.log_["converged"] and st.log_["n_iter"] > 0


def test_barycentric_map_definition():
    Xs, Xt = _clouds(3, 20, 25)
    st = SinkhornTransport(reg_e=0.05, norm="max", tol=1e-12).fit(Xs, Xt)
    P = st.coupling_
    np.testing.assert_allclose(st.transform(), P @ Xt / P.sum(1, keepdims=True), atol=1e-10)


def test_translation_is_recovered_out_of_sample():
    rng = np.random.default_rng(4)
    Xs = rng.uniform(0, 1, size=(80, 2))
    shift = np.array([3.0, -2.0])
    for oos in ("ferradans", "knn"):
        st = SinkhornTransport(reg_e=1e-3, norm="max", out_of_sample_map=oos).fit(Xs, Xs + shift)
        H = rng.uniform(0.2, 0.8, size=(20, 2))
        np.testing.assert_allclose(st.transform(H), H + shift, atol=0.05)


def test_nearest_and_knn_displacement():
    Xs = np.array([[0.0, 0.0], [10.0, 0.0]])
    Ts = np.array([[1.0, 0.0], [10.0, 4.0]])
    np.testing.assert_allclose(nearest_displacement([[0.5, 0.5]], Xs, Ts), [[1.5, 0.5]])
    # on a sample, knn with the default bandwidth reduces to that sample's displacement
    np.testing.assert_allclose(knn_displacement(Xs, Xs, Ts, k=2), Ts, atol=1e-12)
    # halfway, both displacements get equal weight
    np.testing.assert_allclose(knn_displacement([[5.0, 0.0]], Xs, Ts, k=2), [[5.5, 2.0]])
    np.testing.assert_allclose(out_of_sample_map([[5.0, 0.0]], Xs, Ts, "knn", k=2), [[5.5, 2.0]])
    assert nearest_displacement(np.zeros((0, 2)), Xs, Ts).shape == (0, 2)
    with pytest.raises(ValidationError):
        out_of_sample_map([[0.0, 0.0]], Xs, Ts, "continuous")
    with pytest.raises(ValidationError):
        nearest_displacement([[0.0, 0.0]], Xs, Ts[:1])


def test_not_fitted_and_bad_reg():
    with pytest.raises(NotFittedError):
        SinkhornTransport().transform([[0.0, 0.0]])
    Xs, Xt = _clouds(5, 5, 5)
    for bad in (0.0, -1.0):
        with pytest.raises(ValidationError, match="eps"):
            SinkhornTransport(reg_e=bad).fit(Xs, Xt)
    assert SinkhornTransport(reg=0.3).reg_e == 0.3
