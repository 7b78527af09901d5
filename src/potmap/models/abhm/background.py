"""ABHM's background: a BHM fitted first, whose logit the automorphing kernels correct.

With ``background="bhm"`` the map's logit is

    a(x) = b(x) + bias + sum_m phi_m(x; h_m, gamma_m) w_m,    b(x) ~ N(m_0(x), v_0(x)),

where ``b`` is the logit of a :class:`~potmap.models.bhm.BayesianHilbertMap` with its defaults
(fine and coarse lattices and a bias) mapped from the same points first, sequentially: one
``partial_fit`` per scan when the points' scan ids (``groups``) are given, as the BHM of the
table of record maps them, else in chunks of ``CHUNK`` points in their given order (a BHM's
batch ``fit`` is 40x slower for the same accuracy, a throwaway check on simulated data; on
freiburg-campus chunks of 1000 points are measurably worse than whole scans of about 4500,
``docs/defaults.md``). Its kernel map keeps the lattice's untouched hinges (mean 0, prior
variance), so that ``v_0`` is the BHM's own predictive variance also away from the data (without
them the background is confident where no data are, and ABHM lost to BHM on held-out
regions, ``docs/defaults.md``); it carries them as lattices
(:class:`~potmap.data.lattice.LatticePrior`), not as kernels, which would be most of the map.
They are beyond the cutoff of every point the BHM absorbed (a hinge within it is touched), so
they add nothing at the training points and only enter prediction. ``b`` is fixed while
the ELBO is maximised: it enters each point's logit moments as a known mean and variance (an
empirical-Bayes prior mean for the automorphing part), so the kernels only learn what the BHM
misses, and the Jaakkola-Jordan warm start of ``q(w)`` starts from the BHM's prediction.
``"coarse"`` uses only a coarse BHM (one 2 m lattice with 1 m kernels and a bias) as the
background. The joined map is one :class:`~potmap.models.kernel_map.KernelMap`: the background's
kernels (their geometry fixed: hinge and log-gamma scales 0) followed by the automorphing ones.
"""

from __future__ import annotations

import numpy as np

from ...errors import ValidationError
from ..driver import ScanStream, drive
from ..kernel_map import KernelMap

__all__ = ["BACKGROUNDS", "background_params", "chunks", "fit_background", "fixed_geometry"]

#: the background kinds ``AutomorphingHilbertMap(background=...)`` accepts (besides None)
BACKGROUNDS = ("bhm", "coarse")
#: points per ``partial_fit`` of the background (about one indoor scan's labelled points)
CHUNK = 1000
_COARSE = {"hinge_spacing": 2.0, "lengthscale": 1.0, "coarse_spacing": None, "bias": True}


def background_params(kind: str, cutoff: float) -> dict:
    """:class:`~potmap.models.bhm.BayesianHilbertMap` parameters of a background ``kind``.

    Examples
    --------
    >>> background_params("coarse", 3.5)["hinge_spacing"]
    2.0
    """
    if kind not in BACKGROUNDS:
        raise ValidationError(f"background must be None or one of {BACKGROUNDS}, got {kind!r}")
    return {**(_COARSE if kind == "coarse" else {}), "cutoff": float(cutoff)}


def fixed_geometry(km: KernelMap) -> KernelMap:
    """``km`` with the per-kernel ABHM metadata of kernels whose geometry is fixed.

    ``hinge_scale`` (M, 2) and ``log_gamma_scale`` (M,) are 0 and ``log_gamma_loc`` is
    ``log(gamma)``, so Monte Carlo prediction over ``q(h, gamma)`` leaves them where they are;
    ``tile`` is -1 (no region owns them).
    """
    m = len(km)
    extra = {"hinge_scale": np.zeros((m, 2)), "log_gamma_loc": np.log(km.gammas),
             "log_gamma_scale": np.zeros(m), "tile": np.full(m, -1, dtype=np.int64)}
    return KernelMap(km.hinges, km.gammas, km.weight_mean, km.weight_var, km.bias_mean,
                     km.bias_var, km.cutoff, extra, km.lattices, **km.bias_support)


def chunks(n: int, groups: np.ndarray | None = None) -> list[slice]:
    """Consecutive slices of ``n`` points the background absorbs one ``partial_fit`` each.

    One slice per run of equal ``groups`` values (a scan's points), else ``CHUNK`` points each.

    Examples
    --------
    >>> chunks(5, np.array([0, 0, 1, 1, 1]))
    [slice(0, 2, None), slice(2, 5, None)]
    >>> len(chunks(2500))
    3
    """
    if groups is None:
        return [slice(s, min(s + CHUNK, n)) for s in range(0, n, CHUNK)]
    g = np.asarray(groups).reshape(-1)
    if g.shape != (n,):
        raise ValidationError(f"groups must have shape ({n},) (one scan id per point), got "
                              f"{g.shape}")
    cuts = np.r_[0, np.flatnonzero(g[1:] != g[:-1]) + 1, n]
    return [slice(int(a), int(b)) for a, b in zip(cuts[:-1], cuts[1:], strict=True)]


def fit_background(X: np.ndarray, y: np.ndarray, kind: str, cutoff: float,
                   groups: np.ndarray | None = None) -> KernelMap:
    """Map ``(X, y)`` with the background BHM of ``kind``; its kernel map, geometry fixed.

    The points are absorbed in their order, one :func:`chunks` slice per ``partial_fit`` (a scan
    at a time with ``groups``, the points' scan ids), on the BHM's own lattice (the first
    slice's bounding box padded by the kernel radius, grown as later slices need: with scan ids
    the background is exactly the BHM that maps the same points scan by scan; the measurements
    behind this choice are in ``docs/defaults.md``). The kernel map has the touched hinges as
    kernels and the untouched ones (mean 0, prior variance) as its ``lattices``, so it predicts
    the BHM's logit mean and variance everywhere.
    """
    from ..bhm import BayesianHilbertMap

    bhm = BayesianHilbertMap(**background_params(kind, cutoff))
    # one step per slice (a scan's points with scan ids), walked by the scan driver
    slices = list(chunks(X.shape[0], groups))

    def feed(model, step, i: int) -> int:
        model.partial_fit(X[slices[i]], y[slices[i]])
        return int(y[slices[i]].shape[0])

    drive(bhm, ScanStream(n=len(slices)), feed=feed)
    return fixed_geometry(bhm.to_kernel_map(untouched="lattice"))
