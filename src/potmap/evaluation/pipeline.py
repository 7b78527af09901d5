"""Deprecated: renamed :mod:`potmap.evaluation.runs` (this alias goes in the next release)."""

from __future__ import annotations

import warnings

from .runs import Run, run_sequential, test_train_distances

__all__ = ["Run", "run_sequential", "test_train_distances"]

warnings.warn("potmap.evaluation.pipeline is deprecated and will be removed in the next release; "
              "use potmap.evaluation.runs", DeprecationWarning, stacklevel=2)
