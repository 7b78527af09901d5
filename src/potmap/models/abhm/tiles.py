"""Deprecated: renamed :mod:`potmap.models.abhm.regions` (ABHM fitted region by region).

The old name read like :mod:`potmap.mapping.tiles`, the tile store of transferred kernels,
which is another thing. This alias goes in the next release; import ``TiledABHM`` and
``fit_abhm_scans`` from :mod:`potmap.models.abhm` (or ``.regions``).
"""

from __future__ import annotations

import warnings

from .regions import TiledABHM, fit_abhm_scans

__all__ = ["TiledABHM", "fit_abhm_scans"]

warnings.warn("potmap.models.abhm.tiles is deprecated and will be removed in the next release; "
              "use potmap.models.abhm.regions (or import from potmap.models.abhm)",
              DeprecationWarning, stacklevel=2)
