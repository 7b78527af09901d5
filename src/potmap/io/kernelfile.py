"""potmap ``kernel-map`` files: learned kernels in a versioned, pickle-free npz.

The file is what :meth:`potmap.models.KernelMap.save` writes: arrays ``hinges``, ``gammas``,
``weight_mean``, ``weight_var`` and ``extra__<name>`` per-kernel metadata, with ``bias_mean``,
``bias_var`` and ``cutoff`` in the header; from version 2 also the map's lattices
(``lattices`` in the header, ``lattice<k>__touched`` arrays:
:func:`potmap.data.lattice.lattices_to_file`; a version-1 file has none); from version 3 the extent
where the bias acts and its reach (``bias_extent``, ``bias_reach``; before, a bias acts
everywhere). This module reads and writes it as
:class:`~potmap.data.kernels.KernelParams` (plain data); the model is built above, in
:mod:`potmap.models.kernel_map`.
"""

from __future__ import annotations

from pathlib import Path

from ..data.kernels import KernelParams
from ..data.lattice import lattices_from_file, lattices_to_file
from ..errors import FileFormatError
from .atomic import load_npz, save_npz

__all__ = ["KIND", "VERSION", "load_kernel_params", "save_kernel_params"]

#: the file kind and version in the ``__format__`` header
KIND = "kernel-map"
VERSION = 3


def save_kernel_params(path: str | Path, params: KernelParams) -> Path:
    """Write ``params`` as a kernel-map file atomically.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "km.npz"
    >>> _ = save_kernel_params(p, KernelParams([[0.0, 0.0]], [1.0], [2.0], [0.1], cutoff=3.0))
    >>> load_kernel_params(p).cutoff
    3.0
    """
    arrays = {"hinges": params.hinges, "gammas": params.gammas,
              "weight_mean": params.weight_mean, "weight_var": params.weight_var}
    arrays.update({f"extra__{k}": v for k, v in params.extra.items()})
    meta = {"bias_mean": params.bias_mean, "bias_var": params.bias_var, "cutoff": params.cutoff,
            "bias_extent": None if params.bias_extent is None else list(params.bias_extent),
            "bias_reach": params.bias_reach}
    meta["lattices"], lattice_arrays = lattices_to_file(params.lattices, "lattice")
    arrays.update(lattice_arrays)
    return save_npz(path, kind=KIND, version=VERSION, meta=meta, arrays=arrays)


def load_kernel_params(path: str | Path) -> KernelParams:
    """Read a kernel-map file.

    Raises
    ------
    FileFormatError
        For a file that is not a kernel-map file of a known version, lacks a key, or holds
        a bad entry (a wrong shape, non-finite values, ``gammas <= 0``, ...).
    """
    meta, arr = load_npz(path, kind=KIND, versions=(1, 2, VERSION))
    try:
        return KernelParams(arr["hinges"], arr["gammas"], arr["weight_mean"], arr["weight_var"],
                            meta["bias_mean"], meta["bias_var"], meta["cutoff"],
                            {k[7:]: v for k, v in arr.items() if k.startswith("extra__")},
                            lattices_from_file(meta.get("lattices", []), arr, "lattice"),
                            meta.get("bias_extent"), meta.get("bias_reach"))
    except KeyError as exc:
        raise FileFormatError(f"{path}: kernel-map file lacks key {exc}") from None
    except (ValueError, TypeError, AttributeError) as exc:  # ValidationError included
        raise FileFormatError(f"{path}: kernel-map file has a bad entry: {exc}") from None
