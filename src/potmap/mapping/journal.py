"""The transfer journal in a tile store: run records (fingerprints) and the in-order reduction.

A :func:`~potmap.mapping.distributed.distributed_transfer` run with ``tiles`` commits every
batch's raw transported kernels to a :class:`~potmap.mapping.TileStore`; ``transfer.json``
next to its manifest records what the store is a transfer of, and :func:`aggregate_store`
rebuilds the aggregated map from the journal in scan order.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import numpy as np

from .._validation import check_positive
from ..data.scan import ScanSequence
from ..errors import PotmapError, ValidationError
from ..features import DEFAULT_CUTOFF
from ..io.atomic import atomic_write
from ..models.kernel_map import KernelMap
from ..transport.config import CONFIGS, FLAT, LEGACY_HQ_EPS
from ..transport.pot import ParameterTransport
from ..transport.settings import changed_settings
from .tiles import TileStore

__all__ = ["aggregate_store", "RUN_FILE"]

#: the file, next to a tile store's manifest, that records what the store is a transfer of
RUN_FILE = "transfer.json"
_RUN_KIND = "potmap-transfer-run"
#: 2: the coupling eps in m^2; a version-1 record is of a run at the relative eps of earlier
#: releases (:func:`_legacy_params`)
_RUN_VERSION = 2
# parameters that only change how kernels are reduced, not the transported kernels themselves
_REDUCE_PARAMS = ("aggregation", "delta", "precision", "window")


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
        h.update(np.array([a.heading, a.scale_m, a.radius], dtype=np.float64).tobytes())
    h.update(json.dumps(atoms.params, sort_keys=True, default=repr).encode())
    return h.hexdigest()


def _run_record(target, atoms, seed: int, params: dict) -> dict:
    kept = {k: repr(v) for k, v in sorted(params.items()) if k not in _REDUCE_PARAMS}
    return {"kind": _RUN_KIND, "version": _RUN_VERSION, "n_scans": len(target),
            "target_sha256": _fingerprint_target(target), "atoms_sha256": _fingerprint_atoms(atoms),
            "random_state": seed, "params": kept}


def _legacy_params(params: dict) -> dict:
    """The parameters of a version-1 record as this release names that run: its coupling eps
    was relative to each problem's largest cost (``eps_units="max-cost"``), at the default
    of then where it named none."""
    out = {"eps_units": repr("max-cost"), **params}
    out.setdefault("hq_eps", repr(LEGACY_HQ_EPS))
    return dict(sorted(out.items()))


def check_resume(store: TileStore, target, atoms, seed: int, settings: dict) -> None:
    """Record this transfer in a new store, or refuse to resume one of another transfer.

    The record names the settings (``ParameterTransport`` keywords, its config included) that
    differ from the defaults, by their flat names as the records of earlier releases did, so
    either spelling resumes the same run; a record of an earlier release may name settings at
    their defaults, which is the same run too."""
    defaults = ParameterTransport(None).get_params(deep=False)
    flat_defaults = {f: getattr(CONFIGS[g](), f) for f, g in FLAT.items()}
    default_reprs = {k: repr(v) for k, v in {**defaults, **flat_defaults}.items()
                     if k not in CONFIGS and k != "config"}
    _check_run_record(store, _run_record(target, atoms, seed,
                                         changed_settings(settings, defaults)), default_reprs)


def _check_run_record(store: TileStore, record: dict,
                      default_reprs: dict[str, str] | None = None) -> None:
    """Write the run record into a new store, or check that a resumed store matches it.

    ``default_reprs`` (parameter -> repr of its default): a stored parameter at its default is
    the same run as one not named (records of earlier releases named every keyword given)."""
    path = store.path / RUN_FILE
    if path.exists():
        try:
            have = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise PotmapError(f"{path}: corrupt or unreadable transfer record ({exc})") from None
        if not isinstance(have, dict) or have.get("kind") != _RUN_KIND:
            raise PotmapError(f"{path}: not a potmap transfer record")
        if have.get("version") not in (1, _RUN_VERSION):
            raise PotmapError(f"{path}: transfer record version {have.get('version')!r} is not "
                              f"supported (this potmap reads [1, {_RUN_VERSION}])")
        legacy = have.get("version") == 1 and isinstance(have.get("params"), dict)
        if legacy:
            have = {**have, "params": _legacy_params(have["params"])}
        if default_reprs and isinstance(have.get("params"), dict):
            have = {**have, "params": {k: v for k, v in have["params"].items()
                                       if default_reprs.get(k) != v}}
        for key, what in (("n_scans", "number of target scans"), ("target_sha256", "target"),
                          ("atoms_sha256", "atom dictionary"), ("random_state", "random_state"),
                          ("params", "transport parameters")):
            if have.get(key) != record[key]:
                hint = (" (a run of an earlier release, at its relative coupling eps: resume "
                        "with coupling=CouplingConfig(hq_eps=0.002, eps_units='max-cost'))"
                        if legacy and key == "params" else "")
                raise ValidationError(
                    f"tiles={str(store.path)!r} holds a transfer with another {what} "
                    f"({key}: {have.get(key)!r}, this run: {record[key]!r}){hint}; allowed: "
                    "resume with the same target, dictionary, random_state and parameters, or "
                    "give a new folder")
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
    out = KernelMap.concatenate(kms, cutoff=DEFAULT_CUTOFF)
    out.extra["kernel"] = np.concatenate([np.arange(len(km), dtype=np.int64) for km in kms])
    return out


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
