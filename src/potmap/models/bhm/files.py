"""BHM model files: versioned npz, written atomically, read without pickle.

Version 2 adds the optional coarse lattice; version-1 files (a single lattice, from before
``coarse_spacing`` and ``precision_discount`` existed) read back as that single-lattice model.
Version 3 adds the data's extent, where the bias acts (``extent``); files before it read back
with their bias acting everywhere, as they were fitted and predicted.
Version 4 adds the placed kernels (:mod:`potmap.models.bhm.placed`: ``placed_*`` arrays and
their cell); files before it hold none.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ...errors import FileFormatError
from ...features import HingeGrid
from ...io.atomic import load_npz, save_npz
from .placed import PlacedKernels

KIND = "bhm"
VERSION = 4


def _grid_meta(g: HingeGrid) -> dict:
    return {"origin": [float(o) for o in g.origin], "spacing": float(g.spacing),
            "shape": [int(n) for n in g.shape], "gamma": float(g.gamma),
            "cutoff": float(g.cutoff)}


def _grid_from_meta(g: dict) -> HingeGrid:
    return HingeGrid(tuple(g["origin"]), g["spacing"], tuple(g["shape"]), g["gamma"],
                     g["cutoff"])


def save_bhm(model, path: str | Path) -> Path:
    """Write a fitted :class:`~potmap.models.bhm.BayesianHilbertMap` to ``path``."""
    meta = {"params": {k: v for k, v in model.get_params().items() if k != "random_state"},
            "grid": _grid_meta(model.grid_),
            "n_scans": int(getattr(model, "n_scans_", 0)),
            "extent": (None if getattr(model, "extent_", None) is None
                       else [float(v) for v in model.extent_])}
    if model._coarse is not None:
        meta["coarse_grid"] = _grid_meta(model._coarse)
    if meta["params"]["area"] is not None:
        meta["params"]["area"] = [float(a) for a in meta["params"]["area"]]
    arrays = {"mean": model.mean_, "prec": model._prec}
    pk = getattr(model, "placed_", None)
    if pk is not None:
        meta["placed_cell"] = float(pk.cell)
        arrays.update(pk.to_arrays())
    if model._cov is not None:
        arrays["full_prec"] = model._full_prec
        arrays["cov"] = model._cov
    return save_npz(path, kind=KIND, version=VERSION, meta=meta, arrays=arrays)


def load_bhm(cls, path: str | Path):
    """Read a file written by :func:`save_bhm` as an instance of ``cls``."""
    meta, arr = load_npz(path, kind=KIND, versions=(1, 2, 3, VERSION))
    try:
        # files from before the coarse lattice (version 1) hold a single-lattice model whose
        # parameters did not exist yet: read them as that model
        model = cls(**{"coarse_spacing": None, "precision_discount": 1.0, **meta["params"]})
        model.grid_ = _grid_from_meta(meta["grid"])
        model._coarse = (_grid_from_meta(meta["coarse_grid"]) if "coarse_grid" in meta
                         else None)
        if (model._coarse is None) != (model.coarse_spacing is None):
            raise ValueError("coarse_grid does not match coarse_spacing")
        model.mean_ = np.asarray(arr["mean"], dtype=np.float64)
        model._prec = np.asarray(arr["prec"], dtype=np.float64)
        if "full_prec" in arr:
            model._full_prec = np.asarray(arr["full_prec"], dtype=np.float64)
            model._cov = np.asarray(arr["cov"], dtype=np.float64)
        else:
            model._full_prec = model._cov = None
        model.placed_ = (PlacedKernels.from_arrays(meta["placed_cell"], model.grid_.cutoff, arr)
                         if "placed_cell" in meta else None)
        model.n_scans_ = int(meta.get("n_scans", 0))
        ext = meta.get("extent")
        model.extent_ = None if ext is None else tuple(float(v) for v in ext)
        if model.extent_ is not None and len(model.extent_) != 4:
            raise ValueError("extent must hold 4 numbers")
        expected = model._n_lattice + int(bool(model.bias))
    except (KeyError, TypeError, ValueError, AttributeError, IndexError,
            OverflowError) as exc:  # ValidationError is a ValueError
        raise FileFormatError(f"{path}: bhm file is missing or has a bad entry {exc}") from None
    if model.mean_.shape != (expected,) or model._prec.shape != (expected,):
        raise FileFormatError(f"{path}: bhm weights have the wrong shape for its grid")
    if model._full_prec is not None and (model._full_prec.shape != (expected, expected)
                                         or model._cov.shape != (expected, expected)):
        raise FileFormatError(f"{path}: bhm full precision / covariance have the wrong shape "
                              "for its grid")
    return model
