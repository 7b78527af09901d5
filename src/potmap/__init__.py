"""potmap: probabilistic occupancy mapping from 2-D LIDAR.

Bayesian Hilbert Maps (BHM), automorphing BHM, and parameter optimal transport of learned maps.
Nothing here touches a GPU or prints at import time.
"""

from .data import LabelledPoints, Scan, ScanSequence, scan_to_points, scans_to_points
from .errors import (
    ConvergenceWarning,
    FileFormatError,
    NotFittedError,
    PotmapError,
    ValidationError,
)

__version__ = "0.1.0"

__all__ = [
    "Scan",
    "ScanSequence",
    "LabelledPoints",
    "scan_to_points",
    "scans_to_points",
    "PotmapError",
    "ValidationError",
    "NotFittedError",
    "FileFormatError",
    "ConvergenceWarning",
    "__version__",
]
