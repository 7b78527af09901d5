"""The small base of every potmap estimator: scikit-learn's parameter protocol.

``__init__`` only stores its keyword arguments; :class:`ParamsMixin` reads their names from the
signature, so ``get_params`` / ``set_params`` are written once and can never forget a parameter.
A parameter that is a frozen dataclass (a configuration object, e.g.
:class:`potmap.transport.config.RankingConfig`) is reached with scikit-learn's nested names:
``set_params(ranking__rank_eps=1e-2)`` replaces that field (``dataclasses.replace``), and
``get_params(deep=True)`` lists its fields as ``ranking__rank_eps`` too.
"""

from __future__ import annotations

import dataclasses
import inspect
from typing import Any

from .errors import ValidationError

__all__ = ["ParamsMixin"]


class ParamsMixin:
    """``get_params`` and ``set_params`` from the names of ``__init__``'s parameters.

    Examples
    --------
    >>> class M(ParamsMixin):
    ...     def __init__(self, *, a=1, b=2):
    ...         self.a, self.b = a, b
    >>> M().set_params(b=5).get_params()
    {'a': 1, 'b': 5}
    >>> import dataclasses
    >>> @dataclasses.dataclass(frozen=True)
    ... class C:
    ...     eps: float = 0.1
    >>> M(a=C()).set_params(a__eps=0.5).get_params()
    {'a': C(eps=0.5), 'a__eps': 0.5, 'b': 2}
    """

    @classmethod
    def _param_names(cls) -> tuple[str, ...]:
        sig = inspect.signature(cls.__init__)
        return tuple(n for n, p in sig.parameters.items()
                     if n != "self" and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD))

    def get_params(self, deep: bool = True) -> dict[str, Any]:
        """The constructor parameters and their current values (``deep``: with the fields of
        configuration objects as ``name__field``; ``deep=False`` gives exactly the
        constructor's keywords)."""
        out: dict[str, Any] = {}
        for k in self._param_names():
            v = getattr(self, k)
            out[k] = v
            if deep:
                out.update(_fields_of(k, v))
        return out

    def set_params(self, **params):
        """Set constructor parameters (``name__field`` replaces one field of a configuration
        object); an unknown name raises ``ValidationError``."""
        names = self._param_names()
        nested = {k: v for k, v in params.items() if "__" in k}
        for k, v in params.items():
            if k in nested:
                continue
            if k not in names:
                raise ValidationError(f"unknown parameter {k!r} for {type(self).__name__}; "
                                      f"allowed: {', '.join(names)}")
            setattr(self, k, v)
        for k, v in nested.items():  # after the whole objects, as scikit-learn does
            head, *path = k.split("__")
            sub = getattr(self, head) if head in names else None
            if not _is_config(sub):
                raise ValidationError(f"unknown parameter {k!r} for {type(self).__name__}: "
                                      f"{head!r} is not a configuration parameter")
            setattr(self, head, _replace_path(sub, path, v, k, type(self).__name__, [head]))
        return self


def _is_config(v) -> bool:
    return dataclasses.is_dataclass(v) and not isinstance(v, type)


def _fields_of(prefix: str, v) -> dict[str, Any]:
    """The fields of a configuration object as ``prefix__field`` (nested ones too)."""
    out: dict[str, Any] = {}
    if _is_config(v):
        for f in dataclasses.fields(v):
            sub = getattr(v, f.name)
            out[f"{prefix}__{f.name}"] = sub
            out.update(_fields_of(f"{prefix}__{f.name}", sub))
    return out


def _replace_path(cfg, path: list[str], value, key: str, owner: str, seen: list[str]):
    """``cfg`` with the field at ``path`` (nested configs) set to ``value``."""
    allowed = [f.name for f in dataclasses.fields(cfg)]
    field = path[0]
    if field not in allowed:
        raise ValidationError(f"unknown parameter {key!r} for {owner}; {seen[-1]} allows: "
                              f"{', '.join(allowed)}")
    if len(path) > 1:
        sub = getattr(cfg, field)
        if not _is_config(sub):
            raise ValidationError(f"unknown parameter {key!r} for {owner}: {field!r} is not a "
                                  "configuration parameter")
        value = _replace_path(sub, path[1:], value, key, owner, [*seen, field])
    return dataclasses.replace(cfg, **{field: value})
