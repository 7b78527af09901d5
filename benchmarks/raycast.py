"""Ray-casting throughput: potmap's grid caster against brute force and irsim-x.

Casts the beams of a LIDAR driven along a ``town1`` route (360 beams over 360 deg, 50 m) against
the world's visible static segments, on one CPU core, and prints beams per second for

* ``potmap`` — :class:`potmap.sim.RayCaster` (uniform grid + numba DDA, serial), all beams in
  one call, and one call per scan as a simulator would use it;
* ``potmap-brute-numba`` / ``potmap-brute-numpy`` — every beam against every segment, on a
  subset of the beams (they are the references: results must agree to 1e-9 m);
* ``irsim-x`` — if installed: its C++ ``SimWorld.raycast_at`` (spatial hash grid, float32,
  AVX2 where the CPU has it), one call per scan, with the same polygons as obstacles.

Usage::

    python benchmarks/raycast.py                      # defaults
    python benchmarks/raycast.py --scans 1000 --json out.json

``--json`` writes ``{"casters": {name: {"beams_per_second": ...}}, "n_segments": ..., ...}``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MPLBACKEND", "Agg")  # irsim imports matplotlib

import numpy as np  # noqa: E402


def _best(fn, repeats: int) -> float:
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--world", default="town1")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scans", type=int, default=500, help="scans (route poses)")
    ap.add_argument("--beams", type=int, default=360)
    ap.add_argument("--max-range", type=float, default=50.0)
    ap.add_argument("--subset", type=int, default=4000, help="beams for the brute-force checks")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--cell-size", type=float, default=None,
                    help="grid cell of the potmap caster (default: automatic)")
    ap.add_argument("--json", default=None, help="write the figures to this JSON file")
    ap.add_argument("--tiny", action="store_true",
                    help="10 scans of 90 beams, one repeat: runs in seconds (CI)")
    args = ap.parse_args(argv)
    if args.tiny:
        args.scans, args.beams, args.subset, args.repeats = 10, 90, 200, 1

    import numba

    from potmap.sim import Lidar, RayCaster, _compiled, brute_force_cast, make_route, make_world

    numba.set_num_threads(1)
    world = make_world(args.world, args.seed)
    lidar = Lidar(n_beams=args.beams, max_range=args.max_range)
    seg = world.static_segments(lidar.height)
    route = make_route(world, args.scans, random_state=args.seed + 1)
    ang = lidar.angles
    poses = route.poses
    origins = np.repeat(poses[:, :2], ang.size, axis=0)
    world_angles = (poses[:, 2:3] + ang[None, :]).reshape(-1)
    n = world_angles.size
    R = args.max_range

    t0 = time.perf_counter()
    rc = world.caster(lidar.height) if args.cell_size is None else RayCaster(
        seg, cell_size=args.cell_size)
    build_s = time.perf_counter() - t0
    rc.cast(origins[:8], world_angles[:8], R)  # JIT warm-up (cached on disk after the first run)
    res: dict[str, dict] = {}

    ranges = rc.cast(origins, world_angles, R)
    dt = _best(lambda: rc.cast(origins, world_angles, R), args.repeats)
    res["potmap"] = {"beams_per_second": n / dt, "beams": n, "seconds": dt, "mode": "batch",
                     "cell_size": rc.cell_size}

    def per_scan():
        for x, y, th in poses:
            rc.cast((x, y), th + ang, R)

    dt = _best(per_scan, args.repeats)
    res["potmap-per-scan"] = {"beams_per_second": n / dt, "beams": n, "seconds": dt,
                              "mode": "one call per scan"}

    rng = np.random.default_rng(0)
    sub = np.sort(rng.choice(n, size=min(args.subset, n), replace=False))
    ox, oy = origins[sub, 0].copy(), origins[sub, 1].copy()
    dx, dy = np.cos(world_angles[sub]), np.sin(world_angles[sub])
    out = np.empty(sub.size)
    _compiled.cast_brute(ox[:4], oy[:4], dx[:4], dy[:4], R, seg, out[:4])
    dt = _best(lambda: _compiled.cast_brute(ox, oy, dx, dy, R, seg, out), max(1, args.repeats // 2))
    res["potmap-brute-numba"] = {"beams_per_second": sub.size / dt, "beams": int(sub.size),
                                 "seconds": dt, "max_abs_diff_vs_potmap":
                                 float(np.abs(out - ranges[sub]).max())}
    small = sub[: max(1, sub.size // 4)]
    t = time.perf_counter()
    ref = brute_force_cast(seg, origins[small], world_angles[small], R)
    dt = time.perf_counter() - t
    diff = float(np.abs(ref - ranges[small]).max())
    res["potmap-brute-numpy"] = {"beams_per_second": small.size / dt, "beams": int(small.size),
                                 "seconds": dt, "max_abs_diff_vs_potmap": diff}
    ok = diff <= 1e-9 and res["potmap-brute-numba"]["max_abs_diff_vs_potmap"] <= 1e-9

    irsim_note = None
    try:
        from importlib.metadata import version

        import cpp._core as irsim_core  # irsim-x's compiled core (import name "cpp")

        vis = world.visible(lidar.height)
        sw = irsim_core.SimWorld()
        t = time.perf_counter()
        for poly, v in zip(world.polygons, vis, strict=True):
            if v:
                sw.add_obstacle({"type": "polygon", "vertices": poly.tolist()})
        ir_build = time.perf_counter() - t
        ang32 = ang.astype(np.float32)

        def irsim_scans():
            return [sw.raycast_at(float(x), float(y), float(th), ang32, float(R))
                    for x, y, th in poses]

        got = np.concatenate(irsim_scans()).astype(np.float64)
        dt = _best(irsim_scans, args.repeats)
        d = np.abs(got - ranges)
        res["irsim-x"] = {
            "beams_per_second": n / dt, "beams": n, "seconds": dt, "mode": "one call per scan",
            "version": version("irsim-x"), "build_seconds": ir_build,
            "n_obstacles": int(sw.num_obstacles()),
            "median_abs_diff_vs_potmap": float(np.median(d)),
            "fraction_within_1mm_of_potmap": float((d <= 1e-3).mean()),
            "max_abs_diff_vs_potmap": float(d.max()),
            "note": "float32 geometry, so it agrees with potmap only to ~1e-5 m (and differs "
                    "on a few grazing beams)"}
    except ImportError as exc:
        irsim_note = f"irsim-x not importable: {exc}"

    figs = {
        "world": args.world, "seed": args.seed, "n_segments": int(seg.shape[0]),
        "n_scans": int(poses.shape[0]), "n_beams_per_scan": int(ang.size),
        "max_range": R, "hit_fraction": float((ranges < R).mean()),
        "grid_build_seconds": build_s, "equal_to_brute_force_1e-9": bool(ok),
        "casters": res, "python": sys.version.split()[0], "numpy": np.__version__,
        "numba": numba.__version__, "machine": platform.processor() or platform.machine(),
        "threads": 1,
    }
    if irsim_note:
        figs["irsim_note"] = irsim_note

    print(f"world {args.world} seed {args.seed}: {seg.shape[0]} segments, {poses.shape[0]} "
          f"scans x {ang.size} beams = {n} beams, max range {R:g} m, "
          f"{100 * figs['hit_fraction']:.1f}% hits")
    print(f"{'caster':<22}{'beams/s':>14}{'beams':>10}{'seconds':>10}  notes")
    for name, r in res.items():
        note = r.get("mode", "")
        if "fraction_within_1mm_of_potmap" in r:
            note += (f"; float32: {100 * r['fraction_within_1mm_of_potmap']:.4f}% within 1 mm "
                     f"of potmap, max |diff| {r['max_abs_diff_vs_potmap']:.2g} m")
        elif "max_abs_diff_vs_potmap" in r:
            note = (note + f" max|diff| {r['max_abs_diff_vs_potmap']:.2e} m").strip()
        print(f"{name:<22}{r['beams_per_second']:>14,.0f}{r['beams']:>10}{r['seconds']:>10.4f}"
              f"  {note}")
    if "irsim-x" in res:
        sp = res["potmap-per-scan"]["beams_per_second"] / res["irsim-x"]["beams_per_second"]
        print(f"potmap per-scan / irsim-x: {sp:.2f}x; batch / irsim-x: "
              f"{res['potmap']['beams_per_second'] / res['irsim-x']['beams_per_second']:.2f}x")
    elif irsim_note:
        print(irsim_note)
    print(f"equal to brute force within 1e-9 m: {ok}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(figs, fh, indent=2)
    return figs


if __name__ == "__main__":
    main()
