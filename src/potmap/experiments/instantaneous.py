"""``instantaneous``: instantaneous maps of dynamic scenes (the paper's Table 2 setting).

An *instantaneous map* at scan ``t`` describes the scene as it is at ``t``: it is built from a
sliding window of the ``W`` most recent scans ``t - W + 1 .. t`` only, so a car that has driven
on leaves no trail.

Sources
    Two static simulated runs, ``town1`` and ``town2`` (seed 0, no moving agents); one atom
    dictionary from each (:func:`potmap.transport.build_atoms`). Source kernels: BHM (1 m
    hinges, lengthscale 0.5 m) by default, deterministic and memory-safe; ``source_model=
    "abhm"`` gives learned kernels, but ABHM atoms differ from run to run, and their widest
    kernels (lengthscales of several metres) make RePOT's feature search
    (:func:`potmap.features.rbf_features` queries every point with the widest radius) run
    out of memory.
Targets
    (a) a *dynamic* simulated ``town2`` (another layout: seed 100) with moving cars and
    pedestrians (``simulate(..., dynamic=n_agents)``); (b) the real KITTI drive
    2011_09_26_drive_0013 flattened to 2-D (``kitti0013_2d_scans.npz``; skipped, with a note in
    the table, when the file is absent).
Split
    Protocol ``beams`` per seed: 20 % of every scan's beams are held out
    (:func:`potmap.data.splits.make_holdout`). Every model sees only training beams.
Maps, at every ``eval_stride``-th scan ``t >= W - 1``
    * **POT (window W)**: the kernels transported into each training scan
      (:meth:`ParameterTransport.transfer_scan`) are fused by a
      :class:`~potmap.transport.KernelAggregator` with ``window=W`` (the scans leaving the
      window are subtracted exactly), the same aggregation as
      ``ParameterTransport(aggregator=AggregatorConfig(window=W))``;
    * **RePOT (window W)**: that map refined by :class:`~potmap.transport.RePOT` on the
      training points of the ``W`` window scans only (never on a test beam: checked with
      ``assert_not_fitted_on``);
    * **BHM (window W)**: a fresh :class:`~potmap.models.bhm.BayesianHilbertMap` (defaults)
      fitted scan by scan on the same window's training points;
    * **ABHM (window W)** (optional): a :class:`~potmap.models.abhm.TiledABHM` on those points;
    * references without a window, **POT (all scans)** and **BHM (all scans)**: everything
      up to ``t`` (what a static map would show).
Score
    The held-out beams of the current scan ``t`` (their hits, and free samples along them),
    i.e. labels at the scan time: a moving object is a hit where it is at ``t``. Test points of
    all evaluated scans are pooled per seed; ACC / AUC / NLL, the AUC of the test points within
    ``near_radius`` (20 m, POT's transfer radius) of the sensor, and, in the simulation, the
    mean P(occupied) at held-out hits on moving agents (a hit within ``moving_tol`` of an
    agent's outline at ``t``). Tables give mean ± SD over seeds.
Time
    ``ms per map``: the work needed to produce the map at ``t`` once the stream up to ``t - 1``
    has been processed: POT, one scan's adaptation plus reading the fused map out; RePOT, that
    plus the refinement; BHM / ABHM (window), a fit of the ``W`` window scans (neither can
    forget a scan, so the window is refitted); BHM (all scans), one ``partial_fit``. Medians
    over the evaluated scans.
"""

from __future__ import annotations

import logging
import time
import warnings
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from ..data.splits import make_holdout
from ..errors import ConvergenceWarning, ValidationError
from ..evaluation.metrics import compute_metrics
from ..models.driver import ScanStream, drive
from .common import (
    ExperimentResult,
    finite_or_none,
    points_in_polygon,
    polygon_distance,
    resolve_config,
    save_figure,
    shared_data_dir,
    summarise,
    torch_threads,
    write_outputs,
)

__all__ = ["InstantaneousConfig", "DEFAULT", "TINY", "run"]

log = logging.getLogger(__name__)

KITTI_FILE = Path("kitti-2011_09_26_drive_0013") / "kitti0013_2d_scans.npz"
TARGETS = ("dynamic", "kitti")


@dataclass(frozen=True)
class InstantaneousConfig:
    """Sizes of the ``instantaneous`` experiment (see the module docstring)."""

    n_source_scans: int = 60
    n_target_scans: int = 80
    n_beams: int = 360
    max_range: float = 50.0
    n_agents: int = 80
    window: int = 5
    eval_stride: int = 5
    kitti_frames: int | None = None
    kitti_stride: int = 8
    source_model: str = "bhm"
    abhm: bool = True
    abhm_params: tuple = (("hinge_spacing", 2.0), ("hit_spacing", 1.0), ("n_steps", 50),
                          ("region_size", 100.0))
    near_radius: float = 20.0
    moving_tol: float = 0.15
    seeds: tuple = (0, 1, 2)
    target_seed: int = 100


DEFAULT = InstantaneousConfig()
TINY = InstantaneousConfig(n_source_scans=16, n_target_scans=12, n_beams=180, n_agents=40,
                           window=3, eval_stride=4, kitti_frames=9, kitti_stride=3,
                           source_model="bhm", abhm=False, seeds=(0,))

COLUMNS = [("target", "target"), ("atoms", "atoms"), ("model", "model"), ("acc", "ACC"),
           ("auc", "AUC"), ("nll", "NLL"), ("auc_near", "AUC (<= 20 m)"),
           ("p_moving", "P(occ) at moving hits"), ("p_vacated", "P(occ) where agents were"),
           ("ms_per_map", "ms per map"),
           ("n_seeds", "seeds")]
VALUES = ("acc", "auc", "nll", "auc_near", "p_moving", "p_vacated", "ms_per_map")


# ---------------------------------------------------------------------- targets
def _lidar(cfg: InstantaneousConfig):
    from ..sim import Lidar

    return Lidar(n_beams=cfg.n_beams, max_range=cfg.max_range)


def _dictionaries(cfg: InstantaneousConfig) -> dict[str, Any]:
    """One atom dictionary per static source town (seed 0)."""
    from ..sim import simulate
    from ..transport import build_atoms

    out = {}
    for town in ("town1", "town2"):
        src = simulate(town, n_scans=cfg.n_source_scans, seed=0, lidar=_lidar(cfg))
        out[town] = build_atoms([src], source_model=cfg.source_model, random_state=0)
    return out


def _dynamic_target(cfg: InstantaneousConfig):
    from ..sim import simulate, world_from_metadata

    seq = simulate("town2", n_scans=cfg.n_target_scans, seed=cfg.target_seed,
                   dynamic=cfg.n_agents, lidar=_lidar(cfg))
    return seq, world_from_metadata(seq)


def _kitti_target(cfg: InstantaneousConfig, root: Path):
    from ..io.kitti import load_kitti

    path = root / KITTI_FILE
    if not path.exists():
        return None, f"KITTI target: {path} not found (real-data rows omitted)"
    seq = load_kitti(path)
    if cfg.kitti_frames is not None:
        seq = seq[: cfg.kitti_frames]
    return seq, None


# ---------------------------------------------------------------------- helpers
def _fusion_delta(atoms) -> float:
    """The fusion cell ``ParameterTransport`` uses: half the source hinge spacing."""
    from ..transport.aggregate import DEFAULT_DELTA

    hs = atoms.params.get("hinge_spacing")
    return 0.5 * float(hs) if isinstance(hs, (int, float)) and hs > 0 else DEFAULT_DELTA


def agent_outlines(world, times: np.ndarray) -> list[np.ndarray]:
    """Every moving agent's outline at every time: one ``(len(times), k, 2)`` array per agent."""
    if world is None or not getattr(world, "agents", None):
        return []
    return [np.stack([a.polygon(float(t)) for t in times]) for a in world.agents]


def moving_hits(outlines: list[np.ndarray], k: int, X: np.ndarray, y: np.ndarray,
                tol: float) -> np.ndarray:
    """Which labelled points are hits on a moving agent at time index ``k`` (within ``tol`` m
    of its outline there)."""
    out = np.zeros(X.shape[0], dtype=bool)
    hit = np.flatnonzero(y == 1)
    if not outlines or hit.size == 0:
        return out
    P = X[hit]
    for polys in outlines:
        poly = polys[k]
        lo, hi = poly.min(0) - tol, poly.max(0) + tol
        near = np.flatnonzero(((P >= lo) & (P <= hi)).all(axis=1))
        if near.size:
            d = polygon_distance(P[near], poly)
            out[hit[near[d <= tol]]] = True
    return out


def vacated_free(outlines: list[np.ndarray], k: int, X: np.ndarray, y: np.ndarray
                 ) -> np.ndarray:
    """Which free points lie inside a moving agent's outline at an earlier time index
    (``< k``) but not at ``k``: places an agent has left, which a static map would still show
    as occupied."""
    out = np.zeros(X.shape[0], dtype=bool)
    free = np.flatnonzero(y == 0)
    if not outlines or free.size == 0 or k == 0:
        return out
    P = X[free]
    was = np.zeros(free.size, dtype=bool)
    now = np.zeros(free.size, dtype=bool)
    for polys in outlines:
        lo_all, hi_all = polys[:k].min((0, 1)), polys[:k].max((0, 1))
        cand = ((P >= lo_all) & (P <= hi_all)).all(axis=1)
        if not cand.any():
            continue
        for j in range(k + 1):
            poly = polys[j]
            lo, hi = poly.min(0), poly.max(0)
            near = np.flatnonzero(cand & ((P >= lo) & (P <= hi)).all(axis=1))
            if near.size:
                inside = near[points_in_polygon(P[near], poly)]
                (now if j == k else was)[inside] = True
    out[free[was & ~now]] = True
    return out


def _index_by_scan(scan_ids: np.ndarray) -> dict[int, np.ndarray]:
    order = np.argsort(scan_ids, kind="stable")
    ids, starts = np.unique(scan_ids[order], return_index=True)
    ends = np.r_[starts[1:], order.size]
    return {int(i): order[a:b] for i, a, b in zip(ids, starts, ends, strict=True)}


class _Scores:
    """Per-model predictions over the evaluated scans, pooled at the end."""

    def __init__(self) -> None:
        self.p: dict[str, list[np.ndarray]] = {}
        self.ms: dict[str, list[float]] = {}
        self.per_scan_auc: dict[str, list[float | None]] = {}

    def add(self, model: str, p: np.ndarray, ms: float, y: np.ndarray) -> None:
        self.p.setdefault(model, []).append(np.clip(np.asarray(p, dtype=np.float64), 0, 1))
        self.ms.setdefault(model, []).append(float(ms))
        auc = compute_metrics(y, p).auc if 0 < y.sum() < y.size else float("nan")
        self.per_scan_auc.setdefault(model, []).append(finite_or_none(auc))


# ---------------------------------------------------------------------- one target, one seed
def _run_target(label: str, target, world, dicts: dict, cfg: InstantaneousConfig, seed: int,
                counts: dict[str, int], keep_maps: dict | None = None) -> list[dict]:
    from ..models.bhm import BayesianHilbertMap
    from ..models.repot import RePOT
    from ..transport import KernelAggregator, ParameterTransport

    W = cfg.window
    N = len(target)
    hold = make_holdout(target, "beams", seed)
    train_scans, idx = hold.train_scans(target)
    test = hold.test_points(target)
    train = hold.train_points(target)
    tr_idx, te_idx = _index_by_scan(train.scan), _index_by_scan(test.scan)
    eval_t = [t for t in range(W - 1, N, cfg.eval_stride) if t in te_idx]
    if not eval_t:
        return []
    ys, near, moving, vacated = {}, {}, {}, {}
    outlines = agent_outlines(world, np.array([s.time for s in target]))
    for t in eval_t:
        sel = te_idx[t]
        X, y = test.X[sel], test.y[sel]
        ys[t] = y
        near[t] = ((X - target[t].origin) ** 2).sum(1) <= cfg.near_radius ** 2
        moving[t] = moving_hits(outlines, t, X, y, cfg.moving_tol)
        vacated[t] = vacated_free(outlines, t, X, y)
    eval_set = set(eval_t)
    fig_t = eval_t[len(eval_t) // 2]
    scores = _Scores()

    def window_points(t: int):
        sel = np.concatenate([tr_idx.get(j, np.zeros(0, np.int64))
                              for j in range(max(0, t - W + 1), t + 1)])
        return train.select(sel)

    # ---- POT / RePOT, one pass over the stream per dictionary (the scan driver walks it)
    stream = ScanStream(train_scans, index=idx)
    for dname, atoms in dicts.items():
        pt = ParameterTransport(atoms, random_state=seed).prepare()
        delta = _fusion_delta(atoms)
        agg_w = KernelAggregator("fuse", delta=delta, window=W)
        agg_a = KernelAggregator("fuse", delta=delta)
        last: dict[str, Any] = {}

        def transfer(pt, step, _k, agg_w=agg_w, last=last):
            # timed by the driver: one scan's adaptation and its fusion into the window
            last["km"] = km_i = pt.transfer_scan(step.scan, step.index)
            agg_w.add(km_i, scan=step.index, time=step.scan.time)
            return 1

        def score_pot(_k, step, _pt, adapt_ms, dname=dname, agg_w=agg_w, agg_a=agg_a,
                      last=last):
            i = step.index
            agg_a.add(last["km"], scan=i, time=step.scan.time)
            if i not in eval_set:
                return
            Xt = test.X[te_idx[i]]
            t0 = time.perf_counter()
            kmw = agg_w.kernel_map()
            pot_ms = adapt_ms + (time.perf_counter() - t0) * 1e3
            p_pot = kmw.predict_proba(Xt)[:, 1] if len(kmw) else np.full(len(Xt), 0.5)
            scores.add(f"POT ({dname}, window {W})", p_pot, pot_ms, ys[i])
            kma = agg_a.kernel_map()
            p_all = kma.predict_proba(Xt)[:, 1] if len(kma) else np.full(len(Xt), 0.5)
            scores.add(f"POT ({dname}, all scans)", p_all, adapt_ms, ys[i])
            rep = None
            if len(kmw):
                pts = window_points(i)
                t0 = time.perf_counter()
                with warnings.catch_warnings(record=True) as caught:
                    warnings.simplefilter("always", ConvergenceWarning)
                    rep = RePOT(kmw).fit(pts)
                ref_ms = (time.perf_counter() - t0) * 1e3
                counts["repot_fits"] += 1
                counts["repot_unconverged"] += sum(
                    issubclass(w.category, ConvergenceWarning) for w in caught)
                rep.assert_not_fitted_on(test.select(te_idx[i]))
                p_rep = rep.predict_proba(Xt)[:, 1]
            else:
                counts["empty_windows"] += 1
                ref_ms, p_rep = 0.0, p_pot
            scores.add(f"RePOT ({dname}, window {W})", p_rep, pot_ms + ref_ms, ys[i])
            if keep_maps is not None and i == fig_t and dname == "town1":
                keep_maps.update({"t": i, "POT (window)": kmw, "RePOT (window)": rep,
                                  "POT (all scans)": kma})

        drive(pt, stream, feed=transfer, on_step=score_pot)

    # ---- BHM on the window (refitted) and on everything so far (sequential); the scan
    # driver feeds each scan's training points, in order
    def scan_points(ids):
        ids = [j for j in ids if j in tr_idx]
        return ScanStream(points=(train.select(tr_idx[j]) for j in ids), index=ids)

    def score_bhm(_k, step, bhm_all, step_ms):
        i = step.index
        if i not in eval_set:
            return
        Xt = test.X[te_idx[i]]
        scores.add("BHM (all scans)", bhm_all.predict_proba(Xt)[:, 1], step_ms, ys[i])
        t0 = time.perf_counter()
        bw = BayesianHilbertMap()
        drive(bw, scan_points(range(max(0, i - W + 1), i + 1)))
        scores.add(f"BHM (window {W})", bw.predict_proba(Xt)[:, 1],
                   (time.perf_counter() - t0) * 1e3, ys[i])
        if keep_maps is not None and i == fig_t:
            keep_maps["BHM (window)"] = bw
        if cfg.abhm:
            p_ab, ab_ms = _abhm_window(window_points(i), Xt, cfg, seed, counts)
            scores.add(f"ABHM (window {W})", p_ab, ab_ms, ys[i])

    drive(BayesianHilbertMap(), scan_points(range(N)), on_step=score_bhm)

    # ---- pool and score
    y_all = np.concatenate([ys[t] for t in eval_t])
    near_all = np.concatenate([near[t] for t in eval_t])
    mov_all = np.concatenate([moving[t] for t in eval_t])
    vac_all = np.concatenate([vacated[t] for t in eval_t])
    out = []
    for model, parts in scores.p.items():
        p = np.concatenate(parts)
        m = compute_metrics(y_all, p)
        mn = (compute_metrics(y_all[near_all], p[near_all])
              if 0 < y_all[near_all].sum() < near_all.sum() else None)
        atoms = model.split("(")[1].split(",")[0] if "POT" in model else "—"
        out.append({
            "target": label, "atoms": atoms, "model": _short(model), "seed": int(seed),
            "acc": m.acc, "auc": m.auc, "nll": m.nll,
            "acc_balanced": m.acc_balanced, "nll_balanced": m.nll_balanced,
            "n_test_occupied": m.n_occupied, "n_test_free": m.n_free,
            "auc_near": finite_or_none(mn.auc) if mn is not None else None,
            "p_moving": float(p[mov_all].mean()) if mov_all.any() and world is not None else None,
            "n_moving_hits": int(mov_all.sum()),
            "p_vacated": float(p[vac_all].mean()) if vac_all.any() and world is not None
            else None,
            "n_vacated": int(vac_all.sum()),
            "ms_per_map": float(np.median(scores.ms[model])), "n_test": int(y_all.size),
            "n_eval_scans": len(eval_t), "per_scan_auc": scores.per_scan_auc[model]})
    return out


def _short(model: str) -> str:
    """``"POT (town1, window 5)"`` -> ``"POT (window 5)"`` (the atoms have their own column)."""
    if "," in model:
        name, rest = model.split(" (", 1)
        return f"{name} ({rest.split(', ', 1)[1]}"
    return model


def _abhm_window(pts, Xt: np.ndarray, cfg: InstantaneousConfig, seed: int,
                 counts: dict[str, int]) -> tuple[np.ndarray, float]:
    from ..models.abhm import NO_BACKGROUND, AutomorphingHilbertMap, TiledABHM, grouped_params

    # the paper's ABHM: no background; abhm_params name the configs' fields flat
    params = grouped_params(dict(cfg.abhm_params), base=NO_BACKGROUND)
    tile = {k: params.pop(k) for k in ("region_size", "border") if k in params}
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ConvergenceWarning)
        km = TiledABHM(AutomorphingHilbertMap(random_state=seed, **params), random_state=seed,
                       **tile).fit(pts.X, pts.y)
    ms = (time.perf_counter() - t0) * 1e3
    counts["abhm_unconverged"] += sum(issubclass(w.category, ConvergenceWarning) for w in caught)
    return km.predict_proba(Xt)[:, 1], ms


# ---------------------------------------------------------------------- figure
def _plot(path: Path, maps: dict, target, world, cfg: InstantaneousConfig, label: str) -> Path:
    from ..data.raster import raster
    from ..plotting import new_figure

    t = maps["t"]
    scan = target[t]
    cx, cy = scan.origin
    half = cfg.near_radius + 10.0
    bounds = (cx - half, cy - half, cx + half, cy + half)
    pts, shape = raster(bounds, 0.25)
    names = [n for n in ("POT (window)", "RePOT (window)", "BHM (window)", "POT (all scans)")
             if maps.get(n) is not None]
    fig = new_figure(figsize=(3.6 * len(names) + 0.8, 3.9))
    axes = fig.subplots(1, len(names), squeeze=False)
    hits = scan.endpoints()[scan.returned]
    im = None
    for ax, n in zip(axes[0], names, strict=True):
        p = maps[n].predict_proba(pts)[:, 1].reshape(shape)
        im = ax.imshow(p, origin="lower", extent=(bounds[0], bounds[2], bounds[1], bounds[3]),
                       cmap="RdYlBu_r", vmin=0, vmax=1, interpolation="nearest")
        ax.plot(hits[:, 0], hits[:, 1], ".", ms=1.0, color="k", alpha=0.6)
        if world is not None:
            for a in world.agents:
                poly = a.polygon(scan.time)
                if ((poly >= [bounds[0], bounds[1]]) & (poly <= [bounds[2], bounds[3]])).all():
                    c = np.vstack([poly, poly[:1]])
                    ax.plot(c[:, 0], c[:, 1], "-", color="lime", lw=1.0)
        ax.plot([cx], [cy], "^", color="m", ms=5)
        ax.set_xlim(bounds[0], bounds[2])
        ax.set_ylim(bounds[1], bounds[3])
        ax.set_title(n.replace("window", f"window {cfg.window}"), fontsize=9)
        ax.set_xlabel("x [m]")
        ax.set_aspect("equal")
    axes[0][0].set_ylabel("y [m]")
    fig.colorbar(im, ax=axes[0].tolist(), shrink=0.85, label="P(occupied)")
    fig.suptitle(f"{label}, scan {t}, town1 atoms (black: the scan's hits; green: moving "
                 "agents at the scan time; magenta: sensor)", fontsize=9)
    return save_figure(fig, path, dpi=72)


# ---------------------------------------------------------------------- entry point
def run(out: Path, *, tiny: bool = False, seeds=None, data_dir: Path | None = None,
        targets=TARGETS, config: InstantaneousConfig | None = None, **_) -> ExperimentResult:
    """Run the ``instantaneous`` experiment and write its table, JSON and figure into ``out``.

    Parameters
    ----------
    out : Path
        Output folder.
    tiny : bool
        The small configuration :data:`TINY` (seconds) instead of :data:`DEFAULT`.
    seeds : sequence of int, optional
        Split seeds (default: the configuration's).
    data_dir : Path, optional
        Shared data folder (default :func:`shared_data_dir`); the KITTI target is skipped
        when its file is absent there.
    targets : sequence of {"dynamic", "kitti"}
    config : InstantaneousConfig, optional
        Overrides the configuration entirely.

    Returns
    -------
    ExperimentResult
    """
    from .._validation import check_in, check_int

    t_start = time.perf_counter()
    cfg = resolve_config(config, InstantaneousConfig, tiny=tiny, tiny_config=TINY,
                         default_config=DEFAULT, seeds=seeds)
    for name in ("window", "eval_stride", "kitti_stride", "n_target_scans", "n_source_scans"):
        check_int(name, getattr(cfg, name), minimum=1)
    if not cfg.seeds:
        raise ValidationError("seeds must hold at least one seed, got ()")
    if isinstance(targets, str):
        targets = (targets,)
    targets = tuple(check_in("targets", t, TARGETS) for t in targets)
    root = Path(data_dir) if data_dir is not None else shared_data_dir()
    out = Path(out)
    counts = {"repot_fits": 0, "repot_unconverged": 0, "abhm_unconverged": 0,
              "empty_windows": 0}
    raw: list[dict] = []
    skipped: list[str] = []
    files: list[str] = []
    with torch_threads(1):
        dicts = _dictionaries(cfg)
        jobs = []
        if "dynamic" in targets:
            seq, world = _dynamic_target(cfg)
            jobs.append((f"sim town2, {cfg.n_agents} moving agents", seq, world))
        if "kitti" in targets:
            seq, note = _kitti_target(cfg, root)
            if seq is None:
                skipped.append(note)
            else:
                jobs.append(("KITTI 0013 (real)", seq, None))
        for label, seq, world in jobs:
            stride_cfg = cfg if world is not None else replace(cfg, eval_stride=cfg.kitti_stride)
            for k, seed in enumerate(cfg.seeds):
                keep = {} if (k == 0 and world is not None) else None
                log.info("instantaneous: %s, seed %d", label, seed)
                raw += _run_target(label, seq, world, dicts, stride_cfg, seed, counts, keep)
                if keep:
                    fp = _plot(out / "instantaneous.png", keep, seq, world, cfg, label)
                    files.append(str(fp))
    rows = summarise(raw, ("target", "atoms", "model"), VALUES, {"ms_per_map": 1})
    if skipped:
        rows.append({"target": "KITTI 0013 (real)", "atoms": "—",
                     "model": "skipped: data not found", "n_seeds": 0})
    cmd = "potmap experiment instantaneous --out results/" + (" --tiny" if tiny else "")
    notes = (
        f"Instantaneous map at scan t = the {cfg.window} most recent scans (t-{cfg.window - 1}..t)."
        f" Protocol beams (20 % of each scan's beams held out), scored on the held-out beams of "
        f"the current scan at every {cfg.eval_stride}-th scan (KITTI: every {cfg.kitti_stride}-th)"
        f", pooled per seed; mean ± SD over seeds {list(cfg.seeds)}. Atoms from static town1 "
        f"and town2 runs ({cfg.n_source_scans} scans, {cfg.source_model} source kernels). "
        f"'all scans' rows are references without a window. RePOT refines on the window's "
        f"training beams only. 'P(occ) at moving hits': mean predicted occupancy at held-out "
        f"hits on moving agents (higher is better); 'P(occ) where agents were': at held-out free "
        f"points inside a moving agent's outline at an earlier scan but not now (lower is "
        f"better); both simulation only. RePOT EM fits that stopped at n_iter: "
        f"{counts['repot_unconverged']} of {counts['repot_fits']}.")
    return write_outputs(out, "instantaneous", "Instantaneous maps in dynamic scenes", rows,
                         COLUMNS, command=cmd, notes=notes, skipped=skipped, files=files,
                         extra={"runs": raw, "config": asdict(cfg), "counts": counts},
                         seconds=time.perf_counter() - t_start)
