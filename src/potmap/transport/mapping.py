"""Deprecated: renamed :mod:`potmap.transport.displacement` (goes in the next release)."""

from __future__ import annotations

import warnings

from .displacement import (
              OOS_MAPS,
              SinkhornTransport,
              barycentric_map,
              knn_displacement,
              nearest_displacement,
              out_of_sample_map,
)

__all__ = ["barycentric_map", "nearest_displacement", "knn_displacement", "out_of_sample_map", "OOS_MAPS", "SinkhornTransport"]

warnings.warn("potmap.transport.mapping is deprecated and will be removed in the next release; "
              "use potmap.transport.displacement", DeprecationWarning, stacklevel=2)
