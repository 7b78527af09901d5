"""Deprecated: transport maps moved to :mod:`potmap.transport.displacement` (this module is
kept for one release and warns)."""

from __future__ import annotations

import warnings

from . import displacement as _new

warnings.warn("potmap.transport.mapping is deprecated and will be removed in the next release; "
              "use potmap.transport.displacement", DeprecationWarning, stacklevel=2)


def __getattr__(name: str):
    return getattr(_new, name)
