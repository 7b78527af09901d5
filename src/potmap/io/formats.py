"""Format names and detection: which loader of :mod:`potmap.io` reads a file.

Apart from :mod:`potmap.io` itself, only :mod:`potmap.io.atomic` (to name a foreign file in its
errors) uses this module, which is why it is not in ``io/__init__.py``.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import FileFormatError, ValidationError
from .rosbag import is_rosbag_path

__all__ = ["FORMATS", "detect_format", "check_format"]

FORMATS: tuple[str, ...] = ("carmen", "bhm-csv", "kitti", "carla", "potmap", "rosbag")

_EXTENSIONS = {".log": "carmen", ".log.gz": "carmen", ".csv": "bhm-csv", ".csv.gz": "bhm-csv",
               ".bag": "rosbag", ".mcap": "rosbag", ".db3": "rosbag"}
_ALLOWED = (f"allowed formats: {', '.join(FORMATS)} (.log/.log.gz = carmen, .csv = bhm-csv, "
            ".npz = kitti, carla or potmap by its keys, .bag/.mcap/.db3 or a ROS 2 bag folder "
            "= rosbag)")


def check_format(fmt: str) -> str:
    """The input format name ``fmt`` normalised (``"BHM_CSV"`` -> ``"bhm-csv"``), or a
    ``ValidationError`` listing :data:`FORMATS`.

    Examples
    --------
    >>> check_format("BHM_CSV")
    'bhm-csv'
    """
    name = str(fmt).strip().lower().replace("_", "-")
    if name not in FORMATS:
        raise ValidationError(f"format must be one of {', '.join(FORMATS)} (or left out: from "
                              f"the file), got {fmt!r}")
    return name


_normalise_format = check_format


def _npz_header(z: np.lib.npyio.NpzFile, path: Path) -> dict[str, Any]:
    try:
        header = json.loads(str(z["__format__"][()]))
    except (ValueError, json.JSONDecodeError) as exc:
        raise FileFormatError(f"{path}: unreadable potmap '__format__' header ({exc})") from None
    if not isinstance(header, dict):
        raise FileFormatError(f"{path}: the potmap '__format__' header is not a JSON object")
    return header


def detect_format(path: str | Path) -> str:
    """The format name (one of :data:`FORMATS`) of ``path``, from its name and contents.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    str

    Raises
    ------
    FileFormatError
        For a missing file, an unknown extension, or a file that is not what its name says
        (e.g. a ``.log.gz`` that is not gzip, an ``.npz`` that is not a zip archive or whose
        keys match no format); the message names the file, what was expected and the allowed
        formats.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "pts.csv"
    >>> _ = p.write_text("t,x,y,occupied\\n0,1,2,1\\n")
    >>> detect_format(p)
    'bhm-csv'
    """
    path = Path(path)
    if not path.exists():
        raise FileFormatError(f"{path}: no such file")
    if path.is_dir() and is_rosbag_path(path):
        return "rosbag"
    if path.is_dir():
        raise FileFormatError(f"{path}: not a regular file but a folder (a folder is read only as a "
                              f"ROS 2 bag, which has a metadata.yaml); {_ALLOWED}")
    if not path.is_file():
        raise FileFormatError(f"{path}: not a regular file")
    name = path.name.lower()
    for ext, fmt in _EXTENSIONS.items():
        if name.endswith(ext):
            if ext.endswith(".gz"):
                with open(path, "rb") as fh:
                    if fh.read(2) != b"\x1f\x8b":
                        raise FileFormatError(
                            f"{path}: expected a gzip-compressed {fmt} file (the name ends in "
                            f"{ext}), but it is not gzip data; {_ALLOWED}")
            return fmt
    if not name.endswith(".npz"):
        raise FileFormatError(f"{path}: unknown file extension {''.join(path.suffixes)!r}; "
                              f"{_ALLOWED}")
    if not zipfile.is_zipfile(path):
        raise FileFormatError(f"{path}: expected an npz file (a zip archive) since the name ends "
                              f"in .npz, but it is not a zip archive; {_ALLOWED}")
    try:
        with np.load(path, allow_pickle=False) as z:
            keys = set(z.files)
            if "__format__" in keys:
                kind = _npz_header(z, path).get("kind")
                if kind in ("scan-sequence", "kernel-map"):
                    return "potmap"
                raise FileFormatError(
                    f"{path}: a potmap {kind!r} file, which load() does not read (it reads "
                    f"'scan-sequence' and 'kernel-map' files); {_ALLOWED}")
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as exc:
        raise FileFormatError(f"{path}: corrupt npz file ({exc}); {_ALLOWED}") from None
    if "pose_xyyaw" in keys:
        return "kitti"
    if "qhinge_mean" in keys or "X_test" in keys:
        return "carla"
    raise FileFormatError(f"{path}: an npz whose keys {sorted(keys)[:12]} match no known format "
                          "(kitti needs 'pose_xyyaw', carla 'qhinge_mean' or 'X_test', potmap "
                          f"'__format__'); {_ALLOWED}")
