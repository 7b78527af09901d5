"""Writing the files of one export together, each atomically, all or none."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from ..errors import PotmapError
from ..io.atomic import atomic_write, remove_quietly


def _write_files(items: Sequence[tuple[Path, Callable[[Path], Any]]]) -> list[Path]:
    """Write several files, each atomically, the last one replaced last.

    All temporary files are written first (nested :func:`atomic_write` calls), then moved
    into place from the first to the last. On any failure, no temporary file remains and files
    this call created are removed again (as are folders it created); an ``OSError`` becomes a
    :class:`PotmapError` naming the path.
    """
    paths = [Path(p) for p, _ in items]
    made_dirs: list[Path] = []
    for parent in {p.parent for p in paths}:
        missing = []
        d = parent
        while not d.exists() and d != d.parent:
            missing.append(d)
            d = d.parent
        made_dirs.extend(reversed(missing))
    existed = [p.exists() for p in paths]
    created: list[Path] = []
    current = [paths[0]]

    def nest(k: int) -> None:
        path, write = paths[k], items[k][1]
        current[0] = path

        def _w(tmp: Path) -> None:
            write(tmp)
            if k > 0:
                nest(k - 1)  # earlier files go into place before this one
            current[0] = path

        atomic_write(path, _w)
        if not existed[k]:
            created.append(path)

    try:
        for d in made_dirs:
            current[0] = d
            d.mkdir(exist_ok=True)
        nest(len(items) - 1)
    except BaseException as exc:
        remove_quietly(created)
        for d in reversed(made_dirs):
            try:
                d.rmdir()
            except OSError:
                pass
        if isinstance(exc, OSError):
            reason = exc.strerror or str(exc)
            raise PotmapError(f"cannot write {current[0]}: {reason}") from exc
        raise
    return paths
