"""Sinkhorn building blocks: the result type, costs, weights, temperature ladders and checks.

Internal to :mod:`potmap.transport.sinkhorn` (which documents the solver).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from .._validation import check_positive
from ..errors import ValidationError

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
