"""BHM against OctoMap and the kNN floor on the shared CARMEN logs, side by side.

Runs with no arguments on the defaults (freiburg-079, csail, freiburg-campus; seeds 0, 1, 2;
protocol ``blocks``, or ``--protocol beams|sparse|forward``; models knn, bhm, octomap, and on
request ``bhm-single``, BHM with the single lattice of earlier releases,
``potmap.models.bhm.SINGLE_SCALE``),
prints a table and, with ``--json PATH``, writes every figure. A dataset that is absent is skipped
with a message. Both models see exactly the same split for each seed.

    python benchmarks/bhm_vs_octomap.py [--datasets csail ...] [--seeds 0 1 2] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
from pathlib import Path

import numpy as np

from _logs import TINY_LOG, TINY_SCANS, add_tiny, iter_logs
from potmap.evaluation.runner import evaluate
from potmap.models.bhm import SINGLE_SCALE

DEFAULT_DATASETS = ["freiburg-079", "csail", "freiburg-campus"]
INDOOR = {"freiburg-079", "csail", "freiburg-101", "fhw", "belgioioso", "acapulco", "edmonton"}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--datasets", nargs="+", default=DEFAULT_DATASETS)
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--protocol", default="blocks", choices=["blocks", "beams", "sparse", "forward"])
    ap.add_argument("--models", nargs="+", default=["knn", "bhm", "octomap"])
    ap.add_argument("--max-scans", type=int, default=None,
                    help="map only the first N scans of each log")
    ap.add_argument("--json", type=Path, default=None, help="write all figures to this file")
    add_tiny(ap)
    args = ap.parse_args(argv)
    if args.tiny:
        args.datasets, args.seeds, args.max_scans = [TINY_LOG], [0], TINY_SCANS
        args.protocol = "beams"

    rows = []
    for name, scans in iter_logs(args.datasets, args.max_scans):
        for seed in args.seeds:
            for model in args.models:
                try:
                    if model == "bhm-single":
                        r = evaluate(scans, "bhm", protocol=args.protocol, seed=seed,
                                     params=SINGLE_SCALE)
                    else:
                        r = evaluate(scans, model, protocol=args.protocol, seed=seed)
                except ImportError as exc:
                    print(f"skip {model}: {exc}", file=sys.stderr)
                    continue
                d = r.as_dict()
                d["dataset"] = name
                d["model"] = model
                rows.append(d)
                print(f"{name:16s} seed {seed} {model:8s} AUC {r.auc:.4f} NLL {r.nll:.4f} "
                      f"ACC {r.acc:.4f} fit {r.fit_ms_per_scan_median:7.2f} ms/scan (median) "
                      f"query {r.query_us_per_point:.3f} us/pt", file=sys.stderr, flush=True)

    print()
    hdr = (f"{'dataset':16s} {'seed':>4s} {'model':8s} {'AUC':>7s} {'NLL':>7s} {'ACC':>7s} "
           f"{'ms/scan med':>11s} {'ms/scan mean':>12s} {'us/query pt':>11s} {'n_test':>8s}")
    print(hdr)
    print("-" * len(hdr))
    for d in rows:
        print(f"{d['dataset']:16s} {d['seed']:>4d} {d['model']:8s} {d['auc']:7.4f} {d['nll']:7.4f} "
              f"{d['acc']:7.4f} {d['fit_ms_per_scan_median']:11.2f} {d['fit_ms_per_scan']:12.2f} "
              f"{d['query_us_per_point']:11.3f} {d['n_test']:8d}")
    # side-by-side verdicts
    print()
    checks = []
    for name in {d["dataset"] for d in rows}:
        for seed in args.seeds:
            b = [d for d in rows if d["dataset"] == name and d["seed"] == seed and d["model"] == "bhm"]
            o = [d for d in rows if d["dataset"] == name and d["seed"] == seed and d["model"] == "octomap"]
            k = [d for d in rows if d["dataset"] == name and d["seed"] == seed and d["model"] == "knn"]
            if b and o:
                c = {"dataset": name, "seed": seed,
                     "auc_ge_octomap": b[0]["auc"] >= o[0]["auc"],
                     "nll_le_octomap": b[0]["nll"] <= o[0]["nll"],
                     "auc_ratio": b[0]["auc"] / o[0]["auc"],
                     "nll_ratio": b[0]["nll"] / o[0]["nll"]}
                if k:  # the floor: a 5-nearest-neighbour vote of the training points
                    c["bhm_beats_floor"] = bool(b[0]["auc"] >= k[0]["auc"]
                                                and b[0]["nll"] <= k[0]["nll"])
                checks.append(c)
    for c in sorted(checks, key=lambda c: (c["dataset"], c["seed"])):
        print(f"{c['dataset']:16s} seed {c['seed']}: AUC >= OctoMap {c['auc_ge_octomap']}, "
              f"NLL <= OctoMap {c['nll_le_octomap']} (NLL ratio {c['nll_ratio']:.2f}), "
              f"BHM beats the kNN floor {c.get('bhm_beats_floor', 'n/a')}")
    indoor = [d["fit_ms_per_scan_median"] for d in rows if d["model"] == "bhm" and d["dataset"] in INDOOR]
    if indoor:
        print(f"BHM fit time per scan, indoor logs: median of medians {np.median(indoor):.2f} ms")
    if args.json:
        out = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                           "python": platform.python_version()},
               "protocol": args.protocol, "rows": rows, "checks": checks}
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=2))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
