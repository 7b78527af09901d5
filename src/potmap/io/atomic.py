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

__all__ = ["atomic_write", "current_umask", "remove_quietly", "save_npz", "load_npz", "read_header"]


def atomic_write(path: str | os.PathLike, write: Callable[[Path], None]) -> Path:
    """Call ``write(tmp_path)`` and move the result onto ``path`` atomically.

    The temporary file lives in the destination folder, so the final ``os.replace`` is atomic:
    readers see either the old file or the complete new one, never a partial file. On failure
    nothing is left behind (neither the temporary file nor folders this call created), and an
    ``OSError`` names ``path`` (not the temporary file). The file gets the mode a plain
    ``open(path, "w")`` would give (``0o666`` less the umask: 0644 under umask 022), so that
    a map server running as another user can read it.
    """
    path = Path(path)
    created: list[Path] = []
    d = path.parent
    while not d.exists() and d != d.parent:
        created.append(d)
        d = d.parent
    tmp_path: Path | None = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        os.close(fd)
        tmp_path = Path(tmp)
        write(tmp_path)
        with open(tmp_path, "rb+") as fh:
            os.fsync(fh.fileno())
        # mkstemp creates 0600; a file written in place would get 0666 less the umask
        os.chmod(tmp_path, 0o666 & ~current_umask())
        os.replace(tmp_path, path)
    except BaseException as exc:
        if tmp_path is not None:
            remove_quietly([tmp_path])
        for c in created:  # deepest first
            try:
                c.rmdir()
            except OSError:
                pass
        if isinstance(exc, OSError) and exc.errno is not None \
                and exc.filename in (None, str(tmp_path), tmp_path):
            raise OSError(exc.errno, exc.strerror or str(exc), str(path)) from exc
        raise
    return path


def current_umask() -> int:
    """The process's file-mode creation mask (read without changing it where the system
    tells it, as Linux does in ``/proc/self/status``).

    Examples
    --------
    >>> 0 <= current_umask() <= 0o777
    True
    """
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)  # elsewhere: set and restore at once
    os.umask(mask)
    return mask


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


def foreign_hint(path: Path) -> str:
    """``" (it is a <format> file)"`` when ``path`` is a dataset potmap can read, else ``""``."""
    try:
        from .formats import detect_format  # lazily: formats imports the loaders

        fmt = detect_format(path)
    except Exception:  # noqa: BLE001 - any failure just means "not a known dataset"
        return ""
    return "" if fmt == "potmap" else f" (it is a {fmt} dataset file)"


def read_npz(path: Path, what: str) -> tuple[Any, dict[str, np.ndarray]]:
    """``(header or None, arrays)`` of an npz; FileFormatError for anything else."""
    if not path.exists():
        raise FileFormatError(f"{path}: no such file (expected {what})")
    if not path.is_file():
        raise FileFormatError(f"{path}: not a regular file (expected {what})")
    if not zipfile.is_zipfile(path):
        foreign = foreign_hint(path)
        if foreign:
            raise FileFormatError(f"{path}: not an npz file{foreign}; expected {what}")
        raise FileFormatError(f"{path}: not an npz file (not a zip archive, or a corrupt or "
                              f"truncated one); expected {what}")
    try:
        with np.load(path, allow_pickle=False) as z:
            if not isinstance(z, np.lib.npyio.NpzFile):  # pragma: no cover
                raise FileFormatError(f"{path}: not an npz archive; expected {what}")
            header = None
            if "__format__" in z.files:
                try:
                    header = json.loads(str(z["__format__"][()]))
                except (ValueError, json.JSONDecodeError) as exc:
                    raise FileFormatError(f"{path}: unreadable potmap '__format__' header "
                                          f"({exc}); expected {what}") from None
                if not isinstance(header, dict):
                    raise FileFormatError(
                        f"{path}: the potmap '__format__' header is a JSON "
                        f"{type(header).__name__}, not an object; expected {what}")
            arrays = {k: z[k] for k in z.files if k != "__format__"}
    except FileFormatError:
        raise
    except (zipfile.BadZipFile, OSError, EOFError, ValueError, KeyError, TypeError) as exc:
        raise FileFormatError(f"{path}: corrupt npz file ({exc}); expected {what}") from None
    return header, arrays


def load_npz(path: str | os.PathLike, *, kind: str, versions: tuple[int, ...]
             ) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Read a file written by :func:`save_npz`, checking its kind and version.

    Returns ``(meta, arrays)``. Raises :class:`FileFormatError` naming the file for a missing,
    corrupt, foreign or wrong-version file.
    """
    path = Path(path)
    header, arrays = read_npz(path, f"a potmap {kind} file")
    if header is None:
        raise FileFormatError(
            f"{path}: not a potmap {kind} file (no '__format__' header key){foreign_hint(path)}")
    if header.get("kind") != kind:
        raise FileFormatError(
            f"{path}: holds a {header.get('kind')!r} file, expected a potmap {kind!r} file")
    if header.get("version") not in versions:
        raise FileFormatError(
            f"{path}: {kind} format version {header.get('version')!r} is not supported "
            f"(this potmap reads versions {list(versions)})")
    meta = header.get("meta", {})
    if not isinstance(meta, dict):
        raise FileFormatError(f"{path}: the '__format__' header's meta is not a JSON object")
    return meta, arrays


def read_header(path: str | os.PathLike) -> dict[str, Any] | None:
    """The ``__format__`` header of a potmap npz file, or None for any other file (including a
    file whose header is not a JSON object)."""
    try:
        if not zipfile.is_zipfile(path):
            return None
        with np.load(path, allow_pickle=False) as z:
            if "__format__" not in z.files:
                return None
            header = json.loads(str(z["__format__"][()]))
    except (zipfile.BadZipFile, OSError, EOFError, ValueError, KeyError, TypeError,
            AttributeError, json.JSONDecodeError):
        return None
    return header if isinstance(header, dict) else None
