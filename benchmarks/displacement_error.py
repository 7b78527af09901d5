"""How far the transport moves hinges from where a known rigid motion puts them, per coupling eps.

Runs with no arguments on the dev logs (freiburg-079, csail, freiburg-campus): each log's
default atom dictionary (``potmap atoms build LOG``: 6 atoms, ABHM sources, seed 0; cached in
``--atom-cache``) gives the source patches. Each atom's hits and free points (in its own
frame, metres) are moved by ``--motions`` (8) known rigid motions: a rotation of 5-10 deg
(either sign) about the hit centroid, then a translation of 0.3-0.5 m in a random direction,
plus 0.02 m of Gaussian noise per point (a sensor's); that is the target. The atom's hinges are
moved onto it as a transfer moves them (``ParameterTransport.move_hinges``: the hit and
free-point couplings, debiased, and the out-of-sample map), and each kept hinge (within
``anchor_radius`` of a transported sample) is compared with where the motion puts it. Per
(atom, motion) pair: the RMS of that displacement error; the table gives its median and 90 %
quantile over the pairs of a log, the hit coupling's eps in m^2 (for the relative eps of
earlier releases: what it amounts to on each problem, 2e-3 of its largest squared distance),
the same RMS over the wall hinges only (within 0.25 m of a
source hit: the occupied structure), the share of hinges kept, the share of pairs whose
couplings all converged and the time per pair (its hit and free-point couplings).

Variants: the coupling eps of earlier releases (``hq_eps`` 2e-3 of each problem's largest cost,
``eps_units="max-cost"``) and absolute eps ``(c x median kernel lengthscale)^2`` m^2 for
``c`` in ``--factors`` (the default ``hq_eps="auto"`` is ``c = AUTO_EPS_FACTOR``).

It prints a table and, with ``--json PATH``, writes every figure; ``python benchmarks/report.py``
renders the JSON into ``docs/transport.md``. ``--tiny``: a small simulated building, BHM
sources (seconds; the figures mean nothing).

    python benchmarks/displacement_error.py [--logs csail ...] [--motions 4]
        [--factors 0.5 1 2 4] [--json docs/figures/displacement_error.json] [--tiny]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
import warnings

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # no spinning OpenMP threads on shared cores

from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

from _logs import DEV, add_tiny, iter_logs, write_json  # noqa: E402
from potmap.errors import ConvergenceWarning  # noqa: E402
from potmap.transport import (  # noqa: E402
    AtomDictionary,
    CouplingConfig,
    ParameterTransport,
    build_atoms,
)
from potmap.transport.atoms import rotation_matrix  # noqa: E402
from potmap.transport.config import AUTO_EPS_FACTOR, LEGACY_HQ_EPS, auto_eps  # noqa: E402

#: label of the eps of earlier releases
BEFORE = f"{LEGACY_HQ_EPS:g} of max cost (before)"
NOISE_M = 0.02
#: wall hinges: within this of a source hit (m)
WALL_M = 0.25


def motions(n: int, rng: np.random.Generator) -> list[tuple[float, np.ndarray]]:
    """``n`` rigid motions: (rotation in rad, 5-10 deg either sign; translation, 0.3-0.5 m)."""
    out = []
    for _ in range(n):
        theta = np.deg2rad(rng.uniform(5.0, 10.0)) * rng.choice([-1.0, 1.0])
        phi, r = rng.uniform(0, 2 * np.pi), rng.uniform(0.3, 0.5)
        out.append((float(theta), r * np.array([np.cos(phi), np.sin(phi)])))
    return out


def moved(P: np.ndarray, R: np.ndarray, t: np.ndarray, rng) -> np.ndarray:
    """Points ``P`` (metres) rotated by ``R``, translated by ``t``, with sensor noise."""
    Q = P @ R.T + t
    return Q + rng.normal(scale=NOISE_M, size=Q.shape)


def variants(atoms: AtomDictionary, factors: list[float]) -> dict[str, CouplingConfig]:
    out = {BEFORE: CouplingConfig(hq_eps=LEGACY_HQ_EPS, eps_units="max-cost")}
    ls = atoms.median_lengthscale
    for c in factors:
        tag = " (auto)" if c == AUTO_EPS_FACTOR else ""
        out[f"c = {c:g}{tag}"] = CouplingConfig(hq_eps=auto_eps(ls, c))
    return out


def pair_errors(pt: ParameterTransport, atoms: AtomDictionary, moves, rng) -> dict:
    """Displacement error RMS (m) per (atom, motion), kept fraction, convergence, time."""
    rms, wall, kept, conv, secs, eps = [], [], [], [], [], []
    relative = pt.coupling.eps_units == "max-cost"
    for a, atom in enumerate(atoms):
        if atom.n_kernels == 0:
            continue
        ls = atom.scale_m
        near = np.zeros(atom.n_kernels, dtype=bool)
        if atom.hits.shape[0]:  # wall hinges: within WALL_M of a source hit
            near = cKDTree(atom.hits * ls).query(atom.hinges * ls)[0] <= WALL_M
        for theta, t in moves:
            R = rotation_matrix(theta)
            truth = atom.hinges * ls @ R.T + t
            hits, free = moved(atom.hits * ls, R, t, rng), moved(atom.free * ls, R, t, rng)
            if relative and hits.shape[0]:  # the eps in m^2 the relative one amounts to
                d2 = ((atom.hits[:, None, :] * ls - hits[None, :, :]) ** 2).sum(-1).max()
                eps.append(float(pt.coupling.hq_eps * d2))
            with warnings.catch_warnings(record=True) as w:
                warnings.simplefilter("always", ConvergenceWarning)
                t0 = time.perf_counter()
                H, keep = pt.move_hinges(a, hits, free)
                secs.append(time.perf_counter() - t0)
            conv.append(not any(issubclass(x.category, ConvergenceWarning) for x in w))
            kept.append(float(keep.mean()))
            e2 = ((H - truth) ** 2).sum(1)
            if keep.any():
                rms.append(float(np.sqrt(e2[keep].mean())))
            if (keep & near).any():
                wall.append(float(np.sqrt(e2[keep & near].mean())))
    rms_a = np.array(rms)
    return {"n_pairs": len(rms), "rms_median_m": float(np.median(rms_a)),
            "rms_q90_m": float(np.quantile(rms_a, 0.9)), "rms_m": rms,
            "wall_rms_median_m": float(np.median(wall)) if wall else None,
            "wall_rms_q90_m": float(np.quantile(wall, 0.9)) if wall else None,
            "hit_eps_m2": _spread(eps) if relative else _spread([pt.coupling_eps_[0]]),
            "kept_fraction": float(np.mean(kept)), "converged_fraction": float(np.mean(conv)),
            "s_per_pair_median": float(np.median(secs))}


def _spread(x) -> dict:
    """median, 10 % and 90 % quantiles."""
    q10, q50, q90 = np.quantile(np.asarray(x, dtype=float), [0.1, 0.5, 0.9])
    return {"median": float(q50), "q10": float(q10), "q90": float(q90)}


def atoms_for(name: str, seq, cache: Path, tiny: bool) -> AtomDictionary:
    """The log's default dictionary (``potmap atoms build``), cached; tiny: BHM, 3 atoms."""
    if tiny:
        return build_atoms([seq], n_atoms=3, source_model="bhm", hinge_spacing=0.5,
                           random_state=0)
    path = cache / f"atoms-{name}-abhm.npz"
    if path.exists():
        return AtomDictionary.load(path)
    atoms = build_atoms([seq], n_atoms=6, source_model="abhm", random_state=0)
    cache.mkdir(parents=True, exist_ok=True)
    atoms.save(path)
    return atoms


def run(name: str, seq, args, log) -> dict:
    atoms = atoms_for(name, seq, args.atom_cache, args.tiny)
    ls = atoms.median_lengthscale
    out = {"n_atoms": len(atoms), "n_kernels": atoms.n_kernels, "median_lengthscale_m": ls,
           "source_model": atoms.params.get("source_model"), "variants": {}}
    for label, cfg in variants(atoms, args.factors).items():
        rng = np.random.default_rng(args.seed)
        moves = motions(args.motions, rng)
        pt = ParameterTransport(atoms, coupling=cfg).prepare()
        r = pair_errors(pt, atoms, moves, rng)
        r["hq_eps"] = cfg.hq_eps
        r["eps_units"] = cfg.eps_units
        out["variants"][label] = r
        e = r["hit_eps_m2"]
        log(f"{name:16s} {label:28s} eps {e['median']:.4f} m^2 ({e['q10']:.4f}-{e['q90']:.4f})"
            f"  RMS median {r['rms_median_m']:.3f} m  q90 "
            f"{r['rms_q90_m']:.3f} m  walls {r['wall_rms_median_m']:.3f} m  kept {r['kept_fraction']:.2f}  converged "
            f"{r['converged_fraction']:.2f}  {r['s_per_pair_median']:.2f} s/pair")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--logs", nargs="+", default=DEV)
    ap.add_argument("--motions", type=int, default=8, help="rigid motions per atom")
    ap.add_argument("--factors", nargs="+", type=float, default=[0.5, 1.0, 2.0, 4.0],
                    help="c of the absolute eps (c x median lengthscale)^2")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--atom-cache", type=Path, default=Path("results/atoms"))
    ap.add_argument("--json", type=Path, default=None)
    add_tiny(ap)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)

    def log(msg):
        print(msg, file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    doc = {"benchmark": "displacement_error", "machine": f"{platform.node()} {platform.machine()}",
           "command": "python benchmarks/displacement_error.py "
           + " ".join(argv if argv is not None else sys.argv[1:]),
           "motions_per_atom": args.motions, "noise_m": NOISE_M, "seed": args.seed,
           "auto_eps_factor": AUTO_EPS_FACTOR, "logs": {}}
    if args.tiny:
        from potmap.sim import simulate

        args.motions, args.factors = 1, [AUTO_EPS_FACTOR]
        doc["motions_per_atom"] = 1
        logs = [("simulated indoor", simulate("indoor", n_scans=6, n_beams=180, seed=0))]
    else:
        logs = iter_logs(args.logs)
    for name, seq in logs:
        doc["logs"][name] = run(name, seq, args, log)
    doc["total_s"] = time.perf_counter() - t0
    print(f"\n{'log':16s} {'eps':28s} {'RMS median':>10s} {'RMS q90':>8s} {'walls':>6s} "
          f"{'walls q90':>9s} {'kept':>5s} {'conv':>5s} {'s/pair':>7s}")
    for name, d in doc["logs"].items():
        for label, r in d["variants"].items():
            print(f"{name:16s} {label:28s} {r['rms_median_m']:10.3f} {r['rms_q90_m']:8.3f} "
                  f"{r['wall_rms_median_m']:6.3f} {r['wall_rms_q90_m']:9.3f} "
                  f"{r['kept_fraction']:5.2f} {r['converged_fraction']:5.2f} "
                  f"{r['s_per_pair_median']:7.2f}")
    if args.json is not None:
        write_json(args.json, doc)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
