"""The compiled BHM update (design and EM) against their numpy references (the lattice features and the
Jaakkola-Jordan EM with scipy products)."""

import numpy as np
import pytest
import scipy.sparse as sp

from potmap.features import HingeGrid, lengthscale_to_gamma
from potmap.models.bhm import BayesianHilbertMap
from potmap.models.bhm import _compiled as K
from potmap.models.jj import jj_system, pcg, spmv


def _csr(active, indptr, indices, data, n):
    return sp.csr_matrix((data, indices.astype(np.int64), indptr.astype(np.int64)),
                         shape=(n, active.size))


def _reference_design(grids, starts, bias_index, X):
    """Every lattice's features and a bias column, restricted to the columns some point
    reaches (in increasing weight order)."""
    blocks = [g.features(X) for g in grids]
    cols = [start + np.flatnonzero(np.asarray((b != 0).sum(0)).ravel())
            for b, start in zip(blocks, starts, strict=True)]
    full = sp.hstack([b[:, c - s] for b, c, s in zip(blocks, cols, starts, strict=True)]).toarray()
    active = np.concatenate(cols)
    if bias_index >= 0:
        full = np.hstack([full, np.ones((X.shape[0], 1))])
        active = np.append(active, bias_index)
    return active, full


def _arrays(grids, starts, bias_index):
    sts = [g.stencil() for g in grids]
    return (np.array([g.origin for g in grids]), np.array([g.spacing for g in grids]),
            np.array([g.shape for g in grids], dtype=np.int64),
            np.array([g.gamma * g.spacing ** 2 for g in grids]),
            np.array([(g.radius / g.spacing) ** 2 for g in grids]),
            np.vstack(sts).astype(np.int64),
            np.concatenate([[0], np.cumsum([s.shape[0] for s in sts])]).astype(np.int64),
            np.asarray(starts, dtype=np.int64), bias_index,
            np.full(sum(g.n_hinges for g in grids), -1, dtype=np.int32))


def _sorted_columns(active, F):
    """``active`` and the columns of the dense ``F`` in increasing weight order."""
    order = np.argsort(active, kind="stable")
    return active[order], F[:, order]


@pytest.mark.parametrize(("bias", "fine_lengthscale"), [(True, 0.125), (False, 0.125),
                                                        (True, 0.015)])
def test_local_design_equals_the_lattice_features(bias, fine_lengthscale):
    # 0.015 m kernels on a 0.25 m lattice: gamma * spacing**2 = 139 > 100, the direct exps
    fine = HingeGrid.from_area((0, 0, 6, 4), 0.25, lengthscale_to_gamma(fine_lengthscale))
    coarse = HingeGrid.from_area((-3, -3, 9, 7), 2.0, lengthscale_to_gamma(1.0))
    grids, starts = [fine, coarse], [0, fine.n_hinges]
    bias_index = fine.n_hinges + coarse.n_hinges if bias else -1
    rng = np.random.default_rng(3)
    # points inside, near the edges, and far outside both lattices
    X = np.vstack([rng.uniform(-1, 7, (400, 2)), [[1e6, -1e6], [-50.0, 2.0]]])
    arrays = _arrays(grids, starts, bias_index)
    active, indptr, indices, data = K.local_design(X, *arrays)
    ref_active, ref = _reference_design(grids, starts, bias_index, X)
    got_active, got = _sorted_columns(active,
                                      _csr(active, indptr, indices, data, X.shape[0]).toarray())
    np.testing.assert_array_equal(got_active, ref_active)
    np.testing.assert_allclose(got, ref, rtol=1e-13, atol=1e-300)
    if bias:
        assert active[-1] == bias_index  # the bias is the last column
    # columns are numbered as the points first reach them, and the scratch map is reset
    lattice_cols = indices[indices < active.size - (1 if bias else 0)]
    first = np.unique(lattice_cols, return_index=True)[1]
    assert np.all(np.diff(first) > 0)
    assert np.all(arrays[-1] == -1)
    again = K.local_design(X, *arrays)
    for a, b in zip(again, (active, indptr, indices, data), strict=True):
        np.testing.assert_array_equal(a, b)
    # the far points reach no lattice node: their rows hold only the bias
    assert np.all(np.diff(indptr)[-2:] == (1 if bias else 0))


def test_local_design_of_no_points_and_of_points_off_the_lattice():
    g = HingeGrid.from_area((0, 0, 4, 4), 0.5, lengthscale_to_gamma(0.25))
    arrays = _arrays([g], [0], 25)
    active, indptr, indices, data = K.local_design(np.zeros((0, 2)), *arrays)
    assert active.tolist() == [25] and indptr.tolist() == [0] and indices.size == 0
    active, indptr, indices, data = K.local_design(np.array([[1e5, 1e5]]), *arrays)
    assert active.tolist() == [25] and indices.tolist() == [0] and data.tolist() == [1.0]
    # points spanning 2,000 km (a fit with a given area): the window is cut to the lattice, or
    # it would need about 1e13 cells; the points inside keep their neighbours
    X = np.array([[1e6, 1e6], [2.0, 2.0], [-1e6, 3.0]])
    active, indptr, indices, data = K.local_design(X, *arrays)
    np.testing.assert_array_equal(np.diff(indptr), [1, g.features([[2.0, 2.0]]).nnz + 1, 1])
    assert active[-1] == 25 and active[:-1].max() < g.n_hinges


def _reference_em(F, y, m0, p0, n_iter, tol, rtol):
    FT, F2T = F.T.tocsr(), F.multiply(F).T.tocsr()
    F2 = F.multiply(F).tocsr()
    b = p0 * m0 + spmv(FT, y - 0.5)
    xi = np.sqrt(spmv(F, m0) ** 2 + spmv(F2, 1.0 / p0))
    m = m0.copy()
    for it in range(1, n_iter + 1):
        _, diag, matvec = jj_system(p0, F, FT, F2T, xi)
        m, _, _ = pcg(matvec, b, diag, m, rtol=rtol, maxiter=2000)
        xi_new = np.sqrt(spmv(F, m) ** 2 + spmv(F2, 1.0 / diag))
        change = float(np.max(np.abs(xi_new - xi) / (1.0 + xi_new)))
        xi = xi_new
        if change <= tol:
            break
    return m, diag, it, change


def test_em_update_equals_the_numpy_reference():
    g = HingeGrid.from_area((0, 0, 5, 5), 0.5, lengthscale_to_gamma(0.4))
    rng = np.random.default_rng(0)
    X = rng.uniform(0, 5, (300, 2))
    y = (X[:, 0] + 0.3 * rng.standard_normal(300) > 2.5).astype(float)
    active, indptr, indices, data = K.local_design(X, *_arrays([g], [0], g.n_hinges))
    m0 = rng.normal(0, 0.5, active.size)
    p0 = rng.uniform(0.1, 3.0, active.size)
    m, diag, it, converged, change, n_cg = K.em_update(indptr, indices, data, y, m0, p0, 40,
                                                       1e-3, 1e-12, 2000)
    F = _csr(active, indptr, indices, data, X.shape[0])
    rm, rdiag, rit, rchange = _reference_em(F, y, m0, p0, 40, 1e-3, 1e-12)
    assert it == rit and converged and rchange <= 1e-3 and n_cg > it
    np.testing.assert_allclose(m, rm, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(diag, rdiag, rtol=1e-12)
    assert change == pytest.approx(rchange, rel=1e-6, abs=1e-12)
    # the precision only grows: each weight gains 2 lambda phi^2 from the data
    assert np.all(diag > p0)


def test_bhm_scan_update_matches_a_dense_reference():
    """One partial_fit equals the mean-field update written with dense numpy products."""
    rng = np.random.default_rng(5)
    X = rng.uniform(0, 4, (250, 2))
    y = (np.hypot(X[:, 0] - 2, X[:, 1] - 2) < 1.0).astype(float)
    bhm = BayesianHilbertMap(scan_n_iter=4, precision_discount=1.0).partial_fit(X, y)
    blocks = bhm._blocks()
    Phi = np.hstack([g.features(X).toarray() for g, _ in blocks] + [np.ones((250, 1))])
    p0 = np.concatenate([np.full(g.n_hinges, bhm.checked_params()["prior_var"] ** -1.0)
                         if i == 0 else np.full(g.n_hinges, 1.0 / bhm.checked_params()["coarse"][2])
                         for i, (g, _) in enumerate(blocks)] + [[1.0 / bhm.prior_var]])
    m, xi = np.zeros(Phi.shape[1]), np.sqrt(Phi ** 2 @ (1.0 / p0))
    for _ in range(4):
        lam2 = 2.0 * np.where(xi < 1e-4, 0.125, np.tanh(xi / 2) / (4 * np.maximum(xi, 1e-300)))
        P = np.diag(p0) + (Phi.T * lam2) @ Phi
        m = np.linalg.solve(P, Phi.T @ (y - 0.5))
        xi = np.sqrt((Phi @ m) ** 2 + Phi ** 2 @ (1.0 / np.diag(P)))
    # the CG solve stops at a relative residual of 1e-5: equal logits, precisions to rounding
    touched = np.abs(Phi).sum(0) > 0
    np.testing.assert_allclose(Phi @ bhm.mean_[:Phi.shape[1]], Phi @ m, rtol=1e-3, atol=1e-3)
    np.testing.assert_allclose(bhm._prec[touched], np.diag(P)[touched], rtol=1e-3)
