"""Render every table in ``docs/*.md`` from the JSON under ``docs/figures/``.

A table in a document lives between two markers::

    <!-- table: NAME ARG... -->
    | ... rendered rows ... |
    <!-- /table -->

``NAME`` picks a renderer below and the arguments are passed to it. ``python benchmarks/report.py``
rewrites the tables in place; ``--check`` changes nothing and exits 1 when a document's tables
differ from what the renderers make of the JSON, or when a document holds a table outside the
markers (a purely descriptive table without measurements is allowed after a
``<!-- static table -->`` line). ``tests/test_docs.py`` runs the check.

    python benchmarks/report.py [--check] [--docs docs]
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _report_transfer import RENDERERS as TRANSFER_RENDERERS  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
MODELS = ["knn", "octomap", "bhm", "abhm", "pot", "repot-batch", "repot"]
MARK = re.compile(r"^<!-- table: (?P<spec>[^>]*?) -->\s*$")
END = "<!-- /table -->"
STATIC = "<!-- static table -->"


def _load(figures: Path, name: str) -> dict:
    return json.loads((figures / name).read_text())


def _fmt(x, nd: int = 4) -> str:
    if x is None or (isinstance(x, float) and not np.isfinite(x)):
        return "n/a"
    return f"{x:.{nd}f}"


def record_rows(figures: Path) -> list[dict]:
    rows = []
    for f in sorted(figures.glob("record_*.json")):
        rows.extend(json.loads(f.read_text())["rows"])
    return rows


def _cell(rows: list[dict], log: str, model: str, protocol: str) -> dict | None:
    for r in rows:
        if r["dataset"] == log and r["model"] == model and r["protocol"] == protocol:
            return r
    return None


def _logs(rows: list[dict], split: str) -> list[str]:
    seen = []
    for r in rows:
        if r["split"] == split and r["dataset"] not in seen:
            seen.append(r["dataset"])
    return seen


def beats_floor(row: dict, floor: dict) -> bool:
    """AUC at least the floor's and NLL at most the floor's, on the same split."""
    return row["auc"] >= floor["auc"] and row["nll"] <= floor["nll"]


def render_record(figures: Path, protocol: str, split: str, metric: str = "auc-nll") -> list[str]:
    """AUC / NLL (or balanced ACC / NLL) of every model on every log of a split."""
    rows = record_rows(figures)
    logs = _logs(rows, split)
    bal = metric == "balanced"
    head = ("| log | training scans | test-train distance (m) | "
            + " | ".join(MODELS) + " |")
    out = [head, "|" + "---|" * (3 + len(MODELS))]
    for log in logs:
        floor = _cell(rows, log, "knn", protocol)
        any_row = next((_cell(rows, log, m, protocol) for m in MODELS
                        if _cell(rows, log, m, protocol)), None)
        if any_row is None:
            continue
        cells = []
        for m in MODELS:
            r = _cell(rows, log, m, protocol)
            if r is None:
                cells.append("not run")
                continue
            if bal:
                txt = f"{_fmt(r['acc_balanced'], 3)} / {_fmt(r['nll_balanced'], 3)}"
            else:
                txt = f"{_fmt(r['auc'])} / {_fmt(r['nll'], 3)}"
            if m != "knn" and floor is not None and not bal and not beats_floor(r, floor):
                txt += " ▼"
            cells.append(txt)
        out.append(f"| {log} | {any_row['n_train_scans']} | "
                   f"{_fmt(any_row['test_train_distance_median_m'], 3)} | " + " | ".join(cells) + " |")
    return out


def render_record_ece(figures: Path, split: str) -> list[str]:
    """The expected calibration error (15 bins) of every model on every log and protocol of a
    split; ``▲`` marks BHM above 0.02."""
    rows = record_rows(figures)
    out = ["| log | protocol | " + " | ".join(MODELS) + " |", "|" + "---|" * (2 + len(MODELS))]
    for log in _logs(rows, split):
        for p in ("beams", "blocks", "sparse", "forward"):
            cells = []
            for m in MODELS:
                r = _cell(rows, log, m, p)
                if r is None or "ece" not in r:
                    cells.append("not run")
                    continue
                txt = _fmt(r["ece"], 4)
                if m == "bhm" and r["ece"] > 0.02:
                    txt += " ▲"
                cells.append(txt)
            if any(c != "not run" for c in cells):
                out.append(f"| {log} | {p} | " + " | ".join(cells) + " |")
    return out


def render_unknown_bias(figures: Path, name: str = "unknown_space.json") -> list[str]:
    """BHM's AUC / NLL / ECE with the bias fading within 3 m (the default), everywhere, within
    1.5 or 6 m, or without one, on every dev cell (``benchmarks/unknown_space.py``)."""
    return _unknown_table(figures, name, ["knn", "bhm", "bias global", "bias 1.5 m", "bias 6 m",
                                          "no bias"])


def render_unknown_levers(figures: Path, name: str = "unknown_space.json") -> list[str]:
    """The calibration levers: ECE / NLL of each variant, and the oracle temperature."""
    return _unknown_table(figures, name, ["bhm", "discount 1", "discount 4", "prior var 10",
                                          "coarse var 3", "no coarse", "coarse ls 0.5",
                                          "lengthscale 0.15"], oracle=True)


def _unknown_table(figures: Path, name: str, variants: list[str], oracle: bool = False
                   ) -> list[str]:
    d = _load(figures, name)
    rows = d["variants"]
    cells = []
    for r in rows:
        key = (r["dataset"], r["protocol"])
        if key not in cells:
            cells.append(key)
    head = "| log | protocol | " + " | ".join(variants)
    head += " | oracle temperature: k, ECE |" if oracle else " |"
    out = [head, "|" + "---|" * (2 + len(variants) + int(oracle))]
    for log, protocol in cells:
        row = []
        best = None
        for v in variants:
            r = next((x for x in rows if (x["dataset"], x["protocol"], x["model"])
                      == (log, protocol, v)), None)
            if r is None:
                row.append("not run")
                continue
            row.append(f"{_fmt(r['auc'])} / {_fmt(r['nll'], 3)} / {_fmt(r['ece'], 3)}")
            if v == "bhm":
                best = r.get("oracle_temperature")
        line = f"| {log} | {protocol} | " + " | ".join(row)
        if oracle:
            line += (f" | {best['k']:.2f}, {best['ece']:.3f} |" if best else " | n/a |")
        else:
            line += " |"
        out.append(line)
    return out


def render_unknown_far(figures: Path, name: str = "unknown_space.json") -> list[str]:
    """P(occupied) and its std 10 m outside the hits' extent (4 sides) and 500 m away."""
    d = _load(figures, name)
    out = ["| log | bias | P at 10 m | std at 10 m | P at 500 m | std at 500 m |",
           "|---|---|---|---|---|---|"]
    for log, per in d["far"].items():
        for label, f in per.items():
            out.append(f"| {log} | {label} | {min(f['p_10m']):.3f}-{max(f['p_10m']):.3f} | "
                       f"{min(f['std_10m']):.3f}-{max(f['std_10m']):.3f} | "
                       f"{min(f['p_500m']):.3f}-{max(f['p_500m']):.3f} | "
                       f"{min(f['std_500m']):.3f}-{max(f['std_500m']):.3f} |")
    return out


def render_no_return_speed(figures: Path, name: str = "no_return_speed.json") -> list[str]:
    """Points and fit time per scan with the no-return cap and to the sensor's range."""
    d = _load(figures, name)
    out = ["| log | split | points per scan, cap | ms per scan, cap | points per scan, max range "
           "| ms per scan, max range |", "|---|---|---|---|---|---|"]
    for r in d["rows"]:
        a, b = r["cap (default)"], r["max range"]
        out.append(f"| {r['dataset']} | {r['split']} | {a['points_per_scan']:,.0f} | "
                   f"{a['ms_per_scan_best']:.2f} | {b['points_per_scan']:,.0f} | "
                   f"{b['ms_per_scan_best']:.2f} |")
    return out


def render_floor(figures: Path) -> list[str]:
    """For each model and protocol: on how many logs it beats the floor (AUC and NLL)."""
    rows = record_rows(figures)
    protocols = ["beams", "blocks", "sparse", "forward"]
    out = ["| model | split | " + " | ".join(protocols) + " |",
           "|" + "---|" * (2 + len(protocols))]
    for m in MODELS[1:]:
        for split in ("dev", "test"):
            cells = []
            for p in protocols:
                n = k = 0
                for log in _logs(rows, split):
                    r, f = _cell(rows, log, m, p), _cell(rows, log, "knn", p)
                    if r is None or f is None:
                        continue
                    n += 1
                    k += beats_floor(r, f)
                cells.append(f"{k} of {n}" if n else "not run")
            out.append(f"| {m} | {split} | " + " | ".join(cells) + " |")
    return out


def render_record_time(figures: Path, protocol: str = "beams") -> list[str]:
    """Fit time per training scan (mean, ms) and query time of every model on every log."""
    rows = record_rows(figures)
    out = ["| log | split | " + " | ".join(f"{m} ms/scan" for m in MODELS) + " | bhm µs/query |",
           "|" + "---|" * (3 + len(MODELS))]
    for split in ("dev", "test"):
        for log in _logs(rows, split):
            cells = []
            for m in MODELS:
                r = _cell(rows, log, m, protocol)
                cells.append("not run" if r is None else _fmt(r["fit_ms_per_scan"], 1))
            b = _cell(rows, log, "bhm", protocol)
            q = "n/a" if b is None else _fmt(b["query_us_per_point"], 2)
            out.append(f"| {log} | {split} | " + " | ".join(cells) + f" | {q} |")
    return out


def render_distance(figures: Path) -> list[str]:
    """Median test-train distance of each protocol, per log."""
    rows = record_rows(figures)
    protocols = ["beams", "blocks", "sparse", "forward"]
    out = ["| log | split | " + " | ".join(protocols) + " | forward / beams |",
           "|" + "---|" * (3 + len(protocols))]
    for split in ("dev", "test"):
        for log in _logs(rows, split):
            d = {}
            for p in protocols:
                r = _cell(rows, log, "knn", p)
                d[p] = None if r is None else r["test_train_distance_median_m"]
            ratio = (d["forward"] / d["beams"]) if d["forward"] and d["beams"] else None
            out.append(f"| {log} | {split} | " + " | ".join(_fmt(d[p], 3) for p in protocols)
                       + f" | {_fmt(ratio, 1)} |")
    return out


def render_bhm_octomap(figures: Path, name: str = "bhm_vs_octomap.json") -> list[str]:
    d = _load(figures, name)
    out = ["| dataset | seed | model | AUC | NLL | ACC | fit ms/scan (median) | query µs/point "
           "| test points |", "|---|---|---|---|---|---|---|---|---|"]
    for r in d["rows"]:
        out.append(f"| {r['dataset']} | {r['seed']} | {r['model']} | {_fmt(r['auc'])} | "
                   f"{_fmt(r['nll'])} | {_fmt(r['acc'])} | {_fmt(r['fit_ms_per_scan_median'], 2)} "
                   f"| {_fmt(r['query_us_per_point'], 2)} | {r['n_test']} |")
    return out


def render_abhm_seeds(figures: Path) -> list[str]:
    rows = []
    for f in sorted(figures.glob("abhm_seed*.json")):
        rows.extend(json.loads(f.read_text())["rows"])
    out = ["| region | model | kernels | AUC (mean ± SD over seeds) | NLL (mean) | seeds |",
           "|---|---|---|---|---|---|"]
    groups: dict = {}
    for r in rows:
        groups.setdefault((r["dataset"], r["model"]), []).append(r)
    for (ds, m), rs in groups.items():
        auc = np.array([r["auc"] for r in rs])
        sd = auc.std(ddof=1) if auc.size > 1 else float("nan")
        out.append(f"| {ds} | {m} | {int(np.mean([r['kernels'] for r in rs])):,} | "
                   f"{auc.mean():.5f} ± {_fmt(sd, 5)} | {np.mean([r['nll'] for r in rs]):.4f} | "
                   f"{len(rs)} |")
    return out


def render_pot_speed(figures: Path) -> list[str]:
    d = _load(figures, "pot_speed.json")["speed"]
    out = ["| pipeline | ms/scan (median) | ms/scan (mean) | ranking ms | HQ transport ms | "
           "HQ solves converged |", "|---|---|---|---|---|---|"]
    for name, r in d.items():
        if not isinstance(r, dict) or "ms_per_scan" not in r:
            continue
        st = r.get("stage_ms_per_scan", {})
        out.append(f"| {name} | {_fmt(r['ms_per_scan'], 1)} | {_fmt(r.get('ms_per_scan_mean'), 1)} "
                   f"| {_fmt(st.get('rank'), 1)} | {_fmt(st.get('hq'), 1)} | "
                   f"{_fmt(r.get('hq_converged_fraction'), 3)} |")
    return out


def render_pot_transfer(figures: Path) -> list[str]:
    d = _load(figures, "pot_transfer.json")
    out = ["| transfer | model | AUC | NLL | adaptation ms/scan | fit ms/scan |",
           "|---|---|---|---|---|---|"]
    for m, r in d["quality"].items():
        if isinstance(r, dict) and "auc" in r:
            out.append(f"| {d['source']} -> {d['target']} | {m} | {_fmt(r['auc'])} | "
                       f"{_fmt(r['nll'])} | {_fmt(r.get('adapt_ms_per_scan'), 1)} | "
                       f"{_fmt(r.get('fit_ms_per_scan'), 1)} |")
    for tgt, r in d["real"].items():
        if isinstance(r, dict) and "pot_auc" in r:
            src = "freiburg-079"
            out.append(f"| {src} -> {tgt} | pot | {_fmt(r['pot_auc'])} | n/a | "
                       f"{_fmt(r['adapt_ms_per_scan'], 1)} | n/a |")
            out.append(f"| {src} -> {tgt} | repot | {_fmt(r['repot_auc'])} | "
                       f"{_fmt(r['repot_nll'])} | {_fmt(r['adapt_ms_per_scan'], 1)} | "
                       f"{_fmt(r['repot_fit_ms_per_scan'], 1)} |")
            out.append(f"| {src} -> {tgt} | bhm (target) | {_fmt(r['bhm_auc'])} | "
                       f"{_fmt(r['bhm_nll'])} | n/a | {_fmt(r['bhm_fit_ms_per_scan'], 1)} |")
    return out


ABHM_LABELS = {"bhm": "BHM", "abhm": "ABHM plug-in", "abhm-mc": "ABHM MC",
               "abhm-tiled": "ABHM tiled (20 m tiles), plug-in"}


def _abhm_rows(figures: Path) -> list[dict]:
    rows = []
    for f in sorted(figures.glob("abhm_seed*.json")):
        d = json.loads(f.read_text())
        rows.extend(dict(r, seed=d["seed"]) for r in d["rows"])
    return rows


def _mean_sd(xs, nd: int) -> str:
    a = np.asarray(xs, dtype=float)
    if a.size < 2:
        return _fmt(float(a.mean()), nd)
    return f"{a.mean():.{nd}f} ± {a.std(ddof=1):.{nd}f}"


def render_abhm_summary(figures: Path) -> list[str]:
    """ABHM against BHM per region: means ± SD over the ``abhm_seed*.json`` files, and the
    ratios to BHM's means on the same seeds (the targets: NLL below BHM's, kernels <= 1/4 of
    BHM's, AUC >= BHM's)."""
    rows = _abhm_rows(figures)
    groups: dict = {}
    for r in rows:
        groups.setdefault((r["dataset"], r["model"]), []).append(r)
    out = ["| region | model | seeds | kernels (mean) | kernels / BHM | AUC (mean ± SD) "
           "| AUC − BHM | NLL (mean ± SD) | NLL / BHM | fit s (mean) |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    for (ds, m), rs in groups.items():
        seeds = {r["seed"] for r in rs}
        b = [r for r in groups.get((ds, "bhm"), []) if r["seed"] in seeds] or None
        k = float(np.mean([r["kernels"] for r in rs]))
        auc = float(np.mean([r["auc"] for r in rs]))
        nll = float(np.mean([r["nll"] for r in rs]))
        if m == "bhm" or b is None:
            kr = dauc = rnll = "—"
        else:
            bk = np.mean([r["kernels"] for r in b])
            kr = f"{100 * k / bk:.1f} %"
            dauc = f"{auc - np.mean([r['auc'] for r in b]):+.5f}"
            rnll = f"{nll / np.mean([r['nll'] for r in b]):.3f}"
        fit = "same fit as plug-in" if m == "abhm-mc" else _fmt(
            float(np.mean([r["fit_s"] for r in rs])), 1)
        out.append(f"| {ds} | {ABHM_LABELS.get(m, m)} | {len(rs)} | {k:,.0f} | {kr} | "
                   f"{_mean_sd([r['auc'] for r in rs], 5)} | {dauc} | "
                   f"{_mean_sd([r['nll'] for r in rs], 4)} | {rnll} | {fit} |")
    return out


def render_abhm_per_seed(figures: Path) -> list[str]:
    """AUC / NLL of every model on every region and seed."""
    rows = _abhm_rows(figures)
    models = [m for m in ABHM_LABELS if any(r["model"] == m for r in rows)]
    out = ["| region | seed | " + " | ".join(f"{ABHM_LABELS[m]} AUC / NLL" for m in models) + " |",
           "|" + "---|" * (2 + len(models))]
    keys = []
    for r in rows:
        if (r["dataset"], r["seed"]) not in keys:
            keys.append((r["dataset"], r["seed"]))
    for ds, seed in sorted(keys, key=lambda k: ([x[0] for x in keys].index(k[0]), k[1])):
        cells = []
        for m in models:
            r = next((r for r in rows if (r["dataset"], r["seed"], r["model"]) == (ds, seed, m)),
                     None)
            cells.append("not run" if r is None else f"{_fmt(r['auc'], 5)} / {_fmt(r['nll'], 3)}")
        out.append(f"| {ds} | {seed} | " + " | ".join(cells) + " |")
    return out


def render_abhm_timing(figures: Path) -> list[str]:
    """The ``timing`` entry of the ``abhm_seed*.json`` files that have one."""
    out = ["| seed | region | training points | kernels | S | steps | converged | fit s "
           "(target <= 60) | pairs / point | ELBO step, sparse (ms) | ELBO step, dense (s) "
           "| dense / sparse |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for f in sorted(figures.glob("abhm_seed*.json")):
        d = json.loads(f.read_text())
        t = d.get("timing")
        if not t:
            continue
        out.append(f"| {d['seed']} | {t['dataset']} | {t['n_points']:,} | {t['kernels']:,} | "
                   f"{t['samples']} | {t['steps']} | {'yes' if t['converged'] else 'no'} | "
                   f"{_fmt(t['fit_s'], 1)} | {_fmt(t['pairs_per_point'], 1)} | "
                   f"{_fmt(1e3 * t['step_sparse_s'], 1)} | {_fmt(t['step_dense_s'], 1)} | "
                   f"{_fmt(t['dense_over_sparse'], 0)} |")
    return out


def _rest_ms(st: dict) -> float:
    return sum(v for k, v in st.items() if k not in ("rank", "hq"))


def render_pot_speed_authors(figures: Path) -> list[str]:
    """The pipelines of ``pot_speed.json`` at the authors' eps and tolerance."""
    d = _load(figures, "pot_speed.json")["speed"]
    a = d["authors_settings"]
    pm = a["potmap"]["ms_per_scan"]
    names = {"potmap": "potmap",
             "pot_library": 'POT library, `method="sinkhorn"` (Sinkhorn-Knopp, POT 2020 default)',
             "pot_library_sinkhorn_log": "POT library, `ot.da.SinkhornTransport` as the authors "
                                          "call it (installed POT: `sinkhorn_log`)"}
    out = ["| pipeline (authors' eps and tolerance) | scans | ms/scan (median) | ranking ms "
           "| HQ transport ms | other stages ms | HQ solves converged | HQ max marginal L1 error "
           "| potmap speed-up | same choices as potmap |", "|---|---|---|---|---|---|---|---|---|---|"]
    for key, label in names.items():
        r = a.get(key)
        if not isinstance(r, dict):
            continue
        st = r.get("stage_ms_per_scan", {})
        same = r.get("same_choices_as_potmap")
        ratio = "—" if key == "potmap" else f"{r['ms_per_scan'] / pm:.1f}x"
        same = "—" if same is None else f"{100 * same:.1f} %"
        out.append(f"| {label} | {r['n_scans']} | {_fmt(r['ms_per_scan'], 1)} | "
                   f"{_fmt(st.get('rank'), 1)} | {_fmt(st.get('hq'), 1)} | "
                   f"{_fmt(_rest_ms(st), 1)} | {100 * r['hq_converged_fraction']:.1f} % | "
                   f"{_fmt(r['hq_max_marginal_error'], 4)} | "
                   f"{ratio} | {same} |")
    return out


def render_pot_targets(figures: Path) -> list[str]:
    """The targets for POT / RePOT, judged on ``pot_speed.json`` and
    ``pot_transfer.json`` (the same checks ``benchmarks/pot_transfer.py`` prints)."""
    sp = _load(figures, "pot_speed.json")["speed"]
    tr = _load(figures, "pot_transfer.json")
    q, real, mem = tr["quality"], tr.get("real", {}), tr.get("memory")

    def met(ok: bool) -> str:
        return "met" if ok else "**not met**"

    full = sp["potmap_full_ranking"]
    n_sectors = full["n_scans"] * sp["settings"]["n_sectors"]
    out = ["| figure | value | target | |", "|---|---|---|---|"]
    v = sp["potmap"]["ms_per_scan"]
    out.append(f"| adaptation ms/scan, potmap defaults (median of {sp['potmap']['n_scans']} "
               f"scans, {sp['potmap']['config']}) | {_fmt(v, 1)} | <= 100 | {met(v <= 100)} |")
    out.append(f"| successive halving: same atom and rotation as the full ranking "
               f"(`rank_keep=None`) | {100 * full['same_choices_as_halving']:.1f} % of "
               f"{n_sectors} sectors | | |")
    for key, label in (("speedup_vs_pot_library_sinkhorn_log",
                        "speed-up at the authors' eps and tolerance, against "
                        "`ot.da.SinkhornTransport` as the authors call it (`sinkhorn_log`)"),
                       ("speedup_vs_pot_library",
                        "the same against plain Sinkhorn-Knopp (`method=\"sinkhorn\"`)")):
        out.append(f"| {label} | {sp[key]:.1f}x | >= 20x | {met(sp[key] >= 20)} |")
    out.append(f"| {tr['source']} -> {tr['target']}: POT AUC | {_fmt(q['pot']['auc'])} | >= 0.92 "
               f"| {met(q['pot']['auc'] >= 0.92)} |")
    out.append(f"| {tr['source']} -> {tr['target']}: RePOT AUC | {_fmt(q['repot']['auc'])} | "
               f">= 0.98 | {met(q['repot']['auc'] >= 0.98)} |")
    b = q["bhm"]["auc"]
    for key, label in (("repot", "RePOT"), ("repot_fill", "RePOT + fill (`fill_spacing=1.0`)")):
        if key in q:
            out.append(f"| {tr['source']} -> {tr['target']}: {label} / BHM (target, defaults) AUC "
                       f"| {_fmt(q[key]['auc'], 5)} / {_fmt(b, 5)} | RePOT >= BHM | "
                       f"{met(q[key]['auc'] >= b)} |")
    for tgt, r in real.items():
        if isinstance(r, dict) and "repot_auc" in r:
            out.append(f"| freiburg-079 -> {tgt}: RePOT / BHM (target) AUC | "
                       f"{_fmt(r['repot_auc'], 5)} / {_fmt(r['bhm_auc'], 5)} | RePOT >= BHM | "
                       f"{met(r['repot_auc'] >= r['bhm_auc'])} |")
    if mem:
        out.append(f"| peak RSS of a {mem['n_scans']:,}-scan target transfer ({mem['n_kernels']:,} "
                   f"fused kernels, {_fmt(mem['adapt_ms_per_scan'], 1)} ms/scan) | "
                   f"{mem['peak_rss_mb']:.0f} MB | < 2048 MB | {met(mem['peak_rss_mb'] < 2048)} |")
    return out


def render_bhm_basis(figures: Path, log: str, name: str = "bhm_basis_dev.json") -> list[str]:
    """BHM's basis ablation on one log: AUC / NLL per variant and protocol, ▼ where the
    variant does not beat the kNN floor (``benchmarks/bhm_basis.py``)."""
    rows = [r for r in _load(figures, name)["rows"] if r["dataset"] == log]
    protocols = [p for p in ("beams", "blocks", "sparse", "forward")
                 if any(r["protocol"] == p for r in rows)]
    variants = list(dict.fromkeys(r["variant"] for r in rows))
    cell = {(r["variant"], r["protocol"]): r for r in rows}
    out = ["| variant | " + " | ".join(protocols) + " |", "|" + "---|" * (1 + len(protocols))]
    for v in variants:
        cells = [_floor_cell(cell.get((v, p)), cell.get(("knn floor", p)), v) for p in protocols]
        out.append(f"| {v} | " + " | ".join(cells) + " |")
    return out


def _floor_cell(r: dict | None, floor: dict | None, variant: str) -> str:
    """``AUC / NLL``, with ▼ where ``r`` does not beat the floor; ``not run`` without a row."""
    if r is None:
        return "not run"
    txt = f"{_fmt(r['auc'])} / {_fmt(r['nll'], 3)}"
    if variant != "knn floor" and floor is not None and not beats_floor(r, floor):
        txt += " ▼"
    return txt


def render_abhm_basis(figures: Path, name: str) -> list[str]:
    """ABHM's ablation (``benchmarks/abhm_basis.py``): per log and protocol, AUC / NLL of the
    floor, BHM and every ABHM variant (▼: below the floor; ◇: below BHM in AUC or NLL), then
    the fit time per scan and its ratio to BHM's in the same run."""
    rows = _load(figures, name)["rows"]
    variants = list(dict.fromkeys(r["variant"] for r in rows))
    cells = [(d, p) for d in dict.fromkeys(r["dataset"] for r in rows)
             for p in ("beams", "blocks", "sparse", "forward")
             if any(r["dataset"] == d and r["protocol"] == p for r in rows)]
    cell = {(r["dataset"], r["protocol"], r["variant"]): r for r in rows}
    out = ["| log | protocol | " + " | ".join(variants) + " |",
           "|" + "---|" * (2 + len(variants))]
    for d, p in cells:
        f, b = cell.get((d, p, "knn floor")), cell.get((d, p, "bhm"))
        txt = []
        for v in variants:
            r = cell.get((d, p, v))
            t = _floor_cell(r, f, v)
            if r is None:
                txt.append(t)
                continue
            if v.startswith("abhm") and b is not None and not beats_floor(r, b):
                t += " ◇"
            if v not in ("knn floor", "bhm") and b is not None:
                t += f" ({_fmt(r['fit_ms_per_scan'], 0)} ms, {r['fit_ms_per_scan'] / b['fit_ms_per_scan']:.0f}x)"
            elif v == "bhm":
                t += f" ({_fmt(r['fit_ms_per_scan'], 0)} ms)"
            txt.append(t)
        out.append(f"| {d} | {p} | " + " | ".join(txt) + " |")
    return out


ONLINE_LABELS = {
    "knn": "kNN floor", "bhm": "BHM (defaults)", "bhm_bias": "BHM at RePOT's `prior_var=10` (RePOT without transport)",
    "pot": "POT", "repot": "RePOT (online)", "abhm": "ABHM", "repot_batch": "RePOT batch",
    "pot_half_cell": "POT, fusion cell half the spacing (before)",
    "pot_cal_walls": "POT, `calibrate=\"walls\"`", "pot_cal_self": "POT, `calibrate=\"self\"`",
    "repot_every_scan": "RePOT (online), every scan at full size",
    "pot_keyframes": "POT, `keyframe_novelty=0.5`"}


def render_pot_online(figures: Path, log: str) -> list[str]:
    """AUC / NLL per protocol and time per scan of every model on one log (``pot_online.json``)."""
    d = _load(figures, "pot_online.json")["online"][log]
    rows = list(dict.fromkeys(k for proto in d.values() for k in proto))
    out = ["| model | beams AUC / NLL | sparse AUC / NLL | forward AUC / NLL | "
           "beams fit ms/scan (mean) | beams adaptation ms/scan (median / mean) | "
           "scans transported |", "|---|---|---|---|---|---|---|"]
    for row in rows:
        cells = []
        for proto in ("beams", "sparse", "forward"):
            r = d[proto].get(row)
            cells.append(f"{_fmt(r['auc'])} / {_fmt(r['nll'])}" if r else "not run")
        b = d["beams"].get(row) or d["sparse"].get(row)
        adapt = ("n/a" if b.get("adapt_ms_per_scan") is None else
                 f"{_fmt(b['adapt_ms_per_scan'], 1)} / {_fmt(b['adapt_ms_per_scan_mean'], 1)}")
        ntr = "" if b.get("n_transported_scans") is None else str(b["n_transported_scans"])
        out.append(f"| {ONLINE_LABELS.get(row, row)} | {' | '.join(cells)} | "
                   f"{_fmt(b['fit_ms_per_scan'], 1)} | {adapt} | {ntr} |")
    return out


def render_pot_fusion(figures: Path) -> list[str]:
    """The fusion toy: 30 jittered copies of one scan against one, per fusion cell."""
    f = _load(figures, "pot_online.json")["fusion"]
    out = ["| fusion cell | wall logit, 30 scans / 1 | free logit, 30 scans / 1 | kernels, 1 scan "
           "| kernels, 30 scans |", "|---|---|---|---|---|"]
    for k, label in (("half_spacing", "half the source spacing (before)"),
                     ("spacing", "the source spacing (now)")):
        r = f[k]
        out.append(f"| {r['delta_m']:.2f} m, {label} | {r['wall_logit_ratio']:.2f} | "
                   f"{r['free_logit_ratio']:.2f} | {r['n_kernels_one']} | {r['n_kernels_many']} |")
    return out


def render_pot_online_targets(figures: Path) -> list[str]:
    """Online RePOT's targets, judged on ``pot_online.json`` (side by side in one run)."""
    on = _load(figures, "pot_online.json")["online"]

    def met(ok: bool) -> str:
        return "met" if ok else "**not met**"

    out = ["| log (split) | figure | value | target | |", "|---|---|---|---|---|"]
    for log in ("csail", "freiburg-101"):
        d = on.get(log)
        if not d or "skipped" in d:
            continue
        lab = f"{log} ({on['split'][log]})"
        b = d["beams"]
        bh = b["bhm"]["fit_ms_per_scan"]
        for row, key, what in (("pot", "adapt_ms_per_scan_mean", "POT adaptation (mean)"),
                               ("pot", "adapt_ms_per_scan", "POT adaptation (median)"),
                               ("repot", "fit_ms_per_scan", "online RePOT, transport + update")):
            v = b[row][key]
            out.append(f"| {lab} | {what} / BHM fit, ms per scan | {_fmt(v, 1)} / {_fmt(bh, 1)}"
                       f" = {v / bh:.1f}x | <= 5x | {met(v <= 5 * bh)} |")
        for proto in ("beams", "sparse", "forward"):
            q = d[proto]
            rivals = ["bhm", "knn"] + (["abhm"] if proto == "beams" else [])
            for metric, better in (("auc", lambda a, b: a >= b), ("nll", lambda a, b: a <= b)):
                vals = " / ".join(_fmt(q[k][metric]) for k in ["repot", *rivals])
                ok = all(better(q["repot"][metric], q[k][metric]) for k in rivals)
                sign = ">=" if metric == "auc" else "<="
                out.append(f"| {lab} | {proto} {metric.upper()}: RePOT / {' / '.join(rivals)} | "
                           f"{vals} | RePOT {sign} all | {met(ok)} |")
        p = b["pot"]
        out.append(f"| {lab} | beams: POT NLL / BHM NLL | {_fmt(p['nll'])} / "
                   f"{_fmt(b['bhm']['nll'])} | POT <= BHM | {met(p['nll'] <= b['bhm']['nll'])} |")
        if "pot_half_cell" in b:
            old = b["pot_half_cell"]["auc"]
            out.append(f"| {lab} | beams: POT AUC now / before (half-spacing fusion cell) | "
                       f"{_fmt(p['auc'])} / {_fmt(old)} | not lower | {met(p['auc'] >= old)} |")
    return out


def render_rank_reuse(figures: Path) -> list[str]:
    """Incremental ranking against the full ranking (``rank_reuse.json``)."""
    d = _load(figures, "rank_reuse.json")
    out = ["| log (split) | ranking | AUC / NLL | ranking ms/scan | adaptation ms/scan (median) "
           "| choices equal to the full ranking's | kept from the previous scan "
           "| full / re-scored / fell back on degradation |", "|---|---|---|---|---|---|---|---|"]
    for log, r in d["logs"].items():
        for name, v in r["variants"].items():
            st = v["ranking_stats"]
            out.append(f"| {log} ({r['split']}) | {name} | {_fmt(v['auc'])} / {_fmt(v['nll'])} | "
                       f"{_fmt(v['rank_ms_per_scan'], 1)} | {_fmt(v['adapt_ms_per_scan'], 1)} | "
                       f"{100 * v['agreement_with_full']:.1f}% | {100 * v['persistence']:.1f}% | "
                       f"{st['full']} / {st['reused']} / {st['degraded']} |")
    return out


def render_record_seeds(figures: Path, log: str, protocol: str) -> list[str]:
    """One cell of the table of record over seeds: seed 0 from the record, others from
    ``seeds_*.json`` (written by ``record.py --seed N``), and ABHM's lead over BHM."""
    rows = [r for r in record_rows(figures) if r.get("seed", 0) == 0]
    for f in sorted(figures.glob("seeds_*.json")):
        rows.extend(json.loads(f.read_text())["rows"])
    seeds = sorted({r["seed"] for r in rows if r["dataset"] == log and r["protocol"] == protocol})
    out = ["| seed | knn | bhm | abhm | abhm - bhm (AUC) | abhm - bhm (NLL) |",
           "|---|---|---|---|---|---|"]
    leads = []
    for seed in seeds:
        c = {m: next((r for r in rows if r["dataset"] == log and r["protocol"] == protocol
                      and r["model"] == m and r["seed"] == seed), None)
             for m in ("knn", "bhm", "abhm")}
        txt = [f"{_fmt(c[m]['auc'])} / {_fmt(c[m]['nll'])}" if c[m] else "not run"
               for m in ("knn", "bhm", "abhm")]
        if c["bhm"] and c["abhm"]:
            leads.append((c["abhm"]["auc"] - c["bhm"]["auc"], c["abhm"]["nll"] - c["bhm"]["nll"]))
            txt += [f"{leads[-1][0]:+.5f}", f"{leads[-1][1]:+.5f}"]
        else:
            txt += ["", ""]
        out.append(f"| {seed} | " + " | ".join(txt) + " |")
    if leads:
        a, n = np.mean(leads, axis=0)
        out.append(f"| mean of {len(leads)} | | | | {a:+.5f} | {n:+.5f} |")
    return out


def render_scan_points(figures: Path, name: str = "scan_points.json") -> list[str]:
    """Labelled points per scan and the share from beams without a return, per log."""
    d = _load(figures, name)
    out = ["| log | split | beams per scan | beams without a return (mean over scans) | "
           "labelled points per scan (median) | points from beams without a return (of all) |",
           "|---|---|---|---|---|---|"]
    for r in d["rows"]:
        out.append(f"| {r['dataset']} | {r['split']} | {r['beams_per_scan']:.0f} | "
                   f"{100 * r['no_return_beam_fraction']:.1f} % | "
                   f"{r['points_per_scan_median']:,.0f} | "
                   f"{100 * r['points_from_no_return_fraction']:.1f} % |")
    return out


def render_displacement_error(figures: Path, name: str = "displacement_error.json") -> list[str]:
    """Hinge displacement error under known rigid motions, per coupling eps
    (``benchmarks/displacement_error.py``)."""
    d = _load(figures, name)
    out = ["| log (median kernel lengthscale) | coupling eps | eps of the hit couplings, m^2: "
           "median (10-90 %) | RMS error, median / 90 % (m) | wall hinges: median / 90 % (m) "
           "| hinges kept | pairs converged | s per pair |", "|---|---|---|---|---|---|---|---|"]
    for log, r in d["logs"].items():
        for label, v in r["variants"].items():
            e = v["hit_eps_m2"]
            eps = (f"{e['median']:.3f} ({e['q10']:.3f}-{e['q90']:.3f})" if e["q90"] > e["q10"]
                   else f"{e['median']:.4f}")
            out.append(f"| {log} ({r['median_lengthscale_m']:.3f} m) | {label} | {eps} | "
                       f"{_fmt(v['rms_median_m'], 3)} / {_fmt(v['rms_q90_m'], 3)} | "
                       f"{_fmt(v['wall_rms_median_m'], 3)} / {_fmt(v['wall_rms_q90_m'], 3)} | "
                       f"{100 * v['kept_fraction']:.0f} % | "
                       f"{100 * v['converged_fraction']:.0f} % | "
                       f"{_fmt(v['s_per_pair_median'], 2)} |")
    return out


RENDERERS = {
    "record": render_record, "record-floor": render_floor, "record-time": render_record_time,
    "record-distance": render_distance, "bhm-octomap": render_bhm_octomap,
    "abhm-seeds": render_abhm_seeds, "pot-speed": render_pot_speed,
    "pot-transfer": render_pot_transfer, "abhm-summary": render_abhm_summary,
    "abhm-per-seed": render_abhm_per_seed, "abhm-timing": render_abhm_timing,
    "pot-speed-authors": render_pot_speed_authors, "pot-targets": render_pot_targets,
    "bhm-basis": render_bhm_basis, "abhm-basis": render_abhm_basis,
    "pot-online": render_pot_online, "pot-fusion": render_pot_fusion,
    "pot-online-targets": render_pot_online_targets, "rank-reuse": render_rank_reuse,
    "record-seeds": render_record_seeds, "record-ece": render_record_ece,
    "scan-points": render_scan_points, "unknown-bias": render_unknown_bias,
    "unknown-levers": render_unknown_levers, "unknown-far": render_unknown_far,
    "no-return-speed": render_no_return_speed, "displacement-error": render_displacement_error,
    **TRANSFER_RENDERERS,
}


def render_document(text: str, figures: Path, name: str = "") -> tuple[str, list[str]]:
    """``text`` with every marked table re-rendered, and the problems found (unknown
    renderers, unterminated markers, tables outside markers)."""
    lines = text.split("\n")
    out, problems = [], []
    i = 0
    static = False
    while i < len(lines):
        line = lines[i]
        m = MARK.match(line)
        if m:
            spec = m.group("spec").split()
            j = i + 1
            while j < len(lines) and lines[j].strip() != END:
                j += 1
            if j == len(lines):
                problems.append(f"{name}:{i + 1}: marker without {END}")
                out.extend(lines[i:])
                break
            fn = RENDERERS.get(spec[0])
            if fn is None:
                problems.append(f"{name}:{i + 1}: unknown table {spec[0]!r}")
                out.extend(lines[i:j + 1])
            else:
                out.append(line)
                out.extend(fn(figures, *spec[1:]))
                out.append(END)
            i = j + 1
            continue
        if line.startswith("|"):
            if not (i > 0 and lines[i - 1].startswith("|")):
                prev = next((x for x in reversed(lines[:i]) if x.strip()), "")
                static = prev.strip() == STATIC
                if not static:
                    problems.append(
                        f"{name}:{i + 1}: a table outside the markers: {line[:60]}")
        out.append(line)
        i += 1
    return "\n".join(out), problems


def check(docs: Path, figures: Path) -> list[str]:
    """Every drift or problem in ``docs/*.md`` (empty when the documents are up to date)."""
    problems = []
    for path in sorted(docs.glob("*.md")):
        text = path.read_text()
        new, probs = render_document(text, figures, path.name)
        problems.extend(probs)
        if new != text:
            problems.append(f"{path.name}: its tables differ from what "
                            "`python benchmarks/report.py` renders from docs/figures/")
    return problems


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--check", action="store_true", help="change nothing; exit 1 on drift")
    ap.add_argument("--docs", type=Path, default=ROOT / "docs")
    args = ap.parse_args(argv)
    figures = args.docs / "figures"
    if args.check:
        problems = check(args.docs, figures)
        for p in problems:
            print(p, file=sys.stderr)
        print(f"{len(problems)} problem(s)")
        return 1 if problems else 0
    for path in sorted(args.docs.glob("*.md")):
        text = path.read_text()
        new, probs = render_document(text, figures, path.name)
        for p in probs:
            print(p, file=sys.stderr)
        if new != text:
            path.write_text(new)
            print(f"rendered {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
