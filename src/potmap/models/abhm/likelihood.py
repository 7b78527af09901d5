"""The Bernoulli-logistic likelihood ``y ~ Bernoulli(sigmoid(a))`` of ABHM."""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["BernoulliLogitLikelihood"]


class BernoulliLogitLikelihood:
    """``log p(y | a) = y a - softplus(a) = -softplus(-(2y - 1) a)``.

    :meth:`expected_log_prob` estimates ``E_q[log p(y | a)]`` by Monte Carlo with the local
    reparameterisation of ``q(w)``: given sampled features ``phi``, the logit ``a = phi . w`` is
    Gaussian with the moments ``(mean, var)``, so one draws ``a = mean + sqrt(var) * eps``
    directly (the same expectation, less variance than sampling ``w``).

    Examples
    --------
    >>> import torch
    >>> lik = BernoulliLogitLikelihood()
    >>> lp = lik.log_prob(torch.tensor([1.0, 0.0]), torch.tensor([0.0, 0.0]))
    >>> [round(float(v), 4) for v in lp]
    [-0.6931, -0.6931]
    """

    def log_prob(self, y: torch.Tensor, logit: torch.Tensor) -> torch.Tensor:
        return -nn.functional.softplus(-(2.0 * y - 1.0) * logit)

    def expected_log_prob(self, y: torch.Tensor, mean: torch.Tensor, var: torch.Tensor,
                          generator: torch.Generator | None = None) -> torch.Tensor:
        """One-sample-per-row MC estimate, shape of ``mean`` (``(S, B)``)."""
        eps = torch.randn(mean.shape, generator=generator, dtype=mean.dtype, device=mean.device)
        a = mean + torch.sqrt(var.clamp_min(0.0) + 1e-12) * eps
        return self.log_prob(y, a)
