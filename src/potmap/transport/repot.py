"""Deprecated: moved to :mod:`potmap.models.repot` (batch RePOT).

Batch RePOT refines any :class:`~potmap.models.kernel_map.KernelMap` on a target's own
beams and uses nothing of the transport, so it lives in the models layer. This alias goes in
the next release; import ``RePOT``, ``refine_map`` and ``point_ids`` from
:mod:`potmap.models.repot` (``RePOT`` also from :mod:`potmap.transport`, without a warning).
"""

from __future__ import annotations

import warnings

from ..models.repot import RePOT, point_ids, refine_map

__all__ = ["RePOT", "point_ids", "refine_map"]

warnings.warn("potmap.transport.repot is deprecated and will be removed in the next release; "
              "use potmap.models.repot (or import RePOT from potmap.transport)",
              DeprecationWarning, stacklevel=2)
