"""One-call Python equivalents of the command-line subcommands.

============================  =========================================
``DATA`` of any command      :func:`load_dataset`
``potmap fit``                :func:`fit_dataset`
``potmap evaluate``           :func:`evaluate` (= :func:`potmap.evaluation.runner.evaluate`)
``potmap plot``               :func:`plot_model_file`
``potmap info``               :func:`describe_file`
``potmap simulate``           :func:`simulate_to_file`
``potmap plot-world``         :func:`plot_world_file`
``potmap convert``            :func:`convert_dataset`
``potmap atoms build``        :func:`build_atom_dictionary`
``potmap transfer``           :func:`transfer_dataset` (serial = the synchronous scheduler;
                              the same map as :func:`potmap.transport.transfer`)
``potmap export``             :func:`export_file`
``potmap experiment``         :func:`run_experiment`
``potmap demo``               :func:`run_demo`
============================  =========================================
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ._validation import UNSET, check_in, renamed_keyword
from .data.kernels import KernelParams
from .data.points import LabelledPoints
from .data.scan import ScanSequence
from .data.splits import PROTOCOLS, check_protocol_options
from .errors import ValidationError
from .evaluation.registry import (
    ModelSpec,
    check_model_params,
    model_names,
    model_options,
    model_spec,
    register_model,
    unregister_model,
)
from .evaluation.runner import MODELS, EvaluationResult, evaluate
from .experiments.common import write_json

__all__ = ["fit_dataset", "describe", "run_demo", "write_json",
           "build_atom_dictionary", "transfer_dataset", "evaluate", "EvaluationResult",
           "check_protocol_options", "check_output_file", "plot_calibration", "MODELS",
           "PROTOCOLS", "ModelSpec", "register_model", "unregister_model", "model_names",
           "model_options", "model_spec"]

log = logging.getLogger(__name__)


def fit_dataset(data: ScanSequence | LabelledPoints, model: str = "bhm", *,
                params: dict | None = None, free_density: float | None = None,
                free_range: float | None = None, random_state: int | None = 0,
                progress: Callable[[int, int], None] | None = None,
                callback: Callable[[int, Any], None] | None = None,
                live: dict | None = None):
    """Fit a model on a whole dataset, scan by scan (point data: grouped by scan id).

    BHM goes through :func:`potmap.models.pipeline.map_scans`; ABHM is fitted by regions
    (:func:`potmap.models.abhm.fit_abhm_scans`); a registered model as its registration says
    (``model_names(fittable=True)``).

    Parameters
    ----------
    data : ScanSequence or LabelledPoints
    model : {"bhm", "abhm"} or another registered model that fit takes
    params : dict, optional
        The model's constructor parameters.
    free_density : float, optional
        Free points per metre of beam (scans only).
    free_range : float, optional
        Free length in metres credited to a beam with no return (scans only; default each
        scan's reach, the 90 % quantile of its hit ranges; above the scan's ``max_range`` it
        is clamped to it; 0 drops such beams; ``docs/defaults.md``, "Beams without a return").
    random_state : None or int, default 0
        Seeds the beam sampling (and ABHM).
    progress : callable, optional
        ``progress(done, total)`` after each scan (BHM) or region (ABHM, scans only).
    callback : callable, optional
        Deprecated, use ``progress``: ``callback(i, scan)`` (``callback(i, scan_id)`` for
        points) after each scan.
    live : dict, optional
        Serve the map to Foxglove while it is fitted (``potmap fit --live``): the keyword
        arguments of :class:`potmap.export.foxglove_live.LiveMap` (``port``, ``hz``, ``linger``,
        ``record``, ``host``, ``notify``, ``on_final``). The server starts before the fit (a bad
        option or a port in use fails first) and returns once the final map has been served for
        ``linger`` seconds (None: until Ctrl-C). Needs ``potmap[foxglove]``.

    Examples
    --------
    >>> from potmap.sim import simulate
    >>> m = fit_dataset(simulate("indoor", n_scans=5, seed=0), "bhm")
    >>> m.n_scans_
    5
    """
    if callback is not None:
        warnings.warn("fit_dataset(callback=) is deprecated and will be removed in the next "
                      "release; use progress=, called as progress(done, total)",
                      DeprecationWarning, stacklevel=2)
    if live is None:
        return _fit_dataset(data, model, params, free_density, free_range, random_state,
                            progress, callback, None)
    from .export.foxglove_live import LiveMap

    with LiveMap(**live) as pub:
        est = _fit_dataset(data, model, params, free_density, free_range, random_state,
                           progress, callback, pub)
        pub.finish(est)
    return est


def _fit_dataset(data, model, params, free_density, free_range, random_state, progress,
                 callback, pub):
    if isinstance(data, LabelledPoints) and (free_density is not None or free_range is not None):
        raise ValidationError(
            f"free_density and free_range apply to scans; these are labelled points (sampled "
            f"already), got free_density={free_density!r}, free_range={free_range!r}")
    fittable = model_names(fittable=True)
    if model not in fittable:
        raise ValidationError(f"model must be one of {fittable} for fit, got {model!r}"
                              + ("; the others are scored by evaluate"
                                 if model in model_names() else ""))
    spec = model_spec(model)
    params = check_model_params(model, params)
    if not isinstance(data, (ScanSequence, LabelledPoints)):
        raise ValidationError(
            f"data must be scans or labelled points, got {type(data).__name__}")
    report = progress
    if callback is not None and spec.sequential:  # called per scan (or per scan id)
        items = data if isinstance(data, ScanSequence) else np.unique(data.scan).tolist()

        def report(done: int, total: int) -> None:
            callback(done - 1, items[done - 1])
            if progress is not None:
                progress(done, total)
    return spec.fit_data(data, params, free_density=free_density, free_range=free_range,
                         random_state=random_state, progress=report, live=pub)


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
    """A JSON-serialisable summary of a fitted model, an atom dictionary, a scan sequence or a
    tile store (what ``potmap info`` prints)."""
    from .evaluation.builtin_models import describe_kernels
    from .evaluation.registry import describe_model

    d = describe_model(model)  # a registered model's own description
    if d is not None:
        return d
    if hasattr(model, "to_kernel_map"):  # any other model that exports its kernels
        return describe_kernels(model)
    from .mapping.tiles import TileStore
    from .transport import AtomDictionary

    if isinstance(model, AtomDictionary):  # sizes and kernel widths, per atom too
        return model.summary()
    if isinstance(model, ScanSequence):
        beams = [s.n_beams for s in model.scans]
        return {"kind": "scan-sequence", "n_scans": len(model),
                "beams_per_scan": {"min": min(beams), "max": max(beams)} if beams else None,
                "max_range_m": max((s.max_range for s in model.scans), default=None),
                "bounds": list(model.bounds()) if len(model) else None}
    if isinstance(model, TileStore):
        return {"kind": "tile-store", "n_tiles": len(model.tiles()),
                "n_kernels": int(model.n_kernels), "n_scans": len(model.done_scans()),
                "tile_size_m": model.tile_size,
                "bounds": list(model.bounds()) if model.n_kernels else None}
    raise ValidationError(f"cannot describe a {type(model).__name__}")


def run_demo(out: str | Path = "potmap-demo", *, quick: bool = False, seed: int = 0,
             stage: Callable[[str], None] | None = None,
             progress: Callable[[str, int, int], None] | None = None):
    """The main job (``potmap demo``); see :func:`potmap.experiments.demo.run_demo`."""
    from .experiments.demo import run_demo as _run

    return _run(out, quick=quick, seed=seed, stage=stage, progress=progress)




def transfer_dataset(target, atoms, *, refine: bool | str = "none", scheduler="sync",
                     n_workers: int = 2, tiles=None, resume: bool = False,
                     rerun: str | Path | None = None, batch_size: int = 8,
                     tile_size: float | None = None, repot_params: dict | None = None,
                     fill_spacing: float | None = None,
                     random_state: int = 0, connect_timeout: float = 10.0,
                     progress: Callable[[int, int], None] | None = None,
                     live: dict | None = None, **params):
    """POT / RePOT of a target on a Dask scheduler, into a tile store, logged to rerun
    (``potmap transfer --scheduler ... --tiles ... --rerun ...``).

    Parameters
    ----------
    target : ScanSequence or path of a scan dataset (any format :func:`potmap.io.load` reads)
    atoms : AtomDictionary or path of a saved one
    refine : {"none", "online", "batch"} (or True, ``"online"``; False, ``"none"``)
        RePOT: ``"online"``, the transported weights as the prior of a BHM updated scan by
        scan (:class:`~potmap.transport.OnlineRePOT`); ``"batch"``, the batch refinement of
        the whole transported map (``repot-batch``; the one ``fill_spacing`` belongs to).
    fill_spacing : float, optional
        ``refine="batch"``: add plain BHM kernels on a lattice of this spacing [m] where the
        transport left gaps (RePOT's ``fill_spacing``).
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
    live : dict, optional
        Serve the scans and the map to Foxglove while they are transported, as
        :func:`fit_dataset` does (the keyword arguments of
        :class:`potmap.export.foxglove_live.LiveMap`); the final map, refined for RePOT, is
        served for ``linger`` seconds (None: until Ctrl-C). Needs ``potmap[foxglove]``.
    tile_size : float, optional
        Tile edge (m) of a new tile store (default 50).
    repot_params : dict, optional
        Keyword parameters of :class:`~potmap.transport.OnlineRePOT` (online) or
        :class:`~potmap.transport.RePOT` (batch, e.g. ``fill_spacing``).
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

    opts = {"refine": refine} if fill_spacing is None else {"refine": refine,
                                                             "fill_spacing": fill_spacing}
    check_command_options("transfer", **opts)
    if fill_spacing is not None:
        repot_params = {**(repot_params or {}), "fill_spacing": fill_spacing}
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
    rec = pub = None
    on_scan = None
    if rerun is not None:
        from .rerun_log import RerunLog

        rec = RerunLog(rerun, seed=int(random_state) if isinstance(random_state, int) else 0)

        def on_scan(i, scan, km):
            rec.log_scan(i, scan)
            rec.log_kernels(i, km)
    try:
        if live is not None:  # a bad option or a port in use fails here, before the scans
            from .export.foxglove_live import LiveMap

            pub = LiveMap(**live)
            on_scan = pub.transfer_hook(atoms, then=on_scan)
        res = distributed_transfer(target, atoms, scheduler=scheduler, n_workers=n_workers,
                                   tiles=tiles, tile_size=tile_size,
                                   batch_size=batch_size, refine=refine,
                                   repot_params=repot_params, random_state=random_state,
                                   connect_timeout=connect_timeout,
                                   progress=progress, on_scan=on_scan, **params)
        if rec is not None:
            model = res.kernel_map if res.kernel_map is not None else res.tiles
            if model is not None and len(model):
                rec.log_map(model)
            rec.close()
        if pub is not None:
            pub.finish(res.kernel_map if res.kernel_map is not None else res.tiles)
    except BaseException:
        if rec is not None:
            rec.abort()
        raise
    finally:
        if pub is not None:
            pub.close()
    return res


def check_live(live: dict | None) -> dict | None:
    """``--live`` options checked and the SDK found, before any data is read (None: no live)."""
    from .export.foxglove_live import check_live as _check

    return None if live is None else _check(live)


def load_dataset(path: str | Path, format: str | None = None, *, scan_topic: str | None = None,
                 pose_topic: str | None = None, fixed_frame: str | None = None):
    """Read a dataset (what every command's ``DATA`` argument does): :func:`potmap.io.load`,
    with the ROS bag options refused for anything that is not a bag, and kernel parameters
    (CARLA parameter files, potmap kernel-map files) returned as a
    :class:`~potmap.models.KernelMap`."""
    from .io import detect_format, load

    bag = {k: v for k, v in (("scan_topic", scan_topic), ("pose_topic", pose_topic),
                             ("fixed_frame", fixed_frame)) if v is not None}
    if bag and (format or detect_format(path)) != "rosbag":
        raise ValidationError(f"--scan-topic, --pose-topic and --fixed-frame apply to ROS bags "
                              f"only, and {path} is not one")
    data = load(path, format=format, **bag)
    if isinstance(data, KernelParams):  # io returns data; the model is built here
        from .models.kernel_map import KernelMap

        return KernelMap.from_params(data)
    return data


def load_atoms(path: str | Path):
    """An atom dictionary file (``--atoms``)."""
    from .transport import AtomDictionary

    return AtomDictionary.load(path)


def load_model_file(path: str | Path):
    """Any potmap model file: :func:`potmap.models.load_model`."""
    from .models import load_model

    return load_model(path)


def check_output_file(name: str, path: str | Path, suffixes: tuple[str, ...] = (".png",)
                      ) -> Path:
    """Check, before any work, that ``path`` can be written: its folder exists and is
    writable, it is not a folder, and it ends in one of ``suffixes``.

    Examples
    --------
    >>> check_output_file("out", "/nonexistent-folder/x.png")
    Traceback (most recent call last):
    ...
    potmap.errors.ValidationError: out='/nonexistent-folder/x.png': its folder does not exist
    """
    import os

    p = Path(path)
    if p.suffix.lower() not in suffixes:
        raise ValidationError(f"{name}={str(path)!r} must end in {' or '.join(suffixes)}")
    if p.is_dir():
        raise ValidationError(f"{name}={str(path)!r} is a folder; give a file name")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise ValidationError(f"{name}={str(path)!r}: its folder does not exist")
    if not os.access(parent, os.W_OK) or (p.exists() and not os.access(p, os.W_OK)):
        raise ValidationError(f"{name}={str(path)!r} is not writable")
    return p


def plot_calibration(result: EvaluationResult, out: str | Path) -> Path:
    """Draw the reliability diagram of an evaluation (``potmap evaluate --plot-calibration``)
    as a PNG, written atomically."""
    from .plotting import plot_reliability

    rel = result.reliability
    if not rel:
        raise ValidationError("this evaluation result holds no reliability diagram")
    nan = float("nan")
    conf = [nan if v is None else v for v in rel["confidence"]]
    freq = [nan if v is None else v for v in rel["frequency"]]
    return plot_reliability(rel["counts"], conf, freq, out, ece=result.ece,
                            title=f"{result.model}, {result.protocol} ({result.n_test} test points)")


def plot_model_file(model_file: str | Path, out: str | Path, *, area=None,
                    resolution: float | None = None, kernels: bool = False,
                    bounds=UNSET) -> Path:
    """``potmap plot``: the probability and standard deviation maps of a model file over
    ``area`` (``bounds=`` is its deprecated name)."""
    from .plotting import plot_map

    area = renamed_keyword("plot_model_file", "bounds", bounds, "area", area)
    return plot_map(load_model_file(model_file), out, area=area, resolution=resolution,
                    kernels=kernels, title=str(Path(model_file).name))


def describe_file(model_file: str | Path) -> dict:
    """``potmap info``: what a potmap file holds, for every kind potmap writes: models (BHM,
    ABHM, tiled ABHM, kernel maps, online RePOT), atom dictionaries, scan files, tile stores (a
    folder) and their tiles and transfer journal, exported rasters and occupancy grids.

    Examples
    --------
    >>> describe_file("atoms.npz")["n_atoms"]                     # doctest: +SKIP
    6
    """
    from .io.atomic import read_header

    path = Path(model_file)
    if path.is_dir():
        from .mapping.tiles import MANIFEST, TileStore

        if (path / MANIFEST).is_file():
            return describe(TileStore(path))
    header = read_header(path) if path.is_file() else None
    kind = header.get("kind") if header else None
    if kind == "atom-dictionary":
        return describe(load_atoms(path))
    if kind == "scan-sequence":
        from .io import load_scans

        return describe(load_scans(path))
    if kind in ("occupancy-raster", "occupancy-grid", "kernel-map-tile"):
        meta = header.get("meta")
        return {"kind": kind, "version": header.get("version"),
                **(meta if isinstance(meta, dict) else {})}
    if kind is None and path.is_file() and path.suffix == ".json":
        import json

        try:
            doc = json.loads(path.read_text())
        except (UnicodeDecodeError, json.JSONDecodeError):
            doc = None
        if isinstance(doc, dict) and doc.get("kind") == "potmap-transfer-run":
            return doc  # the journal of a resumable transfer (potmap transfer --tiles)
    return describe(load_model_file(path))


def simulate_to_file(out: str | Path, world: str = "town1", *, n_scans: int = 200,
                     n_beams: int | None = None, seed: int = 0, dynamic: int = 0
                     ) -> tuple[Path, ScanSequence]:
    """``potmap simulate``: a simulated drive, saved as a potmap scan file."""
    from .io import save_scans
    from .sim import simulate

    seq = simulate(world, n_scans=n_scans, n_beams=n_beams, seed=seed, dynamic=dynamic)
    return save_scans(out, seq), seq


def plot_world_file(scan_file: str | Path, out: str | Path) -> Path:
    """``potmap plot-world``: the world, route and scans of a simulated scan file."""
    from .io import load_scans
    from .sim import plot_world

    return plot_world(load_scans(scan_file), out)


def convert_dataset(data, out: str | Path, *, storage: str = "mcap") -> Path:
    """``potmap convert``: scans to a ROS bag (``.bag``, ``.mcap``, a ROS 2 folder) or a potmap
    scan file (``.npz``)."""
    from .io import save_rosbag, save_scans

    if not isinstance(data, ScanSequence):
        raise ValidationError(f"convert reads scan datasets (carmen, kitti, potmap scan files, "
                              f"bags), got {type(data).__name__}")
    if Path(out).suffix.lower() == ".npz":
        return save_scans(out, data)
    return save_rosbag(out, data, storage=storage)


def export_file(map_file: str | Path, out: str | Path, fmt: str = "pgm", *,
                resolution: float | None = None, area=None, mode: str = "trinary",
                std_threshold: float = 0.2) -> list[Path]:
    """``potmap export``: a model file or a tile-store folder, exported as ``fmt``."""
    from .errors import FileFormatError
    from .export import export_map
    from .mapping import TileStore
    from .mapping.tiles import MANIFEST

    if fmt == "foxglove":  # the missing extra is said before the map is read
        from .export.foxglove_mcap import import_foxglove

        import_foxglove("--format foxglove")
    map_file = Path(map_file)
    if map_file.is_dir() and not (map_file / MANIFEST).is_file():
        raise FileFormatError(f"{map_file}: a folder without {MANIFEST}, so not a tile store "
                              "(expected a model file or a tile-store folder)")
    model = TileStore(map_file) if map_file.is_dir() else load_model_file(map_file)
    return export_map(model, out, fmt, resolution=resolution, area=area, mode=mode,
                      std_threshold=std_threshold)


def run_experiment(name: str, out: str | Path = "results", *, tiny: bool = False):
    """``potmap experiment``: :func:`potmap.experiments.run_experiment`."""
    from .experiments import run_experiment as _run

    return _run(name, out, tiny=tiny)


def check_command_options(command: str, **options: Any) -> dict:
    """Check the options of ``potmap COMMAND`` before any data is read.

    Every command checks its options first, so that a typo fails at once with one message
    naming the option, its value and what is allowed, not after minutes of loading. Options
    left as None are not checked (their defaults are).

    Parameters
    ----------
    command : str
        ``"fit"``, ``"evaluate"``, ``"atoms build"``, ``"transfer"``, ``"export"``, ``"plot"``,
        ``"convert"``, ``"simulate"`` or ``"experiment"``.
    **options
        The command's options by their Python names (``model``, ``params``, ``format``,
        ``free_density``, ...).

    Returns
    -------
    dict
        ``params`` with the model's defaults filled in (``fit`` and ``evaluate`` of a BHM or
        OctoMap), else empty: what the run will use.

    Raises
    ------
    ValidationError
        The first bad option.

    Examples
    --------
    >>> check_command_options("fit", model="bhm", params={"hinge_spacing": 0.5})["lengthscale"]
    0.25
    >>> check_command_options("fit", model="bhm", params={"hinge_spacing": -1.0})
    Traceback (most recent call last):
    ...
    potmap.errors.ValidationError: hinge_spacing must be > 0, got -1.0
    """
    from ._validation import check_int, check_positive
    from .data.raster import check_area
    from .data.sampling import check_sampling
    from .io.formats import check_format

    o = {k: v for k, v in options.items() if v is not None}
    if "format" in o and command != "export":
        check_format(o["format"])
    used: dict = {}
    if command in ("fit", "evaluate"):
        model = o.get("model", "bhm")
        check_in("model", model, model_names(fittable=command == "fit"))
        check_sampling(o.get("free_density"), None, o.get("free_range"))
        spec = model_spec(model)
        params = check_model_params(model, o.get("params"))
        if spec.used_params is not None:
            used = spec.used_params(params)
        if spec.needs_atoms and o.get("atoms") is None:
            raise ValidationError(f"model {model!r} needs atoms: pass atoms= (or --atoms FILE)")
    elif command == "atoms build":
        from .transport.atoms import SOURCE_MODELS

        check_in("source_model", o.get("source_model", "abhm"), SOURCE_MODELS)
        check_int("n_atoms", o.get("n_atoms", 6), minimum=1)
    elif command == "transfer":
        from .mapping.distributed import check_scheduler

        if "scheduler" in o:
            check_scheduler(o["scheduler"])
        for name in ("workers", "batch_size"):
            if name in o:
                check_int(name, o[name], minimum=1)
        for name in ("tile_size", "fill_spacing", "connect_timeout"):
            if name in o:
                check_positive(name, o[name])
        from .transport.target import check_refine

        refine = check_refine(o.get("refine", "none"))
        if "fill_spacing" in o and refine != "batch":
            raise ValidationError(
                f"fill_spacing applies to the batch refinement: allowed with refine='batch' "
                f"(--refine batch), got refine={o.get('refine', 'none')!r}")
    elif command == "export":
        from .export import check_export_options

        check_export_options(o.get("format", "pgm"), resolution=o.get("resolution"),
                             area=o.get("area"), std_threshold=o.get("std_threshold"),
                             mode=o.get("mode", "trinary"))
    elif command == "plot":
        if "area" in o:
            check_area(o["area"])
        if "resolution" in o:
            check_positive("resolution", o["resolution"])
    elif command == "convert":
        from .io.rosbag import STORAGES

        check_in("storage", o.get("storage", "mcap"), STORAGES)
    elif command == "simulate":
        from .sim.presets import PRESETS

        check_in("world", o.get("world", "town1"), tuple(PRESETS))
        check_int("n_scans", o.get("n_scans", 200), minimum=1)
        check_int("dynamic", o.get("dynamic", 0), minimum=0)
        if "n_beams" in o:
            check_int("n_beams", o["n_beams"], minimum=1)
    elif command == "experiment":
        from .experiments import EXPERIMENTS

        check_in("experiment", o.get("name"), EXPERIMENTS)
    else:
        raise ValidationError(f"no options to check for command {command!r}")
    return used


__all__ += ["check_command_options", "load_dataset", "load_atoms", "load_model_file", "plot_model_file", "describe_file",
            "simulate_to_file", "plot_world_file", "convert_dataset", "export_file",
            "run_experiment", "check_live"]
