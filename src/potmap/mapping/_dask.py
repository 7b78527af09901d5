"""The Dask side of :mod:`potmap.mapping.distributed`: worker batches, the client, submission."""

from __future__ import annotations

import logging
import threading
import time as _time
from typing import Any

from .._threads import set_torch_threads
from ..data.scan import Scan
from ..errors import PotmapError

log = logging.getLogger("potmap.mapping.distributed")  # the logger of the module it serves

# ---------------------------------------------------------------------- worker side
_CACHE: dict[tuple[str, int], Any] = {}
_CACHE_LOCK = threading.Lock()


def _run_batch(atoms, spec: dict, batch_id: int, items: list[tuple[int, Scan, bool]]) -> dict:
    """Transport one batch of ``(scan index, scan, transport it?)`` on a worker (or in the
    client for ``"sync"``) by :func:`potmap.transport.target.transport_batch`. One
    :class:`ParameterTransport` per (run, thread), built on first use."""
    from ..transport.pot import ParameterTransport
    from ..transport.target import transport_batch

    key = (spec["token"], threading.get_ident())
    with _CACHE_LOCK:
        pt = _CACHE.get(key)
    if pt is None:
        pt = ParameterTransport(atoms, random_state=spec["seed"], **spec["params"]).prepare()
        with _CACHE_LOCK:
            _CACHE[key] = pt
    return {"batch": batch_id, **transport_batch(pt, items)}


def _forget(token: str) -> int:
    """Drop this run's cached transports (run on every worker at the end)."""
    with _CACHE_LOCK:
        keys = [k for k in _CACHE if k[0] == token]
        for k in keys:
            del _CACHE[k]
    return len(keys)


def _import_distributed():
    try:
        import distributed
    except ImportError as exc:
        raise PotmapError(
            "a Dask scheduler needs the optional dependency dask[distributed], which is not "
            f"installed ({exc}); install it with: pip install 'potmap[distributed]' "
            "(or use scheduler='sync', which runs without Dask)") from None
    return distributed


# ---------------------------------------------------------------------- the driver
class _Dask:
    """The client side of one run: connect or start a cluster, submit, clean up."""

    def __init__(self, scheduler, n_workers: int, threads_per_worker: int,
                 connect_timeout: float, n_threads: int | None) -> None:
        self.scheduler = scheduler
        self.cluster = None
        self.client = None
        self.own_client = True
        self._torch_restore: int | None = None
        distributed = _import_distributed()
        try:
            self._connect(distributed, scheduler, n_workers, threads_per_worker,
                          connect_timeout, n_threads)
        except BaseException:
            self.close()
            raise

    def _connect(self, distributed, scheduler, n_workers, threads_per_worker, connect_timeout,
                 n_threads) -> None:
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
        if n_threads is not None:
            if scheduler == "local":
                self._torch_restore = set_torch_threads(n_threads)  # shared process
            else:
                self.client.run(set_torch_threads, n_threads)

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
            set_torch_threads(self._torch_restore)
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


def _run_dask(client, atoms, spec, items_of, batches, n_run, max_retries, window, commit
              ) -> tuple[int, float]:
    """Submit batches (``items_of(b)``: batch ``b``'s work; at most ``window`` in flight or
    waiting), reduce them in order."""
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
        fut = client.submit(_run_batch, atoms_f, spec, b, items_of(b), pure=False,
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
