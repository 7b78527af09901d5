"""The small base of every potmap estimator: scikit-learn's parameter protocol.

``__init__`` only stores its keyword arguments; :class:`ParamsMixin` reads their names from the
signature, so ``get_params`` / ``set_params`` are written once and can never forget a parameter.
"""

from __future__ import annotations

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
    """

    @classmethod
    def _param_names(cls) -> tuple[str, ...]:
        sig = inspect.signature(cls.__init__)
        return tuple(n for n, p in sig.parameters.items()
                     if n != "self" and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD))

    def get_params(self, deep: bool = True) -> dict[str, Any]:
        """The constructor parameters and their current values."""
        return {k: getattr(self, k) for k in self._param_names()}

    def set_params(self, **params):
        """Set constructor parameters; an unknown name raises ``ValidationError``."""
        names = self._param_names()
        for k, v in params.items():
            if k not in names:
                raise ValidationError(f"unknown parameter {k!r} for {type(self).__name__}; "
                                      f"allowed: {', '.join(names)}")
            setattr(self, k, v)
        return self
