"""Bayesian Hilbert Maps: Bayesian logistic regression on sparse RBF features.

The pieces: :mod:`.estimator` (``BayesianHilbertMap``, the model and its sequential
update), :mod:`.full` (the full-covariance update, ``covariance="full"``), :mod:`.placed`
(``PlacedKernels``, free-form RBF kernels placed beside the lattices), :mod:`.to_kernel_map`
(a fitted map as a :class:`~potmap.models.kernel_map.KernelMap`), :mod:`.files` (the
``bhm`` model files) and ``_compiled`` (the per-batch update compiled with numba).

Examples
--------
>>> import numpy as np
>>> from potmap.models.bhm import BayesianHilbertMap
>>> rng = np.random.default_rng(0)
>>> X = rng.uniform(0, 4, (300, 2)); y = (X[:, 0] > 2).astype(int)
>>> m = BayesianHilbertMap(hinge_spacing=0.5).fit(X, y)
>>> bool(m.predict_proba([[3.5, 2.0]])[0, 1] > 0.5)
True
"""

from .estimator import (
    COARSE_FACTOR,
    SINGLE_SCALE,
    BayesianHilbertMap,
    FitInfo,
    compile_kernels,
    jj_lambda,
)
from .placed import PlacedKernels

__all__ = ["BayesianHilbertMap", "jj_lambda", "FitInfo", "SINGLE_SCALE", "COARSE_FACTOR",
           "compile_kernels", "PlacedKernels"]
