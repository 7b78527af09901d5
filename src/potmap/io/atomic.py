"""Atomic file writes and versioned, pickle-free npz containers."""

from __future__ import annotations

import json
import os
import tempfile
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import FileFormatError

__all__ = ["atomic_write", "remove_quietly", "save_npz", "load_npz", "read_header"]


def atomic_write(path: str | os.PathLike, write: Callable[[Path], None]) -> Path:
    """Call ``write(tmp_path)`` and move the result onto ``path`` atomically.

    The temporary file lives in the destination folder, so the final ``os.replace`` is atomic:
    readers see either the old file or the complete new one, never a partial file.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        write(tmp_path)
        with open(tmp_path, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp_path, path)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise
    return path


def remove_quietly(paths) -> None:
    """Delete each file of ``paths`` that exists, ignoring errors (clean-up after a failed
    multi-file write, where the original error is the one to report)."""
    for p in paths:
        try:
            Path(p).unlink(missing_ok=True)
        except OSError:
            pass


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"cannot store {type(o).__name__} in a file header")


def save_npz(path: str | os.PathLike, *, kind: str, version: int, meta: dict[str, Any],
             arrays: dict[str, np.ndarray]) -> Path:
    """Write a versioned npz file atomically.

    The file holds ``__format__`` (a JSON header with ``kind``, ``version`` and ``meta``) and the
    given arrays; no object arrays, so it loads with ``allow_pickle=False``.
    """
    header = json.dumps({"kind": kind, "version": int(version), "meta": meta},
                        default=_json_default)
    payload = {"__format__": np.array(header)}
    for k, v in arrays.items():
        a = np.asarray(v)
        if a.dtype == object:
            raise TypeError(f"array {k!r} has dtype object, which cannot be saved without pickle")
        payload[k] = a

    def _write(tmp: Path) -> None:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **payload)

    return atomic_write(path, _write)


def load_npz(path: str | os.PathLike, *, kind: str, versions: tuple[int, ...]
             ) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Read a file written by :func:`save_npz`, checking its kind and version.

    Returns ``(meta, arrays)``. Raises :class:`FileFormatError` naming the file for a missing,
    corrupt, foreign or wrong-version file.
    """
    path = Path(path)
    if not path.exists():
        raise FileFormatError(f"{path}: no such file")
    try:
        with np.load(path, allow_pickle=False) as z:
            if "__format__" not in z.files:
                raise FileFormatError(
                    f"{path}: not a potmap {kind} file (no '__format__' header key)")
            header = json.loads(str(z["__format__"][()]))
            arrays = {k: z[k] for k in z.files if k != "__format__"}
    except FileFormatError:
        raise
    except (zipfile.BadZipFile, OSError, EOFError, ValueError, json.JSONDecodeError) as exc:
        raise FileFormatError(f"{path}: corrupt or not an npz file ({exc})") from None
    if header.get("kind") != kind:
        raise FileFormatError(
            f"{path}: holds a {header.get('kind')!r} file, expected a potmap {kind!r} file")
    if header.get("version") not in versions:
        raise FileFormatError(
            f"{path}: {kind} format version {header.get('version')!r} is not supported "
            f"(this potmap reads versions {list(versions)})")
    return header.get("meta", {}), arrays


def read_header(path: str | os.PathLike) -> dict[str, Any] | None:
    """The ``__format__`` header of a potmap npz file, or None for any other file."""
    try:
        with np.load(path, allow_pickle=False) as z:
            if "__format__" not in z.files:
                return None
            return json.loads(str(z["__format__"][()]))
    except (zipfile.BadZipFile, OSError, EOFError, ValueError, json.JSONDecodeError):
        return None
