"""ABHM's map size and query cost with the background's untouched hinges as a lattice prior
against the same map with them as kernels (the design before), side by side in one run.

For each log (first ``--max-scans`` scans, protocol ``beams``, seed 0) ABHM is fitted once with
its defaults (:func:`potmap.evaluation.runner.evaluate`); its joined kernel map ``km`` (lattice
prior) and ``km.with_lattice_kernels()`` (every untouched hinge a kernel, as
``to_kernel_map(untouched=True)`` gave) are then queried on the same full-map raster
(:func:`potmap.evaluation.runner.time_query`), alternately, ``--repeats`` times each (the
minimum is kept), and their logit means and variances on the raster are compared. Timings on a
shared machine are throwaway figures; the kernel counts and the differences are exact.

    python benchmarks/abhm_lattice.py [--logs freiburg-079 ...] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import warnings
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from _logs import TINY_LOG, TINY_SCANS, add_tiny, log_path  # noqa: E402
from potmap.data.raster import raster as raster_points  # noqa: E402
from potmap.evaluation.runner import evaluate, time_query  # noqa: E402
from record import load_log  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--logs", nargs="+", default=["freiburg-079"])
    ap.add_argument("--max-scans", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", type=Path, default=None)
    add_tiny(ap)
    args = ap.parse_args(argv)
    if args.tiny:
        args.logs, args.max_scans, args.repeats = [TINY_LOG], TINY_SCANS, 1
    torch.set_num_threads(1)
    rows = []
    for name in args.logs:
        seq = load_log(name, args.max_scans)
        if seq is None:
            print(f"skip {name}: {log_path(name)} not found", file=sys.stderr)
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = evaluate(seq, "abhm", protocol="beams", seed=0, measure_query=False)
        km = res.estimator.to_kernel_map()
        full = km.with_lattice_kernels()
        bounds = seq.bounds()
        t_lat, t_full = [], []
        for _ in range(args.repeats):
            t_lat.append(time_query(km, bounds))
            t_full.append(time_query(full, bounds))
        xmin, ymin, xmax, ymax = bounds
        res_m = max(0.1, float(np.sqrt((xmax - xmin) * (ymax - ymin) / 1_000_000)))
        pts, _ = raster_points(bounds, res_m)
        (m1, v1), (m2, v2) = km.predict_logit(pts), full.predict_logit(pts)
        row = {"dataset": name, "protocol": "beams", "max_scans": args.max_scans,
               "auc": res.auc, "nll": res.nll,
               "kernels_lattice": len(km), "untouched_in_lattices": km.n_untouched,
               "kernels_as_before": len(full),
               "query_us_lattice": min(t_lat), "query_us_as_before": min(t_full),
               "max_abs_mean_diff": float(np.abs(m1 - m2).max()),
               "max_rel_var_diff": float((np.abs(v1 - v2) / np.maximum(v2, 1e-300)).max()),
               "n_query_points": int(pts.shape[0])}
        rows.append(row)
        print(json.dumps(row), flush=True)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"rows": rows, "command": "python benchmarks/"
                                         "abhm_lattice.py " + " ".join(
                                             argv if argv is not None else sys.argv[1:])},
                                        indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
