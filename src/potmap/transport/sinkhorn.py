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

import math
import warnings
from dataclasses import dataclass, field

import numpy as np
import torch

from .._validation import check_in, check_int, check_positive
from ..errors import ConvergenceWarning, ValidationError

__all__ = [
    "SinkhornResult",
    "sinkhorn_log",
    "sinkhorn_points",
    "sqeuclidean_cost",
    "eps_schedule",
    "DEFAULT_MEMORY_BUDGET",
    "METHODS",
]

#: solver variants: "log" (logsumexp every iteration), "stabilized" (log-stabilised with
#: absorption: matrix-vector products between absorptions), "auto" (stabilized, falling back to
#: log if a scaling overflows; the online path is always "log")
METHODS = ("auto", "log", "stabilized")
#: default memory budget (bytes) for the dense cost matrix and its temporaries
DEFAULT_MEMORY_BUDGET = 256 * 2 ** 20
_DENSE_COPIES = 4  # cost, scaled kernel and two temporaries of the same size


# ---------------------------------------------------------------------------- result


@dataclass(eq=False)
class SinkhornResult:
    """Outcome of a Sinkhorn solve (single or batched).

    Attributes
    ----------
    f, g : Tensor, shape ``(B, n)`` and ``(B, m)``
        Dual potentials in normalised cost units (entries of zero-weight points are finite
        but meaningless).
    log_a, log_b : Tensor, shape ``(B, n)`` and ``(B, m)``
        Log of the normalised weights (``-inf`` for padding).
    eps : float
        Final regularisation, in normalised cost units.
    cost : Tensor, shape ``(B,)``
        Transport cost ``<C, P>`` of the entropic plan (no entropy term), normalised units.
    cost_scale : Tensor, shape ``(B,)``
        The normalisation ``s`` of each problem (``C = ||x - y||^2 / s``).
    marginal_error : Tensor, shape ``(B,)``
        L1 error of the row marginal at the returned potentials.
    converged : Tensor of bool, shape ``(B,)``
    n_iter : int
        Iterations run in total (all eps levels).
    batched : bool
        False when the inputs had no batch dimension (then :meth:`plan` drops it too).
    """

    f: torch.Tensor
    g: torch.Tensor
    log_a: torch.Tensor
    log_b: torch.Tensor
    eps: float
    cost: torch.Tensor
    cost_scale: torch.Tensor
    marginal_error: torch.Tensor
    converged: torch.Tensor
    n_iter: int
    batched: bool = True
    tol: float = 0.0
    _X: torch.Tensor | None = field(default=None, repr=False)
    _Y: torch.Tensor | None = field(default=None, repr=False)
    _C: torch.Tensor | None = field(default=None, repr=False)
    _plan: torch.Tensor | None = field(default=None, repr=False)

    @property
    def all_converged(self) -> bool:
        return bool(self.converged.all())

    def cost_matrix(self) -> torch.Tensor:
        """The (normalised) cost matrix ``(B, n, m)`` (dense; recomputed for online solves)."""
        if self._C is not None:
            C = self._C
        else:
            C = _sqdist(self._X, self._Y) / self.cost_scale[:, None, None]
        return C if self.batched else C[0]

    def plan(self) -> torch.Tensor:
        """The transport plan ``P`` (dense, ``(B, n, m)`` or ``(n, m)``)."""
        if self._plan is None:
            C = self.cost_matrix()
            if not self.batched:
                C = C[None]
            self._plan = _plan(C, self.f, self.g, self.log_a, self.log_b, self.eps)
        return self._plan if self.batched else self._plan[0]

    def barycentric_map(self, Y=None) -> torch.Tensor:
        """``T(x_i) = sum_j P_ij y_j / sum_j P_ij`` for every source point ``x_i``.

        ``Y`` defaults to the target points the problem was built from (:func:`sinkhorn_points`).
        Computed as a softmax over ``j`` in row chunks (no dense plan for online solves).
        Rows of zero-weight (padding) points are returned as 0.
        """
        Yt = self._Y if Y is None else torch.as_tensor(Y, dtype=self.f.dtype)
        if Yt is None:
            raise ValidationError("barycentric_map needs Y for a problem given as a cost matrix")
        if Yt.ndim == 2:
            Yt = Yt[None].expand(self.f.shape[0], -1, -1)
        out = torch.zeros(self.f.shape[0], self.f.shape[1], Yt.shape[-1], dtype=self.f.dtype)
        gb = self.g / self.eps + self.log_b
        n = self.f.shape[1]
        step = max(1, int(DEFAULT_MEMORY_BUDGET // (_DENSE_COPIES * 8 * max(1, Yt.shape[1])
                                                    * self.f.shape[0])))
        for s in range(0, n, step):
            if self._C is not None:
                Cc = self._C[:, s:s + step]
            else:
                Cc = _sqdist(self._X[:, s:s + step], Yt) / self.cost_scale[:, None, None]
            w = torch.softmax(gb[:, None, :] - Cc / self.eps, dim=-1)
            out[:, s:s + step] = w @ Yt
        out = torch.where(torch.isfinite(self.log_a)[..., None], out, torch.zeros_like(out))
        return out if self.batched else out[0]


# ---------------------------------------------------------------------------- helpers


def _sqdist(X: torch.Tensor, Y: torch.Tensor) -> torch.Tensor:
    """Squared distances ``(B, n, m)`` between ``(B, n, d)`` and ``(B, m, d)``.

    ``|x|^2 + |y|^2 - 2 x.y`` by one batched matrix product, clamped at 0 (coordinates are
    centred by the callers, so cancellation is negligible at the working precision).
    """
    x2 = (X * X).sum(-1)
    y2 = (Y * Y).sum(-1)
    D = torch.baddbmm(x2[:, :, None] + y2[:, None, :], X, Y.transpose(1, 2), alpha=-2.0)
    return D.clamp_(min=0.0)


def sqeuclidean_cost(X, Y, *, cost_norm=None, wx=None, wy=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Normalised squared Euclidean cost and its scale.

    Parameters
    ----------
    X, Y : array ``(n, d)`` / ``(m, d)`` or batched ``(B, n, d)`` / ``(B, m, d)``
    cost_norm : None, "max", "mean" or float
        ``C = ||x - y||^2 / s``; see the module docstring.
    wx, wy : optional weights; zero-weight (padding) points are ignored by "max" and "mean".

    Returns
    -------
    C : Tensor ``(B, n, m)`` (or ``(n, m)`` for unbatched input); s : Tensor ``(B,)``

    Examples
    --------
    >>> C, s = sqeuclidean_cost([[0.0, 0.0]], [[3.0, 4.0]], cost_norm=None)
    >>> float(C[0, 0]), float(s[0])
    (25.0, 1.0)
    """
    Xt = torch.as_tensor(np.asarray(X) if not torch.is_tensor(X) else X, dtype=torch.float64)
    Yt = torch.as_tensor(np.asarray(Y) if not torch.is_tensor(Y) else Y, dtype=torch.float64)
    batched = Xt.ndim == 3
    if not batched:
        Xt, Yt = Xt[None], Yt[None]
    D = _sqdist(Xt, Yt)
    mx = None if wx is None else torch.as_tensor(np.asarray(wx)).reshape(Xt.shape[:2]) > 0
    my = None if wy is None else torch.as_tensor(np.asarray(wy)).reshape(Yt.shape[:2]) > 0
    s = _cost_scale_dense(D, cost_norm, mx, my)
    C = D / s[:, None, None]
    return (C if batched else C[0]), s


def _check_norm(cost_norm):
    if cost_norm is None or cost_norm in ("max", "mean"):
        return cost_norm
    if isinstance(cost_norm, str):
        raise ValidationError(f"cost_norm must be None, 'max', 'mean' or a positive number, got {cost_norm!r}")
    return check_positive("cost_norm", cost_norm)


def _cost_scale_dense(D: torch.Tensor, cost_norm, mx=None, my=None) -> torch.Tensor:
    B = D.shape[0]
    cost_norm = _check_norm(cost_norm)
    if cost_norm is None:
        return torch.ones(B, dtype=D.dtype)
    if not isinstance(cost_norm, str):
        return torch.full((B,), float(cost_norm), dtype=D.dtype)
    valid = torch.ones_like(D, dtype=torch.bool)
    if mx is not None:
        valid = valid & mx[:, :, None]
    if my is not None:
        valid = valid & my[:, None, :]
    if cost_norm == "max":
        s = torch.where(valid, D, torch.zeros_like(D)).amax(dim=(1, 2))
    else:
        s = torch.where(valid, D, torch.zeros_like(D)).sum(dim=(1, 2)) / valid.sum(dim=(1, 2)).clamp(min=1)
    return torch.where(s > 0, s, torch.ones_like(s))


def eps_schedule(eps: float, eps_init: float, eps_decay: float) -> list[float]:
    """The temperatures of epsilon scaling: ``eps_init * eps_decay**k`` above ``eps``, then ``eps``.

    Examples
    --------
    >>> eps_schedule(0.1, 1.0, 0.5)
    [1.0, 0.5, 0.25, 0.125, 0.1]
    """
    levels = []
    e = float(eps_init)
    while e > eps * (1 + 1e-9):
        levels.append(e)
        e *= eps_decay
    levels.append(float(eps))
    return levels


def _plan(C, f, g, la, lb, eps) -> torch.Tensor:
    return torch.exp((f[:, :, None] + g[:, None, :] - C) / eps + la[:, :, None] + lb[:, None, :])


def _to_tensor(name: str, x, dtype) -> torch.Tensor:
    t = x.detach() if torch.is_tensor(x) else torch.as_tensor(np.asarray(x, dtype=np.float64))
    t = t.to(dtype)
    if not torch.isfinite(t).all():
        raise ValidationError(f"{name} contains NaN or infinite values; only finite values are allowed")
    return t


def _log_weights(name: str, w, n: int, B: int, dtype) -> torch.Tensor:
    if w is None:
        w = torch.full((B, n), 1.0, dtype=dtype)
    else:
        w = _to_tensor(name, w, dtype)
        if w.ndim == 1:
            w = w[None]
        if w.shape != (B, n):
            raise ValidationError(f"{name} must have shape ({n},) or ({B}, {n}), got {tuple(w.shape)}")
        if (w < 0).any():
            raise ValidationError(f"{name} must be >= 0 (zero weights mark padding)")
    tot = w.sum(1, keepdim=True)
    if (tot <= 0).any():
        k = int(torch.nonzero(tot[:, 0] <= 0)[0, 0])
        raise ValidationError(
            f"{name}: problem {k} has no point with positive weight; every problem needs at least "
            "one point on each side (skip empty problems before solving)")
    return torch.log(w / tot)


def _check_eps(eps) -> float:
    try:
        e = float(eps)
    except (TypeError, ValueError):
        raise ValidationError(f"eps (the entropic regularisation) must be a number, got {eps!r}") from None
    if not math.isfinite(e) or e <= 0:
        raise ValidationError(
            f"eps (the entropic regularisation) must be a finite number > 0, got {eps!r}")
    return e


def _check_dtype(dtype) -> torch.dtype:
    if dtype in (torch.float32, "float32", np.float32):
        return torch.float32
    if dtype in (torch.float64, "float64", np.float64, None):
        return torch.float64
    raise ValidationError(f"dtype must be float32 or float64, got {dtype!r}")


# ---------------------------------------------------------------------------- core loops
#
# Both loops share the same control flow:
#   * a ladder of temperatures (eps scaling); at intermediate levels ``iters_per_level`` plain
#     iterations, at the final level iterations until convergence or ``max_iter``;
#   * the marginal error sum_i |(P1)_i - a_i| + sum_j |(P^T 1)_j - b_j| of the current iterate,
#     obtained from quantities the next update computes anyway (no extra pass);
#   * adaptive over-relaxation at the final level (``relax=True``): after two plain checks,
#     each problem's contraction rate theta (per iteration, from the decay of its marginal
#     error) sets omega = 2 / (1 + sqrt(1 - theta)) (capped at ``_OMEGA_MAX``), the optimal
#     relaxation of the linearised iteration (Thibault et al. 2017; Lehmann et al. 2021). A
#     problem whose error grows between checks goes back to omega = 1. The fixed point is that
#     of plain Sinkhorn.

_OMEGA_MAX = 1.9
#: marginal error at which an intermediate eps level stops (capped by iters_per_level)
_LEVEL_TOL = 1e-3
#: problems with n + m at most this get Sinkhorn-Newton polishing (method="auto", float64)
_NEWTON_MAX = 256
#: ... and batches whose Newton systems cost at most this (B (n + m)^3)
_NEWTON_FLOPS = 4e7
#: ... once Sinkhorn has brought the marginal error below this
_NEWTON_SWITCH = 1e-2


class _Relax:
    """Per-problem over-relaxation driven by the marginal error at each convergence check.

    While a problem iterates plainly (omega = 1), the ratio of its errors at successive checks
    estimates the contraction rate; once two successive ratios agree within 10 %, omega is set
    to ``2 / (1 + sqrt(1 - theta))`` with ``theta`` the per-iteration rate. A relaxed problem
    whose error grows between checks halves its excess ``omega - 1`` (back to 1 below 1.05).
    """

    def __init__(self, B: int, dtype, enabled: bool, check_every: int):
        self.omega = torch.ones(B, 1, dtype=dtype)
        self.enabled = enabled
        self.k = check_every
        self.prev: torch.Tensor | None = None
        self.prev_ratio: torch.Tensor | None = None

    @property
    def active(self) -> bool:
        return self.enabled and bool((self.omega > 1).any())

    def select(self, keep: torch.Tensor) -> None:
        self.omega = self.omega[keep]
        if self.prev is not None:
            self.prev = self.prev[keep]
        if self.prev_ratio is not None:
            self.prev_ratio = self.prev_ratio[keep]

    def update(self, err: torch.Tensor) -> None:
        if not self.enabled:
            return
        if self.prev is not None:
            ratio = (err / self.prev.clamp(min=1e-300)).clamp(min=0.0)
            om = self.omega[:, 0]
            plain = om == 1
            if self.prev_ratio is not None:
                stable = ((ratio - self.prev_ratio).abs() <= 0.1 * self.prev_ratio) & (ratio < 1)
                theta = ratio.clamp(max=0.9999) ** (1.0 / self.k)
                target = (2.0 / (1.0 + torch.sqrt(1.0 - theta))).clamp(1.0, _OMEGA_MAX)
                om = torch.where(plain & stable, target, om)
            backed = 1.0 + 0.5 * (om - 1.0)
            backed = torch.where(backed < 1.05, torch.ones_like(backed), backed)
            om = torch.where(~plain & (ratio >= 1), backed, om)
            self.omega[:, 0] = om
            self.prev_ratio = ratio
        self.prev = err


def _initial(C, la, lb, eps, init):
    """Starting potentials: zeros, or a warm start ``f0`` (with ``g`` from one half-step)."""
    B, n, m = C.shape
    if init is None:
        return torch.zeros(B, n, dtype=C.dtype), torch.zeros(B, m, dtype=C.dtype)
    f0 = torch.where(torch.isfinite(la), init.to(C.dtype), 0.0)
    g0 = -eps * torch.logsumexp((f0 / eps + la)[:, :, None] - C / eps, dim=1)
    return f0, torch.where(torch.isfinite(lb), g0, 0.0)


def _levels_loop(step_fns, B, n, m, la, lb, levels, max_iter, tol, check_every, iters_per_level,
                 relax, dtype, level_tol):
    """Generic log-domain loop; ``step_fns(eps)`` gives (row_lse, col_lse) at that temperature.

    ``row_lse(h)[b, i] = logsumexp_j(h[b, j] - C[b, i, j] / eps)``,
    ``col_lse(h)[b, j] = logsumexp_i(h[b, i] - C[b, i, j] / eps)``.
    """
    a, b = torch.exp(la), torch.exp(lb)
    f = torch.zeros(B, n, dtype=dtype)
    g = torch.zeros(B, m, dtype=dtype)
    err = torch.full((B,), float("inf"), dtype=dtype)
    total = 0
    for li, eps in enumerate(levels):
        last = li == len(levels) - 1
        row_lse, col_lse = step_fns(eps)
        alpha, beta = f / eps, g / eps
        rel = _Relax(B, dtype, relax, check_every)
        M = None
        n_here = max_iter if last else iters_per_level
        tol_here = tol if last else max(tol, level_tol)
        broke = False
        for it in range(n_here):
            L = row_lse(beta + lb)
            if M is not None and (it + 1) % check_every == 0:
                err = ((torch.exp(alpha + la + L) - a).abs().sum(1)
                       + (torch.exp(beta + lb + M) - b).abs().sum(1))
                if float(err.max()) <= tol_here:
                    broke = True
                    break
                rel.update(err)
            if rel.active:
                alpha = alpha + rel.omega * (-L - alpha)
            else:
                alpha = -L
            M = col_lse(alpha + la)
            if rel.active:
                beta = beta + rel.omega * (-M - beta)
            else:
                beta = -M
            total += 1
        if last and not broke:
            L = row_lse(beta + lb)
            err = ((torch.exp(alpha + la + L) - a).abs().sum(1)
                   + (torch.exp(beta + lb + M) - b).abs().sum(1)) if M is not None else \
                (torch.exp(alpha + la + L) - a).abs().sum(1)
        f, g = alpha * eps, beta * eps
    return f, g, err, total


def _dense_loop(C, la, lb, levels, max_iter, tol, check_every, iters_per_level, relax=True,
                level_tol=_LEVEL_TOL):
    """Log-domain iterations on a dense ``(B, n, m)`` cost; returns f, g, err, n_iter."""
    B, n, m = C.shape

    def fns(eps):
        K = C / (-eps)
        return (lambda h: torch.logsumexp(K + h[:, None, :], dim=2),
                lambda h: torch.logsumexp(K + h[:, :, None], dim=1))

    return _levels_loop(fns, B, n, m, la, lb, levels, max_iter, tol, check_every,
                        iters_per_level, relax, C.dtype, level_tol)


def _stabilized_loop(C, la, lb, levels, max_iter, tol, check_every, iters_per_level,
                     tau: float, relax: bool = True, level_tol: float = 1e-3,
                     compact: bool = True, init=None):
    """Log-stabilised Sinkhorn with absorption (Schmitzer 2019) on a dense ``(B, n, m)`` cost.

    The potentials ``f, g`` stay in the log domain; between absorptions the iteration works on
    the scalings ``u, v`` of the absorbed, weighted kernel
    ``K_ij = a_i b_j exp((f_i + g_j - C_ij) / eps)`` (so ``P = diag(u) K diag(v)``):
    ``u = a / (K v)``, ``v = b / (K^T u)`` -- two batched matrix-vector products per iteration
    instead of two logsumexp passes. Absorption (``f += eps log u``, ...) happens at every change
    of ``eps`` and whenever ``|log u|`` or ``|log v|`` exceeds ``tau``. At the final eps,
    problems that have converged leave the batch (``compact``), so a batch costs what its
    problems need, not what its slowest one needs. Returns None if a scaling stops being
    finite or positive (the caller then falls back to the log loop).
    """
    B, n, m = C.shape
    dt = C.dtype
    F = torch.zeros(B, n, dtype=dt)
    G = torch.zeros(B, m, dtype=dt)
    ERR = torch.full((B,), float("inf"), dtype=dt)
    idx = torch.arange(B)
    f, g = _initial(C, la, lb, levels[0], init)
    total = 0
    err = ERR.clone()
    a, b = torch.exp(la), torch.exp(lb)
    mx, my = torch.isfinite(la), torch.isfinite(lb)
    # scalings are 1 at (and after) every absorption; padding rows / columns keep scaling 1
    # and a zero kernel row / column, so they never produce 0/0
    ia = torch.where(mx, a, torch.ones_like(a))
    ib = torch.where(my, b, torch.ones_like(b))

    # entries this far below 1 are negligible; flushing them to exact zero keeps subnormal
    # floats (100x slower arithmetic) out of the matrix-vector products
    lim = -60.0 if dt == torch.float32 else -600.0  # with |log u|, |log v| <= tau: no subnormals

    def kernel(f, g, eps, Cn, la, lb):
        E = ((f / eps + la)[:, :, None] + (g / eps + lb)[:, None, :]).sub_(Cn)
        return torch.exp(E).masked_fill_(E < lim, 0.0)  # exp(-inf) = 0 on padding

    COST = torch.zeros(B, dtype=dt)

    def cost_of(K, u, v, C):
        return torch.bmm(u[:, None, :], K * C).bmm(v[:, :, None])[:, 0, 0]

    for li, eps in enumerate(levels):
        last = li == len(levels) - 1
        Cn = C / eps
        K = kernel(f, g, eps, Cn, la, lb)
        Kt = K.transpose(1, 2).contiguous()  # row-vector products are the fast bmm layout
        u = torch.ones_like(f)
        v = torch.ones_like(g)
        rel = _Relax(f.shape[0], dt, relax, check_every)
        relaxed = False
        Ktu = None
        n_here = max_iter if last else iters_per_level
        tol_here = tol if last else max(tol, level_tol)
        broke = False
        for it in range(n_here):
            Kv = torch.bmm(v[:, None, :], Kt)[:, 0, :]
            if Ktu is not None and (it + 1) % check_every == 0:
                # P 1 = u * Kv and P^T 1 = v * Ktu at the current (u, v)
                err = (u * Kv - a).abs().sum(1) + (v * Ktu - b).abs().sum(1)
                if not bool(torch.isfinite(err).all()):
                    return None
                done = err <= tol_here
                n_done = int(done.sum())
                if n_done == done.numel():
                    broke = True
                    break
                if last and compact and n_done * 8 >= done.numel():
                    d, keep = done, ~done
                    F[idx[d]] = f[d] + eps * torch.log(u[d])
                    G[idx[d]] = g[d] + eps * torch.log(v[d])
                    ERR[idx[d]] = err[d]
                    COST[idx[d]] = cost_of(K[d], u[d], v[d], C[d])
                    idx = idx[keep]
                    f, g, u, v, K, C = f[keep], g[keep], u[keep], v[keep], K[keep], C[keep]
                    Kt, Cn = Kt[keep], Cn[keep]
                    la, lb, a, b = la[keep], lb[keep], a[keep], b[keep]
                    mx, my = mx[keep], my[keep]
                    ia, ib, Kv, Ktu, err = ia[keep], ib[keep], Kv[keep], Ktu[keep], err[keep]
                    rel.select(keep)
                rel.update(err)
                relaxed = rel.active
            us = ia / torch.where(mx, Kv, ia)
            u = us if not relaxed else u * (us / u) ** rel.omega
            Ktu = torch.bmm(u[:, None, :], K)[:, 0, :]
            vs = ib / torch.where(my, Ktu, ib)
            v = vs if not relaxed else v * (vs / v) ** rel.omega
            total += 1
            if (it + 1) % 10 == 0 or it == n_here - 1:
                big = float(torch.maximum(u.amax(), v.amax()))
                small = float(torch.minimum(u.amin(), v.amin()))
                if not (math.isfinite(big) and small > 0):
                    return None
                if max(math.log(big), -math.log(small)) > tau and it < n_here - 1:
                    f = f + eps * torch.log(u)
                    g = g + eps * torch.log(v)
                    K = kernel(f, g, eps, Cn, la, lb)
                    Kt = K.transpose(1, 2).contiguous()
                    Ktu = K.sum(1)
                    u = torch.ones_like(u)
                    v = torch.ones_like(v)
        if last and not broke:
            Kv = torch.bmm(v[:, None, :], Kt)[:, 0, :]
            err = (u * Kv - a).abs().sum(1)
            if Ktu is not None:
                err = err + (v * Ktu - b).abs().sum(1)
        if last:
            COST[idx] = cost_of(K, u, v, C)
        f = f + eps * torch.log(u)
        g = g + eps * torch.log(v)
    F[idx], G[idx], ERR[idx] = f, g, err
    if not bool(torch.isfinite(F).all() and torch.isfinite(G).all() and torch.isfinite(ERR).all()):
        return None
    return F, G, ERR, total, COST


def _newton_polish(C, la, lb, f, g, eps, tol, max_steps: int = 30):
    """Sinkhorn-Newton steps on the dual (Brauer, Clason, Lorenz & Wirth 2017), batched.

    Maximises ``D(f, g) = <a, f> + <b, g> - eps sum_ij P_ij`` by Newton's method: the Hessian
    is ``-(1/eps) [[diag(P 1), P], [P^T, diag(P^T 1)]]``, so each step solves one
    ``(n + m) x (n + m)`` system per problem (a tiny ridge removes the constant-shift null
    space; padding entries get an identity row), with backtracking on ``D``. It converges
    quadratically and is unaffected by the slow modes that make plain Sinkhorn crawl at small
    eps (mass that must cross a gap between clusters). Used for small problems only
    (``n + m <= _NEWTON_MAX``). Returns ``f, g, err, steps``.
    """
    B, n, m = C.shape
    dt = C.dtype
    a, b = torch.exp(la), torch.exp(lb)
    mx, my = torch.isfinite(la), torch.isfinite(lb)
    pad = torch.cat([~mx, ~my], 1).to(dt)
    eye = torch.eye(n + m, dtype=dt)

    def state(f, g):
        P = torch.exp((f[:, :, None] + g[:, None, :] - C) / eps + la[:, :, None] + lb[:, None, :])
        r, c = P.sum(2), P.sum(1)
        dual = ((torch.where(mx, a * f, 0.0)).sum(1) + (torch.where(my, b * g, 0.0)).sum(1)
                - eps * r.sum(1))
        return P, r, c, dual

    P, r, c, dual = state(f, g)
    err = (r - a).abs().sum(1) + (c - b).abs().sum(1)
    steps = 0
    for steps in range(1, max_steps + 1):
        if float(err.max()) <= tol:
            steps -= 1
            break
        H = torch.zeros(B, n + m, n + m, dtype=dt)
        H[:, :n, :n] = torch.diag_embed(r)
        H[:, n:, n:] = torch.diag_embed(c)
        H[:, :n, n:] = P
        H[:, n:, :n] = P.transpose(1, 2)
        scale = torch.cat([r, c], 1).amax(1).clamp(min=1e-300)
        H = H + eye * (1e-12 * scale[:, None, None] + pad[:, :, None])
        grad = torch.cat([torch.where(mx, a - r, 0.0), torch.where(my, b - c, 0.0)], 1)
        try:
            delta = eps * torch.linalg.solve(H, grad[:, :, None])[:, :, 0]
        except RuntimeError:
            break
        df, dg = delta[:, :n], delta[:, n:]
        t = torch.ones(B, 1, dtype=dt)
        for _ in range(30):
            f2, g2 = f + t * df, g + t * dg
            P2, r2, c2, dual2 = state(f2, g2)
            ok = (dual2 >= dual - 1e-14 * dual.abs()) & torch.isfinite(dual2)
            if bool(ok.all()):
                break
            t = torch.where(ok[:, None], t, 0.5 * t)
        ok = ok[:, None]
        f = torch.where(ok, f2, f)
        g = torch.where(ok, g2, g)
        P, r, c, dual = state(f, g)
        err = (r - a).abs().sum(1) + (c - b).abs().sum(1)
    return f, g, err, steps


def _dense_solve(C, la, lb, levels, max_iter, tol, ce, ipl, method, relax=True,
                 level_tol=None, newton=None, init=None):
    level_tol = _LEVEL_TOL if level_tol is None else level_tol
    B, n, m = C.shape
    use_newton = (newton if newton is not None else
                  (method == "auto" and n + m <= _NEWTON_MAX and C.dtype == torch.float64
                   and B * (n + m) ** 3 <= _NEWTON_FLOPS))
    # with Newton, Sinkhorn only needs to get close; Newton finishes to tol
    tol_s = max(tol, _NEWTON_SWITCH) if use_newton else tol
    out = None
    if method in ("auto", "stabilized"):
        tau = 50.0 if C.dtype == torch.float64 else 25.0
        out = _stabilized_loop(C, la, lb, levels, max_iter, tol_s, ce, ipl, tau, relax,
                               level_tol, init=init)
    if out is None:
        out = (*_dense_loop(C, la, lb, levels, max_iter, tol_s, ce, ipl, relax, level_tol), None)
    if use_newton and float(out[2].max()) > tol:
        f, g, err, steps = _newton_polish(C, la, lb, out[0], out[1], levels[-1], tol)
        if torch.isfinite(err).all():
            better = err < out[2]
            f = torch.where(better[:, None], f, out[0])
            g = torch.where(better[:, None], g, out[1])
            err = torch.where(better, err, out[2])
            out = (f, g, err, out[3] + steps, None)
    return out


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
