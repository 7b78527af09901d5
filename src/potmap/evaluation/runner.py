"""Fit a model on the training part of a dataset and score it on the held-out part.

:func:`evaluate` is the one-call Python equivalent of ``potmap evaluate``: every model sees
exactly the same split for a given protocol and seed.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from .._validation import check_in
from ..data.points import LabelledPoints
from ..data.sampling import DEFAULT_FREE_DENSITY, DEFAULT_MARGIN
from ..data.scan import ScanSequence
from ..data.splits import make_holdout, split_points
from ..errors import ValidationError
from .metrics import Metrics, compute_metrics

__all__ = ["EvaluationResult", "evaluate", "make_model", "MODELS", "raster", "time_query"]

log = logging.getLogger(__name__)

MODELS = ("bhm", "octomap", "abhm", "pot", "repot")
TRANSFER = ("pot", "repot")


@dataclass
class EvaluationResult:
    """What ``potmap evaluate --json`` prints."""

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

    def as_dict(self) -> dict:
        return asdict(self)

    @property
    def metrics(self) -> Metrics:
        return Metrics(self.acc, self.auc, self.nll, self.n_test, -1, -1)


def make_model(name: str, **params):
    """A fresh, unfitted model by name (``bhm`` or ``octomap``) with keyword parameters."""
    check_in("model", name, MODELS)
    if name in TRANSFER:
        raise ValidationError(f"model {name!r} is built from atoms: use evaluate(..., atoms=...)")
    if name == "abhm":
        from ..models.abhm import AutomorphingHilbertMap

        return AutomorphingHilbertMap(**params)
    if name == "bhm":
        from ..models.bhm import BayesianHilbertMap

        return BayesianHilbertMap(**params)
    from ..models.octomap import OctoMapBaseline

    return OctoMapBaseline(**params)


def raster(bounds, resolution: float) -> tuple[np.ndarray, tuple[int, int]]:
    """Cell centres of a raster over ``bounds = (xmin, ymin, xmax, ymax)``, row-major from the
    lower-left; returns ``(points (ny*nx, 2), (ny, nx))``."""
    xmin, ymin, xmax, ymax = bounds
    xs = np.arange(xmin + resolution / 2, xmax, resolution)
    ys = np.arange(ymin + resolution / 2, ymax, resolution)
    gx, gy = np.meshgrid(xs, ys)
    return np.column_stack([gx.ravel(), gy.ravel()]), (ys.size, xs.size)


def time_query(model, bounds, *, max_points: int = 1_000_000, resolution: float = 0.1) -> float:
    """Microseconds per point to predict a full map raster (at most ``max_points`` points)."""
    xmin, ymin, xmax, ymax = bounds
    area = max((xmax - xmin) * (ymax - ymin), 1e-9)
    res = max(resolution, float(np.sqrt(area / max_points)))
    pts, _ = raster(bounds, res)
    t0 = time.perf_counter()
    model.predict_proba(pts)
    return (time.perf_counter() - t0) / max(pts.shape[0], 1) * 1e6


def evaluate(data: ScanSequence | LabelledPoints, model: str = "bhm", *, protocol: str = "beams",
             seed: int = 0, params: dict | None = None, free_density: float = DEFAULT_FREE_DENSITY,
             margin: float = DEFAULT_MARGIN, measure_query: bool = True,
             progress: Callable[[int, int], None] | None = None,
             atoms=None) -> EvaluationResult:
    """Fit ``model`` on the training part of ``data`` and score it on the held-out part.

    Scan data are mapped sequentially, scan by scan (``partial_fit``); ``fit_ms_per_scan`` is
    the mean and ``fit_ms_per_scan_median`` the median time per training scan, including the
    beam sampling. Point data (no beams) are grouped by their scan id and mapped the same way.

    Parameters
    ----------
    data : ScanSequence or LabelledPoints
    model : {"bhm", "octomap", "abhm", "pot", "repot"}
        ``pot`` and ``repot`` transfer ``atoms`` (an AtomDictionary or its file) into the
        training scans; ``abhm`` fits the automorphing map by regions on the training points.
    protocol : {"beams", "blocks"}
    seed : int
    params : dict, optional
        Keyword parameters of the model.
    progress : callable, optional
        ``progress(done, total)`` after each training scan.

    Examples
    --------
    >>> from potmap.sim import simulate                     # doctest: +SKIP
    >>> r = evaluate(simulate("indoor", n_scans=20), "bhm")  # doctest: +SKIP
    """
    params = dict(params or {})
    check_in("model", model, MODELS)
    if model in TRANSFER:
        return _evaluate_transfer(data, model, protocol, seed, params, atoms, free_density,
                                  margin, measure_query, progress)
    if model == "abhm":
        return _evaluate_abhm(data, protocol, seed, params, free_density, margin, measure_query)
    est = make_model(model, **params)
    if isinstance(data, LabelledPoints):
        if model == "octomap":
            raise ValidationError("model 'octomap' needs scans (poses and beams), got point data")
        train, test = split_points(data, protocol, seed)
        if len(train) == 0 or len(test) == 0:
            raise ValidationError("the split left no training or no test points")
        # point data are grouped by scan id and mapped sequentially, like scans
        order = np.argsort(train.scan, kind="stable")
        ids, starts = np.unique(train.scan[order], return_index=True)
        bounds_pts = np.r_[data.X.min(0), data.X.max(0)]
        if model == "bhm" and est.area is None:
            est.area = tuple(bounds_pts)
        times = []
        t_all = time.perf_counter()
        for k, (a, b) in enumerate(zip(starts, np.r_[starts[1:], order.size], strict=True)):
            t0 = time.perf_counter()
            sel = order[a:b]
            est.partial_fit(train.X[sel], train.y[sel])
            times.append(time.perf_counter() - t0)
            if progress is not None:
                progress(k + 1, ids.size)
        fit_s = time.perf_counter() - t_all
        per_scan = np.array(times) * 1e3
        n_train, n_train_scans = len(train), int(np.unique(train.scan).size)
        bounds = (*data.X.min(0), *data.X.max(0))
    elif isinstance(data, ScanSequence):
        if len(data) == 0:
            raise ValidationError("data has no scans")
        hold = make_holdout(data, protocol, seed)
        test = hold.test_points(data, free_density=free_density, margin=margin)
        train_scans, _ = hold.train_scans(data)
        rng = np.random.default_rng([seed, 104729])
        times = []
        n_train = 0
        if model == "bhm" and est.area is None:
            est.area = train_scans.bounds()
        from ..data.sampling import scan_to_points

        t_all = time.perf_counter()
        for i, s in enumerate(train_scans):
            t0 = time.perf_counter()
            if model == "bhm":
                pts = scan_to_points(s, free_density=free_density, margin=margin, scan_index=i,
                                     random_state=rng)
                est.partial_fit(pts.X, pts.y)
                n_train += len(pts)
            else:
                est.partial_fit(s)
                n_train += int(s.n_beams)
            times.append(time.perf_counter() - t0)
            if progress is not None:
                progress(i + 1, len(train_scans))
        fit_s = time.perf_counter() - t_all
        per_scan = np.array(times) * 1e3
        n_train_scans = len(train_scans)
        bounds = data.bounds()
    else:
        raise ValidationError(
            f"data must be a ScanSequence or LabelledPoints, got {type(data).__name__}")
    if len(test) == 0:
        raise ValidationError("the hold-out has no test points")
    p = est.predict_proba(test.X)[:, 1]
    m = compute_metrics(test.y, p)
    q_us = time_query(est, bounds) if measure_query else float("nan")
    return EvaluationResult(
        model=model, protocol=protocol, seed=int(seed), acc=m.acc, auc=m.auc, nll=m.nll,
        n_train=int(n_train), n_test=m.n, n_train_scans=int(n_train_scans), fit_s=float(fit_s),
        fit_ms_per_scan=float(per_scan.mean()), fit_ms_per_scan_median=float(np.median(per_scan)),
        query_us_per_point=float(q_us), dataset=getattr(data, "source", ""),
        params={k: v for k, v in params.items() if isinstance(v, (int, float, str, bool, type(None)))},
    )


def _result_from_dict(d: dict) -> EvaluationResult:
    names = {f for f in EvaluationResult.__dataclass_fields__}
    return EvaluationResult(**{k: v for k, v in d.items() if k in names})


def _evaluate_transfer(data, model, protocol, seed, params, atoms, free_density, margin,
                       measure_query, progress) -> EvaluationResult:
    from ..transport import AtomDictionary, evaluate_transfer

    if atoms is None:
        raise ValidationError(f"model {model!r} needs atoms: pass atoms= (or --atoms FILE)")
    if not isinstance(atoms, AtomDictionary):
        atoms = AtomDictionary.load(atoms)
    if not isinstance(data, ScanSequence):
        raise ValidationError(f"model {model!r} needs scans (poses and beams), got point data")
    repot_params = params.pop("repot_params", None)
    d = evaluate_transfer(data, atoms, model, protocol, seed, params=params,
                          repot_params=repot_params, free_density=free_density, margin=margin,
                          measure_query=measure_query, progress=progress)
    return _result_from_dict(d)


def _evaluate_abhm(data, protocol, seed, params, free_density, margin, measure_query
                   ) -> EvaluationResult:
    from ..models.abhm import AutomorphingHilbertMap, TiledABHM

    if isinstance(data, LabelledPoints):
        train, test = split_points(data, protocol, seed)
        bounds = (*data.X.min(0), *data.X.max(0))
        n_scans = int(np.unique(train.scan).size)
    else:
        hold = make_holdout(data, protocol, seed)
        test = hold.test_points(data, free_density=free_density, margin=margin)
        train = hold.train_points(data, free_density=free_density, margin=margin)
        bounds = data.bounds()
        n_scans = len(hold.train_scans(data)[0])
    if len(train) == 0 or len(test) == 0:
        raise ValidationError("the split left no training or no test points")
    t0 = time.perf_counter()
    tile_kw = {k: params.pop(k) for k in ("region_size", "border") if k in params}
    km = TiledABHM(AutomorphingHilbertMap(random_state=seed, **params), random_state=seed,
                   **tile_kw).fit(train.X, train.y)
    fit_s = time.perf_counter() - t0
    m = compute_metrics(test.y, km.predict_proba(test.X)[:, 1])
    q_us = time_query(km, bounds) if measure_query else float("nan")
    return EvaluationResult(
        model="abhm", protocol=protocol, seed=int(seed), acc=m.acc, auc=m.auc, nll=m.nll,
        n_train=len(train), n_test=m.n, n_train_scans=n_scans, fit_s=fit_s,
        fit_ms_per_scan=fit_s * 1e3 / max(n_scans, 1),
        fit_ms_per_scan_median=fit_s * 1e3 / max(n_scans, 1), query_us_per_point=q_us,
        dataset=getattr(data, "source", ""), n_kernels=int(km.n_kernels_),
        params={k: v for k, v in params.items() if isinstance(v, (int, float, str, bool))})
