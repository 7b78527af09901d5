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

Each step is one class built from its config (:class:`~potmap.transport.config.
TransportConfig` holds one config per step): :class:`~potmap.transport.sectors.TargetSectors`
(1), :class:`~potmap.transport.ranking.Ranker` (2), :class:`~potmap.transport.coupling.Coupler`
(3), :class:`~potmap.transport.hinges.HingeMapper` (4),
:class:`~potmap.transport.aggregate.KernelAggregator` (5) and
:class:`~potmap.transport.keyframes.Keyframes` (which scans are transported);
:class:`ParameterTransport` runs them per scan.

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

import numpy as np
import torch

from .._base import ParamsMixin
from .._threads import set_torch_threads, torch_threads
from .._validation import (
    check_instance,
    check_int,
    check_optional,
    check_points,
    check_random_state,
)
from ..data.scan import Scan, ScanSequence
from ..data.scan import as_scan_sequence as check_target
from ..errors import ConvergenceWarning, NotFittedError, ValidationError
from ..features import DEFAULT_CUTOFF
from ..models.kernel_map import KernelMap
from ..models.pipeline import map_scans
from .aggregate import KernelAggregator
from .atoms import AtomDictionary, _denormalise
from .config import CONFIGS, FLAT, TransportConfig
from .coupling import Coupler
from .hinges import HingeMapper
from .keyframes import Keyframes
from .ranking import Ranker, SectorChoice, _subsample, default_rotations, rotations_of
from .sectors import TargetSectors
from .settings import fold_flat

__all__ = ["ParameterTransport", "SectorChoice", "default_rotations", "check_target",
           "empty_scan_kernels"]


class ParameterTransport(ParamsMixin):
    """Transfer a dictionary of source kernels into target scans (POT), ``ot.da`` style.

    Parameters
    ----------
    atoms : AtomDictionary
    config : TransportConfig, optional
        Every step's settings (:class:`~potmap.transport.config.TransportConfig`: the
        sectors, ranking, coupling, hinge map, aggregator and keyframes configs); default
        ``TransportConfig()``.
    n_jobs : int, default 1
        2 runs the independent hit and free-point solves of each stage in two threads (two
        cores; best with ``torch.set_num_threads(1)``: at these sizes torch's own intra-op
        threads cost more than they give).
    n_threads : int or None, default 1
        Torch intra-op threads while a scan is transferred (restored afterwards); None keeps
        torch's setting. The solves are thousands of tiny operations, where more intra-op
        threads cost more than they give (measurements: ``docs/architecture.md``).
    random_state : int, Generator or None, default 0
        Seeds, together with a digest of the scan (pose, beams, ranges), each scan's own
        draws, so its kernels depend only on ``random_state`` and the scan itself, never on
        which scans ran before it in this object (what lets a distributed run,
        :mod:`potmap.mapping.distributed`, equal a serial one) nor on its index (identical
        scans give identical kernels). A Generator or None contributes one seed drawn from it
        (None: fresh entropy) at setup.
    **steps
        One step's config by its name (``ranking=RankingConfig(rank_keep=4)`` is
        ``config=TransportConfig(ranking=RankingConfig(rank_keep=4))``). The flat keywords of
        earlier releases (``rank_eps=``, ``free_density=``, ``calibrate=``, ...; each is the
        field of that name of one step) still work for this release, with a
        ``DeprecationWarning`` naming the new spelling, and give the same maps.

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
    stage_ms_, stage_iters_ : dict, time per step and Sinkhorn iterations per kind of solve

    Examples
    --------
    >>> from potmap.transport.config import RankingConfig
    >>> pt = ParameterTransport(None, ranking=RankingConfig(rank_keep=4))
    >>> pt.config.ranking.rank_keep
    4
    >>> pt.set_params(ranking__rank_eps=1e-2).ranking.rank_eps
    0.01
    >>> pt = ParameterTransport(atoms).fit(target_scans)   # doctest: +SKIP
    >>> pt.kernel_map_, np.median(pt.adapt_ms_per_scan_)    # doctest: +SKIP
    """

    #: the class of each step: a subclass with the same interface replaces a step (e.g. a
    #: ranking by another solver: ``class MyTransport(ParameterTransport): ranker = MyRanker``)
    target_sectors = TargetSectors
    ranker = Ranker
    coupler = Coupler
    hinge_mapper = HingeMapper
    kernel_aggregator = KernelAggregator
    keyframe_rule = Keyframes

    def __init__(self, atoms: AtomDictionary, config: TransportConfig | None = None, *,
                 n_jobs: int = 1, n_threads: int | None = 1, random_state=0,
                 **steps) -> None:
        base = TransportConfig() if config is None else config
        if steps:
            check_instance("config", base, TransportConfig)
            given = {g: steps.pop(g) for g in list(steps) if g in CONFIGS}
            if steps:  # the flat keywords of earlier releases, put into their steps
                given = fold_flat("ParameterTransport", given, steps, base=base.steps())
            base = dataclasses.replace(base, **given)
        self.atoms = atoms
        self.config = base
        self.n_jobs = n_jobs
        self.n_threads = n_threads
        self.random_state = random_state

    # the steps' configs, read through the one config object
    sectors = property(lambda self: self.config.sectors)
    ranking = property(lambda self: self.config.ranking)
    coupling = property(lambda self: self.config.coupling)
    hinge_map = property(lambda self: self.config.hinge_map)
    aggregator = property(lambda self: self.config.aggregator)
    keyframes = property(lambda self: self.config.keyframes)

    def __getattr__(self, name: str):
        # the flat attributes of earlier releases (pt.rank_keep is pt.ranking.rank_keep)
        group = FLAT.get(name)
        if group is None or "config" not in self.__dict__:
            # not one of them: the error of the normal lookup (a property's NotFittedError)
            return object.__getattribute__(self, name)
        warnings.warn(f"ParameterTransport.{name} is deprecated and will be removed in the next "
                      f"release; use .config.{group}.{name}", DeprecationWarning, stacklevel=2)
        return getattr(getattr(self.__dict__["config"], group), name)

    def __setattr__(self, name: str, value) -> None:
        # writing a flat attribute of earlier releases sets that field of its step
        group = FLAT.get(name)
        if group is not None and "config" in self.__dict__:
            warnings.warn(f"setting ParameterTransport.{name} is deprecated and will be removed "
                          f"in the next release; use set_params({group}__{name}=...)",
                          DeprecationWarning, stacklevel=2)
            cfg = self.__dict__["config"]
            step = dataclasses.replace(getattr(cfg, group), **{name: value})
            value, name = dataclasses.replace(cfg, **{group: step}), "config"
        object.__setattr__(self, name, value)

    def set_params(self, **params):
        """Set constructor parameters; a step's config is reached by its name too
        (``set_params(ranking=RankingConfig(...))``, ``set_params(ranking__rank_eps=1e-2)``
        are ``config__ranking...``)."""
        params = {(f"config__{k}" if k.split("__", 1)[0] in CONFIGS else k): v
                  for k, v in params.items()}
        return super().set_params(**params)

    # ------------------------------------------------------------------ setup
    def _setup(self) -> None:
        check_instance("atoms", self.atoms, AtomDictionary)
        self.atoms.check_nonempty()
        cfg = check_instance("config", self.config, TransportConfig)
        cfg.check()
        atoms = self.atoms
        n_jobs = check_int("n_jobs", self.n_jobs, minimum=1)
        self._threads = check_optional(check_int, "n_threads", self.n_threads, minimum=1)
        self._pool = ThreadPoolExecutor(max_workers=1) if n_jobs >= 2 else None
        self._rng = check_random_state(self.random_state)
        # per-scan draws: default_rng([seed, digest of the scan]), independent of the order
        self._seed = (int(self.random_state) if isinstance(self.random_state, (int, np.integer))
                      else int(self._rng.integers(2**63)))
        self._sectors = self.target_sectors(cfg.sectors, scale_m=atoms.scale_m,
                                            default_radius=atoms.radius)
        self._ranker = self.ranker(cfg.ranking, atoms, self._pair)
        self._coupler = self.coupler(cfg.coupling, atoms, rotations_of(self._ranker.rotations),
                                     free_dtype=cfg.ranking.check()["rank_dtype"])
        self._hinges = self.hinge_mapper(cfg.hinge_map, atoms)
        self._agg = self.kernel_aggregator.from_config(cfg.aggregator, atoms)
        self._keyframes = self.keyframe_rule(cfg.keyframes, self._sectors.radius)
        self.choices_: list[SectorChoice] = []
        self.adapt_ms_per_scan_: list[float] = []
        self.n_scans_ = 0
        self.n_transported_ = 0
        self.last_scan_map_ = empty_scan_kernels()
        self.stage_ms_: dict[str, float] = {"sectors": 0.0, "rank": 0.0, "hq": 0.0,
                                            "map": 0.0, "aggregate": 0.0}

    def prepare(self) -> ParameterTransport:
        """Reset and build every step now: the atoms' ranking subsamples and their
        self-maps (otherwise the self-maps are computed on first use, inside the first scans'
        timings)."""
        self._setup()
        with self._torch_scope():
            self._coupler.prepare()
        return self

    def _ready(self) -> None:
        if not hasattr(self, "_agg"):
            self._setup()

    # ------------------------------------------------------------------ the run
    @property
    def coupling_eps_(self) -> tuple[float, float]:
        self._check_set_up()
        return self._coupler.eps

    @property
    def ranking_stats_(self) -> dict:
        self._check_set_up()
        return self._ranker.stats

    @property
    def keyframe_stats_(self) -> dict:
        self._check_set_up()
        return self._keyframes.stats

    @property
    def stage_iters_(self) -> dict[str, int]:
        self._check_set_up()
        return {**self._ranker.iterations, **self._coupler.iterations}

    @property
    def aggregator_(self) -> KernelAggregator:
        """The aggregator of this run (step 5), e.g. for its :meth:`KernelAggregator.settings`."""
        self._check_set_up()
        return self._agg

    @property
    def radius_(self) -> float:
        """The sector and hinge-keeping radius of this run [m] (the atoms' where the config
        leaves it)."""
        self._check_set_up()
        return self._sectors.radius

    @property
    def fusion_cell_(self) -> float:
        """Side of the cells in which transported kernels are fused [m] (``delta``)."""
        return float(self.aggregator_.delta)

    def _check_set_up(self) -> None:
        if not hasattr(self, "_agg"):
            raise NotFittedError("this ParameterTransport is not set up yet; call prepare()")

    @property
    def unconverged_(self) -> dict[str, int]:
        """Solves of this run that did not converge: ``hq_unconverged``, ``rank_unconverged``."""
        self._check_set_up()
        return {"hq_unconverged": self._coupler.n_unconverged,
                "rank_unconverged": self._ranker.n_unconverged}

    def stats(self) -> dict:
        """The counters of this run: unconverged solves (``hq_unconverged``,
        ``rank_unconverged``), time per step (``stage_ms``), Sinkhorn iterations
        (``stage_iters``), the ranking's and the keyframes' statistics."""
        return {**self.unconverged_,
                "stage_ms": dict(self.stage_ms_), "stage_iters": self.stage_iters_,
                "ranking": dict(self._ranker.stats), "keyframes": dict(self._keyframes.stats)}

    def warn_unconverged(self, counts: dict | None = None) -> None:
        """A :class:`~potmap.errors.ConvergenceWarning` per kind of solve that did not
        converge in this run, or in ``counts`` (``{"hq_unconverged": n, "rank_unconverged":
        m}``, e.g. the totals of the transports of Dask workers) when given."""
        self._check_set_up()
        if counts is not None:
            self._coupler.n_unconverged = int(counts.get("hq_unconverged", 0))
            self._ranker.n_unconverged = int(counts.get("rank_unconverged", 0))
        for msg in (self._coupler.warning(), self._ranker.warning()):
            if msg is not None:
                warnings.warn(msg, ConvergenceWarning, stacklevel=3)

    def absorb(self, kernels: KernelMap, scan_index: int, time: float = 0.0
               ) -> ParameterTransport:
        """Aggregate one scan's kernels transported elsewhere (:meth:`transfer_scan`, e.g. on
        a Dask worker), as :meth:`partial_fit` aggregates its own."""
        self._ready()
        if not isinstance(kernels, KernelMap):
            raise ValidationError(f"kernels must be a KernelMap, got {type(kernels).__name__}")
        self._agg.add(kernels, scan=int(scan_index), time=float(time))
        return self

    # ------------------------------------------------------------------ fitting
    def fit(self, target: ScanSequence | list[Scan]) -> ParameterTransport:
        """Transfer into every scan of ``target`` (resetting any previous state)."""
        self._setup()
        map_scans(self, list(target))
        self.warn_unconverged()
        return self

    def partial_fit(self, scan: Scan, scan_index: int | None = None) -> ParameterTransport:
        """Transfer into one more scan and fuse its kernels into the map."""
        self._ready()
        if not isinstance(scan, Scan):
            raise ValidationError(f"target scans must be Scan objects, got {type(scan).__name__}")
        idx = self.n_scans_ if scan_index is None else int(scan_index)
        t0 = _time.perf_counter()
        km = None
        if not self._keyframes.skip(scan, self.n_transported_):
            km, choices = self._transfer_scan(scan, idx, keyframes=True)
        t1 = _time.perf_counter()
        self.n_scans_ += 1
        if km is None:   # not a keyframe, or (keyframe_unit="sector") no sector saw new space
            self.last_scan_map_ = empty_scan_kernels()
            self.adapt_ms_per_scan_.append((t1 - t0) * 1e3)
            return self
        self._agg.add(km, scan=idx, time=scan.time)
        t2 = _time.perf_counter()
        self.stage_ms_["aggregate"] += (t2 - t1) * 1e3
        self.adapt_ms_per_scan_.append((t2 - t0) * 1e3)
        self.choices_.extend(choices)
        self.last_scan_map_ = km
        self.n_transported_ += 1
        return self

    def transfer_scan(self, scan: Scan, scan_index: int = 0) -> KernelMap:
        """The kernels transported into one scan (world coordinates), without aggregating them
        and without keyframes.

        ``extra`` holds ``time``, ``scan``, ``sector``, ``atom`` and ``rotation`` per kernel.
        """
        self._ready()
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

    def predict_proba(self, X) -> np.ndarray:
        """``[P(free), P(occupied)]`` of the aggregated map at ``X``."""
        return self.kernel_map_.predict_proba(X)

    @property
    def adapt_ms_per_scan_median_(self) -> float:
        if not getattr(self, "adapt_ms_per_scan_", None):
            raise NotFittedError("no scan has been transferred yet")
        return float(np.median(self.adapt_ms_per_scan_))

    # ------------------------------------------------------------------ one scan
    def _transfer_scan(self, scan: Scan, scan_index: int, keyframes: bool = False
                       ) -> tuple[KernelMap | None, list[SectorChoice]]:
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
                            ) -> tuple[KernelMap | None, list[SectorChoice]]:
        """One scan through the steps; ``(None, [])`` when (``keyframes``, sector unit) no
        sector saw new space."""
        tick = _time.perf_counter()
        # the scan's draws depend on its content, not its index: identical scans give
        # identical kernels (and the same map as one of them, aggregate.py)
        rng = np.random.default_rng([self._seed, _digest(scan)])
        if scan.n_beams == 0:
            return empty_scan_kernels(), []   # a scan without beams adds nothing
        sectors = self._sectors.cut(scan, rng)                       # step 1
        if keyframes and sectors and self._keyframes.per_sector:
            sectors = self._keyframes.novel_sectors(sectors)
            if not sectors:
                self._tick("sectors", tick)
                return None, []
        tick = self._tick("sectors", tick)
        if not sectors:
            return empty_scan_kernels(), []
        for s in sectors:
            self._ranker.subsample(s)
        scores, d_hit, d_free = self._ranker.rank(sectors)           # step 2
        tick = self._tick("rank", tick)
        plan = self._ranker.choose(sectors, scores, d_hit, d_free)
        if not plan:
            return empty_scan_kernels(), []
        conv, merr, anchors = self._couple(sectors, plan)            # step 3
        tick = self._tick("hq", tick)
        km, choices = self._carry(scan, scan_index, sectors, plan, conv, merr, anchors)  # step 4
        self._tick("map", tick)
        return km, choices

    def _couple(self, sectors: list[dict], plan: list[tuple]):
        """Step 3 for every planned sector: HQ problems, one per sector, hits onto hits; a
        sector (or atom) without hits is transported on free points instead, with the
        free-point settings (hq_free_samples, hq_free_eps, hq_free_tol) in the free-point
        batch, so that its large free clouds neither pad the small hit problems of the batch
        nor need Newton-free f64 solves."""
        cp, c = self._coupler, self.config
        hit_jobs = [j for j, info in enumerate(plan) if info[6] == "hits"]
        src = [cp.rotate(cp.hq_hits[plan[j][1]], plan[j][2]) for j in hit_jobs]
        tgt = [_subsample(sectors[plan[j][0]]["hits"], c.coupling.hq_samples) for j in hit_jobs]
        # free-point problems: the free-only sectors, and (oos_points="all") the free points
        # of the hit sectors, whose hinges then follow their nearest sample of either class
        free_jobs = [j for j, info in enumerate(plan) if info[6] == "free"]
        if c.hinge_map.oos_points == "all":
            free_jobs += [j for j in hit_jobs if sectors[plan[j][0]]["free"].shape[0]
                          and self._ranker.has_free[plan[j][1]]]
        fs = [cp.rotate(cp.hq_free[plan[j][1]], plan[j][2]) for j in free_jobs]
        ft = [_subsample(sectors[plan[j][0]]["free"], c.coupling.hq_free_samples)
              for j in free_jobs]
        hq_out, free_out = self._pair(
            (lambda: cp.solve("hits", src, tgt)) if hit_jobs else (lambda: None),
            (lambda: cp.solve("free", fs, ft)) if free_jobs else (lambda: None))
        conv = np.ones(len(plan), dtype=bool)
        merr = np.zeros(len(plan))
        anchors: list = [None] * len(plan)
        if hq_out is not None:
            T, c_h, e_h = hq_out
            for q, j in enumerate(hit_jobs):
                anchors[j] = (src[q], cp.debiased("hits", src[q], T[q], plan[j][1], plan[j][2]))
                conv[j], merr[j] = c_h[q], e_h[q]
        if free_out is not None:
            Tf, conv_f, e_f = free_out
            for q, j in enumerate(free_jobs):
                Tq = cp.debiased("free", fs[q], Tf[q], plan[j][1], plan[j][2])
                if anchors[j] is None:  # a free-only sector
                    anchors[j] = (fs[q], Tq)
                    conv[j], merr[j] = conv_f[q], e_f[q]
                else:
                    Xs0, T0 = anchors[j]
                    anchors[j] = (np.vstack([Xs0, fs[q]]), np.vstack([T0, Tq]))
        return conv, merr, anchors

    def _carry(self, scan: Scan, scan_index: int, sectors, plan, conv, merr, anchors
               ) -> tuple[KernelMap, list[SectorChoice]]:
        """Step 4: each sector's atom hinges moved, those near the sensor kept, widths and
        weights carried; the scan's kernels in world coordinates."""
        ls = self.atoms.scale_m
        r2 = self._sectors.radius ** 2
        rot = self._ranker.rotations
        scan_hits = scan.hits()
        parts: dict[str, list] = {k: [] for k in ("h", "g", "m", "v", "sec", "atom", "rot")}
        choices = []
        for j, (i, a, r, score, dh, dfr, used) in enumerate(plan):
            s = sectors[i]
            atom = self.atoms[a]
            H = self._coupler.rotate(atom.hinges, r)
            if H.shape[0]:
                Hm, keep = self._hinges.move(H, *anchors[j])
                Hw = _denormalise(Hm, s["c"], s["psi"], ls)
                d = Hw - scan.pose[:2]
                keep &= (d * d).sum(1) <= r2
            else:
                Hw, keep = np.zeros((0, 2)), np.zeros(0, dtype=bool)
            nk = int(keep.sum())
            parts["h"].append(Hw[keep])
            parts["g"].append(atom.gammas[keep])
            parts["m"].append(self._hinges.weights(a, keep, Hw[keep], scan_hits, s["world"]))
            parts["v"].append(atom.weight_var[keep])
            parts["sec"].append(np.full(nk, s["k"]))
            parts["atom"].append(np.full(nk, a))
            parts["rot"].append(np.full(nk, rot[r]))
            choices.append(SectorChoice(scan_index, s["k"], a, float(rot[r]), score, dh, dfr,
                                        nk, bool(conv[j]), float(merr[j]), used))
        cat = {k: np.concatenate(v) for k, v in parts.items()}
        m = cat["h"].shape[0]
        km = KernelMap(cat["h"].reshape(-1, 2), cat["g"], cat["m"], cat["v"],
                       extra={"time": np.full(m, scan.time), "scan": np.full(m, scan_index),
                              "sector": cat["sec"], "atom": cat["atom"],
                              "rotation": cat["rot"]})
        return km, choices

    def move_hinges(self, atom: int, hits, free=None) -> tuple[np.ndarray, np.ndarray]:
        """Atom ``atom``'s hinges moved onto target points, as a sector's transport moves them
        (steps 3 and 4: the hit and free-point couplings, debiased, and the out-of-sample map).

        ``hits`` and ``free`` (``(n, 2)``, metres) are in the atom's own frame: its points are
        ``atom.hits * atom.scale_m`` there (origin at their centroid, x along the middle of
        the sector). Returns the moved hinges ``(k, 2)`` in that frame (metres) and which are
        within ``anchor_radius`` of a transported sample (the ones a transfer keeps). A
        coupling that does not converge emits :class:`~potmap.errors.ConvergenceWarning`.

        Examples
        --------
        >>> pt = ParameterTransport(atoms).prepare()                   # doctest: +SKIP
        >>> a = atoms[0]; shift = np.array([0.3, 0.0])                 # doctest: +SKIP
        >>> H, keep = pt.move_hinges(0, a.hits * a.scale_m + shift,
        ...                          a.free * a.scale_m + shift)        # doctest: +SKIP
        """
        self._ready()
        cp, ls = self._coupler, self.atoms.scale_m
        a = check_int("atom", atom, minimum=0)
        if a >= len(self.atoms):
            raise ValidationError(f"atom must be in [0, {len(self.atoms)}), got {atom!r}")
        Y = {k: check_points(k, np.zeros((0, 2)) if v is None else v) / ls
             for k, v in (("hits", hits), ("free", free))}
        r = (len(self._ranker.rotations) - 1) // 2  # rotation 0 (default_rotations)
        with self._torch_scope():
            Xs, Ts = cp.anchors(a, r, Y["hits"], Y["free"],
                                hits_only=self.config.hinge_map.oos_points == "hits")
        H = self.atoms[a].hinges
        if not H.shape[0]:
            return np.zeros((0, 2)), np.zeros(0, dtype=bool)
        Hm, keep = self._hinges.move(H, Xs, Ts)
        return Hm * ls, keep

    # ------------------------------------------------------------------ helpers
    def _pair(self, first, second):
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


def empty_scan_kernels() -> KernelMap:
    """The kernels of a scan that adds none (with the per-kernel ``extra`` of a scan's)."""
    z = np.zeros(0)
    return KernelMap(np.zeros((0, 2)), z, z, z, extra={
        "time": z, "scan": z, "sector": z, "atom": z, "rotation": z})
