"""File input and output: dataset loaders and potmap's own versioned npz files.

:func:`load` reads any supported file, choosing the format from the file name (and, for
``.npz``, from the keys inside):

==============  ===========================  =========================================
format          files                        returns
==============  ===========================  =========================================
``carmen``      ``.log``, ``.log.gz``        :class:`~potmap.data.scan.ScanSequence`
``bhm-csv``     ``.csv``, ``.csv.gz``        :class:`~potmap.data.points.LabelledPoints`
``kitti``       ``.npz`` with ``pose_xyyaw`` :class:`~potmap.data.scan.ScanSequence`
``carla``       ``.npz`` with ``qhinge_mean``  KernelMap, or LabelledPoints for a test set
                or ``X_test``
``potmap``      ``.npz`` with ``__format__``  ScanSequence (``scan-sequence`` files) or
                                             KernelMap (``kernel-map`` files)
``rosbag``      ``.bag`` ``.mcap`` ``.db3``  :class:`~potmap.data.scan.ScanSequence`
                or a ROS 2 bag folder        (LaserScan + tf; needs ``potmap[ros]``)
==============  ===========================  =========================================

This module imports only numpy and potmap's data layer; KernelMap (and scipy) load on demand.
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..data.points import LabelledPoints
from ..data.scan import ScanSequence
from ..errors import FileFormatError, ValidationError
from .bhm_csv import load_bhm_csv
from .carla import load_carla, load_carla_params, load_carla_points
from .carmen import carmen_beam_angles, load_carmen
from .kitti import _open_npz, load_kitti
from .rosbag import is_rosbag_path, load_rosbag
from .rosbag_write import save_rosbag
from .scanfile import load_scans, save_scans

if TYPE_CHECKING:
    from ..models.kernel_map import KernelMap

__all__ = [
    "FORMATS",
    "load",
    "detect_format",
    "load_carmen",
    "carmen_beam_angles",
    "load_bhm_csv",
    "load_kitti",
    "load_carla",
    "load_carla_params",
    "load_carla_points",
    "load_scans",
    "save_scans",
    "load_rosbag",
    "save_rosbag",
]

FORMATS: tuple[str, ...] = ("carmen", "bhm-csv", "kitti", "carla", "potmap", "rosbag")

_EXTENSIONS = {".log": "carmen", ".log.gz": "carmen", ".csv": "bhm-csv", ".csv.gz": "bhm-csv",
               ".bag": "rosbag", ".mcap": "rosbag", ".db3": "rosbag"}
_ALLOWED = (f"allowed formats: {', '.join(FORMATS)} (.log/.log.gz = carmen, .csv = bhm-csv, "
            ".npz = kitti, carla or potmap by its keys, .bag/.mcap/.db3 or a ROS 2 bag folder "
            "= rosbag)")


def _normalise_format(fmt: str) -> str:
    name = str(fmt).strip().lower().replace("_", "-")
    if name not in FORMATS:
        raise ValidationError(f"format must be one of {FORMATS} or None, got {fmt!r}")
    return name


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


def _load_potmap(path: Path) -> ScanSequence | KernelMap:
    with _open_npz(path, what="a potmap npz file") as z:
        kind = _npz_header(z, path).get("kind") if "__format__" in z.files else None
    if kind == "kernel-map":
        from ..models.kernel_map import KernelMap

        return KernelMap.load(path)
    return load_scans(path)


def load(path: str | Path, format: str | None = None, **kwargs: Any
         ) -> ScanSequence | LabelledPoints | KernelMap:
    """Read a dataset or potmap file.

    Parameters
    ----------
    path : str or Path
        The file.
    format : {"carmen", "bhm-csv", "kitti", "carla", "potmap", "rosbag"}, optional
        The format; by default it is detected from the name and contents (see
        :func:`detect_format`).
    **kwargs
        Passed to the format's loader (e.g. ``max_range=`` for carmen and kitti,
        ``scan_topic=``, ``pose_topic=``, ``fixed_frame=`` for rosbag).

    Returns
    -------
    ScanSequence, LabelledPoints or KernelMap
        Scans for carmen, kitti and potmap scan files; points for bhm-csv and CARLA test sets;
        a kernel map for CARLA parameter files and potmap kernel-map files.

    Raises
    ------
    FileFormatError
        For an unknown extension, a file that is not what its name says, or a corrupt file.
    ValidationError
        For an unknown ``format`` name.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "scan.log"
    >>> _ = p.write_text("FLASER 2 1.0 81.91 0 0 0 0 0 0 0 host 0\\n")
    >>> seq = load(p)
    >>> type(seq).__name__, len(seq), seq[0].n_beams
    ('ScanSequence', 1, 2)
    """
    path = Path(path)
    fmt = detect_format(path) if format is None else _normalise_format(format)
    if fmt == "carmen":
        return load_carmen(path, **kwargs)
    if fmt == "bhm-csv":
        return load_bhm_csv(path, **kwargs)
    if fmt == "kitti":
        return load_kitti(path, **kwargs)
    if fmt == "carla":
        return load_carla(path, **kwargs)
    if fmt == "rosbag":
        return load_rosbag(path, **kwargs)
    if kwargs:
        raise ValidationError(f"the potmap format takes no options, got {sorted(kwargs)}")
    return _load_potmap(path)
