"""Data layer: scans, labelled points, kernel parameters, beam sampling and held-out protocols."""

from .kernels import KernelParams
from .points import LabelledPoints
from .sampling import scan_to_points, scans_to_points
from .scan import Scan, ScanSequence

__all__ = ["Scan", "ScanSequence", "LabelledPoints", "KernelParams", "scan_to_points",
           "scans_to_points"]
