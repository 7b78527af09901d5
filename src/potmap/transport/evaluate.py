"""Score POT and RePOT on the same held-out splits as every other potmap model.

:func:`evaluate_transfer` is the transfer counterpart of
:func:`potmap.evaluation.runner.evaluate`: the target is split by
:func:`potmap.data.splits.make_holdout` (same protocol, seed and test points as BHM and
OctoMap), kernels are transported into the **training** beams of every scan, RePOT (if asked)
is fitted on the training beams' points only, and both are scored on the test points.
"""

from __future__ import annotations

import time

import numpy as np

from .._validation import check_in
from ..data.sampling import DEFAULT_FREE_DENSITY, DEFAULT_MARGIN
from ..data.splits import make_holdout
from ..errors import ValidationError
from ..evaluation.metrics import compute_metrics
from .atoms import AtomDictionary
from .transfer import ParameterTransport, _check_target

__all__ = ["evaluate_transfer", "TRANSFER_MODELS"]

TRANSFER_MODELS = ("pot", "repot")


def evaluate_transfer(target, atoms: AtomDictionary, model: str = "pot", protocol: str = "beams",
                      seed: int = 0, *, params: dict | None = None,
                      repot_params: dict | None = None,
                      free_density: float = DEFAULT_FREE_DENSITY, margin: float = DEFAULT_MARGIN,
                      measure_query: bool = True, progress=None) -> dict:
    """Transfer ``atoms`` into the training part of ``target`` and score on the held-out part.

    Parameters
    ----------
    target : ScanSequence
    atoms : AtomDictionary
    model : {"pot", "repot"}
    protocol : {"beams", "blocks"}
    seed : int
    params : dict, optional
        Keyword parameters of :class:`~potmap.transport.transfer.ParameterTransport`.
    repot_params : dict, optional
        Keyword parameters of :class:`~potmap.transport.repot.RePOT`.
    progress : callable, optional
        ``progress(done, total)`` after each transferred scan.

    Returns
    -------
    dict
        The fields of :class:`potmap.evaluation.runner.EvaluationResult` (``model``,
        ``protocol``, ``seed``, ``acc``, ``auc``, ``nll``, ``n_train``, ``n_test``,
        ``n_train_scans``, ``fit_s``, ``fit_ms_per_scan``, ``fit_ms_per_scan_median``,
        ``query_us_per_point``, ``dataset``, ``params``) plus ``adapt_ms_per_scan`` (median
        adaptation time per scan: ranking + transport + aggregation), ``refine_s`` (RePOT's
        batch refinement, 0 for POT), ``n_kernels`` and ``hq_converged_fraction``.
        ``fit_ms_per_scan_median`` is ``adapt_ms_per_scan`` plus ``refine_s`` spread over the
        scans; ``fit_s`` is the whole wall time.

    Examples
    --------
    >>> r = evaluate_transfer(simulate("town2", n_scans=50), atoms, "repot")  # doctest: +SKIP
    >>> r["auc"], r["adapt_ms_per_scan"]                                       # doctest: +SKIP
    """
    check_in("model", model, TRANSFER_MODELS)
    target = _check_target(target)
    params = dict(params or {})
    params.setdefault("free_density", free_density)
    params.setdefault("random_state", seed)
    hold = make_holdout(target, protocol, seed)
    test = hold.test_points(target, free_density=free_density, margin=margin)
    if len(test) == 0:
        raise ValidationError("the hold-out has no test points")
    train_scans, idx = hold.train_scans(target)
    t_all = time.perf_counter()
    pt = ParameterTransport(atoms, **params).prepare()
    for j, (s, i) in enumerate(zip(train_scans, idx, strict=True)):
        pt.partial_fit(s, scan_index=int(i))
        if progress is not None:
            progress(j + 1, len(train_scans))
    pt._warn()
    km = pt.kernel_map_
    refine_s = 0.0
    n_train = int(sum(s.n_beams for s in train_scans))
    if model == "repot":
        from .repot import RePOT

        train = hold.train_points(target, free_density=free_density, margin=margin)
        t0 = time.perf_counter()
        rep = RePOT(km, **(repot_params or {})).fit(train)
        refine_s = time.perf_counter() - t0
        rep.assert_not_fitted_on(test)
        km = rep.kernel_map_
        n_train = len(train)
    fit_s = time.perf_counter() - t_all
    p = km.predict_proba(test.X)[:, 1]
    m = compute_metrics(test.y, p)
    q_us = float("nan")
    if measure_query and len(km):
        from ..evaluation.runner import time_query

        q_us = time_query(km, target.bounds())
    n_scans = max(1, len(train_scans))
    adapt = float(np.median(pt.adapt_ms_per_scan_)) if pt.adapt_ms_per_scan_ else 0.0
    ch = pt.choices_
    return {
        "model": model, "protocol": protocol, "seed": int(seed), "acc": m.acc, "auc": m.auc,
        "nll": m.nll, "n_train": n_train, "n_test": m.n, "n_train_scans": len(train_scans),
        "fit_s": float(fit_s), "fit_ms_per_scan": float(fit_s * 1e3 / n_scans),
        "fit_ms_per_scan_median": adapt + refine_s * 1e3 / n_scans,
        "query_us_per_point": float(q_us), "dataset": getattr(target, "source", ""),
        "params": {k: v for k, v in params.items()
                   if isinstance(v, (int, float, str, bool, type(None)))},
        "adapt_ms_per_scan": adapt, "refine_s": float(refine_s), "n_kernels": len(km),
        "hq_converged_fraction": float(np.mean([c.hq_converged for c in ch])) if ch else 1.0,
        "n_atoms": len(atoms),
    }
