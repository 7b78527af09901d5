"""potmap's own models, each registered once (:func:`~potmap.evaluation.registry.register_model`).

In ``MODELS`` order: ``knn`` (the floor: a vote of the nearest training points), ``bhm``,
``octomap``, ``abhm`` (fitted by regions, refitted at every checkpoint), and the transport's
``pot``, ``repot`` (online RePOT) and ``repot-batch``, built from an atom dictionary. Every
estimator is imported when it is first used, so importing this module stays cheap.
"""

from __future__ import annotations

import sys

import numpy as np

from ..models.model_files import LOADERS
from .registry import register_model, signature_options
from .runs import Run
from .transport_runs import run_transfer

__all__ = ["describe_kernels"]


def _warm_up() -> None:
    """BHM's compiled update: its JIT (or cache load), outside the timed fit."""
    from ..models.bhm import compile_kernels

    compile_kernels()


def _loaded(module: str, *names: str) -> tuple[type, ...]:
    """The classes ``names`` of ``module`` if it is imported, else none: an object of a class
    whose module was never imported cannot be one of them, and the check imports nothing."""
    mod = sys.modules.get(module)
    return () if mod is None else tuple(getattr(mod, n) for n in names)


# -- knn -------------------------------------------------------------------------------------
def _knn_class():
    from ..models.knn import KNNVote

    return KNNVote


def _knn(**params):
    return _knn_class()(**params)


register_model("knn", _knn, input="points", options=lambda: signature_options(_knn_class()),
               types=lambda: (_knn_class(),),
               used_params=lambda params: _knn(**params).get_params(), help="the floor")


# -- bhm -------------------------------------------------------------------------------------
def _bhm_class():
    from ..models.bhm import BayesianHilbertMap

    return BayesianHilbertMap


def _bhm(**params):
    return _bhm_class()(**params)


def _lengthscale(gamma: float) -> float:
    """The RBF lengthscale of ``gamma`` (``exp(-gamma d^2)``), rounded to 12 digits."""
    return float(round(1.0 / np.sqrt(2.0 * gamma), 12))


def _bhm_used(params: dict) -> dict:
    p = _bhm(**params).checked_params()
    return {"hinge_spacing": p["spacing"], "lengthscale": _lengthscale(p["gamma"]),
            "prior_var": p["prior_var"]}


def _describe_bhm(model) -> dict:
    from ..data.raster import model_bounds

    g = model.grid_
    return {"kind": "bhm", "params": {k: v for k, v in model.get_params().items()},
            "n_weights": int(model.n_weights_), "grid_shape": list(g.shape),
            "hinge_spacing": g.spacing, "gamma": g.gamma, "lengthscale": g.lengthscale,
            "coarse_grid": None if len(model.grids_) == 1 else {
                "shape": list(model.grids_[1].shape), "spacing": model.grids_[1].spacing,
                "lengthscale": model.grids_[1].lengthscale},
            "bounds": list(model_bounds(model)), "n_scans": int(model.n_scans_)}


register_model("bhm", _bhm, input="points", options=lambda: signature_options(_bhm_class()),
               area=True, warm_up=_warm_up, fit=True, file_kinds=("bhm",),
               load=LOADERS["bhm"], describe=_describe_bhm, types=lambda: (_bhm_class(),),
               used_params=_bhm_used)


# -- octomap ---------------------------------------------------------------------------------
def _octomap_class():
    from ..models.octomap import OctoMapBaseline

    return OctoMapBaseline


def _octomap(**params):
    return _octomap_class()(**params)


def _octomap_used(params: dict) -> dict:
    from .._validation import check_positive

    return {"resolution": check_positive("resolution", _octomap(**params).resolution)}


register_model("octomap", _octomap, input="scans",
               options=lambda: signature_options(_octomap_class()),
               types=lambda: (_octomap_class(),), used_params=_octomap_used)


# -- abhm ------------------------------------------------------------------------------------
#: the options of ABHM's tiling (TiledABHM), beside the estimator's own
_TILE_OPTIONS = ("region_size", "border")


def _abhm_options() -> tuple[str, ...]:
    """The estimator's keywords (its configs among them), its configs' fields by their flat
    names (``hinge_spacing``: routed into ``features``, as ``--hinge-spacing`` gives it) and
    the tiling's options."""
    from ..models.abhm import AutomorphingHilbertMap
    from ..models.abhm.config import FLAT

    return (*signature_options(AutomorphingHilbertMap, skip=("random_state",)), *FLAT,
            *_TILE_OPTIONS)


def _abhm_params(params: dict) -> dict:
    """``params`` with the configs' fields named flat put into their configs (an option of
    evaluate or the command line, not a deprecated keyword: no warning)."""
    from ..models.abhm import grouped_params

    return grouped_params(params)


def _abhm(random_state=None, **params):
    """ABHM fitted by regions (what evaluate and fit give): a TiledABHM of the estimator."""
    from ..models.abhm import AutomorphingHilbertMap, TiledABHM

    params = _abhm_params(params)
    tile_kw = {k: params.pop(k) for k in _TILE_OPTIONS if k in params}
    return TiledABHM(AutomorphingHilbertMap(random_state=random_state, **params),
                     random_state=random_state, **tile_kw)


def _fit_abhm(data, params: dict, *, free_density=None, free_range=None, random_state=0,
              progress=None, live=None):
    """Scans: :func:`~potmap.models.abhm.fit_abhm_scans` (``progress`` counts regions);
    labelled points: one TiledABHM fit."""
    from ..data.scan import ScanSequence
    from ..models.abhm import fit_abhm_scans

    if isinstance(data, ScanSequence):
        return fit_abhm_scans(data, free_density=free_density, free_range=free_range,
                              random_state=random_state, **_abhm_params(params),
                              callback=progress,
                              on_region=None if live is None else live.region_hook(data))
    return _abhm(random_state=random_state, **params).fit(data.X, data.y)


def describe_kernels(model) -> dict:
    """A model that exports a kernel map (``to_kernel_map()``): its kernels, extent and
    widths, under its class name."""
    km = model.to_kernel_map()
    return {"kind": type(model).__name__, "n_kernels": len(km),
            "bounds": list(km.bounds()) if len(km) else None,
            "gamma_median": float(np.median(km.gammas)) if len(km) else None,
            "lengthscale_median": float(np.median(1 / np.sqrt(2 * km.gammas)))
            if len(km) else None}


register_model("abhm", _abhm, input="points", sequential=False, options=_abhm_options,
               seeded=True, warm_up=_warm_up, fit=_fit_abhm,
               file_kinds=("abhm", "abhm-tiled"), load=LOADERS["abhm"],
               describe=describe_kernels,
               types=lambda: _loaded("potmap.models.abhm", "AutomorphingHilbertMap",
                                     "TiledABHM"))


# -- the transport: pot, repot, repot-batch ---------------------------------------------------
def _transport_options() -> tuple[str, ...]:
    """ParameterTransport's keywords, its steps' names, their flat (deprecated) field names, and
    ``repot_params`` (the refinement's: RePOT's, or online RePOT's)."""
    from ..transport.config import CONFIGS, FLAT
    from ..transport.pot import ParameterTransport

    return (*signature_options(ParameterTransport), *CONFIGS, *FLAT, "repot_params")


def _pot(atoms, **params):
    from ..transport import ParameterTransport

    params.pop("repot_params", None)
    return ParameterTransport(atoms, **params)


def _repot(atoms, **params):
    from ..transport import OnlineRePOT

    rp = dict(params.pop("repot_params", None) or {})
    return OnlineRePOT(atoms, transport_params=dict(rp.pop("transport_params", None) or {},
                                                    **params), **rp)


def _transfer_run(name: str):
    def run(plan, params: dict, *, seed: int, progress=None, atoms=None) -> Run:
        return run_transfer(plan, name, atoms, params, seed, progress)

    return run


def _kernel_map_types() -> tuple[type, ...]:
    from ..models.kernel_map import KernelMap

    return (KernelMap,)


def _describe_kernel_map(model) -> dict:
    return {"kind": "kernel-map", "n_kernels": len(model),
            "bounds": list(model.bounds()) if len(model) else None,
            "gamma_median": float(np.median(model.gammas)) if len(model) else None,
            "bias": [model.bias_mean, model.bias_var], "extra": sorted(model.extra)}


def _load_online_repot(path):
    from ..transport import OnlineRePOT

    return OnlineRePOT.load(path)


def _describe_online_repot(model) -> dict:
    return {**_describe_bhm(model.bhm_), "kind": "online-repot",
            "n_scans": int(model.n_scans_), "n_transported": int(model.n_transported_),
            "n_primed": int(model.n_primed_)}


register_model("pot", _pot, input="atoms", options=_transport_options, run=_transfer_run("pot"),
               file_kinds=("kernel-map",), load=LOADERS["kernel-map"],
               describe=_describe_kernel_map, types=_kernel_map_types)
register_model("repot", _repot, input="atoms", options=_transport_options,
               run=_transfer_run("repot"), warm_up=_warm_up, file_kinds=("online-repot",),
               load=_load_online_repot, describe=_describe_online_repot,
               types=lambda: _loaded("potmap.transport.repot_online", "OnlineRePOT"),
               help="online")
register_model("repot-batch", _pot, input="atoms", sequential=False,
               options=_transport_options, run=_transfer_run("repot-batch"),
               file_kinds=("kernel-map",), load=LOADERS["kernel-map"],
               describe=_describe_kernel_map, types=_kernel_map_types)
