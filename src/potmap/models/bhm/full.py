"""The full-covariance update of a BHM (``covariance="full"``): the exact Gaussian
``q(w) = N(P^-1 b, P^-1)`` of the Jaakkola-Jordan bound, dense, for small maps
(:class:`~potmap.models.bhm.BayesianHilbertMap`)."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ..jj import jj_lambda

__all__ = ["update_full"]


def update_full(model, F: sp.csr_matrix, y: np.ndarray, p: dict) -> tuple:
    """One batch into a full-covariance model; returns ``(n_iter, converged, max_change,
    n_points, n_weights)`` (its ``FitInfo``)."""
    Fd = F.toarray()
    P0 = model._full_prec
    b = P0 @ model.mean_ + Fd.T @ (y - 0.5)
    S0 = model._cov
    xi = np.sqrt((Fd @ model.mean_) ** 2 + np.einsum("ij,jk,ik->i", Fd, S0, Fd))
    converged, change, it = False, np.inf, 0

    def estep(xi):
        P = P0 + 2.0 * (Fd.T * jj_lambda(xi)) @ Fd
        L = np.linalg.cholesky(P)
        mu = np.linalg.solve(L.T, np.linalg.solve(L, b))
        Linv_F = np.linalg.solve(L, Fd.T)  # L^-1 phi_n as columns
        return P, L, mu, Linv_F

    for it in range(1, p["n_iter"] + 1):
        P, L, mu, LF = estep(xi)
        xi_new = np.sqrt((Fd @ mu) ** 2 + (LF ** 2).sum(0))
        change = float(np.max(np.abs(xi_new - xi) / (1.0 + xi_new)))
        xi = xi_new
        if change <= p["tol"]:
            converged = True
            break
    P, L, mu, _ = estep(xi)
    Linv = np.linalg.solve(L, np.eye(L.shape[0]))
    model._full_prec = P
    model._cov = Linv.T @ Linv
    model.mean_ = mu
    model._prec = np.diag(P).copy()
    return it, converged, change, Fd.shape[0], Fd.shape[1]
