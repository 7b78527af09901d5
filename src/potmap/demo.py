"""Compatibility alias: the demo lives in :mod:`potmap.experiments.demo`."""

from .experiments.demo import FILL_SPACING, DemoConfig, DemoResult, run_demo

__all__ = ["DemoResult", "DemoConfig", "run_demo", "FILL_SPACING"]
