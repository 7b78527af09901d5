"""ABHM against the core BHM on ~40 x 40 m regions, protocol ``beams``, plus ABHM timings.

Runs with no arguments on the defaults and prints two tables; ``--json PATH`` writes every figure.

Regions: a simulated ``town1`` drive (``potmap.sim.simulate("town1", seed=0)``) and the shared
CARMEN logs ``freiburg-079`` and ``csail`` (skipped with a message when absent). A region is the
``--size`` square centred on the median robot pose; its scans are (evenly spaced) scans taken
inside it. The ``beams`` hold-out (20% of the beams of every scan) is made on those scans, and
training and test points are the labelled points of the training and test beams that fall in the
region. Both models are fitted on exactly the same training points and scored on the same test
points:

* BHM: ``potmap.models.BayesianHilbertMap()`` (defaults), batch ``fit``; its kernel count is the
  hinges that have data, ``len(bhm.to_kernel_map())``;
* ABHM: ``AutomorphingHilbertMap()`` (defaults), plug-in and Monte Carlo predictive;
* tiled ABHM: ``TiledABHM`` with 20 m tiles and a 5 m border on the same region (the joined map).

Timing: ``--timing-points`` (20,000) training points of the first region with the hinge spacings
scaled so that the map has about ``--timing-kernels`` (1,000) kernels; total training time, and
the time of one ELBO step (forward and backward, full batch) with sparse features against the same
step with a dense ``(S, N, M)`` design (the authors' way), side by side.

    python benchmarks/abhm.py [--datasets town1 freiburg-079 csail] [--seed 0] [--json out.json]

Seed means (the targets are judged on them; single seeds differ by up to 0.0013 AUC)::

    python benchmarks/abhm.py --seed 0 --json abhm_seed0.json
    python benchmarks/abhm.py --seed 1 --no-tiled --no-timing --json abhm_seed1.json
    python benchmarks/abhm.py --seed 2 --no-tiled --no-timing --json abhm_seed2.json
    python benchmarks/abhm.py --summarize abhm_seed0.json abhm_seed1.json abhm_seed2.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from _logs import add_tiny  # noqa: E402
from potmap.data import ScanSequence
from potmap.data.splits import make_holdout
from potmap.errors import ConvergenceWarning
from potmap.evaluation import compute_metrics
from potmap.features import gamma_to_lengthscale
from potmap.models import BayesianHilbertMap
from potmap.models.abhm import (
    ABHMPrior,
    AutomorphingHilbertMap,
    BernoulliLogitLikelihood,
    FeatureConfig,
    NeighbourList,
    TiledABHM,
    VariationalELBO,
    VariationalPosterior,
)
from potmap.models.knn import KNNVote

DEFAULT_DATASETS = ["town1", "freiburg-079", "csail"]
#: scans per region (evenly spaced among those taken inside it): about 45,000 training points
SCANS = {"town1": 20, "freiburg-079": 60, "csail": 60}


def data_dir() -> Path:
    env = os.environ.get("POTMAP_SHARED_DATA")
    if env:
        return Path(env) / "radish-carmen-2d"
    return Path(__file__).resolve().parents[2] / "shared" / "data" / "radish-carmen-2d"


def load_scans(name: str, tiny: bool = False) -> ScanSequence | None:
    if name == "town1":
        from potmap.sim import simulate

        return simulate("town1", n_scans=12 if tiny else 120, n_beams=90 if tiny else 360,
                        seed=0)
    path = data_dir() / f"{name}-corrected.log.gz"
    if not path.exists():
        print(f"skip {name}: {path} not found", file=sys.stderr)
        return None
    from potmap.io import load_carmen

    return load_carmen(path)


def region(scans: ScanSequence, size: float, n_scans: int, seed: int):
    """Training and test points of a ``size`` square around the median pose."""
    P = np.array([s.pose[:2] for s in scans])
    c = np.median(P, axis=0)
    box = (c[0] - size / 2, c[1] - size / 2, c[0] + size / 2, c[1] + size / 2)
    inside = np.flatnonzero((P[:, 0] > box[0]) & (P[:, 0] < box[2])
                            & (P[:, 1] > box[1]) & (P[:, 1] < box[3]))
    sel = inside[np.linspace(0, inside.size - 1, min(n_scans, inside.size)).astype(int)]
    seq = ScanSequence([scans[i] for i in sel], scans.source, dict(scans.metadata))
    hold = make_holdout(seq, "beams", seed)

    def clip(p):
        m = ((p.X[:, 0] >= box[0]) & (p.X[:, 0] <= box[2])
             & (p.X[:, 1] >= box[1]) & (p.X[:, 1] <= box[3]))
        return p.select(m)

    return clip(hold.train_points(seq)), clip(hold.test_points(seq)), box, len(seq)


def score(name, model, kind, test, fit_s, n_kernels, extra=None, proba=None):
    p = model.predict_proba(test.X)[:, 1] if proba is None else proba
    m = compute_metrics(test.y, p)
    row = {"dataset": name, "model": kind, "auc": m.auc, "nll": m.nll, "acc": m.acc,
           "acc_balanced": m.acc_balanced, "nll_balanced": m.nll_balanced,
           "n_test": m.n, "n_test_occupied": m.n_occupied, "n_test_free": m.n_free,
           "kernels": int(n_kernels), "fit_s": float(fit_s)}
    row.update(extra or {})
    return row


def run_region(name, scans, args):
    n = 3 if args.tiny else SCANS.get(name, 60)
    train, test, box, n_scans = region(scans, args.size, n, args.seed)
    base = {"n_train": len(train), "n_scans": n_scans,
            "box": [round(float(b), 3) for b in box]}
    rows = []
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        bhm = BayesianHilbertMap().fit(train.X, train.y)
    rows.append(score(name, bhm, "bhm", test, time.perf_counter() - t0, len(bhm.to_kernel_map()),
                      base))
    print(f"{name}: BHM done ({rows[-1]['fit_s']:.1f} s)", file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    knn = KNNVote().fit(train.X, train.y)  # the floor: a 5-nearest-neighbour vote, no map
    rows.append(score(name, knn, "knn", test, time.perf_counter() - t0, 0, base))

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ConvergenceWarning)
        abhm = AutomorphingHilbertMap(random_state=args.seed,
                                      n_threads=args.threads).fit(train.X, train.y)
    info = dict(base, steps=abhm.n_iter_, samples=abhm.objective.n_samples,
                converged=abhm.converged_,
                neighbour_builds=abhm.n_neighbour_builds_,
                lengthscale_median=float(np.median(abhm.lengthscales_)),
                hinge_drift_median=float(np.median(np.linalg.norm(
                    abhm.hinges_ - abhm.initial_hinges_, axis=1))),
                warnings=[str(w.message) for w in caught])
    rows.append(score(name, abhm, "abhm", test, abhm.fit_time_, abhm.n_kernels_, info))
    t0 = time.perf_counter()
    p_mc = abhm.predict_proba(test.X, method="mc", n_samples=16)[:, 1]
    rows.append(score(name, abhm, "abhm-mc", test, abhm.fit_time_, abhm.n_kernels_,
                      dict(info, predict_mc_s=time.perf_counter() - t0), proba=p_mc))
    print(f"{name}: ABHM done ({abhm.fit_time_:.1f} s)", file=sys.stderr, flush=True)

    if args.tiled:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", ConvergenceWarning)
            tiled = TiledABHM(AutomorphingHilbertMap(n_threads=args.threads), region_size=20.0,
                              border=5.0, random_state=args.seed).fit(train.X, train.y)
        rows.append(score(name, tiled, "abhm-tiled", test, tiled.fit_time_, len(tiled),
                          dict(base, tiles=len(tiled.tiles_),
                               steps=[t["n_iter"] for t in tiled.tiles_],
                               warnings=[str(w.message) for w in caught])))
        print(f"{name}: tiled ABHM done ({tiled.fit_time_:.1f} s)", file=sys.stderr, flush=True)
    return rows


def _scaled(factor: float) -> AutomorphingHilbertMap:
    d = FeatureConfig()
    return AutomorphingHilbertMap(features=FeatureConfig(hinge_spacing=d.hinge_spacing * factor,
                                                         hit_spacing=d.hit_spacing * factor))


def step_times(X, y, est: AutomorphingHilbertMap, n_samples: int, repeats: int = 5,
               dense_repeats: int = 2):
    """Median seconds of one full-batch ELBO step (forward + backward), sparse vs dense."""
    p = est._validated()
    H0, g0 = est._initial_geometry(X, y, p, np.random.default_rng(0))
    q = VariationalPosterior(H0, g0)
    prior = ABHMPrior(H0, 0.35, 1.05, 0.1, 10.0, 10.0)
    elbo = VariationalELBO(BernoulliLogitLikelihood(), q, prior, len(X), p["cutoff"])
    nl = NeighbourList(X, cutoff=p["cutoff"], margin=0.1, slack=0.1)
    nl.build(H0, gamma_to_lengthscale(g0))
    Xt = torch.as_tensor(X, dtype=torch.float32)
    yt = torch.as_tensor(y, dtype=torch.float32)
    rows = torch.as_tensor(nl.rows)
    cols = torch.as_tensor(nl.cols)
    Xr = Xt.index_select(0, rows)
    out = {}
    for dense in (False, True):
        ts = []
        for _ in range(dense_repeats if dense else repeats):
            q.zero_grad(set_to_none=True)
            t0 = time.perf_counter()
            terms = elbo(Xt, yt, rows, cols, n_samples=n_samples, dense=dense, Xr=Xr)
            (-terms.elbo).backward()
            ts.append(time.perf_counter() - t0)
        out["dense" if dense else "sparse"] = float(np.median(ts))
    out["pairs"] = nl.n_pairs
    return out


def run_timing(name, scans, args):
    train, _, _, _ = region(scans, args.size, SCANS.get(name, 60), args.seed)
    rng = np.random.default_rng(args.seed)
    idx = rng.choice(len(train), size=min(args.timing_points, len(train)), replace=False)
    X, y = train.X[idx], train.y[idx].astype(np.float64)
    # the spacing factor that gives about timing_kernels kernels
    best = None
    for f in np.linspace(1.0, 4.0, 31):
        est = _scaled(float(f))
        m = est._initial_geometry(X, y, est._validated(), np.random.default_rng(0))[0].shape[0]
        if best is None or abs(m - args.timing_kernels) < abs(best[1] - args.timing_kernels):
            best = (float(f), m)
    est = _scaled(best[0]).set_params(random_state=args.seed, n_threads=args.threads)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ConvergenceWarning)
        est.fit(X, y)
    old = torch.get_num_threads()
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        st = step_times(X, y, est, est.objective.n_samples)
    finally:
        torch.set_num_threads(old)
    return {"dataset": name, "n_points": len(X), "kernels": est.n_kernels_,
            "spacing_factor": best[0], "samples": est.objective.n_samples, "steps": est.n_iter_,
            "converged": est.converged_, "fit_s": est.fit_time_,
            "s_per_step_fit": est.fit_time_ / est.n_iter_, "step_sparse_s": st["sparse"],
            "step_dense_s": st["dense"], "dense_over_sparse": st["dense"] / st["sparse"],
            "pairs": st["pairs"], "pairs_per_point": st["pairs"] / len(X),
            "torch_threads": args.threads,
            "warnings": [str(w.message) for w in caught]}


def summarize(paths: list[Path]) -> int:
    """Seed means of several ``--json`` files (one per seed) and the targets on the means."""
    runs = [json.loads(Path(p).read_text()) for p in paths]
    table: dict = {}
    for r in runs:
        for d in r["rows"]:
            table.setdefault((d["dataset"], d["model"]), []).append(d)
    print(f"seeds {sorted(r['seed'] for r in runs)}: mean +- SD over seeds")
    print(f"{'region':13s} {'model':10s} {'n':>2s} {'kernels':>7s} {'AUC':>17s} {'NLL':>8s}")
    means = {}
    for (name, kind), ds in table.items():
        auc = np.array([d["auc"] for d in ds])
        means[name, kind] = (auc.mean(), np.mean([d["nll"] for d in ds]),
                             np.mean([d["kernels"] for d in ds]))
        sd = auc.std(ddof=1) if len(auc) > 1 else 0.0
        print(f"{name:13s} {kind:10s} {len(ds):2d} {means[name, kind][2]:7.0f} "
              f"{auc.mean():8.5f} +- {sd:.5f} {means[name, kind][1]:8.4f}")
    for (name, kind), (auc, nll, k) in means.items():
        if kind == "bhm" or (name, "bhm") not in means:
            continue
        b = means[name, "bhm"]
        print(f"{name:13s} {kind:10s}: mean AUC >= BHM {auc >= b[0]}, mean NLL < BHM "
              f"{nll < b[1]}, kernels {k / b[2]:.3f} x BHM")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--datasets", nargs="+", default=DEFAULT_DATASETS)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--size", type=float, default=40.0, help="region side in metres")
    ap.add_argument("--no-tiled", dest="tiled", action="store_false",
                    help="skip the tiled ABHM fits")
    ap.add_argument("--timing-points", type=int, default=20_000)
    ap.add_argument("--timing-kernels", type=int, default=1_000)
    ap.add_argument("--no-timing", dest="timing", action="store_false")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads for ABHM fits (default 1, the estimator's default)")
    ap.add_argument("--json", type=Path, default=None, help="write all figures to this file")
    ap.add_argument("--summarize", type=Path, nargs="+", metavar="JSON",
                    help="print seed means of earlier --json files instead of running")
    add_tiny(ap)
    args = ap.parse_args(argv)
    if args.tiny:  # simulated town1 only, 3 scans of a 20 m region, no tiles, no timing
        args.datasets, args.size, args.tiled, args.timing = ["town1"], 20.0, False, False
    if args.summarize:
        return summarize(args.summarize)

    rows, timing, loaded = [], None, {}
    for name in args.datasets:
        scans = load_scans(name, args.tiny)
        if scans is None:
            continue
        loaded[name] = scans
        rows.extend(run_region(name, scans, args))
    if args.timing and loaded:
        tname = "freiburg-079" if "freiburg-079" in loaded else next(iter(loaded))
        timing = run_timing(tname, loaded[tname], args)

    print()
    hdr = (f"{'region':13s} {'model':10s} {'n_train':>7s} {'n_test':>6s} {'kernels':>7s} "
           f"{'AUC':>7s} {'NLL':>7s} {'ACC':>7s} {'fit s':>6s} {'steps':>5s} {'S':>2s}")
    print(hdr)
    print("-" * len(hdr))
    for d in rows:
        steps = d.get("steps", "")
        steps = (f"{int(np.mean(steps))}" if isinstance(steps, list) else str(steps))
        print(f"{d['dataset']:13s} {d['model']:10s} {d['n_train']:7d} {d['n_test']:6d} "
              f"{d['kernels']:7d} {d['auc']:7.4f} {d['nll']:7.4f} {d['acc']:7.4f} "
              f"{d['fit_s']:6.1f} {steps:>5s} {str(d.get('samples', '')):>2s}")
    checks = []
    for name in loaded:
        b = [d for d in rows if d["dataset"] == name and d["model"] == "bhm"]
        for kind in ("abhm", "abhm-mc", "abhm-tiled"):
            a = [d for d in rows if d["dataset"] == name and d["model"] == kind]
            if b and a:
                checks.append({"dataset": name, "model": kind,
                               "auc_ge_bhm": a[0]["auc"] >= b[0]["auc"],
                               "nll_lt_bhm": a[0]["nll"] < b[0]["nll"],
                               "kernel_ratio": a[0]["kernels"] / b[0]["kernels"],
                               "kernels_le_quarter": a[0]["kernels"] <= 0.25 * b[0]["kernels"]})
    print()
    for c in checks:
        print(f"{c['dataset']:13s} {c['model']:10s}: AUC >= BHM {c['auc_ge_bhm']}, "
              f"NLL < BHM {c['nll_lt_bhm']}, kernels {c['kernel_ratio']:.3f} x BHM "
              f"(<= 1/4: {c['kernels_le_quarter']})")
    if timing:
        t = timing
        print()
        print(f"timing ({t['dataset']}, {t['torch_threads']} torch threads): "
              f"{t['n_points']} points, {t['kernels']} kernels, S={t['samples']}, "
              f"{t['steps']} steps: {t['fit_s']:.1f} s "
              f"(target <= 60 s: {t['fit_s'] <= 60}); {t['pairs_per_point']:.1f} pairs/point")
        print(f"one ELBO step (forward + backward, full batch): sparse "
              f"{t['step_sparse_s'] * 1e3:.1f} ms, dense {t['step_dense_s'] * 1e3:.1f} ms, "
              f"dense / sparse = {t['dense_over_sparse']:.1f}")
    if args.json:
        out = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                           "python": platform.python_version(), "torch": torch.__version__,
                           "torch_threads": torch.get_num_threads()},
               "protocol": "beams", "seed": args.seed, "size": args.size, "rows": rows,
               "checks": checks, "timing": timing}
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=2, default=float))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
