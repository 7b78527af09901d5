"""ABHM's warm start: the Jaakkola-Jordan mean-field weights for the fixed initial geometry."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ...features import rbf_features
from ..jj import jj_system, pcg


def _jj_weights(X, y, hinges, gammas, *, prior_var, bias_mode, bias_value, bias_var0, cutoff,
                n_iter=8, offset=None):
    """Mean-field JJ solution of ``q(w)`` for the fixed initial geometry (a warm start).

    ``offset``: optional ``(mean, var)`` of a fixed background logit at each point
    (``potmap.models.abhm.background``); the weights then start as its correction.
    """
    F = rbf_features(X, hinges, gammas, cutoff=cutoff)
    c = np.zeros(X.shape[0]) if offset is None else np.asarray(offset[0], dtype=np.float64)
    v0 = 0.0 if offset is None else np.asarray(offset[1], dtype=np.float64)
    p0 = np.full(F.shape[1], 1.0 / prior_var)
    if bias_mode == "learn":
        F = sp.hstack([F, np.ones((X.shape[0], 1))], format="csr")
        p0 = np.append(p0, 1.0 / bias_var0)
    elif bias_mode == "fixed":
        c = c + bias_value
    F = F.tocsr()
    F2 = F.multiply(F).tocsr()
    FT, F2T = F.T.tocsr(), F2.T.tocsr()
    m = np.zeros(F.shape[1])
    diag = p0.copy()
    xi = np.sqrt(c * c + F2 @ (1.0 / p0) + v0)
    for _ in range(n_iter):
        lam2, diag, matvec = jj_system(p0, F, FT, F2T, xi)
        b = FT @ ((y - 0.5) - lam2 * c)
        m, _, _ = pcg(matvec, b, diag, m, rtol=1e-6, maxiter=300)
        xi = np.sqrt((F @ m + c) ** 2 + F2 @ (1.0 / diag) + v0)
    return m, 1.0 / diag
