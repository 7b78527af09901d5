"""Entropic optimal transport: a log-domain Sinkhorn solver in torch.

Problem
-------
For weighted point clouds ``x_i`` (weights ``a_i``) and ``y_j`` (weights ``b_j``), both weight
vectors normalised to sum 1, solve

    P* = argmin_P  <C, P> - eps H(P),   P 1 = a,  P^T 1 = b,

with the squared Euclidean cost ``C_ij = ||x_i - y_j||^2 / s``. The cost *normalisation*
``s`` is chosen by ``cost_norm``: ``None`` (``s = 1``, the authors' ranking solves), ``"max"``
(``s = max_ij ||x_i - y_j||^2`` over the valid pairs of each problem, the authors'
``norm="max"`` of the high-quality solve), ``"mean"``, or a positive number. ``eps`` is in the
units of the *normalised* cost, and :attr:`SinkhornResult.cost` is ``<C, P>`` in those units
(multiply by :attr:`SinkhornResult.cost_scale` for squared metres of the input coordinates).

Solver
------
Log-domain Sinkhorn on the dual potentials ``f, g`` with
``P_ij = a_i b_j exp((f_i + g_j - C_ij) / eps)``:

    f_i = -eps log sum_j b_j exp((g_j - C_ij) / eps),
    g_j = -eps log sum_i a_i exp((f_i - C_ij) / eps)      (logsumexp; never under/overflows).

*Epsilon scaling* (default on) runs a few iterations at each of a geometric ladder of
temperatures ``eps_init, eps_init * eps_decay, ...`` down to ``eps`` (warm-starting the
potentials), then iterates at ``eps`` until convergence; the fixed point is the same as without
scaling, it is only reached in far fewer iterations at small ``eps``.

*Convergence* is measured after each ``g`` update (columns exact) as the L1 error of the row
marginal, ``sum_i |(P 1)_i - a_i|`` (a mass, in [0, 2]); it is obtained for free from the next
``f`` update. It is stricter than the L2 norm that the POT library compares to ``stopThr``.

Batches and memory
------------------
Many small problems are solved in one tensor operation: give ``(B, n, d)`` / ``(B, m, d)``
points (or ``(B, n, m)`` costs) and ``(B, n)`` / ``(B, m)`` weights; ragged sizes are padded
with **zero weights** (masked out exactly, ``log 0 = -inf``). Problems whose dense cost would
exceed ``memory_budget`` bytes are solved *online*: the cost is recomputed from the coordinates
in row and column chunks that fit the budget, with a streaming logsumexp, so the ``n x m``
matrix is never held.

Examples
--------
>>> import numpy as np
>>> rng = np.random.default_rng(0)
>>> X, Y = rng.normal(size=(30, 2)), rng.normal(size=(40, 2)) + 1.0
>>> res = sinkhorn_points(X, Y, eps=0.05, cost_norm="max")
>>> bool(res.converged.all()), res.plan().shape
(True, torch.Size([30, 40]))
"""

from __future__ import annotations

import warnings

import numpy as np
import torch

from .._validation import check_in, check_int, check_positive
from ..errors import ConvergenceWarning, ValidationError
from ._sinkhorn_base import (
    _DENSE_COPIES,
    DEFAULT_MEMORY_BUDGET,
    METHODS,
    SinkhornResult,
    _check_dtype,
    _check_eps,
    _cost_scale_dense,
    _log_weights,
    _plan,
    _sqdist,
    _to_tensor,
    eps_schedule,
    sqeuclidean_cost,
)
from ._sinkhorn_dense import (
    _LEVEL_TOL,
    _dense_solve,
)
from ._sinkhorn_online import (
    _online_cost,
    _online_loop,
    _online_scale,
)

__all__ = [
    "SinkhornResult",
    "sinkhorn_log",
    "sinkhorn_points",
    "sqeuclidean_cost",
    "eps_schedule",
    "DEFAULT_MEMORY_BUDGET",
    "METHODS",
]



# ---------------------------------------------------------------------------- public solvers


def _settings(eps, max_iter, tol, eps_decay, iters_per_level, check_every):
    eps = _check_eps(eps)
    max_iter = check_int("max_iter", max_iter, minimum=1)
    tol = check_positive("tol", tol)
    eps_decay = check_positive("eps_decay", eps_decay)
    if not eps_decay < 1:
        raise ValidationError(f"eps_decay must be in (0, 1), got {eps_decay!r}")
    iters_per_level = check_int("iters_per_level", iters_per_level, minimum=1)
    check_every = check_int("check_every", check_every, minimum=1)
    return eps, max_iter, tol, eps_decay, iters_per_level, check_every


def _finish(res: SinkhornResult, warn: bool, max_iter: int) -> SinkhornResult:
    if warn and not res.all_converged:
        bad = int((~res.converged).sum())
        worst = float(res.marginal_error.max())
        warnings.warn(
            f"Sinkhorn did not converge in max_iter={max_iter} iterations at eps={res.eps:g} "
            f"({bad} of {res.converged.numel()} problems; worst marginal L1 error {worst:.2e} > "
            f"tol={res.tol:g}); increase max_iter, keep eps_scaling=True, use float64, or "
            "increase eps (reg) or tol", ConvergenceWarning, stacklevel=3)
    return res


def sinkhorn_log(a, b, C, eps: float, *, max_iter: int = 1000, tol: float = 1e-7,
             eps_scaling: bool = True, eps_init: float | None = None, eps_decay: float = 0.5,
             iters_per_level: int = 100, level_tol: float = _LEVEL_TOL, check_every: int = 10,
             dtype=torch.float64,
             method: str = "auto", relax: bool = True, return_plan: bool = False,
             warn: bool = True) -> SinkhornResult:
    """Entropic OT with a given cost matrix (log-domain Sinkhorn, optionally batched).

    Parameters
    ----------
    a : array ``(n,)`` or ``(B, n)``, or None (uniform)
        Source weights, >= 0 (zeros mark padding), normalised to sum 1 per problem.
    b : array ``(m,)`` or ``(B, m)``, or None (uniform)
    C : array ``(n, m)`` or ``(B, n, m)``
        Cost matrix (used as given; normalise it yourself or use :func:`sinkhorn_points`).
    eps : float
        Entropic regularisation, > 0, in the units of ``C``.
    max_iter : int
        Iterations at the final ``eps`` (the scaling levels come on top).
    tol : float
        Stop when the L1 marginal error of every problem is at most ``tol``.
    eps_scaling : bool
        Anneal from ``eps_init`` (default: the largest cost) by ``eps_decay`` per level,
        ``iters_per_level`` iterations per level.
    check_every : int
        Test convergence every this many iterations.
    dtype : torch.float32 or torch.float64
    return_plan : bool
        Store the dense plan in the result (it is otherwise computed on demand).
    warn : bool
        Emit :class:`~potmap.errors.ConvergenceWarning` when a problem has not converged.

    Returns
    -------
    SinkhornResult

    Raises
    ------
    ValidationError
        For ``eps <= 0``, non-finite costs or weights, negative weights or an empty problem.

    Examples
    --------
    >>> import numpy as np
    >>> C = np.array([[0.0, 1.0], [1.0, 0.0]])
    >>> r = sinkhorn_log([0.5, 0.5], [0.5, 0.5], C, eps=0.01)
    >>> np.round(r.plan().numpy(), 3).tolist()
    [[0.5, 0.0], [0.0, 0.5]]
    """
    eps, max_iter, tol, eps_decay, ipl, ce = _settings(eps, max_iter, tol, eps_decay,
                                                       iters_per_level, check_every)
    method = check_in("method", method, METHODS)
    dt = _check_dtype(dtype)
    Ct = _to_tensor("C", C, dt)
    batched = Ct.ndim == 3
    if Ct.ndim == 2:
        Ct = Ct[None]
    if Ct.ndim != 3:
        raise ValidationError(f"C must have shape (n, m) or (B, n, m), got {tuple(Ct.shape)}")
    B, n, m = Ct.shape
    if n == 0 or m == 0:
        raise ValidationError(f"C has an empty side (shape {tuple(Ct.shape)}); nothing to transport")
    la = _log_weights("a", a, n, B, dt)
    lb = _log_weights("b", b, m, B, dt)
    if eps_scaling:
        e0 = float(Ct.amax()) if eps_init is None else check_positive("eps_init", eps_init)
        levels = eps_schedule(eps, max(e0, eps), eps_decay)
    else:
        levels = [eps]
    f, g, err, it, cost = _dense_solve(Ct, la, lb, levels, max_iter, tol, ce, ipl, method, relax,
                                        level_tol)
    P = _plan(Ct, f, g, la, lb, eps)
    cost = (P * Ct).sum((1, 2))
    res = SinkhornResult(f, g, la, lb, eps, cost, torch.ones(B, dtype=dt), err, err <= tol, it,
                         batched=batched, tol=tol, _C=Ct, _plan=P if return_plan else None)
    return _finish(res, warn, max_iter)


def sinkhorn_points(X, Y, a=None, b=None, *, eps: float, cost_norm=None, max_iter: int = 1000,
                    tol: float = 1e-7, eps_scaling: bool = True, eps_init: float | None = None,
                    eps_decay: float = 0.5, iters_per_level: int = 100,
                    level_tol: float = _LEVEL_TOL, check_every: int = 10,
                    dtype=torch.float64, method: str = "auto", relax: bool = True,
                    memory_budget: int = DEFAULT_MEMORY_BUDGET, online: bool | None = None,
                    init=None, warn: bool = True) -> SinkhornResult:
    """Entropic OT between point clouds with the (normalised) squared Euclidean cost.

    Parameters
    ----------
    X : array ``(n, d)`` or ``(B, n, d)``; Y : array ``(m, d)`` or ``(B, m, d)``
    a, b : weights as in :func:`sinkhorn_log` (zeros mark padding rows of ragged batches).
    eps : float
        Regularisation in normalised cost units, > 0.
    cost_norm : None, "max", "mean" or float
        Cost normalisation ``s`` in ``C = ||x - y||^2 / s`` (per problem; padding excluded).
    memory_budget : int
        Bytes allowed for the dense cost and its temporaries; above it the solve is online
        (chunked, the ``n x m`` matrix is never formed).
    online : bool, optional
        Force the online (True) or dense (False) path.
    init : array ``(n,)`` or ``(B, n)``, optional
        Warm start for the source potentials ``f`` (e.g. a previous solution on the same
        source points); ``g`` starts from one half-step. Dense path, stabilised method only;
        the fixed point is unchanged.
    Other parameters as in :func:`sinkhorn_log`.

    Returns
    -------
    SinkhornResult
        Also knows the points, so :meth:`SinkhornResult.barycentric_map` needs no argument.

    Examples
    --------
    >>> import numpy as np
    >>> X = np.array([[0.0, 0.0], [1.0, 0.0]])
    >>> r = sinkhorn_points(X, X + [0.0, 2.0], eps=1e-3, cost_norm="max")
    >>> np.round(r.barycentric_map().numpy(), 3).tolist()
    [[0.0, 2.0], [1.0, 2.0]]
    """
    eps, max_iter, tol, eps_decay, ipl, ce = _settings(eps, max_iter, tol, eps_decay,
                                                       iters_per_level, check_every)
    method = check_in("method", method, METHODS)
    dt = _check_dtype(dtype)
    Xt = _to_tensor("X", X, dt)
    Yt = _to_tensor("Y", Y, dt)
    batched = Xt.ndim == 3
    if Xt.ndim == 2:
        Xt = Xt[None]
    if Yt.ndim == 2:
        Yt = Yt[None]
    if Xt.ndim != 3 or Yt.ndim != 3 or Xt.shape[0] != Yt.shape[0] or Xt.shape[2] != Yt.shape[2]:
        raise ValidationError(
            f"X and Y must have shapes (n, d) and (m, d), or (B, n, d) and (B, m, d); got "
            f"{tuple(np.shape(X))} and {tuple(np.shape(Y))}")
    B, n, _ = Xt.shape
    m = Yt.shape[1]
    if n == 0 or m == 0:
        raise ValidationError(f"X has {n} and Y has {m} points; both need at least one")
    la = _log_weights("a", a, n, B, dt)
    lb = _log_weights("b", b, m, B, dt)
    budget = int(check_positive("memory_budget", memory_budget))
    dense_bytes = _DENSE_COPIES * B * n * m * Xt.element_size()
    use_online = dense_bytes > budget if online is None else bool(online)
    mx, my = torch.isfinite(la), torch.isfinite(lb)
    if not use_online:
        D = _sqdist(Xt, Yt)
        scale = _cost_scale_dense(D, cost_norm, mx, my)
        Ct = D / scale[:, None, None]
        del D
        if eps_scaling:
            e0 = float(torch.where(mx[:, :, None] & my[:, None, :], Ct, torch.zeros_like(Ct)).amax()
                       ) if eps_init is None else check_positive("eps_init", eps_init)
            levels = eps_schedule(eps, max(e0, eps), eps_decay)
        else:
            levels = [eps]
        init_t = None if init is None else _to_tensor("init", init, dt).reshape(B, n)
        f, g, err, it, cost = _dense_solve(Ct, la, lb, levels, max_iter, tol, ce, ipl, method,
                                            relax, level_tol, init=init_t)
        if cost is None:
            cost = (_plan(Ct, f, g, la, lb, eps) * Ct).sum((1, 2))
    else:
        Ct = None
        scale = _online_scale(Xt, Yt, cost_norm, mx, my, budget)
        if eps_scaling:
            if eps_init is None:
                # the largest normalised cost, bounded by the two clouds' extents
                lo = torch.minimum(torch.where(mx[..., None], Xt, np.inf).amin(1),
                                   torch.where(my[..., None], Yt, np.inf).amin(1))
                hi = torch.maximum(torch.where(mx[..., None], Xt, -np.inf).amax(1),
                                   torch.where(my[..., None], Yt, -np.inf).amax(1))
                e0 = float((((hi - lo) ** 2).sum(1) / scale).max())
            else:
                e0 = check_positive("eps_init", eps_init)
            levels = eps_schedule(eps, max(e0, eps), eps_decay)
        else:
            levels = [eps]
        f, g, err, it = _online_loop(Xt, Yt, scale, la, lb, levels, max_iter, tol, ce, ipl, budget,
                                      relax, level_tol)
        cost = _online_cost(Xt, Yt, scale, f, g, la, lb, eps, budget)
    res = SinkhornResult(f, g, la, lb, eps, cost, scale, err, err <= tol, it, batched=batched,
                         tol=tol, _X=Xt, _Y=Yt, _C=Ct)
    return _finish(res, warn, max_iter)
