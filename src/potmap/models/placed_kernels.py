"""Deprecated: renamed :mod:`potmap.models.bhm.placed` (free-form RBF kernels placed in a BHM).

BHM's modules are one package, :mod:`potmap.models.bhm`, named by concept. This alias goes
in the next release; import ``PlacedKernels`` from :mod:`potmap.models.bhm` (or
``.placed``).
"""

from __future__ import annotations

import warnings

from .bhm.placed import PlacedKernels

__all__ = ["PlacedKernels"]

warnings.warn("potmap.models.placed_kernels is deprecated and will be removed in the next "
              "release; use potmap.models.bhm.placed (or import from potmap.models.bhm)",
              DeprecationWarning, stacklevel=2)
