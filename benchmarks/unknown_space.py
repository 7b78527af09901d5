"""What a map claims where nothing was seen, and the design choices behind it.

Three measurements, each a table and a section of ``--json``:

* ``variants``: BHM with and without its global bias (the learned background constant) on every
  protocol of the dev logs, beside the kNN floor: AUC, NLL and ECE, seed 0, the first
  ``--max-scans`` scans.
* ``far``: P(occupied) and its standard deviation of BHM 10 m outside the hits' extent and
  500 m away, per log.
* ``no_return``: for the beams without a return, how much of the free space the cap credits
  lies outside the hits' extent, for caps at several quantiles of each scan's hit ranges
  (the default is ``potmap.data.scan.NO_RETURN_QUANTILE``), and the extent of the map's data
  against the hits' extent.

    python benchmarks/unknown_space.py [--logs freiburg-079 csail freiburg-campus]
        [--max-scans 100] [--json docs/figures/unknown_space.json] [--tiny]

``--tiny`` runs on a small simulated building in seconds (CI).
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

import numpy as np

from _logs import DEV, iter_logs
from potmap.evaluation.runner import evaluate
from potmap.io.atomic import atomic_write
from potmap.models import BayesianHilbertMap

PROTOCOLS = ["beams", "blocks", "sparse", "forward"]
QUANTILES = [0.5, 0.75, 0.9, 0.95, 1.0]


def hits_extent(scans) -> np.ndarray:
    H = np.concatenate([s.hits() for s in scans])
    return np.r_[H.min(0), H.max(0)]


def no_return_stats(scans) -> dict:
    lo_hi = hits_extent(scans)
    lo, hi = lo_hi[:2], lo_hi[2:]
    out = {"no_return_fraction": float(np.mean(np.concatenate([~s.returned for s in scans])))}
    for q in QUANTILES:
        ends = []
        for s in scans:
            r = s.ranges[s.returned]
            cap = float(np.quantile(r, q)) if r.size else 0.0
            a = s.world_angles()[~s.returned]
            ends.append(np.column_stack([s.pose[0] + cap * np.cos(a),
                                         s.pose[1] + cap * np.sin(a)]))
        E = np.concatenate(ends)
        if E.shape[0]:
            ratio = (np.maximum(hi, E.max(0)) - np.minimum(lo, E.min(0))) / (hi - lo)
            outside = float(np.mean(((E < lo) | (E > hi)).any(1)))
        else:
            ratio, outside = np.ones(2), 0.0
        out[f"q{q:g}"] = {"extent_ratio": float(ratio.max()), "ends_outside": outside}
    return out


def far_field(model, scans) -> dict:
    lo_hi = hits_extent(scans)
    c = 0.5 * (lo_hi[:2] + lo_hi[2:])
    Q = np.array([[lo_hi[2] + 10.0, c[1]], [c[0], lo_hi[1] - 10.0], [c[0] + 500.0, c[1]],
                  [c[0], c[1] + 500.0]])
    p, sd = model.predict_std(Q)
    return {"p_10m": p[:2].tolist(), "std_10m": sd[:2].tolist(), "p_500m": p[2:].tolist(),
            "std_500m": sd[2:].tolist()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--logs", nargs="+", default=DEV)
    ap.add_argument("--protocols", nargs="+", default=PROTOCOLS, choices=PROTOCOLS)
    ap.add_argument("--max-scans", type=int, default=100)
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--tiny", action="store_true", help="a small simulated building (seconds)")
    args = ap.parse_args(argv)

    if args.tiny:
        from potmap.sim import simulate

        logs = [("sim-indoor", simulate("indoor", n_scans=24, seed=3))]
        protocols, opts = ["beams", "forward"], {"forward": {"horizon": 4, "checkpoints": 3}}
    else:
        logs = list(iter_logs(args.logs, args.max_scans))
        protocols, opts = args.protocols, {}
    doc = {"command": "python benchmarks/unknown_space.py " + " ".join(argv or sys.argv[1:]),
           "max_scans": args.max_scans, "variants": [], "far": {}, "no_return": {}}
    variants = {"knn": ("knn", {}), "bhm": ("bhm", {}), "bhm+bias": ("bhm", {"bias": True})}
    for name, scans in logs:
        doc["no_return"][name] = no_return_stats(scans)
        for protocol in protocols:
            for label, (model, params) in variants.items():
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    r = evaluate(scans, model, protocol=protocol, seed=0, params=dict(params),
                                 measure_query=False, **opts.get(protocol, {}))
                doc["variants"].append({"dataset": name, "protocol": protocol, "model": label,
                                        "auc": r.auc, "nll": r.nll, "ece": r.ece})
                print(f"{name:16s} {protocol:8s} {label:9s} AUC {r.auc:.4f} NLL {r.nll:.4f} "
                      f"ECE {r.ece:.4f}", file=sys.stderr, flush=True)
        m = BayesianHilbertMap().fit_scans(scans, random_state=0)
        doc["far"][name] = far_field(m, scans)

    print(f"{'log':16s} {'protocol':8s} {'model':9s} {'AUC':>7s} {'NLL':>7s} {'ECE':>7s}")
    for r in doc["variants"]:
        print(f"{r['dataset']:16s} {r['protocol']:8s} {r['model']:9s} {r['auc']:7.4f} "
              f"{r['nll']:7.4f} {r['ece']:7.4f}")
    print(f"\n{'log':16s} {'P 10 m':>14s} {'std 10 m':>14s} {'P 500 m':>14s} {'std 500 m':>14s}")
    for name, f in doc["far"].items():
        print(f"{name:16s} {min(f['p_10m']):6.3f}-{max(f['p_10m']):6.3f} "
              f"{min(f['std_10m']):6.3f}-{max(f['std_10m']):6.3f} "
              f"{min(f['p_500m']):6.3f}-{max(f['p_500m']):6.3f} "
              f"{min(f['std_500m']):6.3f}-{max(f['std_500m']):6.3f}")
    print(f"\n{'log':16s} {'no return':>9s} " + " ".join(f"{'q' + format(q, 'g'):>14s}"
                                                    for q in QUANTILES))
    for name, st in doc["no_return"].items():
        cells = " ".join(f"x{st[f'q{q:g}']['extent_ratio']:.2f} out {st[f'q{q:g}']['ends_outside']:.2f}"
                         for q in QUANTILES)
        print(f"{name:16s} {st['no_return_fraction']:9.3f} {cells}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        text = json.dumps(doc, indent=1)
        atomic_write(args.json, lambda p: p.write_text(text))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
