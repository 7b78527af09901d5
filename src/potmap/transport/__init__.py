"""Parameter optimal transport (POT) and refined POT (RePOT).

Map a new environment without training by moving learned kernels (hinge, gamma, weight mean
and variance) from a dictionary of *atoms* -- normalised sectors of source scans -- into every
target scan with entropic optimal transport, then optionally refine the weights on the
target's training beams (RePOT).

* :mod:`~potmap.transport.sinkhorn`: log-domain Sinkhorn in torch (eps scaling, batched,
  online/chunked, convergence report).
* :mod:`~potmap.transport.mapping`: barycentric and out-of-sample maps, ``SinkhornTransport``.
* :mod:`~potmap.transport.atoms`: ``Atom``, ``AtomDictionary``, ``build_atoms``.
* :mod:`~potmap.transport.transfer`: ``ParameterTransport``; its settings, one frozen
  dataclass per step, in :mod:`~potmap.transport.config` (``RankingConfig``,
  ``CouplingConfig``, ``HingeMapConfig``, ``AggregatorConfig``, ``KeyframeConfig``).
* :mod:`~potmap.transport.aggregate`: ``KernelAggregator`` (fuse / concat, sliding window).
* :mod:`~potmap.transport.calibrate`, :mod:`~potmap.transport.keyframes`: a sector's weights
  shrunk by its match; which scans are transported.
* :mod:`~potmap.transport.repot_online`: ``OnlineRePOT`` (RePOT: the transport as the prior of
  the sequential BHM update) and ``transfer``.
* ``RePOT`` (the batch refinement, ``repot-batch``), from :mod:`potmap.models.repot`: it
  refines any :class:`~potmap.models.kernel_map.KernelMap` and uses nothing of the transport.

Scoring them on held-out beams lives in :mod:`potmap.evaluation.transfer`.

Examples
--------
>>> from potmap.sim import simulate                                          # doctest: +SKIP
>>> from potmap.transport import build_atoms, transfer                      # doctest: +SKIP
>>> atoms = build_atoms([simulate("town1", n_scans=60)], source_model="bhm")  # doctest: +SKIP
>>> km = transfer(simulate("town2", n_scans=60), atoms, refine=True)         # doctest: +SKIP
"""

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
)
from .mapping import (
    SinkhornTransport,
    barycentric_map,
    knn_displacement,
    nearest_displacement,
    out_of_sample_map,
)
from .repot_online import OnlineRePOT, transfer
from .sinkhorn import SinkhornResult, sinkhorn_log, sinkhorn_points, sqeuclidean_cost
from .transfer import ParameterTransport, SectorChoice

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
    "SectorChoice",
    "SinkhornResult",
    "SinkhornTransport",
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
