"""Data layer: scans, labelled points, beam sampling and held-out protocols."""

from .points import LabelledPoints
from .sampling import scan_to_points, scans_to_points
from .scan import Scan, ScanSequence

__all__ = ["Scan", "ScanSequence", "LabelledPoints", "scan_to_points", "scans_to_points"]
