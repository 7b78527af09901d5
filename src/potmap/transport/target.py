"""The transfer of a whole target: scans transported in batches, reduced in scan order.

:class:`TargetTransfer` is the one code path of :func:`potmap.transport.transfer` and of
:func:`potmap.mapping.distributed.distributed_transfer`. A target is cut into batches of
consecutive scans; each batch is transported by :func:`transport_batch` (in this process, or on
a Dask worker), where a scan's kernels depend only on the dictionary, the settings, the seed
and the scan itself; the client then reduces every scan **in scan order**
(:meth:`TargetTransfer.reduce`): the kernels are aggregated (POT), or absorbed with the scan's
training points by online RePOT, whose points for scan ``i`` are drawn from
``default_rng([seed, 31, i])`` (whatever ran before). The serial transfer is this loop with
each scan a batch of one, driven by :func:`potmap.models.driver.drive`, so it equals a Dask
run for the same seed, bit for bit.

Which scans are transported (keyframes, ``KeyframeConfig(keyframe_novelty=...)``, by scan) is
decided in the client, in scan order, before any batch runs (:meth:`TargetTransfer.plan`):
the rule looks only at each scan's hits and the earlier decisions. Settings that make a
scan's kernels depend on the scans transported before it (``RankingConfig(warm_start=True)``,
``RankingConfig(rank_reuse=...)``, keyframes by sector) are refused here; they remain
available to :meth:`ParameterTransport.fit <potmap.transport.pot.ParameterTransport.fit>`.

``refine``:

``"none"``
    POT: the aggregated map of the transported kernels.
``"online"``
    Online RePOT (:class:`~potmap.transport.repot_online.OnlineRePOT`, ``repot_params`` its
    parameters): the transport runs with RePOT's own transport settings (those of
    ``OnlineRePOT(atoms).transport_``), and every scan, in order, is absorbed.
``"batch"``
    The batch RePOT of the whole aggregated map (:func:`potmap.models.repot.refine_map`,
    ``repot_params`` of :class:`~potmap.models.repot.RePOT`).

Examples
--------
>>> from potmap.sim import simulate                                          # doctest: +SKIP
>>> run = TargetTransfer(atoms, refine="online", random_state=0)              # doctest: +SKIP
>>> km = run.run_serial(simulate("town2", n_scans=20))                        # doctest: +SKIP
"""

from __future__ import annotations

import time as _time
from collections.abc import Callable

import numpy as np

from .._validation import check_int
from ..data.sampling import scan_to_points
from ..data.scan import Scan, ScanSequence
from ..errors import ValidationError
from ..models.driver import drive
from ..models.kernel_map import KernelMap
from .atoms import AtomDictionary
from .keyframes import Keyframes
from .pot import ParameterTransport, check_target, empty_scan_kernels
from .repot_online import points_rng
from .settings import resolve_config

__all__ = ["TargetTransfer", "REFINE_MODES", "check_refine", "check_seed", "transport_batch",
           "transfer"]

#: what ``refine`` takes (True is ``"online"``, False and None are ``"none"``)
REFINE_MODES = ("none", "online", "batch")


def check_refine(refine) -> str:
    """``refine`` as one of :data:`REFINE_MODES` (True: ``"online"``; False, None: ``"none"``).

    Examples
    --------
    >>> check_refine(True), check_refine(None), check_refine("batch")
    ('online', 'none', 'batch')
    """
    if refine is True:
        return "online"
    if refine is False or refine is None:
        return "none"
    if isinstance(refine, str) and refine in REFINE_MODES:
        return refine
    raise ValidationError(f"refine must be one of {REFINE_MODES} (or True / False), got "
                          f"{refine!r}")


def check_seed(random_state) -> int:
    """``random_state`` as the one integer seed every scan's draws use (a Generator or None
    contributes one draw from it).

    Examples
    --------
    >>> check_seed(7)
    7
    """
    if isinstance(random_state, (bool, np.bool_)):
        raise ValidationError(f"random_state must be an int, a Generator or None, got "
                              f"{random_state!r}")
    if isinstance(random_state, (int, np.integer)):
        if random_state < 0:
            raise ValidationError(f"random_state must be >= 0, got {random_state!r}")
        return int(random_state)
    if random_state is None or isinstance(random_state, np.random.Generator):
        return int(np.random.default_rng(random_state).integers(2**63))
    raise ValidationError(f"random_state must be an int, a Generator or None, got "
                          f"{random_state!r}")


def transport_batch(transport: ParameterTransport, items: list[tuple[int, Scan, bool]]
                    ) -> dict:
    """Transport one batch of ``(scan index, scan, transport it?)`` with ``transport`` (set
    up); scans not to transport (keyframes) give an empty map. Returns the scans'
    ``(index, kernels, ms)`` and the batch's unconverged solves."""
    before = transport.unconverged_
    out = []
    for i, scan, go in items:
        t0 = _time.perf_counter()
        km = transport.transfer_scan(scan, i) if go else empty_scan_kernels()
        out.append((int(i), km, (_time.perf_counter() - t0) * 1e3))
    after = transport.unconverged_
    return {"scans": out, **{k: after[k] - before[k] for k in after}}


class TargetTransfer:
    """One transfer of a target (see the module docstring).

    Parameters
    ----------
    atoms : AtomDictionary
    refine : {"none", "online", "batch"} (or True / False)
    repot_params : dict, optional
        Keyword parameters of :class:`~potmap.transport.repot_online.OnlineRePOT` (online) or
        :class:`~potmap.models.repot.RePOT` (batch).
    points : list of LabelledPoints, optional
        RePOT's training points, one per scan (default: drawn from every target beam).
    random_state : int
        The seed of every scan's draws.
    params : dict, optional
        Keyword parameters of :class:`~potmap.transport.pot.ParameterTransport` (its
        ``config`` or steps, ``n_jobs``, ``n_threads``).

    Attributes
    ----------
    transport : ParameterTransport
        The client's transport (set up): it validates the settings, aggregates (POT) and
        reports unconverged solves.
    online : OnlineRePOT or None
    settings : dict
        What a worker needs to build its own transport: ``ParameterTransport(atoms,
        **settings)``.
    """

    def __init__(self, atoms: AtomDictionary, *, refine="none",
                 repot_params: dict | None = None, points=None, random_state: int = 0,
                 params: dict | None = None) -> None:
        from .repot_online import OnlineRePOT

        self.refine = check_refine(refine)
        self.seed = check_seed(random_state)
        self.points = points
        self.repot_params = dict(repot_params or {})
        params = dict(params or {})
        self.online = None
        if self.refine == "online":
            rp = dict(self.repot_params)
            tp = dict(rp.pop("transport_params", None) or {}, **params)
            self.online = OnlineRePOT(None, random_state=self.seed,
                                      transport_params=tp or None, **rp)
            self.online.prepare()   # every RePOT parameter checked now, before any scan
            cfg, run = self.online.transport_settings()
        else:
            cfg, run = resolve_config(params, func="transfer", stacklevel=5)
        run.pop("random_state", None)
        self.settings = {"config": cfg, **run}
        cfg.check()   # every setting, then what this run refuses, before the atoms' set-up
        self._refuse_order_dependent(cfg)
        self.transport = ParameterTransport(atoms, random_state=self.seed,
                                            **self.settings).prepare()
        self._keyframes = Keyframes(cfg.keyframes, self.transport.radius_)
        self._n_keyframes = 0

    @staticmethod
    def _refuse_order_dependent(cfg) -> None:
        if cfg.ranking.warm_start:
            raise ValidationError(
                "ranking.warm_start=True makes each scan start from the previous scan's "
                "potentials, so a scan's result depends on the order scans run in; allowed "
                "here: warm_start=False (ParameterTransport.fit runs it)")
        if cfg.ranking.rank_reuse is not None:
            raise ValidationError(
                "ranking.rank_reuse re-scores the candidates of earlier scans' rankings, so a "
                "scan's choice depends on the scans before it; allowed here: rank_reuse=None "
                "(ParameterTransport.fit runs it)")
        kf = cfg.keyframes
        if kf.keyframe_novelty is not None and kf.keyframe_unit != "scan":
            raise ValidationError(
                "keyframes.keyframe_unit='sector' decides per sector, after the scan's "
                "transport, which sectors the scans before it covered; allowed here: "
                "keyframe_unit='scan' or keyframe_novelty=None (ParameterTransport.fit runs "
                "it)")

    def check(self, target) -> ScanSequence:
        """``target`` checked (a ScanSequence, whose scans it checks itself), and the points
        if given."""
        target = check_target(target)
        if self.points is not None and len(self.points) != len(target):
            raise ValidationError(f"points must have one entry per scan ({len(target)}), got "
                                  f"{len(self.points)}")
        return target

    def is_keyframe(self, scan: Scan) -> bool:
        """Whether ``scan``, the next scan in order, is transported (keyframes decided in scan
        order from the scans' hits; every scan without keyframes)."""
        go = not self._keyframes.skip(scan, self._n_keyframes)
        self._n_keyframes += int(go)
        return go

    def plan(self, target: ScanSequence) -> np.ndarray:
        """Which scans of ``target`` are transported, decided in scan order before any batch
        runs (:meth:`is_keyframe`)."""
        planner = _Planner(self, len(target))
        drive(planner, target)
        return planner.go

    @staticmethod
    def batches(indices, batch_size: int) -> list[list[int]]:
        """``indices`` in batches of ``batch_size`` consecutive entries."""
        indices = list(indices)
        batch_size = check_int("batch_size", batch_size, minimum=1)
        return [indices[a:a + batch_size] for a in range(0, len(indices), batch_size)]

    def reduce(self, target: ScanSequence, i: int, kernels: KernelMap, *,
               aggregate: bool = True) -> None:
        """Scan ``i``'s kernels into the map, in scan order: aggregated (unless
        ``aggregate=False``, e.g. when a tile store rebuilds the map), and absorbed with the
        scan's points by online RePOT."""
        if aggregate:
            self.transport.absorb(kernels, i, target[i].time)
        if self.online is not None:
            if self.points is not None:
                pts = self.points[i]
            else:
                pts = scan_to_points(target[i], free_density=self.online.free_density,
                                     margin=self.online.margin, scan_index=i,
                                     random_state=points_rng(self.seed, i))
            self.online.absorb(kernels, pts.X, pts.y, fusion_cell=self.transport.fusion_cell_)

    def finish(self, target: ScanSequence, km: KernelMap | None = None) -> KernelMap:
        """The map: online RePOT's, the batch refinement of ``km`` (default: the aggregated
        map), or POT's aggregated map."""
        if self.online is not None:
            return self.online.to_kernel_map()
        if km is None:
            km = self.transport.kernel_map_
        if self.refine == "batch":
            from ..models.repot import refine_map

            km = refine_map(km, target, free_density=self.transport.config.sectors.free_density,
                            random_state=self.seed, points=self.points,
                            repot_params=self.repot_params)
        return km

    def reduce_batch(self, target: ScanSequence, result: dict, *, aggregate: bool = True,
                     on_scan: Callable[[int, Scan, KernelMap], None] | None = None) -> None:
        """A batch's :func:`transport_batch` result reduced scan by scan, in scan order
        (:meth:`reduce`), with ``on_scan(index, scan, kernels)`` after each."""
        for i, km, _ in result["scans"]:
            self.reduce(target, i, km, aggregate=aggregate)
            if on_scan is not None:
                on_scan(i, target[i], km)

    def run_serial(self, target, *, progress: Callable[[int, int], None] | None = None,
                   on_scan: Callable[[int, Scan, KernelMap], None] | None = None) -> KernelMap:
        """The whole transfer in this process, scan by scan (the scan driver): each scan
        transported as a batch of one, then reduced."""
        target = self.check(target)
        drive(_Serial(self, target, on_scan), target, progress=progress)
        self.transport.warn_unconverged()
        return self.finish(target)


class _Planner:
    """Keyframe decisions of a target, fed scan by scan by the scan driver."""

    def __init__(self, run: TargetTransfer, n: int) -> None:
        self.run, self.go = run, np.ones(n, dtype=bool)

    def partial_fit(self, scan: Scan, scan_index: int) -> None:
        self.go[scan_index] = self.run.is_keyframe(scan)


class _Serial:
    """The serial transfer as a model the scan driver feeds: each scan transported by
    :func:`transport_batch` (a batch of one), then reduced in order."""

    def __init__(self, run: TargetTransfer, target: ScanSequence, on_scan) -> None:
        self.run, self.target, self.on_scan = run, target, on_scan

    def partial_fit(self, scan: Scan, scan_index: int) -> None:
        run = self.run
        res = transport_batch(run.transport, [(scan_index, scan, run.is_keyframe(scan))])
        run.reduce_batch(self.target, res, on_scan=self.on_scan)


def transfer(target, atoms: AtomDictionary, refine="none", *, points=None,
             repot_params: dict | None = None, random_state=0,
             progress: Callable[[int, int], None] | None = None, **params) -> KernelMap:
    """Map a target without training: POT, or RePOT (online or batch), in this process.

    The serial form of :func:`potmap.mapping.distributed.distributed_transfer`: the same code
    with the batches run one after another, so the same map for the same seed.

    Parameters
    ----------
    target : ScanSequence (or a list of Scan)
    atoms : AtomDictionary
    refine : {"none", "online", "batch"} (or True, ``"online"``; False, ``"none"``)
        ``"online"``: online RePOT (:class:`~potmap.transport.repot_online.OnlineRePOT`),
        every scan transported with RePOT's transport settings, then absorbed by the
        sequential BHM update; ``"batch"``: the batch RePOT of the whole POT map.
    points : list of LabelledPoints, optional
        RePOT's training points, one per scan (default: drawn from every target beam, scan
        ``i`` from ``default_rng([seed, 31, i])``).
    repot_params : dict, optional
        Keyword parameters of :class:`OnlineRePOT` (online) or :class:`RePOT` (batch).
    random_state : int, Generator or None
        Resolved to one integer seed (scan ``i`` draws from it and the scan).
    progress : callable, optional
        ``progress(done, total)`` after each scan.
    **params
        Keyword parameters of :class:`~potmap.transport.pot.ParameterTransport` (``config``,
        a step's config by its name, ``n_jobs``, ``n_threads``).

    Returns
    -------
    KernelMap
        POT: ``extra["time"]`` and ``extra["scan"]`` per kernel; RePOT: the refined map.

    Examples
    --------
    >>> from potmap.sim import simulate
    >>> from potmap.transport import build_atoms
    >>> atoms = build_atoms([simulate("indoor", n_scans=8, seed=0)], source_model="bhm",
    ...                     n_atoms=2)
    >>> km = transfer(simulate("indoor", n_scans=3, seed=1), atoms)
    >>> len(km) > 0
    True
    """
    run = TargetTransfer(atoms, refine=refine, repot_params=repot_params, points=points,
                         random_state=random_state, params=params)
    return run.run_serial(target, progress=progress)
