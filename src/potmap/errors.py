"""Exceptions and warnings raised by potmap.

Every error names the parameter (or file), the value it got and what is allowed.
"""

from __future__ import annotations

__all__ = [
    "PotmapError",
    "ValidationError",
    "NotFittedError",
    "FileFormatError",
    "ConvergenceWarning",
]


class PotmapError(Exception):
    """Base class of every error potmap raises on purpose."""


class ValidationError(PotmapError, ValueError):
    """A parameter or an input array has a value that is not allowed."""


class NotFittedError(PotmapError, AttributeError):
    """A model was used for prediction before ``fit``."""


class FileFormatError(PotmapError, ValueError):
    """A file is corrupt, truncated, from another format version, or not what it claims to be."""


class ConvergenceWarning(UserWarning):
    """An iterative solver stopped before reaching its tolerance; the message names the fix."""
