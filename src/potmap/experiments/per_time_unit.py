"""``per-time-unit``: every model gets the time POT needs per scan (the paper's Table 3 setting).

Setting
    Atoms from a static simulated ``town1`` run (seed 0; BHM source kernels by default, for
    the reasons given in :mod:`potmap.experiments.instantaneous`),
    target a static simulated ``town2`` run (seed 100), protocol ``beams`` (20 % of every scan's
    beams held out), seeds 0, 1, 2; every model sees exactly the same split per seed.
Budget
    ``B`` = the median over seeds of POT's median adaptation time per target scan
    (``adapt_ms_per_scan``: sectors, ranking, high-quality transport, hinge maps, fusion).
Matching rule
    BHM and ABHM get ``B`` by choosing their size. A **calibration sweep** runs each
    candidate setting on the first ``calib_scans`` target scans (seed 0 split) and measures
    its median fit time per scan (BHM: sequential ``partial_fit`` per scan, beam sampling
    included; ABHM, a batch method here: its whole fit divided by the number of scans).
    Candidates are tried in order of expected cost and the sweep stops at the first one above
    ``B``. By default the calibration uses the whole target (``calib_scans=None``): ABHM's
    fixed cost per fit is spread over the scans, so its time per scan depends on how many
    there are. Only times are used to choose, never accuracy. One throw-away fit of each
    model on two scans comes first, so that one-time start-up costs (imports, first torch
    calls) do not land in the first candidate's time. The setting chosen is the measured one with the **largest time per scan not above**
    ``B`` (:func:`match_budget`); if every candidate is above ``B``, the cheapest is used and
    the row says "over budget".

    * BHM candidates: hinge spacing from 2 m down to 0.25 m with the lengthscale fixed at
      0.5 m (the source kernels' width), so the spacing sets the number of kernels and the
      time (with the lengthscale tied to half the spacing, BHM's default, the time per scan
      hardly changes with the spacing).
    * ABHM candidates: (hinge spacing, hit spacing, optimisation steps, weight start, tile
      size), from 4 m / 1 step from zero weights to potmap's defaults (1 m / 0.2 m / 500 steps
      from the Jaakkola-Jordan warm start / 40 m tiles). The warm start has a cost of its own
      per scan, so the cheaper settings start from zero weights.
Models compared
    RePOT, RePOT + fill (``RePOT(fill_spacing=1.0)``: plain BHM kernels where the transport
    left gaps, beyond the 20 m sector radius), POT, ABHM (matched), BHM (matched), and BHM
    with its defaults as an unmatched reference. Each row reports its own measured ms per scan in the final runs, and its ratio
    to ``B``, so the matching is visible.
"""

from __future__ import annotations

import logging
import time
import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConvergenceWarning, ValidationError
from ..evaluation.runner import evaluate
from .common import (
    ExperimentResult,
    mean_sd,
    resolve_config,
    save_figure,
    summarise,
    torch_threads,
    write_outputs,
)

__all__ = ["PerTimeUnitConfig", "DEFAULT", "TINY", "match_budget", "run"]

log = logging.getLogger(__name__)

#: potmap's ABHM defaults (``ABHM()``'s hinge and hit spacing, steps and tile size); the
#: most expensive point of the calibration grid.
_ABHM_DEFAULTS = (("hinge_spacing", 1.0), ("hit_spacing", 0.2), ("n_steps", 500),
                  ("region_size", 40.0))


def _abhm(spacing: float, hit: float, steps: int, init: str, tile: float = 100.0) -> tuple:
    """One ABHM calibration setting as a hashable tuple of parameters."""
    return (("hinge_spacing", spacing), ("hit_spacing", hit), ("n_steps", steps),
            ("init_weights", init), ("region_size", tile))


@dataclass(frozen=True)
class PerTimeUnitConfig:
    """Sizes of the ``per-time-unit`` experiment (see the module docstring)."""

    n_source_scans: int = 60
    n_target_scans: int = 60
    n_beams: int = 360
    max_range: float = 50.0
    source_model: str = "bhm"
    calib_scans: int | None = None
    bhm_lengthscale: float = 0.5
    bhm_spacings: tuple = (2.0, 1.5, 1.0, 0.75, 0.6, 0.5, 0.4, 0.35, 0.3, 0.25)
    abhm_grid: tuple = (
        _abhm(4.0, 2.0, 1, "zero"), _abhm(2.0, 1.0, 1, "zero"), _abhm(2.0, 1.0, 10, "zero"),
        _abhm(2.0, 1.0, 25, "zero"), _abhm(1.0, 0.7, 25, "zero"), _abhm(2.0, 1.0, 1, "jj"),
        _abhm(2.0, 1.0, 3, "jj"), _abhm(2.0, 1.0, 10, "jj"), _abhm(1.0, 0.7, 10, "jj"),
        _abhm(1.0, 0.5, 25, "jj"), _abhm(1.0, 0.35, 100, "jj", 40.0), _ABHM_DEFAULTS,
    )
    seeds: tuple = (0, 1, 2)
    target_seed: int = 100
    #: RePOT's ``fill_spacing`` in the "RePOT + fill" row (m)
    fill_spacing: float = 1.0


DEFAULT = PerTimeUnitConfig()
TINY = PerTimeUnitConfig(n_source_scans=16, n_target_scans=10, n_beams=180,
                         source_model="bhm",
                         bhm_spacings=(2.0, 1.0, 0.5, 0.35), abhm_grid=DEFAULT.abhm_grid[:3],
                         seeds=(0,))

COLUMNS = [("model", "model"), ("setting", "setting"), ("acc", "ACC"), ("auc", "AUC"),
           ("nll", "NLL"), ("ms_per_scan", "ms per scan"), ("budget_ratio", "ms / POT ms"),
           ("n_kernels", "kernels"), ("n_seeds", "seeds")]
CAL_COLUMNS = [("model", "model"), ("setting", "setting"), ("ms_per_scan", "ms per scan"),
               ("auc", "AUC (calibration)"), ("chosen", "chosen")]


def match_budget(times_ms: Sequence[float], budget_ms: float) -> tuple[int, bool]:
    """The candidate whose time is closest to ``budget_ms`` without exceeding it.

    Parameters
    ----------
    times_ms : sequence of float
        Measured time per scan of each candidate.
    budget_ms : float
        The budget (POT's adaptation time per scan).

    Returns
    -------
    (index, within) : the chosen candidate, and whether it is within the budget. When every
        candidate is above the budget, the fastest one is returned with ``within=False``.

    Examples
    --------
    >>> match_budget([10.0, 40.0, 90.0, 200.0], 100.0)
    (2, True)
    >>> match_budget([150.0, 120.0], 100.0)
    (1, False)
    """
    t = np.asarray(times_ms, dtype=np.float64)
    if t.size == 0:
        raise ValidationError("times_ms must hold at least one candidate time, got none")
    if not np.isfinite(t).all() or not np.isfinite(budget_ms):
        raise ValidationError(f"times_ms and budget_ms must be finite, got {t.tolist()} and "
                              f"{budget_ms!r}")
    ok = np.flatnonzero(t <= budget_ms)
    if ok.size:
        return int(ok[np.argmax(t[ok])]), True
    return int(np.argmin(t)), False


def _setting_str(params: dict[str, Any]) -> str:
    short = {"hinge_spacing": "spacing", "lengthscale": "ls", "hit_spacing": "hit",
             "n_steps": "steps", "region_size": "tile", "init_weights": "init"}
    return ", ".join(f"{short.get(k, k)} {v:g}" if isinstance(v, float) else
                     f"{short.get(k, k)} {v}" for k, v in params.items())


def _ms(r) -> float:
    return float(r.adapt_ms_per_scan if r.adapt_ms_per_scan is not None
                 else r.fit_ms_per_scan_median)


def _evaluate(data, model: str, seed: int, counts: dict, **kw):
    if model == "abhm":  # the paper's ABHM: no BHM background under its kernels
        from ..models.abhm import NO_BACKGROUND, flat_params

        # evaluate's options name the configs' fields flat (and record them so)
        kw["params"] = {**flat_params(NO_BACKGROUND), **kw.get("params", {})}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ConvergenceWarning)
        r = evaluate(data, model, protocol="beams", seed=seed, measure_query=False, **kw)
    counts[model] = counts.get(model, 0) + sum(
        issubclass(w.category, ConvergenceWarning) for w in caught)
    return r


def _sweep(cal, model: str, candidates: list[dict], budget: float, counts: dict
           ) -> tuple[list[dict], int, bool]:
    """Run candidates in order until one exceeds ``budget``; choose by :func:`match_budget`."""
    rows = []
    for params in candidates:
        r = _evaluate(cal, model, 0, counts, params=dict(params))
        rows.append({"model": model.upper(), "setting": _setting_str(params),
                     "params": dict(params), "ms_per_scan": _ms(r), "auc": r.auc,
                     "n_kernels": r.n_kernels, "chosen": ""})
        log.info("per-time-unit: %s %s: %.1f ms/scan (budget %.1f)", model, params, _ms(r),
                 budget)
        if _ms(r) > budget:
            break
    k, within = match_budget([r["ms_per_scan"] for r in rows], budget)
    rows[k]["chosen"] = "yes" if within else "yes (over budget)"
    return rows, k, within


def _plot(path: Path, cal_rows: list[dict], ref: dict[str, tuple[float, float]], budget: float,
          n_cal: int) -> Path:
    from ..plotting import new_figure

    fig = new_figure(figsize=(6.4, 4.2))
    ax = fig.subplots()
    for model, marker, colour in (("BHM", "o", "tab:blue"), ("ABHM", "s", "tab:green")):
        rs = [r for r in cal_rows if r["model"] == model]
        if not rs:
            continue
        ax.plot([r["ms_per_scan"] for r in rs], [r["auc"] for r in rs], marker + "-",
                color=colour, label=f"{model} calibration sweep", ms=5)
        for r in rs:
            if r["chosen"]:
                ax.plot(r["ms_per_scan"], r["auc"], marker, ms=12, mfc="none", mec="k",
                        mew=1.5)
    style = {"POT": ("D", "tab:orange", "adaptation"),
             "RePOT": ("*", "tab:red", "adaptation + refinement"),
             "RePOT + fill": ("P", "tab:purple", "adaptation + refinement")}
    for name, (ms, auc) in ref.items():
        marker, colour, what = style.get(name, ("x", "k", ""))
        ax.plot(ms, auc, marker, ms=10, ls="none", color=colour, label=f"{name} ({what})")
    ax.axvline(budget, color="grey", ls="--", lw=1, label=f"budget: POT {budget:.0f} ms/scan")
    ax.set_xscale("log")
    ax.set_xlabel("time per scan [ms] (log scale)")
    ax.set_ylabel("AUC on held-out beams")
    ax.set_title(f"Calibration sweep on {n_cal} town2 scans (seed 0 split); circled: chosen",
                 fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    return save_figure(fig, path, dpi=80)


def run(out: Path, *, tiny: bool = False, seeds=None, config: PerTimeUnitConfig | None = None,
        **_) -> ExperimentResult:
    """Run the ``per-time-unit`` experiment and write its tables, JSON and figure into ``out``.

    Parameters
    ----------
    out : Path
        Output folder.
    tiny : bool
        The small configuration :data:`TINY` (seconds) instead of :data:`DEFAULT`.
    seeds : sequence of int, optional
        Split seeds (default: the configuration's).
    config : PerTimeUnitConfig, optional
        Overrides the configuration entirely.

    Returns
    -------
    ExperimentResult
    """
    from .._validation import check_int
    from ..sim import Lidar, simulate
    from ..transport import build_atoms

    t_start = time.perf_counter()
    cfg = resolve_config(config, PerTimeUnitConfig, tiny=tiny, tiny_config=TINY,
                         default_config=DEFAULT, seeds=seeds)
    if not cfg.seeds:
        raise ValidationError("seeds must hold at least one seed, got ()")
    if cfg.calib_scans is not None:
        check_int("calib_scans", cfg.calib_scans, minimum=2)
    if not cfg.bhm_spacings or not cfg.abhm_grid:
        raise ValidationError("bhm_spacings and abhm_grid must each hold at least one setting")
    out = Path(out)
    counts: dict[str, int] = {}
    raw: list[dict] = []
    with torch_threads(1):
        lidar = Lidar(n_beams=cfg.n_beams, max_range=cfg.max_range)
        src = simulate("town1", n_scans=cfg.n_source_scans, seed=0, lidar=lidar)
        atoms = build_atoms([src], source_model=cfg.source_model, random_state=0)
        target = simulate("town2", n_scans=cfg.n_target_scans, seed=cfg.target_seed, lidar=lidar)
        # 1. POT and RePOT: the budget
        res: dict[str, list] = {"POT": [], "RePOT": [], "RePOT + fill": []}
        fill = {"repot_params": {"fill_spacing": cfg.fill_spacing}}
        for seed in cfg.seeds:
            for name, m, kw in (("POT", "pot", {}), ("RePOT", "repot", {}),
                                ("RePOT + fill", "repot-batch", {"params": fill})):
                res[name].append(_evaluate(target, m, seed, counts, atoms=atoms, **kw))
        budget = float(np.median([r.adapt_ms_per_scan for r in res["POT"]]))
        # 2. calibration sweeps (seed 0 split; the whole target unless calib_scans is set)
        n_cal = len(target) if cfg.calib_scans is None else min(cfg.calib_scans, len(target))
        cal = target[:n_cal]
        bhm_c = [{"hinge_spacing": float(h), "lengthscale": float(cfg.bhm_lengthscale)}
                 for h in cfg.bhm_spacings]
        abhm_c = [dict(g) for g in cfg.abhm_grid]
        warm: dict[str, int] = {}
        _evaluate(target[:2], "bhm", 0, warm, params=bhm_c[0])
        _evaluate(target[:2], "abhm", 0, warm, params=abhm_c[0])
        cal_bhm, kb, ok_b = _sweep(cal, "bhm", bhm_c, budget, counts)
        cal_abhm, ka, ok_a = _sweep(cal, "abhm", abhm_c, budget, counts)
        if n_cal == len(target) and cfg.seeds[0] == 0:
            ref_cal = {name: (res[name][0].fit_ms_per_scan_median, res[name][0].auc)
                       for name in ("POT", "RePOT", "RePOT + fill")}
        else:
            ref_cal = {}
            for name, m, kw in (("POT", "pot", {}), ("RePOT", "repot", {}),
                                ("RePOT + fill", "repot-batch", {"params": fill})):
                r = _evaluate(cal, m, 0, counts, atoms=atoms, **kw)
                ref_cal[name] = (r.fit_ms_per_scan_median, r.auc)
        # 3. the matched models on the full target, every seed
        matched = {"ABHM": ("abhm", cal_abhm[ka]["params"], ok_a),
                   "BHM": ("bhm", cal_bhm[kb]["params"], ok_b),
                   "BHM (defaults, unmatched)": ("bhm", {}, None)}
        for name, (m, params, _ok) in matched.items():
            res[name] = [_evaluate(target, m, seed, counts, params=dict(params))
                         for seed in cfg.seeds]
    for name, rs in res.items():
        if name in ("POT", "RePOT"):
            setting = f"{len(atoms)} town1 atoms"
        elif name == "RePOT + fill":
            setting = f"{len(atoms)} town1 atoms, fill {cfg.fill_spacing:g} m"
        else:
            _m, params, ok = matched[name]
            setting = (_setting_str(params) or "defaults") + (
                "" if ok is None else (" (matched)" if ok else " (over budget)"))
        for r in rs:
            ms = float(r.fit_ms_per_scan_median)  # RePOT: adaptation + refinement per scan
            raw.append({"model": name, "setting": setting, "seed": r.seed, "acc": r.acc,
                        "auc": r.auc, "nll": r.nll, "ms_per_scan": ms,
                        "acc_balanced": r.acc_balanced, "nll_balanced": r.nll_balanced,
                        "n_test_occupied": r.n_test_occupied, "n_test_free": r.n_test_free,
                        "test_train_distance_median_m": r.test_train_distance_median_m,
                        "adapt_ms_per_scan": r.adapt_ms_per_scan,
                        "budget_ratio": ms / budget, "n_kernels": r.n_kernels,
                        "fit_s": r.fit_s, "n_test": r.n_test, "params": r.params})
    rows = summarise(raw, ("model", "setting"), ("acc", "auc", "nll", "ms_per_scan",
                                                 "budget_ratio", "n_kernels"),
                     {"ms_per_scan": 1, "budget_ratio": 2, "n_kernels": 0})
    for row in rows:
        if row["n_kernels"] == "n/a" and row["model"].startswith("BHM"):
            row["n_kernels"] = "grid"
    cal_rows = cal_bhm + cal_abhm
    fig = _plot(out / "per-time-unit.png", cal_rows, ref_cal, budget, len(cal))
    from .common import markdown_table

    cal_md = markdown_table([{**r, "ms_per_scan": f"{r['ms_per_scan']:.1f}"} for r in cal_rows],
                            CAL_COLUMNS)
    cmd = "potmap experiment per-time-unit --out results/" + (" --tiny" if tiny else "")
    notes = (
        f"Budget: POT's median adaptation time per scan, {budget:.1f} ms (median over seeds "
        f"{list(cfg.seeds)}). RePOT's ms per scan adds its batch refinement spread over the "
        f"scans. Matching rule: the calibration setting with the largest ms per scan not above "
        f"the budget, measured on the first {len(cal)} target scans (seed 0 split, after one "
        f"throw-away warm-up fit per model); the sweep "
        f"stops at the first candidate above it. BHM candidates: hinge spacing "
        f"{list(cfg.bhm_spacings)} m at lengthscale {cfg.bhm_lengthscale} m; ABHM: "
        f"(spacing, hit spacing, steps, tile) grid below. Atoms: {len(atoms)} from "
        f"{cfg.n_source_scans} town1 scans ({cfg.source_model} source kernels); target "
        f"{cfg.n_target_scans} town2 scans of {cfg.n_beams} beams; protocol beams; mean ± SD "
        f"over seeds. Convergence warnings per model: {counts}.\n\n"
        f"Calibration sweep ({len(cal)} target scans, seed 0 split):\n\n{cal_md}")
    return write_outputs(out, "per-time-unit", "Equal time per scan: RePOT, POT, ABHM, BHM",
                         rows, COLUMNS, command=cmd, notes=notes, files=[str(fig)],
                         extra={"runs": raw, "budget_ms_per_scan": budget,
                                "calibration": cal_rows,
                                "calibration_reference": {k: {"ms_per_scan": v[0], "auc": v[1]}
                                                          for k, v in ref_cal.items()},
                                "config": asdict(cfg), "convergence_warnings": counts,
                                "pot_ms_per_scan": mean_sd([r.adapt_ms_per_scan
                                                            for r in res["POT"]])},
                         seconds=time.perf_counter() - t_start)
