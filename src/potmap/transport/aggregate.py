"""Aggregating transported kernels over sectors and scans into one kernel map.

Modes
-----
``"concat"`` (the authors' parity mode)
    Every transported kernel is kept. Where consecutive scans re-transport the same source
    kernels, their logits *add up*: after ``n`` overlapping scans a wall's logit is about ``n``
    times that of one scan, so probabilities saturate and the variance is understated.
``"fuse"`` (default)
    Kernels are binned on a lattice of cell size ``delta`` (:class:`KernelAggregator`: 0.5 m;
    :class:`~potmap.transport.pot.ParameterTransport`: the source hinge spacing,
    :func:`default_delta`, so that the jittered copies of one source kernel share a cell).
    All kernels that land in one cell become one kernel with

    * hinge and gamma: the count-weighted mean of the contributions;
    * weight mean: the precision-weighted mean ``sum(mu_i / v_i) / sum(1 / v_i)``;
    * weight variance (``precision="average"``, default): ``n / sum(1 / v_i)``, the harmonic
      mean of the variances, i.e. the *average* precision, not the sum.

    Why not the textbook sum of precisions ``1/v = sum 1/v_i``? That rule fuses *independent*
    measurements. Transported kernels are not: when overlapping scans pick the same atom, they
    are copies of one source posterior, and summing their precisions would claim ``n`` times
    the evidence (a source kernel seen by 100 target scans would become 100 times more certain
    without a single target measurement). Averaging keeps the map as certain as its sources;
    target evidence enters through RePOT. ``precision="sum"`` is available for truly
    independent sources. With either rule the weight mean is a convex combination, and a cell
    holds one kernel, so the logit at any point is bounded by a bound that does not grow with
    the number of scans: where scans overlap, probabilities stay bounded.

Sliding window (dynamic scenes)
-------------------------------
Every kernel is time-stamped (``extra["time"]``: the time of the last scan that contributed;
``extra["scan"]`` its index). With ``window=K`` the map holds only the contributions of the
last ``K`` scans, an *instantaneous* map: fused sums are additive, so a scan that leaves the
window is subtracted exactly, and cells left without contributions disappear.

Examples
--------
>>> import numpy as np
>>> from potmap.models.kernel_map import KernelMap
>>> km = KernelMap([[0.0, 0.0]], [2.0], [3.0], [1.0])
>>> agg = KernelAggregator(mode="fuse", delta=0.5)
>>> for t in range(10):
...     agg.add(km, scan=t, time=float(t))
>>> m = agg.kernel_map()
>>> len(m), float(m.weight_mean[0]), float(m.weight_var[0])
(1, 3.0, 1.0)
"""

from __future__ import annotations

from collections import deque

import numpy as np

from .._validation import check_in, check_int, check_optional, check_positive
from ..models.kernel_map import KernelMap

__all__ = ["KernelAggregator", "AGGREGATIONS", "DEFAULT_DELTA", "MIN_VAR", "default_delta"]

AGGREGATIONS = ("fuse", "concat")
#: fusion cell size in metres when nothing better is known (no source has two hinges)
DEFAULT_DELTA = 0.5
#: variances are floored here before taking precisions
MIN_VAR = 1e-8


def default_delta(hinges_per_source) -> float:
    """The default fusion cell: the median distance from a source hinge to its nearest
    neighbour in the same source map (metres; a BHM source's hinge spacing).

    A cell of one hinge spacing merges the jittered copies of one source kernel that
    overlapping scans transport (they land within a fraction of a spacing of each other)
    while distinct source kernels, a spacing apart, keep cells of their own. At half a
    spacing, one kernel's copies spread over up to four cells and their logits add up.
    :data:`DEFAULT_DELTA` when no source has two hinges.
    """
    from scipy.spatial import cKDTree

    d = []
    for H in hinges_per_source:
        H = np.asarray(H, dtype=np.float64)
        if H.shape[0] >= 2:
            dist, _ = cKDTree(H).query(H, k=2)
            d.append(dist[:, 1])
    d = np.concatenate(d) if d else np.zeros(0)
    d = d[np.isfinite(d) & (d > 0)]
    return float(np.median(d)) if d.size else DEFAULT_DELTA


class KernelAggregator:
    """Accumulates per-scan kernel sets into one map (see the module docstring).

    Parameters
    ----------
    mode : {"fuse", "concat"}
    delta : float, default 0.5
        Fusion cell size in metres.
    precision : {"average", "sum"}
        How fused weight precisions combine.
    window : int, optional
        Keep only the last ``window`` scans' contributions.
    """

    def __init__(self, mode: str = "fuse", *, delta: float = DEFAULT_DELTA,
                 precision: str = "average", window: int | None = None) -> None:
        self.mode = check_in("aggregation", mode, AGGREGATIONS)
        self.delta = check_positive("delta", delta)
        self.precision = check_in("precision", precision, ("average", "sum"))
        self.window = check_optional(check_int, "window", window, minimum=1)
        self._cap = 0
        self._n = 0
        self._cells: dict[int, int] = {}
        self._alloc(1024)
        self._history: deque = deque()
        self._chunks: list[dict[str, np.ndarray]] = []   # concat mode
        self.n_scans = 0

    @classmethod
    def from_config(cls, config, atoms=None) -> KernelAggregator:
        """Step 5 of a transfer, from its :class:`~potmap.transport.config.AggregatorConfig`;
        without a ``delta`` there, one fusion cell per source hinge spacing of ``atoms``
        (:func:`default_delta`): jittered copies of one source kernel share a cell instead of
        adding up."""
        c = config.check()
        delta = c["delta"]
        if delta is None:
            delta = (DEFAULT_DELTA if atoms is None
                     else default_delta([a.hinges * a.scale_m for a in atoms]))
        return cls(c["aggregation"], delta=delta, precision=c["precision"], window=c["window"])

    def settings(self) -> dict:
        """The keywords that rebuild an aggregator like this one (e.g. from a tile store,
        :func:`potmap.mapping.journal.aggregate_store`)."""
        return {"aggregation": self.mode, "delta": self.delta, "precision": self.precision,
                "window": self.window}

    # ------------------------------------------------------------------ storage (fuse)
    def _alloc(self, cap: int) -> None:
        def grow(a, shape):
            out = np.zeros(shape, dtype=np.float64)
            if a is not None:
                out[: a.shape[0]] = a
            return out

        g = getattr
        self._pos = grow(g(self, "_pos", None), (cap, 2))
        self._gam = grow(g(self, "_gam", None), (cap,))
        self._cnt = grow(g(self, "_cnt", None), (cap,))
        self._prec = grow(g(self, "_prec", None), (cap,))
        self._pm = grow(g(self, "_pm", None), (cap,))
        self._time = grow(g(self, "_time", None), (cap,))
        self._scan = grow(g(self, "_scan", None), (cap,))
        self._cap = cap

    def _slots(self, keys: np.ndarray) -> np.ndarray:
        cells = self._cells
        out = np.fromiter((cells.get(k, -1) for k in keys.tolist()), dtype=np.int64,
                          count=keys.size)
        new = np.flatnonzero(out < 0)
        if new.size:
            uk, first, inv = np.unique(keys[new], return_index=True, return_inverse=True)
            need = self._n + uk.size
            if need > self._cap:
                self._alloc(max(need, 2 * self._cap))
            ids = np.arange(self._n, self._n + uk.size)
            for k, i in zip(uk.tolist(), ids.tolist(), strict=True):
                cells[k] = i
            out[new] = ids[inv]
            self._n += uk.size
        return out

    def _keys(self, H: np.ndarray) -> np.ndarray:
        ij = np.floor(H / self.delta).astype(np.int64)
        return (ij[:, 0] + (1 << 31)) * (1 << 32) + (ij[:, 1] + (1 << 31))

    # ------------------------------------------------------------------ public
    def add(self, km: KernelMap, *, scan: int, time: float) -> None:
        """Add one scan's transported kernels (world coordinates)."""
        self.n_scans += 1
        if self.mode == "concat":
            m = len(km)
            self._chunks.append({"hinges": km.hinges, "gammas": km.gammas,
                                 "weight_mean": km.weight_mean, "weight_var": km.weight_var,
                                 "time": np.full(m, float(time)), "scan": np.full(m, int(scan))})
            if self.window is not None:
                while len(self._chunks) > self.window:
                    self._chunks.pop(0)
            return
        if len(km):
            v = np.maximum(km.weight_var, MIN_VAR)
            slots = self._slots(self._keys(km.hinges))
            contrib = (slots, km.hinges.copy(), km.gammas.copy(), 1.0 / v, km.weight_mean / v)
            self._apply(contrib, +1.0)
            self._time[slots] = float(time)
            self._scan[slots] = int(scan)
        else:
            contrib = None
        if self.window is not None:
            self._history.append(contrib)
            while len(self._history) > self.window:
                old = self._history.popleft()
                if old is not None:
                    self._apply(old, -1.0)

    def _apply(self, contrib, sign: float) -> None:
        slots, H, G, P, PM = contrib
        np.add.at(self._pos, slots, sign * H)
        np.add.at(self._gam, slots, sign * G)
        np.add.at(self._cnt, slots, sign)
        np.add.at(self._prec, slots, sign * P)
        np.add.at(self._pm, slots, sign * PM)

    @property
    def n_kernels(self) -> int:
        if self.mode == "concat":
            return int(sum(c["hinges"].shape[0] for c in self._chunks))
        return int((self._cnt[: self._n] > 0.5).sum())

    def kernel_map(self, *, cutoff: float | None = None) -> KernelMap:
        """The aggregated map (``extra``: ``time``, ``scan`` and, for ``fuse``, ``count``)."""
        kw = {} if cutoff is None else {"cutoff": cutoff}
        if self.mode == "concat":
            if not self._chunks:
                return _empty(kw)
            cat = {k: np.concatenate([c[k] for c in self._chunks]) for k in self._chunks[0]}
            return KernelMap(cat["hinges"], cat["gammas"], cat["weight_mean"], cat["weight_var"],
                             extra={"time": cat["time"], "scan": cat["scan"]}, **kw)
        n = self._n
        live = self._cnt[:n] > 0.5
        if not live.any():
            return _empty(kw)
        cnt = self._cnt[:n][live]
        prec = np.maximum(self._prec[:n][live], 1e-300)
        mean = self._pm[:n][live] / prec
        var = (cnt / prec) if self.precision == "average" else 1.0 / prec
        return KernelMap(self._pos[:n][live] / cnt[:, None], self._gam[:n][live] / cnt, mean, var,
                         extra={"time": self._time[:n][live], "scan": self._scan[:n][live],
                                "count": cnt}, **kw)


def _empty(kw) -> KernelMap:
    z = np.zeros(0)
    return KernelMap(np.zeros((0, 2)), z, z, z, extra={"time": z, "scan": z}, **kw)

