"""``intra-inter`` and ``real-transfer``: POT and RePOT against models trained on the target.

``intra-inter``
    Intra-domain: atoms from the first 10 scans of a simulated ``town1`` run, transferred to the
    rest of that run. Inter-domain: the same atoms transferred to a simulated ``town2`` run.
``real-transfer``
    Atoms from one real building log (``freiburg-079``), transferred to the other logs
    (``csail``, ``freiburg-101``), against BHM and OctoMap trained on each target.

Every model is scored on the same held-out beams (protocol ``beams``, 20% of each scan's beams),
per seed; tables give mean ± SD over seeds.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ..evaluation.runner import evaluate
from .common import ExperimentResult, mean_sd, shared_data_dir, write_outputs

#: the "repot + fill" rows of intra-inter: RePOT(fill_spacing=1.0), the source lattice of
#: the simulated towns
FILL_SPACING = 1.0

COLUMNS = [("setting", "setting"), ("model", "model"), ("acc", "ACC"), ("auc", "AUC"),
           ("nll", "NLL"), ("ms_per_scan", "ms per scan"), ("n_seeds", "seeds")]


def _summarise(setting: str, runs: dict[str, list]) -> list[dict]:
    rows = []
    for model, rs in runs.items():
        rows.append({"setting": setting, "model": model,
                     "acc": mean_sd([r.acc for r in rs]), "auc": mean_sd([r.auc for r in rs]),
                     "nll": mean_sd([r.nll for r in rs]),
                     "acc_balanced": mean_sd([r.acc_balanced for r in rs]),
                     "nll_balanced": mean_sd([r.nll_balanced for r in rs]),
                     "test_train_distance_median_m": mean_sd(
                         [r.test_train_distance_median_m for r in rs], digits=3),
                     "ms_per_scan": mean_sd([r.adapt_ms_per_scan if r.adapt_ms_per_scan
                                             is not None else r.fit_ms_per_scan_median
                                             for r in rs], digits=1),
                     "n_seeds": len(rs)})
    return rows


def _plot(path: Path, raw: list[dict], title: str) -> Path:
    """AUC and NLL per model and setting (mean and SD over seeds) as grouped bars."""
    from ..plotting import new_figure
    from .common import save_figure

    settings = list(dict.fromkeys(r["setting"] for r in raw))
    models = list(dict.fromkeys(r["row"] for r in raw))
    fig = new_figure(figsize=(11, 3.8))
    axes = fig.subplots(1, 2)
    width = 0.8 / max(len(models), 1)
    for ax, key, label in ((axes[0], "auc", "AUC (higher is better)"),
                           (axes[1], "nll", "NLL (lower is better)")):
        for k, m in enumerate(models):
            vals = [[r[key] for r in raw if r["setting"] == st and r["row"] == m]
                    for st in settings]
            mean = [float(np.mean(v)) if v else np.nan for v in vals]
            sd = [float(np.std(v, ddof=1)) if len(v) > 1 else 0.0 for v in vals]
            ax.bar(np.arange(len(settings)) + (k - (len(models) - 1) / 2) * width, mean,
                   width, yerr=sd, label=m, capsize=2)
        ax.set_xticks(np.arange(len(settings)))
        ax.set_xticklabels(settings, fontsize=8)
        ax.set_ylabel(label)
        if key == "auc":
            lo = np.nanmin([r["auc"] for r in raw])
            ax.set_ylim(max(0.0, lo - 0.05), 1.0)
    axes[0].legend(fontsize=8, loc="lower left")
    fig.suptitle(title + " (held-out beams, mean and SD over seeds)", fontsize=10)
    return save_figure(fig, path)


def _compare(target, atoms, seeds, baselines, raw, setting, fill: float | None = None
             ) -> dict[str, list]:
    """Every model on the same splits; ``fill`` adds a "repot + fill" row
    (``RePOT(fill_spacing=fill)``)."""
    models = ("pot", "repot", *(("repot + fill",) if fill else ()), *baselines)
    runs: dict[str, list] = {m: [] for m in models}
    for seed in seeds:
        for m in runs:
            kw = ({"params": {"repot_params": {"fill_spacing": fill}}}
                  if m == "repot + fill" else {})
            try:
                model = "repot-batch" if m == "repot + fill" else m   # fill is batch-only
                r = evaluate(target, model, protocol="beams", seed=seed, atoms=atoms,
                             measure_query=False, **kw)
            except ImportError:
                continue
            runs[m].append(r)
            raw.append({"setting": setting, "row": m, **r.as_dict()})
    return {k: v for k, v in runs.items() if v}


def run_intra_inter(out: Path, *, tiny: bool = False, seeds=(0, 1, 2), **_) -> ExperimentResult:
    from ..sim import Lidar, simulate
    from ..transport import build_atoms

    t0 = time.perf_counter()
    seeds = (0,) if tiny else tuple(seeds)
    n_run, n_beams = (16, 120) if tiny else (60, 360)
    lidar = Lidar(n_beams=n_beams, max_range=50.0)
    rows, raw = [], []
    for seed in seeds[:1]:
        run1 = simulate("town1", n_scans=n_run, seed=seed, lidar=lidar)
        run2 = simulate("town2", n_scans=n_run, seed=seed + 100, lidar=lidar)
        atoms = build_atoms([run1[:10]], source_model="bhm" if tiny else "abhm",
                            random_state=seed)
        intra = _compare(run1[10:], atoms, seeds, ("bhm",), raw, "intra (town1 -> town1)",
                         fill=FILL_SPACING)
        inter = _compare(run2, atoms, seeds, ("bhm",), raw, "inter (town1 -> town2)",
                         fill=FILL_SPACING)
        rows += _summarise("intra (town1 -> town1)", intra)
        rows += _summarise("inter (town1 -> town2)", inter)
    cmd = "potmap experiment intra-inter --out results/" + (" --tiny" if tiny else "")
    fig = _plot(Path(out) / "intra-inter.png", raw, "Intra- and inter-domain transfer")
    return write_outputs(out, "intra-inter", "Intra- and inter-domain transfer", rows, COLUMNS,
                         command=cmd, extra={"runs": raw}, files=[str(fig)],
                         notes="Atoms: the first 10 scans of the town1 run. BHM is trained on "
                               "the target's training beams; POT trains nothing there. "
                               f"repot + fill: RePOT(fill_spacing={FILL_SPACING:g}), plain BHM "
                               "kernels where the transport left gaps.",
                         seconds=time.perf_counter() - t0)


def run_real_transfer(out: Path, *, tiny: bool = False, seeds=(0, 1, 2), data_dir=None,
                      **_) -> ExperimentResult:
    from ..io import load_carmen
    from ..transport import build_atoms

    t0 = time.perf_counter()
    root = (data_dir or shared_data_dir()) / "radish-carmen-2d"
    seeds = (0,) if tiny else tuple(seeds)
    src_path = root / "freiburg-079-corrected.log.gz"
    rows, raw, skipped = [], [], []
    if not src_path.exists():
        skipped.append(f"source {src_path} not found")
    else:
        source = load_carmen(src_path)
        source = source[: 200 if tiny else 2000]
        # BHM sources (tiny) on BHM's indoor lattice; ABHM sources with ABHM's defaults
        atoms = build_atoms([source], source_model="bhm" if tiny else "abhm",
                            hinge_spacing=0.25 if tiny else 1.0, radius=10.0, random_state=0)
        for name in ("csail", "freiburg-101"):
            p = root / f"{name}-corrected.log.gz"
            if not p.exists():
                skipped.append(f"target {p} not found")
                continue
            target = load_carmen(p)
            if tiny:
                target = target[:12]
            runs = _compare(target, atoms, seeds, ("bhm", "octomap"), raw,
                            f"freiburg-079 -> {name}")
            rows += _summarise(f"freiburg-079 -> {name}", runs)
    cmd = "potmap experiment real-transfer --out results/" + (" --tiny" if tiny else "")
    files = ([str(_plot(Path(out) / "real-transfer.png", raw, "freiburg-079 atoms"))]
             if raw else [])
    return write_outputs(out, "real-transfer", "Transfer between real building logs", rows,
                         COLUMNS, command=cmd, extra={"runs": raw}, skipped=skipped,
                         files=files,
                         notes="Atoms from freiburg-079 (10 m sectors, ABHM source kernels from "
                               "its default 1 m lattice and 0.2 m hit cells; tiny: BHM, 0.25 m); "
                               "BHM and OctoMap are trained on each target's training beams.",
                         seconds=time.perf_counter() - t0)


