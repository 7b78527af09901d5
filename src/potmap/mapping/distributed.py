"""Parameter transport of large targets on Dask: scans in batches on workers, reduced in order.

Per-scan ranking and transport (:meth:`ParameterTransport.transfer_scan
<potmap.transport.ParameterTransport.transfer_scan>`) is independent of every other scan: a
scan's kernels depend only on the dictionary, the parameters and ``(random_state, scan
index)``. :func:`distributed_transfer` therefore cuts the target into batches of consecutive
scans, transports the batches on workers and reduces the results **in scan order** in the
client, so that the map is *equal* (bit for bit) to the serial :func:`potmap.transport.transfer`,
whatever the scheduler, the number of workers or the order in which batches finish.

Schedulers
----------
``"sync"``
    No Dask: the batches run one after another in this process (the reference; needs no extra).
``"local"``
    A :class:`distributed.LocalCluster` of ``n_workers`` *threads* in this process
    (``processes=False``): nothing is copied between processes and it starts in about a second;
    torch releases the GIL inside its kernels, so two workers use two cores for the Sinkhorn
    solves, but the Python and numpy parts of a scan serialise on the GIL.
``"processes"``
    A :class:`distributed.LocalCluster` of ``n_workers`` worker *processes* (each with a
    nanny that restarts it when it dies): true parallelism, a few seconds of start-up per
    worker (importing torch), scans and kernels pickled between processes.
``"tcp://HOST:PORT"``
    A running Dask scheduler (``dask scheduler`` + ``dask worker tcp://HOST:PORT``; every
    worker needs potmap installed). An address that does not answer raises
    :class:`~potmap.errors.PotmapError` after ``connect_timeout`` seconds.
a :class:`distributed.Client`
    Used as it is (and not closed).

The dictionary is sent to every worker once (``client.scatter(atoms, broadcast=True)``); each
worker thread builds its :class:`~potmap.transport.ParameterTransport` (atom bank, self-maps)
on its first batch and keeps it for the run. At most ``2 * n_workers`` batches (``window``)
are in flight or waiting to be reduced, so memory does not grow with the target.

Faults
------
A worker that dies loses nothing: Dask re-runs its batches elsewhere; a batch that fails
anyway (e.g. :class:`distributed.KilledWorker`) is resubmitted up to ``max_retries`` times
(counted in :attr:`DistributedResult.retries`). Errors of potmap itself (bad input) are not
retried.

Tile stores and resume
----------------------
With ``tiles`` (a :class:`~potmap.mapping.TileStore` or a folder), every reduced batch is
committed to the store as one transaction: the batch's *transported kernels* (each scan's raw
kernels, as :meth:`transfer_scan` returns them, plus ``extra["kernel"]``, their index within
the scan) and its scan ids. The store is thus a journal of the transport: a run that is
interrupted (Ctrl-C, ``max_batches``, a crash) leaves exactly the committed batches, and the
next run with the same store transports only the scans not yet done, so no scan is lost or
duplicated, and the final map equals that of an uninterrupted run. A ``transfer.json`` next
to the manifest records fingerprints of the target, the dictionary and the transport
parameters; resuming with different ones is refused.

The aggregated map (``"fuse"`` by default) is rebuilt from the journal in scan order
(:func:`aggregate_store`): in memory, or, for maps too large for memory, tile by tile into a
second store (``out=``). Predicting from the journal store itself gives the ``"concat"`` map
(overlapping scans' logits add up; see :mod:`potmap.transport.aggregate`).

Examples
--------
>>> from potmap.sim import simulate                                             # doctest: +SKIP
>>> res = distributed_transfer(simulate("town2", n_scans=500), atoms,
...                            scheduler="local", n_workers=2, tiles="town2-tiles")  # doctest: +SKIP
>>> res.n_done, res.scans_per_s, res.kernel_map                                  # doctest: +SKIP
"""

from __future__ import annotations

import logging
import math
import re
import time as _time
import uuid
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .._threads import torch_threads as scoped_torch_threads
from .._validation import check_int, check_positive
from ..data.scan import Scan
from ..errors import ValidationError
from ..models.kernel_map import KernelMap
from ._dask import _CACHE as _CACHE  # re-exported: tests check the worker cache here
from ._dask import (
    _Dask,
    _forget,
    _run_batch,
    _run_dask,
)
from .journal import (
    RUN_FILE,
    _concat_scans,
    _open_store,
    aggregate_store,
    check_resume,
)
from .tiles import TileStore

__all__ = ["distributed_transfer", "aggregate_store", "DistributedResult", "SCHEDULERS",
           "RUN_FILE", "check_scheduler"]

log = logging.getLogger(__name__)

#: the scheduler names; a ``"tcp://HOST:PORT"`` address or a ``distributed.Client`` also work
SCHEDULERS = ("sync", "local", "processes")
_ADDRESS_RE = re.compile(r"^(tcp|tls)://([A-Za-z0-9._-]+|\[[0-9A-Fa-f:.]+\]):(\d{1,5})$")


@dataclass
class DistributedResult:
    """What :func:`distributed_transfer` did.

    Attributes
    ----------
    kernel_map : KernelMap or None
        The aggregated map of every scan done so far (equal to the serial
        :func:`potmap.transport.transfer`; RePOT-refined when ``refine`` and the run is
        complete). None when a tile store was given with ``aggregate=False``.
    tiles : TileStore or None
        The journal store, when one was given.
    n_scans : int
        Scans in the target.
    n_done : int
        Scans transported by this call.
    n_skipped : int
        Scans already in the tile store when the call started (resume).
    n_batches : int
        Batches reduced by this call.
    scan_ids : (n_done,) int array
        The scans transported by this call, ascending.
    ms_per_scan : (n_done,) float array
        Ranking + transport time of each of them on its worker (same order as ``scan_ids``).
    retries : int
        Batches resubmitted after a failure (a lost worker).
    wall_s : float
        Wall-clock time of the transport (cluster start-up excluded).
    scheduler : str
    n_workers : int
        Workers that were available (1 for ``"sync"``).
    complete : bool
        Every scan of the target is done (False after ``max_batches``).
    refined : bool
        ``kernel_map`` was refined by RePOT.
    stats : dict
        ``hq_unconverged`` and ``rank_unconverged``: Sinkhorn solves of this call that did not
        reach their tolerance (a :class:`~potmap.errors.ConvergenceWarning` names the fix).
    """

    kernel_map: KernelMap | None
    tiles: TileStore | None
    n_scans: int
    n_done: int
    n_skipped: int
    n_batches: int
    scan_ids: np.ndarray
    ms_per_scan: np.ndarray
    retries: int
    wall_s: float
    scheduler: str
    n_workers: int
    complete: bool
    refined: bool = False
    stats: dict[str, Any] = field(default_factory=dict)

    @property
    def scans_per_s(self) -> float:
        """Scans transported by this call per second of wall-clock time."""
        return self.n_done / self.wall_s if self.wall_s > 0 else math.nan


# ---------------------------------------------------------------------- checks
def check_scheduler(scheduler) -> str | Any:
    """``scheduler`` if it is one of :data:`SCHEDULERS`, a ``tcp://HOST:PORT`` address or a
    ``distributed.Client``; else a ``ValidationError`` saying what is allowed.

    Examples
    --------
    >>> check_scheduler("tcp://10.0.0.5:8786")
    'tcp://10.0.0.5:8786'
    """
    if isinstance(scheduler, str):
        if scheduler in SCHEDULERS:
            return scheduler
        m = _ADDRESS_RE.match(scheduler)
        if m and 0 < int(m.group(3)) < 65536:
            return scheduler
    elif all(hasattr(scheduler, a) for a in ("submit", "scatter", "run", "gather")):
        return scheduler  # a distributed.Client
    raise ValidationError(
        f"scheduler must be one of {SCHEDULERS}, a Dask scheduler address 'tcp://HOST:PORT' "
        f"(port 1-65535) or a distributed.Client; got {scheduler!r}")


_check_scheduler = check_scheduler


def _refine_mode(refine, n_skipped: int) -> str:
    """``"none"``, ``"online"`` or ``"batch"`` (see ``distributed_transfer``'s ``refine``):
    a resumed run, whose earlier scans are not reduced again, refines in batch."""
    from ..transport.target import check_refine

    mode = check_refine(refine)
    if mode == "online" and n_skipped:
        log.warning("refine: %d scans were transferred by an earlier run and are not reduced "
                    "again, so online RePOT cannot see them; refining the whole map in batch",
                    n_skipped)
        return "batch"
    return mode


def distributed_transfer(target, atoms, *, scheduler="local", n_workers: int = 2,
                         threads_per_worker: int = 1, tiles: TileStore | str | Path | None = None,
                         tile_size: float | None = None, batch_size: int = 8,
                         refine: str | bool = "none", points=None,
                         repot_params: dict | None = None, random_state=0,
                         aggregate: bool = True, max_batches: int | None = None,
                         max_retries: int = 3, connect_timeout: float = 10.0,
                         n_threads: int | None = 1,
                         progress: Callable[[int, int], None] | None = None,
                         on_scan: Callable[[int, Scan, KernelMap], None] | None = None,
                         **params) -> DistributedResult:
    """POT (or RePOT) of a target with per-scan transport on Dask workers.

    The map equals that of :func:`potmap.transport.transfer` with the same arguments: both
    run :class:`potmap.transport.target.TargetTransfer` (see the module docstring for the
    schedulers, faults and resume).

    Parameters
    ----------
    target : ScanSequence (or a list of Scan)
    atoms : AtomDictionary
    scheduler : {"sync", "local", "processes"}, "tcp://HOST:PORT" or distributed.Client
    n_workers : int, default 2
        Workers of a ``"local"`` / ``"processes"`` cluster (ignored otherwise).
    threads_per_worker : int, default 1
        Threads per worker of those clusters.
    tiles : TileStore or folder, optional
        Journal store: each reduced batch is committed to it; scans already in it are skipped.
    tile_size : float, optional
        Tile edge of a new store (default :data:`~potmap.mapping.tiles.DEFAULT_TILE_SIZE`).
    batch_size : int, default 8
        Consecutive scans per task.
    refine : {"none", "online", "batch"} (or True, ``"online"``; False, ``"none"``)
        RePOT (only when the run completes), as :mod:`potmap.transport.target` describes:
        ``"online"``, online RePOT (:class:`~potmap.transport.repot_online.OnlineRePOT`,
        ``repot_params`` its parameters) transported with RePOT's own transport settings and
        fed every reduced scan's kernels and points in scan order; a resumed run (whose
        earlier scans are not reduced again) falls back to the batch refinement, with a
        logged warning. ``"batch"``: the batch RePOT of the whole map (``repot_params`` of
        :class:`~potmap.models.repot.RePOT`).
    points, repot_params
        See ``refine``.
    random_state : int, Generator or None, default 0
        Resolved to one integer seed that every worker uses (scan ``i`` draws from the seed
        and the scan; RePOT's points of scan ``i`` from ``(seed, 31, i)``).
    aggregate : bool, default True
        With ``tiles``: also rebuild the aggregated map in memory at the end
        (:func:`aggregate_store`). False for maps too large for memory.
    max_batches : int, optional
        Reduce at most this many batches in this call, then stop (the rest is left for a
        resumed run with the same ``tiles``).
    max_retries : int, default 3
        Resubmissions of a batch that failed for other reasons than a potmap error.
    connect_timeout : float, default 10
        Seconds to wait for a ``tcp://`` scheduler to answer and for a first worker.
    n_threads : int or None, default 1
        torch intra-op threads per worker (``torch_threads=`` of earlier releases), set with
        ``torch.set_num_threads`` on the workers
        (for ``"sync"`` and ``"local"`` in this process, and restored afterwards). One thread
        per worker is the fastest at these problem sizes, and much faster on a loaded machine
        (OpenMP threads of one solve wait for each other). None leaves them as they are.
        The results do not depend on it.
    progress : callable, optional
        ``progress(done, total)`` after each reduced batch (``done`` counts resumed scans).
    on_scan : callable, optional
        ``on_scan(index, scan, kernels)`` for every scan reduced by this call, in scan order,
        with its transported kernels (e.g. :class:`potmap.rerun_log.RerunLog`).
    **params
        Keyword parameters of :class:`~potmap.transport.ParameterTransport` (``config``, a
        step's config by its name, ``ranking=RankingConfig(...)``; ``RankingConfig(
        warm_start=True)``, a ``RankingConfig(rank_reuse=...)`` and keyframes by sector are
        refused: they make a scan's kernels depend on the scans before it; keyframes by scan
        are decided in the client, in scan order, before any batch runs).

    Returns
    -------
    DistributedResult

    Raises
    ------
    ValidationError
        A bad scheduler, parameter or target; a resumed store of another transfer.
    PotmapError
        The ``tcp://`` scheduler does not answer; the distributed extra is missing; a batch
        failed ``max_retries + 1`` times; the tile store cannot be written (it is then left as
        it was after the last committed batch).

    Examples
    --------
    >>> res = distributed_transfer(target, atoms, scheduler="processes", n_workers=2)  # doctest: +SKIP
    >>> res.kernel_map, res.scans_per_s                                                 # doctest: +SKIP
    """
    from ..transport.target import TargetTransfer, check_seed

    sched = _check_scheduler(scheduler)
    n_workers = check_int("n_workers", n_workers, minimum=1)
    threads_per_worker = check_int("threads_per_worker", threads_per_worker, minimum=1)
    batch_size = check_int("batch_size", batch_size, minimum=1)
    max_retries = check_int("max_retries", max_retries, minimum=0)
    if max_batches is not None:
        max_batches = check_int("max_batches", max_batches, minimum=1)
    connect_timeout = check_positive("connect_timeout", connect_timeout)
    if "torch_threads" in params:
        warnings.warn("distributed_transfer(torch_threads=) is deprecated and will be removed "
                      "in the next release; use n_threads=", DeprecationWarning, stacklevel=2)
        n_threads = params.pop("torch_threads")
    if n_threads is not None:
        n_threads = check_int("n_threads", n_threads, minimum=1)
    seed = check_seed(random_state)
    store = None if tiles is None else _open_store(tiles, tile_size)
    done0 = set() if store is None else {s for s in store.done_scans() if isinstance(s, int)}
    # the run: validates every setting before any cluster starts; the client's transport
    # aggregates in scan order (the same delta, precision and window as a serial run)
    n_done0 = len(done0 & set(range(len(target)))) if hasattr(target, "__len__") else 0
    run = TargetTransfer(atoms, refine=_refine_mode(refine, n_done0),
                         repot_params=repot_params, points=points, random_state=seed,
                         params=params)
    mode = run.refine
    target = run.check(target)
    ref = run.transport
    if store is not None:
        check_resume(store, target, atoms, seed, run.settings)
    go = run.plan(target)
    pending = [i for i in range(len(target)) if i not in done0]
    n_skipped = len(target) - len(pending)
    if n_skipped:
        log.info("resuming: %d of %d scans already in %s", n_skipped, len(target), store.path)
    batches = run.batches(pending, batch_size)
    n_run = len(batches) if max_batches is None else min(len(batches), max_batches)
    spec = {"token": uuid.uuid4().hex, "seed": seed, "params": dict(run.settings)}
    ids: list[int] = []
    ms: list[float] = []
    stats = {"hq_unconverged": 0, "rank_unconverged": 0}
    state = {"done": n_skipped}

    def items_of(b: int) -> list:
        return [(i, target[i], bool(go[i])) for i in batches[b]]

    def commit(res: dict) -> None:
        scans = res["scans"]
        if store is not None:
            store.add(_concat_scans([km for _, km, _ in scans]), scan_ids=[i for i, _, _ in scans])
        run.reduce_batch(target, res, aggregate=store is None, on_scan=on_scan)
        ids.extend(i for i, _, _ in scans)
        ms.extend(t for _, _, t in scans)
        stats["hq_unconverged"] += res["hq_unconverged"]
        stats["rank_unconverged"] += res["rank_unconverged"]
        state["done"] += len(scans)
        if progress is not None:
            progress(state["done"], len(target))

    retries = 0
    workers = 1
    t0 = _time.perf_counter()
    if sched == "sync":
        try:
            with scoped_torch_threads(n_threads):
                for b in range(n_run):
                    commit(_run_batch(atoms, spec, b, items_of(b)))
        finally:
            _forget(spec["token"])
        wall = _time.perf_counter() - t0
    else:
        dask = _Dask(sched, n_workers, threads_per_worker, connect_timeout, n_threads)
        try:
            workers = dask.n_workers
            retries, wall = _run_dask(dask.client, atoms, spec, items_of, batches, n_run,
                                      max_retries, max(2, 2 * workers), commit)
        finally:
            dask.close(spec["token"])
    # warnings like a serial run's (the worker transports counted the unconverged solves)
    ref.warn_unconverged(stats)
    complete = n_run == len(batches)
    if store is None:
        km = ref.kernel_map_
    elif aggregate:
        km = aggregate_store(store, **ref.aggregator_.settings())
    else:
        km = None
    refined = False
    if mode != "none" and km is not None:
        if complete:
            km, refined = run.finish(target, km), True
        else:
            log.warning("refine: the run stopped after %d of %d batches, so the map is "
                        "not refined; resume it to refine", n_run, len(batches))
    order = np.argsort(ids, kind="stable")
    return DistributedResult(
        kernel_map=km, tiles=store, n_scans=len(target), n_done=len(ids), n_skipped=n_skipped,
        n_batches=n_run, scan_ids=np.asarray(ids, dtype=np.int64)[order],
        ms_per_scan=np.asarray(ms, dtype=np.float64)[order], retries=retries, wall_s=wall,
        scheduler=sched if isinstance(sched, str) else "client", n_workers=workers,
        complete=complete, refined=refined, stats=stats)
