"""Where the benchmarks find the shared logs (a helper module of the scripts beside it).

``POTMAP_SHARED_DATA`` names the shared data folder; without it, ``../shared/data`` beside the
repository. The scripts run as ``python benchmarks/NAME.py``, which puts this folder on the
import path.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Iterable, Iterator
from pathlib import Path

__all__ = ["shared_data", "log_path", "load_log", "iter_logs", "add_tiny", "write_json", "atoms_for",
           "DEV", "TEST",
           "TINY_LOG", "TINY_SCANS"]

#: the logs defaults may be tuned on
DEV = ["freiburg-079", "csail", "freiburg-campus"]
#: the logs only reported
TEST = ["freiburg-101", "acapulco", "belgioioso", "edmonton", "fhw", "infinite-corridor",
        "kitti-0013"]
#: ``--tiny``: the first few scans of one small dev log (seconds; CI runs every benchmark so)
TINY_LOG = "csail"
TINY_SCANS = 6


def add_tiny(ap) -> None:
    """The ``--tiny`` option every benchmark takes: a configuration that runs in seconds (a few
    scans of :data:`TINY_LOG`, or a small simulated drive), for CI; its figures mean nothing."""
    ap.add_argument("--tiny", action="store_true",
                    help=f"a few scans of {TINY_LOG} or a small simulated drive: runs in "
                         "seconds, checks that the script works (CI); the figures mean nothing")


def shared_data() -> Path:
    env = os.environ.get("POTMAP_SHARED_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[2] / "shared" / "data"


def log_path(name: str) -> Path:
    """The file of a shared log: a CARMEN log by its name, or ``kitti-0013``."""
    if name == "kitti-0013":
        return shared_data() / "kitti-2011_09_26_drive_0013" / "kitti0013_2d_scans.npz"
    return shared_data() / "radish-carmen-2d" / f"{name}-corrected.log.gz"


def load_log(name: str, max_scans: int | None = None):
    """The log's scans (the first ``max_scans``), or None when its file is absent."""
    from potmap.io import load

    path = log_path(name)
    if not path.exists():
        return None
    seq = load(path, format="kitti" if name == "kitti-0013" else None)
    return seq[:max_scans] if max_scans and len(seq) > max_scans else seq


def iter_logs(names: Iterable[str], max_scans: int | None = None) -> Iterator[tuple[str, object]]:
    """``(name, scans)`` for each log of ``names`` that is present; a line on stderr for each
    that is not."""
    for name in names:
        scans = load_log(name, max_scans)
        if scans is None:
            print(f"skip {name}: {log_path(name)} not found", file=sys.stderr)
            continue
        yield name, scans


def write_json(path: Path, doc: dict) -> None:
    """Write a benchmark's figures to ``path`` atomically (its folder made if needed)."""
    import json

    from potmap.io.atomic import atomic_write

    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(doc, indent=1)
    atomic_write(path, lambda p: p.write_text(text))


#: the source of the atoms every benchmark transfers, and the one freiburg-079 itself uses
ATOM_SOURCE = "freiburg-079"
ATOM_SOURCE_FOR_ITSELF = "csail"
#: the atoms are built from the source's first scans, with ``potmap atoms build``'s defaults
ATOM_SCANS = 100
_ATOMS: dict = {}


def atoms_for(target: str, cache: Path, tiny: bool = False):
    """``(source log, AtomDictionary or None)`` that a target's POT and RePOT rows transfer: 6
    atoms from ABHM sources (the defaults of ``potmap atoms build``) on the first
    :data:`ATOM_SCANS` scans of :data:`ATOM_SOURCE` (of csail for freiburg-079 itself), cached
    in ``cache``; ``tiny``: 2 atoms from a few scans, not cached. None without the source."""
    from potmap.transport import AtomDictionary, build_atoms

    src = ATOM_SOURCE_FOR_ITSELF if target == ATOM_SOURCE else ATOM_SOURCE
    if tiny:
        seq = load_log(src, 2 * TINY_SCANS)
        return src, None if seq is None else build_atoms([seq], n_atoms=2, random_state=0)
    if src not in _ATOMS:
        path = Path(cache) / f"atoms-{src}-abhm.npz"
        if path.exists():
            _ATOMS[src] = AtomDictionary.load(path)
        else:
            seq = load_log(src, ATOM_SCANS)
            if seq is None:
                return src, None
            _ATOMS[src] = build_atoms([seq], random_state=0)
            path.parent.mkdir(parents=True, exist_ok=True)
            _ATOMS[src].save(path)
    return src, _ATOMS[src]
