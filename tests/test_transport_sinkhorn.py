"""Entropic OT core: potmap's Sinkhorn against the POT library (the oracle)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from potmap.errors import ConvergenceWarning, ValidationError
from potmap.transport.sinkhorn import (
    eps_schedule,
    sinkhorn_log,
    sinkhorn_points,
    sqeuclidean_cost,
)

ot = pytest.importorskip("ot")


def _problem(seed, n=40, m=55, d=2, uniform=False):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, d))
    Y = rng.normal(size=(m, d)) * 0.7 + 0.5
    if uniform:
        a, b = np.full(n, 1 / n), np.full(m, 1 / m)
    else:
        a, b = rng.random(n) + 0.1, rng.random(m) + 0.1
        a, b = a / a.sum(), b / b.sum()
    return X, Y, a, b


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("eps", [1e-1, 1e-2, 2e-3])
@pytest.mark.parametrize("method", ["log", "stabilized"])
def test_plan_cost_marginals_match_pot(seed, eps, method):
    X, Y, a, b = _problem(seed)
    M = ot.dist(X, Y)
    M /= M.max()
    P0 = ot.sinkhorn(a, b, M, eps, method="sinkhorn_log", numItermax=200_000, stopThr=1e-13)
    r = sinkhorn_points(X, Y, a, b, eps=eps, cost_norm="max", tol=1e-11, max_iter=200_000,
                        method=method)
    P = r.plan().numpy()
    assert r.converged.all()
    np.testing.assert_allclose(P, P0, atol=1e-9)
    np.testing.assert_allclose(P.sum(1), a, atol=1e-10)
    np.testing.assert_allclose(P.sum(0), b, atol=1e-10)
    assert float(r.cost[0]) == pytest.approx(float((P0 * M).sum()), rel=1e-7)
    assert float(r.marginal_error[0]) <= 1e-11


def test_cost_matrix_solver_matches_pot_sinkhorn2():
    X, Y, a, b = _problem(3, uniform=True)
    M = ot.dist(X, Y)
    r = sinkhorn_log(a, b, M, eps=0.05, tol=1e-12, max_iter=100_000)
    P0 = ot.sinkhorn(a, b, M, 0.05, method="sinkhorn_log", stopThr=1e-14, numItermax=100_000)
    np.testing.assert_allclose(r.plan().numpy(), P0, atol=1e-10)
    assert float(r.cost[0]) == pytest.approx(float((P0 * M).sum()), rel=1e-8)


def test_float32_is_close_to_float64():
    X, Y, a, b = _problem(4)
    r64 = sinkhorn_points(X, Y, a, b, eps=1e-2, cost_norm="max", tol=1e-10)
    r32 = sinkhorn_points(X, Y, a, b, eps=1e-2, cost_norm="max", tol=1e-5, dtype=torch.float32)
    assert r32.plan().dtype == torch.float32 and r32.converged.all()
    np.testing.assert_allclose(r32.plan().double().numpy(), r64.plan().numpy(), atol=2e-6)
    assert float(r32.cost[0]) == pytest.approx(float(r64.cost[0]), rel=1e-4)


@pytest.mark.parametrize("method", ["log", "stabilized"])
def test_eps_scaling_and_relaxation_reach_the_same_fixed_point(method):
    X, Y, a, b = _problem(5, n=60, m=60)
    ref = sinkhorn_points(X, Y, a, b, eps=3e-3, cost_norm="max", tol=1e-11, max_iter=100_000,
                          eps_scaling=False, relax=False, method=method)
    for kw in (dict(eps_scaling=True), dict(relax=True), dict(eps_scaling=True, eps_decay=0.25)):
        r = sinkhorn_points(X, Y, a, b, eps=3e-3, cost_norm="max", tol=1e-11, max_iter=100_000,
                            method=method, **kw)
        np.testing.assert_allclose(r.plan().numpy(), ref.plan().numpy(), atol=1e-9)


def test_eps_schedule():
    assert eps_schedule(0.1, 1.0, 0.5) == [1.0, 0.5, 0.25, 0.125, 0.1]
    assert eps_schedule(0.1, 0.1, 0.5) == [0.1]


@pytest.mark.parametrize("method", ["log", "stabilized"])
def test_batched_equals_looped_with_ragged_padding(method):
    rng = np.random.default_rng(6)
    sizes = [(12, 30), (30, 7), (25, 25), (1, 9), (30, 30)]
    nmax, mmax = 30, 30
    X = np.zeros((len(sizes), nmax, 2))
    Y = np.zeros((len(sizes), mmax, 2))
    a = np.zeros((len(sizes), nmax))
    b = np.zeros((len(sizes), mmax))
    probs = []
    for k, (n, m) in enumerate(sizes):
        x, y = rng.normal(size=(n, 2)), rng.normal(size=(m, 2)) + k * 0.3
        wa, wb = rng.random(n) + 0.2, rng.random(m) + 0.2
        X[k, :n], Y[k, :m], a[k, :n], b[k, :m] = x, y, wa, wb
        probs.append((x, y, wa, wb))
    rb = sinkhorn_points(X, Y, a, b, eps=0.02, cost_norm="max", tol=1e-11, max_iter=50_000,
                         method=method)
    Pb = rb.plan().numpy()
    Tb = rb.barycentric_map().numpy()
    for k, (x, y, wa, wb) in enumerate(probs):
        r = sinkhorn_points(x, y, wa, wb, eps=0.02, cost_norm="max", tol=1e-11, max_iter=50_000,
                            method=method)
        n, m = x.shape[0], y.shape[0]
        np.testing.assert_allclose(Pb[k, :n, :m], r.plan().numpy(), atol=1e-10)
        assert np.abs(Pb[k, n:, :]).max(initial=0) == 0 and np.abs(Pb[k, :, m:]).max(initial=0) == 0
        assert float(rb.cost[k]) == pytest.approx(float(r.cost[0]), rel=1e-8)
        np.testing.assert_allclose(Tb[k, :n], r.barycentric_map().numpy(), atol=1e-9)


def test_chunked_online_equals_dense_and_respects_the_budget():
    X, Y, a, b = _problem(7, n=300, m=260)
    dense = sinkhorn_points(X, Y, a, b, eps=5e-3, cost_norm="max", tol=1e-10, max_iter=50_000,
                            online=False)
    # a budget of 40 kB: chunks of at most a few rows of the 300 x 260 matrix (624 kB)
    online = sinkhorn_points(X, Y, a, b, eps=5e-3, cost_norm="max", tol=1e-10, max_iter=50_000,
                             memory_budget=40_000)
    assert online._C is None  # the dense cost matrix was never stored
    # potentials are defined up to a constant (f + c, g - c): compare plans
    np.testing.assert_allclose(online.plan().numpy(), dense.plan().numpy(), atol=1e-11)
    assert float(online.cost[0]) == pytest.approx(float(dense.cost[0]), rel=1e-8)
    np.testing.assert_allclose(online.barycentric_map().numpy(), dense.barycentric_map().numpy(),
                               atol=1e-9)
    assert float(online.cost_scale[0]) == pytest.approx(float(dense.cost_scale[0]))


def test_online_large_problem_runs_without_dense_matrix():
    rng = np.random.default_rng(8)
    X, Y = rng.normal(size=(1500, 2)), rng.normal(size=(1200, 2)) + 0.2
    # dense would need 4 x 1500 x 1200 x 8 bytes = 58 MB; the budget allows 1 MB
    r = sinkhorn_points(X, Y, eps=0.1, cost_norm="max", tol=1e-5, memory_budget=2 ** 20)
    assert r._C is None and r.converged.all()
    T = r.barycentric_map().numpy()
    assert T.shape == (1500, 2) and np.isfinite(T).all()


@pytest.mark.parametrize("bad", [0.0, -1e-3, float("nan"), float("inf"), "x"])
def test_eps_must_be_positive(bad):
    X, Y, a, b = _problem(9)
    with pytest.raises(ValidationError, match="eps"):
        sinkhorn_points(X, Y, eps=bad)
    with pytest.raises(ValidationError, match="eps"):
        sinkhorn_log(a, b, ot.dist(X, Y), eps=bad)


def test_bad_inputs_raise_clear_errors():
    X, Y, a, b = _problem(10)
    Xn = X.copy()
    Xn[3, 1] = np.nan
    with pytest.raises(ValidationError, match="NaN"):
        sinkhorn_points(Xn, Y, eps=0.1)
    with pytest.raises(ValidationError, match="at least one"):
        sinkhorn_points(np.zeros((0, 2)), Y, eps=0.1)
    with pytest.raises(ValidationError, match="positive weight"):
        sinkhorn_points(X, Y, np.zeros(len(X)), b, eps=0.1)
    with pytest.raises(ValidationError, match=">= 0"):
        sinkhorn_points(X, Y, -a, b, eps=0.1)
    with pytest.raises(ValidationError, match="cost_norm"):
        sinkhorn_points(X, Y, eps=0.1, cost_norm="median")
    with pytest.raises(ValidationError, match="dtype"):
        sinkhorn_points(X, Y, eps=0.1, dtype="int8")
    with pytest.raises(ValidationError, match="method"):
        sinkhorn_points(X, Y, eps=0.1, method="knopp")


def test_non_convergence_warns_and_reports():
    X, Y, a, b = _problem(11)
    with pytest.warns(ConvergenceWarning, match="max_iter"):
        r = sinkhorn_points(X, Y, a, b, eps=1e-4, cost_norm="max", max_iter=3, tol=1e-12,
                            eps_scaling=False)
    assert not r.converged.any() and float(r.marginal_error[0]) > 1e-12
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        sinkhorn_points(X, Y, a, b, eps=1e-4, cost_norm="max", max_iter=3, warn=False)


def test_sqeuclidean_cost_normalisations():
    X = np.array([[0.0, 0.0], [1.0, 0.0]])
    Y = np.array([[0.0, 2.0]])
    C, s = sqeuclidean_cost(X, Y)
    np.testing.assert_allclose(C.numpy(), [[4.0], [5.0]])
    C, s = sqeuclidean_cost(X, Y, cost_norm="max")
    assert float(s[0]) == pytest.approx(5.0) and float(C.max()) == pytest.approx(1.0)
    C, s = sqeuclidean_cost(X, Y, cost_norm="mean")
    assert float(s[0]) == pytest.approx(4.5)
    C, s = sqeuclidean_cost(X, Y, cost_norm=2.0)
    np.testing.assert_allclose(C.numpy(), [[2.0], [2.5]])


def test_newton_polishes_a_batch_of_scan_sector_sizes_with_several_threads():
    # five problems of two 144-beam sectors each (n + m = 288), the batch a 360-beam scan's
    # couplings make, solved with two intra-op threads: Newton's systems are solved correctly
    # (torch's batched LU is not, there) and every problem reaches a tight tolerance
    rng = np.random.default_rng(3)
    X = np.stack([np.c_[rng.uniform(0, 4, 144), rng.choice([0.0, 2.0], 144)] for _ in range(5)])
    Y = X + rng.normal(scale=0.02, size=X.shape) + [0.3, 0.1]
    old = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        r = sinkhorn_points(X, Y, eps=0.01, tol=1e-9, max_iter=300, warn=False)
    finally:
        torch.set_num_threads(old)
    assert r.all_converged, r.marginal_error
    assert float(r.marginal_error.max()) <= 1e-9
