"""Deprecated: renamed :mod:`potmap.models.bhm.files` (BHM model files).

BHM's modules are one package, :mod:`potmap.models.bhm`, named by concept. This alias goes
in the next release; import from :mod:`potmap.models.bhm.files`.
"""

from __future__ import annotations

import warnings

from .bhm.files import KIND, VERSION, load_bhm, save_bhm

__all__ = ["KIND", "VERSION", "load_bhm", "save_bhm"]

warnings.warn("potmap.models.bhm_files is deprecated and will be removed in the next release; "
              "use potmap.models.bhm.files", DeprecationWarning, stacklevel=2)
