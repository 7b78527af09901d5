"""The Jaakkola-Jordan mean-field EM shared by BHM, RePOT and ABHM's warm start.

For Bernoulli-logit observations ``y`` of ``a = F w + c`` and a Gaussian prior of precision
``p0`` on ``w``, the Jaakkola-Jordan bound ``log sigmoid(a) >= ...`` with one variational
parameter ``xi`` per observation makes the posterior Gaussian. EM alternates

* E-step at ``xi``: precision ``P = diag(p0) + F^T diag(2 lambda(xi)) F`` (its diagonal
  ``p0 + (F^2)^T 2 lambda(xi)`` is the mean-field precision) and mean ``P^-1 b``, solved by
  Jacobi-preconditioned conjugate gradients (:func:`pcg`) with the operator of
  :func:`jj_system`;
* M-step: ``xi^2 = E[a^2] = (F m + c)^2 + F^2 diag(P)^-1``.

Each estimator keeps its own loop (bias handling and stopping rules differ); the algebra of a
step is here once.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

__all__ = ["jj_lambda", "jj_system", "pcg"]


def jj_lambda(xi: np.ndarray) -> np.ndarray:
    """Jaakkola-Jordan ``lambda(xi) = tanh(xi/2) / (4 xi)``, safe at 0 (limit 1/8)."""
    xi = np.abs(np.asarray(xi, dtype=np.float64))
    small = xi < 1e-4
    safe = np.where(small, 1.0, xi)
    return np.where(small, 0.125 - xi * xi / 96.0, np.tanh(safe / 2.0) / (4.0 * safe))


def jj_system(p0: np.ndarray, F, FT, F2T, xi: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, Callable[[np.ndarray], np.ndarray]]:
    """The E-step at ``xi``: ``(2 lambda(xi), diag(P), v -> P v)``.

    Parameters
    ----------
    p0 : (M,) prior precisions
    F, FT, F2T : the design ``F`` (n, M), its transpose, and the transpose of ``F**2``
        (sparse or dense)
    xi : (n,) variational parameters
    """
    lam2 = 2.0 * jj_lambda(xi)
    diag = p0 + F2T @ lam2

    def matvec(v: np.ndarray) -> np.ndarray:
        return p0 * v + FT @ (lam2 * (F @ v))

    return lam2, diag, matvec


def _dot(a: np.ndarray, b: np.ndarray) -> float:
    # numpy's own loop, not BLAS: OpenBLAS threads long vector dots, and on a loaded machine
    # waking its thread pool costs far more than the dot itself
    return float(np.einsum("i,i->", a, b))


def pcg(matvec, b: np.ndarray, diag: np.ndarray, x0: np.ndarray, rtol: float, maxiter: int
         ) -> tuple[np.ndarray, int, float]:
    """Jacobi-preconditioned conjugate gradients for an SPD operator."""
    x = x0.copy()
    r = b - matvec(x)
    bnorm = np.sqrt(_dot(b, b)) or 1.0
    z = r / diag
    p = z.copy()
    rz = _dot(r, z)
    res = np.sqrt(_dot(r, r)) / bnorm
    it = 0
    while res > rtol and it < maxiter:
        Ap = matvec(p)
        alpha = rz / _dot(p, Ap)
        x += alpha * p
        r -= alpha * Ap
        res = np.sqrt(_dot(r, r)) / bnorm
        it += 1
        if res <= rtol:
            break
        z = r / diag
        rz_new = _dot(r, z)
        p = z + (rz_new / rz) * p
        rz = rz_new
    return x, it, float(res)
