"""The scan driver: the one loop that walks a stream of scans and feeds a model.

:func:`drive` takes a model and a stream of **steps**, one per scan (a :class:`Step`: the
scan, optionally its labelled training points and its scan index), and for every step:

1. scores every checkpoint due before it (a checkpoint is a stream length ``at`` and
   something to score; ``at = k`` is scored when the model has seen ``k`` steps, so
   ``at = len(stream)`` is scored after the last step);
2. feeds the model through the one ``partial_fit`` its signature asks for
   (:func:`feed_form`):

   * ``"points"``: ``partial_fit(X, y)`` with the step's points (a step with no point is
     skipped, as a scan whose beams all lack a return gives none): BHM, the kNN floor;
   * ``"scan"``: ``partial_fit(scan)`` or ``partial_fit(scan, scan_index=i)``: OctoMap,
     :class:`~potmap.transport.ParameterTransport`;
   * ``"both"``: ``partial_fit(scan, X, y[, scan_index=i])``: a model that takes the scan and
     its points, like :class:`~potmap.transport.OnlineRePOT`;

   a step without the points its model needs has them sampled from its scan
   (:func:`potmap.data.scan_to_points`, one generator for the whole stream), except for a
   ``"both"`` model whose ``X`` and ``y`` are optional: it gets the scan alone and draws
   them itself;
3. times the step (milliseconds, from asking the stream for it to the end of the fit, so the
   sampling of its points is included, whether the stream or the driver samples them), then
   calls ``on_step(i, step, model, ms)`` and ``progress(i + 1, n)``.

It returns a :class:`DriveResult` (the checkpoint scores, the time of every step, the total fit
time and the number of training items). It lives in the models layer and imports no
estimator: every layer that fits a map may use it. :func:`potmap.models.pipeline.map_scans`
(fit to the end) and :func:`potmap.evaluation.runner.evaluate` (fit, score, fit on) are fronts
of it.
"""

from __future__ import annotations

import inspect
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .._validation import check_random_state
from ..data.points import LabelledPoints
from ..data.sampling import check_sampling, scan_to_points
from ..data.scan import Scan
from ..errors import ValidationError

__all__ = ["Step", "ScanStream", "DriveResult", "drive", "feed_form", "FEED_FORMS"]

#: the ways :func:`drive` feeds a model (see :func:`feed_form`)
FEED_FORMS = ("points", "scan", "both")


@dataclass(frozen=True)
class Step:
    """One step of a stream: a scan, optionally its labelled training points and its index.

    ``index`` is what a model that takes ``scan_index`` gets (default: the step's position).
    """

    scan: Scan | None = None
    points: LabelledPoints | None = None
    index: int | None = None


class ScanStream:
    """A stream of :class:`Step` s, built lazily from parallel sequences.

    Parameters
    ----------
    scans : sequence of Scan, optional
    points : iterable of LabelledPoints, optional
        One per step; may be lazy (a generator that samples each scan's points when asked, as
        :meth:`potmap.data.splits.EvaluationPlan.iter_train_points` does): the driver times
        the drawing of a step's points with the step.
    index : sequence of int, optional
        The scan index of each step (default: its position).
    n : int, optional
        The number of steps, where neither ``scans`` nor ``index`` says it.

    Examples
    --------
    >>> from potmap.sim import simulate
    >>> scans = simulate("indoor", n_scans=3, seed=0)
    >>> [s.index for s in ScanStream(scans, index=[4, 5, 6])]
    [4, 5, 6]
    """

    def __init__(self, scans: Sequence[Scan] | None = None,
                 points: Iterable[LabelledPoints] | None = None,
                 index: Sequence[int] | None = None, *, n: int | None = None):
        sizes = {name: len(v) for name, v in (("scans", scans), ("index", index))
                 if v is not None}
        if n is not None:
            if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
                raise ValidationError(f"n must be an integer >= 0, got {n!r}")
            sizes["n"] = int(n)
        if not sizes and points is not None and hasattr(points, "__len__"):
            sizes["points"] = len(points)
        if not sizes:
            raise ValidationError("a ScanStream needs scans, index or n (its length), got "
                                  "none of them")
        if len(set(sizes.values())) > 1:
            raise ValidationError(f"the lengths of a ScanStream's parts must agree, got "
                                  f"{sizes}")
        self.scans, self.points, self.index = scans, points, index
        self._n = next(iter(sizes.values()))

    @classmethod
    def of_points(cls, points: LabelledPoints) -> ScanStream:
        """One step per scan id of ``points``, in increasing order of the id (a stable sort:
        each step keeps its points in their order); ``index`` is the scan id."""
        order = np.argsort(points.scan, kind="stable")
        ids, starts = np.unique(points.scan[order], return_index=True)
        ends = np.r_[starts[1:], order.size]
        parts = [points.select(order[a:b]) for a, b in zip(starts, ends, strict=True)]
        return cls(points=parts, index=[int(i) for i in ids])

    def __len__(self) -> int:
        return self._n

    def __iter__(self) -> Iterator[Step]:
        pts = iter(self.points) if self.points is not None else None
        for i in range(self._n):
            yield Step(None if self.scans is None else self.scans[i],
                       None if pts is None else next(pts),
                       i if self.index is None else int(self.index[i]))


@dataclass
class DriveResult:
    """What :func:`drive` gives back.

    Attributes
    ----------
    scores : list, what each checkpoint's ``score`` returned, in the checkpoints' order
    times_ms : (n_steps,) float, milliseconds of every step (drawing its points included)
    fit_s : float, the steps' total time in seconds (scoring excluded)
    n_train : int, training items fed: points (``"points"``, ``"both"``) or beams (``"scan"``)
    n_steps : int
    """

    scores: list = field(default_factory=list)
    times_ms: np.ndarray = field(default_factory=lambda: np.zeros(0))
    fit_s: float = 0.0
    n_train: int = 0
    n_steps: int = 0


def feed_form(model: Any) -> str:
    """How :func:`drive` feeds ``model``, from the signature of its ``partial_fit``.

    ``"both"`` where it takes a scan and ``X, y`` (``partial_fit(scan, X, y)``), ``"points"``
    where it takes ``y`` (``partial_fit(X, y)``), else ``"scan"``.

    Examples
    --------
    >>> from potmap.models import BayesianHilbertMap
    >>> feed_form(BayesianHilbertMap())
    'points'
    """
    fit = getattr(model, "partial_fit", None)
    if not callable(fit):
        raise ValidationError(f"model must have a partial_fit method (a sequential model), "
                              f"got a {type(model).__name__}")
    names = inspect.signature(fit).parameters
    if "y" not in names:
        return "scan"
    return "both" if "X" in names and next(iter(names)) != "X" else "points"


def _takes_index(model: Any) -> bool:
    return "scan_index" in inspect.signature(model.partial_fit).parameters


def _points_optional(model: Any) -> bool:
    """Whether ``model.partial_fit(scan, X, y)`` may be called without ``X`` and ``y``."""
    ps = inspect.signature(model.partial_fit).parameters
    return all(ps[k].default is not inspect.Parameter.empty for k in ("X", "y") if k in ps)


def _predict(model, target) -> np.ndarray:
    """The default score of a checkpoint: P(occupied) at the target's points."""
    return model.predict_proba(target.X)[:, 1]


def _check_checkpoints(checkpoints, n: int) -> list[tuple[int, Any]]:
    out, last = [], 0
    for c in checkpoints:
        try:
            at, target = c
        except (TypeError, ValueError):
            raise ValidationError(f"checkpoints must be (at, target) pairs, got {c!r}") from None
        if isinstance(at, bool) or not isinstance(at, (int, np.integer)):
            raise ValidationError(f"a checkpoint's at must be an int (a stream length), got "
                                  f"{at!r}")
        if not last <= at <= n:
            raise ValidationError(f"checkpoints' at must be non-decreasing, in [0, {n}] (the "
                                  f"stream's length), got {int(at)} after {last}")
        out.append((int(at), target))
        last = int(at)
    return out


class _Feeder:
    """Feeds one model one step at a time, in the form its signature asks for."""

    def __init__(self, model, form: str, sampling: dict, random_state):
        self.model, self.form, self.sampling = model, form, sampling
        self.with_index = form != "points" and _takes_index(model)
        self.samples_itself = form == "both" and _points_optional(model)
        self._random_state, self._rng = random_state, None

    def points(self, step: Step, i: int) -> LabelledPoints:
        if step.points is not None:
            return step.points
        if not isinstance(step.scan, Scan):
            raise ValidationError(f"step {i} must have points or a Scan to sample them from "
                                  f"({type(self.model).__name__} takes points), got "
                                  f"points=None, scan={type(step.scan).__name__}")
        if self._rng is None:  # one generator for the whole stream, made when first needed
            rs = self._random_state
            self._rng = check_random_state(getattr(self.model, "random_state", None)
                                           if rs is None else rs)
        fd, mg, fr = self.sampling["free_density"], self.sampling["margin"], \
            self.sampling["free_range"]
        return scan_to_points(step.scan, free_density=fd, margin=mg, free_range=fr,
                              scan_index=i if step.index is None else step.index,
                              random_state=self._rng)

    def __call__(self, step: Step, i: int) -> int:
        m = self.model
        if self.form == "points":
            pts = self.points(step, i)
            if len(pts):  # a scan whose beams all lack a return gives no point
                m.partial_fit(pts.X, pts.y)
            return len(pts)
        if step.scan is None:
            raise ValidationError(f"step {i} has no scan: {type(m).__name__}.partial_fit "
                                  "takes a scan")
        if not isinstance(step.scan, Scan):
            raise ValidationError(f"scans must hold Scan objects, got a "
                                  f"{type(step.scan).__name__} at position {i}")
        kw = {"scan_index": i if step.index is None else step.index} if self.with_index else {}
        if self.form == "scan":
            m.partial_fit(step.scan, **kw)
            return int(step.scan.n_beams)
        if step.points is None and self.samples_itself:
            # a model that draws a scan's points itself when given none (OnlineRePOT, seeded
            # per scan) is left to do so
            m.partial_fit(step.scan, **kw)
            return 0
        pts = self.points(step, i)
        m.partial_fit(step.scan, pts.X, pts.y, **kw)
        return len(pts)


def _as_step(item, i: int) -> Step:
    if isinstance(item, Step):
        return item
    if isinstance(item, Scan):
        return Step(item, None, i)
    raise ValidationError(f"steps must hold Step or Scan objects, got a {type(item).__name__} "
                          f"at position {i}")


def drive(model, steps: Iterable[Step | Scan], *,
          checkpoints: Iterable[tuple[int, Any]] = (),
          score: Callable[[Any, Any], Any] | None = None,
          on_step: Callable[[int, Step, Any, float], None] | None = None,
          progress: Callable[[int, int], None] | None = None,
          free_density: float | None = None, margin: float | None = None,
          free_range: float | None = None, random_state=None,
          feed: Callable[[Any, Step, int], int] | None = None) -> DriveResult:
    """Walk ``steps`` in order, feed each one to ``model``, score at the checkpoints.

    Parameters
    ----------
    model : a sequential model
        Fed by the ``partial_fit`` its signature asks for (:func:`feed_form`; module
        docstring), unless ``feed`` is given.
    steps : sized iterable of Step or Scan
        A :class:`ScanStream`, a list of steps, or scans (a ScanSequence: step ``i`` is scan
        ``i`` with index ``i``). It must have a length.
    checkpoints : iterable of (at, target)
        ``score(model, target)`` is called before the step at position ``at`` (so with ``at``
        steps seen; ``at = len(steps)`` after the last step); ``at`` non-decreasing, in
        ``[0, len(steps)]``.
    score : callable, optional
        ``score(model, target)``; default ``model.predict_proba(target.X)[:, 1]``.
    on_step : callable, optional
        ``on_step(i, step, model, ms)`` after step ``i`` (``ms``: its time).
    progress : callable, optional
        ``progress(done, total)`` after each step.
    free_density, margin, free_range : float, optional
        How the driver samples the points of a step that has a scan but no points, for a model
        that takes points (defaults of :mod:`potmap.data.sampling`).
    random_state : None, int or numpy Generator, optional
        Seeds that sampling (one generator for the whole stream); default the model's
        ``random_state``.
    feed : callable, optional
        ``feed(model, step, i) -> n_items``, instead of a ``partial_fit`` (the model may then
        be anything ``score`` understands).

    Returns
    -------
    DriveResult

    Raises
    ------
    ValidationError
        For a model without ``partial_fit`` (and no ``feed``), steps without a length, a step
        that is neither a Step nor a Scan, a step without what its model needs, or checkpoints
        out of order or past the end; each before the work it would spoil.

    Examples
    --------
    >>> from potmap.models.knn import KNNVote
    >>> from potmap.data import scans_to_points
    >>> from potmap.sim import simulate
    >>> scans = simulate("indoor", n_scans=4, seed=0)
    >>> test = scans_to_points(scans, random_state=1)
    >>> r = drive(KNNVote(), scans, checkpoints=[(2, test), (4, test)], random_state=0)
    >>> r.n_steps, r.times_ms.shape, len(r.scores), r.scores[1].shape == (len(test),)
    (4, (4,), 2, True)
    """
    if feed is None:
        form = feed_form(model)
        sampling = {k: v for k, v in (("free_density", free_density), ("margin", margin),
                                      ("free_range", free_range)) if v is not None}
        if form == "scan" and sampling:
            raise ValidationError(
                f"{sorted(sampling)} must be None for {type(model).__name__}, which takes "
                f"whole scans (set its own parameters instead), got {sampling}")
        feeder = _Feeder(model, form, dict(zip(
            ("free_density", "margin", "free_range"),
            check_sampling(free_density, margin, free_range), strict=True)), random_state)
        if form != "scan" and random_state is not None:
            check_random_state(random_state)  # a bad seed is an error before any work

        def run_step(step: Step, i: int) -> int:
            return feeder(step, i)
    else:
        if not callable(feed):
            raise ValidationError(f"feed must be callable (feed(model, step, i) -> n_items), "
                                  f"got {feed!r}")

        def run_step(step: Step, i: int) -> int:
            return int(feed(model, step, i))
    if not hasattr(steps, "__len__"):
        raise ValidationError(f"steps must have a length (a list, a ScanSequence or a "
                              f"ScanStream), got a {type(steps).__name__}")
    n = len(steps)
    pending = _check_checkpoints(checkpoints, n)
    score = _predict if score is None else score
    res = DriveResult()
    times: list[float] = []
    it = iter(steps)
    k = 0
    for i in range(n):
        while k < len(pending) and pending[k][0] == i:
            res.scores.append(score(model, pending[k][1]))
            k += 1
        t0 = time.perf_counter()
        step = _as_step(next(it), i)
        res.n_train += run_step(step, i)
        dt = time.perf_counter() - t0
        res.fit_s += dt
        times.append(dt * 1e3)
        if on_step is not None:
            on_step(i, step, model, dt * 1e3)
        if progress is not None:
            progress(i + 1, n)
    for _, target in pending[k:]:  # at == n: after the last step
        res.scores.append(score(model, target))
    res.times_ms = np.asarray(times, dtype=np.float64)
    res.n_steps = n
    return res
