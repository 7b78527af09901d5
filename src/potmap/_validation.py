"""Input checks shared by the whole package (private)."""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np

from .errors import ValidationError


class _Unset:
    """The default of a renamed keyword: tells "not given" from any value, None included."""

    def __repr__(self) -> str:
        return "<unset>"


#: default of a deprecated keyword name (see :func:`renamed_keyword`)
UNSET: Any = _Unset()


def _is_default(value: Any, default: Any) -> bool:
    return value is default or (isinstance(value, (bool, int, float, str))
                                and type(value) is type(default) and value == default)


def renamed_keyword(func: str, old: str, old_value: Any, new: str, new_value: Any,
                    new_default: Any = None, *, stacklevel: int = 3) -> Any:
    """The value of keyword ``new`` of ``func``, which used to be called ``old``.

    ``old_value`` is what the caller passed as ``old`` (:data:`UNSET` when nothing): when it
    was given it is used, with a :class:`DeprecationWarning` naming ``new``; giving both
    names is a :class:`~potmap.errors.ValidationError`.
    """
    if old_value is UNSET:
        return new_value
    if not _is_default(new_value, new_default):
        raise ValidationError(f"{func}: {old}= is the deprecated name of {new}=; give {new}= "
                              f"only, got both {old}={old_value!r} and {new}={new_value!r}")
    warnings.warn(f"{func}({old}=) is deprecated and will be removed in the next release; "
                  f"use {new}=", DeprecationWarning, stacklevel=stacklevel)
    return old_value


def check_positive(name: str, value: Any, *, strict: bool = True, allow_inf: bool = False) -> float:
    """Return ``value`` as float if it is a positive finite number, else raise naming ``name``."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValidationError(f"{name} must be a number, got {value!r}") from None
    if np.isnan(v) or (np.isinf(v) and not allow_inf):
        raise ValidationError(f"{name} must be finite, got {value!r}")
    if strict and not v > 0:
        raise ValidationError(f"{name} must be > 0, got {value!r}")
    if not strict and v < 0:
        raise ValidationError(f"{name} must be >= 0, got {value!r}")
    return v


def check_int(name: str, value: Any, *, minimum: int = 0) -> int:
    """Return ``value`` as int if it is an integer >= ``minimum``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        try:
            fv = float(value)
        except (TypeError, ValueError):
            raise ValidationError(f"{name} must be an integer, got {value!r}") from None
        if not fv.is_integer():
            raise ValidationError(f"{name} must be an integer, got {value!r}")
        value = int(fv)
    if value < minimum:
        raise ValidationError(f"{name} must be >= {minimum}, got {value!r}")
    return int(value)


def check_in(name: str, value: Any, allowed: tuple) -> Any:
    if value not in allowed:
        raise ValidationError(f"{name} must be one of {allowed}, got {value!r}")
    return value


def check_points(name: str, X: Any, *, dim: int = 2, allow_empty: bool = True) -> np.ndarray:
    """Return ``X`` as a float64 (n, dim) array of finite values."""
    try:
        arr = np.asarray(X, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValidationError(f"{name} must be a numeric array of shape (n, {dim})") from None
    if arr.ndim == 1 and arr.size == dim:
        arr = arr.reshape(1, dim)
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise ValidationError(f"{name} must have shape (n, {dim}), got shape {arr.shape}")
    if not allow_empty and arr.shape[0] == 0:
        raise ValidationError(f"{name} is empty: at least one point is needed")
    bad = ~np.isfinite(arr)
    if bad.any():
        row = int(np.argwhere(bad)[0, 0])
        raise ValidationError(
            f"{name} contains non-finite values (first at row {row}: {arr[row].tolist()}); "
            "only finite coordinates are allowed"
        )
    return arr


def check_labels(name: str, y: Any, n: int) -> np.ndarray:
    """Return ``y`` as an int8 array of 0/1 labels of length ``n``."""
    arr = np.asarray(y)
    if arr.ndim != 1 or arr.shape[0] != n:
        raise ValidationError(f"{name} must have shape ({n},), got shape {arr.shape}")
    if arr.size:
        if arr.dtype.kind == "f" and not np.isfinite(arr).all():
            raise ValidationError(f"{name} contains non-finite values; labels must be 0 or 1")
        bad = (arr != 0) & (arr != 1)
        if bad.any():
            v = arr[np.argmax(bad)]
            raise ValidationError(f"{name} must contain only 0 (free) and 1 (occupied), got {v!r}")
    return arr.astype(np.int8)


def check_random_state(seed: Any) -> np.random.Generator:
    """Turn None, an int or a Generator into a ``numpy.random.Generator``."""
    if isinstance(seed, np.random.Generator):
        return seed
    if seed is None or isinstance(seed, (int, np.integer)):
        return np.random.default_rng(seed)
    raise ValidationError(f"random_state must be None, an int or a numpy Generator, got {seed!r}")


def check_optional(check, name: str, value: Any, **kwargs) -> Any:
    """``None`` if ``value`` is None, else ``check(name, value, **kwargs)`` (for parameters
    where None means "not set" or "off")."""
    return None if value is None else check(name, value, **kwargs)


def check_fraction(name: str, value: Any) -> float:
    """Return ``value`` as float if it is a number in ``[0, 1]``."""
    v = check_positive(name, value, strict=False)
    if v > 1:
        raise ValidationError(f"{name} must be in [0, 1], got {value!r}")
    return v


def check_instance(name: str, value: Any, cls: type, what: str | None = None) -> Any:
    """Return ``value`` if it is an instance of ``cls`` (``what``: how to name the class)."""
    if not isinstance(value, cls):
        article = "an" if cls.__name__[:1].lower() in "aeiou" else "a"
        raise ValidationError(f"{name} must be {what or article + ' ' + cls.__name__}, got "
                              f"{type(value).__name__}")
    return value


def check_at_most(name: str, value: float, limit_name: str, limit: float) -> float:
    """Return ``value`` if it is at most ``limit`` (the checked value of ``limit_name``)."""
    if value > limit:
        raise ValidationError(f"{name} must be <= {limit_name} ({limit:g}), got {value!r}")
    return value
