"""The table of record: every model x every protocol on the dev and the test logs.

Runs with no arguments on the defaults: models knn (the floor), octomap, bhm, abhm, pot, repot
(online) and repot-batch;
protocols beams, blocks, sparse (keep every 8th beam) and forward (horizon 10, 10
checkpoints); the first ``--max-scans`` (default 100) scans of every shared CARMEN log and of
KITTI 0013, seed 0. Each row is labelled ``dev`` (freiburg-079, csail, freiburg-campus: defaults
may be tuned on them) or ``test`` (only reported). POT and RePOT transfer 6 atoms built with the
defaults of ``potmap atoms build`` (ABHM sources) from the first 100 scans of freiburg-079;
freiburg-079's own rows use atoms from csail (``_logs.atoms_for``). Every row is written to ``--json`` as soon as it is measured, and a rerun with the same
file skips the rows it already holds, so a long run can be resumed or split across processes
(``--logs``). ``python benchmarks/report.py`` renders the JSON into ``docs/results.md``.

    python benchmarks/record.py [--logs csail ...] [--models bhm knn] [--protocols beams]
                                [--max-scans 100] [--seed 0] [--json docs/figures/record.json]
                                [--redo]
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

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402

from _logs import DEV, TEST, TINY_LOG, TINY_SCANS, add_tiny, atoms_for, load_log, log_path  # noqa: E402,E501
from potmap.evaluation.runner import MODELS, evaluate  # noqa: E402
from potmap.io.atomic import atomic_write  # noqa: E402

PROTOCOLS = ["beams", "blocks", "sparse", "forward"]
def key(row: dict) -> tuple:
    return (row["dataset"], row["model"], row["protocol"], row["seed"])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--logs", nargs="+", default=DEV + TEST)
    ap.add_argument("--models", nargs="+", default=list(MODELS), choices=list(MODELS))
    ap.add_argument("--protocols", nargs="+", default=PROTOCOLS, choices=PROTOCOLS)
    ap.add_argument("--max-scans", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None, help="rows are added to this file")
    ap.add_argument("--atom-cache", type=Path, default=Path("results/atoms"))
    ap.add_argument("--redo", action="store_true",
                    help="measure again the rows these --logs / --models / --protocols / --seed "
                         "select (they replace the file's rows; e.g. after a model changed)")
    add_tiny(ap)
    args = ap.parse_args(argv)
    if args.tiny:
        args.logs, args.models, args.protocols = [TINY_LOG], ["knn", "bhm", "pot"], ["beams"]
        args.max_scans = TINY_SCANS
    torch.set_num_threads(1)

    doc = {"rows": []}
    if args.json and args.json.exists():
        doc = json.loads(args.json.read_text())
    if args.redo:
        doc["rows"] = [r for r in doc["rows"] if not (
            r["dataset"] in args.logs and r["model"] in args.models
            and r["protocol"] in args.protocols and r["seed"] == args.seed)]
    done = {key(r) for r in doc["rows"]}
    doc["machine"] = {"platform": platform.platform(), "cpus": os.cpu_count(),
                      "python": platform.python_version(), "torch": torch.__version__}
    doc["command"] = "python benchmarks/record.py " + " ".join(argv or sys.argv[1:])
    doc["max_scans"] = args.max_scans
    for name in args.logs:
        if not log_path(name).exists():
            print(f"skip {name}: {log_path(name)} not found", file=sys.stderr)
            continue
        seq = None
        for protocol in args.protocols:
            for model in args.models:
                if (name, model, protocol, args.seed) in done:
                    continue
                seq = seq if seq is not None else load_log(name, args.max_scans)
                kw = {}
                if model in ("pot", "repot", "repot-batch"):
                    kw["atoms_source"], kw["atoms"] = atoms_for(name, args.atom_cache,
                                                                args.tiny)
                    if kw["atoms"] is None:
                        print(f"skip {model}: no source log {kw['atoms_source']}",
                              file=sys.stderr)
                        continue
                t0 = time.perf_counter()
                with warnings.catch_warnings(record=True) as caught:
                    warnings.simplefilter("always")
                    try:
                        r = evaluate(seq, model, protocol=protocol, seed=args.seed,
                                     atoms=kw.get("atoms"))
                    except ImportError as exc:
                        print(f"skip {model}: {exc}", file=sys.stderr)
                        continue
                row = r.as_dict()
                row.update(dataset=name, split="dev" if name in DEV else "test",
                           n_scans_log=len(seq), wall_s=time.perf_counter() - t0,
                           warnings=sorted({str(w.message)[:160] for w in caught}),
                           atoms_source=kw.get("atoms_source"))
                doc["rows"].append(row)
                done.add(key(row))
                print(f"{name:18s} {protocol:8s} {model:8s} AUC {r.auc:.4f} NLL {r.nll:.4f} "
                      f"bNLL {r.nll_balanced:.4f} d {r.test_train_distance_median_m:.3f} m "
                      f"fit {r.fit_ms_per_scan:8.2f} ms/scan ({row['wall_s']:.0f} s)",
                      file=sys.stderr, flush=True)
                if args.json:
                    args.json.parent.mkdir(parents=True, exist_ok=True)
                    text = json.dumps(doc, indent=1, default=float)
                    atomic_write(args.json, lambda p, t=text: p.write_text(t))
    rows = [r for r in doc["rows"] if r["dataset"] in args.logs]
    print(f"{'log':18s} {'split':5s} {'protocol':8s} {'model':8s} {'AUC':>7s} {'NLL':>7s} "
          f"{'bACC':>7s} {'bNLL':>7s} {'dist m':>7s} {'ms/scan':>8s}")
    for r in rows:
        print(f"{r['dataset']:18s} {r['split']:5s} {r['protocol']:8s} {r['model']:8s} "
              f"{r['auc']:7.4f} {r['nll']:7.4f} {r['acc_balanced']:7.4f} {r['nll_balanced']:7.4f} "
              f"{r['test_train_distance_median_m']:7.3f} {r['fit_ms_per_scan']:8.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
