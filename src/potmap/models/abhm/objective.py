"""The Monte Carlo ELBO of ABHM (the objective, kept apart from model and likelihood).

.. math::

    \\mathrm{ELBO} = \\frac{N}{B} \\sum_{n \\in \\mathcal{B}}
        \\frac{1}{S} \\sum_{s=1}^{S} \\log p\\big(y_n \\mid a_n^{(s)}\\big)
        - \\mathrm{KL}\\big(q(h, \\gamma, w) \\,\\|\\, p(h, \\gamma, w)\\big)

with ``S`` reparameterised samples ``(h^(s), gamma^(s)) ~ q`` per step, the logit
``a_n^(s) = bias + phi(x_n; h^(s), gamma^(s)) . w`` drawn from its Gaussian under ``q(w)``
(local reparameterisation), a minibatch ``B`` of the ``N`` points (``B = N``: full batch), and
the KL in closed form. The authors' Edward code estimates the KL by Monte Carlo too; the closed
form has the same expectation and no variance.

Precision: features and logits are computed in the posterior's dtype (float32 by default); the
per-point log-likelihoods are summed, and the KL is computed, in float64, so the ELBO of a
100k-point map does not lose its last digits.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .features import dense_logit_moments, sparse_logit_moments
from .likelihood import BernoulliLogitLikelihood
from .posterior import ABHMPrior, VariationalPosterior

__all__ = ["ELBOTerms", "VariationalELBO"]


@dataclass(frozen=True)
class ELBOTerms:
    """``elbo = expected_log_lik - kl`` (float64 tensors; ``elbo`` carries the graph)."""

    elbo: torch.Tensor
    expected_log_lik: torch.Tensor
    kl: torch.Tensor


class VariationalELBO:
    """``ELBO(X_batch, y_batch)`` for a posterior, a prior and a likelihood.

    Parameters
    ----------
    likelihood : BernoulliLogitLikelihood
    posterior : VariationalPosterior
    prior : ABHMPrior
    num_data : int, ``N`` (the log-likelihood of a batch of ``B`` points is scaled by ``N / B``).
    cutoff : float, feature truncation radius in lengthscales.

    Examples
    --------
    >>> import numpy as np, torch
    >>> from potmap.models.abhm.posterior import ABHMPrior, VariationalPosterior
    >>> q = VariationalPosterior(np.zeros((1, 2)), np.ones(1))
    >>> p = ABHMPrior(np.zeros((1, 2)), 1.0, 1.05, 1.0, 3.0, 3.0)
    >>> elbo = VariationalELBO(BernoulliLogitLikelihood(), q, p, num_data=2, cutoff=3.5)
    >>> X = torch.zeros(2, 2); y = torch.tensor([1.0, 0.0])
    >>> rows = torch.tensor([0, 1]); cols = torch.tensor([0, 0])
    >>> t = elbo(X, y, rows, cols, n_samples=2)
    >>> bool(torch.isfinite(t.elbo))
    True
    """

    def __init__(self, likelihood: BernoulliLogitLikelihood, posterior: VariationalPosterior,
                 prior: ABHMPrior, num_data: int, cutoff: float) -> None:
        self.likelihood = likelihood
        self.posterior = posterior
        self.prior = prior
        self.num_data = int(num_data)
        self.cutoff = float(cutoff)

    def logit_moments(self, X: torch.Tensor, rows: torch.Tensor | None,
                      cols: torch.Tensor | None, n_samples: int,
                      generator: torch.Generator | None = None, *, dense: bool = False,
                      Xr: torch.Tensor | None = None,
                      offset: tuple[torch.Tensor, torch.Tensor] | None = None
                      ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(S, B)`` mean and variance of the logit under ``q(w)``, at ``S`` geometry samples.

        ``rows, cols`` are the (batch row, kernel) pairs (ignored when ``dense``); ``Xr`` is
        ``X[rows]`` if already gathered; ``offset`` is the ``(B,)`` mean and variance of a fixed
        background logit added to every point's (``potmap.models.abhm.background``).
        """
        q = self.posterior
        H, G = q.sample_geometry(n_samples, generator)
        if dense:
            mean, var = dense_logit_moments(X, H, G, q.weight_loc, q.weight_var)
        else:
            Xr = X.index_select(0, rows) if Xr is None else Xr
            mean, var = sparse_logit_moments(Xr, rows, cols, H, G, q.weight_loc, q.weight_var,
                                             self.cutoff, X.shape[0])
        if offset is not None:
            mean, var = mean + offset[0], var + offset[1]
        return mean + q.bias_loc, var + q.bias_var

    def __call__(self, X: torch.Tensor, y: torch.Tensor, rows: torch.Tensor | None,
                 cols: torch.Tensor | None, *, n_samples: int,
                 generator: torch.Generator | None = None, dense: bool = False,
                 Xr: torch.Tensor | None = None,
                 offset: tuple[torch.Tensor, torch.Tensor] | None = None) -> ELBOTerms:
        mean, var = self.logit_moments(X, rows, cols, n_samples, generator, dense=dense, Xr=Xr,
                                       offset=offset)
        ll = self.likelihood.expected_log_prob(y.unsqueeze(0), mean, var, generator)
        scale = self.num_data / X.shape[0]
        exp_ll = ll.to(torch.float64).sum(1).mean(0) * scale
        kl = self.posterior.kl_divergence(self.prior)
        return ELBOTerms(exp_ll - kl, exp_ll, kl)
