"""City scale: parameter transport throughput against workers and target size, peak memory.

Maps simulated town2 drives of 100, 1,000 and 3,000 scans (360 beams) from a town1
dictionary with :func:`potmap.mapping.distributed.distributed_transfer`, on 1 and 2 Dask
workers, each configuration in its own subprocess so that its peak memory (client + workers,
``VmHWM``: the peak resident memory of each process) is its own. Prints a table (and
``--json PATH``) with scans per second, the time per scan, the peak memory and a linearity
check: the time per scan at the largest size over that at the smallest (the cost grows
linearly when it stays within 1.5x).

The defaults took 47 minutes on 2 cores shared with other jobs (about 20 minutes on 2 idle
cores, from the idle throughput in ``docs/scale.md``); ``--max-scans 10000`` adds the
10,000-scan drive (about 37 more minutes on 2 idle workers, 1.5 to 2 hours on the loaded
machine). ``--sizes`` and ``--workers`` choose the grid.

Examples
--------
    python benchmarks/scale.py                               # 100, 1000, 3000 scans; 1, 2 workers
    python benchmarks/scale.py --max-scans 10000 --json results/scale.json
    python benchmarks/scale.py --sizes 200 --workers 1 2 --scheduler local
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from potmap._memory import peak_rss_mb

DEFAULT_SIZES = (100, 1000, 3000, 10000)
LINEAR_RATIO = 1.5


def child(cfg: dict) -> dict:
    """One configuration, in this (fresh) process."""
    import logging

    import numpy as np

    from potmap.mapping.distributed import distributed_transfer
    from potmap.sim import simulate
    from potmap.transport import AtomDictionary

    atoms = AtomDictionary.load(cfg["atoms"])
    t0 = time.perf_counter()
    target = simulate("town2", n_scans=cfg["n_scans"], n_beams=cfg["n_beams"], seed=1)
    sim_s = time.perf_counter() - t0
    sched = cfg["scheduler"]
    workers_mb = 0.0
    t0 = time.perf_counter()
    if sched in ("local", "processes"):
        import distributed

        with distributed.LocalCluster(
                n_workers=cfg["workers"], threads_per_worker=1, processes=sched == "processes",
                host="127.0.0.1" if sched == "processes" else None, dashboard_address=None,
                scheduler_kwargs={"dashboard_address": ":0"},
                silence_logs=logging.ERROR) as cluster, distributed.Client(cluster) as client:
            start_s = time.perf_counter() - t0
            res = distributed_transfer(target, atoms, scheduler=client,
                                       batch_size=cfg["batch_size"])
            if sched == "processes":
                workers_mb = sum(client.run(peak_rss_mb).values())
    else:
        start_s = 0.0
        res = distributed_transfer(target, atoms, scheduler="sync", batch_size=cfg["batch_size"])
    return {**{k: cfg[k] for k in ("scheduler", "workers", "n_scans", "batch_size")},
            "wall_s": res.wall_s, "start_s": start_s, "simulate_s": sim_s,
            "scans_per_s": res.scans_per_s, "ms_per_scan": 1e3 * res.wall_s / res.n_done,
            "worker_ms_per_scan_median": float(np.median(res.ms_per_scan)),
            "worker_ms_per_scan_mean": float(np.mean(res.ms_per_scan)),
            # share of the wall time the workers spent transporting (1.0: never idle)
            "worker_busy": float(res.ms_per_scan.sum() / 1e3 / (res.wall_s * res.n_workers)),
            "load_avg": os.getloadavg()[0],
            "n_kernels": len(res.kernel_map), "retries": res.retries,
            "peak_mb": peak_rss_mb() + workers_mb, "client_mb": peak_rss_mb(), "workers_mb": workers_mb}


def run_config(cfg: dict) -> dict:
    out = subprocess.run([sys.executable, __file__, "--_child", json.dumps(cfg)],
                         capture_output=True, text=True)
    if out.returncode != 0:
        raise RuntimeError(f"configuration {cfg} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def build_dictionary(path: Path, tiny: bool = False) -> None:
    from potmap.sim import simulate
    from potmap.transport import build_atoms

    if tiny:  # 3 atoms of a 10-scan drive
        src = simulate("town1", n_scans=10, n_beams=90, seed=0)
        build_atoms([src], n_atoms=3, source_model="bhm", hinge_spacing=1.0).save(path)
        return
    src = simulate("town1", n_scans=60, n_beams=360, seed=0)   # the demo's source drive
    build_atoms([src]).save(path)            # the defaults: 6 atoms, ABHM sources


def table(rows: list[dict]) -> str:
    head = ("| scheduler | workers | scans | scans/s | ms/scan (wall) | ms/scan (worker median) "
            "| workers busy | kernels | peak memory (MB) | load avg |\n"
            "|---|---|---|---|---|---|---|---|---|---|")
    lines = [head]
    for r in rows:
        lines.append(f"| {r['scheduler']} | {r['workers']} | {r['n_scans']:,} | "
                     f"{r['scans_per_s']:.2f} | {r['ms_per_scan']:.0f} | "
                     f"{r['worker_ms_per_scan_median']:.0f} | {100 * r['worker_busy']:.0f}% | "
                     f"{r['n_kernels']:,} | {r['peak_mb']:.0f} | {r['load_avg']:.1f} |")
    return "\n".join(lines)


def linearity(rows: list[dict], workers: int) -> dict | None:
    rs = sorted((r for r in rows if r["workers"] == workers), key=lambda r: r["n_scans"])
    if len(rs) < 2:
        return None
    ratio = rs[-1]["ms_per_scan"] / rs[0]["ms_per_scan"]
    return {"workers": workers, "smallest": rs[0]["n_scans"], "largest": rs[-1]["n_scans"],
            "ms_per_scan": {r["n_scans"]: r["ms_per_scan"] for r in rs}, "ratio": ratio,
            "linear": ratio <= LINEAR_RATIO}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", help="target sizes (scans)")
    ap.add_argument("--max-scans", type=int, default=3000,
                    help="largest default size (default 3000; 10000 adds the 10,000-scan drive)")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--scheduler", default="processes", choices=["processes", "local", "sync"])
    ap.add_argument("--workers-at", type=int, default=1000,
                    help="size at which every worker count runs (others: the largest count)")
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--n-beams", type=int, default=360)
    ap.add_argument("--json", type=Path, help="write the results here")
    ap.add_argument("--_child", help=argparse.SUPPRESS)
    ap.add_argument("--tiny", action="store_true",
                    help="one 20-scan drive of 90 beams, serial: runs in seconds (CI)")
    args = ap.parse_args(argv)
    if args.tiny:
        args.sizes, args.workers, args.scheduler, args.n_beams = [20], [1], "sync", 90
    if args._child:
        print(json.dumps(child(json.loads(args._child))))
        return 0
    sizes = args.sizes or [n for n in DEFAULT_SIZES if n <= args.max_scans]
    wmax = max(args.workers)
    grid = [(w, n) for n in sizes for w in args.workers if w == wmax or n == args.workers_at
            or len(sizes) == 1]
    rows: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        atoms = Path(tmp) / "atoms.npz"
        t0 = time.perf_counter()
        build_dictionary(atoms, args.tiny)
        print(f"dictionary: {time.perf_counter() - t0:.1f} s", file=sys.stderr)
        for w, n in grid:
            cfg = {"atoms": str(atoms), "scheduler": args.scheduler if w > 1 or
                   args.scheduler != "sync" else "sync", "workers": w, "n_scans": n,
                   "batch_size": args.batch_size, "n_beams": args.n_beams}
            r = run_config(cfg)
            rows.append(r)
            print(f"{r['scheduler']} workers={w} scans={n}: {r['scans_per_s']:.2f} scans/s, "
                  f"{r['peak_mb']:.0f} MB", file=sys.stderr)
    print(table(rows))
    lin = linearity(rows, wmax)
    if lin:
        verdict = "linear" if lin["linear"] else "NOT linear"
        print(f"\nlinearity ({wmax} workers): ms/scan at {lin['largest']:,} scans / at "
              f"{lin['smallest']:,} = {lin['ratio']:.2f} (<= {LINEAR_RATIO}: {verdict})")
    speed = {w: r["scans_per_s"] for r in rows if r["n_scans"] == args.workers_at
             for w in [r["workers"]]}
    if len(speed) > 1:
        print(f"speed-up at {args.workers_at:,} scans: " + ", ".join(
            f"{w} workers {s / speed[min(speed)]:.2f}x" for w, s in sorted(speed.items())))
    if args.json:
        from potmap.api import write_json

        write_json(args.json, {"rows": rows, "linearity": lin, "cpus": os.cpu_count(),
                               "load_avg_end": os.getloadavg(), "args": {
                                   k: (str(v) if isinstance(v, Path) else v)
                                   for k, v in vars(args).items() if k != "_child"}})
    return 0


if __name__ == "__main__":
    sys.exit(main())
