"""Incremental ranking (``RankReuse``) against the full ranking, side by side in one run.

Runs with no arguments on the defaults: atoms from freiburg-079 (ABHM sources, the
table of record's), transferred into the first ``--max-scans`` (100) scans of csail (dev) and
freiburg-101 (test), protocol ``beams``, seed 0. For each log and each ranking variant it
reports:

* POT's AUC / NLL on the protocol's held-out beams and its adaptation time per scan (median,
  ``evaluate``), with the ranking stage's own time per scan;
* on every scan of the log, the fraction of sector choices (atom, rotation) equal to the full
  ranking's (agreement), how often the full ranking itself keeps a sector's previous choice
  (persistence: the most that reusing a choice can agree with), and how many rankings ran in
  full, were re-scored, or fell back (``ranking_stats_``).

It prints a table and, with ``--json PATH``, writes every figure; ``python benchmarks/report.py``
renders the JSON into ``docs/transport.md``. Choose defaults on the dev log only.

    python benchmarks/rank_reuse.py [--logs csail ...] [--max-scans 100]
                                    [--json docs/figures/rank_reuse.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _logs import TINY_LOG, TINY_SCANS, add_tiny  # noqa: E402
from potmap.errors import ConvergenceWarning  # noqa: E402
from potmap.evaluation.runner import evaluate  # noqa: E402
from potmap.io.atomic import atomic_write  # noqa: E402
from potmap.transport import ParameterTransport, RankingConfig, RankReuse  # noqa: E402
from record import DEV, atoms_for, load_log, log_path  # noqa: E402


def _reuse(**kw) -> RankingConfig:
    """The default ranking with incremental ranking ``RankReuse(**kw)``."""
    return RankingConfig(rank_reuse=RankReuse(**kw))


#: ranking variants: name -> ParameterTransport keyword arguments
VARIANTS: dict[str, dict] = {
    "full ranking": {},
    "reuse (defaults: 3 candidates, refresh 10, degrade 2)": {"ranking": _reuse()},
    "reuse, degrade 1.25": {"ranking": _reuse(degrade=1.25)},
    "reuse, no fallback on degrade": {"ranking": _reuse(degrade=1e9)},
}


def _choices(pt) -> dict:
    return {(c.scan, c.sector): (c.atom, c.rotation) for c in pt.choices_}


def persistence(choices: dict) -> float:
    """Fraction of sector choices equal to the same sector's choice in the previous scan."""
    same = [v == choices[(s - 1, k)] for (s, k), v in choices.items() if (s - 1, k) in choices]
    return float(np.mean(same)) if same else float("nan")


def agreement(a: dict, b: dict) -> float:
    common = set(a) & set(b)
    return float(np.mean([a[k] == b[k] for k in common])) if common else float("nan")


def run_log(name: str, max_scans: int, cache: Path, log, tiny: bool = False) -> dict | None:
    seq = load_log(name, max_scans)
    src, atoms = atoms_for(name, cache, tiny)
    if atoms is None:
        log(f"skip {name}: no source log {src}")
        return None
    out = {"atoms": f"{src}, 6 atoms, ABHM sources", "n_scans": len(seq),
           "split": "dev" if name in DEV else "test", "variants": {}}
    full = None
    for variant, kw in VARIANTS.items():
        # the ranking on every scan of the log (choices, stage times, fallbacks)
        pt = ParameterTransport(atoms, **kw).prepare()
        for s in seq:
            pt.partial_fit(s)
        ch = _choices(pt)
        if full is None:
            full = ch
        r = evaluate(seq, "pot", protocol="beams", seed=0, atoms=atoms, params=dict(kw),
                     measure_query=False)
        row = {"auc": r.auc, "nll": r.nll, "adapt_ms_per_scan": r.adapt_ms_per_scan,
               "rank_ms_per_scan": pt.stage_ms_["rank"] / len(seq),
               "hq_ms_per_scan": pt.stage_ms_["hq"] / len(seq),
               "agreement_with_full": agreement(ch, full), "persistence": persistence(ch),
               "ranking_stats": dict(pt.ranking_stats_), "n_choices": len(ch)}
        out["variants"][variant] = row
        log(f"{name:14s} {variant:52s} AUC {r.auc:.4f} NLL {r.nll:.4f} rank "
            f"{row['rank_ms_per_scan']:6.1f} ms/scan agreement {row['agreement_with_full']:.3f}")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--logs", nargs="+", default=["csail", "freiburg-101"])
    ap.add_argument("--max-scans", type=int, default=100)
    ap.add_argument("--atom-cache", type=Path, default=Path("results/atoms"))
    ap.add_argument("--json", type=Path, default=None)
    add_tiny(ap)
    args = ap.parse_args(argv)
    if args.tiny:
        args.logs, args.max_scans = [TINY_LOG], TINY_SCANS
    warnings.simplefilter("ignore", ConvergenceWarning)

    def log(msg):
        print(msg, file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    doc = {"benchmark": "rank_reuse", "machine": f"{platform.node()} {platform.machine()}",
           "command": "python benchmarks/rank_reuse.py "
           + " ".join(argv if argv is not None else sys.argv[1:]), "logs": {}}
    for name in args.logs:
        if not log_path(name).exists():
            log(f"skip {name}: {log_path(name)} not found")
            continue
        d = run_log(name, args.max_scans, args.atom_cache, log, args.tiny)
        if d is not None:
            doc["logs"][name] = d
    doc["total_s"] = time.perf_counter() - t0
    print(f"\n{'log':14s} {'variant':52s} {'AUC':>7s} {'NLL':>7s} {'rank ms':>8s} "
          f"{'agree':>6s} {'persist':>7s}  full/reused/degraded")
    for name, d in doc["logs"].items():
        for variant, r in d["variants"].items():
            st = r["ranking_stats"]
            print(f"{name:14s} {variant:52s} {r['auc']:7.4f} {r['nll']:7.4f} "
                  f"{r['rank_ms_per_scan']:8.1f} {r['agreement_with_full']:6.3f} "
                  f"{r['persistence']:7.3f}  {st['full']}/{st['reused']}/{st['degraded']}")
    if args.json is not None:
        text = json.dumps(doc, indent=1)
        atomic_write(args.json, lambda p: p.write_text(text))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
