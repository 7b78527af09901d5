"""Occupancy models: Bayesian Hilbert Maps, kernel maps and baselines."""

from .bhm import BayesianHilbertMap, jj_lambda
from .driver import ScanStream, Step, drive
from .kernel_map import KernelMap
from .model_files import load_model
from .octomap import OctoMapBaseline
from .pipeline import map_scans

__all__ = ["BayesianHilbertMap", "KernelMap", "OctoMapBaseline", "jj_lambda", "map_scans",
           "load_model", "drive", "ScanStream", "Step"]
