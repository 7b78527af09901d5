"""Score POT and RePOT on the same held-out splits as every other potmap model.

The target is split by :func:`potmap.data.splits.make_plan` (same protocol, seed and test
points as BHM and OctoMap), kernels are transported into the **training** beams of every scan
in order (POT is sequential). ``repot`` is online RePOT
(:class:`~potmap.transport.repot_online.OnlineRePOT`): each training scan transported, then
its training points (exactly BHM's) absorbed by the sequential BHM update. ``repot-batch``
(the batch RePOT, refitted at every checkpoint of the protocol) is fitted on the training
beams' points only.
"""

from __future__ import annotations

import time

import numpy as np

from .._validation import check_in
from ..data.splits import EvaluationPlan
from ..errors import ValidationError
from ..models.driver import ScanStream, drive
from .runs import Run

__all__ = ["run_transfer", "TRANSFER_MODELS"]

TRANSFER_MODELS = ("pot", "repot", "repot-batch")


def run_transfer(plan: EvaluationPlan, model: str, atoms, params: dict, seed: int,
                 progress=None):
    """Run POT or RePOT over ``plan``; returns a :class:`~potmap.evaluation.runs.Run`."""
    from ..models.repot import RePOT
    from ..transport import AtomDictionary, ParameterTransport
    from ..transport.config import SectorConfig, TransportConfig
    from ..transport.settings import resolve_config

    check_in("model", model, TRANSFER_MODELS)
    if atoms is None:
        raise ValidationError(f"model {model!r} needs atoms: pass atoms= (or --atoms FILE)")
    if not isinstance(atoms, AtomDictionary):
        atoms = AtomDictionary.load(atoms)
    params = dict(params)
    repot_params = params.pop("repot_params", None) or {}
    if model == "repot":
        return _run_online(plan, atoms, params, repot_params, seed, progress)
    # the plan's free-point density, as every other model gets it
    cfg, run = resolve_config(params, TransportConfig(
        sectors=SectorConfig(free_density=plan.free_density)), func="evaluate", stacklevel=6)
    run.setdefault("random_state", seed)
    scans, idx = plan.train_scans, plan.train_index
    t_all = time.perf_counter()
    pt = ParameterTransport(atoms, cfg, **run).prepare()
    state = {"refine_s": 0.0, "n_train": 0, "km": None}

    def predict(_, test):
        km = pt.kernel_map_
        if model == "repot-batch":
            k = len(pt.adapt_ms_per_scan_)
            train = plan.train_points(k)
            t0 = time.perf_counter()
            rep = RePOT(km, **repot_params).fit(train)
            state["refine_s"] += time.perf_counter() - t0
            rep.assert_not_fitted_on(test)
            km = rep.kernel_map_
            state["n_train"] = len(train)
        state["km"] = km
        return km.predict_proba(test.X)[:, 1] if len(km) else np.full(len(test), 0.5)

    r = drive(pt, ScanStream(scans, index=idx), checkpoints=_checkpoints(plan), score=predict,
              progress=progress)
    p, n_beams = r.scores, r.n_train
    pt.warn_unconverged()
    fit_s = time.perf_counter() - t_all
    n_scans = max(1, len(plan))
    adapt = float(np.median(pt.adapt_ms_per_scan_)) if pt.adapt_ms_per_scan_ else 0.0
    ch = pt.choices_
    km = state["km"]
    extra = {
        "adapt_ms_per_scan": adapt, "refine_s": float(state["refine_s"]),
        "n_kernels": len(km),
        "hq_converged_fraction": float(np.mean([c.hq_converged for c in ch])) if ch else 1.0,
        "n_atoms": len(atoms), "n_fits": plan.n_checkpoints if model == "repot-batch" else 1,
        "fit_ms_per_scan": float(fit_s * 1e3 / n_scans),
        "fit_ms_per_scan_median": adapt + state["refine_s"] * 1e3 / n_scans,
        "adapt_ms_per_scan_mean": (float(np.mean(pt.adapt_ms_per_scan_))
                                   if pt.adapt_ms_per_scan_ else 0.0),
        "n_transported_scans": int(pt.n_transported_),
    }
    n_train = state["n_train"] if model == "repot-batch" else n_beams
    return Run(p, np.asarray(pt.adapt_ms_per_scan_), fit_s, n_train, km, extra)


def _checkpoints(plan: EvaluationPlan) -> list:
    return list(zip(plan.stream_lengths, plan.tests, strict=True))


def _run_online(plan: EvaluationPlan, atoms, params: dict, repot_params: dict, seed: int,
                progress) -> Run:
    """Online RePOT over ``plan``: the same training points as BHM, scan by scan."""
    from ..transport.repot_online import OnlineRePOT

    rp = dict(repot_params)
    tp = dict(rp.pop("transport_params", None) or {}, **params)
    rp.setdefault("area", plan.train_scans.bounds())  # as BHM gets in evaluate
    rp.setdefault("random_state", seed)
    rp.setdefault("free_density", plan.free_density)
    t0 = time.perf_counter()
    est = OnlineRePOT(atoms, transport_params=tp, **rp).prepare()
    setup_s = time.perf_counter() - t0
    # the same training points as BHM, drawn scan by scan (timed with each step)
    stream = ScanStream(plan.train_scans, plan.iter_train_points(), plan.train_index)
    r = drive(est, stream, checkpoints=_checkpoints(plan), progress=progress)
    p, times, fit_s, n_train = r.scores, r.times_ms, r.fit_s, r.n_train
    pt = est.transport_
    pt.warn_unconverged()
    ch = pt.choices_
    adapt = np.asarray(pt.adapt_ms_per_scan_) if pt.adapt_ms_per_scan_ else np.zeros(1)
    extra = {"adapt_ms_per_scan": float(np.median(adapt)),
             "adapt_ms_per_scan_mean": float(adapt.mean()), "refine_s": 0.0,
             "n_kernels": len(est.to_kernel_map()),
             "hq_converged_fraction": float(np.mean([c.hq_converged for c in ch])) if ch else 1.0,
             "n_atoms": len(atoms), "n_fits": 1, "setup_s": float(setup_s),
             "n_transported_scans": int(est.n_transported_), "n_primed": int(est.n_primed_)}
    return Run(p, times, fit_s, n_train, est, extra)
