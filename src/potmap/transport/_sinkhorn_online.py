"""Online Sinkhorn: costs recomputed from coordinates in chunks (no dense n x m matrix).

Internal to :mod:`potmap.transport.sinkhorn`.
"""

from __future__ import annotations

import torch

from ._sinkhorn_base import (
    _DENSE_COPIES,
    _check_norm,
    _plan,
    _sqdist,
)
from ._sinkhorn_dense import (
    _LEVEL_TOL,
    _levels_loop,
)


def _chunk_rows(budget: int, B: int, m: int, itemsize: int) -> int:
    return max(1, int(budget // (_DENSE_COPIES * itemsize * max(1, B * m))))


def _online_lse_rows(X, Y, scale, h, eps, step):
    """``logsumexp_j(h_j - C_ij/eps)`` for all rows, in row chunks: ``(B, n)``."""
    out = torch.empty(X.shape[0], X.shape[1], dtype=X.dtype)
    inv = 1.0 / (scale[:, None, None] * eps)
    for s in range(0, X.shape[1], step):
        Cc = _sqdist(X[:, s:s + step], Y)
        out[:, s:s + step] = torch.logsumexp(h[:, None, :] - Cc * inv, dim=2)
    return out


def _online_loop(X, Y, scale, la, lb, levels, max_iter, tol, check_every, iters_per_level, budget,
                 relax=True, level_tol=_LEVEL_TOL):
    B, n, _ = X.shape
    m = Y.shape[1]
    isz = X.element_size()
    step_r = _chunk_rows(budget, B, m, isz)
    step_c = _chunk_rows(budget, B, n, isz)

    def fns(eps):
        return (lambda h: _online_lse_rows(X, Y, scale, h, eps, step_r),
                lambda h: _online_lse_rows(Y, X, scale, h, eps, step_c))

    return _levels_loop(fns, B, n, m, la, lb, levels, max_iter, tol, check_every,
                        iters_per_level, relax, X.dtype, level_tol)


def _online_cost(X, Y, scale, f, g, la, lb, eps, budget) -> torch.Tensor:
    B, n, _ = X.shape
    step = _chunk_rows(budget, B, Y.shape[1], X.element_size())
    tot = torch.zeros(B, dtype=X.dtype)
    for s in range(0, n, step):
        Cc = _sqdist(X[:, s:s + step], Y) / scale[:, None, None]
        P = _plan(Cc, f[:, s:s + step], g, la[:, s:s + step], lb, eps)
        tot += (P * Cc).sum((1, 2))
    return tot


def _online_scale(X, Y, cost_norm, mx, my, budget) -> torch.Tensor:
    B, n, _ = X.shape
    cost_norm = _check_norm(cost_norm)
    if cost_norm is None:
        return torch.ones(B, dtype=X.dtype)
    if not isinstance(cost_norm, str):
        return torch.full((B,), float(cost_norm), dtype=X.dtype)
    step = _chunk_rows(budget, B, Y.shape[1], X.element_size())
    acc = torch.zeros(B, dtype=X.dtype)
    cnt = torch.zeros(B, dtype=X.dtype)
    for s in range(0, n, step):
        D = _sqdist(X[:, s:s + step], Y)
        valid = mx[:, s:s + step, None] & my[:, None, :]
        D = torch.where(valid, D, torch.zeros_like(D))
        if cost_norm == "max":
            acc = torch.maximum(acc, D.amax((1, 2)))
        else:
            acc += D.sum((1, 2))
            cnt += valid.sum((1, 2))
    s_ = acc if cost_norm == "max" else acc / cnt.clamp(min=1)
    return torch.where(s_ > 0, s_, torch.ones_like(s_))
