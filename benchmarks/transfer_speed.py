"""What transfer costs per scan, side by side in one process: BHM, RePOT, POT and ABHM.

On the first ``--max-scans`` (100) scans of each dev log, protocol ``beams``, seed 0 (the
training beams of every scan), after a warm-up that compiles BHM's kernels:

* **BHM**: its whole fit per scan (sampling excluded, as ``evaluate`` times it);
* **RePOT** (online, its defaults: keyframes at novelty 0.5): its whole time per scan, the
  transport of its keyframes included, and the time of its slowest keyframe;
* **POT**, every scan transported (its default), and the levers: keyframes (whole scans at
  novelty 0.5; sectors at 0.3), the couplings at ``hq_tol=1e-3`` with ``rank_keep=4``, and
  the same in float32: the adaptation per scan, amortised (the mean over all scans), the
  slowest scan, and AUC / NLL on the held-out beams;
* **ABHM**: its fit per scan.

The targets it judges: RePOT's time per scan at most 3x BHM's; POT's adaptation, amortised, at
most 5x BHM's fit per scan and below ABHM's; no keyframe over 100 ms. Time it on a machine
nobody else is loading. Atoms: ``_logs.atoms_for`` (6, ABHM sources, freiburg-079; csail for
freiburg-079 itself).

    python benchmarks/transfer_speed.py [--logs dev|NAME ...] [--max-scans 100]
                                        [--json docs/figures/transfer_speed.json] [--tiny]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import warnings
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from _logs import DEV, TINY_LOG, TINY_SCANS, add_tiny, atoms_for, load_log, write_json  # noqa: E402,E501


def _variants() -> dict:
    from potmap.transport import CouplingConfig, KeyframeConfig, RankingConfig

    return {
        "pot-keyframes": lambda: {"keyframes": KeyframeConfig(keyframe_novelty=0.5)},
        "pot-sector-keyframes": lambda: {"keyframes": KeyframeConfig(
            keyframe_novelty=0.3, keyframe_unit="sector")},
        "pot-tol1e-3": lambda: {"coupling": CouplingConfig(hq_tol=1e-3),
                                "ranking": RankingConfig(rank_keep=4)},
        "pot-float32": lambda: {"coupling": CouplingConfig(hq_tol=1e-3, dtype=torch.float32),
                                "ranking": RankingConfig(rank_keep=4)},
    }


def measure(name: str, seq, atoms, models: list[str]) -> dict:
    from potmap.evaluation.runner import evaluate

    variants = _variants()
    out: dict = {"dataset": name, "n_scans": len(seq)}
    for label in models:
        kw: dict = {"protocol": "beams", "seed": 0, "measure_query": False}
        model = "pot" if label.startswith("pot") else label
        if model in ("pot", "repot"):
            kw["atoms"] = atoms
        if label in variants:
            kw["params"] = variants[label]()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            r = evaluate(seq, model, **kw)
        row = {"auc": r.auc, "nll": r.nll, "fit_ms_per_scan": r.fit_ms_per_scan}
        est = r.estimator
        pt = getattr(est, "transport_", None) if model == "repot" else None
        if model == "pot":  # the adaptation of every training scan, timed on its own
            from potmap.data.splits import make_holdout
            from potmap.transport import ParameterTransport

            train, _ = make_holdout(seq, "beams", 0).train_scans(seq)
            pt = ParameterTransport(atoms, random_state=0, **kw.get("params", {})).prepare()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                for i, s in enumerate(train):
                    pt.partial_fit(s, i)
        times = None if pt is None else np.asarray(pt.adapt_ms_per_scan_)
        if times is not None and times.size:
            row["adapt_ms_per_scan_mean"] = float(times.mean())
            row["keyframe_ms_max"] = float(times.max())
            row["n_transported"] = int(pt.n_transported_)
        out[label] = row
    return out


def judge(row: dict) -> list[tuple[str, float, str, bool]]:
    b = row["bhm"]["fit_ms_per_scan"]
    checks = []
    if "repot" in row:
        v = row["repot"]["fit_ms_per_scan"] / b
        checks.append(("RePOT time per scan / BHM's", v, "<= 3", v <= 3))
    for label in [m for m in row if isinstance(row[m], dict) and m.startswith("pot")]:
        if label in row and row[label].get("adapt_ms_per_scan_mean") is not None:
            v = row[label]["adapt_ms_per_scan_mean"] / b
            checks.append((f"{label} adaptation (amortised) / BHM's fit", v, "<= 5", v <= 5))
            if "abhm" in row:
                a = row["abhm"]["fit_ms_per_scan"]
                checks.append((f"{label} adaptation (amortised) / ABHM's fit",
                               row[label]["adapt_ms_per_scan_mean"] / a, "< 1",
                               row[label]["adapt_ms_per_scan_mean"] < a))
    for label in [m for m in row if isinstance(row[m], dict) and m not in ("bhm", "abhm")]:
        if "keyframe_ms_max" in row[label]:
            v = row[label]["keyframe_ms_max"]
            checks.append((f"{label} slowest keyframe (ms)", v, "<= 100", v <= 100))
    return checks


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--logs", nargs="+", default=["dev"])
    ap.add_argument("--max-scans", type=int, default=100)
    ap.add_argument("--models", nargs="+", default=[
        "bhm", "repot", "pot", "pot-keyframes", "pot-sector-keyframes", "pot-tol1e-3",
        "pot-float32", "abhm"])
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--atom-cache", type=Path, default=Path("results/atoms"))
    add_tiny(ap)
    args = ap.parse_args(argv)
    logs = [x for name in args.logs for x in (DEV if name == "dev" else [name])]
    if args.tiny:
        logs, args.max_scans, args.models = [TINY_LOG], TINY_SCANS, ["bhm", "repot"]
    torch.set_num_threads(1)
    from potmap.models.bhm import compile_kernels

    compile_kernels()
    doc = {"command": "python benchmarks/transfer_speed.py " + " ".join(argv),
           "machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                       "torch": torch.__version__}, "rows": []}
    for name in logs:
        seq = load_log(name, args.max_scans)
        if seq is None:
            print(f"skip {name}: not found", file=sys.stderr)
            continue
        _, atoms = atoms_for(name, args.atom_cache, args.tiny)
        if atoms is None:
            print(f"skip {name}: no atom source", file=sys.stderr)
            continue
        row = measure(name, seq, atoms, args.models)
        row["checks"] = [list(c) for c in judge(row)]
        doc["rows"].append(row)
        print(f"{name}: " + ", ".join(f"{m} {row[m]['fit_ms_per_scan']:.1f} ms/scan"
                                      for m in args.models), file=sys.stderr, flush=True)
        if args.json:
            write_json(args.json, doc)
    print(f"{'log':18s} {'check':48s} {'value':>8s} {'target':>7s}")
    for row in doc["rows"]:
        for what, v, target, ok in row["checks"]:
            print(f"{row['dataset']:18s} {what:48s} {v:8.1f} {target:>7s} "
                  f"{'met' if ok else 'NOT MET'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
