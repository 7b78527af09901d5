"""Deprecated: renamed :mod:`potmap.evaluation.transport_runs` (goes in the next release)."""

from __future__ import annotations

import warnings

from .transport_runs import TRANSFER_MODELS, run_transfer

__all__ = ["TRANSFER_MODELS", "run_transfer"]

warnings.warn("potmap.evaluation.transfer is deprecated and will be removed in the next release; "
              "use potmap.evaluation.transport_runs", DeprecationWarning, stacklevel=2)
