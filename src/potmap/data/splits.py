"""Held-out test protocols (both seeded; training never sees a test beam).

``beams``
    In every scan, ``test_fraction`` (default 20%) of the beams are held out; their hits and
    free samples are the test points.
``blocks``
    ``test_fraction`` (default 10%) of the scans are held out as random blocks of
    ``block_length`` (default 40) consecutive scans, as in the Hilbert maps reference protocol.
``sparse``
    The test beams of ``beams`` with the same seed (the same test points), and training keeps
    only every ``keep_every``-th (default 8) of the remaining beams of each scan: a
    low-resolution LIDAR.
``forward``
    Online prediction. At ``checkpoints`` (default 10) scan indices ``t`` evenly spaced over
    the log, the map built from scans ``[0, t)`` (all their beams) is scored on all beams of
    scans ``[t, t + horizon)`` (default 10) before it sees them; test points are pooled over
    the checkpoints. ``at`` replaces the evenly spaced checkpoints by explicit numbers of scans
    seen (``at=[1, 2, 4]``: the map after 1, 2 and 4 scans, for a cold start). See
    :func:`make_forward`.

A :class:`HoldOut` stores, per scan, which beams are test beams (and, for ``sparse``, which
are training beams). Test points are sampled with their own seeded generator, so every model
sees exactly the same test set for a seed. :func:`make_plan` turns any protocol into an
:class:`EvaluationPlan`: a training stream and the checkpoints at which it is scored.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from .._validation import check_in, check_int
from ..errors import ValidationError
from .points import LabelledPoints
from .sampling import DEFAULT_FREE_DENSITY, DEFAULT_MARGIN, check_has_returns, scan_to_points
from .scan import Scan, ScanSequence

__all__ = ["HoldOut", "EvaluationPlan", "make_holdout", "make_forward", "make_plan",
           "split_points", "check_protocol_options", "check_at", "forward_checkpoints",
           "PROTOCOLS", "PROTOCOL_DEFAULTS"]

PROTOCOLS = ("beams", "blocks", "sparse", "forward")
_DEFAULT_FRACTION = {"beams": 0.2, "blocks": 0.1, "sparse": 0.2}
#: the protocol options and their defaults, per protocol (``forward`` also takes ``at``, which
#: has no default and replaces ``checkpoints``)
PROTOCOL_DEFAULTS = {"beams": {}, "blocks": {}, "sparse": {"keep_every": 8},
                     "forward": {"horizon": 10, "checkpoints": 10}}
_OPTION_PROTOCOL = {"keep_every": "sparse", "horizon": "forward", "checkpoints": "forward",
                    "at": "forward"}


def _is_int(value) -> bool:
    return not isinstance(value, (bool, np.bool_)) and isinstance(value, (int, np.integer))


def check_at(at) -> list[int]:
    """``at`` (the numbers of scans seen at the checkpoints of ``forward``) as a list of ints:
    a non-empty, strictly increasing sequence of integers >= 1, else
    :class:`~potmap.errors.ValidationError`.

    Examples
    --------
    >>> check_at((1, 2, 4))
    [1, 2, 4]
    >>> check_at([2, 1])
    Traceback (most recent call last):
    ...
    potmap.errors.ValidationError: at must be strictly increasing, got [2, 1] (2 then 1)
    """
    if isinstance(at, (str, bytes)) or not hasattr(at, "__len__") or \
            getattr(at, "ndim", 1) != 1:
        raise ValidationError(
            f"at must be a sequence of integers >= 1 (numbers of scans seen, e.g. [1, 2, 4]), "
            f"got {at!r}")
    values = list(at)
    if not values:
        raise ValidationError("at must name at least one checkpoint (numbers of scans seen, "
                              "e.g. [1, 2, 4]), got an empty sequence")
    for v in values:
        if not _is_int(v):
            raise ValidationError(f"at must hold integers (numbers of scans seen), got {v!r} "
                                  f"in {values!r}")
    out = [int(v) for v in values]
    for v in out:
        if v < 1:
            raise ValidationError(f"at must hold integers >= 1 (a map is scored after it has "
                                  f"seen at least one scan), got {v} in {out}")
    for a, b in zip(out[:-1], out[1:], strict=True):
        if b <= a:
            raise ValidationError(f"at must be strictly increasing, got {out} ({a} then {b})")
    return out


def check_protocol_options(protocol: str, *, keep_every: int | None = None,
                           horizon: int | None = None, checkpoints: int | None = None,
                           at=None) -> dict:
    """The options of ``protocol`` with defaults filled in; an option of another protocol, a
    value below 1, a bad ``at`` (:func:`check_at`) or ``at`` together with ``checkpoints``
    raises :class:`~potmap.errors.ValidationError`.

    ``at`` replaces ``checkpoints``: the options of ``forward`` are then ``horizon`` and ``at``.

    Examples
    --------
    >>> check_protocol_options("sparse")
    {'keep_every': 8}
    >>> check_protocol_options("forward", horizon=5)
    {'horizon': 5, 'checkpoints': 10}
    >>> check_protocol_options("forward", at=[1, 2, 4])
    {'horizon': 10, 'at': [1, 2, 4]}
    """
    check_in("protocol", protocol, PROTOCOLS)
    given = {"keep_every": keep_every, "horizon": horizon, "checkpoints": checkpoints, "at": at}
    out = dict(PROTOCOL_DEFAULTS[protocol])
    for name, value in given.items():
        if value is None:
            continue
        owner = _OPTION_PROTOCOL[name]
        if owner != protocol:
            raise ValidationError(
                f"{name} applies to protocol {owner!r} only, not to protocol {protocol!r}")
        if name == "at":
            continue
        if not _is_int(value) or value < 1:
            raise ValidationError(f"{name} must be an integer >= 1, got {value!r}")
        out[name] = int(value)
    if at is not None:
        if checkpoints is not None:
            raise ValidationError(
                f"at and checkpoints are exclusive: at={at!r} names the checkpoints itself, "
                f"checkpoints={checkpoints!r} spaces them evenly; give one of them")
        del out["checkpoints"]
        out["at"] = check_at(at)
    return out


def _subset_beams(scan: Scan, keep: np.ndarray) -> Scan:
    return Scan(scan.pose, scan.angles[keep], scan.ranges[keep], scan.max_range, scan.time)


@dataclass(frozen=True, eq=False)
class HoldOut:
    """Which beams of which scans are held out for testing.

    Attributes
    ----------
    protocol : str
    seed : int
    test_masks : list of bool arrays, one per scan (True = test beam)
    train_masks : list of bool arrays or None
        Training beams per scan (None: every beam that is not a test beam).
    """

    protocol: str
    seed: int
    test_masks: list[np.ndarray]
    train_masks: list[np.ndarray] | None = None

    def _train_mask(self, i: int) -> np.ndarray:
        return ~self.test_masks[i] if self.train_masks is None else self.train_masks[i]

    @property
    def test_scan_indices(self) -> np.ndarray:
        """Scans with at least one test beam."""
        return np.array([i for i, m in enumerate(self.test_masks) if m.any()], dtype=np.int64)

    def _check(self, scans: ScanSequence) -> None:
        if len(scans) != len(self.test_masks):
            raise ValidationError(
                f"this hold-out was made for {len(self.test_masks)} scans, got {len(scans)}")

    def train_scans(self, scans: ScanSequence) -> tuple[ScanSequence, np.ndarray]:
        """Scans restricted to their training beams (scans with none are dropped).

        Returns the sequence and the original index of each kept scan.
        """
        self._check(scans)
        kept, idx = [], []
        for i, s in enumerate(scans):
            tr = self._train_mask(i)
            if tr.any():
                kept.append(s if tr.all() else _subset_beams(s, tr))
                idx.append(i)
        return ScanSequence(kept, scans.source, dict(scans.metadata)), np.array(idx, np.int64)

    def test_points(self, scans: ScanSequence, *, free_density: float = DEFAULT_FREE_DENSITY,
                    margin: float = DEFAULT_MARGIN, free_range: float | None = None
                    ) -> LabelledPoints:
        """Labelled points of the test beams (seeded by the hold-out's seed)."""
        self._check(scans)
        rng = np.random.default_rng([self.seed, 7919])
        parts = [
            scan_to_points(s, beams=np.flatnonzero(m), scan_index=i, free_density=free_density,
                           margin=margin, free_range=free_range, random_state=rng)
            for i, (s, m) in enumerate(zip(scans, self.test_masks, strict=True)) if m.any()
        ]
        return LabelledPoints.concatenate(parts)

    def train_points(self, scans: ScanSequence, *, free_density: float = DEFAULT_FREE_DENSITY,
                     margin: float = DEFAULT_MARGIN, free_range: float | None = None,
                     random_state=None) -> LabelledPoints:
        """Labelled points of the training beams."""
        self._check(scans)
        rng = np.random.default_rng([self.seed, 104729]) if random_state is None else random_state
        masks = [self._train_mask(i) for i in range(len(scans))]
        parts = [
            scan_to_points(s, beams=np.flatnonzero(m), scan_index=i, free_density=free_density,
                           margin=margin, free_range=free_range, random_state=rng)
            for i, (s, m) in enumerate(zip(scans, masks, strict=True)) if m.any()
        ]
        return LabelledPoints.concatenate(parts)


def _block_scans(n_scans: int, fraction: float, block_length: int, rng) -> np.ndarray:
    n_blocks_total = max(1, n_scans // block_length)
    k = max(1, int(round(fraction * n_scans / block_length)))
    if n_scans < 2 * block_length:
        # too few scans for whole blocks: hold out one block of fraction * n_scans scans
        length = max(1, int(round(fraction * n_scans)))
        start = int(rng.integers(0, n_scans - length + 1))
        return np.arange(start, start + length)
    k = min(k, n_blocks_total - 1)
    chosen = np.sort(rng.choice(n_blocks_total, size=k, replace=False))
    return np.concatenate([np.arange(c * block_length, (c + 1) * block_length) for c in chosen])


def _check_keep_every(k: int, per_scan, what: str) -> None:
    """``keep_every`` above the most beams (points) in a scan keeps one per scan: refused."""
    most = int(max(per_scan))
    if k > most:
        per = (f"the {most} {what} per scan" if min(per_scan) == most else
               f"the most {what} in one scan ({most})")
        raise ValidationError(
            f"keep_every={k} is above {per} of the data: training would keep only the first "
            f"non-test one of every scan; use 1 <= keep_every <= {most}")


def _every_kth_of_rest(test: np.ndarray, k: int) -> np.ndarray:
    """Training mask: every ``k``-th beam (in beam order) of the beams that are not test beams."""
    train = np.zeros(test.size, dtype=bool)
    train[np.flatnonzero(~test)[::k]] = True
    return train


def make_holdout(scans: ScanSequence, protocol: str = "beams", seed: int = 0, *,
                 test_fraction: float | None = None, block_length: int = 40,
                 keep_every: int | None = None) -> HoldOut:
    """Build a seeded hold-out for ``scans`` (protocols ``beams``, ``blocks`` and ``sparse``).

    ``sparse`` holds out exactly the test beams of ``beams`` with the same seed and keeps every
    ``keep_every``-th (default 8) of the other beams for training. ``forward`` is not one
    hold-out but a sequence of them: use :func:`make_forward` or :func:`make_plan`.

    Examples
    --------
    >>> import numpy as np
    >>> from potmap.data import Scan, ScanSequence
    >>> seq = ScanSequence([Scan([0, 0, 0], np.linspace(-1, 1, 10), np.ones(10), 5.0)] * 3)
    >>> h = make_holdout(seq, "beams", seed=0)
    >>> [int(m.sum()) for m in h.test_masks]
    [2, 2, 2]
    """
    check_in("protocol", protocol, PROTOCOLS)
    if protocol == "forward":
        raise ValidationError("protocol 'forward' has no single hold-out: use make_forward or "
                              "make_plan")
    opts = check_protocol_options(protocol, keep_every=keep_every)
    seed = check_int("seed", seed)
    block_length = check_int("block_length", block_length, minimum=1)
    if protocol == "sparse" and len(scans):
        _check_keep_every(opts["keep_every"], [int(s.n_beams) for s in scans], "beams")
    frac = _DEFAULT_FRACTION[protocol] if test_fraction is None else float(test_fraction)
    if not 0.0 < frac < 1.0:
        raise ValidationError(f"test_fraction must be in (0, 1), got {test_fraction!r}")
    if len(scans) == 0:
        raise ValidationError("scans is empty: a hold-out needs at least one scan")
    rng = np.random.default_rng(seed)
    if protocol in ("beams", "sparse"):
        masks = []
        for s in scans:
            m = np.zeros(s.n_beams, dtype=bool)
            k = int(round(frac * s.n_beams))
            if k:
                m[rng.choice(s.n_beams, size=k, replace=False)] = True
            masks.append(m)
    else:
        if len(scans) < 2:
            raise ValidationError("protocol 'blocks' needs at least 2 scans")
        test = np.zeros(len(scans), dtype=bool)
        test[_block_scans(len(scans), frac, block_length, rng)] = True
        masks = [np.full(s.n_beams, t) for s, t in zip(scans, test, strict=True)]
    if protocol == "sparse":
        k = opts["keep_every"]
        return HoldOut(protocol, seed, masks, [_every_kth_of_rest(m, k) for m in masks])
    return HoldOut(protocol, seed, masks)


def split_points(points: LabelledPoints, protocol: str = "beams", seed: int = 0, *,
                 test_fraction: float | None = None, block_length: int = 40,
                 keep_every: int | None = None) -> tuple[LabelledPoints, LabelledPoints]:
    """Split point-only data (no beams) into ``(train, test)``.

    ``beams``: each point is its own beam, ``test_fraction`` of every scan's points are held out.
    ``blocks``: whole scan ids are held out in blocks of ``block_length`` consecutive ids.
    ``sparse``: the test points of ``beams``; training keeps every ``keep_every``-th of the
    other points of each scan id. ``forward`` has checkpoints: use :func:`make_plan`.
    """
    check_in("protocol", protocol, PROTOCOLS)
    if protocol == "forward":
        raise ValidationError("protocol 'forward' has no single split: use make_plan")
    opts = check_protocol_options(protocol, keep_every=keep_every)
    seed = check_int("seed", seed)
    frac = _DEFAULT_FRACTION[protocol] if test_fraction is None else float(test_fraction)
    if not 0.0 < frac < 1.0:
        raise ValidationError(f"test_fraction must be in (0, 1), got {test_fraction!r}")
    if protocol == "sparse" and len(points):
        _check_keep_every(opts["keep_every"], np.unique(points.scan, return_counts=True)[1],
                          "points")
    rng = np.random.default_rng(seed)
    if protocol in ("beams", "sparse"):
        test = rng.random(len(points)) < frac
    else:
        ids = np.unique(points.scan)
        if ids.size < 2:
            raise ValidationError("protocol 'blocks' needs points from at least 2 scans")
        held = ids[_block_scans(ids.size, frac, block_length, rng)]
        test = np.isin(points.scan, held)
    train = ~test
    if protocol == "sparse":
        train = np.zeros(len(points), dtype=bool)
        rest = np.flatnonzero(~test)
        order = rest[np.argsort(points.scan[rest], kind="stable")]
        ids, starts = np.unique(points.scan[order], return_index=True)
        for a, b in zip(starts, np.r_[starts[1:], order.size], strict=True):
            train[order[a:b][::opts["keep_every"]]] = True
    return points.select(train), points.select(test)


def forward_checkpoints(n_scans: int, horizon: int = 10, checkpoints: int | None = None, *,
                        at=None) -> np.ndarray:
    """Checkpoint scan indices: the number of scans each checkpoint's map has seen.

    Without ``at``: ``t_c = floor(c (n - H) / C)``, ``c = 1..C`` (``C = checkpoints``, default
    10; the last is ``n - H``, so every window ``[t, t + H)`` lies inside the log and every map
    has seen at least one scan). With ``at``: exactly ``at``, checked by :func:`check_at`, and
    its last window must end inside the log (``at[-1] + horizon <= n_scans``). ``at`` and
    ``checkpoints`` are exclusive.

    Examples
    --------
    >>> forward_checkpoints(120, horizon=10, checkpoints=5).tolist()
    [22, 44, 66, 88, 110]
    >>> forward_checkpoints(120, horizon=10, at=[1, 2, 4]).tolist()
    [1, 2, 4]
    """
    horizon = check_int("horizon", horizon, minimum=1)
    if at is not None:
        if checkpoints is not None:
            raise ValidationError(
                f"at and checkpoints are exclusive: at={at!r} names the checkpoints itself, "
                f"checkpoints={checkpoints!r} spaces them evenly; give one of them")
        ts = check_at(at)
        if ts[-1] + horizon > n_scans:
            last = n_scans - horizon
            fit = [t for t in ts if t <= last]
            fix = (f"drop the checkpoints above {last} (keeping {fit}) or lower horizon" if fit
                   else f"use checkpoints <= {last} or lower horizon" if last >= 1
                   else f"lower horizon below {n_scans}")
            raise ValidationError(
                f"at={ts} reaches beyond the log: the last checkpoint {ts[-1]} is scored on "
                f"scans [{ts[-1]}, {ts[-1] + horizon}) (horizon {horizon}), the data has "
                f"{n_scans} scans; every checkpoint needs at + horizon <= {n_scans}: {fix}")
        return np.asarray(ts, dtype=np.int64)
    checkpoints = check_int("checkpoints", 10 if checkpoints is None else checkpoints,
                            minimum=1)
    if n_scans - horizon < checkpoints:
        raise ValidationError(
            f"protocol 'forward' with checkpoints={checkpoints} and horizon={horizon} needs at "
            f"least checkpoints + horizon = {checkpoints + horizon} scans, the data has "
            f"{n_scans}; lower --checkpoints or --horizon")
    c = np.arange(1, checkpoints + 1)
    return (c * (n_scans - horizon)) // checkpoints


@dataclass(eq=False)
class EvaluationPlan:
    """A training stream and the checkpoints at which the map built from it is scored.

    Sequential models absorb the stream in order and are scored at each checkpoint; batch
    models are fitted once per checkpoint on the first ``k`` elements. Protocols ``beams``,
    ``blocks`` and ``sparse`` have one checkpoint (after the whole stream), ``forward`` has
    ``checkpoints`` of them.

    Attributes
    ----------
    protocol, seed : str, int
    options : dict, the protocol's options (``keep_every``; ``horizon`` and ``checkpoints``
        or ``at``)
    train_index : (n_stream,) int, the original scan index (or scan id) of each stream element
    stream_lengths : list of int, the number of stream elements seen at each checkpoint (for
        ``forward``, the number of scans seen: ``at`` when given)
    tests : list of LabelledPoints, the test points of each checkpoint
    train_scans : ScanSequence or None, the stream as scans (restricted to training beams)
    """

    protocol: str
    seed: int
    options: dict
    train_index: np.ndarray
    stream_lengths: list[int]
    tests: list[LabelledPoints]
    train_scans: ScanSequence | None = None
    free_density: float = DEFAULT_FREE_DENSITY
    margin: float = DEFAULT_MARGIN
    _train_parts: list[LabelledPoints] | None = field(default=None, repr=False)
    _source: tuple | None = field(default=None, repr=False)

    def __len__(self) -> int:
        return int(self.train_index.size)

    @property
    def n_checkpoints(self) -> int:
        return len(self.stream_lengths)

    def iter_train_points(self) -> Iterator[LabelledPoints]:
        """The training points of each stream element, in order (seeded: the same points for
        every model and every call)."""
        if self._train_parts is not None:
            yield from self._train_parts
            return
        rng = np.random.default_rng([self.seed, 104729])
        for i, s in enumerate(self.train_scans):
            beams = None
            if self._source is not None:
                # sample the original scan's training beams: the points keep their beam ids
                scans, hold = self._source
                j = int(self.train_index[i])
                s, beams = scans[j], np.flatnonzero(hold._train_mask(j))
            yield scan_to_points(s, free_density=self.free_density, margin=self.margin,
                                 scan_index=int(self.train_index[i]), beams=beams,
                                 random_state=rng)

    def train_points(self, k: int | None = None) -> LabelledPoints:
        """Training points of the first ``k`` stream elements (all by default)."""
        k = len(self) if k is None else int(k)
        parts = []
        for i, pts in enumerate(self.iter_train_points()):
            if i >= k:
                break
            parts.append(pts)
        return LabelledPoints.concatenate(parts) if parts else LabelledPoints.empty()


def make_forward(scans: ScanSequence, seed: int = 0, *, horizon: int = 10,
                 checkpoints: int | None = None, at=None,
                 free_density: float = DEFAULT_FREE_DENSITY,
                 margin: float = DEFAULT_MARGIN) -> EvaluationPlan:
    """The ``forward`` protocol: train on scans ``[0, t)``, test on all beams of
    ``[t, t + horizon)`` at each checkpoint ``t`` of :func:`forward_checkpoints` (``checkpoints``
    evenly spaced, default 10, or exactly ``at``: the map has seen ``t`` scans when scored)."""
    seed = check_int("seed", seed)
    ts = forward_checkpoints(len(scans), horizon, checkpoints, at=at)
    options = ({"horizon": horizon, "at": [int(t) for t in ts]} if at is not None else
               {"horizon": horizon, "checkpoints": 10 if checkpoints is None else checkpoints})
    tests = []
    for c, t in enumerate(ts):
        rng = np.random.default_rng([seed, 7919, c])
        tests.append(LabelledPoints.concatenate([
            scan_to_points(scans[i], scan_index=i, free_density=free_density, margin=margin,
                           random_state=rng) for i in range(t, t + horizon)]))
    n = int(ts[-1])
    stream = ScanSequence([scans[i] for i in range(n)], scans.source, dict(scans.metadata))
    return EvaluationPlan("forward", seed, options, np.arange(n, dtype=np.int64),
                          [int(t) for t in ts], tests, stream, free_density, margin)


def make_plan(data: ScanSequence | LabelledPoints, protocol: str = "beams", seed: int = 0, *,
              keep_every: int | None = None, horizon: int | None = None,
              checkpoints: int | None = None, at=None,
              free_density: float = DEFAULT_FREE_DENSITY,
              margin: float = DEFAULT_MARGIN) -> EvaluationPlan:
    """The :class:`EvaluationPlan` of any protocol, for scans or for point data.

    Every option is checked (:func:`check_protocol_options`; ``at`` and ``keep_every`` also
    against the data) before any point is sampled.

    Examples
    --------
    >>> import numpy as np
    >>> from potmap.data import Scan, ScanSequence
    >>> seq = ScanSequence([Scan([i, 0, 0], np.linspace(-1, 1, 16), np.ones(16), 5.0)
    ...                     for i in range(30)])
    >>> plan = make_plan(seq, "forward", horizon=5, checkpoints=5)
    >>> plan.stream_lengths
    [5, 10, 15, 20, 25]
    >>> make_plan(seq, "forward", horizon=5, at=[1, 2, 4]).stream_lengths
    [1, 2, 4]
    >>> sparse, beams = make_plan(seq, "sparse"), make_plan(seq, "beams")
    >>> bool(np.array_equal(sparse.tests[0].X, beams.tests[0].X))
    True
    """
    opts = check_protocol_options(protocol, keep_every=keep_every, horizon=horizon,
                                  checkpoints=checkpoints, at=at)
    seed = check_int("seed", seed)
    if isinstance(data, LabelledPoints):
        return _points_plan(data, protocol, seed, opts)
    if not isinstance(data, ScanSequence):
        raise ValidationError(
            f"data must be a ScanSequence or LabelledPoints, got {type(data).__name__}")
    if len(data) == 0:
        raise ValidationError("data has no scans")
    check_has_returns(data)
    if protocol == "forward":
        return make_forward(data, seed, free_density=free_density, margin=margin, **opts)
    hold = make_holdout(data, protocol, seed, **opts)
    test = hold.test_points(data, free_density=free_density, margin=margin)
    train, idx = hold.train_scans(data)
    return EvaluationPlan(protocol, seed, opts, idx, [len(train)], [test], train, free_density,
                          margin, _source=(data, hold))


def _points_plan(points: LabelledPoints, protocol: str, seed: int, opts: dict) -> EvaluationPlan:
    if protocol == "forward":
        ids = np.unique(points.scan)
        ts = forward_checkpoints(ids.size, **opts)
        tests = [points.select(np.isin(points.scan, ids[t:t + opts["horizon"]])) for t in ts]
        train = points.select(np.isin(points.scan, ids[:ts[-1]]))
        lengths = [int(t) for t in ts]
    else:
        train, test = split_points(points, protocol, seed, **opts)
        tests, lengths = [test], None
    order = np.argsort(train.scan, kind="stable")
    sid, starts = np.unique(train.scan[order], return_index=True)
    parts = [train.select(np.sort(order[a:b]))
             for a, b in zip(starts, np.r_[starts[1:], order.size], strict=True)]
    return EvaluationPlan(protocol, seed, opts, sid.astype(np.int64),
                          lengths or [len(parts)], tests, None, _train_parts=parts)
