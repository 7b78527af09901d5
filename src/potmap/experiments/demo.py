"""The main job, ``potmap demo``: map a town from atoms of another town, and compare.

1. simulate ``town1`` (source) and ``town2`` (target);
2. fit the source map only where the atoms need it and build the dictionary of atoms;
3. hold out 20% of the beams of every target scan (protocol ``beams``);
4. transfer the atoms into every target training scan (POT); RePOT: the transport as the
   prior of a BHM updated online on the training beams, scan by scan; RePOT + fill: the
   batch refinement of the POT map with plain kernels in its gaps;
5. fit BHM, the kNN floor and ABHM on the same target training beams for comparison;
6. score all on the held-out beams; write ``report.md``, figures, ``metrics.json``, the kernel
   map and the dictionary.

Steps 3 to 6 are :func:`potmap.evaluation.runner.evaluate`, once per model (protocol
``beams``, the demo's seed): every model sees the same training points and is scored on the
same test points, exactly as ``potmap evaluate`` would score it.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..evaluation.metrics import ECE_BINS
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
    from ..plotting import write_figure

    write_figure(fig, path)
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
    from ..evaluation.runner import evaluate
    from ..plotting import plot_map
    from ..sim import Lidar, plot_world, simulate
    from ..transport import build_atoms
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

    # every model is scored by evaluate: the same split (protocol "beams", this seed), the
    # same training points and test points for all of them
    def scored(name: str, model: str, **kw):
        r = evaluate(target, model, protocol="beams", seed=seed, measure_query=False, **kw)
        secs = r.fit_s + (r.setup_s or 0.0)  # all of the work on town2 its map needed
        results[name] = {**_scores(r.metrics), "train_s": secs,
                         "ms_per_scan": secs * 1e3 / max(r.n_train_scans, 1)}
        if r.n_kernels is not None:
            results[name]["n_kernels"] = int(r.n_kernels)
        return r

    results: dict[str, dict] = {}
    say("POT: transfer the atoms into every target scan")
    r_pot = scored("POT", "pot", atoms=atoms, progress=bar("POT"))
    km_pot = r_pot.estimator
    timings["pot_s"] = r_pot.fit_s
    results["POT"]["adapt_ms_per_scan_median"] = float(r_pot.adapt_ms_per_scan)

    say("RePOT: the transport as the prior of a BHM updated scan by scan (online)")
    r_repot = scored("RePOT", "repot", atoms=atoms, progress=bar("RePOT"))
    km_repot = r_repot.estimator.to_kernel_map()
    timings["repot_s"] = results["RePOT"]["train_s"]
    map_path = km_repot.save(out / "kernel_map.npz")
    say("RePOT + fill: plain BHM kernels where the transport left gaps (beyond 20 m)")
    # the batch refinement of the POT map (repot-batch transports the training scans again,
    # as POT did, then refines); its EM needs 18 iterations here (the default cap of 10 warned)
    r_fill = scored("RePOT + fill", "repot-batch", atoms=atoms, params={
        "repot_params": {"fill_spacing": FILL_SPACING, "n_iter": 20}})
    km_fill = r_fill.estimator
    timings["repot_fill_s"] = float(r_fill.refine_s or 0.0)
    km_fill.save(out / "kernel_map_fill.npz")

    say("BHM on the target training beams")
    r = scored("BHM", "bhm", progress=bar("BHM"))
    bhm = r.estimator  # the figure shows the model that was scored
    # the floor every map must beat: a 5-nearest-neighbour vote of the training points
    scored("kNN floor", "knn")
    abhm = None
    if cfg.abhm_target:
        say("ABHM on the target training beams")
        abhm = scored("ABHM", "abhm").estimator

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
    todo["coupling"] = lambda: _coupling_figure(atoms, target, seed, out / "coupling.png")
    figs = {}
    step = bar("figures")
    for i, (name, draw) in enumerate(todo.items()):
        figs[name] = str(draw())
        if step is not None:
            step(i + 1, len(todo))
    timings["total_s"] = time.perf_counter() - t_all

    metrics = {"config": asdict(cfg), "seed": seed, "protocol": "beams",
               "n_test": r.n_test, "n_train": r.n_train, "n_atoms": len(atoms),
               "models": results, "timings": timings}
    mpath = write_json(out / "metrics.json", metrics)
    report = _report(out, cfg, results, timings, figs, r.n_test, len(atoms))
    return DemoResult(str(out), str(report), str(mpath), str(map_path), str(atoms_path), figs,
                      {k: {kk: v[kk] for kk in ("auc", "nll", "acc")} for k, v in results.items()})


def _scores(m) -> dict:
    """The metrics every result carries (see ``docs/protocols.md``)."""
    d = {"auc": m.auc, "nll": m.nll, "acc": m.acc, "acc_balanced": m.acc_balanced,
         "nll_balanced": m.nll_balanced, "n_test_occupied": m.n_occupied,
         "n_test_free": m.n_free}
    if getattr(m, "ece", None) is not None:  # expected calibration error, where computed
        d["ece"] = float(m.ece)
    return d


def _bounds(scans):
    P = np.vstack([s.hits() for s in scans] + [scans.poses[:, :2]])
    lo, hi = P.min(0) - 2, P.max(0) + 2
    return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


def _coupling_figure(atoms, target, seed: int, path: Path) -> str:
    """The entropic coupling between the chosen atom and one target sector (world frame): the
    first sector with hits that POT transported in the first training scan (protocol
    ``beams``, ``seed``)."""
    from ..data.splits import make_holdout
    from ..plotting import new_figure
    from ..transport import ParameterTransport, SinkhornTransport, scan_sectors

    scans, _ = make_holdout(target, "beams", seed).train_scans(target)
    pt = ParameterTransport(atoms, random_state=seed).partial_fit(scans[0], scan_index=0)
    choice = next((c for c in pt.choices_ if c.used == "hits"), None)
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


#: what each model's time covers (all of the work on town2 that its map needs)
TIME_INCLUDES = {
    "POT": "ranking, transport and aggregation of every training scan",
    "RePOT": "its own transport of keyframe scans and the BHM update of every training scan",
    "RePOT + fill": "POT's transport (as in the POT row) and the batch refinement with fill "
                    "kernels",
    "BHM": "the sequential fit on the training beams",
    "ABHM": "the fit of every region on the training beams",
    "kNN floor": "adding the training points of every scan (its KD-tree is built at the "
                 "first query)",
}

#: one line per figure, under it in the report
CAPTIONS = {
    "town": "The simulated town2: walls and obstacles, the route driven, and a few scans. "
            "Every map below is of this town.",
    "kernels": "The POT map's kernels over town2: each dot is a kernel centre moved in from "
               "a town1 atom, its circle the kernel's width. No town2 label was used.",
    "pot": "POT: probability of occupancy (left) and its standard deviation (right), from the "
           "transported kernels alone.",
    "repot": "RePOT: the transport as the prior of a BHM updated on the training beams. Where "
             "no beam passed, the bias of the map decides, which paints unobserved space free.",
    "repot_fill": "RePOT + fill: the batch refinement of the POT map, with plain BHM kernels "
                  "where the transport left gaps (beyond the 20 m sector radius).",
    "bhm": "BHM fitted on the town2 training beams: the reference a transferred map is held "
           "against.",
    "abhm": "ABHM fitted on the town2 training beams: kernels that move and change width.",
    "coupling": "One step of the transport: the Sinkhorn coupling between the chosen atom's "
                "hits (rotated) and one target sector; grey lines join a source point to where "
                "the coupling sends it.",
}

#: one line per metric, in the report
METRICS = [
    ("AUC", "area under the ROC curve of P(occupied) on the test points: the chance that a "
            "random occupied point scores above a random free one (1 is perfect, 0.5 is "
            "chance); higher is better."),
    ("NLL", "mean negative log-likelihood of the test labels under the map's P(occupied) "
            "(natural log, probabilities clipped at 1e-15); it punishes confident mistakes; "
            "lower is better."),
    ("balanced NLL", "the NLL on a seeded subsample with as many free as occupied test points "
                     "(a map that says 'free' everywhere no longer scores well); lower is "
                     "better."),
    ("ACC", "the share of test points on the right side of P = 0.5; higher is better."),
    ("ECE", f"expected calibration error: the test points binned into {ECE_BINS} equal-width "
            "bins of P(occupied), the mean |observed occupied fraction - mean P| weighted by "
            "the bins' sizes (0 is perfectly calibrated); lower is better."),
    ("time on town2", "wall-clock seconds of all the work on the town2 training data that the "
                      "model's map needs (per model below); ms per scan is that time over the "
                      "training scans."),
]

#: stage names of the timings, for the report
STAGES = {"simulate_s": "simulate the towns", "atoms_s": "source map and atoms",
          "pot_s": "POT", "repot_s": "RePOT", "repot_fill_s": "RePOT + fill refinement",
          "total_s": "total"}


def _verdicts(results: dict) -> list[str]:
    """The verdict on each model in words: against the kNN floor, and the best of the maps."""
    floor = results.get("kNN floor")
    maps = {k: v for k, v in results.items() if k != "kNN floor"}
    best_auc = max(maps, key=lambda k: maps[k]["auc"]) if maps else None
    best_nll = min(maps, key=lambda k: maps[k]["nll"]) if maps else None
    out = []
    for name, v in maps.items():
        words = []
        if floor is not None:
            d_auc, d_nll = v["auc"] - floor["auc"], v["nll"] - floor["nll"]
            if d_auc >= 0 and d_nll <= 0:
                words.append(f"beats the kNN floor (AUC {d_auc:+.4f}, NLL {d_nll:+.4f}): it "
                             "predicts the held-out beams better than a vote of the nearest "
                             "training points")
            else:
                worse = " and ".join(x for x, bad in (("a lower AUC", d_auc < 0),
                                                       ("a higher NLL", d_nll > 0)) if bad)
                words.append(f"is below the kNN floor ({worse}: AUC {d_auc:+.4f}, NLL "
                             f"{d_nll:+.4f}): on these held-out beams it does worse than a "
                             "vote of the 5 nearest training points, so as a map of what the "
                             "robot saw it adds nothing over the raw points")
        if name == best_auc:
            words.append("has the best AUC of the maps")
        if name == best_nll:
            words.append("has the best NLL of the maps")
        if name == "POT":
            words.append("it trained nothing on town2")
        out.append(f"- **{name}** " + "; ".join(words) + ".")
    if floor is not None:
        out.append("- **kNN floor** is the reference, not a map: P(occupied) is the mean label "
                   "of the 5 nearest training points.")
    return out


#: where transfer pays on the shared logs (docs/transport.md, "Where transfer pays": the
#: curves of ``benchmarks/transfer_curve.py``); the demo's own run is one simulated case
TRANSFER_VERDICT = (
    "On the shared building logs (docs/transport.md, \"Where transfer pays\", from "
    "benchmarks/transfer_curve.py) transfer does not pay yet: RePOT, BHM plus the transported "
    "kernels, is BHM's equal within a few thousandths of AUC after 1 to 32 scans seen and below "
    "it with 1 of 32 or 64 beams kept, at several times BHM's time per scan; POT alone is far "
    "below both and below the kNN floor. Use BHM when the target's own scans are there; POT and RePOT are for studying "
    "transfer.")


def _transfer_lines(results: dict) -> list[str]:
    """This run's RePOT and POT against BHM, and the verdict of the shared logs."""
    bhm, rep, pot = results.get("BHM"), results.get("RePOT"), results.get("POT")
    if bhm is None or rep is None:
        return []
    lines = ["", "## Where transfer pays", "",
             f"In this run RePOT's AUC is {rep['auc'] - bhm['auc']:+.4f} and its NLL "
             f"{rep['nll'] - bhm['nll']:+.4f} against BHM's, at "
             f"{rep['ms_per_scan'] / max(bhm['ms_per_scan'], 1e-9):.0f}x BHM's time per scan"
             + ("" if pot is None else
                f"; POT's AUC is {pot['auc'] - bhm['auc']:+.4f} against BHM's") + ".", "",
             TRANSFER_VERDICT]
    return lines


def _report(out: Path, cfg, results, timings, figs, n_test, n_atoms) -> Path:
    has_ece = all(v.get("ece") is not None for v in results.values())
    cols = ["model", "AUC", "NLL", "balanced NLL", "ACC"] + (["ECE"] if has_ece else []) + [
        "time on town2 (s)", "ms per scan", "kernels"]
    lines = ["# potmap demo: town2 mapped from atoms of town1", "",
             f"{cfg.source_scans} simulated town1 scans give {n_atoms} atoms "
             f"(source model {cfg.source_model}); {cfg.target_scans} town2 scans of "
             f"{cfg.n_beams} beams are the target. 20% of the beams of every target scan are "
             f"held out ({n_test} test points: their hits are occupied, points sampled along "
             "them free); every model is fitted on the other beams and scored on these. The "
             "kNN floor is no map, a vote of the 5 nearest training points: a map earns its "
             "place where it beats it.", "",
             "| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for k, v in results.items():
        cells = [k, f"{v['auc']:.4f}", f"{v['nll']:.4f}", f"{v['nll_balanced']:.4f}",
                 f"{v['acc']:.4f}"] + ([f"{v['ece']:.4f}"] if has_ece else []) + [
            f"{v['train_s']:.1f}", f"{v['ms_per_scan']:.1f}", str(v.get("n_kernels", ""))]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "## What the columns mean", ""]
    lines += [f"- **{name}**: {text}" for name, text in METRICS
              if name != "ECE" or has_ece]
    lines += ["", "Time on town2 covers, per model:", ""]
    lines += [f"- {k}: {TIME_INCLUDES[k]}." for k in results if k in TIME_INCLUDES]
    lines += ["", "## Verdict", ""] + _verdicts(results) + _transfer_lines(results)
    pot = results["POT"]
    lines += ["", f"POT adapts a scan (ranking + transport + aggregation) in "
              f"{pot['adapt_ms_per_scan_median']:.0f} ms (median).", "",
              "Stage times: " + "; ".join(f"{STAGES.get(k, k)} {v:.1f} s"
                                          for k, v in timings.items()) + ".", ""]
    for name, f in figs.items():
        lines += [f"## Figure: {name}", "", f"![{name}]({Path(f).name})", "",
                  f"*{CAPTIONS.get(name, name)}*", ""]
    text = "\n".join(lines)
    return atomic_write(out / "report.md", lambda t: t.write_text(text))
