"""Labelled points per scan on the shared CARMEN logs, and how many come from beams without a
return.

BHM's time per scan grows with the labelled points a scan gives (2.5-5.7 us per point on the
indoor logs on this machine, ``docs/defaults.md``). A beam with no return is credited with free
space up to its scan's reach by default (the 90 % quantile of the scan's hit ranges;
``--free-range inf``: out to the scan's ``max_range``, 82 m for the SICK logs, about 41 free
points at the default ``free_density`` of 0.5 per metre), while a returned beam gives one hit
and a few free points. This
counts, over the first ``--max-scans`` scans of each log (default 100, the table of record's), the
beams per scan, the share of beams without a return, the labelled points per scan (the default
sampling, ``potmap.data.scan_to_points``) and the share of them that beams without a return
give. Counting only; nothing is timed.

    python benchmarks/scan_points.py [--logs csail ...] [--max-scans 100] [--free-range M]
                                     [--json out.json]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from _logs import DEV, TEST, TINY_LOG, TINY_SCANS, add_tiny, iter_logs
from potmap.data import scan_to_points
from potmap.io.atomic import atomic_write

#: the CARMEN logs (KITTI is not counted)
LOGS = DEV + [t for t in TEST if t != "kitti-0013"]


def count(scans, free_range: float | None = None) -> dict:
    """Beams and labelled points per scan (medians), the share of beams without a return (mean
    over the scans) and the share of all labelled points they give (pooled), for ``scans``."""
    beams, no_return, points, from_no_return = [], [], [], 0
    for i, s in enumerate(scans):
        pts = scan_to_points(s, free_range=free_range, scan_index=i, random_state=i)
        miss = ~s.returned
        beams.append(s.n_beams)
        no_return.append(float(miss.mean()))
        points.append(len(pts))
        from_no_return += int(miss[pts.beam].sum())
    return {"n_scans": len(scans), "beams_per_scan": float(np.median(beams)),
            "no_return_beam_fraction": float(np.mean(no_return)),
            "points_per_scan_median": float(np.median(points)),
            "points_from_no_return_fraction": from_no_return / float(np.sum(points)),
            "max_range_m": float(scans[0].max_range)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--logs", nargs="+", default=LOGS)
    ap.add_argument("--max-scans", type=int, default=100)
    ap.add_argument("--free-range", type=float, default=None,
                    help="free length [m] credited to a beam without a return (default: the "
                         "scan's reach; inf: its max_range)")
    ap.add_argument("--json", type=Path, default=None, help="write the figures to this file")
    add_tiny(ap)
    args = ap.parse_args(argv)
    if args.tiny:
        args.logs, args.max_scans = [TINY_LOG], TINY_SCANS
    rows = []
    for name, scans in iter_logs(args.logs, args.max_scans):
        rows.append({"dataset": name, "split": "dev" if name in DEV else "test",
                     **count(scans, args.free_range)})
    hdr = (f"{'log':18s} {'split':5s} {'beams':>5s} {'no return':>9s} {'points/scan':>11s} "
           f"{'from no return':>14s}")
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        print(f"{r['dataset']:18s} {r['split']:5s} {r['beams_per_scan']:5.0f} "
              f"{100 * r['no_return_beam_fraction']:8.1f}% {r['points_per_scan_median']:11.0f} "
              f"{100 * r['points_from_no_return_fraction']:13.1f}%")
    if args.json:
        text = json.dumps({"max_scans": args.max_scans, "free_range": args.free_range,
                           "rows": rows}, indent=2)
        atomic_write(args.json, lambda tmp: tmp.write_text(text))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
