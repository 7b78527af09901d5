"""The settings of :class:`~potmap.transport.transfer.ParameterTransport`, one object per step.

Each step of a transfer (module docstring of :mod:`potmap.transport.transfer`) has its own small
frozen dataclass; ``ParameterTransport`` keeps only the settings of the whole run (sectors,
threads, seed, calibration) as keywords of its own:

============================  ==========================  =====================================
keyword of ParameterTransport class                       step
============================  ==========================  =====================================
``ranking``                   :class:`RankingConfig`      2, which atom x rotation serves a sector
``coupling``                  :class:`CouplingConfig`     3, the high-quality transport
``hinge_map``                 :class:`HingeMapConfig`     4, how the transport moves the hinges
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

import warnings
from dataclasses import asdict, dataclass, fields, replace
from typing import Any, ClassVar

import numpy as np
import torch

from .._validation import (
    check_fraction,
    check_in,
    check_int,
    check_optional,
    check_positive,
)
from ..errors import ValidationError
from .aggregate import AGGREGATIONS
from .mapping import OOS_MAPS

__all__ = ["AggregatorConfig", "CouplingConfig", "HingeMapConfig", "KeyframeConfig",
           "RankReuse", "RankingConfig", "CONFIGS", "fold_flat", "settings_from_json", "settings_to_json",
           "AUTO_EPS_FACTOR", "EPS_UNITS", "LEGACY_HQ_EPS", "auto_eps", "legacy_coupling"]

_DTYPES = {"float32": torch.float32, "float64": torch.float64}


class _Config:
    """What every config has: a name (the keyword of ParameterTransport), JSON, checks."""

    group: ClassVar[str] = ""

    def to_dict(self) -> dict[str, Any]:
        """The fields as a JSON-able dict (torch dtypes as ``"float32"`` / ``"float64"``)."""
        out = {}
        for f in fields(self):  # type: ignore[arg-type]
            v = getattr(self, f.name)
            if isinstance(v, torch.dtype):
                v = str(v).removeprefix("torch.")
            elif isinstance(v, RankReuse):
                v = asdict(v)
            elif isinstance(v, np.generic):  # numpy scalars (np.int64(4)) as plain numbers
                v = v.item()
            out[f.name] = v
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any]):
        """The config of :meth:`to_dict`'s dict (unknown names raise ``ValidationError``)."""
        names = {f.name for f in fields(cls)}  # type: ignore[arg-type]
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValidationError(f"unknown {cls.group} settings {unknown}; allowed: "
                                  f"{sorted(names)}")
        def value(k, v):
            if k.endswith("dtype") and isinstance(v, str):
                return _DTYPES.get(v, v)
            if k == "rank_reuse" and isinstance(v, dict):
                return RankReuse(**v)
            return v

        return cls(**{k: value(k, v) for k, v in d.items()})

    def _name(self, field: str) -> str:
        return f"{self.group}.{field}"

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
        (refused by :func:`~potmap.mapping.distributed.distributed_transfer`).
    rank_reuse : RankReuse or None, default None
        Incremental ranking (:class:`RankReuse`): re-score each sector's previous best
        candidates instead of every atom x rotation, with a full ranking every ``refresh``
        scans or when the score degrades. Like ``warm_start`` it makes a scan depend on the
        ones before it (refused by ``distributed_transfer``). None ranks every scan in full;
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


#: ``hq_eps="auto"``: eps = (AUTO_EPS_FACTOR x the dictionary's median kernel lengthscale)^2
#: in m^2 (:meth:`CouplingConfig.eps_for`; chosen on the dev logs, ``docs/transport.md``)
AUTO_EPS_FACTOR = 1.0
#: the units of the coupling eps: squared metres, or (files of earlier releases) a fraction of
#: each problem's largest squared distance
EPS_UNITS = ("m2", "max-cost")
#: the relative ``hq_eps`` default of earlier releases (``eps_units="max-cost"``)
LEGACY_HQ_EPS = 2e-3


def auto_eps(lengthscale_m: float, factor: float = AUTO_EPS_FACTOR) -> float:
    """The coupling eps (m^2) of ``hq_eps="auto"`` for kernels of median lengthscale
    ``lengthscale_m`` metres: ``(factor * lengthscale_m) ** 2``.

    Examples
    --------
    >>> round(auto_eps(0.2, factor=2.0), 6)
    0.16
    """
    ls = check_positive("lengthscale_m", lengthscale_m)
    return (check_positive("factor", factor) * ls) ** 2


def _check_eps_value(name: str, value, units: str, *, auto: bool = True) -> float | str:
    """``value`` checked: "auto" (m2 units only) or a finite number > 0."""
    allowed = ("'auto' or " if units == "m2" else "") + "a finite number > 0"
    what = "squared metres" if units == "m2" else "a fraction of each problem's largest cost"
    if isinstance(value, str) and value == "auto" and units == "m2" and auto:
        return "auto"
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.number)):
        raise ValidationError(f"{name} must be {allowed} ({what}, eps_units={units!r}), got "
                              f"{value!r}")
    v = float(value)
    if not (np.isfinite(v) and v > 0):
        raise ValidationError(f"{name} must be {allowed} ({what}, eps_units={units!r}), got "
                              f"{value!r}")
    return v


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

    Examples
    --------
    >>> HingeMapConfig(anchor_radius=None).check()["anchor_radius"] is None
    True
    """

    group: ClassVar[str] = "hinge_map"

    oos_map: str = "ferradans"
    oos_points: str = "all"
    anchor_radius: float | None = 1.0

    def check(self) -> dict[str, Any]:
        n = self._name
        return dict(oos_map=check_in(n("oos_map"), self.oos_map, OOS_MAPS),
                    oos_points=check_in(n("oos_points"), self.oos_points, ("hits", "all")),
                    anchor_radius=check_optional(check_positive, n("anchor_radius"),
                                                 self.anchor_radius, strict=False))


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
        lookup and add nothing. None: every scan. It makes a scan depend on the ones before it
        (refused by :func:`~potmap.mapping.distributed.distributed_transfer`).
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

#: ParameterTransport's keyword -> its config class
CONFIGS: dict[str, type] = {c.group: c for c in (RankingConfig, CouplingConfig, HingeMapConfig,
                                                 AggregatorConfig, KeyframeConfig)}
#: deprecated flat keyword -> the config keyword it belongs to
#: the flat keywords of earlier releases -> their config (rank_reuse came with the configs,
#: the others named here later)
_NOT_FLAT = ("rank_reuse", "eps_units", "keyframe_unit")
FLAT: dict[str, str] = {f.name: g for g, c in CONFIGS.items() for f in fields(c)
                        if f.name not in _NOT_FLAT}


def fold_flat(func: str, configs: dict[str, Any], flat: dict[str, Any], *, warn: bool = True,
              base: dict[str, Any] | None = None, stacklevel: int = 3) -> dict[str, Any]:
    """``configs`` (keyword -> config) with the deprecated flat keywords ``flat`` put into them.

    Each flat keyword replaces its field (with a :class:`DeprecationWarning` that names the
    new spelling, unless ``warn=False``) of the config given in ``configs``, or, where none is,
    of ``base``'s (a caller's own defaults) or the class default. An unknown name raises
    ``TypeError`` (as Python does for an unexpected keyword). A field given both ways raises
    ``ValidationError`` when the config's value is not the class default and differs from the
    flat one; where the config holds the default, the flat value wins.
    """
    unknown = sorted(set(flat) - set(FLAT))
    if unknown:
        raise TypeError(f"{func}() got an unexpected keyword argument {unknown[0]!r}")
    out = dict(configs)
    moves: dict[str, dict[str, Any]] = {}
    for k, v in flat.items():
        moves.setdefault(FLAT[k], {})[k] = v
    for group, kw in moves.items():
        cfg = out.get(group)
        given = cfg is not None
        if not given:
            cfg = (base or {}).get(group) or CONFIGS[group]()
        default = CONFIGS[group]()
        for k, v in kw.items():
            have = getattr(cfg, k)
            if given and have != getattr(default, k) and have != v:
                raise ValidationError(f"{func}: {k}= is the deprecated spelling of "
                                      f"{group}.{k}; give it once, got {k}={v!r} and "
                                      f"{group}={cfg!r}")
        out[group] = replace(cfg, **kw)
    if warn and flat:
        new = ", ".join(f"{FLAT[k]}={CONFIGS[FLAT[k]].__name__}({k}=...)" for k in flat)
        warnings.warn(f"{func}({', '.join(f'{k}=' for k in flat)}) is deprecated and will be "
                      f"removed in the next release; use {new}", DeprecationWarning,
                      stacklevel=stacklevel)
    return out


def settings_to_json(params: dict[str, Any]) -> dict[str, Any]:
    """Keyword parameters of ParameterTransport as JSON: configs as ``{group: dict}``; a torch
    dtype or another value JSON cannot hold raises ``ValidationError``."""
    out = {}
    for k, v in params.items():
        if isinstance(v, _Config):
            out[k] = v.to_dict()
        elif v is None or isinstance(v, (bool, int, float, str)):
            out[k] = v
        else:
            raise ValidationError(f"transport setting {k}={v!r} cannot be saved as JSON")
    return out


def settings_from_json(d: dict[str, Any], *, base: dict[str, Any] | None = None,
                       legacy_eps: bool = False) -> dict[str, Any]:
    """The inverse of :func:`settings_to_json`; flat keywords of files written before the
    configs existed are put into their configs (no warning: the caller did not write them),
    over ``base``'s configs where given (the owner's own defaults, as :func:`fold_flat`).

    Settings written before the coupling eps was in m^2 keep their meaning: a ``coupling``
    dict without ``eps_units`` that names an eps (:meth:`CouplingConfig.from_dict`), a flat
    ``hq_eps=`` / ``hq_free_eps=``, or every coupling with ``legacy_eps=True`` (a file whose
    version predates the change, e.g. one that stored no coupling and ran the default) is
    read with ``eps_units="max-cost"`` (:func:`legacy_coupling`)."""
    configs = {k: CONFIGS[k].from_dict(v) for k, v in d.items() if k in CONFIGS}
    flat = {k: v for k, v in d.items() if k in FLAT}
    rest = {k: v for k, v in d.items() if k not in CONFIGS and k not in FLAT}
    out = {**rest, **fold_flat("settings_from_json", configs, flat, warn=False, base=base)}
    if legacy_eps or "hq_eps" in flat or "hq_free_eps" in flat:
        out["coupling"] = legacy_coupling(out.get("coupling") or (base or {}).get("coupling"))
    return out


def changed_settings(params: dict[str, Any], defaults: dict[str, Any]) -> dict[str, Any]:
    """The settings of ``params`` (ParameterTransport keywords, configs included) that differ
    from ``defaults``, by their flat names (``rank_keep``, not ``ranking``): what a record of a
    run names, the same for both spellings of one transfer."""
    out: dict[str, Any] = {}
    for k, v in params.items():
        if isinstance(v, _Config):
            base = CONFIGS[k]()
            out.update({f.name: getattr(v, f.name) for f in fields(v)  # type: ignore[arg-type]
                        if getattr(v, f.name) != getattr(base, f.name)})
        elif k not in defaults or v is not defaults[k] and v != defaults[k]:
            out[k] = v
    return out
