"""Dense Sinkhorn loops (log and log-stabilised) with epsilon scaling and over-relaxation.

Internal to :mod:`potmap.transport.sinkhorn`.
"""

from __future__ import annotations

import math

import torch

from ._sinkhorn_newton import (
    _newton_polish,
)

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
#: problems with n + m at most this get Sinkhorn-Newton polishing (method="auto", float64):
#: two sectors of a 360-beam scan (144 beams each) and a margin
_NEWTON_MAX = 320
#: ... and batches whose Newton systems cost at most this (B (n + m)^3: five such sectors)
_NEWTON_FLOPS = 2e8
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
        # only the problems Sinkhorn left above tol; each keeps Newton's result where it is
        # finite and better (one problem's failure does not discard the others')
        idx = torch.nonzero(out[2] > tol)[:, 0]
        f, g, err, steps = _newton_polish(C[idx], la[idx], lb[idx], out[0][idx], out[1][idx],
                                          levels[-1], tol)
        better = (torch.isfinite(err) & (err < out[2][idx]) & torch.isfinite(f).all(1)
                  & torch.isfinite(g).all(1))
        F, G, E = out[0].clone(), out[1].clone(), out[2].clone()
        F[idx[better]], G[idx[better]], E[idx[better]] = f[better], g[better], err[better]
        out = (F, G, E, out[3] + steps, None)
    return out
