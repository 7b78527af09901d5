"""BHM's basis against the kNN floor on the dev logs: the measurement behind BHM's defaults.

Runs with no arguments on the defaults: the dev logs (freiburg-079, csail, freiburg-campus;
their first ``--max-scans`` = 100 scans), protocols beams, blocks, sparse and forward, seed 0.
Each log and protocol is scored for the kNN floor and for a cumulative ablation of BHM, from the
single-lattice model of Senanayake and Ramos (the defaults of earlier releases,
``potmap.models.bhm.SINGLE_SCALE``) to today's defaults, one change at a time:

    single lattice -> + bias -> + coarse lattice (8 x spacing) -> + prior_var 30
                   -> + precision_discount 2 (= the defaults)

plus two single-change variants (a 0.15 m fine lengthscale, a discount of 4). It prints a table,
and with ``--json PATH`` writes every figure (rows resume: a rerun skips the rows the file
holds). ``python benchmarks/report.py`` renders the JSON into ``docs/defaults.md``. Use dev
logs only to choose a default (``docs/protocols.md``); ``--logs`` may name test logs to report.

    python benchmarks/bhm_basis.py [--logs csail ...] [--protocols beams ...]
                                   [--json docs/figures/bhm_basis_dev.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
import warnings
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _logs import TINY_LOG, TINY_SCANS, add_tiny  # noqa: E402
from potmap.evaluation.runner import evaluate  # noqa: E402
from potmap.io.atomic import atomic_write  # noqa: E402
from potmap.models.bhm import SINGLE_SCALE  # noqa: E402
from record import DEV, PROTOCOLS, load_log, log_path  # noqa: E402

#: the cumulative ablation, then single-change variants of the defaults ({} = the defaults)
VARIANTS: dict[str, dict] = {
    "single lattice": dict(SINGLE_SCALE),
    "+ bias": {**SINGLE_SCALE, "bias": True},
    "+ coarse lattice": {**SINGLE_SCALE, "bias": True, "coarse_spacing": "auto"},
    "+ prior_var 30": {**SINGLE_SCALE, "bias": True, "coarse_spacing": "auto",
                       "prior_var": 30.0},
    "defaults": {},
    "defaults, lengthscale 0.15": {"lengthscale": 0.15},
    "defaults, discount 4": {"precision_discount": 4.0},
}


def ablation_parser(doc: str, variants, max_scans: int) -> argparse.ArgumentParser:
    """The options every ablation takes: logs, protocols, variants, scans, seed, JSON."""
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--logs", nargs="+", default=DEV)
    ap.add_argument("--protocols", nargs="+", default=PROTOCOLS, choices=PROTOCOLS)
    ap.add_argument("--variants", nargs="+", default=list(variants), choices=list(variants))
    ap.add_argument("--max-scans", type=int, default=max_scans)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None)
    add_tiny(ap)
    return ap


def tiny(args, variants: list[str]) -> None:
    """``--tiny``: a few scans of one log, protocol beams, only ``variants``."""
    if args.tiny:
        args.logs, args.protocols, args.max_scans = [TINY_LOG], ["beams"], TINY_SCANS
        args.variants = variants


def main(argv=None) -> int:
    args = ablation_parser(__doc__, VARIANTS, 100).parse_args(argv)
    tiny(args, ["single lattice", "defaults"])

    return ablate(args, {"knn floor": ("knn", {}),
                         **{v: ("bhm", VARIANTS[v]) for v in args.variants}},
                  "python benchmarks/bhm_basis.py " + " ".join(
                      argv if argv is not None else sys.argv[1:]))


def ablate(args, variants: dict[str, tuple[str, dict]], command: str,
           evaluate_kw: dict | None = None) -> int:
    """Score every ``variant -> (model, params)`` on ``args.logs`` x ``args.protocols``.

    Rows go to ``args.json`` as they are measured (a rerun skips the rows the file holds); the
    table printed at the end says whether each row beats the kNN floor (the ``"knn floor"``
    variant). ``evaluate_kw`` are extra keyword arguments of ``evaluate`` (protocol options).
    """
    doc = {"rows": []}
    if args.json is not None and args.json.exists():
        doc = json.loads(args.json.read_text())
    doc.update(machine=f"{platform.node()} {platform.processor() or platform.machine()}",
               max_scans=args.max_scans, command=command)
    have = {(r["dataset"], r["protocol"], r["variant"]) for r in doc["rows"]}

    def save():
        if args.json is not None:
            text = json.dumps(doc, indent=1)
            atomic_write(args.json, lambda p: p.write_text(text))

    for name in args.logs:
        if not log_path(name).exists():
            print(f"skip {name}: {log_path(name)} not found", file=sys.stderr)
            continue
        seq = load_log(name, args.max_scans)
        for protocol in args.protocols:
            for variant, (model, params) in variants.items():
                if (name, protocol, variant) in have:
                    continue
                t0 = time.perf_counter()
                with warnings.catch_warnings(record=True) as caught:
                    warnings.simplefilter("always")
                    r = evaluate(seq, model, protocol=protocol, seed=args.seed, params=params,
                                 measure_query=False, **(evaluate_kw or {}).get(protocol, {}))
                row = {k: v for k, v in r.as_dict().items()
                       if k in ("auc", "nll", "acc", "fit_ms_per_scan",
                                "fit_ms_per_scan_median", "n_test", "n_train_scans",
                                "n_kernels", "n_checkpoints")}
                row.update(dataset=name, protocol=protocol, variant=variant, seed=args.seed,
                           model=model, params=dict(params),
                           wall_s=time.perf_counter() - t0,
                           warnings=sorted({type(w.message).__name__ for w in caught}))
                doc["rows"].append(row)
                save()
                print(f"{name:16s} {protocol:8s} {variant:28s} AUC {r.auc:.4f} NLL {r.nll:.4f} "
                      f"{r.fit_ms_per_scan:9.2f} ms/scan", file=sys.stderr, flush=True)
    save()
    print(f"\n{'log':16s} {'protocol':8s} {'variant':28s} {'AUC':>7s} {'NLL':>7s} "
          f"{'ms/scan':>9s} beats floor")
    floors = {(r["dataset"], r["protocol"]): r for r in doc["rows"] if r["variant"] == "knn floor"}
    for r in doc["rows"]:
        f = floors.get((r["dataset"], r["protocol"]))
        verdict = "" if f is None or r is f else (
            "yes" if r["auc"] >= f["auc"] and r["nll"] <= f["nll"] else "no")
        print(f"{r['dataset']:16s} {r['protocol']:8s} {r['variant']:28s} {r['auc']:7.4f} "
              f"{r['nll']:7.4f} {r['fit_ms_per_scan']:9.2f} {verdict}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
