"""Parameter optimal transport (POT) and refined POT (RePOT).

Map a new environment without training by moving learned kernels (hinge, gamma, weight mean
and variance) from a dictionary of *atoms* -- normalised sectors of source scans -- into every
target scan with entropic optimal transport, then optionally refine the weights on the
target's training beams (RePOT).

* :mod:`~potmap.transport.sinkhorn`: log-domain Sinkhorn in torch (eps scaling, batched,
  online/chunked, convergence report).
* :mod:`~potmap.transport.displacement`: barycentric and out-of-sample maps,
  ``SinkhornTransport``.
* :mod:`~potmap.transport.atoms`: ``Atom``, ``AtomDictionary``, ``build_atoms``.
* :mod:`~potmap.transport.pot`: ``ParameterTransport``, which runs one class per step:
  ``TargetSectors`` (:mod:`~potmap.transport.sectors`), ``Ranker``
  (:mod:`~potmap.transport.ranking`), ``Coupler`` (:mod:`~potmap.transport.coupling`),
  ``HingeMapper`` (:mod:`~potmap.transport.hinges`), ``KernelAggregator``
  (:mod:`~potmap.transport.aggregate`) and ``Keyframes`` (:mod:`~potmap.transport.keyframes`);
  its settings, ``TransportConfig`` with one frozen dataclass per step, in
  :mod:`~potmap.transport.config` (``SectorConfig``, ``RankingConfig``, ``CouplingConfig``,
  ``HingeMapConfig``, ``AggregatorConfig``, ``KeyframeConfig``).
* :mod:`~potmap.transport.calibrate`: a sector's weights shrunk by its match.
* :mod:`~potmap.transport.repot_online`: ``OnlineRePOT`` (RePOT: the transport as the prior of
  the sequential BHM update).
* :mod:`~potmap.transport.target`: ``transfer`` and ``TargetTransfer``, the transfer of a
  whole target (POT or RePOT), serial or, through :mod:`potmap.mapping.distributed`, on Dask.
* ``RePOT`` (the batch refinement, ``repot-batch``), from :mod:`potmap.models.repot`: it
  refines any :class:`~potmap.models.kernel_map.KernelMap` and uses nothing of the transport.

Scoring them on held-out beams lives in :mod:`potmap.evaluation.transport_runs`.

Examples
--------
>>> from potmap.sim import simulate                                          # doctest: +SKIP
>>> from potmap.transport import build_atoms, transfer                      # doctest: +SKIP
>>> atoms = build_atoms([simulate("town1", n_scans=60)], source_model="bhm")  # doctest: +SKIP
>>> km = transfer(simulate("town2", n_scans=60), atoms, refine=True)         # doctest: +SKIP
"""

import importlib as _importlib
import sys as _sys
import types as _types
import warnings as _warnings

from ..models.repot import RePOT
from .aggregate import AGGREGATIONS, KernelAggregator
from .atoms import Atom, AtomDictionary, build_atoms, scan_sectors, select_sectors
from .config import (
    AggregatorConfig,
    CouplingConfig,
    HingeMapConfig,
    KeyframeConfig,
    RankingConfig,
    RankReuse,
    SectorConfig,
    TransportConfig,
)
from .displacement import (
    SinkhornTransport,
    barycentric_map,
    knn_displacement,
    nearest_displacement,
    out_of_sample_map,
)
from .pot import ParameterTransport, SectorChoice
from .repot_online import OnlineRePOT
from .sinkhorn import SinkhornResult, sinkhorn_log, sinkhorn_points, sqeuclidean_cost
from .target import TargetTransfer, transfer

_moved_modules = {"transfer": "pot"}


class _MovedModule(_types.ModuleType):
    """An old module path kept for one release: its names, with a DeprecationWarning."""

    def __getattr__(self, name: str):
        new = _moved_modules[self.__name__.rsplit(".", 1)[1]]
        if name.startswith("__"):
            raise AttributeError(name)
        _warnings.warn(f"{self.__name__} is deprecated and will be removed in the next "
                       f"release; use potmap.transport.{new}", DeprecationWarning, stacklevel=2)
        return getattr(_importlib.import_module(f"{__name__}.{new}"), name)


# ``potmap.transport.transfer`` is the function; the module of that name moved to ``pot``
# (a module object only in sys.modules, so the package attribute stays the function)
for _old in _moved_modules:
    _sys.modules.setdefault(f"{__name__}.{_old}", _MovedModule(f"{__name__}.{_old}"))

__all__ = [
    "AGGREGATIONS",
    "AggregatorConfig",
    "Atom",
    "AtomDictionary",
    "CouplingConfig",
    "HingeMapConfig",
    "KeyframeConfig",
    "KernelAggregator",
    "OnlineRePOT",
    "ParameterTransport",
    "RankReuse",
    "RankingConfig",
    "RePOT",
    "TransportConfig",
    "SectorChoice",
    "SectorConfig",
    "SinkhornResult",
    "SinkhornTransport",
    "TargetTransfer",
    "barycentric_map",
    "build_atoms",
    "knn_displacement",
    "nearest_displacement",
    "out_of_sample_map",
    "scan_sectors",
    "select_sectors",
    "sinkhorn_log",
    "sinkhorn_points",
    "sqeuclidean_cost",
    "transfer",
]
