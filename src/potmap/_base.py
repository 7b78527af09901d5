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
            if deep and dataclasses.is_dataclass(v) and not isinstance(v, type):
                out.update({f"{k}__{f.name}": getattr(v, f.name)
                            for f in dataclasses.fields(v)})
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
            head, field = k.split("__", 1)
            sub = getattr(self, head) if head in names else None
            if not (dataclasses.is_dataclass(sub) and not isinstance(sub, type)):
                raise ValidationError(f"unknown parameter {k!r} for {type(self).__name__}: "
                                      f"{head!r} is not a configuration parameter")
            allowed = [f.name for f in dataclasses.fields(sub)]
            if field not in allowed:
                raise ValidationError(f"unknown parameter {k!r} for {type(self).__name__}; "
                                      f"{head} allows: {', '.join(allowed)}")
            setattr(self, head, dataclasses.replace(sub, **{field: v}))
        return self
