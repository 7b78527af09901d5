"""Transport settings as keywords and as JSON: the flat keywords of earlier releases, the
settings a file or a run record holds, and which of them differ from the defaults.

The steps' configs are in :mod:`potmap.transport.config`; these functions move settings between
their spellings (``rank_eps=`` is ``ranking=RankingConfig(rank_eps=...)``).
"""

from __future__ import annotations

from dataclasses import fields, replace
from typing import Any

from .._config import fold_flat_keywords
from ..errors import ValidationError
from .config import CONFIGS, FLAT, TransportConfig, legacy_coupling

__all__ = ["fold_flat", "settings_to_json", "settings_from_json", "changed_settings",
           "resolve_config", "RUN_KEYWORDS"]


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
    return fold_flat_keywords(func, configs, flat, classes=CONFIGS, flat_map=FLAT, base=base,
                              strict=True, warn=warn, stacklevel=stacklevel)


def settings_to_json(params: dict[str, Any]) -> dict[str, Any]:
    """Keyword parameters of ParameterTransport as JSON: configs as ``{group: dict}``; a torch
    dtype or another value JSON cannot hold raises ``ValidationError``."""
    out = {}
    for k, v in params.items():
        if isinstance(v, TransportConfig):
            out.update(v.to_dict())
        elif k in CONFIGS and isinstance(v, CONFIGS[k]):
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
        steps = (v.steps() if isinstance(v, TransportConfig)
                 else {k: v} if k in CONFIGS and isinstance(v, CONFIGS[k]) else None)
        if steps is not None:
            for g, c in steps.items():
                base = CONFIGS[g]()
                out.update({f.name: getattr(c, f.name) for f in fields(c)
                            if getattr(c, f.name) != getattr(base, f.name)})
        elif k not in defaults or v is not defaults[k] and v != defaults[k]:
            out[k] = v
    return out


#: ParameterTransport's keywords that are not settings of a step
RUN_KEYWORDS = ("n_jobs", "n_threads", "random_state")


def resolve_config(params: dict[str, Any], base: TransportConfig | None = None, *,
                   func: str = "ParameterTransport", stacklevel: int = 4
                   ) -> tuple[TransportConfig, dict[str, Any]]:
    """ParameterTransport's keywords ``params`` as one :class:`TransportConfig` and the
    keywords of the run (``n_jobs``, ``n_threads``, ``random_state``).

    ``config=`` in ``params`` replaces ``base`` (a caller's own defaults, e.g. its free-point
    density) whole; a step's config given by its name replaces that step; the flat keywords
    of earlier releases replace one field each, with their ``DeprecationWarning``
    (:func:`fold_flat`). An unknown keyword raises ``TypeError``.

    Examples
    --------
    >>> from potmap.transport.config import RankingConfig, SectorConfig
    >>> cfg, run = resolve_config({"ranking": RankingConfig(rank_keep=2), "random_state": 3},
    ...                           TransportConfig(sectors=SectorConfig(free_density=2.0)))
    >>> cfg.ranking.rank_keep, cfg.sectors.free_density, run
    (2, 2.0, {'random_state': 3})
    """
    params = dict(params)
    run = {k: params.pop(k) for k in RUN_KEYWORDS if k in params}
    cfg = params.pop("config", None)
    cfg = (base if base is not None else TransportConfig()) if cfg is None else cfg
    if not isinstance(cfg, TransportConfig):
        raise ValidationError(f"config must be a TransportConfig, got {type(cfg).__name__}")
    steps = {g: params.pop(g) for g in list(params) if g in CONFIGS}
    if params:
        steps = fold_flat(func, steps, params, base=cfg.steps(), stacklevel=stacklevel)
    return (replace(cfg, **steps) if steps else cfg), run
