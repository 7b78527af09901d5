"""Where transfer pays: AUC and NLL against the scans seen and against the beams kept.

Two regimes where a target has little data, side by side for the kNN floor, BHM, RePOT
(online, the transported kernels as basis functions), RePOT with the earlier lattice
projection, POT and ABHM, on the first scans of every shared log:

* **cold start**: ``forward`` with checkpoints after 1, 2, 4, 8, 16 and 32 scans seen
  (``--at``), each scored on the next ``--horizon`` (2) scans before the map sees them;
* **sparse beams**: ``sparse`` keeping 1 of 32 and 1 of 64 beams (``--keep-every``) over the
  first ``--sparse-scans`` (100) scans.

RePOT without its transported kernels is BHM exactly (the same lattices, prior, points and
update; ``tests/test_transfer_curve.py`` checks it to 1e-12), so the BHM rows are also the
no-transport ablation. POT and RePOT transfer atoms built with the defaults of ``potmap atoms
build`` (ABHM sources, 6 atoms) from the first 100 scans of freiburg-079; freiburg-079 itself
uses atoms from csail. Every row is written to ``--json`` as it is measured and a rerun skips
the rows the file holds; ``--png`` draws the curves (mean over the logs of each split, one
panel per regime and metric). ``python benchmarks/report.py`` renders the JSON into
``docs/transport.md``.

    python benchmarks/transfer_curve.py [--logs dev|test|NAME ...] [--models ...]
        [--at 1,2,4,8,16,32] [--horizon 2] [--keep-every 32 64] [--sparse-scans 100]
        [--variant LABEL=MODEL:JSON] [--json docs/figures/transfer_curve_dev.json]
        [--png docs/figures/transfer_curve_dev.png] [--tiny]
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

import numpy as np  # noqa: E402
import torch  # noqa: E402

from _logs import (  # noqa: E402
    DEV,
    TEST,
    TINY_LOG,
    TINY_SCANS,
    add_tiny,
    atoms_for,
    load_log,
    log_path,
    write_json,
)
from potmap.evaluation.runner import evaluate  # noqa: E402

#: label -> (evaluate's model, its params)
MODELS = {
    "knn": ("knn", {}),
    "bhm": ("bhm", {}),
    "repot": ("repot", {}),
    "repot-lattice": ("repot", {"repot_params": {"projection": "sample", "prior_var": 10.0,
                                                 "var_scale": 100.0}}),
    "pot": ("pot", {}),
    "abhm": ("abhm", {}),
}
LABELS = {"knn": "kNN floor", "bhm": "BHM (= RePOT without transport)", "repot": "RePOT",
          "repot-lattice": "RePOT, lattice projection", "pot": "POT", "abhm": "ABHM"}
def _row(r, label: str, name: str, regime: str, value: int, wall: float, caught) -> dict:
    pc = r.per_checkpoint
    return {"dataset": name, "split": "dev" if name in DEV else "test", "model": label,
            "regime": regime, "value": value, "auc": r.auc, "nll": r.nll, "acc": r.acc,
            "ece": r.ece, "n_test": r.n_test, "per_checkpoint": pc,
            "fit_ms_per_scan": r.fit_ms_per_scan,
            "fit_ms_per_scan_median": r.fit_ms_per_scan_median,
            "adapt_ms_per_scan": r.adapt_ms_per_scan, "n_train_scans": r.n_train_scans,
            "wall_s": wall, "warnings": sorted({str(w.message)[:160] for w in caught})}


def run(args) -> dict:
    doc = {"rows": []}
    if args.json and args.json.exists():
        doc = json.loads(args.json.read_text())
    done = {(r["dataset"], r["model"], r["regime"], r["value"]) for r in doc["rows"]}
    doc.update(machine={"platform": platform.platform(), "cpus": os.cpu_count(),
                        "python": platform.python_version(), "torch": torch.__version__},
               at=args.at, horizon=args.horizon, keep_every=args.keep_every,
               sparse_scans=args.sparse_scans, seed=args.seed,
               command="python benchmarks/transfer_curve.py " + " ".join(args.argv))
    models = dict(MODELS)
    for v in args.variant:
        label, spec = v.split("=", 1)
        base, params = spec.split(":", 1)
        models[label] = (base, json.loads(params))
    n_forward = args.at[-1] + args.horizon
    for name in args.logs:
        if not log_path(name).exists():
            print(f"skip {name}: {log_path(name)} not found", file=sys.stderr)
            continue
        seqs: dict = {}
        jobs = [("forward", 0)] + [("sparse", k) for k in args.keep_every]
        for regime, value in jobs:
            n = n_forward if regime == "forward" else args.sparse_scans
            for label in args.models:
                if (name, label, regime, value) in done:
                    continue
                model, params = models[label]
                seq = seqs.get(n)
                if seq is None:
                    seq = seqs[n] = load_log(name, n)
                kw = {"at": args.at, "horizon": args.horizon} if regime == "forward" else {
                    "keep_every": value}
                atoms = None
                if model in ("pot", "repot"):
                    _, atoms = atoms_for(name, args.atom_cache, args.tiny)
                    if atoms is None:
                        print(f"skip {label}: no atom source", file=sys.stderr)
                        continue
                t0 = time.perf_counter()
                with warnings.catch_warnings(record=True) as caught:
                    warnings.simplefilter("always")
                    r = evaluate(seq, model, protocol=regime, seed=args.seed,
                                 params=json.loads(json.dumps(params)), atoms=atoms,
                                 measure_query=False, **kw)
                row = _row(r, label, name, regime, value, time.perf_counter() - t0, caught)
                doc["rows"].append(row)
                done.add((name, label, regime, value))
                curve = " ".join(f"{c['auc'] if c['auc'] is not None else float('nan'):.3f}"
                                 for c in r.per_checkpoint)
                print(f"{name:18s} {regime:7s} {value:3d} {label:14s} AUC {r.auc:.4f} "
                      f"NLL {r.nll:.4f} fit {r.fit_ms_per_scan:7.1f} ms/scan  [{curve}] "
                      f"({row['wall_s']:.0f} s)", file=sys.stderr, flush=True)
                if args.json:
                    write_json(args.json, doc)
    return doc


def curves(doc: dict, split: str | None = None) -> dict:
    """``{(model, "forward"|"sparse"): {"x": [...], "auc": [...], "nll": [...]}}``: the mean
    over the logs (of ``split``) that have every point of the curve."""
    out: dict = {}
    rows = [r for r in doc["rows"] if split is None or r["split"] == split]
    for model in dict.fromkeys(r["model"] for r in rows):
        fw = [r for r in rows if r["model"] == model and r["regime"] == "forward"]
        if fw:
            xs = [c["at"] for c in fw[0]["per_checkpoint"]]
            auc = [np.nanmean([np.nan if r["per_checkpoint"][i]["auc"] is None
                               else r["per_checkpoint"][i]["auc"] for r in fw])
                   for i in range(len(xs))]
            nll = [np.mean([r["per_checkpoint"][i]["nll"] for r in fw]) for i in range(len(xs))]
            out[(model, "forward")] = {"x": xs, "auc": auc, "nll": nll, "n_logs": len(fw)}
        sp = [r for r in rows if r["model"] == model and r["regime"] == "sparse"]
        ks = sorted({r["value"] for r in sp})
        if ks:
            out[(model, "sparse")] = {
                "x": ks, "auc": [np.mean([r["auc"] for r in sp if r["value"] == k]) for k in ks],
                "nll": [np.mean([r["nll"] for r in sp if r["value"] == k]) for k in ks],
                "n_logs": len({r["dataset"] for r in sp})}
    return out


def plot(doc: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    splits = [s for s in ("dev", "test") if any(r["split"] == s for r in doc["rows"])]
    fig, axes = plt.subplots(len(splits), 4, figsize=(16, 3.6 * len(splits)), squeeze=False)
    for row, split in zip(axes, splits, strict=True):
        cv = curves(doc, split)
        n_logs = len({r["dataset"] for r in doc["rows"] if r["split"] == split})
        for (model, regime), c in cv.items():
            j = 0 if regime == "forward" else 2
            for k, metric in enumerate(("auc", "nll")):
                row[j + k].plot(c["x"], c[metric], marker="o", label=LABELS.get(model, model))
        for j, (regime, metric) in enumerate([("forward", "AUC"), ("forward", "NLL"),
                                              ("sparse", "AUC"), ("sparse", "NLL")]):
            ax = row[j]
            ax.set_xscale("log", base=2)
            ax.set_xlabel("scans seen" if regime == "forward" else "1 of N beams kept")
            ax.set_ylabel(metric)
            ax.set_title(f"{split} logs ({n_logs}): {'cold start' if regime == 'forward' else 'sparse beams'}")
            ax.grid(alpha=0.3)
        row[0].legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--logs", nargs="+", default=["dev"])
    ap.add_argument("--models", nargs="+", default=list(MODELS))
    ap.add_argument("--at", default="1,2,4,8,16,32")
    ap.add_argument("--horizon", type=int, default=2)
    ap.add_argument("--keep-every", type=int, nargs="+", default=[32, 64])
    ap.add_argument("--sparse-scans", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--variant", action="append", default=[],
                    help="LABEL=MODEL:JSON, an extra model row (e.g. "
                         "'repot-vs10=repot:{\"repot_params\": {\"var_scale\": 10}}')")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--png", type=Path, default=None)
    ap.add_argument("--atom-cache", type=Path, default=Path("results/atoms"))
    add_tiny(ap)
    args = ap.parse_args(argv)
    args.argv = argv
    args.at = [int(a) for a in str(args.at).split(",")]
    logs = []
    for name in args.logs:
        logs += DEV if name == "dev" else TEST if name == "test" else [name]
    args.logs = logs
    for v in args.variant:
        args.models.append(v.split("=", 1)[0])
    if args.tiny:
        args.logs, args.models = [TINY_LOG], ["knn", "bhm", "repot"]
        args.at, args.horizon, args.keep_every, args.sparse_scans = [1, 2], 1, [8], TINY_SCANS
    torch.set_num_threads(1)
    doc = run(args)
    rows = [r for r in doc["rows"] if r["dataset"] in args.logs]
    print(f"{'log':18s} {'regime':14s} {'model':16s} {'AUC':>7s} {'NLL':>7s} {'ms/scan':>8s}")
    for r in rows:
        reg = f"{r['regime']} {r['value'] or ''}".strip()
        print(f"{r['dataset']:18s} {reg:14s} {r['model']:16s} {r['auc']:7.4f} {r['nll']:7.4f} "
              f"{r['fit_ms_per_scan']:8.2f}")
        if r["regime"] == "forward":
            for c in r["per_checkpoint"]:
                auc = float("nan") if c["auc"] is None else c["auc"]
                print(f"{'':18s} {'  after ' + str(c['at']):14s} {'':16s} {auc:7.4f} "
                      f"{c['nll']:7.4f}")
    if args.png:
        plot(doc, args.png)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
