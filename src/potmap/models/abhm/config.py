"""The settings of :class:`~potmap.models.abhm.AutomorphingHilbertMap`, one object per part.

The estimator follows the split of the subpackage (features, posterior, objective); each part
has its own small frozen dataclass, and the estimator keeps only the settings of the whole run
(``area``, ``device``, ``dtype``, ``n_threads``, ``random_state``) as keywords of its own:

=============  ===========================  ===============================================
keyword        class                        what it configures
=============  ===========================  ===============================================
``features``   :class:`FeatureConfig`       the kernels: initial hinges, widths, truncation
``posterior``  :class:`PosteriorConfig`     the priors, the bias, the background, q(w)'s start
``objective``  :class:`ObjectiveConfig`     the Monte Carlo ELBO and its maximisation (Adam)
=============  ===========================  ===============================================

Every field keeps the name of the flat keyword of earlier releases it replaces
(``AutomorphingHilbertMap(n_steps=10)`` is ``objective=ObjectiveConfig(n_steps=10)``), so each
flat keyword maps onto exactly one field (:data:`FLAT`, :func:`fold_flat`). The configs are
checked when fitting starts (:meth:`FeatureConfig.check` and the others), a bad value named as
``features.hinge_spacing``; they turn into JSON and back (``to_dict``, ``from_dict``).

Examples
--------
>>> f = FeatureConfig(hinge_spacing=0.5)
>>> f.hinge_spacing, f.hit_spacing
(0.5, 0.2)
>>> FeatureConfig.from_dict(f.to_dict()) == f
True
>>> sorted(grouped_params({"n_steps": 10, "region_size": 4.0}))
['objective', 'region_size']
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Any, ClassVar

import numpy as np

from ..._config import ConfigBase, fold_flat_keywords
from ..._validation import check_in, check_int, check_optional, check_points, check_positive
from ...errors import ValidationError
from ...features import DEFAULT_CUTOFF
from .background import BACKGROUNDS

__all__ = ["FeatureConfig", "PosteriorConfig", "ObjectiveConfig", "CONFIGS", "FLAT",
           "fold_flat", "grouped_params", "flat_params", "params_to_json", "params_from_json"]

#: the initial hinge placements of :class:`FeatureConfig`
INITS = ("hits", "halton", "grid")
#: the starts of ``q(w)`` of :class:`PosteriorConfig`
INIT_WEIGHTS = ("jj", "zero")
#: the default ``prior_weight_std`` without (False) and over (True) a background
WEIGHT_STD = {False: 10.0, True: 3.0}


class _Config(ConfigBase):
    """What every config of ABHM has (:class:`potmap._config.ConfigBase`), with given hinges
    (a tuple of pairs) as lists in JSON."""

    @classmethod
    def _encode(cls, name: str, value: Any) -> Any:
        if isinstance(value, tuple):
            return [list(r) if isinstance(r, tuple) else r for r in value]
        return super()._encode(name, value)


def _as_points(value):
    """``value`` as a tuple of ``(x, y)`` float pairs where it is an (M, 2) array (hashable,
    comparable, exact), else unchanged (for :meth:`FeatureConfig.check` to refuse)."""
    if value is None or isinstance(value, tuple) and all(isinstance(r, tuple) for r in value):
        return value
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        return value
    if a.ndim != 2 or a.shape[1] != 2:
        return value
    return tuple((float(x), float(y)) for x, y in a)


@dataclass(frozen=True)
class FeatureConfig(_Config):
    """The kernels: where the hinges start, how wide, how far a feature reaches
    (:mod:`~potmap.models.abhm.features`, :mod:`~potmap.models.abhm.hinges`).

    Parameters
    ----------
    hinge_spacing : float, default 1.0
        Mean distance between the space-filling initial hinges (m):
        ``n_hinges = area / hinge_spacing^2`` before pruning.
    hit_spacing : float, default 0.2
        With ``init="hits"``: one extra initial hinge per ``hit_spacing`` square cell that holds
        occupied points, at their centroid (thin structures need their own kernels;
        ``docs/abhm.md``).
    n_hinges : int, optional
        Number of space-filling initial hinges (overrides ``hinge_spacing``).
    hinges : (M, 2) array, optional
        Given initial hinges (overrides all of the above; kept as a tuple of pairs).
    init : {"hits", "halton", "grid"}, default "hits"
        ``"halton"``: a scrambled Halton set over ``area``; ``"grid"``: a regular grid;
        ``"hits"``: Halton hinges plus hinges on the occupied points (Halton hinges closer than
        ``hinge_spacing / 2`` to one of those are dropped). ``"hits"`` reaches the BHM's accuracy
        with fewer kernels (``docs/abhm.md``).
    prune_empty : bool, default True
        Drop initial hinges with no data point within their initial truncation radius.
    lengthscale : float, optional
        Initial lengthscale (median of ``q(gamma)``) of every kernel; default half the spacing
        of its kind (``0.5 * hit_spacing`` on hits, ``0.5 * hinge_spacing`` elsewhere).
    cutoff : float, default 3.5
        Feature truncation radius in lengthscales.

    Examples
    --------
    >>> FeatureConfig(hinge_spacing=2.0).check()["hinge_spacing"]
    2.0
    >>> FeatureConfig(hinge_spacing=-1).check()
    Traceback (most recent call last):
    ...
    potmap.errors.ValidationError: features.hinge_spacing must be > 0, got -1
    """

    group: ClassVar[str] = "features"

    hinge_spacing: float = 1.0
    hit_spacing: float = 0.2
    n_hinges: int | None = None
    hinges: Any = None
    init: str = "hits"
    prune_empty: bool = True
    lengthscale: float | None = None
    cutoff: float = DEFAULT_CUTOFF

    def __post_init__(self) -> None:
        object.__setattr__(self, "hinges", _as_points(self.hinges))

    def check(self) -> dict[str, Any]:
        n = self._name
        return dict(
            hinge_spacing=check_positive(n("hinge_spacing"), self.hinge_spacing),
            hit_spacing=check_positive(n("hit_spacing"), self.hit_spacing),
            n_hinges=check_optional(check_int, n("n_hinges"), self.n_hinges, minimum=1),
            hinges=None if self.hinges is None else check_points(
                n("hinges"), self.hinges, allow_empty=False),
            init=check_in(n("init"), self.init, INITS),
            prune_empty=bool(self.prune_empty),
            lengthscale=check_optional(check_positive, n("lengthscale"), self.lengthscale),
            cutoff=check_positive(n("cutoff"), self.cutoff),
        )


@dataclass(frozen=True)
class PosteriorConfig(_Config):
    """The generative model and the start of ``q``: priors, bias, background
    (:mod:`~potmap.models.abhm.posterior`, :mod:`~potmap.models.abhm.background`).

    Parameters
    ----------
    prior_hinge_std : float, optional
        ``s_h`` in metres; default the smallest initial spacing (``hit_spacing`` with
        ``init="hits"``, else ``hinge_spacing``). The authors' 10 m is looser than a map needs
        and measurably worse (``docs/abhm.md``).
    prior_gamma_shape, prior_gamma_rate : float, default 1.05 and 0.03
        Gamma prior on the precisions: the authors' shape; their rate 12 (prior mean
        lengthscale 2.4 m) forces wide kernels. Rate 0.03 (prior mean lengthscale 0.12 m, as
        narrow as the finest hit kernels) suits ``hit_spacing`` 0.2 m
        (``docs/architecture.md``, ``docs/abhm.md``).
    prior_weight_std : float, optional
        ``s_w`` of the kernel weights; default 3.0 over a background, 10.0 without one. Without
        a background the authors' 900 makes maps over-confident and 3 under-fits; over the
        BHM background, which carries most of the map, the kernels only correct it, and 3 keeps
        the correction from growing confident where held-out scans look (dev logs,
        ``docs/defaults.md``).
    prior_bias_std : float, default 0.3
        ``s_b`` of the bias weight. A loose prior (10) lets the bias run to -10: the map then
        calls every gap between hits "free" with confidence. 0.3 keeps it near -4.5, so
        free space is carried by kernels and unseen space stays uncertain
        (``docs/architecture.md``, ``docs/abhm.md``).
    bias : bool or float, default True
        True: a learned bias weight; a float: a fixed bias of that value (tiles share one);
        False: no bias (unseen space predicts 0.5).
    background : {None, "bhm", "coarse"}, default "bhm"
        ``"bhm"``: fit a :class:`~potmap.models.bhm.BayesianHilbertMap` with its defaults first
        (sequentially on the same points, a scan per update with ``fit(..., groups=)``; every
        lattice hinge kept, so it is as uncertain as the BHM away from the data) and learn the
        automorphing kernels as a correction of its logit, which enters the ELBO as a fixed
        per-point mean and variance; the warm start of ``q(w)`` then starts from the BHM's
        prediction, and the map predicts with both kernel sets. ``"coarse"``: the same with a
        coarse BHM only (a 2 m lattice of 1 m kernels and a bias). None: no background (then
        use :data:`~potmap.models.abhm.NO_BACKGROUND`'s 500 steps with the early stop). See
        :mod:`potmap.models.abhm.background` and ``docs/defaults.md``.
    init_weights : {"jj", "zero"}, default "jj"
        Start ``q(w)`` from the Jaakkola-Jordan mean-field solution for the initial geometry
        (a few sparse CG solves), or from zero.

    Examples
    --------
    >>> PosteriorConfig(background=None).check()["weight_std"]
    10.0
    """

    group: ClassVar[str] = "posterior"

    prior_hinge_std: float | None = None
    prior_gamma_shape: float = 1.05
    prior_gamma_rate: float = 0.03
    prior_weight_std: float | None = None
    prior_bias_std: float = 0.3
    bias: bool | float = True
    background: str | None = "bhm"
    init_weights: str = "jj"

    def check(self) -> dict[str, Any]:
        """The checked values; ``bias`` as ``bias_mode`` ("learn", "fixed", "none") and
        ``bias_value``, ``prior_weight_std`` as ``weight_std`` with its default filled in."""
        n = self._name
        if isinstance(self.bias, (bool, np.bool_)) or self.bias is None:
            bias_mode, bias_value = ("learn" if self.bias else "none"), 0.0
        else:
            try:
                bias_value = float(self.bias)
            except (TypeError, ValueError):
                raise ValidationError(
                    f"{n('bias')} must be True, False or a number (a fixed bias), got "
                    f"{self.bias!r}") from None
            if not math.isfinite(bias_value):
                raise ValidationError(f"{n('bias')} must be finite, got {self.bias!r}")
            bias_mode = "fixed"
        background = self.background
        if not (background is None or isinstance(background, str) and background in BACKGROUNDS):
            raise ValidationError(f"{n('background')} must be None or one of {BACKGROUNDS}, "
                                  f"got {background!r}")
        weight_std = check_optional(check_positive, n("prior_weight_std"), self.prior_weight_std)
        return dict(
            hinge_std=check_optional(check_positive, n("prior_hinge_std"), self.prior_hinge_std),
            gamma_shape=check_positive(n("prior_gamma_shape"), self.prior_gamma_shape),
            gamma_rate=check_positive(n("prior_gamma_rate"), self.prior_gamma_rate),
            weight_std=WEIGHT_STD[background is not None] if weight_std is None else weight_std,
            bias_std=check_positive(n("prior_bias_std"), self.prior_bias_std),
            bias_mode=bias_mode, bias_value=bias_value, background=background,
            init_weights=check_in(n("init_weights"), self.init_weights, INIT_WEIGHTS),
        )


@dataclass(frozen=True)
class ObjectiveConfig(_Config):
    """The Monte Carlo ELBO and how Adam maximises it (:mod:`~potmap.models.abhm.objective`).

    Parameters
    ----------
    n_samples : int, default 4
        Geometry samples ``S`` per ELBO step (the authors use 19; 4 beats 1 and 2 here).
    n_steps : int, default 50
        Maximum Adam steps. Over the BHM background 50 steps from the warm start do as well as
        500 with the early stop on the dev logs, at a fraction of the time
        (``docs/defaults.md``); without a background use 500 (``NO_BACKGROUND``).
    lr : float, default 0.02
        Adam learning rate (hinge means use ``lr * hinge_spacing`` metres).
    batch_size : int, default 32768
        Points per step; full batch when ``n <= batch_size``, else minibatches with the
        ``N / B`` likelihood scaling.
    tol : float or None, default None
        None runs all ``n_steps``; a float (``NO_BACKGROUND``: 0.01) stops when the ELBO
        (averaged over windows of 25 steps) rose over the last window by less than ``tol``
        times its total rise since the first window (judged from 100 steps on). Otherwise a
        :class:`~potmap.errors.ConvergenceWarning` names the fix.
    refresh_margin : float, optional
        Drift (m) a hinge may make before the neighbour lists are rebuilt; default a quarter
        of the smallest initial spacing (``hit_spacing`` with ``init="hits"``). Lists are also
        rebuilt when a kernel widens by more than 10%; both are checked every 5 steps.

    Examples
    --------
    >>> ObjectiveConfig(n_steps=10, tol=0.01).check()["n_steps"]
    10
    """

    group: ClassVar[str] = "objective"

    n_samples: int = 4
    n_steps: int = 50
    lr: float = 0.02
    batch_size: int = 32768
    tol: float | None = None
    refresh_margin: float | None = None

    def check(self) -> dict[str, Any]:
        n = self._name
        return dict(
            n_samples=check_int(n("n_samples"), self.n_samples, minimum=1),
            n_steps=check_int(n("n_steps"), self.n_steps, minimum=1),
            lr=check_positive(n("lr"), self.lr),
            batch_size=check_int(n("batch_size"), self.batch_size, minimum=1),
            tol=check_optional(check_positive, n("tol"), self.tol),
            refresh_margin=check_optional(check_positive, n("refresh_margin"),
                                          self.refresh_margin),
        )


#: the estimator's keyword -> its config class
CONFIGS: dict[str, type] = {c.group: c for c in (FeatureConfig, PosteriorConfig, ObjectiveConfig)}
#: the flat keywords of earlier releases -> the config keyword they belong to
FLAT: dict[str, str] = {f.name: g for g, c in CONFIGS.items() for f in fields(c)}


def fold_flat(func: str, configs: dict[str, Any], flat: dict[str, Any], *, warn: bool = True,
              stacklevel: int = 3) -> dict[str, Any]:
    """``configs`` (keyword -> config) with the flat keywords ``flat`` put into them.

    Each flat keyword replaces its field of the config given in ``configs`` (or of the class
    default where none is): the flat value wins, as a later key of a merged dict does, so
    ``{**NO_BACKGROUND, "n_steps": 100}`` means what it meant before the configs. With ``warn``
    a :class:`DeprecationWarning` names the new spelling. An unknown name raises ``TypeError``
    (as Python does for an unexpected keyword).

    Examples
    --------
    >>> out = fold_flat("f", {"objective": ObjectiveConfig(tol=0.01)}, {"n_steps": 9},
    ...                 warn=False)
    >>> out["objective"].n_steps, out["objective"].tol
    (9, 0.01)
    """
    return fold_flat_keywords(func, configs, flat, classes=CONFIGS, flat_map=FLAT,
                              strict=False, warn=warn, stacklevel=stacklevel)


def grouped_params(params: dict[str, Any], *, base: dict[str, Any] | None = None
                   ) -> dict[str, Any]:
    """An option dict for ABHM with its flat names (``hinge_spacing``) and nested names
    (``features__hinge_spacing``) put into their configs, without a warning: what the model
    registry, the command line's ``--hinge-spacing`` and ``build_atoms(source_params=)`` pass.

    Configs given in ``params`` are used as they are, else ``base``'s (a caller's own
    defaults, e.g. :data:`~potmap.models.abhm.NO_BACKGROUND`); the named fields replace theirs.
    Other keys (``area``, ``region_size``) are left as they are.

    Examples
    --------
    >>> from potmap.models.abhm import NO_BACKGROUND
    >>> p = grouped_params({"hinge_spacing": 2.0, "objective__n_steps": 10}, base=NO_BACKGROUND)
    >>> p["features"].hinge_spacing, p["objective"].n_steps, p["posterior"].background
    (2.0, 10, None)
    """
    out = {**(base or {}), **{k: v for k, v in params.items()
                              if k not in FLAT and "__" not in k}}
    flat = {k: v for k, v in params.items() if k in FLAT}
    for k, v in params.items():
        if "__" in k:
            group, field = k.split("__", 1)
            if group not in CONFIGS or FLAT.get(field) != group:
                raise ValidationError(f"unknown ABHM parameter {k!r}; nested names are "
                                      f"group__field of {sorted(CONFIGS)}")
            flat[field] = v
    return fold_flat("grouped_params", out, flat, warn=False)


def flat_params(params: dict[str, Any]) -> dict[str, Any]:
    """``params`` with each config replaced by its fields that differ from the class default,
    by their flat names: what a record of a run names, the same for both spellings.

    Examples
    --------
    >>> from potmap.models.abhm import NO_BACKGROUND
    >>> flat_params(NO_BACKGROUND)
    {'background': None, 'n_steps': 500, 'tol': 0.01}
    """
    out: dict[str, Any] = {}
    for k, v in params.items():
        if k in CONFIGS and isinstance(v, CONFIGS[k]):
            default = CONFIGS[k]()
            out.update({f.name: getattr(v, f.name) for f in fields(v)
                        if getattr(v, f.name) != getattr(default, f.name)})
        else:
            out[k] = v
    return out


def params_to_json(params: dict[str, Any]) -> dict[str, Any]:
    """The estimator's keyword parameters as JSON: configs as ``{group: dict}`` (initial
    hinges left out: they are data, and a fitted map keeps its own)."""
    out = {}
    for k, v in params.items():
        if isinstance(v, _Config):
            v = v.to_dict()
            v.pop("hinges", None)
        elif isinstance(v, np.generic):
            v = v.item()
        out[k] = v
    return out


def params_from_json(d: dict[str, Any], *, background_default=None) -> dict[str, Any]:
    """The inverse of :func:`params_to_json`; the flat keywords of files written before the
    configs existed are put into their configs (no warning: the caller did not write them).
    A record that names no ``background`` at all gets ``background_default`` (files written
    before that parameter were fitted without one)."""
    configs = {k: CONFIGS[k].from_dict(v) for k, v in d.items() if k in CONFIGS}
    flat = {k: v for k, v in d.items() if k in FLAT}
    rest = {k: v for k, v in d.items() if k not in CONFIGS and k not in FLAT}
    if "background" not in flat and "posterior" not in configs:
        flat["background"] = background_default
    return {**rest, **fold_flat("params_from_json", configs, flat, warn=False)}
