"""Sparse RBF features against a dense reference."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from potmap.errors import ValidationError
from potmap.features import (
    HingeGrid,
    dense_rbf_features,
    gamma_to_lengthscale,
    lengthscale_to_gamma,
    rbf_features,
)


def test_lengthscale_gamma_roundtrip():
    assert gamma_to_lengthscale(lengthscale_to_gamma(0.3)) == pytest.approx(0.3)
    assert lengthscale_to_gamma(1.0) == pytest.approx(0.5)


def test_rbf_features_match_dense_within_cutoff():
    rng = np.random.default_rng(0)
    X = rng.uniform(-2, 2, (300, 2))
    H = rng.uniform(-2, 2, (80, 2))
    g = rng.uniform(0.5, 20, 80)
    F = rbf_features(X, H, g, cutoff=3.0).toarray()
    D = dense_rbf_features(X, H, g)
    d = np.sqrt(((X[:, None] - H[None]) ** 2).sum(-1))
    inside = d <= 3.0 * gamma_to_lengthscale(g)[None]
    np.testing.assert_allclose(F[inside], D[inside], rtol=1e-12)
    assert (F[~inside] == 0).all()
    # truncation error is bounded by exp(-cutoff^2 / 2)
    assert np.abs(F - D).max() <= np.exp(-4.5) + 1e-12


def test_rbf_features_mixed_widths_and_chunks_match_dense(monkeypatch):
    """Width groups and point chunks give exactly the truncated dense matrix."""
    import potmap.features as features

    monkeypatch.setattr(features, "_CHUNK_POINTS", 37)  # many chunks, a ragged last one
    rng = np.random.default_rng(3)
    X = rng.uniform(-10, 10, (400, 2))
    H = rng.uniform(-10, 10, (90, 2))
    ls = np.r_[rng.uniform(0.1, 0.3, 60), rng.uniform(1.0, 2.0, 25), rng.uniform(4.0, 6.0, 5)]
    g = lengthscale_to_gamma(ls)
    F = rbf_features(X, H, g, cutoff=3.0)
    d = np.sqrt(((X[:, None] - H[None]) ** 2).sum(-1))
    expected = np.where(d <= 3.0 * ls[None], dense_rbf_features(X, H, g), 0.0)
    np.testing.assert_allclose(F.toarray(), expected, rtol=1e-12, atol=0)
    assert F.nnz == int((expected > 0).sum())


def test_grid_features_equal_kdtree_features():
    g = HingeGrid.from_area((0, 0, 6, 4), 0.5, lengthscale_to_gamma(0.25))
    X = np.random.default_rng(1).uniform(-1, 7, (500, 2))
    A = g.features(X).toarray()
    B = rbf_features(X, g.hinges(), g.gamma, cutoff=g.cutoff).toarray()
    np.testing.assert_allclose(A, B, atol=1e-14)
    # the per-offset iteration of the queries: outside (bounds-checked) and inside (fast) paths
    for pts in (X, np.random.default_rng(2).uniform(1.5, 4.5, (300, 2))):
        acc = np.zeros((pts.shape[0], g.n_hinges))
        for flat, phi, ok in g.iter_offsets(pts):
            assert (phi[~ok] == 0).all()
            np.add.at(acc, (np.arange(pts.shape[0])[ok], flat[ok]), phi[ok])
        np.testing.assert_allclose(acc, g.features(pts).toarray(), atol=1e-14)


@pytest.mark.parametrize("reach", [0.4, 1.0, 1.75, 2.5, 3.2])
def test_grid_stencil_holds_every_reachable_node(reach):
    """A brute-force check: every node within ``reach`` spacings of a point of the base cell
    is in the (one-sided) stencil, and every stencil offset is reachable."""
    g = HingeGrid((0.0, 0.0), 1.0, (1, 1), lengthscale_to_gamma(reach / 3.5), 3.5)
    st = {tuple(o) for o in g.stencil().tolist()}
    f = np.random.default_rng(0).uniform(0, 1, (40000, 2))
    f = np.vstack([f, [[0, 0], [0, 0.999999], [0.999999, 0], [0.999999, 0.999999]]])
    hit = set()
    for di in range(-5, 7):
        for dj in range(-5, 7):
            if (((f - [di, dj]) ** 2).sum(1) <= reach ** 2).any():
                hit.add((di, dj))
    assert hit <= st
    assert len(st - hit) <= 4 * int(np.ceil(reach)) + 4  # only boundary cases unreached


@settings(max_examples=30, deadline=None)
@given(st.floats(1e-3, 1e3), st.floats(-1e6, 1e6), st.floats(-1e6, 1e6))
def test_features_finite_for_extreme_inputs(gamma, x, y):
    F = rbf_features([[x, y]], [[0.0, 0.0], [1.0, 1.0]], gamma)
    assert np.isfinite(F.toarray()).all()
    assert (F.toarray() >= 0).all() and (F.toarray() <= 1).all()


def test_feature_errors():
    with pytest.raises(ValidationError, match="gammas must be finite and > 0"):
        rbf_features([[0, 0]], [[0, 0]], -1.0)
    with pytest.raises(ValidationError, match="hinge_spacing must be > 0"):
        HingeGrid.from_area((0, 0, 1, 1), -0.5, 1.0)
    with pytest.raises(ValidationError, match="gamma must be > 0"):
        HingeGrid.from_area((0, 0, 1, 1), 0.5, 0.0)
    with pytest.raises(ValidationError, match="area must be"):
        HingeGrid.from_area((0, 0, -1, 1), 0.5, 1.0)
    with pytest.raises(ValidationError, match="non-finite"):
        rbf_features([[np.nan, 0]], [[0, 0]], 1.0)
