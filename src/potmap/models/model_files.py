"""Which loader reads which kind of potmap model file: :func:`load_model` and its table.

Every potmap file names its ``kind`` in its header (:mod:`potmap.io.atomic`). This module maps
a kind to the function that loads it. The models of this layer register their own kinds here
(``bhm``, ``abhm``, ``abhm-tiled``, ``kernel-map``); a model registered with
:func:`potmap.evaluation.registry.register_model` and a ``load=`` adds its kinds too (the
transport's online RePOT adds ``online-repot`` once :mod:`potmap.evaluation` is imported, as
:mod:`potmap.api` does).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from ..errors import FileFormatError, ValidationError

__all__ = ["load_model", "register_file_kind", "unregister_file_kind", "file_kinds"]

#: kind -> loader, in registration order (the order the error messages list them in)
_LOADERS: dict[str, Callable[[Path], Any]] = {}


def register_file_kind(kind: str, load: Callable[[Path], Any]) -> None:
    """Make :func:`load_model` read files of ``kind`` with ``load(path)``.

    Registering a kind again with the same loader does nothing; with another loader it is a
    :class:`~potmap.errors.ValidationError` (one kind, one reader).
    """
    if not isinstance(kind, str) or not kind:
        raise ValidationError(f"kind must be a non-empty string, got {kind!r}")
    if not callable(load):
        raise ValidationError(f"load must be callable (load(path) -> model), got {load!r}")
    have = _LOADERS.get(kind)
    if have is not None and have is not load:
        raise ValidationError(f"file kind {kind!r} is read by {_name(have)} already; a kind "
                              "has one loader")
    _LOADERS[kind] = load


def unregister_file_kind(kind: str) -> None:
    """Forget ``kind`` (a no-op when it is not registered)."""
    _LOADERS.pop(kind, None)


def file_kinds() -> tuple[str, ...]:
    """The kinds :func:`load_model` reads, in registration order."""
    return tuple(_LOADERS)


def _name(f) -> str:
    return getattr(f, "__qualname__", repr(f))


def _expected() -> str:
    kinds = [repr(k) for k in _LOADERS]
    if len(kinds) < 2:
        return f"a {''.join(kinds) or 'model'} file"
    return f"a {', '.join(kinds[:-1])} or {kinds[-1]} file"


def load_model(path):
    """Load any potmap model file (BHM, ABHM, tiled ABHM or kernel map, and the kinds of
    registered models), checking its kind and version.

    Examples
    --------
    >>> model = load_model("map.npz")  # doctest: +SKIP
    """
    from ..io.atomic import foreign_hint, read_header, read_npz

    path = Path(path)
    header = read_header(path)
    what = _expected()
    if header is None:  # say why: missing, a folder, not an npz, a bad header, ...
        try:
            header, _ = read_npz(path, what)
        except FileFormatError as exc:
            reason = str(exc).removeprefix(f"{path}: ").split("; expected")[0]
            reason = reason.split(" (expected")[0]
            raise FileFormatError(f"{path}: not a potmap model file ({reason}); expected "
                                  f"{what}") from None
    kind = None if header is None else header.get("kind")
    load = _LOADERS.get(kind) if isinstance(kind, str) else None
    if load is not None:
        return load(path)
    holds = (f"a potmap {kind!r} file" if header is not None
             else f"an npz without a potmap '__format__' header{foreign_hint(path)}")
    raise FileFormatError(f"{path}: {holds}, not a potmap model file; expected {what}")


def _load_bhm(path):
    from .bhm import BayesianHilbertMap

    return BayesianHilbertMap.load(path)


def _load_abhm(path):
    from .abhm import load

    return load(path)


def _load_kernel_map(path):
    from .kernel_map import KernelMap

    return KernelMap.load(path)


#: the loaders of this layer's kinds, by kind (the model registry names them for its models)
LOADERS = {"bhm": _load_bhm, "abhm": _load_abhm, "abhm-tiled": _load_abhm,
           "kernel-map": _load_kernel_map}
for _kind, _load in LOADERS.items():
    register_file_kind(_kind, _load)
