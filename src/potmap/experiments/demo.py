"""The main job, ``potmap demo``: map a town from atoms of another town, and compare.

1. simulate ``town1`` (source) and ``town2`` (target);
2. fit the source map only where the atoms need it and build the dictionary of atoms;
3. hold out 20% of the beams of every target scan (protocol ``beams``);
4. transfer the atoms into every target training scan (POT); RePOT: the transport as the
   prior of a BHM updated online on the training beams, scan by scan; RePOT + fill: the
   batch refinement of the POT map with plain kernels in its gaps;
5. fit BHM and ABHM on the same target training beams for comparison;
6. score all on the held-out beams; write ``report.md``, figures, ``metrics.json``, the kernel
   map and the dictionary.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..io.atomic import atomic_write

__all__ = ["DemoResult", "DemoConfig", "run_demo"]

#: RePOT + fill's lattice spacing (m): the town1 source kernels' hinge spacing
FILL_SPACING = 1.0

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DemoConfig:
    """Sizes of the demo run."""

    source_scans: int = 60
    target_scans: int = 80
    n_beams: int = 360
    source_model: str = "abhm"
    abhm_target: bool = True
    #: largest raster of a map figure (cells); each figure predicts on every cell
    figure_cells: int = 1_500_000

    @classmethod
    def quick(cls) -> DemoConfig:
        return cls(source_scans=30, target_scans=20, n_beams=360, source_model="bhm",
                   abhm_target=False, figure_cells=250_000)


@dataclass
class DemoResult:
    """Files written by :func:`run_demo` and the headline metrics."""

    out_dir: str
    report: str
    metrics_json: str
    kernel_map: str
    atoms: str
    figures: dict
    metrics: dict

    def as_dict(self) -> dict:
        return asdict(self)


def _fig(path: Path, fig) -> str:
    from ..plotting import _savefig

    _savefig(fig, path)
    return str(path)


def run_demo(out: str | Path = "potmap-demo", *, quick: bool = False, seed: int = 0,
             config: DemoConfig | None = None, stage: Callable[[str], None] | None = None,
             progress: Callable[[str, int, int], None] | None = None) -> DemoResult:
    """Run the demo and write everything to ``out`` (the one-call ``potmap demo``).

    Parameters
    ----------
    out : output folder
    quick : a smaller run for a first look (fewer scans, a BHM source, no ABHM target)
    seed : seeds the towns, the split and every model
    stage : ``stage(name)`` at the start of each stage (the CLI logs it)
    progress : ``progress(stage, done, total)`` within long stages (the CLI draws bars)
    """
    from ..data.splits import make_holdout
    from ..evaluation.metrics import compute_metrics
    from ..evaluation.runner import evaluate
    from ..models.pipeline import map_scans
    from ..plotting import plot_map
    from ..sim import Lidar, plot_world, simulate
    from ..transport import OnlineRePOT, ParameterTransport, RePOT, build_atoms
    from .common import write_json

    cfg = config or (DemoConfig.quick() if quick else DemoConfig())
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    say = stage or (lambda s: None)
    timings: dict[str, float] = {}
    t_all = time.perf_counter()

    def bar(name):
        return (lambda d, t: progress(name, d, t)) if progress else None

    say("simulate town1 (source) and town2 (target)")
    t0 = time.perf_counter()
    lidar = Lidar(n_beams=cfg.n_beams, max_range=50.0)
    source = simulate("town1", n_scans=cfg.source_scans, seed=seed, lidar=lidar)
    target = simulate("town2", n_scans=cfg.target_scans, seed=seed + 1, lidar=lidar)
    timings["simulate_s"] = time.perf_counter() - t0

    say(f"fit the source map ({cfg.source_model}) where atoms need it; build the dictionary")
    t0 = time.perf_counter()
    atoms = build_atoms([source], source_model=cfg.source_model, random_state=seed)
    timings["atoms_s"] = time.perf_counter() - t0
    atoms_path = atoms.save(out / "atoms.npz")

    hold = make_holdout(target, "beams", seed)
    test = hold.test_points(target)
    train_scans, _ = hold.train_scans(target)
    train_pts = hold.train_points(target)

    say("POT: transfer the atoms into every target scan")
    t0 = time.perf_counter()
    pt = map_scans(ParameterTransport(atoms, random_state=seed), train_scans,
                   progress=bar("POT"))
    km_pot = pt.kernel_map_
    timings["pot_s"] = time.perf_counter() - t0
    adapt = float(np.median(pt.adapt_ms_per_scan_))

    say("RePOT: the transport as the prior of a BHM updated scan by scan (online)")
    t0 = time.perf_counter()
    repot = OnlineRePOT(atoms, random_state=seed).fit(train_scans)
    km_repot = repot.to_kernel_map()
    timings["repot_s"] = time.perf_counter() - t0
    map_path = km_repot.save(out / "kernel_map.npz")
    say("RePOT + fill: plain BHM kernels where the transport left gaps (beyond 20 m)")
    t0 = time.perf_counter()
    # the batch EM needs 18 iterations here (its default cap of 10 warned, issue 14)
    km_fill = RePOT(km_pot, fill_spacing=FILL_SPACING, n_iter=20).fit(train_pts).kernel_map_
    timings["repot_fill_s"] = time.perf_counter() - t0
    km_fill.save(out / "kernel_map_fill.npz")

    results = {}
    for name, km, secs in (("POT", km_pot, timings["pot_s"]),
                           ("RePOT", km_repot, timings["repot_s"]),   # its own transport
                           ("RePOT + fill", km_fill,
                            timings["pot_s"] + timings["repot_fill_s"])):
        m = compute_metrics(test.y, km.predict_proba(test.X)[:, 1])
        results[name] = {**_scores(m), "n_kernels": len(km),
                         "train_s": secs, "ms_per_scan": secs * 1e3 / len(train_scans)}
    results["POT"]["adapt_ms_per_scan_median"] = adapt

    say("BHM on the target training beams")
    r = evaluate(target, "bhm", protocol="beams", seed=seed, progress=bar("BHM"),
                 measure_query=False)
    results["BHM"] = {**_scores(r.metrics), "train_s": r.fit_s,
                      "ms_per_scan": r.fit_ms_per_scan}
    bhm = r.estimator  # the figure shows the model that was scored
    # the floor every map must beat: a 5-nearest-neighbour vote of the training points
    from ..models.knn import KNNVote

    t0 = time.perf_counter()
    m = compute_metrics(test.y, KNNVote().fit(train_pts.X, train_pts.y).predict_proba(test.X)[:, 1])
    results["kNN floor"] = {**_scores(m), "train_s": time.perf_counter() - t0,
                            "ms_per_scan": (time.perf_counter() - t0) * 1e3 / len(train_scans)}
    abhm = None
    if cfg.abhm_target:
        say("ABHM on the target training beams")
        ra = evaluate(target, "abhm", protocol="beams", seed=seed, measure_query=False)
        abhm, secs = ra.estimator, ra.fit_s
        results["ABHM"] = {**_scores(ra.metrics), "train_s": secs,
                           "ms_per_scan": secs * 1e3 / len(train_scans),
                           "n_kernels": int(abhm.n_kernels_)}

    say("figures")
    bounds = _bounds(target)
    from .._validation import check_int
    from ..data.raster import default_resolution

    res = default_resolution(bounds, max_cells=check_int("figure_cells", cfg.figure_cells,
                                                         minimum=1000))
    todo = {
        "town": lambda: plot_world(target, out / "town2_world.png"),
        "kernels": lambda: plot_map(km_pot, out / "pot_kernels.png", area=bounds,
                                    resolution=res, kernels=True,
                                    title="POT: transported kernels over town2"),
        "pot": lambda: plot_map(km_pot, out / "pot_map.png", area=bounds, resolution=res,
                                title="POT occupancy (no training on town2)"),
        "repot": lambda: plot_map(
            km_repot, out / "repot_map.png", area=bounds, resolution=res,
            title="RePOT occupancy and uncertainty (its bias paints unobserved space free)"),
        "repot_fill": lambda: plot_map(
            km_fill, out / "repot_fill_map.png", area=bounds, resolution=res,
            title=f"RePOT + fill ({FILL_SPACING:g} m): occupancy and uncertainty"),
        "bhm": lambda: plot_map(bhm, out / "bhm_map.png", area=bounds, resolution=res,
                                title="BHM trained on town2"),
    }
    if abhm is not None:
        todo["abhm"] = lambda: plot_map(abhm, out / "abhm_map.png", area=bounds,
                                        resolution=res, title="ABHM trained on town2")
    todo["coupling"] = lambda: _coupling_figure(atoms, train_scans, pt, out / "coupling.png")
    figs = {}
    step = bar("figures")
    for i, (name, draw) in enumerate(todo.items()):
        figs[name] = str(draw())
        if step is not None:
            step(i + 1, len(todo))
    timings["total_s"] = time.perf_counter() - t_all

    metrics = {"config": asdict(cfg), "seed": seed, "protocol": "beams",
               "n_test": len(test), "n_train": len(train_pts), "n_atoms": len(atoms),
               "models": results, "timings": timings}
    mpath = write_json(out / "metrics.json", metrics)
    report = _report(out, cfg, results, timings, figs, len(test), len(atoms))
    return DemoResult(str(out), str(report), str(mpath), str(map_path), str(atoms_path), figs,
                      {k: {kk: v[kk] for kk in ("auc", "nll", "acc")} for k, v in results.items()})


def _scores(m) -> dict:
    """The metrics every result carries (see ``docs/protocols.md``)."""
    return {"auc": m.auc, "nll": m.nll, "acc": m.acc, "acc_balanced": m.acc_balanced,
            "nll_balanced": m.nll_balanced, "n_test_occupied": m.n_occupied,
            "n_test_free": m.n_free}


def _bounds(scans):
    P = np.vstack([s.hits() for s in scans] + [scans.poses[:, :2]])
    lo, hi = P.min(0) - 2, P.max(0) + 2
    return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


def _coupling_figure(atoms, scans, pt, path: Path) -> str:
    """The entropic coupling between the chosen atom and one target sector (world frame)."""
    from ..plotting import new_figure
    from ..transport import SinkhornTransport, scan_sectors

    choice = next((c for c in getattr(pt, "choices_", []) if c.used == "hits"), None)
    fig = new_figure(figsize=(7, 6.5))
    ax = fig.subplots()
    if choice is None:
        ax.set_title("no sector was transported")
    else:
        sec = scan_sectors(scans[choice.scan] if choice.scan < len(scans) else scans[0])
        hits, _ = sec.sector(choice.sector)
        atom = atoms[choice.atom]
        c, s = np.cos(choice.rotation), np.sin(choice.rotation)
        R = np.array([[c, -s], [s, c]])
        src = atom.hits @ R.T * atom.scale_m
        tgt = hits - hits.mean(0)
        rng = np.random.default_rng(0)
        src = src[rng.choice(len(src), min(300, len(src)), replace=False)]
        tgt = tgt[rng.choice(len(tgt), min(300, len(tgt)), replace=False)]
        ot = SinkhornTransport(reg_e=5e-3).fit(src / atom.scale_m, tgt / atom.scale_m)
        P = ot.coupling_
        mapped = (P / P.sum(1, keepdims=True)) @ tgt
        for a, b in zip(src[::3], mapped[::3], strict=False):
            ax.plot([a[0], b[0]], [a[1], b[1]], color="0.6", lw=0.5)
        ax.plot(src[:, 0], src[:, 1], ".", ms=3, label=f"atom {choice.atom} hits (rotated)")
        ax.plot(tgt[:, 0], tgt[:, 1], ".", ms=3, label=f"target scan {choice.scan}, sector "
                f"{choice.sector}")
        ax.set_title(f"Sinkhorn coupling, one sector (marginal error "
                     f"{ot.log_['marginal_error']:.1e})")
        ax.legend(loc="upper right", fontsize=8)
    ax.set_xlabel("x [m] (sector frame)")
    ax.set_ylabel("y [m] (sector frame)")
    ax.set_aspect("equal")
    return _fig(path, fig)


def _report(out: Path, cfg, results, timings, figs, n_test, n_atoms) -> Path:
    lines = ["# potmap demo: town2 mapped from atoms of town1", "",
             f"{cfg.source_scans} simulated town1 scans give {n_atoms} atoms "
             f"(source model {cfg.source_model}); {cfg.target_scans} town2 scans of "
             f"{cfg.n_beams} beams are the target. 20% of the beams of every target scan are "
             f"held out ({n_test} test points); every model is scored on them. The kNN floor "
             "is no map, a vote of the 5 nearest training points: every map must beat it.", "",
             "| model | AUC | NLL | ACC | balanced NLL | training on town2 (s) | ms per scan | "
             "kernels |",
             "|---|---|---|---|---|---|---|---|"]
    for k, v in results.items():
        lines.append(f"| {k} | {v['auc']:.4f} | {v['nll']:.4f} | {v['acc']:.4f} | "
                     f"{v['nll_balanced']:.4f} | "
                     f"{v['train_s']:.1f} | {v['ms_per_scan']:.1f} | {v.get('n_kernels', '')} |")
    floor = results.get("kNN floor")
    if floor is not None:
        below = [k for k, v in results.items() if k != "kNN floor"
                 and not (v["auc"] >= floor["auc"] and v["nll"] <= floor["nll"])]
        lines += ["", "Below the kNN floor (AUC lower or NLL higher): "
                  + (", ".join(below) if below else "none") + "."]
    pot = results["POT"]
    lines += ["", f"POT adaptation per scan (ranking + transport + aggregation): median "
              f"{pot['adapt_ms_per_scan_median']:.0f} ms. POT trains nothing on town2; RePOT "
              "updates a BHM whose prior is the transport, scan by scan (it transports its "
              "keyframes itself, in its own time).", "",
              "Stage times (s): " + ", ".join(f"{k} {v:.1f}" for k, v in timings.items()), ""]
    for name, f in figs.items():
        lines += [f"## {name}", "", f"![{name}]({Path(f).name})", ""]
    text = "\n".join(lines)
    return atomic_write(out / "report.md", lambda t: t.write_text(text))
