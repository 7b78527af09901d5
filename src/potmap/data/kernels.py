"""Kernel parameters as plain data: what a kernel-map file holds, without a predictive.

:class:`KernelParams` is what the loaders of :mod:`potmap.io` return for files of learned
kernels (CARLA parameter files, potmap ``kernel-map`` files). The model that predicts with them
is :class:`potmap.models.KernelMap`; build one with ``KernelMap.from_params(params)``.
:func:`check_kernel_arrays` is the one check of such arrays, shared by both.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .._validation import check_points
from ..errors import ValidationError
from .lattice import LatticePrior

__all__ = ["KernelParams", "check_kernel_arrays", "check_lattices"]

#: names a KernelMap has and KernelParams has not (for a helpful AttributeError)
_MODEL_ONLY = frozenset({"predict_proba", "predict_logit", "predict_std", "select", "save",
                         "concatenate", "bounds"})


def check_bias_extent(extent: Any, reach: Any) -> tuple:
    """``(extent, reach)`` of a bias checked: a finite box ``(xmin, ymin, xmax, ymax)`` with
    ``min <= max`` or None, and a reach > 0 (``inf`` allowed) or None."""
    if extent is not None:
        try:
            e = np.asarray(extent, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise ValidationError(f"bias_extent must be 4 numbers or None, got {extent!r}"
                                  ) from None
        if e.shape != (4,) or not np.isfinite(e).all() or e[0] > e[2] or e[1] > e[3]:
            raise ValidationError(f"bias_extent must be (xmin, ymin, xmax, ymax) with min <= "
                                  f"max, finite, or None; got {extent!r}")
        extent = tuple(float(v) for v in e)
    if reach is not None:
        try:
            r = float(reach)
        except (TypeError, ValueError):
            raise ValidationError(f"bias_reach must be a number or None, got {reach!r}") from None
        if not r > 0:
            raise ValidationError(f"bias_reach must be > 0 (inf allowed), got {reach!r}")
        reach = r
    return extent, reach


def check_kernel_arrays(hinges: Any, gammas: Any, weight_mean: Any, weight_var: Any,
                        bias_mean: Any = 0.0, bias_var: Any = 0.0,
                        extra: dict[str, Any] | None = None) -> tuple:
    """Validate the arrays of ``M`` kernels; return them as float64 ``(M, 2)`` / ``(M,)``.

    Returns
    -------
    tuple
        ``(hinges, gammas, weight_mean, weight_var, bias_mean, bias_var, extra)``.

    Raises
    ------
    ValidationError
        Naming the array and what it must be (shape ``(M,)``, finite, ``gammas > 0``,
        ``weight_var >= 0``, a finite bias with ``bias_var >= 0``).

    Examples
    --------
    >>> h, g, *_ = check_kernel_arrays([[0.0, 0.0]], [1.0], [2.0], [0.1])
    >>> h.shape, g.dtype
    ((1, 2), dtype('float64'))
    """
    hinges = check_points("hinges", hinges)
    m = hinges.shape[0]
    out = []
    for name, value in (("gammas", gammas), ("weight_mean", weight_mean),
                        ("weight_var", weight_var)):
        a = np.asarray(value, dtype=np.float64).reshape(-1)
        if a.shape != (m,):
            raise ValidationError(f"{name} must have shape ({m},), got {a.shape}")
        if not np.isfinite(a).all():
            raise ValidationError(f"{name} must be finite")
        out.append(a)
    gammas, weight_mean, weight_var = out
    if (gammas <= 0).any():
        raise ValidationError("gammas must be > 0")
    if (weight_var < 0).any():
        raise ValidationError("weight_var must be >= 0")
    bias_mean, bias_var = float(bias_mean), float(bias_var)
    if not (np.isfinite(bias_mean) and np.isfinite(bias_var) and bias_var >= 0):
        raise ValidationError("bias_mean must be finite and bias_var finite and >= 0")
    extra = {k: np.asarray(v).reshape(m, *np.asarray(v).shape[1:])
             for k, v in (extra or {}).items()}
    return hinges, gammas, weight_mean, weight_var, bias_mean, bias_var, extra


def check_lattices(lattices: Any) -> tuple[LatticePrior, ...]:
    """``lattices`` as a tuple of :class:`~potmap.data.lattice.LatticePrior` (None: none).

    Examples
    --------
    >>> check_lattices(None)
    ()
    """
    if lattices is None:
        return ()
    if isinstance(lattices, LatticePrior):
        lattices = (lattices,)
    try:
        out = tuple(lattices)
    except TypeError:
        raise ValidationError(f"lattices must be a sequence of LatticePrior, got "
                              f"{type(lattices).__name__}") from None
    for lp in out:
        if not isinstance(lp, LatticePrior):
            raise ValidationError(f"lattices must hold LatticePrior objects, got "
                                  f"{type(lp).__name__}")
    return out


@dataclass(frozen=True, eq=False)
class KernelParams:
    """The parameters of ``M`` RBF kernels with Gaussian weights, as read from a file.

    The one description of these arrays (:class:`potmap.models.KernelMap` holds the same, and
    refers here); :func:`check_kernel_arrays` checks them for both.

    Parameters
    ----------
    hinges : (M, 2) array
        Kernel centres, in metres (world coordinates).
    gammas : (M,) array
        Kernel precisions, > 0: ``phi_m(x) = exp(-gamma_m |x - h_m|^2)``, so
        ``lengthscale = 1/sqrt(2 gamma)``.
    weight_mean, weight_var : (M,) arrays
        The Gaussian distribution of each kernel's weight, ``w_m ~ N(mean_m, var_m)``
        (``var_m >= 0``).
    bias_mean, bias_var : float, default 0
        The same for the bias weight (no bias: both 0).
    cutoff : float or None, default None
        Truncation radius in lengthscales; None: the model's default.
    extra : dict of (M, ...) arrays, optional
        Per-kernel metadata carried along by selections and concatenations (e.g. ``"time"``,
        ``"scan"``, ``"source"``).
    lattices : tuple of LatticePrior, default ()
        Hinge lattices whose untouched hinges (weights at the prior ``N(0, prior_var)``) add
        their prior variance to the logit's without being stored as kernels
        (:mod:`potmap.data.lattice`).
    bias_extent : (xmin, ymin, xmax, ymax) or None, default None
        The extent of the data the bias was learned on: it acts there and fades beyond within
        ``bias_reach`` (:func:`potmap.features.area_taper`). None: everywhere.
    bias_reach : float or None, default None
        The fade of the bias beyond ``bias_extent`` [m]; None: the model's default.

    Examples
    --------
    >>> p = KernelParams([[0.0, 0.0]], [1.0], [5.0], [0.1])
    >>> len(p), p.bias_mean
    (1, 0.0)
    """

    hinges: np.ndarray
    gammas: np.ndarray
    weight_mean: np.ndarray
    weight_var: np.ndarray
    bias_mean: float = 0.0
    bias_var: float = 0.0
    cutoff: float | None = None
    extra: dict[str, np.ndarray] = field(default_factory=dict)
    lattices: tuple[LatticePrior, ...] = ()
    bias_extent: tuple[float, float, float, float] | None = None
    bias_reach: float | None = None

    def __post_init__(self) -> None:
        ext, reach = check_bias_extent(self.bias_extent, self.bias_reach)
        object.__setattr__(self, "bias_extent", ext)
        object.__setattr__(self, "bias_reach", reach)
        checked = check_kernel_arrays(self.hinges, self.gammas, self.weight_mean,
                                      self.weight_var, self.bias_mean, self.bias_var, self.extra)
        for name, value in zip(("hinges", "gammas", "weight_mean", "weight_var", "bias_mean",
                                "bias_var", "extra"), checked, strict=True):
            object.__setattr__(self, name, value)
        object.__setattr__(self, "lattices", check_lattices(self.lattices))
        if self.cutoff is not None:
            object.__setattr__(self, "cutoff", float(self.cutoff))

    def __len__(self) -> int:
        return int(self.hinges.shape[0])

    @property
    def n_kernels(self) -> int:
        return len(self)

    def __getattr__(self, name: str):
        if name in _MODEL_ONLY:
            raise AttributeError(
                f"KernelParams has no {name!r}: it is data; build the model with "
                f"potmap.models.KernelMap.from_params(params) and call its {name}")
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")
