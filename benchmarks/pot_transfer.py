"""Parameter optimal transport benchmark: speed, quality and memory.

Run with no arguments for the default table (about 10-20 minutes on 2 cores)::

    python benchmarks/pot_transfer.py                       # speed + quality (+ real data)
    python benchmarks/pot_transfer.py --json results/pot_transfer.json
    python benchmarks/pot_transfer.py --memory              # also the 2,000-scan memory run

Speed
    Adaptation per target scan (sectors, ranking, high-quality transport, hinge maps and
    aggregation: ``ParameterTransport.adapt_ms_per_scan_``) on simulated town2 scans of 360
    beams, 5 sectors, a dictionary of 6 atoms x 9 rotations and the authors' sample sizes (200
    hits / 50 free points for ranking, up to 1500 for the high-quality solve), with potmap's
    defaults; ``torch.set_num_threads(1)`` and ``n_jobs`` 1 and 2 (2: the hit and free-point
    solves of each stage in two threads on the two cores); the headline is the faster.
    Side by side, the *same pipeline* with every Sinkhorn solve replaced by one
    ``ot.da.SinkhornTransport`` call per problem, as the authors did (``method="sinkhorn"``,
    ``out_of_sample_map="ferradans"``, the barycentric map read with ``transform``): only the
    solver calls differ. Two comparisons, each at one eps and tolerance for both pipelines:
    potmap's defaults, and the authors' settings (``AUTHORS`` below); the JSON's
    ``speedup_vs_pot_library`` is the latter against plain Sinkhorn (the authors' 2020 POT),
    ``speedup_vs_pot_library_sinkhorn_log`` against the same calls with today's POT default
    solver. The POT-library pipelines run on fewer scans.
Quality
    Atoms from simulated town1, target simulated town2, protocol ``beams``: POT and RePOT AUC,
    and BHM fitted on the target (the core model, with its default and with the source's
    hinge spacing). Real data (skipped when absent): atoms from freiburg-079 transferred to
    csail and freiburg-101, RePOT AUC against the core BHM trained on the target.
Memory
    Peak resident memory (``ru_maxrss``) of a 2,000-scan simulated target transfer, in a fresh
    subprocess (``POTMAP_TRACEMALLOC=1`` adds peak Python allocations, 4x slower).
Online RePOT (``--online``)
    Atoms from freiburg-079 (ABHM sources, the defaults of ``potmap atoms build``; cached in
    ``--atom-cache``) into the first
    ``--online-scans`` scans of csail (dev) and freiburg-101 (test, report only), protocols
    ``beams``, ``sparse`` and ``forward``: every model of a (log, protocol) side by side in one
    process (``knn``, ``bhm``, ``bhm`` with a bias: online RePOT without its transport, ``pot``,
    ``repot``; on ``beams`` also ``abhm`` and ``repot-batch``); on csail also the fusion cell of
    before (half the source spacing), the calibrations and online RePOT transporting every
    scan at full size. Plus the fusion toy: one simulated town2 scan and 30 copies with
    jittered poses (sd 0.1 m), town1 atoms (1 m sources): the median |logit| of 30 scans over
    that of one, at the scan's hits (walls) and at free points, per fusion cell.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # no spinning OpenMP threads on shared cores

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from potmap._memory import peak_rss_mb  # noqa: E402
from potmap.errors import ConvergenceWarning  # noqa: E402
from potmap.evaluation import evaluate_transfer  # noqa: E402
from potmap.models.pipeline import map_scans  # noqa: E402
from potmap.transport import (  # noqa: E402
    AggregatorConfig,
    AtomDictionary,
    CouplingConfig,
    HingeMapConfig,
    KeyframeConfig,
    ParameterTransport,
    RankingConfig,
    build_atoms,
)
from potmap.transport.coupling import Coupler  # noqa: E402
from potmap.transport.ranking import Ranker  # noqa: E402
from potmap.transport.settings import fold_flat  # noqa: E402

DATA = Path(os.environ.get("POTMAP_SHARED_DATA",
                           Path(__file__).resolve().parents[1].parent / "shared" / "data"))
CARMEN = DATA / "radish-carmen-2d"


class POTLibraryRanker(Ranker):
    """The ranking step with every Sinkhorn solve done by one ``ot.da.SinkhornTransport``
    call (``method`` of its transport's ``METHOD``)."""

    METHOD = "sinkhorn"

    def _solve_rank(self, X, Y, a, b, init=None, tol=None):
        import ot

        c = self.config
        tol = c.tol if tol is None else tol
        X, Y, a, b = (t.double().numpy() for t in (X, Y, a, b))
        costs = np.zeros(X.shape[0])
        it_max, ok = 0, True
        for k in range(X.shape[0]):
            xs, xt = X[k][a[k] > 0], Y[k][b[k] > 0]
            st = ot.da.SinkhornTransport(reg_e=c.rank_eps, method=self.METHOD,
                                         max_iter=c.rank_max_iter, tol=tol,
                                         norm=None, out_of_sample_map="ferradans", log=True)
            st.fit(Xs=xs, Xt=xt)
            costs[k] = float(np.sum(st.cost_ * st.coupling_))
            n_it = int(st.log_.get("niter", 0) or 0)
            it_max = max(it_max, n_it)
            ok &= n_it < c.rank_max_iter
        return costs, ok, it_max, None


class POTLibraryCoupler(Coupler):
    """The coupling step by ``ot.da.SinkhornTransport``, one call per problem."""

    METHOD = "sinkhorn"

    def _solve(self, kind, src, tgt):
        import ot

        eps, tol, _ = self._settings(kind)
        T, conv, err = [], [], []
        it_max = 0
        # the same problem: eps in m^2 on the normalised points is eps / scale_m^2 on their
        # cost; eps_units="max-cost" is the authors' norm="max"
        relative = self.config.eps_units == "max-cost"
        reg = eps if relative else eps * self._cost_norm
        for xs, xt in zip(src, tgt, strict=True):
            st = ot.da.SinkhornTransport(reg_e=reg, method=self.METHOD,
                                         max_iter=self.config.hq_max_iter, tol=tol,
                                         norm="max" if relative else None,
                                         out_of_sample_map="ferradans", log=True)
            st.fit(Xs=xs, Xt=xt)
            T.append(st.transform(Xs=xs))
            P = st.coupling_
            e = float(np.abs(P.sum(1) - 1 / len(xs)).sum() + np.abs(P.sum(0) - 1 / len(xt)).sum())
            err.append(e)
            conv.append(e <= tol)
            it_max = max(it_max, int(st.log_.get("niter", 0) or 0))
        return T, np.array(conv), np.array(err), it_max


class POTLibraryTransport(ParameterTransport):
    """The same pipeline, every Sinkhorn solve done by one ``ot.da.SinkhornTransport`` call.

    ``METHOD = "sinkhorn"`` is the authors' 2020 behaviour (plain Sinkhorn-Knopp, POT's default
    then); :class:`POTLibraryLogTransport` runs the authors' calls with today's POT default
    (``sinkhorn_log``). ``out_of_sample_map="ferradans"`` in both (the 0.9.7 default,
    ``"continuous"``, gives NaN at these eps).
    """

    ranker = POTLibraryRanker
    coupler = POTLibraryCoupler


class _LogRanker(POTLibraryRanker):
    METHOD = "sinkhorn_log"


class _LogCoupler(POTLibraryCoupler):
    METHOD = "sinkhorn_log"


class POTLibraryLogTransport(POTLibraryTransport):
    """The authors' calls as they run with the installed POT (default ``method="sinkhorn_log"``)."""

    ranker = _LogRanker
    coupler = _LogCoupler


def _median(x):
    return float(np.median(x)) if len(x) else float("nan")


#: the authors' pipeline: their eps, tolerance and iteration limits, hinges moved by the hit
#: plan only, no anchor filter and no debiasing (f64 ranking: f32 cannot reach 1e-7)
#: (by field name, as the results record them; AUTHORS: the same as ParameterTransport configs)
AUTHORS_SETTINGS = dict(rank_eps=5e-3, hq_eps=5e-4, tol=1e-7, hq_tol=1e-7, rank_max_iter=1000,
                        hq_max_iter=2000, oos_points="hits", anchor_radius=None, debias=False,
                        rank_dtype=torch.float64)
AUTHORS = fold_flat("AUTHORS", {}, AUTHORS_SETTINGS, warn=False)
#: ... their hq_eps is a fraction of each problem's largest cost (norm="max")
AUTHORS["coupling"] = dataclasses.replace(AUTHORS["coupling"], eps_units="max-cost")


def _run(cls, atoms, scans, **kw):
    pt = map_scans(cls(atoms, **kw).prepare(), scans)
    n = len(scans)
    return pt, {
        "ms_per_scan": _median(pt.adapt_ms_per_scan_),
        "ms_per_scan_mean": float(np.mean(pt.adapt_ms_per_scan_)),
        "ms_per_scan_p90": float(np.quantile(pt.adapt_ms_per_scan_, 0.9)),
        "n_scans": n,
        "stage_ms_per_scan": {k: v / n for k, v in pt.stage_ms_.items()},
        "sinkhorn_iterations_per_scan": {k: v / n for k, v in pt.stage_iters_.items()},
        "hq_converged_fraction": float(np.mean([c.hq_converged for c in pt.choices_])),
        "hq_max_marginal_error": float(max(c.hq_marginal_error for c in pt.choices_)),
    }


def _agree(a, b):
    pairs = list(zip(a.choices_, b.choices_, strict=False))
    return float(np.mean([(x.atom, x.rotation) == (y.atom, y.rotation) for x, y in pairs]))


def speed(atoms, target, n_scans, n_pot_scans, log):
    scans = list(target)[:n_scans]
    out = {}
    for n_jobs in (1, 2):
        pt, out[f"potmap_n_jobs{n_jobs}"] = _run(ParameterTransport, atoms, scans, n_jobs=n_jobs)
        log(f"  potmap defaults, n_jobs={n_jobs}: "
            f"{out[f'potmap_n_jobs{n_jobs}']['ms_per_scan']:.1f} ms/scan")
    # the authors' full ranking (every atom x rotation at full size) beside successive halving
    full, out["potmap_full_ranking"] = _run(ParameterTransport, atoms, scans,
                                           ranking=RankingConfig(rank_keep=None))
    out["potmap_full_ranking"]["same_choices_as_halving"] = _agree(full, pt)
    log(f"  potmap, full ranking (rank_keep=None): "
        f"{out['potmap_full_ranking']['ms_per_scan']:.1f} ms/scan, same choices as halving on "
        f"{100 * out['potmap_full_ranking']['same_choices_as_halving']:.1f}% of sectors")
    best = min(("potmap_n_jobs1", "potmap_n_jobs2"), key=lambda k: out[k]["ms_per_scan"])
    out["potmap"] = dict(out[best], config=best)
    pot, out["pot_library"] = _run(POTLibraryTransport, atoms, scans[:n_pot_scans])
    out["pot_library"]["same_choices_as_potmap"] = _agree(pot, pt)
    out["speedup_vs_pot_library_at_potmap_settings"] = (
        out["pot_library"]["ms_per_scan"] / out["potmap"]["ms_per_scan"])
    log(f"  POT library, potmap settings: {out['pot_library']['ms_per_scan']:.1f} ms/scan")
    # the comparison that matters: both pipelines at the authors' eps and tolerance
    pa, auth = _run(ParameterTransport, atoms, scans, **AUTHORS)
    pb, auth_lib = _run(POTLibraryTransport, atoms, scans[:n_pot_scans], **AUTHORS)
    auth_lib["same_choices_as_potmap"] = _agree(pb, pa)
    pc, auth_log = _run(POTLibraryLogTransport, atoms, scans[:max(1, n_pot_scans // 2)],
                        **AUTHORS)
    auth_log["same_choices_as_potmap"] = _agree(pc, pa)
    out["authors_settings"] = {"settings": {k: (str(v) if isinstance(v, torch.dtype) else v)
                                            for k, v in AUTHORS_SETTINGS.items()},
                               "potmap": auth, "pot_library": auth_lib,
                               "pot_library_sinkhorn_log": auth_log,
                               "speedup_vs_pot_library":
                                   auth_lib["ms_per_scan"] / auth["ms_per_scan"],
                               "speedup_vs_pot_library_sinkhorn_log":
                                   auth_log["ms_per_scan"] / auth["ms_per_scan"]}
    out["speedup_vs_pot_library"] = out["authors_settings"]["speedup_vs_pot_library"]
    out["speedup_vs_pot_library_sinkhorn_log"] = (
        out["authors_settings"]["speedup_vs_pot_library_sinkhorn_log"])
    log(f"  authors' settings: potmap {auth['ms_per_scan']:.1f}, POT library "
        f"{auth_lib['ms_per_scan']:.1f} (sinkhorn) / {auth_log['ms_per_scan']:.1f} "
        "(sinkhorn_log) ms/scan")
    # every field by its name; the eps and the radius as the run resolved them
    p = {**pt.config.flat(), "radius": pt.radius_}
    p["hq_eps"], p["hq_free_eps"] = pt.coupling_eps_
    out["settings"] = {k: p[k] for k in ("rank_eps", "hq_eps", "hq_free_eps", "eps_units", "tol",
                                         "hq_tol", "hq_free_tol", "rank_max_iter",
                                         "hq_max_iter", "rank_hits", "rank_free", "hq_samples",
                                         "hq_free_samples", "n_sectors", "radius")}
    out["settings"].update(n_atoms=len(atoms), n_rotations=pt.ranking.n_rotations,
                           n_beams=int(scans[0].n_beams), torch_threads=torch.get_num_threads(),
                           cpu_count=os.cpu_count(),
                           omp_wait_policy=os.environ.get("OMP_WAIT_POLICY"))
    return out


#: the protocol fields every result carries beside AUC / NLL / ACC
BALANCED = ("acc_balanced", "nll_balanced", "n_test_occupied", "n_test_free",
            "test_train_distance_median_m")


def quality(atoms, target, seed, log):
    from potmap.evaluation.runner import evaluate

    res = {}
    # RePOT here is the batch refinement (fill kernels are one of its options)
    for name, model, rp in (("pot", "pot", None), ("repot", "repot-batch", None),
                            ("repot_fill", "repot-batch", {"fill_spacing": 1.0})):
        r = evaluate_transfer(target, atoms, model, "beams", seed, measure_query=False,
                              repot_params=rp)
        res[name] = {k: r[k] for k in ("auc", "acc", "nll", "adapt_ms_per_scan", "refine_s",
                                        "fit_ms_per_scan", "n_kernels", "n_test",
                                        "hq_converged_fraction", *BALANCED)}
        log(f"  {name}: AUC {r['auc']:.4f}")
    for name, model, params in (("bhm", "bhm", {}), ("bhm_spacing1", "bhm", {"hinge_spacing": 1.0}),
                                ("knn", "knn", {})):
        r = evaluate(target, model, protocol="beams", seed=seed, params=params,
                     measure_query=False)
        res[name] = {"auc": r.auc, "acc": r.acc, "nll": r.nll,
                     "fit_ms_per_scan": r.fit_ms_per_scan, "params": params,
                     **{k: getattr(r, k) for k in BALANCED}}
        log(f"  {name}: AUC {r.auc:.4f}")
    return res


def real(seed, log, max_scans):
    from potmap.evaluation.runner import evaluate
    from potmap.io import load_carmen

    src_path = CARMEN / "freiburg-079-corrected.log.gz"
    if not src_path.exists():
        return {"skipped": f"{src_path} not found"}
    src = load_carmen(src_path)
    t0 = time.perf_counter()
    # the defaults of potmap atoms build: 6 atoms from ABHM sources
    atoms = build_atoms([src[:100]], random_state=0)
    out = {"atoms_build_s": time.perf_counter() - t0, "source_model": "abhm"}
    for name in ("csail", "freiburg-101"):
        path = CARMEN / f"{name}-corrected.log.gz"
        if not path.exists():
            out[name] = {"skipped": f"{path} not found"}
            continue
        tgt = load_carmen(path)
        if max_scans and len(tgt) > max_scans:
            tgt = tgt[:max_scans]
        rp = evaluate_transfer(tgt, atoms, "repot", "beams", seed, measure_query=False)
        po = evaluate_transfer(tgt, atoms, "pot", "beams", seed, measure_query=False)
        bh = evaluate(tgt, "bhm", protocol="beams", seed=seed, measure_query=False)
        kn = evaluate(tgt, "knn", protocol="beams", seed=seed, measure_query=False)
        out[name] = {"n_scans": len(tgt), "pot_auc": po["auc"], "repot_auc": rp["auc"],
                     "bhm_auc": bh.auc, "repot_nll": rp["nll"], "bhm_nll": bh.nll,
                     "knn_auc": kn.auc, "knn_nll": kn.nll, "pot_nll": po["nll"],
                     "repot_nll_balanced": rp["nll_balanced"], "bhm_nll_balanced": bh.nll_balanced,
                     "knn_nll_balanced": kn.nll_balanced,
                     "adapt_ms_per_scan": rp["adapt_ms_per_scan"],
                     "repot_fit_ms_per_scan": rp["fit_ms_per_scan"],
                     "bhm_fit_ms_per_scan": bh.fit_ms_per_scan}
        log(f"  {name}: POT {po['auc']:.4f} RePOT {rp['auc']:.4f} BHM {bh.auc:.4f}")
    return out


ONLINE_FIELDS = ("auc", "nll", "acc", "fit_ms_per_scan", "fit_ms_per_scan_median",
                 "adapt_ms_per_scan", "adapt_ms_per_scan_mean", "n_transported_scans",
                 "n_train", "n_test", "n_kernels", "nll_balanced")


def _online_models(log_name: str, protocol: str) -> list[tuple[str, str, dict]]:
    """(row name, model, params) run side by side on one (log, protocol)."""
    rows = [("knn", "knn", {}), ("bhm", "bhm", {}), ("bhm_bias", "bhm", {"prior_var": 10.0}),
            ("pot", "pot", {}), ("repot", "repot", {})]
    if protocol == "beams":
        rows += [("abhm", "abhm", {}), ("repot_batch", "repot-batch", {})]
    if log_name == "csail" and protocol in ("beams", "sparse"):
        rows += [("pot_half_cell", "pot", {"aggregator": AggregatorConfig(delta=0.125)}),
                 ("pot_cal_walls", "pot", {"hinge_map": HingeMapConfig(calibrate="walls")}),
                 ("pot_cal_self", "pot", {"hinge_map": HingeMapConfig(calibrate="self")}),
                 ("pot_keyframes", "pot",
                  {"keyframes": KeyframeConfig(keyframe_novelty=0.5)}),
                 ("repot_every_scan", "repot", {"repot_params": {
                     "keyframe_novelty": None,
                     "transport_params": {"coupling": CouplingConfig(hq_samples=1500),
                                          "ranking": RankingConfig(rank_keep=8)}}})]
    return rows


def online(log, max_scans: int, cache: Path) -> dict:
    from potmap.evaluation.runner import evaluate
    from potmap.io import load_carmen

    src_path = CARMEN / "freiburg-079-corrected.log.gz"
    if not src_path.exists():
        return {"skipped": f"{src_path} not found"}
    apath = cache / "atoms-freiburg-079-abhm.npz"
    if apath.exists():
        atoms = AtomDictionary.load(apath)
    else:
        atoms = build_atoms([load_carmen(src_path)[:100]], random_state=0)
        cache.mkdir(parents=True, exist_ok=True)
        atoms.save(apath)
    out = {"atoms": "freiburg-079 (first 100 scans), 6 atoms, ABHM sources", "n_scans": max_scans,
           "split": {"csail": "dev", "freiburg-101": "test"}}
    for name in ("csail", "freiburg-101"):
        path = CARMEN / f"{name}-corrected.log.gz"
        if not path.exists():
            out[name] = {"skipped": f"{path} not found"}
            continue
        tgt = load_carmen(path)[:max_scans]
        out[name] = {}
        for protocol in ("beams", "sparse", "forward"):
            res = {}
            for row, model, params in _online_models(name, protocol):
                kw = {"keep_every": 8} if protocol == "sparse" else {}
                t0 = time.perf_counter()
                r = evaluate(tgt, model, protocol=protocol, seed=0, params=dict(params),
                             atoms=atoms if model in ("pot", "repot", "repot-batch") else None,
                             measure_query=False, **kw).as_dict()
                res[row] = {k: r.get(k) for k in ONLINE_FIELDS}
                res[row]["wall_s"] = time.perf_counter() - t0
                log(f"  {name} {protocol} {row}: AUC {r['auc']:.4f} NLL {r['nll']:.4f} "
                    f"{r['fit_ms_per_scan']:.1f} ms/scan")
            out[name][protocol] = res
    return out


def fusion_toy(atoms, target, log) -> dict:
    """Median |logit| of 30 overlapping (jittered) scans over that of one scan, per cell."""
    from potmap.data import Scan
    from potmap.data.sampling import scan_to_points
    from potmap.transport.aggregate import default_delta

    base = target[len(target) // 2]
    rng = np.random.default_rng(0)
    scans = [base] + [Scan(base.pose + [*rng.normal(0, 0.1, 2), 0.0], base.angles, base.ranges,
                           base.max_range) for _ in range(29)]
    pts = scan_to_points(base, random_state=np.random.default_rng(1))
    walls, free = pts.X[pts.y == 1], pts.X[pts.y == 0]
    spacing = default_delta([a.hinges * a.scale_m for a in atoms])
    out = {"source_spacing_m": spacing, "n_scans": len(scans), "pose_jitter_sd_m": 0.1}
    for label, delta in (("half_spacing", spacing / 2), ("spacing", spacing)):
        agg = AggregatorConfig(delta=delta)
        one = ParameterTransport(atoms, aggregator=agg).fit(scans[:1]).kernel_map_
        many = ParameterTransport(atoms, aggregator=agg).fit(scans).kernel_map_
        r = {"delta_m": delta, "n_kernels_one": len(one), "n_kernels_many": len(many)}
        for name, Q in (("wall", walls), ("free", free)):
            a, b = np.abs(one.predict_logit(Q)[0]), np.abs(many.predict_logit(Q)[0])
            ok = a > 1e-9
            r[f"{name}_logit_ratio"] = float(np.median(b[ok]) / np.median(a[ok]))
        out[label] = r
        log(f"  fusion cell {delta:.2f} m: wall x{r['wall_logit_ratio']:.2f}, free "
            f"x{r['free_logit_ratio']:.2f}")
    return out


def memory_worker(n_scans: int, atoms_path: str) -> dict:
    import tracemalloc

    from potmap.sim import simulate

    trace = os.environ.get("POTMAP_TRACEMALLOC") == "1"  # Python allocations too (4x slower)
    if trace:
        tracemalloc.start()
    atoms = AtomDictionary.load(atoms_path)
    target = simulate("town2", n_scans=n_scans, n_beams=360, seed=1)
    after_sim = peak_rss_mb()
    t0 = time.perf_counter()
    pt = map_scans(ParameterTransport(atoms).prepare(), target)
    km = pt.kernel_map_
    peak_py = tracemalloc.get_traced_memory()[1] / 2 ** 20 if trace else None
    return {"n_scans": n_scans, "n_kernels": len(km), "transfer_s": time.perf_counter() - t0,
            "peak_rss_mb": peak_rss_mb(),
            "rss_after_simulation_mb": after_sim, "peak_python_alloc_mb": peak_py,
            "adapt_ms_per_scan": _median(pt.adapt_ms_per_scan_)}


def memory(atoms, n_scans, log):
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        p = atoms.save(Path(d) / "atoms.npz")
        cmd = [sys.executable, __file__, "--_memory-worker", str(n_scans), str(p)]
        r = subprocess.run(cmd, capture_output=True, text=True, check=True)
    out = json.loads(r.stdout.strip().splitlines()[-1])
    log(f"  {n_scans} scans: peak RSS {out['peak_rss_mb']:.0f} MB")
    return out


def online_rows(results: dict) -> list[tuple[str, str, str]]:
    """The online RePOT targets, judged on ``results["online"]`` and ``results["fusion"]``."""
    rows = []
    fu = results.get("fusion")
    if fu:
        for k in ("half_spacing", "spacing"):
            rows.append((f"fusion cell {fu[k]['delta_m']:.2f} m: wall / free logit x 30 scans",
                         f"{fu[k]['wall_logit_ratio']:.2f} / {fu[k]['free_logit_ratio']:.2f}",
                         "1.0"))
    on = results.get("online", {})
    for name in ("csail", "freiburg-101"):
        r = on.get(name)
        if not r or "skipped" in r:
            continue
        b = r["beams"]
        rows.append((f"{name} beams: pot adapt / bhm fit ms per scan",
                     f"{b['pot']['adapt_ms_per_scan']:.1f} / {b['bhm']['fit_ms_per_scan']:.1f}",
                     "<= 5x"))
        rows.append((f"{name} beams: repot / bhm fit ms per scan",
                     f"{b['repot']['fit_ms_per_scan']:.1f} / {b['bhm']['fit_ms_per_scan']:.1f}",
                     "<= 5x"))
        for proto in ("beams", "sparse", "forward"):
            q = r[proto]
            rows.append((f"{name} {proto}: AUC repot / bhm / knn",
                         f"{q['repot']['auc']:.4f} / {q['bhm']['auc']:.4f} / "
                         f"{q['knn']['auc']:.4f}", "repot >="))
            rows.append((f"{name} {proto}: NLL repot / bhm / knn",
                         f"{q['repot']['nll']:.4f} / {q['bhm']['nll']:.4f} / "
                         f"{q['knn']['nll']:.4f}", "repot <="))
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, help="write the results here")
    ap.add_argument("--source-scans", type=int, default=200)
    ap.add_argument("--target-scans", type=int, default=100)
    ap.add_argument("--speed-scans", type=int, default=60)
    ap.add_argument("--pot-scans", type=int, default=4, help="scans for the POT-library pipeline")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-speed", action="store_true")
    ap.add_argument("--no-quality", action="store_true")
    ap.add_argument("--no-real", action="store_true")
    ap.add_argument("--real-max-scans", type=int, default=0, help="0: all target scans")
    ap.add_argument("--memory", action="store_true", help="run the 2,000-scan memory test")
    ap.add_argument("--memory-scans", type=int, default=2000)
    ap.add_argument("--_memory-worker", nargs=2, help=argparse.SUPPRESS)
    ap.add_argument("--online", action="store_true",
                    help="online RePOT on csail / freiburg-101 and the fusion toy")
    ap.add_argument("--online-scans", type=int, default=100)
    ap.add_argument("--atom-cache", type=Path, default=Path("results/atoms"))
    ap.add_argument("--tiny", action="store_true",
                    help="quality only, a 12-scan source and an 8-scan target of 90 beams: "
                         "runs in seconds (CI)")
    args = ap.parse_args(argv)
    if args.tiny:
        args.source_scans, args.target_scans = 12, 8
        args.no_speed = args.no_real = True
        args.memory = args.online = False
    torch.set_num_threads(args.threads)
    warnings.simplefilter("ignore", ConvergenceWarning)
    if args._memory_worker:
        print(json.dumps(memory_worker(int(args._memory_worker[0]), args._memory_worker[1])))
        return 0

    def log(msg):
        print(msg, file=sys.stderr, flush=True)

    from potmap.sim import simulate

    t0 = time.perf_counter()
    n_beams = 90 if args.tiny else 360
    src = simulate("town1", n_scans=args.source_scans, n_beams=n_beams, seed=0)
    tgt = simulate("town2", n_scans=args.target_scans, n_beams=n_beams, seed=1)
    # ABHM sources (the default of potmap atoms build); BHM ones for --tiny, whose figures
    # mean nothing
    atoms = build_atoms([src], n_atoms=6, source_model="bhm" if args.tiny else "abhm",
                        hinge_spacing=1.0, random_state=0)
    log(f"atoms: {atoms} ({time.perf_counter() - t0:.1f} s incl. simulation)")
    results = {"benchmark": "pot_transfer", "source": "sim town1", "target": "sim town2",
               "n_source_scans": args.source_scans, "n_target_scans": args.target_scans}
    if not args.no_speed:
        log("speed")
        results["speed"] = speed(atoms, tgt, args.speed_scans, args.pot_scans, log)
    if not args.no_quality:
        log("quality (town1 -> town2, protocol beams)")
        results["quality"] = quality(atoms, tgt, args.seed, log)
    if not args.no_real:
        log("real data (freiburg-079 -> csail, freiburg-101)")
        results["real"] = real(args.seed, log, args.real_max_scans)
    if args.memory:
        log("memory")
        results["memory"] = memory(atoms, args.memory_scans, log)
    if args.online:
        log("fusion toy (town1 atoms, 30 jittered copies of one town2 scan)")
        results["fusion"] = fusion_toy(atoms, tgt, log)
        log("online RePOT (freiburg-079 -> csail, freiburg-101)")
        results["online"] = online(log, args.online_scans, args.atom_cache)
    results["total_s"] = time.perf_counter() - t0

    rows = []
    if "speed" in results:
        sp = results["speed"]
        rows += [("adaptation ms/scan, potmap (median, " + sp["potmap"]["config"] + ")",
                 f"{sp['potmap']['ms_per_scan']:.1f}", "<= 100"),
                ("  potmap n_jobs=1 / n_jobs=2", f"{sp['potmap_n_jobs1']['ms_per_scan']:.1f} / "
                 f"{sp['potmap_n_jobs2']['ms_per_scan']:.1f}", ""),
                ("  POT-library pipeline, same settings", f"{sp['pot_library']['ms_per_scan']:.1f}",
                 f"{sp['speedup_vs_pot_library_at_potmap_settings']:.1f}x"),
                ("  full ranking (rank_keep=None) ms/scan; same choices",
                 f"{sp['potmap_full_ranking']['ms_per_scan']:.1f}; "
                 f"{100 * sp['potmap_full_ranking']['same_choices_as_halving']:.1f}%", ""),
                ("authors' settings: potmap / POT-library ms/scan",
                 f"{sp['authors_settings']['potmap']['ms_per_scan']:.1f} / "
                 f"{sp['authors_settings']['pot_library']['ms_per_scan']:.1f}", ""),
                ("  POT library with method=sinkhorn_log (0.9.7 default)",
                 f"{sp['authors_settings']['pot_library_sinkhorn_log']['ms_per_scan']:.1f}", ""),
                ("speedup vs POT library (authors' eps and tol)",
                 f"{sp['speedup_vs_pot_library']:.1f}x / "
                 f"{sp['speedup_vs_pot_library_sinkhorn_log']:.1f}x", ">= 20x"),
                ("HQ converged, authors' settings: potmap / POT lib",
                 f"{sp['authors_settings']['potmap']['hq_converged_fraction']:.2f} / "
                 f"{sp['authors_settings']['pot_library']['hq_converged_fraction']:.2f}", "")]
    if "quality" in results:
        q = results["quality"]
        rows += [("town1->town2 POT AUC", f"{q['pot']['auc']:.4f}", ">= 0.92"),
                 ("town1->town2 RePOT AUC", f"{q['repot']['auc']:.4f}", ">= 0.98"),
                 ("town1->town2 RePOT + fill 1 m AUC", f"{q['repot_fill']['auc']:.4f}",
                  ">= BHM"),
                 ("town2 BHM AUC (default / spacing 1 m)",
                  f"{q['bhm']['auc']:.4f} / {q['bhm_spacing1']['auc']:.4f}", "")]
    for name in ("csail", "freiburg-101"):
        r = results.get("real", {}).get(name)
        if r and "skipped" not in r:
            rows.append((f"079->{name} RePOT / BHM AUC",
                         f"{r['repot_auc']:.4f} / {r['bhm_auc']:.4f}", "RePOT >= BHM"))
    if "memory" in results:
        m = results["memory"]
        rows.append((f"peak RSS, {m['n_scans']}-scan transfer", f"{m['peak_rss_mb']:.0f} MB",
                     "< 2048 MB"))
    rows += online_rows(results)
    w = max(len(r[0]) for r in rows) if rows else 0
    print(f"{'metric':{w}s}  {'value':>16s}  target")
    for name, val, target in rows:
        print(f"{name:{w}s}  {val:>16s}  {target}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
