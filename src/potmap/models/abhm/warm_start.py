"""ABHM's warm start: the Jaakkola-Jordan mean-field weights for the fixed initial geometry."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ...features import rbf_features
from ..jj import jj_system, pcg


def _jj_weights(X, y, hinges, gammas, *, prior_var, bias_mode, bias_value, bias_var0, cutoff,
                n_iter=8):
    """Mean-field JJ solution of ``q(w)`` for the fixed initial geometry (a warm start)."""
    F = rbf_features(X, hinges, gammas, cutoff=cutoff)
    c = np.zeros(X.shape[0])
    p0 = np.full(F.shape[1], 1.0 / prior_var)
    if bias_mode == "learn":
        F = sp.hstack([F, np.ones((X.shape[0], 1))], format="csr")
        p0 = np.append(p0, 1.0 / bias_var0)
    elif bias_mode == "fixed":
        c[:] = bias_value
    F = F.tocsr()
    F2 = F.multiply(F).tocsr()
    FT, F2T = F.T.tocsr(), F2.T.tocsr()
    m = np.zeros(F.shape[1])
    diag = p0.copy()
    xi = np.sqrt(c * c + F2 @ (1.0 / p0))
    for _ in range(n_iter):
        lam2, diag, matvec = jj_system(p0, F, FT, F2T, xi)
        b = FT @ ((y - 0.5) - lam2 * c)
        m, _, _ = pcg(matvec, b, diag, m, rtol=1e-6, maxiter=300)
        xi = np.sqrt((F @ m + c) ** 2 + F2 @ (1.0 / diag))
    return m, 1.0 / diag
