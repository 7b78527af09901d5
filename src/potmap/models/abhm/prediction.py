"""ABHM prediction under the full variational posterior (Monte Carlo over the geometry)."""

from __future__ import annotations

import numpy as np

from ...features import rbf_features
from ..predictive import probability_mean_std


def mc_predict(X: np.ndarray, hinges: np.ndarray, hinge_scale: np.ndarray,
               log_gamma_loc: np.ndarray, log_gamma_scale: np.ndarray, w_mean: np.ndarray,
               w_var: np.ndarray, bias_mean, bias_var, *, cutoff: float,
               n_samples: int, rng: np.random.Generator, extra_var: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
    """Probability and std under ``q(h, gamma, w)``: MC over ``(h, gamma)``, ``w`` integrated.

    ``bias_mean`` and ``bias_var`` are numbers or ``(n,)`` arrays (a bias that acts only
    where its data are: :meth:`~potmap.models.KernelMap.bias_taper`).
    ``extra_var`` (n,), optional: logit variance added at every draw (the fixed lattices of a
    background, :meth:`~potmap.models.KernelMap.lattice_variance`).

    For each of ``n_samples`` draws of the geometry the logit is Gaussian under ``q(w)``; its
    ``E[sigmoid]`` (probit) and ``Var[sigmoid]`` (Gauss-Hermite) are averaged by the law of
    total variance: ``p = mean_s p_s``, ``std^2 = mean_s (std_s^2 + p_s^2) - p^2``.
    """
    m1 = np.zeros(X.shape[0])
    m2 = np.zeros(X.shape[0])
    for _ in range(n_samples):
        H = hinges + hinge_scale * rng.standard_normal(hinges.shape)
        G = np.exp(log_gamma_loc + log_gamma_scale * rng.standard_normal(log_gamma_loc.shape))
        F = rbf_features(X, H, G, cutoff=cutoff)
        mean = bias_mean + F @ w_mean
        F.data **= 2
        var = bias_var + F @ w_var
        if extra_var is not None:
            var += extra_var
        p, sd = probability_mean_std(mean, var)
        m1 += p
        m2 += sd * sd + p * p
    m1 /= n_samples
    m2 /= n_samples
    return m1, np.sqrt(np.maximum(m2 - m1 * m1, 0.0))
