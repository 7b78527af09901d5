"""Occupancy models: Bayesian Hilbert Maps, kernel maps and baselines."""

from .bhm import BayesianHilbertMap, jj_lambda
from .kernel_map import KernelMap
from .octomap import OctoMapBaseline

__all__ = ["BayesianHilbertMap", "KernelMap", "OctoMapBaseline", "jj_lambda"]
