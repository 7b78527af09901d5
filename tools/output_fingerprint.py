"""Fingerprint potmap's outputs, to show that a change of structure left them as they were.

Runs a fixed set of small jobs (every registered model through ``evaluate`` on a simulated
log, the serial and the Dask transfers, the quick demo, and, where the shared data are
present, POT / RePOT / BHM on the first scans of freiburg-079) and writes their metrics and
a sample of their predictions as JSON. ``--compare OLD.json`` prints every value that moved
by more than ``--tol`` (default 1e-9) and exits 1 if any did.

    python tools/output_fingerprint.py --json before.json
    python tools/output_fingerprint.py --json after.json --compare before.json
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

QUERY = np.stack(np.meshgrid(np.linspace(-20, 60, 9), np.linspace(-20, 60, 9)), -1).reshape(-1, 2)


def _metrics(r) -> dict:
    d = r.as_dict() if hasattr(r, "as_dict") else dict(r)
    keep = ("acc", "auc", "nll", "n_train", "n_test", "n_kernels", "n_transported_scans")
    out = {k: d[k] for k in keep if k in d}
    out["per_checkpoint_nll"] = [c["nll"] for c in d.get("per_checkpoint", [])]
    return out


def _preds(model, X=QUERY) -> list[float]:
    return [float(v) for v in model.predict_proba(X)[:, 1]]


def jobs(shared: Path | None) -> dict:
    from potmap.evaluation.runner import evaluate
    from potmap.mapping.distributed import distributed_transfer
    from potmap.sim import simulate
    from potmap.transport import AtomDictionary, build_atoms, transfer

    out: dict = {}
    src = simulate("indoor", n_scans=30, seed=5)
    tgt = simulate("indoor", n_scans=24, seed=6)
    atoms = build_atoms([src], source_model="bhm", random_state=0)
    fwd = dict(protocol="forward", horizon=4, at=[1, 2, 4, 8], measure_query=False)
    for model in ("knn", "bhm", "octomap", "pot", "repot", "repot-batch"):
        for name, kw in (("beams", dict(protocol="beams", measure_query=False)), ("fwd", fwd)):
            t0 = time.perf_counter()
            r = evaluate(tgt, model, seed=1, atoms=atoms if model in ("pot", "repot", "repot-batch")
                         else None, **kw)
            out[f"sim/{model}/{name}"] = {**_metrics(r), "pred": _preds(r.estimator)}
            print(f"sim/{model}/{name} {time.perf_counter() - t0:.1f} s", file=sys.stderr)
    r = evaluate(simulate("indoor", n_scans=8, seed=7), "abhm", protocol="beams", seed=1,
                 measure_query=False, params={"n_steps": 10})
    out["sim/abhm/beams"] = {**_metrics(r), "pred": _preds(r.estimator)}
    for refine in (False, True):
        km = transfer(tgt, atoms, refine=refine, random_state=3)
        out[f"sim/transfer/refine={refine}"] = {"n": len(km), "pred": _preds(km)}
    for sched in ("sync", "local"):
        for refine in (False, "online", "batch"):
            res = distributed_transfer(tgt, atoms, scheduler=sched, refine=refine,
                                       random_state=3, batch_size=5)
            out[f"sim/dask-{sched}/refine={refine}"] = {"n": len(res.kernel_map),
                                                        "pred": _preds(res.kernel_map)}
    from potmap.experiments.demo import run_demo

    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        res = run_demo(Path(d) / "demo", quick=True, seed=0)
        print(f"demo {time.perf_counter() - t0:.1f} s", file=sys.stderr)
        for name, m in res.metrics.items():
            out[f"demo/{name}"] = dict(m)
    if shared is not None:
        from potmap.api import load_dataset

        cache = Path(os.environ.get("POTMAP_ATOM_CACHE", "/work/cache/atoms-csail-abhm.npz"))
        if cache.exists():
            from potmap.data.scan import ScanSequence

            f079 = load_dataset(shared / "radish-carmen-2d" / "freiburg-079-corrected.log.gz")
            f079 = ScanSequence(list(f079)[:40])
            real = AtomDictionary.load(cache)
            for model in ("bhm", "pot", "repot"):
                r = evaluate(f079, model, seed=0, atoms=real if model != "bhm" else None,
                             protocol="forward", horizon=4, at=[1, 4, 16], measure_query=False)
                out[f"f079/{model}/fwd"] = _metrics(r)
                print(f"f079/{model}", file=sys.stderr)
    return out


def _flatten(d, prefix=""):
    if isinstance(d, dict):
        for k, v in d.items():
            yield from _flatten(v, f"{prefix}/{k}" if prefix else str(k))
    elif isinstance(d, list):
        for i, v in enumerate(d):
            yield from _flatten(v, f"{prefix}[{i}]")
    else:
        yield prefix, d


def compare(new: dict, old: dict, tol: float) -> list[str]:
    a, b = dict(_flatten(new)), dict(_flatten(old))
    bad = []
    for k in sorted(set(a) | set(b)):
        if k not in a or k not in b:
            bad.append(f"{k}: only in {'new' if k in a else 'old'}")
            continue
        x, y = a[k], b[k]
        if isinstance(x, (int, float)) and isinstance(y, (int, float)) and x is not None:
            if not (math.isclose(x, y, rel_tol=tol, abs_tol=tol)
                    or (math.isnan(x) and math.isnan(y))):
                bad.append(f"{k}: {y!r} -> {x!r} ({x - y:+.3g})")
        elif x != y:
            bad.append(f"{k}: {y!r} -> {x!r}")
    return bad


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", required=True)
    ap.add_argument("--compare")
    ap.add_argument("--tol", type=float, default=1e-9)
    a = ap.parse_args(argv)
    shared = os.environ.get("POTMAP_SHARED_DATA")
    warnings.simplefilter("ignore")
    out = jobs(Path(shared) if shared and Path(shared).exists() else None)
    Path(a.json).write_text(json.dumps(out, indent=1))
    if a.compare:
        bad = compare(out, json.loads(Path(a.compare).read_text()), a.tol)
        print("\n".join(bad) if bad else "no output moved by more than the tolerance")
        return 1 if bad else 0
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
