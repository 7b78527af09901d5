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

import hashlib
import json
import logging
import math
import re
import threading
import time as _time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .._validation import check_int, check_positive
from ..data.scan import Scan, ScanSequence
from ..errors import PotmapError, ValidationError
from ..io.atomic import atomic_write
from ..models.kernel_map import KernelMap
from .tiles import TileStore

__all__ = ["distributed_transfer", "aggregate_store", "DistributedResult", "SCHEDULERS",
           "RUN_FILE"]

log = logging.getLogger(__name__)

#: the scheduler names; a ``"tcp://HOST:PORT"`` address or a ``distributed.Client`` also work
SCHEDULERS = ("sync", "local", "processes")
#: the file, next to a tile store's manifest, that records what the store is a transfer of
RUN_FILE = "transfer.json"
_RUN_KIND = "potmap-transfer-run"
_RUN_VERSION = 1
_ADDRESS_RE = re.compile(r"^(tcp|tls)://([A-Za-z0-9._-]+|\[[0-9A-Fa-f:.]+\]):(\d{1,5})$")
# parameters that only change how kernels are reduced, not the transported kernels themselves
_REDUCE_PARAMS = ("aggregation", "delta", "precision", "window")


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


# ---------------------------------------------------------------------- worker side
_CACHE: dict[tuple[str, int], Any] = {}
_CACHE_LOCK = threading.Lock()


def _run_batch(atoms, spec: dict, batch_id: int, items: list[tuple[int, Scan]]) -> dict:
    """Transport one batch of ``(scan index, scan)`` on a worker (or in the client for
    ``"sync"``). One :class:`ParameterTransport` per (run, thread), built on first use."""
    from ..transport.transfer import ParameterTransport

    key = (spec["token"], threading.get_ident())
    with _CACHE_LOCK:
        pt = _CACHE.get(key)
    if pt is None:
        pt = ParameterTransport(atoms, random_state=spec["seed"], **spec["params"]).prepare()
        with _CACHE_LOCK:
            _CACHE[key] = pt
    hq0, rank0 = pt._n_hq_unconverged, pt._n_rank_unconverged
    out = []
    for i, scan in items:
        t0 = _time.perf_counter()
        km = pt.transfer_scan(scan, i)
        out.append((int(i), km, (_time.perf_counter() - t0) * 1e3))
    return {"batch": batch_id, "scans": out, "hq_unconverged": pt._n_hq_unconverged - hq0,
            "rank_unconverged": pt._n_rank_unconverged - rank0}


def _forget(token: str) -> int:
    """Drop this run's cached transports (run on every worker at the end)."""
    with _CACHE_LOCK:
        keys = [k for k in _CACHE if k[0] == token]
        for k in keys:
            del _CACHE[k]
    return len(keys)


def _set_torch_threads(n: int) -> int:
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(n)
    return old


# ---------------------------------------------------------------------- checks
def _check_scheduler(scheduler) -> str | Any:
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


def _import_distributed():
    try:
        import distributed
    except ImportError as exc:
        raise PotmapError(
            "a Dask scheduler needs the optional dependency dask[distributed], which is not "
            f"installed ({exc}); install it with: pip install 'potmap[distributed]' "
            "(or use scheduler='sync', which runs without Dask)") from None
    return distributed


def _check_seed(random_state) -> int:
    """Workers must all draw the same per-scan streams: resolve the seed to one integer."""
    if isinstance(random_state, (bool, np.bool_)):
        raise ValidationError(f"random_state must be an int, a Generator or None, got {random_state!r}")
    if isinstance(random_state, (int, np.integer)):
        if random_state < 0:
            raise ValidationError(f"random_state must be >= 0, got {random_state!r}")
        return int(random_state)
    if random_state is None or isinstance(random_state, np.random.Generator):
        return int(np.random.default_rng(random_state).integers(2**63))
    raise ValidationError(f"random_state must be an int, a Generator or None, got {random_state!r}")


def _fingerprint_target(target: ScanSequence) -> str:
    h = hashlib.sha256()
    h.update(str(len(target)).encode())
    for s in target:
        for a in (s.pose, s.angles, s.ranges, np.array([s.max_range, s.time], dtype=np.float64)):
            h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    return h.hexdigest()


def _fingerprint_atoms(atoms) -> str:
    h = hashlib.sha256()
    h.update(str(len(atoms)).encode())
    for a in atoms:
        for name in ("hits", "free", "hinges", "gammas", "weight_mean", "weight_var", "center"):
            h.update(np.ascontiguousarray(getattr(a, name), dtype=np.float64).tobytes())
        h.update(np.array([a.heading, a.length_scale, a.radius], dtype=np.float64).tobytes())
    h.update(json.dumps(atoms.params, sort_keys=True, default=repr).encode())
    return h.hexdigest()


def _run_record(target, atoms, seed: int, params: dict) -> dict:
    kept = {k: repr(v) for k, v in sorted(params.items()) if k not in _REDUCE_PARAMS}
    return {"kind": _RUN_KIND, "version": _RUN_VERSION, "n_scans": len(target),
            "target_sha256": _fingerprint_target(target), "atoms_sha256": _fingerprint_atoms(atoms),
            "random_state": seed, "params": kept}


def _check_run_record(store: TileStore, record: dict) -> None:
    """Write the run record into a new store, or check that a resumed store matches it."""
    path = store.path / RUN_FILE
    if path.exists():
        try:
            have = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise PotmapError(f"{path}: corrupt or unreadable transfer record ({exc})") from None
        if not isinstance(have, dict) or have.get("kind") != _RUN_KIND:
            raise PotmapError(f"{path}: not a potmap transfer record")
        if have.get("version") != _RUN_VERSION:
            raise PotmapError(f"{path}: transfer record version {have.get('version')!r} is not "
                              f"supported (this potmap reads [{_RUN_VERSION}])")
        for key, what in (("n_scans", "number of target scans"), ("target_sha256", "target"),
                          ("atoms_sha256", "atom dictionary"), ("random_state", "random_state"),
                          ("params", "transport parameters")):
            if have.get(key) != record[key]:
                raise ValidationError(
                    f"tiles={str(store.path)!r} holds a transfer with another {what} "
                    f"({key}: {have.get(key)!r}, this run: {record[key]!r}); allowed: resume "
                    "with the same target, dictionary, random_state and parameters, or give a "
                    "new folder")
        return
    if store.done_scans():
        raise ValidationError(
            f"tiles={str(store.path)!r} is a tile store with scans done but no {RUN_FILE}: it "
            "was not written by distributed_transfer; allowed: a new or empty folder, or a "
            "store of an interrupted distributed_transfer")
    text = json.dumps(record, indent=1)
    try:
        atomic_write(path, lambda tmp: tmp.write_text(text + "\n"))
    except OSError as exc:
        raise PotmapError(f"cannot write the tile store {store.path} ({path}: "
                          f"{exc.strerror or exc}); the store is unchanged") from exc


def _open_store(tiles, tile_size) -> TileStore:
    if isinstance(tiles, TileStore):
        if tile_size is not None and check_positive("tile_size", tile_size) != tiles.tile_size:
            raise ValidationError(f"tile_size={tile_size!r} does not match the given TileStore "
                                  f"(allowed: {tiles.tile_size!r} or None)")
        return tiles
    if isinstance(tiles, (str, Path)):
        return TileStore(tiles, tile_size=tile_size)
    raise ValidationError(f"tiles must be None, a TileStore or a folder path, got {tiles!r}")


# ---------------------------------------------------------------------- reduction
def _concat_scans(kms: list[KernelMap]) -> KernelMap:
    """One scan batch as one kernel map, with ``extra["kernel"]``: index within its scan."""
    kms = [km for km in kms if len(km)]
    if not kms:
        z = np.zeros(0)
        return KernelMap(np.zeros((0, 2)), z, z, z, extra={
            k: z for k in ("time", "scan", "sector", "atom", "rotation", "kernel")})
    keys = list(kms[0].extra)
    extra = {k: np.concatenate([km.extra[k] for km in kms]) for k in keys}
    extra["kernel"] = np.concatenate([np.arange(len(km), dtype=np.int64) for km in kms])
    return KernelMap(np.vstack([km.hinges for km in kms]),
                     np.concatenate([km.gammas for km in kms]),
                     np.concatenate([km.weight_mean for km in kms]),
                     np.concatenate([km.weight_var for km in kms]), extra=extra)


def _journal_order(km: KernelMap, what: str) -> KernelMap:
    if "scan" not in km.extra or "kernel" not in km.extra:
        raise ValidationError(
            f"{what} has no per-kernel extra['scan'] and extra['kernel']: it is not a transfer "
            "journal written by distributed_transfer")
    order = np.lexsort((km.extra["kernel"], km.extra["scan"]))
    return km.select(order)


def _feed(agg, km: KernelMap, scan_ids: list[int]) -> None:
    """Add a journal's kernels (sorted by scan, kernel) scan by scan to ``agg``."""
    scans = np.asarray(km.extra["scan"]).astype(np.int64)
    times = np.asarray(km.extra["time"], dtype=np.float64)
    lo = np.searchsorted(scans, scan_ids, side="left")
    hi = np.searchsorted(scans, scan_ids, side="right")
    for s, a, b in zip(scan_ids, lo.tolist(), hi.tolist(), strict=True):
        sub = km.select(np.arange(a, b))
        agg.add(sub, scan=s, time=float(times[a]) if b > a else math.nan)


def aggregate_store(store: TileStore | str | Path, *, aggregation: str = "fuse",
                    delta: float = 0.5, precision: str = "average", window: int | None = None,
                    out: TileStore | str | Path | None = None) -> KernelMap | TileStore:
    """Rebuild the aggregated map from a transfer journal store, in scan order.

    Parameters
    ----------
    store : TileStore or folder
        Written by :func:`distributed_transfer` (per-kernel ``extra["scan"]`` and
        ``extra["kernel"]``).
    aggregation, delta, precision, window
        As for :class:`~potmap.transport.aggregate.KernelAggregator` (``delta``: the fusion
        cell; :func:`distributed_transfer` passes the one its transport used).
    out : TileStore or folder, optional
        Write the fused map tile by tile into this (new, empty) store instead of returning it,
        reading one journal tile at a time: memory is bounded by the largest tile (the
        aggregator's ``extra["scan"]`` is stored as ``extra["last_scan"]``, since a store
        takes ``extra["scan"]`` for its resume bookkeeping; the store's done scans are the
        journal's). Needs
        ``aggregation="fuse"``, no window, and a journal ``tile_size`` that is a whole multiple
        of ``delta`` (so no fusion cell straddles two tiles).

    Returns
    -------
    KernelMap
        Equal to the aggregator's map of a serial run (same kernels, same order), or the
        ``out`` store.

    Examples
    --------
    >>> km = aggregate_store("town2-tiles", delta=0.5)                        # doctest: +SKIP
    >>> aggregate_store("town2-tiles", delta=0.5, out="town2-fused")          # doctest: +SKIP
    """
    from ..transport.aggregate import KernelAggregator

    st = store if isinstance(store, TileStore) else TileStore(store)
    done = sorted(int(s) for s in st.done_scans())
    if out is None:
        agg = KernelAggregator(aggregation, delta=delta, precision=precision, window=window)
        _feed(agg, _journal_order(st.to_kernel_map(), f"the tile store {st.path}"), done)
        return agg.kernel_map()
    if aggregation != "fuse" or window is not None:
        raise ValidationError(
            f"aggregate_store(out=...) fuses tile by tile: needs aggregation='fuse' and "
            f"window=None, got aggregation={aggregation!r}, window={window!r}")
    delta = check_positive("delta", delta)
    ratio = st.tile_size / delta
    if abs(ratio - round(ratio)) > 1e-9 * ratio:
        raise ValidationError(
            f"aggregate_store(out=...) needs the journal tile_size ({st.tile_size!r}) to be a "
            f"whole multiple of delta ({delta!r}), so that fusion cells do not straddle tiles; "
            "allowed: such a delta, or out=None (in memory)")
    dst = out if isinstance(out, TileStore) else TileStore(out, tile_size=st.tile_size)
    if dst.n_kernels or dst.done_scans():
        raise ValidationError(f"out={str(dst.path)!r} is not empty; allowed: a new or empty "
                              "tile store")
    for info in st.tiles():
        part = _journal_order(st._load_tile(info), f"tile {info.file} of {st.path}")
        agg = KernelAggregator("fuse", delta=delta, precision=precision)
        ids = np.unique(np.asarray(part.extra["scan"]).astype(np.int64)).tolist()
        _feed(agg, part, ids)
        fused = agg.kernel_map()
        # a store reads extra["scan"] as resume bookkeeping: keep the fused one as last_scan
        fused.extra["last_scan"] = fused.extra.pop("scan")
        dst.add(fused)
    st.clear_cache()
    z = np.zeros(0)
    dst.add(KernelMap(np.zeros((0, 2)), z, z, z), scan_ids=done)
    return dst


# ---------------------------------------------------------------------- the driver
class _Dask:
    """The client side of one run: connect or start a cluster, submit, clean up."""

    def __init__(self, scheduler, n_workers: int, threads_per_worker: int,
                 connect_timeout: float, torch_threads: int | None) -> None:
        self.scheduler = scheduler
        self.cluster = None
        self.client = None
        self.own_client = True
        self._torch_restore: int | None = None
        distributed = _import_distributed()
        try:
            self._connect(distributed, scheduler, n_workers, threads_per_worker,
                          connect_timeout, torch_threads)
        except BaseException:
            self.close()
            raise

    def _connect(self, distributed, scheduler, n_workers, threads_per_worker, connect_timeout,
                 torch_threads) -> None:
        if not isinstance(scheduler, str):
            self.client = scheduler
            self.own_client = False
        elif scheduler in ("local", "processes"):
            self.cluster = distributed.LocalCluster(
                n_workers=n_workers, threads_per_worker=threads_per_worker,
                processes=scheduler == "processes",
                host="127.0.0.1" if scheduler == "processes" else None,  # threads: inproc://
                dashboard_address=None,  # no dashboard; its HTTP server on a free port:
                scheduler_kwargs={"dashboard_address": ":0"},
                silence_logs=logging.ERROR)
            self.client = distributed.Client(self.cluster, timeout=connect_timeout)
        else:
            try:
                self.client = distributed.Client(scheduler, timeout=connect_timeout)
            except (OSError, TimeoutError) as exc:
                raise PotmapError(
                    f"cannot connect to the Dask scheduler at scheduler={scheduler!r} within "
                    f"connect_timeout={connect_timeout:g} s ({exc}); start one with "
                    "'dask scheduler' and 'dask worker ADDRESS', or use scheduler='local'"
                ) from None
        try:
            self.client.wait_for_workers(1, timeout=connect_timeout)
        except (OSError, TimeoutError) as exc:
            raise PotmapError(
                f"the Dask scheduler {self.address} has no workers after connect_timeout="
                f"{connect_timeout:g} s ({exc}); start workers with 'dask worker "
                f"{self.address}'") from None
        if torch_threads is not None:
            if scheduler == "local":
                self._torch_restore = _set_torch_threads(torch_threads)  # shared process
            else:
                self.client.run(_set_torch_threads, torch_threads)

    @property
    def address(self) -> str:
        try:
            return str(self.client.scheduler.address)
        except AttributeError:
            return repr(self.scheduler)

    @property
    def n_workers(self) -> int:
        return max(1, len(self.client.scheduler_info(n_workers=-1)["workers"]))

    def close(self, token: str | None = None) -> None:
        if self.client is not None and token is not None:
            try:
                self.client.run(_forget, token)
            except Exception as exc:  # noqa: BLE001 - best effort cleanup
                log.debug("could not clear the worker caches: %s", exc)
        if self._torch_restore is not None:
            _set_torch_threads(self._torch_restore)
            self._torch_restore = None
        quiet = logging.getLogger("distributed")
        level = quiet.level
        if self.cluster is not None:  # Dask logs every closing comm at INFO; keep that quiet
            quiet.setLevel(logging.ERROR)
        try:
            if self.own_client and self.client is not None:
                self.client.close()
            if self.cluster is not None:
                self.cluster.close()
        finally:
            quiet.setLevel(level)
            self.client = self.cluster = None


def _check_target(target) -> ScanSequence:
    from ..transport.transfer import _check_target as check

    return check(target)


def distributed_transfer(target, atoms, *, scheduler="local", n_workers: int = 2,
                         threads_per_worker: int = 1, tiles: TileStore | str | Path | None = None,
                         tile_size: float | None = None, batch_size: int = 8,
                         refine: bool = False, points=None, repot_params: dict | None = None,
                         random_state=0, aggregate: bool = True, max_batches: int | None = None,
                         max_retries: int = 3, connect_timeout: float = 10.0,
                         torch_threads: int | None = 1,
                         progress: Callable[[int, int], None] | None = None,
                         on_scan: Callable[[int, Scan, KernelMap], None] | None = None,
                         **params) -> DistributedResult:
    """POT (or RePOT) of a target with per-scan transport on Dask workers.

    The map equals that of :func:`potmap.transport.transfer` with the same arguments (see
    the module docstring for the schedulers, faults and resume).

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
    refine, points, repot_params
        RePOT, as in :func:`potmap.transport.transfer` (only when the run completes).
    random_state : int, Generator or None, default 0
        Resolved to one integer seed that every worker uses (scan ``i`` draws from
        ``(seed, i)``).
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
    torch_threads : int or None, default 1
        torch intra-op threads per worker, set with ``torch.set_num_threads`` on the workers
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
        Keyword parameters of :class:`~potmap.transport.ParameterTransport`
        (``warm_start=True`` is refused: it makes a scan depend on the previous one).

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
    from ..transport.transfer import ParameterTransport

    sched = _check_scheduler(scheduler)
    n_workers = check_int("n_workers", n_workers, minimum=1)
    threads_per_worker = check_int("threads_per_worker", threads_per_worker, minimum=1)
    batch_size = check_int("batch_size", batch_size, minimum=1)
    max_retries = check_int("max_retries", max_retries, minimum=0)
    if max_batches is not None:
        max_batches = check_int("max_batches", max_batches, minimum=1)
    connect_timeout = check_positive("connect_timeout", connect_timeout)
    if torch_threads is not None:
        torch_threads = check_int("torch_threads", torch_threads, minimum=1)
    if params.get("warm_start"):
        raise ValidationError(
            "warm_start=True makes each scan start from the previous scan's potentials, so a "
            "scan's result depends on the order scans run in; allowed with distributed_transfer: "
            "warm_start=False")
    target = _check_target(target)
    for i, s in enumerate(target):
        if not isinstance(s, Scan):
            raise ValidationError(f"target scans must be Scan objects, got {type(s).__name__} "
                                  f"at index {i}")
    seed = _check_seed(random_state)
    # the client's transport: validates every parameter before any cluster starts, and holds
    # the aggregator (same delta, precision and window as a serial run)
    ref = ParameterTransport(atoms, random_state=seed, **params)
    ref._setup()
    store = None if tiles is None else _open_store(tiles, tile_size)
    if store is not None:
        _check_run_record(store, _run_record(target, atoms, seed, params))
    done0 = set() if store is None else {s for s in store.done_scans() if isinstance(s, int)}
    pending = [i for i in range(len(target)) if i not in done0]
    n_skipped = len(target) - len(pending)
    if n_skipped:
        log.info("resuming: %d of %d scans already in %s", n_skipped, len(target), store.path)
    batches = [pending[a:a + batch_size] for a in range(0, len(pending), batch_size)]
    n_run = len(batches) if max_batches is None else min(len(batches), max_batches)
    spec = {"token": uuid.uuid4().hex, "seed": seed, "params": dict(params)}
    ids: list[int] = []
    ms: list[float] = []
    stats = {"hq_unconverged": 0, "rank_unconverged": 0}
    state = {"done": n_skipped}

    def commit(res: dict) -> None:
        scans = res["scans"]
        if store is not None:
            store.add(_concat_scans([km for _, km, _ in scans]), scan_ids=[i for i, _, _ in scans])
        for i, km, t in scans:
            if store is None:
                ref._agg.add(km, scan=i, time=target[i].time)
            if on_scan is not None:
                on_scan(i, target[i], km)
            ids.append(i)
            ms.append(t)
        stats["hq_unconverged"] += res["hq_unconverged"]
        stats["rank_unconverged"] += res["rank_unconverged"]
        state["done"] += len(scans)
        if progress is not None:
            progress(state["done"], len(target))

    retries = 0
    workers = 1
    t0 = _time.perf_counter()
    if sched == "sync":
        old_threads = None if torch_threads is None else _set_torch_threads(torch_threads)
        try:
            for b in range(n_run):
                commit(_run_batch(atoms, spec, b, [(i, target[i]) for i in batches[b]]))
        finally:
            _forget(spec["token"])
            if old_threads is not None:
                _set_torch_threads(old_threads)
        wall = _time.perf_counter() - t0
    else:
        dask = _Dask(sched, n_workers, threads_per_worker, connect_timeout, torch_threads)
        try:
            workers = dask.n_workers
            retries, wall = _run_dask(dask.client, atoms, spec, target, batches, n_run,
                                      max_retries, max(2, 2 * workers), commit)
        finally:
            dask.close(spec["token"])
    # warnings like a serial run's (the worker transports counted the unconverged solves)
    ref._n_hq_unconverged = stats["hq_unconverged"]
    ref._n_rank_unconverged = stats["rank_unconverged"]
    ref._warn()
    complete = n_run == len(batches)
    if store is None:
        km = ref.kernel_map_
    elif aggregate:
        km = aggregate_store(store, aggregation=ref.aggregation, delta=ref._agg.delta,
                             precision=ref.precision, window=ref.window)
    else:
        km = None
    refined = False
    if refine and km is not None:
        if complete:
            from ..data.sampling import scans_to_points
            from ..transport.repot import RePOT

            if points is None:
                points = scans_to_points(target, free_density=ref._p["free_density"],
                                         random_state=np.random.default_rng([seed, 31]))
            km = RePOT(km, **(repot_params or {})).fit(points).kernel_map_
            refined = True
        else:
            log.warning("refine=True: the run stopped after %d of %d batches, so the map is "
                        "not refined; resume it to refine", n_run, len(batches))
    order = np.argsort(ids, kind="stable")
    return DistributedResult(
        kernel_map=km, tiles=store, n_scans=len(target), n_done=len(ids), n_skipped=n_skipped,
        n_batches=n_run, scan_ids=np.asarray(ids, dtype=np.int64)[order],
        ms_per_scan=np.asarray(ms, dtype=np.float64)[order], retries=retries, wall_s=wall,
        scheduler=sched if isinstance(sched, str) else "client", n_workers=workers,
        complete=complete, refined=refined, stats=stats)


def _run_dask(client, atoms, spec, target, batches, n_run, max_retries, window, commit
              ) -> tuple[int, float]:
    """Submit batches (at most ``window`` in flight or waiting), reduce them in order."""
    from distributed import as_completed

    atoms_f = client.scatter(atoms, broadcast=True, hash=False)
    t0 = _time.perf_counter()
    ac = as_completed()
    flight: dict = {}
    attempts: dict[int, int] = {}
    ready: dict[int, dict] = {}
    nxt = 0      # next batch to submit
    red = 0      # next batch to reduce
    retries = 0

    def submit(b: int) -> None:
        attempts[b] = attempts.get(b, 0) + 1
        items = [(i, target[i]) for i in batches[b]]
        fut = client.submit(_run_batch, atoms_f, spec, b, items, pure=False,
                            key=f"potmap-transfer-{spec['token']}-{b}-{attempts[b]}")
        flight[fut] = b
        ac.add(fut)

    try:
        while red < n_run:
            while nxt < n_run and nxt < red + window:
                submit(nxt)
                nxt += 1
            fut = next(ac)
            b = flight.pop(fut)
            try:
                res = fut.result()
            except PotmapError:
                raise
            except Exception as exc:  # noqa: BLE001 - a lost worker, a cancelled task, ...
                if attempts[b] > max_retries:
                    raise PotmapError(
                        f"batch {b} (scans {batches[b][0]}..{batches[b][-1]}) failed "
                        f"{attempts[b]} times, last with {type(exc).__name__}: {exc}; "
                        f"allowed retries: max_retries={max_retries}") from exc
                log.warning("batch %d failed (%s: %s); resubmitting", b, type(exc).__name__, exc)
                retries += 1
                submit(b)
                continue
            ready[b] = res
            while red in ready:
                commit(ready.pop(red))
                red += 1
    finally:
        for fut in list(flight):
            fut.cancel()
        flight.clear()
    return retries, _time.perf_counter() - t0
