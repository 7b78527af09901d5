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
   authors' full ranking).
   Missing classes: an atom without hits cannot serve a sector with hits (hit cost +inf); a
   sector without hits is ranked on free points alone (the documented fallback for a target
   with no hits); likewise for free points.
3. **High-quality transport.** The best atom's hits (``hq_samples`` = 1500 at most) are
   transported onto the sector's hits with eps scaling down to ``hq_eps`` = 5e-4 on the
   max-normalised cost, until the marginal error is below ``tol`` (converged; the authors'
   2000-iteration plain solve does not converge at this eps). Free points are used instead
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
import hashlib
import math
import time as _time
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree

from .._threads import set_torch_threads, torch_threads
from .._validation import check_in, check_int, check_positive, check_random_state
from ..data.sampling import DEFAULT_FREE_DENSITY
from ..data.scan import Scan, ScanSequence
from ..errors import ConvergenceWarning, NotFittedError, ValidationError
from ..features import DEFAULT_CUTOFF
from ..models.kernel_map import KernelMap
from .aggregate import AGGREGATIONS, KernelAggregator, default_delta
from .atoms import AtomDictionary, _denormalise
from .calibrate import CALIBRATIONS, shrink_factor, wall_support
from .keyframes import Coverage
from .mapping import OOS_MAPS, knn_displacement, nearest_displacement
from .ranking import _COARSE_TOL, RankReuse, _Bank, _SectorRanking, _subsample, default_rotations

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



class ParameterTransport(_SectorRanking):
    """Transfer a dictionary of source kernels into target scans (POT), ``ot.da`` style.

    Parameters
    ----------
    atoms : AtomDictionary
    n_sectors : int, default 5
    radius : float, optional
        Sector radius and hinge-keeping radius (default: the atoms' radius, 20 m).
    n_rotations : int, default 9
    rank_hits, rank_free : int, default 200 and 50
        Subsample sizes of the ranking solves (the authors').
    hq_samples : int, default 1500
        Subsample size of the high-quality solve (the authors').
    rank_keep : int or None, default 8
        Successive halving of the ranking: every atom x rotation is first scored with the hit
        subsamples cut to ``rank_coarse_hits`` points (free points at full size), and only the
        ``rank_keep`` best candidates per sector are solved again with the full hit
        subsamples. None (or at least the number of candidates) solves every candidate at full
        size (the authors' ranking). See ``docs/transport.md`` for its agreement with the full
        ranking and the time it saves.
    rank_coarse_hits : int, default 24
        Hit points per side in the first round (a nested, fixed subsample of the full one).
    rank_eps : float, default 0.005
        Ranking regularisation (normalised units, no cost normalisation).
    hq_eps : float, default 2e-3
        High-quality regularisation, on the max-normalised cost (the authors use 5e-4; 2e-3
        gives the same AUC and converges, see ``docs/transport.md``).
    tol : float, default 1e-3
        L1 marginal error of the ranking solves (their decisions are identical to those at
        1e-9 on town1 -> town2, costs within 3e-4 relative; see ``docs/transport.md``).
    hq_tol : float, default 1e-7
        L1 marginal error of the high-quality solves (the authors' tolerance; reached by
        Sinkhorn followed by Sinkhorn-Newton polishing, see :mod:`~potmap.transport.sinkhorn`).
    rank_max_iter, hq_max_iter : int, default 1000 and 2000
        Iterations at the final eps (eps-scaling levels come on top).
    oos_map : {"ferradans", "knn"}, default "ferradans"
    oos_points : {"all", "hits"}, default "all"
        Which transported samples move the hinges: ``"hits"`` (the authors: every hinge takes
        the displacement of its nearest source hit) or ``"all"`` (free points are transported
        too, by a second batched solve, and each hinge follows its nearest source sample of
        either class; better maps, see ``docs/architecture.md``).
    hq_free_samples : int, default 200
        Free points per side of that second solve.
    hq_free_eps : float, optional
        Its regularisation (default ``hq_eps``).
    anchor_radius : float or None, default 1.0
        Keep only hinges within this many metres of a transported source sample: a hinge that
        no sample of the atom's own scan constrains (e.g. behind a wall, seen only from other
        source scans) moves arbitrarily. None keeps all (the authors; measurements in
        ``docs/architecture.md``).
    warm_start : bool, default False
        Start each ranking solve from the previous scan's atom-side potentials of the same
        (sector, atom, rotation): consecutive scans see similar sectors and the atom samples
        are fixed, so about 20 % fewer iterations reach the same fixed point (but the extra
        half-step costs about as much on 360-beam scans, hence off by default).
    debias : bool, default True
        Move hinges by ``T_st(x) - T_ss(x)`` instead of ``T_st(x) - x``: the entropic
        barycentric map of a cloud onto itself is not the identity (it pulls points towards
        their local mean by about the blur ``sqrt(eps)``); subtracting each atom's self-map
        (computed once per dictionary) removes that bias, so an identical target leaves the
        hinges exactly in place.
    hq_free_tol : float, default 1e-2
        Its L1 marginal error (these problems are too large for Newton polishing; 1e-2 gives
        the maps of 1e-3 in fewer iterations, ``docs/architecture.md``).
    aggregation : {"fuse", "concat"}, default "fuse"
    delta : float, optional
        Fusion cell size (m). Default: the median distance between neighbouring source hinges
        (:func:`~potmap.transport.aggregate.default_delta`; a BHM source's hinge spacing), so
        that overlapping scans' jittered copies of one source kernel share a cell (at half the
        spacing, the old default, they added up; ``docs/transport.md``).
    window : int, optional
        Sliding window (scans) of the instantaneous map.
    free_density : float
        Free points per metre sampled along target beams.
    dtype : torch dtype, default float64
        Precision of the high-quality solves.
    n_jobs : int, default 1
        2 runs the independent hit and free-point solves of each stage in two threads (two
        cores; best with ``torch.set_num_threads(1)``: at these sizes torch's own intra-op
        threads cost more than they give).
    n_threads : int or None, default 1
        Torch intra-op threads while a scan is transferred (restored afterwards); None keeps
        torch's setting. The solves are thousands of tiny operations, where more intra-op
        threads cost more than they give (measurements: ``docs/architecture.md``).
    rank_dtype : torch dtype, default float32
        Precision of the ranking solves and of the free-point solves of ``oos_points="all"``
        (half the memory traffic; same decisions).
    calibrate : {None, "walls", "self", "both"}, default None
        Shrink transported weight means by how well they matched (:mod:`~potmap.transport.
        calibrate`): ``"walls"`` per wall kernel, by its distance to the nearest target hit;
        ``"self"`` per sector, by the factor that best fits the sector's own points. Off by
        default: on csail (dev) both raised POT's AUC or NLL, not both (``docs/transport.md``).
    keyframe_novelty : float in [0, 1] or None, default None
        Transport only scans with at least this fraction of their hits (within ``radius``) in
        ``keyframe_cell`` cells no transported scan covered (:mod:`~potmap.transport.
        keyframes`); the others cost a lookup and add nothing. None: every scan.
    keyframe_cell : float, default 1.0
    rank_reuse : RankReuse or None, default None
        Incremental ranking (:class:`~potmap.transport.ranking.RankReuse`): re-score each
        sector's previous best candidates instead of every atom x rotation, with a full ranking
        every ``refresh`` scans or when the score degrades. It makes a scan's choice depend on
        the scans before it (so a distributed run no longer equals a serial one); None ranks
        every scan in full. ``docs/transport.md`` reports its agreement with the full ranking.
    random_state : int, Generator or None, default 0
        Seeds the atom bank (drawn once, at setup) and, together with a digest of the scan
        (pose, beams, ranges), each scan's own draws, so its kernels depend only on
        ``random_state`` and the scan itself, never on which scans ran before it in this object
        (what lets a distributed run, :mod:`potmap.mapping.distributed`, equal a serial one)
        nor on its index (identical scans give identical kernels).
        A Generator or None contributes one seed drawn from it (None: fresh entropy) at setup.

    Attributes
    ----------
    kernel_map_ : KernelMap, the aggregated map of everything fitted so far
    choices_ : list of SectorChoice
    adapt_ms_per_scan_ : list of float, adaptation time per scan (ranking + transport +
        aggregation, including sector extraction)
    n_scans_ : int
    n_transported_ : int, scans actually transported (keyframes)
    last_scan_map_ : KernelMap, the kernels of the last scan (empty if it was skipped)

    Examples
    --------
    >>> pt = ParameterTransport(atoms).fit(target_scans)   # doctest: +SKIP
    >>> pt.kernel_map_, np.median(pt.adapt_ms_per_scan_)    # doctest: +SKIP
    """

    def __init__(self, atoms: AtomDictionary, *, n_sectors: int = 5, radius: float | None = None,
                 n_rotations: int = 9, rank_hits: int = 200, rank_free: int = 50,
                 rank_keep: int | None = 8, rank_coarse_hits: int = 24,
                 hq_samples: int = 1500, rank_eps: float = 5e-3, hq_eps: float = 2e-3,
                 tol: float = 1e-3, hq_tol: float = 1e-7, rank_max_iter: int = 1000,
                 hq_max_iter: int = 2000,
                 oos_map: str = "ferradans", oos_points: str = "all",
                 hq_free_samples: int = 200, hq_free_eps: float | None = None,
                 hq_free_tol: float = 1e-2, debias: bool = True, warm_start: bool = False,
                 anchor_radius: float | None = 1.0,
                 aggregation: str = "fuse",
                 delta: float | None = None, precision: str = "average",
                 window: int | None = None, free_density: float = DEFAULT_FREE_DENSITY,
                 dtype=torch.float64, rank_dtype=torch.float32, n_jobs: int = 1,
                 n_threads: int | None = 1, calibrate: str | None = None,
                 keyframe_novelty: float | None = None, keyframe_cell: float = 1.0,
                 rank_reuse: RankReuse | None = None, random_state=0) -> None:
        self.atoms = atoms
        self.n_sectors = n_sectors
        self.radius = radius
        self.n_rotations = n_rotations
        self.rank_hits = rank_hits
        self.rank_free = rank_free
        self.rank_keep = rank_keep
        self.rank_coarse_hits = rank_coarse_hits
        self.hq_samples = hq_samples
        self.rank_eps = rank_eps
        self.hq_eps = hq_eps
        self.tol = tol
        self.hq_tol = hq_tol
        self.rank_max_iter = rank_max_iter
        self.hq_max_iter = hq_max_iter
        self.oos_map = oos_map
        self.oos_points = oos_points
        self.hq_free_samples = hq_free_samples
        self.hq_free_eps = hq_free_eps
        self.hq_free_tol = hq_free_tol
        self.debias = debias
        self.warm_start = warm_start
        self.anchor_radius = anchor_radius
        self.aggregation = aggregation
        self.delta = delta
        self.precision = precision
        self.window = window
        self.free_density = free_density
        self.dtype = dtype
        self.rank_dtype = rank_dtype
        self.n_jobs = n_jobs
        self.n_threads = n_threads
        self.calibrate = calibrate
        self.keyframe_novelty = keyframe_novelty
        self.keyframe_cell = keyframe_cell
        self.rank_reuse = rank_reuse
        self.random_state = random_state

    # ------------------------------------------------------------------ setup
    def _setup(self) -> None:
        if not isinstance(self.atoms, AtomDictionary):
            raise ValidationError(
                f"atoms must be an AtomDictionary, got {type(self.atoms).__name__}")
        self.atoms.check_nonempty()
        check_in("oos_map", self.oos_map, OOS_MAPS)
        check_in("oos_points", self.oos_points, ("hits", "all"))
        check_in("aggregation", self.aggregation, AGGREGATIONS)
        check_in("calibrate", self.calibrate, CALIBRATIONS)
        self._novelty = (None if self.keyframe_novelty is None else
                         check_positive("keyframe_novelty", self.keyframe_novelty, strict=False))
        if self._novelty is not None and self._novelty > 1:
            raise ValidationError(f"keyframe_novelty must be None or in [0, 1], got "
                                  f"{self.keyframe_novelty!r}")
        self._coverage = Coverage(self.keyframe_cell)
        self._p = dict(
            n_sectors=check_int("n_sectors", self.n_sectors, minimum=1),
            radius=check_positive("radius", self.atoms.radius if self.radius is None
                                  else self.radius),
            rank_hits=check_int("rank_hits", self.rank_hits, minimum=1),
            rank_free=check_int("rank_free", self.rank_free, minimum=1),
            rank_keep=(None if self.rank_keep is None
                       else check_int("rank_keep", self.rank_keep, minimum=1)),
            rank_coarse_hits=check_int("rank_coarse_hits", self.rank_coarse_hits, minimum=1),
            hq_samples=check_int("hq_samples", self.hq_samples, minimum=1),
            hq_free_samples=check_int("hq_free_samples", self.hq_free_samples, minimum=1),
            rank_eps=self.rank_eps, hq_eps=self.hq_eps,
            hq_free_eps=self.hq_eps if self.hq_free_eps is None else self.hq_free_eps,
            tol=check_positive("tol", self.tol),
            hq_tol=check_positive("hq_tol", self.hq_tol),
            hq_free_tol=check_positive("hq_free_tol", self.hq_free_tol),
            rank_max_iter=check_int("rank_max_iter", self.rank_max_iter, minimum=1),
            hq_max_iter=check_int("hq_max_iter", self.hq_max_iter, minimum=1),
            free_density=check_positive("free_density", self.free_density),
            rank_reuse=_check_reuse(self.rank_reuse),
        )
        for name in ("rank_eps", "hq_eps", "hq_free_eps"):
            v = self._p[name]
            try:
                ok = float(v) > 0 and math.isfinite(float(v))
            except (TypeError, ValueError):
                ok = False
            if not ok:
                raise ValidationError(f"{name} (a Sinkhorn regularisation) must be > 0, got {v!r}")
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
        self._threads = (None if self.n_threads is None
                         else check_int("n_threads", self.n_threads, minimum=1))
        self._pool = ThreadPoolExecutor(max_workers=1) if n_jobs >= 2 else None
        self._rot = default_rotations(self.n_rotations)
        keep = self._p["rank_keep"]
        self._halving = (keep is not None and keep < len(self.atoms) * len(self._rot)
                         and self._p["rank_coarse_hits"] < self._p["rank_hits"])
        self._bank = _Bank(self.atoms, self._rot, self._p["rank_hits"], self._p["rank_free"],
                           self._p["hq_samples"], self._p["hq_free_samples"], self._rng,
                           self.rank_dtype,
                           self._p["rank_coarse_hits"] if self._halving else None)
        delta = self.delta
        if delta is None:
            # one fusion cell per source hinge spacing (aggregate.default_delta): jittered
            # copies of one source kernel share a cell instead of adding up
            delta = default_delta([a.hinges * a.length_scale for a in self.atoms])
        self._agg = KernelAggregator(self.aggregation, delta=delta,
                                     precision=self.precision, window=self.window)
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
        if self.debias:
            p = self._p
            with self._torch_scope():
                for a in range(len(self.atoms)):
                    self._bank.self_map("hits", a, self._solve_hq, p["hq_eps"], p["hq_tol"])
                    # free-point self-maps: used by oos_points="all" and by free-only sectors
                    self._bank.self_map("free_small", a, self._solve_hq, p["hq_free_eps"],
                                        p["hq_free_tol"], self.rank_dtype)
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
                f"hq_tol={self._p['hq_tol']:g} (free-point solves: hq_free_tol="
                f"{self._p['hq_free_tol']:g}) in hq_max_iter={self._p['hq_max_iter']}; "
                "increase hq_max_iter or hq_eps, or raise hq_tol", ConvergenceWarning,
                stacklevel=3)
        if self._n_rank_unconverged:
            warnings.warn(
                f"{self._n_rank_unconverged} ranking Sinkhorn batches did not converge to "
                f"tol={self._p['tol']:g} (screening round: {_COARSE_TOL:g}) in rank_max_iter="
                f"{self._p['rank_max_iter']}; increase rank_max_iter or rank_eps, or raise tol",
                ConvergenceWarning, stacklevel=3)

    def _partial(self, scan: Scan, scan_index: int) -> None:
        if not isinstance(scan, Scan):
            raise ValidationError(f"target scans must be Scan objects, got {type(scan).__name__}")
        t0 = _time.perf_counter()
        if self._novelty is not None:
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
        km, choices = self._transfer_scan(scan, scan_index)
        t1 = _time.perf_counter()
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
        return self._agg.kernel_map()

    def predict_proba(self, X) -> np.ndarray:
        """``[P(free), P(occupied)]`` of the aggregated map at ``X``."""
        return self.kernel_map_.predict_proba(X)

    @property
    def adapt_ms_per_scan_median_(self) -> float:
        if not getattr(self, "adapt_ms_per_scan_", None):
            raise NotFittedError("no scan has been transferred yet")
        return float(np.median(self.adapt_ms_per_scan_))

    def _transfer_scan(self, scan: Scan, scan_index: int) -> tuple[KernelMap, list[SectorChoice]]:
        # no autograd bookkeeping: every tensor here is internal and leaves as numpy (the
        # solves are thousands of tiny operations, where that bookkeeping is a visible cost)
        with self._torch_scope():
            return self._transfer_scan_impl(scan, scan_index)

    @contextlib.contextmanager
    def _torch_scope(self):
        """``n_threads`` torch threads (restored afterwards) and inference mode."""
        with torch_threads(self._threads), torch.inference_mode():
            yield

    def _transfer_scan_impl(self, scan: Scan, scan_index: int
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
        if self.oos_points == "all":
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
                                    self.rank_dtype)) if free_jobs else (lambda: None))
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
        ls = self.atoms.length_scale
        r2 = p["radius"] ** 2
        scan_hits = scan.hits()
        parts: dict[str, list] = {k: [] for k in ("h", "g", "m", "v", "sec", "atom", "rot")}
        choices = []
        for j, (i, a, r, score, dh, dfr, used) in enumerate(plan_info):
            s = sectors[i]
            atom = self.atoms[a]
            H = bank.rotate(atom.hinges, r)
            if H.shape[0]:
                Xs, Ts = anchors[j]
                tree = cKDTree(Xs)
                if self.oos_map == "ferradans":
                    Hm = nearest_displacement(H, Xs, Ts, tree=tree)
                else:
                    Hm = knn_displacement(H, Xs, Ts, tree=tree)
                Hw = _denormalise(Hm, s["c"], s["psi"], ls)
                d = Hw - scan.pose[:2]
                keep = (d * d).sum(1) <= r2
                if self.anchor_radius is not None:
                    dist, _ = tree.query(H, k=1)
                    keep &= dist * ls <= self.anchor_radius
            else:
                Hw, keep = np.zeros((0, 2)), np.zeros(0, dtype=bool)
            nk = int(keep.sum())
            wm = atom.weight_mean[keep]
            if self.calibrate in ("walls", "both") and nk:
                wm = wm * wall_support(Hw[keep], atom.gammas[keep], wm, scan_hits)
            if self.calibrate in ("self", "both") and nk:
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

    def _tau_self(self, a: int) -> float:
        """The shrink factor of atom ``a`` on its own source points (calibrate.py): how well
        a perfect match can do with these kernels; a target sector is judged against it."""
        if a not in self._tau_cache:
            at = self.atoms[a]
            ls = at.length_scale
            t = shrink_factor(at.hinges * ls, at.gammas, at.weight_mean, DEFAULT_CUTOFF,
                              hits=at.hits * ls, free=at.free * ls, variances=at.weight_var)
            self._tau_cache[a] = max(t, 0.1)
        return self._tau_cache[a]

    def _debiased(self, kind: str, X: np.ndarray, T: np.ndarray, atom: int, rot: int
                  ) -> np.ndarray:
        """The barycentric images ``T`` of the rotated atom samples ``X``, debiased (when
        ``debias``) to ``X + T_st(X) - T_ss(X)``: an identical target moves nothing."""
        if not self.debias:
            return T
        p = self._p
        eps, tol, dt = ((p["hq_eps"], p["hq_tol"], None) if kind == "hits" else
                        (p["hq_free_eps"], p["hq_free_tol"], self.rank_dtype))
        own = self._bank.self_map(kind, atom, self._solve_hq, eps, tol, dt)
        return X + T - self._bank.rotate(own, rot)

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


def _check_reuse(value) -> RankReuse | None:
    if value is None:
        return None
    if not isinstance(value, RankReuse):
        raise ValidationError(
            f"rank_reuse must be None or a RankReuse(candidates=, refresh=, degrade=), got "
            f"{value!r}")
    return value.validated()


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


def _check_target(target) -> ScanSequence:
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
