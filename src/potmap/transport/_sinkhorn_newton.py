"""Sinkhorn-Newton polish of a converged-enough dense Sinkhorn solve (internal)."""

from __future__ import annotations

import torch

#: the longest Newton step, in eps, of any potential (a trust region; see the loop)
_MAX_STEP = 100.0


def _solve_spd(H: torch.Tensor, rhs: torch.Tensor) -> torch.Tensor:
    """``H x = rhs`` for a batch of symmetric positive definite systems: batched Cholesky, and
    LU one problem at a time where Cholesky fails (torch's *batched* LU solve returns wrong
    results with several intra-op threads on CPU for systems of a few hundred unknowns)."""
    L, info = torch.linalg.cholesky_ex(H)
    x = torch.cholesky_solve(rhs, L)
    for i in torch.nonzero(info != 0)[:, 0].tolist():
        x[i] = torch.linalg.solve(H[i], rhs[i])
    return x


def _newton_polish(C, la, lb, f, g, eps, tol, max_steps: int = 30):
    """Sinkhorn-Newton steps on the dual (Brauer, Clason, Lorenz & Wirth 2017), batched.

    Maximises ``D(f, g) = <a, f> + <b, g> - eps sum_ij P_ij`` by Newton's method: the Hessian
    is ``-(1/eps) [[diag(P 1), P], [P^T, diag(P^T 1)]]``, so each step solves one
    ``(n + m) x (n + m)`` system per problem (a tiny ridge removes the constant-shift null
    space; padding entries get an identity row), with backtracking on ``D``. It converges
    quadratically and is unaffected by the slow modes that make plain Sinkhorn crawl at small
    eps (mass that must cross a gap between clusters). Used for small problems only
    (``n + m <= _NEWTON_MAX`` of :mod:`._sinkhorn_dense`). Returns ``f, g, err, steps``.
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
            delta = eps * _solve_spd(H, grad[:, :, None])[:, :, 0]
        except RuntimeError:
            break
        # a trust region of _MAX_STEP eps per potential: where the plan falls apart into
        # blocks with (numerically) no mass between them, the Hessian is near-singular along
        # the shift of one block against the other, and the full step is astronomically long
        big = delta.abs().amax(1, keepdim=True) / (_MAX_STEP * eps)
        delta = delta / big.clamp(min=1.0)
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
