"""``abhm`` files: a fitted :class:`~potmap.models.abhm.AutomorphingHilbertMap` in a versioned,
pickle-free npz (what its ``save`` and ``load`` call).

Versions:

* 1: no background (written before the ``background`` parameter; such a model loads with
  ``background=None``);
* 2: the background's kernels as ``background__<array>`` arrays (every lattice hinge of the
  background BHM, touched or not);
* 3 (written now): the background's touched hinges as kernels and its untouched ones as
  lattices (``meta["background_lattices"]`` and ``background_lattice<k>__touched``,
  :func:`potmap.data.lattice.lattices_to_file`): the same predictions as version 2, a fraction
  of the size.

Every version records the estimator's parameters in ``meta["params"]``: files written before
the configs (:mod:`~potmap.models.abhm.config`) hold them flat (``"hinge_spacing": 1.0``), newer
ones by config (``"features": {"hinge_spacing": 1.0, ...}``); both load
(:func:`~potmap.models.abhm.config.params_from_json`), into the same model.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ...data.lattice import lattices_from_file, lattices_to_file
from ...errors import FileFormatError
from ...io.atomic import load_npz, save_npz
from ..kernel_map import KernelMap
from .background import fixed_geometry
from .config import params_from_json

__all__ = ["KIND", "VERSION", "load_abhm", "save_abhm"]

KIND = "abhm"
VERSION = 3
_BG = ("hinges", "gammas", "weight_mean", "weight_var")
_LATTICE_PREFIX = "background_lattice"


def save_abhm(model, path: str | Path) -> Path:
    """Write a fitted ``AutomorphingHilbertMap`` as an ``abhm`` file (version 3)."""
    meta = {"params": model._meta_params(), "bias_mean": model.bias_mean_,
            "bias_var": model.bias_var_, "cutoff": model.cutoff_, "n_iter": model.n_iter_,
            "converged": model.converged_, "fit_time": float(getattr(model, "fit_time_", 0.0)),
            "n_points": int(getattr(model, "n_points_", 0)),
            "n_neighbour_builds": model.n_neighbour_builds_,
            "extent": (None if getattr(model, "extent_", None) is None
                       else [float(v) for v in model.extent_])}
    arrays = {"hinges": model.hinges_, "hinge_scales": model.hinge_scales_,
              "log_gamma_loc": model.log_gamma_loc_,
              "log_gamma_scales": model.log_gamma_scales_,
              "weights_mean": model.weights_mean_, "weights_var": model.weights_var_,
              "initial_hinges": model.initial_hinges_, "elbo_history": model.elbo_history_}
    bg = getattr(model, "background_", None)
    if bg is not None:
        meta["background_bias"] = [bg.bias_mean, bg.bias_var]
        arrays.update({f"background__{k}": getattr(bg, k) for k in _BG})
        lmeta, larrays = lattices_to_file(bg.lattices, _LATTICE_PREFIX)
        meta["background_lattices"] = lmeta
        arrays.update(larrays)
    return save_npz(path, kind=KIND, version=VERSION, meta=meta, arrays=arrays)


def load_abhm(cls, path: str | Path):
    """Read an ``abhm`` file of any version into a fitted ``cls``."""
    meta, arr = load_npz(path, kind=KIND, versions=(1, 2, VERSION))
    try:
        # version 1 files predate the background parameter: they were fitted without one
        model = cls(**params_from_json(meta["params"], background_default=None))
        model.hinges_ = np.asarray(arr["hinges"], dtype=np.float64)
        m = model.hinges_.shape[0]
        model.hinge_scales_ = np.asarray(arr["hinge_scales"], dtype=np.float64)
        model.log_gamma_loc_ = np.asarray(arr["log_gamma_loc"], dtype=np.float64)
        model.log_gamma_scales_ = np.asarray(arr["log_gamma_scales"], dtype=np.float64)
        model.weights_mean_ = np.asarray(arr["weights_mean"], dtype=np.float64)
        model.weights_var_ = np.asarray(arr["weights_var"], dtype=np.float64)
        model.initial_hinges_ = np.asarray(arr["initial_hinges"], dtype=np.float64)
        model.elbo_history_ = np.asarray(arr["elbo_history"], dtype=np.float64)
        model.bias_mean_ = float(meta["bias_mean"])
        model.bias_var_ = float(meta["bias_var"])
        model.cutoff_ = float(meta["cutoff"])
        model.n_iter_ = int(meta["n_iter"])
        model.converged_ = bool(meta["converged"])
        model.fit_time_ = float(meta.get("fit_time", 0.0))
        model.n_points_ = int(meta.get("n_points", 0))
        model.n_neighbour_builds_ = int(meta.get("n_neighbour_builds", 0))
        # files before the extent was stored: the bias acts everywhere, as it was fitted
        model.extent_ = None if meta.get("extent") is None else tuple(
            float(v) for v in meta["extent"])
        model.background_ = None
        if "background_bias" in meta:
            bm, bv = (float(v) for v in meta["background_bias"])
            lattices = lattices_from_file(meta.get("background_lattices", []), arr,
                                          _LATTICE_PREFIX)
            model.background_ = fixed_geometry(KernelMap(
                *(arr[f"background__{k}"] for k in _BG), bm, bv, model.cutoff_,
                lattices=lattices))
        model._kmap = None
    except (KeyError, TypeError, ValueError, AttributeError, IndexError,
            OverflowError) as exc:  # ValidationError is a ValueError
        raise FileFormatError(f"{path}: abhm file is missing or has a bad entry ({exc})"
                              ) from None
    shapes = {"hinges": (m, 2), "hinge_scales": (m, 2), "log_gamma_loc": (m,),
              "log_gamma_scales": (m,), "weights_mean": (m,), "weights_var": (m,)}
    for k, s in shapes.items():
        if arr[k].shape != s:
            raise FileFormatError(f"{path}: abhm array {k!r} has shape {arr[k].shape}, "
                                  f"expected {s}")
    return model
