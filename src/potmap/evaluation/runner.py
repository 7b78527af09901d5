"""Fit a model on the training part of a dataset and score it on the held-out part.

:func:`evaluate` is the one-call Python equivalent of ``potmap evaluate``: every model sees
exactly the same split for a given protocol and seed (:func:`potmap.data.splits.make_plan`).
Sequential models (``knn``, ``bhm``, ``octomap``, ``pot``, ``repot``: online RePOT) absorb the
training stream once, in order, and are scored at each checkpoint of the protocol; batch models
(``abhm``, ``repot-batch``) are fitted once per checkpoint, and their time is reported as it is.
"""

from __future__ import annotations

import inspect
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field, fields, is_dataclass
from typing import Any

import numpy as np

from .._validation import check_in
from ..data.points import LabelledPoints
from ..data.raster import raster
from ..data.sampling import DEFAULT_FREE_DENSITY, DEFAULT_MARGIN
from ..data.scan import ScanSequence
from ..data.splits import EvaluationPlan, make_plan
from ..errors import ValidationError
from ..models.driver import ScanStream, drive, feed_form
from .metrics import Metrics, compute_metrics, reliability
from .registry import ModelSpec, check_model_params, make_model, model_names, model_spec
from .runs import Run, test_train_distances
from .transport_runs import TRANSFER_MODELS

__all__ = ["EvaluationResult", "evaluate", "evaluate_transfer", "make_model", "MODELS",
           "SEQUENTIAL", "raster", "time_query", "test_train_distances"]

log = logging.getLogger(__name__)

#: potmap's own models (:mod:`potmap.evaluation.builtin_models`); ``model_names()`` of
#: :mod:`potmap.evaluation.registry` has every registered one
MODELS = model_names()
#: models that absorb the training stream once, in order (the others are refitted per checkpoint)
SEQUENTIAL = tuple(n for n in MODELS if model_spec(n).sequential)


@dataclass
class EvaluationResult:
    """What ``potmap evaluate --json`` prints.

    ``acc``, ``auc`` and ``nll`` are over every test point (pooled over the checkpoints of
    ``forward``); ``acc_balanced`` and ``nll_balanced`` over a seeded subsample with as many
    free as occupied test points; ``ece`` is the expected calibration error over 15 equal-width
    probability bins; ``test_train_distance_median_m`` is the median distance from
    a test point to the nearest training point the model had seen when it was scored.

    ``per_checkpoint`` scores each checkpoint on its own test points: one dict per checkpoint,
    in order, with ``at`` (the number of training scans the map had seen when it was scored),
    ``n_test``, ``n_test_occupied``, ``n_test_free``, ``acc``, ``auc``, ``nll`` and ``ece``.
    ``forward`` has one entry per checkpoint; ``beams``, ``blocks`` and ``sparse`` have one
    entry, after the whole training stream, equal to the pooled scores. ``auc`` is None (JSON
    ``null``) where a checkpoint's test points are all of one class (AUC is undefined there).
    """

    model: str
    protocol: str
    seed: int
    acc: float
    auc: float
    nll: float
    n_train: int
    n_test: int
    n_train_scans: int
    fit_s: float
    fit_ms_per_scan: float
    fit_ms_per_scan_median: float
    query_us_per_point: float
    dataset: str = ""
    params: dict[str, Any] = field(default_factory=dict)
    adapt_ms_per_scan: float | None = None
    n_kernels: int | None = None
    acc_balanced: float = float("nan")
    nll_balanced: float = float("nan")
    ece: float = float("nan")
    #: the reliability diagram of the test points (15 bins: ``counts``, ``confidence``, the
    #: mean predicted P per bin, and ``frequency``, the fraction occupied; NaN for empty bins)
    reliability: dict = field(default_factory=dict)
    n_test_occupied: int = 0
    n_test_free: int = 0
    test_train_distance_median_m: float = float("nan")
    protocol_options: dict[str, Any] = field(default_factory=dict)
    n_checkpoints: int = 1
    per_checkpoint: list[dict[str, Any]] = field(default_factory=list)
    n_fits: int = 1
    refine_s: float | None = None
    adapt_ms_per_scan_mean: float | None = None
    n_transported_scans: int | None = None
    n_primed: int | None = None
    setup_s: float | None = None
    hq_converged_fraction: float | None = None
    n_atoms: int | None = None
    #: the fitted model that was scored (at the last checkpoint); not part of ``as_dict``
    estimator: Any = field(default=None, repr=False, compare=False)

    def as_dict(self) -> dict:
        """The JSON-able fields (everything but ``estimator``)."""
        def copy(v):
            if isinstance(v, dict):
                return {k: copy(e) for k, e in v.items()}
            return [copy(e) for e in v] if isinstance(v, list) else v

        return {f.name: copy(getattr(self, f.name)) for f in fields(self)
                if f.name != "estimator"}

    @property
    def metrics(self) -> Metrics:
        return Metrics(self.acc, self.auc, self.nll, self.n_test, self.n_test_occupied,
                       self.n_test_free, self.acc_balanced, self.nll_balanced, self.ece)


def time_query(model, bounds, *, max_points: int = 1_000_000, resolution: float = 0.1) -> float:
    """Microseconds per point to predict a full map raster (at most ``max_points`` points)."""
    xmin, ymin, xmax, ymax = bounds
    area = max((xmax - xmin) * (ymax - ymin), 1e-9)
    res = max(resolution, float(np.sqrt(area / max_points)))
    pts, _ = raster(bounds, res)
    t0 = time.perf_counter()
    model.predict_proba(pts)
    return (time.perf_counter() - t0) / max(pts.shape[0], 1) * 1e6


def _run_sequential(est, plan: EvaluationPlan, progress) -> Run:
    """A sequential model over ``plan`` by the scan driver, fed as its ``partial_fit`` asks
    (:func:`~potmap.models.driver.feed_form`): the stream's training points (their sampling
    timed with each step), the training scans with their scan index, or both."""
    form = feed_form(est)
    stream = ScanStream(plan.train_scans if form != "points" else None,
                        plan.iter_train_points() if form != "scan" else None,
                        plan.train_index)
    r = drive(est, stream, checkpoints=list(zip(plan.stream_lengths, plan.tests, strict=True)),
              progress=progress)
    return Run(r.scores, r.times_ms, r.fit_s, r.n_train, est)


def _run_batch(spec: ModelSpec, plan: EvaluationPlan, params: dict, seed: int) -> Run:
    """A batch points model: built and fitted afresh on all the training points at every
    checkpoint (``fit(X, y, groups=scan_ids)`` where its ``fit`` takes ``groups``)."""
    out, fit_s, n_train, est = [], 0.0, 0, None
    for k, test in zip(plan.stream_lengths, plan.tests, strict=True):
        train = plan.train_points(k)
        if len(train) == 0:
            raise ValidationError("the split left no training points")
        t0 = time.perf_counter()
        est = spec.factory(**params, **({"random_state": seed} if spec.seeded else {}))
        groups = "groups" in inspect.signature(est.fit).parameters
        est.fit(train.X, train.y, **({"groups": train.scan} if groups else {}))
        fit_s += time.perf_counter() - t0
        out.append(est.predict_proba(test.X)[:, 1])
        n_train = len(train)
    n_scans = max(plan.stream_lengths[-1], 1)
    extra = {"n_fits": len(plan.tests)}
    if getattr(est, "n_kernels_", None) is not None:
        extra["n_kernels"] = int(est.n_kernels_)
    return Run(out, np.full(n_scans, fit_s * 1e3 / n_scans), fit_s, n_train, est, extra)


def _run(spec: ModelSpec, plan: EvaluationPlan, data, params: dict, seed: int, progress,
         atoms) -> Run:
    """Run ``spec``'s model over ``plan``: its own ``run``, else by its input and whether it
    is sequential."""
    if spec.run is not None:
        return spec.run(plan, params, seed=seed, progress=progress, atoms=atoms)
    if not spec.sequential:
        return _run_batch(spec, plan, params, seed)
    est = spec.factory(**params, **({"random_state": seed} if spec.seeded else {}))
    if spec.area and est.area is None:
        est.area = (tuple(np.r_[data.X.min(0), data.X.max(0)])
                    if isinstance(data, LabelledPoints) else plan.train_scans.bounds())
    return _run_sequential(est, plan, progress)


def evaluate(data: ScanSequence | LabelledPoints, model: str = "bhm", *, protocol: str = "beams",
             seed: int = 0, params: dict | None = None, keep_every: int | None = None,
             horizon: int | None = None, checkpoints: int | None = None,
             at: list[int] | None = None,
             free_density: float = DEFAULT_FREE_DENSITY, margin: float = DEFAULT_MARGIN,
             measure_query: bool = True, progress: Callable[[int, int], None] | None = None,
             atoms=None) -> EvaluationResult:
    """Fit ``model`` on the training part of ``data`` and score it on the held-out part.

    Scan data are mapped sequentially, scan by scan (``partial_fit``); ``fit_ms_per_scan`` is
    the mean and ``fit_ms_per_scan_median`` the median time per training scan, including the
    beam sampling. Point data (no beams) are grouped by their scan id and mapped the same way.

    Parameters
    ----------
    data : ScanSequence or LabelledPoints
    model : {"knn", "bhm", "octomap", "abhm", "pot", "repot", "repot-batch"}
        ``knn`` is the floor (a vote of the 5 nearest training points, no map); ``pot``,
        ``repot`` (online RePOT) and ``repot-batch`` (the batch refinement) transfer ``atoms``
        (an AtomDictionary or its file) into the training scans;
        ``abhm`` fits the automorphing map by regions on the training points. Any model
        registered with :func:`potmap.evaluation.registry.register_model` too.
    protocol : {"beams", "blocks", "sparse", "forward"}
        See :mod:`potmap.data.splits`.
    seed : int
    params : dict, optional
        Keyword parameters of the model; one it does not take is a ValidationError naming
        what it takes (:func:`potmap.evaluation.registry.model_options`).
    keep_every : int, optional
        ``sparse`` only: training keeps every ``keep_every``-th non-test beam (default 8).
    horizon, checkpoints : int, optional
        ``forward`` only: scans scored after each checkpoint (default 10) and the number of
        evenly spaced checkpoints (default 10).
    at : list of int, optional
        ``forward`` only, instead of ``checkpoints``: the numbers of scans seen at which the map
        is scored (strictly increasing, >= 1, ``at[-1] + horizon`` at most the number of scans),
        e.g. ``[1, 2, 4, 8]`` for a cold start. Each checkpoint's scores are in
        ``per_checkpoint``.
    progress : callable, optional
        ``progress(done, total)`` after each training scan.

    Examples
    --------
    >>> from potmap.sim import simulate
    >>> seq = simulate("indoor", n_scans=30, seed=1)
    >>> r = evaluate(seq, "knn", protocol="forward", horizon=5, checkpoints=3,
    ...              measure_query=False)
    >>> r.n_checkpoints, r.auc > 0.5
    (3, True)
    >>> r = evaluate(seq, "knn", protocol="forward", horizon=5, at=[1, 2, 4],
    ...              measure_query=False)
    >>> [c["at"] for c in r.per_checkpoint]
    [1, 2, 4]
    """
    spec = model_spec(model)
    params = check_model_params(model, params)
    plan = make_plan(data, protocol, seed, keep_every=keep_every, horizon=horizon,
                     checkpoints=checkpoints, at=at, free_density=free_density, margin=margin)
    if spec.needs_scans and plan.train_scans is None:
        raise ValidationError(f"model {model!r} needs scans (poses and beams), got point data")
    if len(plan) == 0:
        raise ValidationError("the split left no training scans")
    if any(len(t) == 0 for t in plan.tests):
        raise ValidationError("the hold-out has no test points")
    if spec.warm_up is not None:
        spec.warm_up()  # e.g. BHM's compiled update: its JIT (or cache load) is not timed
    run = _run(spec, plan, data, params, seed, progress, atoms)
    return _result(plan, spec, run, data, params, measure_query)


def _recorded_params(params: dict) -> dict:
    """The scalar parameters of a result; a transport's configs give the fields that differ
    from their defaults, by their flat names (``{"delta": 0.125}``, as before the configs)."""
    if any(is_dataclass(v) for v in params.values()):
        from ..transport.settings import changed_settings

        params = changed_settings(params, {})
    return {k: v for k, v in params.items() if isinstance(v, (int, float, str, bool,
                                                               type(None)))}


def _reliability(y: np.ndarray, p: np.ndarray) -> dict:
    n, conf, freq = reliability(y, p)

    def as_list(a: np.ndarray) -> list:
        return [None if not np.isfinite(v) else float(v) for v in a]

    return {"counts": [int(v) for v in n], "confidence": as_list(conf),
            "frequency": as_list(freq)}


def _per_checkpoint(plan: EvaluationPlan, run: Run) -> list[dict[str, Any]]:
    """The scores of each checkpoint on its own test points (``auc`` None where undefined)."""
    out = []
    for k, test, p in zip(plan.stream_lengths, plan.tests, run.p, strict=True):
        m = compute_metrics(test.y, p, balance_seed=plan.seed)
        out.append({"at": int(k), "n_test": m.n, "n_test_occupied": m.n_occupied,
                    "n_test_free": m.n_free, "acc": m.acc,
                    "auc": m.auc if np.isfinite(m.auc) else None, "nll": m.nll, "ece": m.ece})
    return out


def _result(plan: EvaluationPlan, spec: ModelSpec, run: Run, data, params: dict,
            measure_query: bool) -> EvaluationResult:
    y = np.concatenate([t.y for t in plan.tests])
    p = np.concatenate(run.p)
    m = compute_metrics(y, p, balance_seed=plan.seed)
    dist = test_train_distances(plan)
    bounds = (*data.X.min(0), *data.X.max(0)) if isinstance(data, LabelledPoints) \
        else data.bounds()
    q_us = float("nan")
    if measure_query and (not spec.needs_atoms or run.extra.get("n_kernels", 1)):
        q_us = time_query(run.model, bounds)
    times = run.times_ms if run.times_ms.size else np.zeros(1)
    n_scans = plan.stream_lengths[-1]
    extra = dict(run.extra)
    median = extra.pop("fit_ms_per_scan_median", float(np.median(times)))
    return EvaluationResult(
        model=spec.name, protocol=plan.protocol, seed=int(plan.seed), acc=m.acc, auc=m.auc,
        nll=m.nll, n_train=int(run.n_train), n_test=m.n, n_train_scans=int(n_scans),
        fit_s=float(run.fit_s), fit_ms_per_scan=float(extra.pop("fit_ms_per_scan",
                                                                times.mean())),
        fit_ms_per_scan_median=float(median), query_us_per_point=float(q_us),
        dataset=getattr(data, "source", ""),
        params=_recorded_params(params),
        acc_balanced=m.acc_balanced, nll_balanced=m.nll_balanced, ece=m.ece,
        reliability=_reliability(y, p), n_test_occupied=m.n_occupied,
        n_test_free=m.n_free, test_train_distance_median_m=float(np.median(dist)),
        protocol_options=dict(plan.options), n_checkpoints=plan.n_checkpoints,
        per_checkpoint=_per_checkpoint(plan, run), estimator=run.model, **extra)


def evaluate_transfer(target, atoms, model: str = "pot", protocol: str = "beams",
                      seed: int = 0, *, params: dict | None = None,
                      repot_params: dict | None = None,
                      free_density: float = DEFAULT_FREE_DENSITY, margin: float = DEFAULT_MARGIN,
                      measure_query: bool = True, progress=None, **protocol_options) -> dict:
    """Transfer ``atoms`` into the training part of ``target`` and score on the held-out part.

    The dict form of :func:`potmap.evaluation.runner.evaluate` for ``pot`` and ``repot``:
    the fields of :class:`~potmap.evaluation.runner.EvaluationResult`, with
    ``adapt_ms_per_scan`` (median adaptation time per scan: ranking + transport +
    aggregation), ``refine_s`` (RePOT's refinement, summed over checkpoints; 0 for POT),
    ``n_kernels``, ``hq_converged_fraction`` and ``n_atoms``. ``fit_ms_per_scan_median`` is
    ``adapt_ms_per_scan`` plus ``refine_s`` spread over the scans; ``fit_s`` is the whole wall
    time.

    Parameters
    ----------
    target : ScanSequence
    atoms : AtomDictionary or path
    model : {"pot", "repot"}
    protocol : {"beams", "blocks", "sparse", "forward"}
    seed : int
    params : dict, optional
        Keyword parameters of :class:`~potmap.transport.pot.ParameterTransport`.
    repot_params : dict, optional
        Keyword parameters of :class:`~potmap.models.repot.RePOT`.
    **protocol_options
        ``keep_every``, ``horizon``, ``checkpoints``, ``at`` (see
        :func:`potmap.data.splits.make_plan`).

    Examples
    --------
    >>> r = evaluate_transfer(simulate("town2", n_scans=50), atoms, "repot")  # doctest: +SKIP
    >>> r["auc"], r["adapt_ms_per_scan"]                                       # doctest: +SKIP
    """
    from ..transport.pot import check_target

    check_in("model", model, TRANSFER_MODELS)
    target = check_target(target)
    params = dict(params or {})
    if repot_params:
        params["repot_params"] = repot_params
    return evaluate(target, model, protocol=protocol, seed=seed, params=params, atoms=atoms,
                    free_density=free_density, margin=margin, measure_query=measure_query,
                    progress=progress, **protocol_options).as_dict()
