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

try:  # scipy's own CSR / CSC kernels, without the per-call checks of ``A @ v``
    from scipy.sparse import _sparsetools
except ImportError:  # pragma: no cover - a scipy without them: the public operator
    _sparsetools = None

__all__ = ["jj_lambda", "jj_system", "pcg", "spmv"]

#: below this length a BLAS dot runs on one thread (OpenBLAS threads longer ones, and on a
#: loaded machine waking its pool costs far more than the dot)
_BLAS_DOT_MAX = 8192


def jj_lambda(xi: np.ndarray) -> np.ndarray:
    """Jaakkola-Jordan ``lambda(xi) = tanh(xi/2) / (4 xi)``, safe at 0 (limit 1/8)."""
    xi = np.abs(np.asarray(xi, dtype=np.float64))
    small = xi < 1e-4
    safe = np.where(small, 1.0, xi)
    return np.where(small, 0.125 - xi * xi / 96.0, np.tanh(safe / 2.0) / (4.0 * safe))


def spmv(A, v: np.ndarray) -> np.ndarray:
    """``A @ v`` for a sparse (CSR or CSC, float64) or dense ``A`` and a vector ``v``.

    The per-scan update runs a few dozen products of small matrices, where scipy's checks in
    ``A @ v`` cost as much as the product; this calls its kernel directly (same result).

    Examples
    --------
    >>> import scipy.sparse as sp
    >>> A = sp.random(5, 4, density=0.5, format="csr", random_state=0)
    >>> v = np.arange(4.0)
    >>> bool(np.allclose(spmv(A, v), A @ v) and np.allclose(spmv(A.T, np.ones(5)), A.T @ np.ones(5)))
    True
    """
    fmt = getattr(A, "format", None)
    if (_sparsetools is None or fmt not in ("csr", "csc") or A.dtype != np.float64
            or v.dtype != np.float64 or v.ndim != 1 or A.indices.dtype != A.indptr.dtype):
        return A @ v
    n_row, n_col = A.shape
    if v.shape[0] != n_col:
        raise ValueError(f"dimension mismatch: A is {A.shape}, v has {v.shape[0]} entries")
    out = np.zeros(n_row)
    kernel = _sparsetools.csr_matvec if fmt == "csr" else _sparsetools.csc_matvec
    kernel(n_row, n_col, A.indptr, A.indices, A.data, np.ascontiguousarray(v), out)
    return out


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
    diag = p0 + spmv(F2T, lam2)

    def matvec(v: np.ndarray) -> np.ndarray:
        out = spmv(FT, lam2 * spmv(F, v))
        out += p0 * v
        return out

    return lam2, diag, matvec


def _dot(a: np.ndarray, b: np.ndarray) -> float:
    # BLAS for short vectors (one thread); numpy's own loop for long ones, which OpenBLAS
    # would thread
    if a.shape[0] <= _BLAS_DOT_MAX:
        return float(a.dot(b))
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
    inv_diag = 1.0 / diag
    while res > rtol and it < maxiter:
        Ap = matvec(p)
        alpha = rz / _dot(p, Ap)
        x += alpha * p
        r -= alpha * Ap
        res = np.sqrt(_dot(r, r)) / bnorm
        it += 1
        if res <= rtol:
            break
        np.multiply(r, inv_diag, out=z)
        rz_new = _dot(r, z)
        p *= rz_new / rz
        p += z
        rz = rz_new
    return x, it, float(res)
