"""A fitted BHM as a :class:`~potmap.models.kernel_map.KernelMap`: its touched lattice hinges
as kernels, the untouched ones left out, or kept as kernels, or kept as lattices, and its
placed kernels (:meth:`~potmap.models.bhm.BayesianHilbertMap.to_kernel_map`)."""

from __future__ import annotations

import numpy as np

from ...data.lattice import LatticePrior
from ...errors import ValidationError
from ..kernel_map import KernelMap

__all__ = ["kernel_map_of"]


def kernel_map_of(model, untouched: bool | str = False):
    """A fitted BHM's :class:`~potmap.models.kernel_map.KernelMap`
    (:meth:`~potmap.models.bhm.BayesianHilbertMap.to_kernel_map`)."""
    if untouched not in (False, True, "lattice"):
        raise ValidationError(f"untouched must be False, True or 'lattice', got "
                              f"{untouched!r}")
    var = model.var_
    H, G, M, V, lattices = [], [], [], [], []
    for g, start in model._blocks():
        sl = slice(start, start + g.n_hinges)
        prior_var = 1.0 / model._prior_prec(g)
        if untouched == "lattice":  # at the prior exactly (within rounding)
            touched = (model.mean_[sl] != 0) | (np.abs(var[sl] - prior_var)
                                               > 1e-12 * prior_var)
            lattices.append(LatticePrior(g.origin, g.spacing, g.shape, g.gamma, prior_var,
                                         touched, unbounded=True))
        else:
            touched = (model.mean_[sl] != 0) | (var[sl] < prior_var * (1 - 1e-12)) \
                | (untouched is True)
            if untouched is True:  # every hinge a kernel; beyond the lattice, the prior
                lattices.append(LatticePrior(g.origin, g.spacing, g.shape, g.gamma, prior_var,
                                             np.ones(g.n_hinges, dtype=bool), unbounded=True))
        H.append(g.hinges()[touched])
        G.append(np.full(int(touched.sum()), g.gamma))
        M.append(model.mean_[sl][touched])
        V.append(var[sl][touched])
    pk = getattr(model, "placed_", None)
    if pk is not None and len(pk):  # placed kernels are kernels of the map as they are
        H.append(pk.hinges)
        G.append(pk.gammas)
        M.append(pk.mean)
        V.append(1.0 / pk.prec)
    bm, bv = (model.mean_[-1], var[-1]) if model.bias else (0.0, 0.0)
    # the bias acts where the BHM's does: over its data's extent, fading beyond
    ext = getattr(model, "extent_", None) if model.bias else None
    return KernelMap(np.concatenate(H), np.concatenate(G), np.concatenate(M),
                     np.concatenate(V), bm, bv, model.grid_.cutoff, lattices=tuple(lattices),
                     bias_extent=ext, bias_reach=float(model.bias_reach))
