"""Deprecated: renamed :mod:`potmap.models.bhm.to_kernel_map` (a fitted BHM as a KernelMap).

BHM's modules are one package, :mod:`potmap.models.bhm`, named by concept. This alias goes
in the next release; import from :mod:`potmap.models.bhm.to_kernel_map`.
"""

from __future__ import annotations

import warnings

from .bhm.to_kernel_map import kernel_map_of

__all__ = ["kernel_map_of"]

warnings.warn("potmap.models.bhm_kernel_map is deprecated and will be removed in the next release; "
              "use potmap.models.bhm.to_kernel_map", DeprecationWarning, stacklevel=2)
