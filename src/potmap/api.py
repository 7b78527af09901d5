"""One-call Python equivalents of the command-line subcommands.

============================  =========================================
``potmap fit``                :func:`fit_dataset`
``potmap evaluate``           :func:`evaluate` (= :func:`potmap.evaluation.runner.evaluate`)
``potmap plot``               :func:`potmap.plotting.plot_map`
``potmap info``               :func:`describe`
``potmap simulate``           :func:`potmap.sim.simulate` + :func:`potmap.io.save_scans`
``potmap plot-world``         :func:`potmap.sim.plot_world`
``potmap atoms build``        :func:`build_atom_dictionary`
``potmap transfer``           :func:`potmap.transport.transfer`; with ``--scheduler``,
                              ``--tiles`` or ``--rerun``: :func:`transfer_dataset`
``potmap export``             :func:`potmap.export.export_map`
``potmap experiment``         :func:`potmap.experiments.run_experiment`
``potmap demo``               :func:`run_demo`
============================  =========================================
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from .data.points import LabelledPoints
from .data.scan import ScanSequence
from .data.splits import PROTOCOLS, check_protocol_options
from .errors import ValidationError
from .evaluation.runner import MODELS, EvaluationResult, evaluate
from .experiments.common import write_json

__all__ = ["fit_dataset", "describe", "run_demo", "write_json",
           "build_atom_dictionary", "transfer_dataset", "evaluate", "EvaluationResult",
           "check_protocol_options", "MODELS", "PROTOCOLS"]

log = logging.getLogger(__name__)


def fit_dataset(data: ScanSequence | LabelledPoints, model: str = "bhm", *,
                params: dict | None = None, free_density: float | None = None,
                random_state: int | None = 0,
                callback: Callable[[int, Any], None] | None = None):
    """Fit a model on a whole dataset, scan by scan (point data: grouped by scan id).

    Examples
    --------
    >>> from potmap.sim import simulate
    >>> m = fit_dataset(simulate("indoor", n_scans=5, seed=0), "bhm")
    >>> m.n_scans_
    5
    """
    from .evaluation.runner import make_model

    if model == "abhm":
        from .models.abhm import TiledABHM, fit_abhm_scans

        if isinstance(data, ScanSequence):
            return fit_abhm_scans(data, random_state=random_state, **(params or {}))
        from .models.abhm import AutomorphingHilbertMap

        return TiledABHM(AutomorphingHilbertMap(random_state=random_state, **(params or {})),
                         random_state=random_state).fit(data.X, data.y)
    if model != "bhm":
        raise ValidationError(f"model must be 'bhm' or 'abhm' for fit (got {model!r}); "
                              "OctoMap is available as a baseline in evaluate")
    est = make_model(model, **(params or {}))
    if isinstance(data, ScanSequence):
        if len(data) == 0:
            raise ValidationError("the dataset has no scans")
        if est.area is None:
            est.area = data.bounds()
        kw = {} if free_density is None else {"free_density": free_density}
        est.fit_scans(data, random_state=random_state, callback=callback, **kw)
    elif isinstance(data, LabelledPoints):
        if len(data) == 0:
            raise ValidationError("the dataset has no points")
        if est.area is None:
            est.area = (*data.X.min(0), *data.X.max(0))
        order = np.argsort(data.scan, kind="stable")
        ids, starts = np.unique(data.scan[order], return_index=True)
        for k, (a, b) in enumerate(zip(starts, np.r_[starts[1:], order.size], strict=True)):
            sel = order[a:b]
            est.partial_fit(data.X[sel], data.y[sel])
            if callback is not None:
                callback(k, int(ids[k]))
    else:
        raise ValidationError(
            f"data must be scans or labelled points, got {type(data).__name__}")
    return est


def build_atom_dictionary(sources, *, maps=None, source_model: str = "abhm", n_atoms: int = 6,
                          random_state: int = 0, **kwargs):
    """Build an atom dictionary (``potmap atoms build``): ``maps`` are saved source maps."""
    from .models import load_model
    from .transport import build_atoms

    kernel_maps = None
    if maps:
        kernel_maps = []
        for m in maps:
            mm = load_model(m)
            kernel_maps.append(mm.to_kernel_map() if hasattr(mm, "to_kernel_map") else mm)
    return build_atoms(list(sources), kernel_maps, source_model=source_model, n_atoms=n_atoms,
                       random_state=random_state, **kwargs)


def describe(model) -> dict:
    """A JSON-serialisable summary of a fitted model (what ``potmap info`` prints)."""
    from .models import BayesianHilbertMap, KernelMap
    from .plotting import model_bounds

    if isinstance(model, BayesianHilbertMap):
        g = model.grid_
        return {"kind": "bhm", "params": {k: v for k, v in model.get_params().items()},
                "n_weights": int(model.n_weights_), "grid_shape": list(g.shape),
                "hinge_spacing": g.spacing, "gamma": g.gamma, "lengthscale": g.lengthscale,
                "bounds": list(model_bounds(model)), "n_scans": int(model.n_scans_)}
    if isinstance(model, KernelMap):
        return {"kind": "kernel-map", "n_kernels": len(model),
                "bounds": list(model.bounds()) if len(model) else None,
                "gamma_median": float(np.median(model.gammas)) if len(model) else None,
                "bias": [model.bias_mean, model.bias_var], "extra": sorted(model.extra)}
    if hasattr(model, "to_kernel_map"):  # ABHM and tiled ABHM
        km = model.to_kernel_map()
        return {"kind": type(model).__name__, "n_kernels": len(km),
                "bounds": list(km.bounds()) if len(km) else None,
                "gamma_median": float(np.median(km.gammas)) if len(km) else None,
                "lengthscale_median": float(np.median(1 / np.sqrt(2 * km.gammas)))
                if len(km) else None}
    raise ValidationError(f"cannot describe a {type(model).__name__}")


def run_demo(out: str | Path = "potmap-demo", *, quick: bool = False, seed: int = 0,
             stage: Callable[[str], None] | None = None,
             progress: Callable[[str, int, int], None] | None = None):
    """The main job (``potmap demo``); see :func:`potmap.experiments.demo.run_demo`."""
    from .experiments.demo import run_demo as _run

    return _run(out, quick=quick, seed=seed, stage=stage, progress=progress)




def transfer_dataset(target, atoms, *, refine: bool = False, scheduler="sync",
                     n_workers: int = 2, tiles=None, resume: bool = False,
                     rerun: str | Path | None = None, batch_size: int = 8,
                     tile_size: float | None = None, repot_params: dict | None = None,
                     random_state: int = 0, connect_timeout: float = 10.0,
                     progress: Callable[[int, int], None] | None = None, **params):
    """POT / RePOT of a target on a Dask scheduler, into a tile store, logged to rerun
    (``potmap transfer --scheduler ... --tiles ... --rerun ...``).

    Parameters
    ----------
    target : ScanSequence or path of a scan dataset (any format :func:`potmap.io.load` reads)
    atoms : AtomDictionary or path of a saved one
    refine : bool
        RePOT (weights refined on the target) after the transport.
    scheduler : {"sync", "local", "processes"}, "tcp://HOST:PORT" or distributed.Client
        See :mod:`potmap.mapping.distributed`; ``"sync"`` (default) needs no Dask and equals
        :func:`potmap.transport.transfer`.
    n_workers : int
        Workers of a ``"local"`` or ``"processes"`` cluster.
    tiles : folder or TileStore, optional
        Journal tile store of the transported kernels (city scale, resumable).
    resume : bool
        Continue a store that already holds scans (without it such a store is refused, so
        that a typo does not silently mix two runs).
    rerun : path, optional
        Write a rerun ``.rrd`` recording of the scans, their transported kernels and the final
        map (needs ``potmap[rerun]``); written atomically at the end.
    tile_size : float, optional
        Tile edge (m) of a new tile store (default 50).
    repot_params : dict, optional
        Keyword parameters of :class:`~potmap.transport.RePOT` (e.g. ``fill_spacing``).
    batch_size, random_state, connect_timeout, progress, **params
        As for :func:`potmap.mapping.distributed.distributed_transfer`.

    Returns
    -------
    potmap.mapping.distributed.DistributedResult

    Examples
    --------
    >>> res = transfer_dataset("town2.npz", "atoms.npz", scheduler="local",
    ...                        tiles="town2-tiles")                         # doctest: +SKIP
    >>> res.kernel_map.save("town2-pot.npz")                                # doctest: +SKIP
    """
    from .mapping.distributed import distributed_transfer
    from .mapping.tiles import MANIFEST, TileStore
    from .transport import AtomDictionary

    if isinstance(target, (str, Path)):
        from .io import load

        target = load(target)
        if not isinstance(target, ScanSequence):
            raise ValidationError(f"target must be a scan dataset, got a {type(target).__name__}")
    if isinstance(atoms, (str, Path)):
        atoms = AtomDictionary.load(atoms)
    if resume and tiles is None:
        raise ValidationError("resume=True needs tiles (the store to resume); got tiles=None")
    if tiles is not None and not resume:
        done = 0
        if isinstance(tiles, TileStore):
            done = len(tiles.done_scans())
        elif (Path(tiles) / MANIFEST).is_file():
            done = len(TileStore(tiles).done_scans())
        if done:
            raise ValidationError(
                f"tiles={str(tiles)!r} already holds {done} transferred scans; allowed: "
                "resume=True (--resume) to continue that run, or a new folder")
    rec = None
    on_scan = None
    if rerun is not None:
        from .rerun_log import RerunLog

        rec = RerunLog(rerun, seed=int(random_state) if isinstance(random_state, int) else 0)

        def on_scan(i, scan, km):
            rec.log_scan(i, scan)
            rec.log_kernels(i, km)

    try:
        res = distributed_transfer(target, atoms, scheduler=scheduler, n_workers=n_workers,
                                   tiles=tiles, tile_size=tile_size,
                                   batch_size=batch_size, refine=refine,
                                   repot_params=repot_params, random_state=random_state, connect_timeout=connect_timeout,
                                   progress=progress, on_scan=on_scan, **params)
        if rec is not None:
            model = res.kernel_map if res.kernel_map is not None else res.tiles
            if model is not None and len(model):
                rec.log_map(model)
            rec.close()
    except BaseException:
        if rec is not None:
            rec.abort()
        raise
    return res
