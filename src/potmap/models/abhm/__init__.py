"""Automorphing Bayesian Hilbert Maps (ABHM) in PyTorch.

Kernels whose location ``h_m``, precision ``gamma_m`` and weight ``w_m`` all have variational
posteriors, fitted by stochastic VI on a Monte Carlo ELBO with sparse, moving features.

The pieces (the GPyTorch split): :mod:`.features` (sparse features and neighbour lists),
:mod:`.posterior` (prior and ``q``), :mod:`.likelihood`, :mod:`.objective` (the ELBO),
:mod:`.estimator` (``AutomorphingHilbertMap``) and :mod:`.regions` (fitting by regions). The
estimator's settings follow the same split (:mod:`.config`): ``features=FeatureConfig(...)``,
``posterior=PosteriorConfig(...)``, ``objective=ObjectiveConfig(...)``.
Importing this package imports torch but touches no GPU.

Examples
--------
>>> import numpy as np
>>> from potmap.models.abhm import AutomorphingHilbertMap, FeatureConfig, ObjectiveConfig
>>> rng = np.random.default_rng(0)
>>> X = rng.uniform(0, 4, (300, 2)); y = (X[:, 0] > 2).astype(int)
>>> m = AutomorphingHilbertMap(features=FeatureConfig(hinge_spacing=0.8),
...                            objective=ObjectiveConfig(n_steps=30), random_state=0).fit(X, y)
>>> m.to_kernel_map().n_kernels == m.n_kernels_
True
"""

from .config import (
    FeatureConfig,
    ObjectiveConfig,
    PosteriorConfig,
    flat_params,
    grouped_params,
)
from .estimator import NO_BACKGROUND, AutomorphingHilbertMap
from .features import NeighbourList
from .hinges import hit_hinges, initial_hinges
from .likelihood import BernoulliLogitLikelihood
from .objective import ELBOTerms, VariationalELBO
from .posterior import ABHMPrior, Positive, VariationalPosterior
from .prediction import mc_predict
from .regions import TiledABHM, fit_abhm_scans

__all__ = ["AutomorphingHilbertMap", "FeatureConfig", "PosteriorConfig", "ObjectiveConfig",
           "grouped_params", "flat_params", "NO_BACKGROUND", "TiledABHM", "fit_abhm_scans", "load", "initial_hinges",
           "hit_hinges", "mc_predict", "NeighbourList",
           "BernoulliLogitLikelihood", "ELBOTerms", "VariationalELBO", "ABHMPrior", "Positive",
           "VariationalPosterior"]


def load(path):
    """Load an ``abhm`` or ``abhm-tiled`` file (what :func:`potmap.models.load_model` calls)."""
    from ...errors import FileFormatError
    from ...io.atomic import read_header

    header = read_header(path)
    kind = None if header is None else header.get("kind")
    if kind == "abhm":
        return AutomorphingHilbertMap.load(path)
    if kind == "abhm-tiled":
        return TiledABHM.load(path)
    raise FileFormatError(f"{path}: not an ABHM file (kind {kind!r}); expected 'abhm' or "
                          "'abhm-tiled'")
