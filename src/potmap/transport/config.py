"""The settings of :class:`~potmap.transport.pot.ParameterTransport`: one config per step.

Each step of a transfer (module docstring of :mod:`potmap.transport.pot`) has its own small
frozen dataclass, and :class:`TransportConfig` holds one of each: the one config object of a
:class:`~potmap.transport.pot.ParameterTransport` (``ParameterTransport(atoms, config)``; a
step's config can also be given by its name, ``ParameterTransport(atoms, ranking=...)``):

============================  ==========================  =====================================
field of TransportConfig      class                       step
============================  ==========================  =====================================
``sectors``                   :class:`SectorConfig`       1, the target scan cut into sectors
``ranking``                   :class:`RankingConfig`      2, which atom x rotation serves a sector
``coupling``                  :class:`CouplingConfig`     3, the high-quality transport
``hinge_map``                 :class:`HingeMapConfig`     4, how the transport moves the hinges
                                                          and carries the weights
``aggregator``                :class:`AggregatorConfig`   5, the scans' kernels into one map
``keyframes``                 :class:`KeyframeConfig`     which scans are transported at all
============================  ==========================  =====================================

Every field keeps the name of the flat keyword it replaces (``rank_eps`` is
``RankingConfig.rank_eps``), so the deprecated flat spelling ``ParameterTransport(atoms,
rank_eps=1e-2)`` maps onto exactly one field (:func:`fold_flat`). The configs are checked once,
when the transport is set up (:meth:`check`), with the field named as ``ranking.rank_eps``; they
turn into JSON and back (:meth:`to_dict`, :meth:`from_dict`, torch dtypes as their names).

Examples
--------
>>> r = RankingConfig(rank_keep=4)
>>> r.rank_keep, r.rank_hits
(4, 200)
>>> RankingConfig.from_dict(r.to_dict()) == r
True
>>> r.to_dict()["rank_dtype"]
'float32'
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from typing import Any, ClassVar

import torch

from .._config import ConfigBase
from .._validation import (
    check_fraction,
    check_in,
    check_int,
    check_optional,
    check_positive,
)
from ..data.sampling import DEFAULT_FREE_DENSITY
from ..errors import ValidationError
from .aggregate import AGGREGATIONS
from .calibrate import CALIBRATIONS
from .displacement import OOS_MAPS
from .eps import AUTO_EPS_FACTOR, EPS_UNITS, LEGACY_HQ_EPS, _check_eps_value, auto_eps

__all__ = ["AggregatorConfig", "CouplingConfig", "HingeMapConfig", "KeyframeConfig",
           "RankReuse", "RankingConfig", "SectorConfig", "TransportConfig", "CONFIGS", "FLAT",
           "AUTO_EPS_FACTOR", "EPS_UNITS", "LEGACY_HQ_EPS", "auto_eps", "legacy_coupling"]

_DTYPES = {"float32": torch.float32, "float64": torch.float64}


class _Config(ConfigBase):
    """What every config of the transport has (:class:`potmap._config.ConfigBase`), with torch
    dtypes as ``"float32"`` / ``"float64"`` and :class:`RankReuse` as a dict in JSON."""

    @classmethod
    def _encode(cls, name: str, value: Any) -> Any:
        if isinstance(value, torch.dtype):
            return str(value).removeprefix("torch.")
        if isinstance(value, RankReuse):
            return asdict(value)
        return super()._encode(name, value)

    @classmethod
    def _decode(cls, name: str, value: Any) -> Any:
        if name.endswith("dtype") and isinstance(value, str):
            return _DTYPES.get(value, value)
        if name == "rank_reuse" and isinstance(value, dict):
            return RankReuse(**value)
        return value

    def _dtype(self, field: str) -> torch.dtype:
        v = getattr(self, field)
        v = _DTYPES.get(v, v) if isinstance(v, str) else v
        if v not in _DTYPES.values():
            raise ValidationError(f"{self._name(field)} must be one of torch.float32, "
                                  f"torch.float64 (or their names), got {getattr(self, field)!r}")
        return v

    def check(self) -> dict[str, Any]:
        """The checked values (by field name); a bad one raises naming ``group.field``."""
        raise NotImplementedError


@dataclass(frozen=True)
class SectorConfig(_Config):
    """Step 1: the target scan cut into sectors, normalised like the atoms.

    Parameters
    ----------
    n_sectors : int, default 5
        Sectors per scan (72 deg each).
    radius : float, optional
        Sector radius and hinge-keeping radius in metres (default: the atoms' radius, 20 m).
    free_density : float
        Free points per metre sampled along the target beams.

    Examples
    --------
    >>> SectorConfig(n_sectors=4).check()["n_sectors"]
    4
    """

    group: ClassVar[str] = "sectors"

    n_sectors: int = 5
    radius: float | None = None
    free_density: float = DEFAULT_FREE_DENSITY

    def check(self) -> dict[str, Any]:
        n = self._name
        return dict(n_sectors=check_int(n("n_sectors"), self.n_sectors, minimum=1),
                    radius=check_optional(check_positive, n("radius"), self.radius),
                    free_density=check_positive(n("free_density"), self.free_density))


@dataclass(frozen=True)
class RankReuse:
    """Incremental ranking: re-score each sector's previous best candidates only.

    Consecutive scans overlap, so a sector's best atom x rotation rarely changes. With this
    setting, a scan whose every sector was fully ranked before is scored on the
    ``candidates`` best candidates of that sector's last full ranking (with the same cost
    divisors, so the scores mean what they meant then); the full ranking runs again every
    ``refresh`` scans, for a scan with a sector seen for the first time, and when a sector's
    best re-scored score exceeds its last full best by more than the factor ``degrade``.
    ``ParameterTransport.ranking_stats_`` counts the rankings run in full (``full``) and
    re-scored (``reused``), and the fallbacks to the full ranking on degradation
    (``degraded``) and for a sector without a previous full ranking (``new_sector``, the
    first scan's included).

    Parameters
    ----------
    candidates : int, default 3
        Candidates re-scored per sector (at least 1).
    refresh : int, default 10
        A full ranking at least every ``refresh`` scans (1: always the full ranking).
    degrade : float, default 2.0
        A re-scored best score above ``degrade`` x the last full best triggers the full ranking
        (at least 1).

    Examples
    --------
    >>> RankReuse(candidates=2).refresh
    10
    """

    candidates: int = 3
    refresh: int = 10
    degrade: float = 2.0

    def validated(self, name: str = "rank_reuse") -> RankReuse:
        """This setting, checked (clear errors naming ``name.field``)."""
        c = check_int(f"{name}.candidates", self.candidates, minimum=1)
        r = check_int(f"{name}.refresh", self.refresh, minimum=1)
        d = check_positive(f"{name}.degrade", self.degrade)
        if d < 1.0:
            raise ValidationError(
                f"{name}.degrade must be >= 1 (a factor on the last full best score), got "
                f"{self.degrade!r}")
        return RankReuse(c, r, float(d))


@dataclass(frozen=True)
class RankingConfig(_Config):
    """Step 2: score every atom x rotation against a sector and keep the best.

    Parameters
    ----------
    n_rotations : int, default 9
        Rotations tried per atom (40 deg apart, about its hit centroid).
    rank_hits, rank_free : int, default 200 and 50
        Subsample sizes of the ranking solves (the authors').
    rank_keep : int or None, default 8
        Successive halving: every candidate is first scored with the hit subsamples cut to
        ``rank_coarse_hits`` points (free points at full size), and only the ``rank_keep``
        best per sector are solved again at full size. None (or at least the number of
        candidates) solves every candidate at full size (the authors' ranking); see
        ``docs/transport.md`` for its agreement with the full ranking and the time it saves.
    rank_coarse_hits : int, default 24
        Hit points per side in the first round (a nested, fixed subsample of the full one).
    rank_eps : float, default 0.005
        Ranking regularisation, in squared normalised units: the cost is the squared distance
        between points in metres / ``scale_m`` (1/50), not normalised per problem, so this is
        an absolute eps of ``rank_eps * scale_m**2`` = 12.5 m^2 at the default 50 m (the
        authors' value; a coarse matching that only has to rank candidates).
    tol : float, default 1e-3
        L1 marginal error of the ranking solves (their decisions are identical to those at
        1e-9 on town1 -> town2, costs within 3e-4 relative; ``docs/transport.md``).
    rank_max_iter : int, default 1000
        Iterations of a ranking solve.
    rank_dtype : torch dtype, default float32
        Precision of the ranking solves and of the free-point solves of ``oos_points="all"``
        (half the memory traffic; same decisions).
    warm_start : bool, default False
        Start each ranking solve from the previous scan's atom-side potentials of the same
        (sector, atom, rotation): about 20 % fewer iterations, but the extra half-step costs
        about as much on 360-beam scans, hence off. It makes a scan depend on the previous one
        (refused by :func:`~potmap.transport.transfer` and ``distributed_transfer``;
        ``ParameterTransport.fit`` runs it).
    rank_reuse : RankReuse or None, default None
        Incremental ranking (:class:`RankReuse`): re-score each sector's previous best
        candidates instead of every atom x rotation, with a full ranking every ``refresh``
        scans or when the score degrades. Like ``warm_start`` it makes a scan depend on the
        ones before it (refused by ``transfer()`` and ``distributed_transfer``). None ranks
        every scan in full;
        ``docs/transport.md`` reports its agreement with the full ranking, AUC and time.

    Examples
    --------
    >>> RankingConfig(rank_keep=None).check()["rank_keep"] is None
    True
    """

    group: ClassVar[str] = "ranking"

    n_rotations: int = 9
    rank_hits: int = 200
    rank_free: int = 50
    rank_keep: int | None = 8
    rank_coarse_hits: int = 24
    rank_eps: float = 5e-3
    tol: float = 1e-3
    rank_max_iter: int = 1000
    rank_dtype: torch.dtype = torch.float32
    warm_start: bool = False
    rank_reuse: RankReuse | None = None

    def check(self) -> dict[str, Any]:
        n = self._name
        return dict(
            n_rotations=check_int(n("n_rotations"), self.n_rotations, minimum=1),
            rank_hits=check_int(n("rank_hits"), self.rank_hits, minimum=1),
            rank_free=check_int(n("rank_free"), self.rank_free, minimum=1),
            rank_keep=check_optional(check_int, n("rank_keep"), self.rank_keep, minimum=1),
            rank_coarse_hits=check_int(n("rank_coarse_hits"), self.rank_coarse_hits, minimum=1),
            rank_eps=check_positive(n("rank_eps"), self.rank_eps),
            tol=check_positive(n("tol"), self.tol),
            rank_max_iter=check_int(n("rank_max_iter"), self.rank_max_iter, minimum=1),
            rank_dtype=self._dtype("rank_dtype"),
            warm_start=bool(self.warm_start),
            rank_reuse=_check_reuse(n("rank_reuse"), self.rank_reuse),
        )


def _check_reuse(name: str, value) -> RankReuse | None:
    if value is None:
        return None
    if not isinstance(value, RankReuse):
        raise ValidationError(
            f"{name} must be None or a RankReuse(candidates=, refresh=, degrade=), got {value!r}")
    return value.validated(name)


@dataclass(frozen=True)
class CouplingConfig(_Config):
    """Step 3: the high-quality transport of the chosen atom onto its sector.

    The coupling's entropic regularisation eps is in **squared metres** of the squared
    Euclidean cost between the points (``eps_units="m2"``): the entropic plan spreads each
    point's mass over a Gaussian neighbourhood of variance ``eps / 2``, so the barycentric map
    smooths the displacement field over about ``sqrt(eps)`` metres, whatever the size of the
    sector. ``"auto"`` ties it to the width of the kernels it moves.

    Parameters
    ----------
    hq_samples : int, default 1500
        Hit points per side (the authors').
    hq_eps : "auto" or float, default "auto"
        Regularisation of the hit solves, m^2. ``"auto"``: ``(AUTO_EPS_FACTOR x median kernel
        lengthscale of the dictionary)^2`` (:meth:`eps_for`, :func:`auto_eps`), chosen by the
        displacement error of known rigid motions on the dev logs (``docs/transport.md``). A
        number is an explicit eps in m^2.
    hq_tol : float, default 1e-7
        L1 marginal error (the authors' tolerance; reached by Sinkhorn followed by
        Sinkhorn-Newton polishing, :mod:`~potmap.transport.sinkhorn`).
    hq_max_iter : int, default 2000
        Iterations at the final eps (eps-scaling levels come on top).
    hq_free_samples : int, default 200
        Free points per side of the free-point solves (free-only sectors, and the free points
        of ``oos_points="all"``), solved in their own batch.
    hq_free_eps : "auto", float or None, default None
        Their regularisation, in the same units (None: the same as ``hq_eps``).
    hq_free_tol : float, default 1e-2
        Their L1 marginal error (too large for Newton polishing; 1e-2 gives the maps of 1e-3
        in fewer iterations, ``docs/architecture.md``).
    dtype : torch dtype, default float64
        Precision of the hit solves.
    debias : bool, default True
        Move hinges by ``T_st(x) - T_ss(x)`` instead of ``T_st(x) - x``: the entropic
        barycentric map of a cloud onto itself pulls points towards their local mean by about
        ``sqrt(eps)``; subtracting each atom's self-map (computed once per dictionary) leaves
        the hinges exactly in place for an identical target.
    eps_units : {"m2", "max-cost"}, default "m2"
        The units of ``hq_eps`` and ``hq_free_eps``: squared metres, or ``"max-cost"``, the
        meaning of earlier releases: a fraction of each problem's largest squared distance
        (the cost divided by its maximum, the authors' ``norm="max"``; there the default was
        :data:`LEGACY_HQ_EPS` = 2e-3, about 0.01-0.6 m^2 on the dev logs' sectors). Settings
        saved before this field existed are read with ``"max-cost"`` (:meth:`from_dict`,
        :func:`settings_from_json`).

    Examples
    --------
    >>> c = CouplingConfig(hq_samples=400).check()
    >>> c["hq_samples"], c["hq_eps"], c["hq_free_eps"]
    (400, 'auto', 'auto')
    >>> CouplingConfig(hq_eps=0.01).check()["hq_eps"]
    0.01
    """

    group: ClassVar[str] = "coupling"

    hq_samples: int = 1500
    hq_eps: float | str = "auto"
    hq_tol: float = 1e-7
    hq_max_iter: int = 2000
    hq_free_samples: int = 200
    hq_free_eps: float | str | None = None
    hq_free_tol: float = 1e-2
    dtype: torch.dtype = torch.float64
    debias: bool = True
    eps_units: str = "m2"

    def check(self) -> dict[str, Any]:
        n = self._name
        units = check_in(n("eps_units"), self.eps_units, EPS_UNITS)
        eps = _check_eps_value(n("hq_eps"), self.hq_eps, units)
        return dict(
            hq_samples=check_int(n("hq_samples"), self.hq_samples, minimum=1),
            hq_eps=eps,
            hq_tol=check_positive(n("hq_tol"), self.hq_tol),
            hq_max_iter=check_int(n("hq_max_iter"), self.hq_max_iter, minimum=1),
            hq_free_samples=check_int(n("hq_free_samples"), self.hq_free_samples, minimum=1),
            hq_free_eps=(eps if self.hq_free_eps is None
                         else _check_eps_value(n("hq_free_eps"), self.hq_free_eps, units)),
            hq_free_tol=check_positive(n("hq_free_tol"), self.hq_free_tol),
            dtype=self._dtype("dtype"),
            debias=bool(self.debias),
            eps_units=units,
        )

    def eps_for(self, atoms) -> tuple[float, float]:
        """The eps of the hit and of the free-point solves for ``atoms`` (an
        :class:`~potmap.transport.atoms.AtomDictionary`), in :attr:`eps_units`: ``"auto"``
        resolved with the dictionary's median kernel lengthscale (:func:`auto_eps`).

        Examples
        --------
        >>> class Atoms:  # anything with a median_lengthscale in metres
        ...     median_lengthscale = 0.15
        >>> [round(e, 6) for e in CouplingConfig().eps_for(Atoms())]
        [0.0225, 0.0225]
        >>> CouplingConfig(hq_eps=0.01, hq_free_eps=0.04).eps_for(Atoms())
        (0.01, 0.04)
        """
        c = self.check()
        if "auto" not in (c["hq_eps"], c["hq_free_eps"]):
            return c["hq_eps"], c["hq_free_eps"]
        try:
            ls = atoms.median_lengthscale
        except ValidationError as exc:
            raise ValidationError(f"{self._name('hq_eps')}='auto' needs kernels to take their "
                                  f"width from ({exc}); give an eps in m^2 instead") from None
        auto = auto_eps(ls)
        return tuple(auto if e == "auto" else e for e in (c["hq_eps"], c["hq_free_eps"]))

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CouplingConfig:
        """The config of :meth:`to_dict`'s dict. A dict without ``eps_units`` that names an
        eps was written by an earlier release, where eps was relative to each problem's
        largest cost: it is read so (``eps_units="max-cost"``, see :func:`legacy_coupling`).

        Examples
        --------
        >>> CouplingConfig.from_dict({"hq_eps": 0.002}).eps_units
        'max-cost'
        >>> CouplingConfig.from_dict({"hq_samples": 400}).hq_eps
        'auto'
        """
        cfg = super().from_dict(d)
        if "eps_units" not in d and ("hq_eps" in d or "hq_free_eps" in d):
            return legacy_coupling(cfg)
        return cfg


def legacy_coupling(cfg: CouplingConfig | None = None) -> CouplingConfig:
    """``cfg`` (default: the class default) as settings of earlier releases meant it: eps
    relative to each problem's largest cost (``eps_units="max-cost"``), an ``"auto"`` eps
    (what those releases did not have) their default :data:`LEGACY_HQ_EPS`.

    Examples
    --------
    >>> c = legacy_coupling()
    >>> c.hq_eps, c.hq_free_eps, c.eps_units
    (0.002, None, 'max-cost')
    """
    cfg = CouplingConfig() if cfg is None else cfg
    if cfg.eps_units == "max-cost":
        return cfg
    def old(v):
        return LEGACY_HQ_EPS if isinstance(v, str) and v == "auto" else v
    return replace(cfg, hq_eps=old(cfg.hq_eps), hq_free_eps=old(cfg.hq_free_eps),
                   eps_units="max-cost")


@dataclass(frozen=True)
class HingeMapConfig(_Config):
    """Step 4: how the transported samples move the atom's hinges.

    Parameters
    ----------
    oos_map : {"ferradans", "knn"}, default "ferradans"
        Out-of-sample map of the barycentric displacements: a hinge takes its nearest source
        sample's displacement (the authors' choice), or a k-nearest-neighbour average.
    oos_points : {"all", "hits"}, default "all"
        Which samples move the hinges: ``"hits"`` (the authors) or ``"all"`` (free points are
        transported too, by a second batched solve, and each hinge follows its nearest sample
        of either class; better maps, ``docs/architecture.md``).
    anchor_radius : float or None, default 1.0
        Keep only hinges within this many metres of a transported source sample (a hinge no
        sample constrains moves arbitrarily). None keeps all (the authors).
    calibrate : {None, "walls", "self", "both"}, default None
        Shrink the carried weight means by how well they matched (:mod:`~potmap.transport.
        calibrate`): ``"walls"`` per wall kernel, by its distance to the nearest target hit;
        ``"self"`` per sector, by the factor that best fits the sector's own points. Off by
        default: on csail (dev) both raised POT's AUC or NLL, not both (``docs/transport.md``).

    Examples
    --------
    >>> HingeMapConfig(anchor_radius=None).check()["anchor_radius"] is None
    True
    """

    group: ClassVar[str] = "hinge_map"

    oos_map: str = "ferradans"
    oos_points: str = "all"
    anchor_radius: float | None = 1.0
    calibrate: str | None = None

    def check(self) -> dict[str, Any]:
        n = self._name
        return dict(oos_map=check_in(n("oos_map"), self.oos_map, OOS_MAPS),
                    oos_points=check_in(n("oos_points"), self.oos_points, ("hits", "all")),
                    anchor_radius=check_optional(check_positive, n("anchor_radius"),
                                                 self.anchor_radius, strict=False),
                    calibrate=check_in(n("calibrate"), self.calibrate, CALIBRATIONS))


@dataclass(frozen=True)
class AggregatorConfig(_Config):
    """Step 5: every scan's transported kernels into one map
    (:class:`~potmap.transport.aggregate.KernelAggregator`).

    Parameters
    ----------
    aggregation : {"fuse", "concat"}, default "fuse"
        Fuse the kernels that share a cell, or keep every one (parity with the authors).
    delta : float, optional
        Fusion cell size (m). Default: the median distance between neighbouring source hinges
        (:func:`~potmap.transport.aggregate.default_delta`), so that overlapping scans'
        jittered copies of one source kernel share a cell (``docs/transport.md``).
    precision : {"average", "sum"}, default "average"
        How fused weight variances combine.
    window : int, optional
        Sliding window (scans) of the instantaneous map.

    Examples
    --------
    >>> AggregatorConfig(window=3).check()["window"]
    3
    """

    group: ClassVar[str] = "aggregator"

    aggregation: str = "fuse"
    delta: float | None = None
    precision: str = "average"
    window: int | None = None

    def check(self) -> dict[str, Any]:
        n = self._name
        return dict(aggregation=check_in(n("aggregation"), self.aggregation, AGGREGATIONS),
                    delta=check_optional(check_positive, n("delta"), self.delta),
                    precision=check_in(n("precision"), self.precision, ("average", "sum")),
                    window=check_optional(check_int, n("window"), self.window, minimum=1))


@dataclass(frozen=True)
class KeyframeConfig(_Config):
    """Which scans are transported (:mod:`~potmap.transport.keyframes`).

    Parameters
    ----------
    keyframe_novelty : float in [0, 1] or None, default None
        Transport only scans with at least this fraction of their hits (within the sector
        radius) in ``keyframe_cell`` cells no transported scan covered; the others cost a
        lookup and add nothing. None: every scan. Whether a scan is transported depends on the
        scans before it, through their hits only: ``transfer()`` and ``distributed_transfer``
        decide it in the client, in scan order (keyframes by sector are refused there).
    keyframe_cell : float, default 1.0
        Cell size (m) of the coverage grid.
    keyframe_unit : {"scan", "sector"}, default "scan"
        What the novelty rule keeps or drops: a whole scan (the fraction is over all its hits
        within the sector radius), or each sector of a scan on its own (the fraction over the
        sector's hits, or its free points where it has no hits): a scan that sees new space in
        one sector transports that sector only, and a scan none of whose sectors is novel is
        not transported.

    Examples
    --------
    >>> KeyframeConfig(keyframe_novelty=0.5).check()
    {'keyframe_novelty': 0.5, 'keyframe_cell': 1.0, 'keyframe_unit': 'scan'}
    """

    group: ClassVar[str] = "keyframes"

    keyframe_novelty: float | None = None
    keyframe_cell: float = 1.0
    keyframe_unit: str = "scan"

    def check(self) -> dict[str, Any]:
        n = self._name
        return dict(keyframe_novelty=check_optional(check_fraction, n("keyframe_novelty"),
                                                    self.keyframe_novelty),
                    keyframe_cell=check_positive(n("keyframe_cell"), self.keyframe_cell),
                    keyframe_unit=check_in(n("keyframe_unit"), self.keyframe_unit,
                                           KEYFRAME_UNITS))


#: what :class:`KeyframeConfig`'s novelty rule keeps or drops
KEYFRAME_UNITS = ("scan", "sector")

#: the steps' configs by their name (the field of TransportConfig, the keyword of
#: ParameterTransport that gives one of them)
CONFIGS: dict[str, type] = {c.group: c for c in (SectorConfig, RankingConfig, CouplingConfig,
                                                 HingeMapConfig, AggregatorConfig,
                                                 KeyframeConfig)}
#: the flat keywords of earlier releases -> the step whose field each one is (rank_reuse,
#: eps_units and keyframe_unit came with the configs, so they have no flat spelling)
_NOT_FLAT = ("rank_reuse", "eps_units", "keyframe_unit")
FLAT: dict[str, str] = {f.name: g for g, c in CONFIGS.items() for f in fields(c)
                        if f.name not in _NOT_FLAT}


@dataclass(frozen=True)
class TransportConfig:
    """Every setting of a transfer: one config per step (the one config object of
    :class:`~potmap.transport.pot.ParameterTransport`).

    Parameters
    ----------
    sectors : SectorConfig
    ranking : RankingConfig
    coupling : CouplingConfig
    hinge_map : HingeMapConfig
    aggregator : AggregatorConfig
    keyframes : KeyframeConfig

    Examples
    --------
    >>> c = TransportConfig(ranking=RankingConfig(rank_keep=4))
    >>> c.ranking.rank_keep, c.sectors.n_sectors
    (4, 5)
    >>> TransportConfig.from_dict(c.to_dict()) == c
    True
    >>> c.flat()["rank_keep"]
    4
    """

    sectors: SectorConfig = SectorConfig()
    ranking: RankingConfig = RankingConfig()
    coupling: CouplingConfig = CouplingConfig()
    hinge_map: HingeMapConfig = HingeMapConfig()
    aggregator: AggregatorConfig = AggregatorConfig()
    keyframes: KeyframeConfig = KeyframeConfig()

    def check(self) -> dict[str, Any]:
        """Every step's checked values by field name (a bad one raises naming
        ``step.field``; a step that is not its config class raises too)."""
        out: dict[str, Any] = {}
        for group, cls in CONFIGS.items():
            cfg = getattr(self, group)
            if not isinstance(cfg, cls):
                raise ValidationError(f"{group} must be a {cls.__name__}, got "
                                      f"{type(cfg).__name__}")
            out.update(cfg.check())
        return out

    def steps(self) -> dict[str, Any]:
        """The steps' configs by name."""
        return {g: getattr(self, g) for g in CONFIGS}

    def flat(self) -> dict[str, Any]:
        """Every field by its own name (the names are unique across the steps)."""
        return {f.name: getattr(c, f.name) for c in self.steps().values()
                for f in fields(c)}

    def to_dict(self) -> dict[str, dict[str, Any]]:
        """JSON-able: ``{step: fields}``."""
        return {g: c.to_dict() for g, c in self.steps().items()}

    @classmethod
    def from_dict(cls, d: dict[str, dict[str, Any]]) -> TransportConfig:
        """The config of :meth:`to_dict`'s dict (steps left out keep their defaults)."""
        unknown = sorted(set(d) - set(CONFIGS))
        if unknown:
            raise ValidationError(f"unknown transport steps {unknown}; allowed: "
                                  f"{sorted(CONFIGS)}")
        return cls(**{g: CONFIGS[g].from_dict(v) for g, v in d.items()})


