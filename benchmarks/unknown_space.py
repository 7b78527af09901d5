"""What a map claims where nothing was seen, and the design choices behind it.

Three measurements, each a table and a section of ``--json``:

* ``variants``: on every protocol of the dev logs, beside the kNN floor (AUC, NLL and ECE,
  seed 0, the first ``--max-scans`` scans), BHM at its defaults (the bias fades within
  ``bias_reach`` = 3 m of its data's extent) against the same BHM with the bias everywhere
  (``bias_reach=inf``, a global constant), fading within 1.5 m or 6 m, or no bias; and the
  calibration levers (precision discount 1 or 4, prior variance 10, coarse prior variance 3, no
  coarse lattice, coarse lengthscale 0.5 m, fine lengthscale 0.15 m) with, for the defaults, the temperature fitted on the test points themselves
  (``oracle_temperature``: the best any single temperature could do, an upper bound).
* ``far``: P(occupied) and its standard deviation 10 m outside the hits' extent (on each side)
  and 500 m away, per log and bias variant.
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
import sys
import warnings
from pathlib import Path

import numpy as np

from _logs import DEV, iter_logs, write_json
from potmap.evaluation.runner import evaluate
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
    Q = np.array([[lo_hi[2] + 10.0, c[1]], [lo_hi[0] - 10.0, c[1]], [c[0], lo_hi[3] + 10.0],
                  [c[0], lo_hi[1] - 10.0], [c[0] + 500.0, c[1]], [c[0], c[1] + 500.0]])
    p, sd = model.predict_std(Q)
    return {"p_10m": p[:4].tolist(), "std_10m": sd[:4].tolist(), "p_500m": p[4:].tolist(),
            "std_500m": sd[4:].tolist()}


def oracle_temperature(result, scans, protocol: str, options: dict) -> dict:
    """The single logit scale ``k`` (mean and spread scaled alike) that minimises the NLL of
    the last test set itself, and the ECE and NLL it reaches there."""
    from scipy.optimize import minimize_scalar
    from scipy.special import expit

    from potmap.data.splits import make_plan
    from potmap.evaluation.metrics import NLL_CLIP, expected_calibration_error

    test = make_plan(scans, protocol, seed=0, **options).tests[-1]
    m, v = result.estimator.predict_logit(test.X)

    def prob(k: float) -> np.ndarray:
        return expit(k * m / np.sqrt(1.0 + np.pi * k * k * v / 8.0))

    def nll(k: float) -> float:
        p = np.clip(prob(k), NLL_CLIP, 1.0 - NLL_CLIP)
        return float(-np.mean(np.where(test.y == 1, np.log(p), np.log1p(-p))))

    k = float(minimize_scalar(nll, bounds=(0.05, 5.0), method="bounded").x)
    return {"k": k, "ece": expected_calibration_error(test.y, prob(k)), "nll": nll(k),
            "ece_at_1": expected_calibration_error(test.y, prob(1.0)), "nll_at_1": nll(1.0)}


VARIANTS = {
    "knn": ("knn", {}),
    "bhm": ("bhm", {}),
    "bias global": ("bhm", {"bias_reach": float("inf")}),
    "bias 1.5 m": ("bhm", {"bias_reach": 1.5}),
    "bias 6 m": ("bhm", {"bias_reach": 6.0}),
    "no bias": ("bhm", {"bias": False}),
    "discount 1": ("bhm", {"precision_discount": 1.0}),
    "discount 4": ("bhm", {"precision_discount": 4.0}),
    "prior var 10": ("bhm", {"prior_var": 10.0}),
    "coarse var 3": ("bhm", {"coarse_prior_var": 3.0}),
    "no coarse": ("bhm", {"coarse_spacing": None}),
    "coarse ls 0.5": ("bhm", {"coarse_lengthscale": 0.5}),
    "lengthscale 0.15": ("bhm", {"lengthscale": 0.15}),
}
BIAS_VARIANTS = ("bhm", "bias global", "bias 1.5 m", "bias 6 m", "no bias")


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
    for name, scans in logs:
        doc["no_return"][name] = no_return_stats(scans)
        for protocol in protocols:
            for label, (model, params) in VARIANTS.items():
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    r = evaluate(scans, model, protocol=protocol, seed=0, params=dict(params),
                                 measure_query=False, **opts.get(protocol, {}))
                row = {"dataset": name, "protocol": protocol, "model": label, "auc": r.auc,
                       "nll": r.nll, "ece": r.ece}
                if label == "bhm":
                    row["oracle_temperature"] = oracle_temperature(
                        r, scans, protocol, opts.get(protocol, {}))
                doc["variants"].append(row)
                print(f"{name:16s} {protocol:8s} {label:12s} AUC {r.auc:.4f} NLL {r.nll:.4f} "
                      f"ECE {r.ece:.4f}", file=sys.stderr, flush=True)
        doc["far"][name] = {}
        for label, (_, params) in VARIANTS.items():
            if label in BIAS_VARIANTS:
                m = BayesianHilbertMap(**params).fit_scans(scans, random_state=0)
                doc["far"][name][label] = far_field(m, scans)

    print(f"{'log':16s} {'protocol':8s} {'model':12s} {'AUC':>7s} {'NLL':>7s} {'ECE':>7s}")
    for r in doc["variants"]:
        extra = ""
        if "oracle_temperature" in r:
            o = r["oracle_temperature"]
            extra = f"  (oracle temperature {o['k']:.2f}: ECE {o['ece']:.4f} NLL {o['nll']:.4f})"
        print(f"{r['dataset']:16s} {r['protocol']:8s} {r['model']:12s} {r['auc']:7.4f} "
              f"{r['nll']:7.4f} {r['ece']:7.4f}{extra}")
    print(f"\n{'log':16s} {'bias':12s} {'P 10 m':>13s} {'std 10 m':>13s} {'P 500 m':>13s} "
          f"{'std 500 m':>13s}")
    for name, per in doc["far"].items():
        for label, f in per.items():
            print(f"{name:16s} {label:12s} {min(f['p_10m']):6.3f}-{max(f['p_10m']):6.3f} "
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
        write_json(args.json, doc)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
