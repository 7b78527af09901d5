"""File input and output: dataset loaders and potmap's own versioned npz files.

:func:`load` reads any supported file, choosing the format from the file name (and, for
``.npz``, from the keys inside):

==============  ===========================  =========================================
format          files                        returns
==============  ===========================  =========================================
``carmen``      ``.log``, ``.log.gz``        :class:`~potmap.data.scan.ScanSequence`
``bhm-csv``     ``.csv``, ``.csv.gz``        :class:`~potmap.data.points.LabelledPoints`
``kitti``       ``.npz`` with ``pose_xyyaw`` :class:`~potmap.data.scan.ScanSequence`
``carla``       ``.npz`` with ``qhinge_mean``  KernelParams, or LabelledPoints for a test set
                or ``X_test``
``potmap``      ``.npz`` with ``__format__``  ScanSequence (``scan-sequence`` files) or
                                             KernelParams (``kernel-map`` files)
``rosbag``      ``.bag`` ``.mcap`` ``.db3``  :class:`~potmap.data.scan.ScanSequence`
                or a ROS 2 bag folder        (LaserScan + tf; needs ``potmap[ros]``)
==============  ===========================  =========================================

``io`` returns data only (:mod:`potmap.data` types, never a model); it imports numpy and
potmap's data layer.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ..data.kernels import KernelParams
from ..data.points import LabelledPoints
from ..data.scan import ScanSequence
from ..errors import ValidationError
from .bhm_csv import load_bhm_csv
from .carla import load_carla, load_carla_params, load_carla_points
from .carmen import carmen_beam_angles, load_carmen
from .formats import FORMATS, _normalise_format, _npz_header, detect_format
from .kernelfile import load_kernel_params, save_kernel_params
from .kitti import _open_npz, load_kitti
from .rosbag import load_rosbag
from .rosbag_write import save_rosbag
from .scanfile import load_scans, save_scans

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
    "load_kernel_params",
    "save_kernel_params",
    "load_rosbag",
    "save_rosbag",
]


def _load_potmap(path: Path) -> ScanSequence | KernelParams:
    with _open_npz(path, what="a potmap npz file") as z:
        kind = _npz_header(z, path).get("kind") if "__format__" in z.files else None
    if kind == "kernel-map":
        return load_kernel_params(path)
    return load_scans(path)


def load(path: str | Path, format: str | None = None, **kwargs: Any
         ) -> ScanSequence | LabelledPoints | KernelParams:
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
    ScanSequence, LabelledPoints or KernelParams
        Scans for carmen, kitti and potmap scan files; points for bhm-csv and CARLA test sets;
        kernel parameters (plain data) for CARLA parameter files and potmap kernel-map files:
        ``potmap.models.KernelMap.from_params(params)`` is the model that predicts with them
        (:func:`potmap.api.load_dataset` builds it).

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
