"""What every settings object of potmap shares: a frozen dataclass per part of an estimator.

:class:`ConfigBase` gives a config its group name (the estimator's keyword for it), its JSON
form (:meth:`ConfigBase.to_dict` / :meth:`ConfigBase.from_dict`, with per-value hooks) and its
field names in error messages (``ranking.rank_eps``); :func:`fold_flat_keywords` puts the flat
keywords of earlier releases (``rank_eps=``, ``n_steps=``) into the configs they are fields of.
The transport's configs (:mod:`potmap.transport.config`) and ABHM's
(:mod:`potmap.models.abhm.config`) build on both.

Examples
--------
>>> from dataclasses import dataclass
>>> from typing import ClassVar
>>> @dataclass(frozen=True)
... class Solver(ConfigBase):
...     group: ClassVar[str] = "solver"
...     tol: float = 1e-3
>>> Solver.from_dict(Solver(tol=0.1).to_dict())
Solver(tol=0.1)
>>> fold_flat_keywords("f", {}, {"tol": 0.5}, classes={"solver": Solver},
...                    flat_map={"tol": "solver"}, warn=False)["solver"]
Solver(tol=0.5)
"""

from __future__ import annotations

import warnings
from dataclasses import fields, replace
from typing import Any, ClassVar

import numpy as np

from .errors import ValidationError

__all__ = ["ConfigBase", "fold_flat_keywords"]


class ConfigBase:
    """A config's name, JSON form and checks (subclasses are frozen dataclasses)."""

    group: ClassVar[str] = ""

    @classmethod
    def _encode(cls, name: str, value: Any) -> Any:
        """One field's value as JSON holds it (numpy scalars as plain numbers)."""
        return value.item() if isinstance(value, np.generic) else value

    @classmethod
    def _decode(cls, name: str, value: Any) -> Any:
        """One field's value from its JSON form."""
        return value

    def to_dict(self) -> dict[str, Any]:
        """The fields as a JSON-able dict."""
        return {f.name: self._encode(f.name, getattr(self, f.name))
                for f in fields(self)}  # type: ignore[arg-type]

    @classmethod
    def from_dict(cls, d: dict[str, Any]):
        """The config of :meth:`to_dict`'s dict (unknown names raise ``ValidationError``)."""
        names = {f.name for f in fields(cls)}  # type: ignore[arg-type]
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValidationError(f"unknown {cls.group} settings {unknown}; allowed: "
                                  f"{sorted(names)}")
        return cls(**{k: cls._decode(k, v) for k, v in d.items()})

    def _name(self, field: str) -> str:
        return f"{self.group}.{field}"

    def check(self) -> dict[str, Any]:
        """The checked values (by field name); a bad one raises naming ``group.field``."""
        raise NotImplementedError


def fold_flat_keywords(func: str, configs: dict[str, Any], flat: dict[str, Any], *,
                       classes: dict[str, type], flat_map: dict[str, str],
                       base: dict[str, Any] | None = None, strict: bool = True,
                       warn: bool = True, stacklevel: int = 3) -> dict[str, Any]:
    """``configs`` (keyword -> config) with the flat keywords ``flat`` put into them.

    ``flat_map`` names each flat keyword's config (``classes``: the config class of each). A
    flat keyword replaces its field of the config given in ``configs``, or, where none is, of
    ``base``'s (a caller's own defaults) or the class default. With ``strict``, a field given
    both ways raises ``ValidationError`` when the config's value is not the class default and
    differs from the flat one; without it the flat value wins, as a later key of a merged
    dict does. With ``warn`` a :class:`DeprecationWarning` names the new spelling. An unknown
    name raises ``TypeError`` (as Python does for an unexpected keyword).
    """
    unknown = sorted(set(flat) - set(flat_map))
    if unknown:
        raise TypeError(f"{func}() got an unexpected keyword argument {unknown[0]!r}")
    out = dict(configs)
    moves: dict[str, dict[str, Any]] = {}
    for k, v in flat.items():
        moves.setdefault(flat_map[k], {})[k] = v
    for group, kw in moves.items():
        cfg = out.get(group)
        given = cfg is not None
        if not given:
            cfg = (base or {}).get(group) or classes[group]()
        if strict and given:
            default = classes[group]()
            for k, v in kw.items():
                have = getattr(cfg, k)
                if have != getattr(default, k) and have != v:
                    raise ValidationError(f"{func}: {k}= is the deprecated spelling of "
                                          f"{group}.{k}; give it once, got {k}={v!r} and "
                                          f"{group}={cfg!r}")
        out[group] = replace(cfg, **kw)
    if warn and flat:
        new = ", ".join(f"{flat_map[k]}={classes[flat_map[k]].__name__}({k}=...)" for k in flat)
        warnings.warn(f"{func}({', '.join(f'{k}=' for k in flat)}) is deprecated and will be "
                      f"removed in the next release; use {new}", DeprecationWarning,
                      stacklevel=stacklevel + 1)
    return out
