"""BHM's fit time per scan with the default no-return cap against crediting such beams out to
the sensor's range, side by side in one run.

A beam without a return is credited free space up to its scan's reach by default (the 90 %
quantile of the scan's hit ranges, ``potmap.data.Scan.reach``); before, it was credited out to
the scan's ``max_range`` (82 m on the SICK logs), which ``free_range=inf`` still gives (an
override above a scan's ``max_range`` is clamped to it). For each log this fits
``BayesianHilbertMap().fit_scans`` on the first ``--max-scans`` scans both ways, ``--repeats``
times each in alternation, and reports the labelled points per scan and the fit time per scan
(wall time of the whole ``fit_scans``, sampling included, over the scans; the best of the
repeats). The numba kernels are compiled before the first timing.

    python benchmarks/no_return_speed.py [--logs freiburg-079 csail freiburg-campus freiburg-101]
        [--max-scans 100] [--repeats 3] [--json docs/figures/no_return_speed.json] [--tiny]

``--tiny`` runs on a small simulated building in seconds (CI).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from _logs import DEV, iter_logs, write_json
from potmap.data import scans_to_points
from potmap.models import BayesianHilbertMap
from potmap.models.bhm import compile_kernels

LOGS = DEV + ["freiburg-101"]
VARIANTS = {"cap (default)": None, "max range": float("inf")}


def measure(scans, repeats: int) -> dict:
    out = {}
    for label, free_range in VARIANTS.items():
        pts = scans_to_points(scans, free_range=free_range, random_state=0)
        out[label] = {"points_per_scan": len(pts) / len(scans), "ms_per_scan": []}
    for _ in range(repeats):
        for label, free_range in VARIANTS.items():
            t0 = time.perf_counter()
            BayesianHilbertMap().fit_scans(scans, free_range=free_range, random_state=0)
            out[label]["ms_per_scan"].append(1e3 * (time.perf_counter() - t0) / len(scans))
    for v in out.values():
        v["ms_per_scan_best"] = float(np.min(v["ms_per_scan"]))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--logs", nargs="+", default=LOGS)
    ap.add_argument("--max-scans", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--tiny", action="store_true", help="a small simulated building (seconds)")
    args = ap.parse_args(argv)
    compile_kernels()
    if args.tiny:
        from potmap.sim import simulate

        logs, repeats = [("sim-indoor", simulate("indoor", n_scans=10, seed=3))], 1
    else:
        logs, repeats = list(iter_logs(args.logs, args.max_scans)), args.repeats
    doc = {"command": "python benchmarks/no_return_speed.py " + " ".join(argv or sys.argv[1:]),
           "max_scans": args.max_scans, "repeats": repeats, "rows": []}
    for name, scans in logs:
        m = measure(scans, repeats)
        doc["rows"].append({"dataset": name, "split": "dev" if name in DEV else "test", **m})
    print(f"{'log':16s} {'split':5s} " + " ".join(f"{k:>28s}" for k in VARIANTS))
    print(f"{'':16s} {'':5s} " + " ".join(f"{'points/scan':>14s}{'ms/scan':>14s}"
                                         for _ in VARIANTS))
    for r in doc["rows"]:
        cells = " ".join(f"{r[k]['points_per_scan']:14.0f}{r[k]['ms_per_scan_best']:14.2f}"
                         for k in VARIANTS)
        print(f"{r['dataset']:16s} {r['split']:5s} {cells}")
    if args.json:
        write_json(args.json, doc)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
