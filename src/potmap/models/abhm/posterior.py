"""The ABHM prior and the factorised variational posterior ``q(h) q(gamma) q(w)``.

Prior (per kernel ``m``; :class:`ABHMPrior`)::

    h_m     ~ N(h_m0, s_h^2 I_2)        (centred on the initial hinge)
    gamma_m ~ Gamma(shape a, rate b)
    w_m     ~ N(0, s_w^2),   bias ~ N(0, s_b^2)

Variational family (:class:`VariationalPosterior`, fully factorised)::

    q(h_m)     = N(loc_m, diag(scale_m^2))          (2-D, one scale per coordinate)
    q(gamma_m) = LogNormal(mu_m, sigma_m)           (log gamma_m ~ N(mu_m, sigma_m^2))
    q(w_m)     = N(mean_m, scale_m^2),   q(bias) = N(mean_b, scale_b^2)

Every positive quantity is stored *raw* and mapped through a :class:`Positive` (softplus)
constraint, as GPyTorch does (``raw_lengthscale`` + ``Positive()``). Samples are
reparameterised (``loc + scale * eps``) so gradients reach every variational parameter.
The KL divergences are in closed form (Gaussian/Gaussian and LogNormal/Gamma) and are computed in
float64.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

__all__ = ["Positive", "ABHMPrior", "VariationalPosterior"]


class Positive:
    """``value = softplus(raw) + lower`` and its inverse (a GPyTorch-style constraint).

    Examples
    --------
    >>> import torch
    >>> c = Positive()
    >>> float(c.transform(c.inverse(torch.tensor(2.5))))  # doctest: +ELLIPSIS
    2.5...
    """

    def __init__(self, lower: float = 0.0) -> None:
        self.lower = float(lower)

    def transform(self, raw: torch.Tensor) -> torch.Tensor:
        return nn.functional.softplus(raw) + self.lower

    def inverse(self, value: torch.Tensor) -> torch.Tensor:
        v = torch.as_tensor(value) - self.lower
        # log(expm1(v)) computed stably: v + log(1 - exp(-v))
        return v + torch.log(-torch.expm1(-v))


@dataclass(frozen=True)
class ABHMPrior:
    """Hyper-parameters of the generative model.

    Parameters
    ----------
    hinge_loc : (M, 2) array, the prior means of the hinges (their initial positions).
    hinge_std : float, ``s_h`` in metres.
    gamma_shape, gamma_rate : float, the Gamma prior on each precision (mean ``shape / rate``).
    weight_std : float, ``s_w``.
    bias_std : float, prior std of the bias weight.
    """

    hinge_loc: np.ndarray
    hinge_std: float
    gamma_shape: float
    gamma_rate: float
    weight_std: float
    bias_std: float


def _softplus_inv(v: float) -> float:
    return float(v + math.log(-math.expm1(-v)))


def _kl_normal(loc, scale, loc0, scale0) -> torch.Tensor:
    """Sum of KL(N(loc, scale^2) || N(loc0, scale0^2)) over elements."""
    return (torch.log(scale0 / scale) + (scale * scale + (loc - loc0) ** 2) / (2 * scale0 * scale0)
            - 0.5).sum()


def _kl_lognormal_gamma(mu, sigma, a: float, b: float) -> torch.Tensor:
    """Sum of KL(LogNormal(mu, sigma) || Gamma(a, rate b)) over elements (closed form)."""
    neg_entropy = -(mu + 0.5 + torch.log(sigma) + 0.5 * math.log(2 * math.pi))
    e_log_p = (a * math.log(b) - math.lgamma(a) + (a - 1.0) * mu
               - b * torch.exp(mu + 0.5 * sigma * sigma))
    return (neg_entropy - e_log_p).sum()


class VariationalPosterior(nn.Module):
    """``q(h, gamma, w)`` for ``M`` kernels and an optional bias.

    Parameters
    ----------
    hinges : (M, 2) array, initial hinge means.
    gammas : (M,) array, initial precision medians ``exp(mu)``.
    hinge_scale, log_gamma_scale, weight_scale : float, initial variational scales.
    bias : {"learn", "fixed", "none"}
        A learned bias weight, a fixed one (``bias_value``, variance 0), or none.
    bias_value : float, the fixed bias or the initial mean of a learned one.
    dtype, device : torch dtype and device of the parameters.

    Examples
    --------
    >>> import numpy as np
    >>> q = VariationalPosterior(np.zeros((3, 2)), np.ones(3))
    >>> H, G = q.sample_geometry(4)
    >>> tuple(H.shape), tuple(G.shape)
    ((4, 3, 2), (4, 3))
    """

    def __init__(self, hinges, gammas, *, hinge_scale: float = 0.05,
                 log_gamma_scale: float = 0.05, weight_scale: float = 0.5,
                 bias: str = "learn", bias_value: float = 0.0,
                 dtype: torch.dtype = torch.float32, device: str | torch.device = "cpu") -> None:
        super().__init__()
        h = torch.as_tensor(np.asarray(hinges, dtype=np.float64), dtype=dtype, device=device)
        g = torch.as_tensor(np.asarray(gammas, dtype=np.float64), dtype=dtype, device=device)
        m = h.shape[0]
        self.constraint = Positive()
        kw = dict(dtype=dtype, device=device)
        self.hinge_loc = nn.Parameter(h.clone())
        self.raw_hinge_scale = nn.Parameter(torch.full((m, 2), _softplus_inv(hinge_scale), **kw))
        self.log_gamma_loc = nn.Parameter(torch.log(g))
        self.raw_log_gamma_scale = nn.Parameter(
            torch.full((m,), _softplus_inv(log_gamma_scale), **kw))
        self.weight_loc = nn.Parameter(torch.zeros(m, **kw))
        self.raw_weight_scale = nn.Parameter(torch.full((m,), _softplus_inv(weight_scale), **kw))
        if bias not in ("learn", "fixed", "none"):
            raise ValueError(f"bias must be 'learn', 'fixed' or 'none', got {bias!r}")
        self.bias_mode = bias
        if bias == "learn":
            self.bias_loc = nn.Parameter(torch.tensor(float(bias_value), **kw))
            self.raw_bias_scale = nn.Parameter(torch.tensor(_softplus_inv(weight_scale), **kw))
        else:
            self.register_buffer("bias_loc", torch.tensor(
                float(bias_value) if bias == "fixed" else 0.0, **kw))

    # ------------------------------------------------------------------ constrained values
    @property
    def n_kernels(self) -> int:
        return int(self.hinge_loc.shape[0])

    @property
    def hinge_scale(self) -> torch.Tensor:
        return self.constraint.transform(self.raw_hinge_scale)

    @property
    def log_gamma_scale(self) -> torch.Tensor:
        return self.constraint.transform(self.raw_log_gamma_scale)

    @property
    def weight_scale(self) -> torch.Tensor:
        return self.constraint.transform(self.raw_weight_scale)

    @property
    def weight_var(self) -> torch.Tensor:
        s = self.weight_scale
        return s * s

    @property
    def bias_var(self) -> torch.Tensor:
        if self.bias_mode == "learn":
            return self.constraint.transform(self.raw_bias_scale) ** 2
        return torch.zeros((), dtype=self.bias_loc.dtype, device=self.bias_loc.device)

    @property
    def gamma_median(self) -> torch.Tensor:
        """``exp(mu)``: the median of each log-normal ``q(gamma_m)``."""
        return torch.exp(self.log_gamma_loc)

    # ------------------------------------------------------------------ sampling and KL
    def sample_geometry(self, n_samples: int, generator: torch.Generator | None = None
                        ) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised samples ``(hinges (S, M, 2), gammas (S, M))``."""
        loc = self.hinge_loc
        eh = torch.randn((n_samples, *loc.shape), generator=generator, dtype=loc.dtype,
                         device=loc.device)
        eg = torch.randn((n_samples, loc.shape[0]), generator=generator, dtype=loc.dtype,
                         device=loc.device)
        H = loc.unsqueeze(0) + self.hinge_scale.unsqueeze(0) * eh
        G = torch.exp(self.log_gamma_loc.unsqueeze(0) + self.log_gamma_scale.unsqueeze(0) * eg)
        return H, G

    def kl_divergence(self, prior: ABHMPrior) -> torch.Tensor:
        """``KL(q || p)`` summed over all kernels, in float64."""
        f = torch.float64
        h0 = torch.as_tensor(prior.hinge_loc, dtype=f, device=self.hinge_loc.device)
        sh = torch.tensor(prior.hinge_std, dtype=f, device=h0.device)
        kl = _kl_normal(self.hinge_loc.to(f), self.hinge_scale.to(f), h0, sh)
        kl = kl + _kl_lognormal_gamma(self.log_gamma_loc.to(f), self.log_gamma_scale.to(f),
                                      prior.gamma_shape, prior.gamma_rate)
        sw = torch.tensor(prior.weight_std, dtype=f, device=h0.device)
        kl = kl + _kl_normal(self.weight_loc.to(f), self.weight_scale.to(f),
                             torch.zeros((), dtype=f, device=h0.device), sw)
        if self.bias_mode == "learn":
            sb = torch.tensor(prior.bias_std, dtype=f, device=h0.device)
            kl = kl + _kl_normal(self.bias_loc.to(f), torch.sqrt(self.bias_var.to(f)),
                                 torch.zeros((), dtype=f, device=h0.device), sb)
        return kl
