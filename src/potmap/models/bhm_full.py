"""Deprecated: renamed :mod:`potmap.models.bhm.full` (the full-covariance update of a BHM).

BHM's modules are one package, :mod:`potmap.models.bhm`, named by concept. This alias goes
in the next release; import from :mod:`potmap.models.bhm.full`.
"""

from __future__ import annotations

import warnings

from .bhm.full import update_full

__all__ = ["update_full"]

warnings.warn("potmap.models.bhm_full is deprecated and will be removed in the next release; "
              "use potmap.models.bhm.full", DeprecationWarning, stacklevel=2)
