"""Parameter optimal transport: move a dictionary's kernels into every target scan.

Per target scan (:meth:`ParameterTransport.partial_fit`):

1. **Sectors.** The scan is cut into sectors (default 5 x 72 deg, radius 20 m) and each is
   normalised like the atoms (:mod:`potmap.transport.atoms`). Empty sectors are skipped.
2. **Ranking.** Every atom x rotation (9 rotations, 40 deg apart, about the atom's hit
   centroid) is scored by the Sinkhorn transport cost ``<C, P>`` of its hits to the sector's
   hits (``rank_hits`` = 200 points, the authors' sample size) plus that of its free points to
   the sector's free points (``rank_free`` = 50), each divided by its maximum over the
   candidates (as the authors do). The target subsample is drawn once per sector and is the
   same for every candidate (the authors redraw it per candidate), and so is each atom's
   subsample. All candidates of all sectors of the scan are solved in **one batched Sinkhorn**
   (``rank_eps`` = 0.005, no cost normalisation, in the 1/50-scaled units), by **successive
   halving**: every candidate first with 24 hit points per side, then only the best
   ``rank_keep`` = 8 per sector with the full hit subsamples (``rank_keep=None``: the
   authors' full ranking). With ``RankingConfig(rank_reuse=RankReuse(...))`` (off by
   default) most scans re-score only each sector's previous best candidates instead.
   Missing classes: an atom without hits cannot serve a sector with hits (hit cost +inf); a
   sector without hits is ranked on free points alone (the documented fallback for a target
   with no hits); likewise for free points.
3. **High-quality transport.** The best atom's hits (``hq_samples`` = 1500 at most) are
   transported onto the sector's hits, on the squared distance in metres, with eps scaling
   down to ``hq_eps`` (m^2; ``"auto"``: the square of the dictionary's median kernel
   lengthscale times ``AUTO_EPS_FACTOR``, :class:`~potmap.transport.config.CouplingConfig`;
   the authors: 5e-4 of each problem's largest cost), until the marginal error is below
   ``hq_tol`` (the authors' 2000-iteration plain solve does not converge at their eps). Free points are used instead
   when either side has no hits, with the free-point settings (``hq_free_samples`` = 200,
   ``hq_free_tol``) in the free-point batch (padded into the hit batch, one large free-only
   sector would make every hit problem of its scan that size). All hit problems of a scan
   are one batched solve, all free-point problems another.
4. **Moving the hinges.** The atom's hinges (rotated like its points) move by an out-of-sample
   map of the barycentric displacements (``"ferradans"``: nearest source sample's
   displacement, the authors' choice; or ``"knn"``), are mapped back to world coordinates,
   and those within ``radius`` of the sensor are kept. Gamma and the weight distribution are
   carried along unchanged.
5. **Aggregation** into one map (:class:`~potmap.transport.aggregate.KernelAggregator`:
   ``"fuse"`` by default, ``"concat"`` for parity), with time stamps and an optional window.

Examples
--------
>>> from potmap.sim import simulate                                    # doctest: +SKIP
>>> atoms = build_atoms([simulate("town1", n_scans=40)], source_model="bhm")  # doctest: +SKIP
>>> pt = ParameterTransport(atoms).fit(simulate("town2", n_scans=50))  # doctest: +SKIP
>>> pt.kernel_map_.predict_proba([[10.0, 100.0]])                       # doctest: +SKIP
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import time as _time
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import torch

from .._base import ParamsMixin
from .._threads import set_torch_threads, torch_threads
from .._validation import (
    check_in,
    check_instance,
    check_int,
    check_optional,
    check_positive,
    check_random_state,
)
from ..data.sampling import DEFAULT_FREE_DENSITY
from ..data.scan import Scan, ScanSequence
from ..errors import ConvergenceWarning, NotFittedError, ValidationError
from ..features import DEFAULT_CUTOFF
from ..models.kernel_map import KernelMap
from .aggregate import KernelAggregator, default_delta
from .atoms import AtomDictionary, _denormalise
from .calibrate import CALIBRATIONS, shrink_factor, wall_support
from .config import (
    CONFIGS,
    FLAT,
    AggregatorConfig,
    CouplingConfig,
    HingeMapConfig,
    KeyframeConfig,
    RankingConfig,
    fold_flat,
)
from .coupling import _UNITS, _CouplingSteps
from .keyframes import Coverage
from .ranking import _COARSE_TOL, _Bank, _SectorRanking, _subsample, default_rotations

__all__ = ["ParameterTransport", "SectorChoice", "default_rotations"]


@dataclass(frozen=True)
class SectorChoice:
    """What the ranking chose for one target sector."""

    scan: int
    sector: int
    atom: int
    rotation: float
    score: float
    hit_cost: float
    free_cost: float
    n_kernels: int
    hq_converged: bool
    hq_marginal_error: float
    used: str  # "hits" or "free": which points the HQ solve transported



class ParameterTransport(_SectorRanking, _CouplingSteps, ParamsMixin):
    """Transfer a dictionary of source kernels into target scans (POT), ``ot.da`` style.

    Parameters
    ----------
    atoms : AtomDictionary
    ranking : RankingConfig, optional
        Step 2, which atom x rotation serves a sector (:class:`~potmap.transport.config.
        RankingConfig`: rotations, subsample sizes, successive halving, eps, tolerance,
        precision, warm start).
    coupling : CouplingConfig, optional
        Step 3, the high-quality transport (:class:`~potmap.transport.config.CouplingConfig`:
        sizes, eps in m^2 (default ``"auto"``, from the atoms' kernel widths), tolerances and
        precision of the hit and free-point solves, debiasing).
    hinge_map : HingeMapConfig, optional
        Step 4, how the transport moves the hinges (:class:`~potmap.transport.config.
        HingeMapConfig`: out-of-sample map, which samples, anchor radius).
    aggregator : AggregatorConfig, optional
        Step 5, the scans' kernels into one map (:class:`~potmap.transport.config.
        AggregatorConfig`: fuse or concat, fusion cell, precision, window).
    keyframes : KeyframeConfig, optional
        Which scans are transported (:class:`~potmap.transport.config.KeyframeConfig`;
        default: every scan).
    n_sectors : int, default 5
    radius : float, optional
        Sector radius and hinge-keeping radius (default: the atoms' radius, 20 m).
    free_density : float
        Free points per metre sampled along target beams.
    calibrate : {None, "walls", "self", "both"}, default None
        Shrink transported weight means by how well they matched (:mod:`~potmap.transport.
        calibrate`): ``"walls"`` per wall kernel, by its distance to the nearest target hit;
        ``"self"`` per sector, by the factor that best fits the sector's own points. Off by
        default: on csail (dev) both raised POT's AUC or NLL, not both (``docs/transport.md``).
    n_jobs : int, default 1
        2 runs the independent hit and free-point solves of each stage in two threads (two
        cores; best with ``torch.set_num_threads(1)``: at these sizes torch's own intra-op
        threads cost more than they give).
    n_threads : int or None, default 1
        Torch intra-op threads while a scan is transferred (restored afterwards); None keeps
        torch's setting. The solves are thousands of tiny operations, where more intra-op
        threads cost more than they give (measurements: ``docs/architecture.md``).
    random_state : int, Generator or None, default 0
        Seeds the atom bank (drawn once, at setup) and, together with a digest of the scan
        (pose, beams, ranges), each scan's own draws, so its kernels depend only on
        ``random_state`` and the scan itself, never on which scans ran before it in this object
        (what lets a distributed run, :mod:`potmap.mapping.distributed`, equal a serial one)
        nor on its index (identical scans give identical kernels).
        A Generator or None contributes one seed drawn from it (None: fresh entropy) at setup.
    **deprecated
        The flat keywords of earlier releases (``rank_eps=``, ``hq_samples=``, ``delta=``, ...;
        each is the field of that name of one config): they still work for this release, with
        a ``DeprecationWarning`` naming the new spelling, and give the same maps.

    Attributes
    ----------
    kernel_map_ : KernelMap, the aggregated map of everything fitted so far
    choices_ : list of SectorChoice
    adapt_ms_per_scan_ : list of float, adaptation time per scan (ranking + transport +
        aggregation, including sector extraction)
    n_scans_ : int
    n_transported_ : int, scans actually transported (keyframes; with
        ``keyframe_unit="sector"``, scans of which at least one sector was)
    keyframe_stats_ : dict, ``keyframe_unit="sector"``: the non-empty sectors seen
        (``sectors``) and transported (``transported``)
    last_scan_map_ : KernelMap, the kernels of the last scan (empty if it was skipped)
    ranking_stats_ : dict, rankings run in full and re-scored, and the fallbacks
        (:class:`~potmap.transport.config.RankReuse`)
    coupling_eps_ : (float, float), the eps of the hit and of the free-point couplings in
        ``coupling.eps_units`` (m^2 by default; ``"auto"`` resolved from the atoms' kernel
        widths, :meth:`~potmap.transport.config.CouplingConfig.eps_for`)

    Examples
    --------
    >>> pt = ParameterTransport(None, ranking=RankingConfig(rank_keep=4))
    >>> pt.get_params()["ranking"].rank_keep
    4
    >>> pt.set_params(ranking__rank_eps=1e-2).ranking.rank_eps
    0.01
    >>> pt = ParameterTransport(atoms).fit(target_scans)   # doctest: +SKIP
    >>> pt.kernel_map_, np.median(pt.adapt_ms_per_scan_)    # doctest: +SKIP
    """

    def __init__(self, atoms: AtomDictionary, *, ranking: RankingConfig = RankingConfig(),
                 coupling: CouplingConfig = CouplingConfig(),
                 hinge_map: HingeMapConfig = HingeMapConfig(),
                 aggregator: AggregatorConfig = AggregatorConfig(),
                 keyframes: KeyframeConfig = KeyframeConfig(), n_sectors: int = 5,
                 radius: float | None = None, free_density: float = DEFAULT_FREE_DENSITY,
                 calibrate: str | None = None, n_jobs: int = 1, n_threads: int | None = 1,
                 random_state=0, **deprecated) -> None:
        configs = dict(ranking=ranking, coupling=coupling, hinge_map=hinge_map,
                       aggregator=aggregator, keyframes=keyframes)
        if deprecated:  # the flat keywords of earlier releases, put into their configs
            configs = fold_flat("ParameterTransport", configs, deprecated)
        self.atoms = atoms
        self.ranking = configs["ranking"]
        self.coupling = configs["coupling"]
        self.hinge_map = configs["hinge_map"]
        self.aggregator = configs["aggregator"]
        self.keyframes = configs["keyframes"]
        self.n_sectors = n_sectors
        self.radius = radius
        self.free_density = free_density
        self.calibrate = calibrate
        self.n_jobs = n_jobs
        self.n_threads = n_threads
        self.random_state = random_state

    def __getattr__(self, name: str):
        # the flat attributes of earlier releases (pt.rank_keep is pt.ranking.rank_keep)
        group = FLAT.get(name)
        if group is None or group not in self.__dict__:
            # not one of them: the error of the normal lookup (a property's NotFittedError)
            return object.__getattribute__(self, name)
        warnings.warn(f"ParameterTransport.{name} is deprecated and will be removed in the next "
                      f"release; use .{group}.{name}", DeprecationWarning, stacklevel=2)
        return getattr(self.__dict__[group], name)

    def __setattr__(self, name: str, value) -> None:
        # writing a flat attribute of earlier releases sets that field of its config
        group = FLAT.get(name)
        if group is not None and group in self.__dict__:
            warnings.warn(f"setting ParameterTransport.{name} is deprecated and will be removed "
                          f"in the next release; use set_params({group}__{name}=...)",
                          DeprecationWarning, stacklevel=2)
            value = dataclasses.replace(self.__dict__[group], **{name: value})
            name = group
        object.__setattr__(self, name, value)

    # ------------------------------------------------------------------ setup
    def _setup(self) -> None:
        check_instance("atoms", self.atoms, AtomDictionary)
        self.atoms.check_nonempty()
        p: dict = {}
        for group in CONFIGS:
            p.update(check_instance(group, getattr(self, group), CONFIGS[group]).check())
        p.update(
            n_sectors=check_int("n_sectors", self.n_sectors, minimum=1),
            radius=check_positive("radius", self.atoms.radius if self.radius is None
                                  else self.radius),
            free_density=check_positive("free_density", self.free_density),
            calibrate=check_in("calibrate", self.calibrate, CALIBRATIONS),
        )
        # eps in m^2 ("auto" from the kernels' widths): the solves' cost is the squared
        # distance in metres, the normalised coordinates times scale_m; "max-cost" (settings
        # of earlier releases) divides each problem's cost by its largest entry instead
        p["hq_eps"], p["hq_free_eps"] = self.coupling_eps_ = self.coupling.eps_for(self.atoms)
        self._cost_norm = ("max" if p["eps_units"] == "max-cost"
                           else 1.0 / self.atoms.scale_m ** 2)
        self._p = p
        self._novelty = p["keyframe_novelty"]
        self._coverage = Coverage(p["keyframe_cell"])
        self._no_novel_sector = False
        self.keyframe_stats_ = {"sectors": 0, "transported": 0}
        self._rng = check_random_state(self.random_state)
        # per-scan draws: default_rng([seed, scan_index]), independent of the scan order
        self._seed = (int(self.random_state) if isinstance(self.random_state, (int, np.integer))
                      else int(self._rng.integers(2**63)))
        self._warm: dict = {}
        self._reuse_state: dict = {}
        self._since_full = 0
        self.ranking_stats_ = {"full": 0, "reused": 0, "degraded": 0, "new_sector": 0}
        self._tau_cache: dict[int, float] = {}
        n_jobs = check_int("n_jobs", self.n_jobs, minimum=1)
        self._threads = check_optional(check_int, "n_threads", self.n_threads, minimum=1)
        self._pool = ThreadPoolExecutor(max_workers=1) if n_jobs >= 2 else None
        self._rot = default_rotations(p["n_rotations"])
        keep = self._p["rank_keep"]
        self._halving = (keep is not None and keep < len(self.atoms) * len(self._rot)
                         and self._p["rank_coarse_hits"] < self._p["rank_hits"])
        self._bank = _Bank(self.atoms, self._rot, self._p["rank_hits"], self._p["rank_free"],
                           self._p["hq_samples"], self._p["hq_free_samples"], self._rng,
                           p["rank_dtype"], p["rank_coarse_hits"] if self._halving else None)
        delta = p["delta"]
        if delta is None:
            # one fusion cell per source hinge spacing (aggregate.default_delta): jittered
            # copies of one source kernel share a cell instead of adding up
            delta = default_delta([a.hinges * a.scale_m for a in self.atoms])
        self._agg = KernelAggregator(p["aggregation"], delta=delta,
                                     precision=p["precision"], window=p["window"])
        self.choices_: list[SectorChoice] = []
        self.adapt_ms_per_scan_: list[float] = []
        self.n_scans_ = 0
        self.n_transported_ = 0
        self.last_scan_map_ = _empty_scan_map()
        self._n_hq_unconverged = 0
        self._n_rank_unconverged = 0
        self.stage_ms_: dict[str, float] = {"sectors": 0.0, "rank": 0.0, "hq": 0.0,
                                            "map": 0.0, "aggregate": 0.0}
        self.stage_iters_: dict[str, int] = {"rank_hits": 0, "rank_free": 0,
                                             "rank_hits_coarse": 0, "hq": 0, "hq_free": 0}

    def prepare(self) -> ParameterTransport:
        """Reset, build the atom bank and every atom's self-map now (otherwise the self-maps
        are computed on first use, inside the first scans' timings)."""
        self._setup()
        p = self._p
        if p["debias"]:
            with self._torch_scope():
                for a in range(len(self.atoms)):
                    self._bank.self_map("hits", a, self._solve_hq, p["hq_eps"], p["hq_tol"])
                    # free-point self-maps: used by oos_points="all" and by free-only sectors
                    self._bank.self_map("free_small", a, self._solve_hq, p["hq_free_eps"],
                                        p["hq_free_tol"], p["rank_dtype"])
        return self

    # ------------------------------------------------------------------ fitting
    def fit(self, target: ScanSequence | list[Scan]) -> ParameterTransport:
        """Transfer into every scan of ``target`` (resetting any previous state)."""
        self._setup()
        scans = list(target)
        for i, s in enumerate(scans):
            self._partial(s, i)
        self._warn()
        return self

    def partial_fit(self, scan: Scan, scan_index: int | None = None) -> ParameterTransport:
        """Transfer into one more scan and fuse its kernels into the map."""
        if not hasattr(self, "_agg"):
            self._setup()
        self._partial(scan, self.n_scans_ if scan_index is None else int(scan_index))
        return self

    def _warn(self) -> None:
        if self._n_hq_unconverged:
            warnings.warn(
                f"{self._n_hq_unconverged} high-quality Sinkhorn solves did not converge to "
                f"coupling.hq_tol={self._p['hq_tol']:g} (free-point solves: coupling.hq_free_tol="
                f"{self._p['hq_free_tol']:g}) in coupling.hq_max_iter={self._p['hq_max_iter']} at "
                f"eps {self._p['hq_eps']:.3g} (free points: {self._p['hq_free_eps']:.3g}) "
                f"{_UNITS[self._p['eps_units']]}; increase hq_max_iter, or hq_eps (a larger "
                "number, e.g. twice this), or raise hq_tol", ConvergenceWarning,
                stacklevel=3)
        if self._n_rank_unconverged:
            warnings.warn(
                f"{self._n_rank_unconverged} ranking Sinkhorn batches did not converge to "
                f"ranking.tol={self._p['tol']:g} (screening round: {_COARSE_TOL:g}) in "
                f"ranking.rank_max_iter={self._p['rank_max_iter']}; increase rank_max_iter or "
                "rank_eps, or raise tol",
                ConvergenceWarning, stacklevel=3)

    def _partial(self, scan: Scan, scan_index: int) -> None:
        if not isinstance(scan, Scan):
            raise ValidationError(f"target scans must be Scan objects, got {type(scan).__name__}")
        t0 = _time.perf_counter()
        if self._novelty is not None and self._p["keyframe_unit"] == "scan":
            # keyframes: a scan whose hits lie in cells earlier transports covered, all but a
            # fraction keyframe_novelty of them, is not transported (keyframes.py)
            hits = scan.hits()
            d = hits - scan.pose[:2]
            hits = hits[(d * d).sum(1) <= self._p["radius"] ** 2]
            if self.n_transported_ and self._coverage.novelty(hits) < self._novelty:
                self.last_scan_map_ = _empty_scan_map()
                self.adapt_ms_per_scan_.append((_time.perf_counter() - t0) * 1e3)
                self.n_scans_ += 1
                return
            self._coverage.add(hits)
        self._no_novel_sector = False
        km, choices = self._transfer_scan(scan, scan_index, keyframes=True)
        t1 = _time.perf_counter()
        if self._no_novel_sector:  # keyframe_unit="sector": no sector saw new space
            self.last_scan_map_ = _empty_scan_map()
            self.adapt_ms_per_scan_.append((t1 - t0) * 1e3)
            self.n_scans_ += 1
            return
        self._agg.add(km, scan=scan_index, time=scan.time)
        t2 = _time.perf_counter()
        self.stage_ms_["aggregate"] += (t2 - t1) * 1e3
        self.adapt_ms_per_scan_.append((t2 - t0) * 1e3)
        self.choices_.extend(choices)
        self.last_scan_map_ = km
        self.n_transported_ += 1
        self.n_scans_ += 1

    def transfer_scan(self, scan: Scan, scan_index: int = 0) -> KernelMap:
        """The kernels transported into one scan (world coordinates), without aggregating them.

        ``extra`` holds ``time``, ``scan``, ``sector``, ``atom`` and ``rotation`` per kernel.
        """
        if not hasattr(self, "_agg"):
            self._setup()
        return self._transfer_scan(scan, scan_index)[0]

    def transform(self, scans) -> KernelMap:
        """The kernels transported into ``scans`` (a Scan or a sequence), concatenated."""
        if isinstance(scans, Scan):
            scans = [scans]
        parts = [self.transfer_scan(s, i) for i, s in enumerate(scans)]
        if not parts:
            raise ValidationError("transform needs at least one scan")
        return KernelMap.concatenate(parts, cutoff=DEFAULT_CUTOFF)

    @property
    def kernel_map_(self) -> KernelMap:
        if not hasattr(self, "_agg"):
            raise NotFittedError("this ParameterTransport is not fitted yet; call fit(target)")
        # where no kernel landed, the prior (not a confident 0.5 with a std of 0)
        return self._agg.kernel_map().with_background()

    @property
    def fusion_cell_(self) -> float:
        """Side of the cells in which transported kernels are fused [m] (``delta``)."""
        if not hasattr(self, "_agg"):
            raise NotFittedError("this ParameterTransport is not set up yet; call prepare()")
        return float(self._agg.delta)

    def predict_proba(self, X) -> np.ndarray:
        """``[P(free), P(occupied)]`` of the aggregated map at ``X``."""
        return self.kernel_map_.predict_proba(X)

    @property
    def adapt_ms_per_scan_median_(self) -> float:
        if not getattr(self, "adapt_ms_per_scan_", None):
            raise NotFittedError("no scan has been transferred yet")
        return float(np.median(self.adapt_ms_per_scan_))

    def _transfer_scan(self, scan: Scan, scan_index: int, keyframes: bool = False
                       ) -> tuple[KernelMap, list[SectorChoice]]:
        # no autograd bookkeeping: every tensor here is internal and leaves as numpy (the
        # solves are thousands of tiny operations, where that bookkeeping is a visible cost)
        with self._torch_scope():
            return self._transfer_scan_impl(scan, scan_index, keyframes)

    @contextlib.contextmanager
    def _torch_scope(self):
        """``n_threads`` torch threads (restored afterwards) and inference mode."""
        with torch_threads(self._threads), torch.inference_mode():
            yield

    def _transfer_scan_impl(self, scan: Scan, scan_index: int, keyframes: bool = False
                            ) -> tuple[KernelMap, list[SectorChoice]]:
        p = self._p
        bank = self._bank
        tick = _time.perf_counter()
        # the scan's draws depend on its content, not its index: identical scans give
        # identical kernels (and the same map as one of them, aggregate.py)
        rng = np.random.default_rng([self._seed, _digest(scan)])
        if scan.n_beams == 0:
            return _empty_scan_map(), []   # a scan without beams adds nothing
        secs, sectors = self._target_sectors(scan, rng)
        if (keyframes and sectors and self._novelty is not None
                and p["keyframe_unit"] == "sector"):
            sectors = self._novel_sectors(sectors)
            if not sectors:
                self._no_novel_sector = True
        tick = self._tick("sectors", tick)
        if not sectors:
            return _empty_scan_map(), []
        scores, d_hit, d_free = self._rank(sectors)
        tick = self._tick("rank", tick)
        # HQ problems: one per sector, hits onto hits; a sector (or atom) without hits is
        # transported on free points instead, with the free-point settings (hq_free_samples,
        # hq_free_eps, hq_free_tol) in the free-point batch, so that its large free clouds
        # neither pad the small hit problems of the batch nor need Newton-free f64 solves
        plan_info = []
        for i, s in enumerate(sectors):
            sc = scores[i]
            if not np.isfinite(sc).any():
                # no atom has the class the sector has: rank on whatever is finite
                sc = np.where(np.isfinite(d_free[i]), d_free[i], np.inf)
                if not np.isfinite(sc).any():
                    sc = np.where(np.isfinite(d_hit[i]), d_hit[i], np.inf)
                if not np.isfinite(sc).any():
                    continue
            a, r = np.unravel_index(int(np.argmin(sc)), sc.shape)
            use_hits = s["hits"].shape[0] > 0 and bank.has_hits[a]
            if not use_hits and (s["free"].shape[0] == 0 or not bank.has_free[a]):
                continue
            plan_info.append((i, int(a), int(r), float(sc[a, r]), float(d_hit[i, a, r]),
                              float(d_free[i, a, r]), "hits" if use_hits else "free"))
        if not plan_info:
            return _empty_scan_map(), []
        hit_jobs = [j for j, info in enumerate(plan_info) if info[6] == "hits"]
        src = [bank.rotate(bank.hq_hits[plan_info[j][1]], plan_info[j][2]) for j in hit_jobs]
        tgt = [_subsample(sectors[plan_info[j][0]]["hits"], p["hq_samples"], rng)
               for j in hit_jobs]
        # free-point problems: the free-only sectors, and (oos_points="all") the free points
        # of the hit sectors, whose hinges then follow their nearest sample of either class
        free_jobs = [j for j, info in enumerate(plan_info) if info[6] == "free"]
        if p["oos_points"] == "all":
            free_jobs += [j for j in hit_jobs if sectors[plan_info[j][0]]["free"].shape[0]
                          and bank.has_free[plan_info[j][1]]]
        fs = [bank.rotate(bank.hq_free_small[plan_info[j][1]], plan_info[j][2])
              for j in free_jobs]
        ft = [_subsample(sectors[plan_info[j][0]]["free"], p["hq_free_samples"])
              for j in free_jobs]
        hq_out, free_out = self._both(
            (lambda: self._solve_hq(src, tgt, p["hq_eps"], p["hq_tol"])) if hit_jobs
            else (lambda: None),
            (lambda: self._solve_hq(fs, ft, p["hq_free_eps"], p["hq_free_tol"],
                                    p["rank_dtype"])) if free_jobs else (lambda: None))
        conv = np.ones(len(plan_info), dtype=bool)
        merr = np.zeros(len(plan_info))
        anchors: list = [None] * len(plan_info)
        if hq_out is not None:
            T, c_h, e_h, n_it = hq_out
            self._n_hq_unconverged += int((~c_h).sum())
            self.stage_iters_["hq"] += n_it
            for q, j in enumerate(hit_jobs):
                Tq = self._debiased("hits", src[q], T[q], plan_info[j][1], plan_info[j][2])
                anchors[j] = (src[q], Tq)
                conv[j], merr[j] = c_h[q], e_h[q]
        if free_out is not None:
            Tf, conv_f, e_f, n_it = free_out
            self._n_hq_unconverged += int((~conv_f).sum())
            self.stage_iters_["hq_free"] += n_it
            for q, j in enumerate(free_jobs):
                Tq = self._debiased("free_small", fs[q], Tf[q], plan_info[j][1],
                                    plan_info[j][2])
                if anchors[j] is None:  # a free-only sector
                    anchors[j] = (fs[q], Tq)
                    conv[j], merr[j] = conv_f[q], e_f[q]
                else:
                    Xs0, T0 = anchors[j]
                    anchors[j] = (np.vstack([Xs0, fs[q]]), np.vstack([T0, Tq]))
        tick = self._tick("hq", tick)
        ls = self.atoms.scale_m
        r2 = p["radius"] ** 2
        scan_hits = scan.hits()
        parts: dict[str, list] = {k: [] for k in ("h", "g", "m", "v", "sec", "atom", "rot")}
        choices = []
        for j, (i, a, r, score, dh, dfr, used) in enumerate(plan_info):
            s = sectors[i]
            atom = self.atoms[a]
            H = bank.rotate(atom.hinges, r)
            if H.shape[0]:
                Hm, keep = self._hinge_map(H, *anchors[j])
                Hw = _denormalise(Hm, s["c"], s["psi"], ls)
                d = Hw - scan.pose[:2]
                keep &= (d * d).sum(1) <= r2
            else:
                Hw, keep = np.zeros((0, 2)), np.zeros(0, dtype=bool)
            nk = int(keep.sum())
            wm = atom.weight_mean[keep]
            if p["calibrate"] in ("walls", "both") and nk:
                wm = wm * wall_support(Hw[keep], atom.gammas[keep], wm, scan_hits)
            if p["calibrate"] in ("self", "both") and nk:
                # a weight is as good as its sector's match (calibrate.py)
                tau = shrink_factor(Hw[keep], atom.gammas[keep], wm, DEFAULT_CUTOFF,
                                    hits=s["world"][0], free=s["world"][1],
                                    variances=atom.weight_var[keep])
                wm = wm * min(1.0, tau / self._tau_self(a))
            parts["h"].append(Hw[keep])
            parts["g"].append(atom.gammas[keep])
            parts["m"].append(wm)
            parts["v"].append(atom.weight_var[keep])
            parts["sec"].append(np.full(nk, s["k"]))
            parts["atom"].append(np.full(nk, a))
            parts["rot"].append(np.full(nk, self._rot[r]))
            choices.append(SectorChoice(scan_index, s["k"], a, float(self._rot[r]), score, dh, dfr,
                                        nk, bool(conv[j]), float(merr[j]), used))
        cat = {k: np.concatenate(v) for k, v in parts.items()}
        m = cat["h"].shape[0]
        km = KernelMap(cat["h"].reshape(-1, 2), cat["g"], cat["m"], cat["v"],
                       extra={"time": np.full(m, scan.time), "scan": np.full(m, scan_index),
                              "sector": cat["sec"], "atom": cat["atom"],
                              "rotation": cat["rot"]})
        self._tick("map", tick)
        return km, choices

    def _novel_sectors(self, sectors: list[dict]) -> list[dict]:
        """The sectors (``keyframe_unit="sector"``) with at least a fraction
        ``keyframe_novelty`` of their hits (free points where they have no hits) in cells no
        earlier transport covered; their cells are then marked covered (keyframes.py)."""
        cov = self._coverage
        pts = [s["world"][0] if s["world"][0].shape[0] else s["world"][1] for s in sectors]
        keep = [cov.novelty(P) >= self._novelty for P in pts]
        for P, k in zip(pts, keep, strict=True):
            if k:
                cov.add(P)
        self.keyframe_stats_["sectors"] += len(sectors)
        self.keyframe_stats_["transported"] += int(sum(keep))
        return [s for s, k in zip(sectors, keep, strict=True) if k]

    def _tau_self(self, a: int) -> float:
        """The shrink factor of atom ``a`` on its own source points (calibrate.py): how well
        a perfect match can do with these kernels; a target sector is judged against it."""
        if a not in self._tau_cache:
            at = self.atoms[a]
            ls = at.scale_m
            t = shrink_factor(at.hinges * ls, at.gammas, at.weight_mean, DEFAULT_CUTOFF,
                              hits=at.hits * ls, free=at.free * ls, variances=at.weight_var)
            self._tau_cache[a] = max(t, 0.1)
        return self._tau_cache[a]

    def _both(self, first, second):
        """Run two independent solves, concurrently when ``n_jobs >= 2`` (torch releases the
        GIL inside its kernels)."""
        if self._pool is None:
            return first(), second()
        threads = self._threads

        def worker():
            # inference mode and torch's thread count are per thread: set them here too
            if threads is not None:
                set_torch_threads(threads)
            with torch.inference_mode():
                return second()

        fut = self._pool.submit(worker)
        return first(), fut.result()

    def _tick(self, stage: str, since: float) -> float:
        now = _time.perf_counter()
        self.stage_ms_[stage] += (now - since) * 1e3
        return now


def _digest(scan: Scan) -> int:
    """A 63-bit digest of a scan's pose, beams and ranges (seeds its draws)."""
    h = hashlib.blake2b(digest_size=8)
    for a in (scan.pose, scan.angles, scan.ranges):
        h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    return int.from_bytes(h.digest(), "little") >> 1


def _empty_scan_map() -> KernelMap:
    z = np.zeros(0)
    return KernelMap(np.zeros((0, 2)), z, z, z, extra={
        "time": z, "scan": z, "sector": z, "atom": z, "rotation": z})


def check_target(target) -> ScanSequence:
    if isinstance(target, Scan):
        return ScanSequence([target])
    if not isinstance(target, ScanSequence):
        try:
            target = ScanSequence(list(target))
        except TypeError:
            raise ValidationError(
                f"target must be a ScanSequence or a list of Scan, got {type(target).__name__}"
            ) from None
    if len(target) == 0:
        raise ValidationError("the target has no scans")
    return target
