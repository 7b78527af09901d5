"""Renderers of ``benchmarks/transfer_curve.py``'s figures (``transfer_curve_<split>.json``),
used by ``benchmarks/report.py``: where transfer pays, per log, and its targets."""

from __future__ import annotations

import json
from pathlib import Path

LABELS = {"knn": "kNN floor", "bhm": "BHM (= RePOT without transport)", "repot": "RePOT",
          "repot-lattice": "RePOT, lattice projection", "pot": "POT", "abhm": "ABHM"}
ORDER = ["knn", "bhm", "repot", "repot-lattice", "pot", "abhm"]


def _load(figures: Path, name: str) -> dict:
    return json.loads((figures / name).read_text())


def _doc(figures: Path, split: str) -> dict:
    return _load(figures, f"transfer_curve_{split}.json")


def _f(x, nd: int = 3) -> str:
    return "n/a" if x is None else f"{x:.{nd}f}"


def _ms(x) -> str:
    return "" if x is None else f"{x:.0f}"


def _rows(doc: dict) -> list[dict]:
    return [r for r in doc["rows"] if r["model"] in ORDER]


def _logs(rows: list[dict]) -> list[str]:
    return list(dict.fromkeys(r["dataset"] for r in rows))


def _get(rows, log, model, regime, value=0):
    for r in rows:
        if (r["dataset"], r["model"], r["regime"], r["value"]) == (log, model, regime, value):
            return r
    return None


def _model_table(doc: dict, head: list[str], cells_of) -> list[str]:
    """One row per log and model: ``cells_of(rows, log, model)`` gives its cells, or None
    where the model was not run on that log."""
    rows = _rows(doc)
    out = ["| log | model | " + " | ".join(head) + " |", "|---|---|" + "---|" * len(head)]
    for log in _logs(rows):
        for m in ORDER:
            cells = cells_of(rows, log, m)
            if cells is not None:
                out.append(f"| {log} | {LABELS[m]} | " + " | ".join(cells) + " |")
    return out


def render_transfer_cold(figures: Path, split: str) -> list[str]:
    """AUC / NLL after 1, 2, 4, ... scans seen (each on the next scans), every log and model."""
    doc = _doc(figures, split)

    def cells(rows, log, m):
        r = _get(rows, log, m, "forward")
        return None if r is None else [f"{_f(c['auc'])} / {_f(c['nll'])}"
                                       for c in r["per_checkpoint"]]

    return _model_table(doc, [f"{a} scan{'s' if a > 1 else ''}" for a in doc["at"]], cells)


def render_transfer_sparse(figures: Path, split: str) -> list[str]:
    """AUC / NLL keeping 1 of 32 and 1 of 64 beams."""
    doc = _doc(figures, split)
    ks = doc["keep_every"]

    def cells(rows, log, m):
        rs = [_get(rows, log, m, "sparse", k) for k in ks]
        if all(r is None for r in rs):
            return None
        return ["not run" if r is None else f"{_f(r['auc'])} / {_f(r['nll'])}" for r in rs]

    return _model_table(doc, [f"1 of {k} beams" for k in ks], cells)


def _cells_against_floor(rows, log, m):
    """``(cell name, beats the floor)`` of every checkpoint and beam budget of one model on
    one log: at least the kNN floor's AUC and at most its NLL."""
    out = []
    for r in rows:
        if (r["dataset"], r["model"]) != (log, m):
            continue
        f = _get(rows, log, "knn", r["regime"], r["value"])
        if f is None:
            continue
        if r["regime"] == "forward":
            for c, e in zip(r["per_checkpoint"], f["per_checkpoint"], strict=True):
                ok = c["auc"] is not None and e["auc"] is not None and c["auc"] >= e["auc"]
                out.append((f"{c['at']} scan{'s' if c['at'] > 1 else ''}",
                            ok and c["nll"] <= e["nll"]))
        else:
            out.append((f"1 of {r['value']} beams", r["auc"] >= f["auc"] and r["nll"] <= f["nll"]))
    return out


def render_transfer_floor(figures: Path, split: str) -> list[str]:
    """For each model: in how many cells (log x checkpoint or beam budget) it beats the kNN
    floor in both AUC and NLL, and the cells where it does not."""
    rows = _rows(_doc(figures, split))
    out = ["| model | cells beating the floor | cells below it |", "|---|---|---|"]
    for m in ORDER:
        if m == "knn":
            continue
        cells = [(log, name, ok) for log in _logs(rows)
                 for name, ok in _cells_against_floor(rows, log, m)]
        if not cells:
            continue
        below = [f"{log} {name}" for log, name, ok in cells if not ok]
        above = [f"{log} {name}" for log, name, ok in cells if ok]
        if not above:
            shown = "all"
        elif len(below) > len(above):
            shown = "all but " + ", ".join(above)
        else:
            shown = ", ".join(below[:12]) + (f", and {len(below) - 12} more"
                                             if len(below) > 12 else "")
        out.append(f"| {LABELS[m]} | {len(cells) - len(below)} of {len(cells)} | "
                   f"{shown or 'none'} |")
    return out


def render_transfer_targets(figures: Path, split: str = "dev") -> list[str]:
    """RePOT against BHM (its no-transport ablation) where the target has little data:
    ΔAUC and ΔNLL (RePOT minus BHM) after 1, 2 and 4 scans and at 1 of 32 beams, per log (the
    times are ``transfer_speed.json``'s, taken on a quiet machine)."""
    doc = _doc(figures, split)
    rows = _rows(doc)
    at = [a for a in doc["at"] if a <= 4]
    head = [f"{a} scan{'s' if a > 1 else ''}" for a in at] + ["1 of 32 beams"]
    out = ["| log | " + " | ".join(f"ΔAUC / ΔNLL, {h}" for h in head) + " |",
           "|---|" + "---|" * len(head)]
    for log in _logs(rows):
        rep, bhm = _get(rows, log, "repot", "forward"), _get(rows, log, "bhm", "forward")
        rs, bs = _get(rows, log, "repot", "sparse", 32), _get(rows, log, "bhm", "sparse", 32)
        if None in (rep, bhm, rs, bs):
            continue
        cells = []
        for a in at:
            c = next(x for x in rep["per_checkpoint"] if x["at"] == a)
            d = next(x for x in bhm["per_checkpoint"] if x["at"] == a)
            da = None if None in (c["auc"], d["auc"]) else c["auc"] - d["auc"]
            cells.append(f"{'n/a' if da is None else f'{da:+.3f}'} / {c['nll'] - d['nll']:+.3f}")
        cells.append(f"{rs['auc'] - bs['auc']:+.3f} / {rs['nll'] - bs['nll']:+.3f}")
        out.append(f"| {log} | " + " | ".join(cells) + " |")
    return out


SPEED_LABELS = {"bhm": "BHM", "repot": "RePOT (online, keyframes at 0.5)",
                "pot": "POT, every scan", "pot-keyframes": "POT, scan keyframes at 0.5",
                "pot-sector-keyframes": "POT, sector keyframes at 0.3",
                "pot-tol1e-3": "POT, `hq_tol=1e-3`, `rank_keep=4`",
                "pot-float32": "POT, the same in float32", "abhm": "ABHM"}


def render_transfer_speed(figures: Path, name: str = "transfer_speed.json") -> list[str]:
    """Time per scan of BHM, RePOT, POT (and its levers) and ABHM, side by side."""
    doc = _load(figures, name)
    out = ["| log | model | AUC / NLL (`beams`) | whole fit ms per scan | adaptation ms per scan "
           "(amortised) | slowest scan ms | scans transported |", "|---|---|---|---|---|---|---|"]
    for row in doc["rows"]:
        for m, label in SPEED_LABELS.items():
            r = row.get(m)
            if r is None:
                continue
            ad = r.get("adapt_ms_per_scan_mean")
            out.append(f"| {row['dataset']} | {label} | {_f(r['auc'])} / {_f(r['nll'])} | "
                       f"{r['fit_ms_per_scan']:.1f} | {'' if ad is None else f'{ad:.1f}'} | "
                       f"{_ms(r.get('keyframe_ms_max'))} | "
                       f"{r.get('n_transported', '')} |")
    return out


def render_transfer_speed_targets(figures: Path, name: str = "transfer_speed.json") -> list[str]:
    """The speed targets judged on ``transfer_speed.json``."""
    doc = _load(figures, name)
    out = ["| log | figure | value | target | |", "|---|---|---|---|---|"]
    for row in doc["rows"]:
        for what, v, target, ok in row["checks"]:
            out.append(f"| {row['dataset']} | {what} | {v:.1f} | {target} | "
                       f"{'met' if ok else '**not met**'} |")
    return out


def render_transfer_var_scale(figures: Path, name: str = "transfer_var_scale.json"
                              ) -> list[str]:
    """RePOT at each ``var_scale`` against BHM: ΔAUC / ΔNLL after 1, 2 and 4 scans seen and
    with 1 of 32 and 64 beams, per dev log (``--variant repot-vsK=...`` rows)."""
    doc = _load(figures, name)
    rows = doc["rows"]
    variants = sorted({r["model"] for r in rows if r["model"].startswith("repot-vs")},
                      key=lambda m: float(m.removeprefix("repot-vs")))
    at = [a for a in doc["at"] if a <= 4]
    head = [f"{a} scan{'s' if a > 1 else ''}" for a in at] + [f"1 of {k} beams"
                                                              for k in doc["keep_every"]]
    out = ["| log | `var_scale` | " + " | ".join(head) + " |", "|---|---|" + "---|" * len(head)]
    for log in _logs(rows):
        b = _get(rows, log, "bhm", "forward")
        for v in variants:
            r = _get(rows, log, v, "forward")
            if r is None or b is None:
                continue
            cells = []
            for a in at:
                c = next(x for x in r["per_checkpoint"] if x["at"] == a)
                d = next(x for x in b["per_checkpoint"] if x["at"] == a)
                cells.append(f"{c['auc'] - d['auc']:+.3f} / {c['nll'] - d['nll']:+.3f}")
            for k in doc["keep_every"]:
                rs, bs = _get(rows, log, v, "sparse", k), _get(rows, log, "bhm", "sparse", k)
                cells.append("not run" if None in (rs, bs) else
                             f"{rs['auc'] - bs['auc']:+.3f} / {rs['nll'] - bs['nll']:+.3f}")
            out.append(f"| {log} | {v.removeprefix('repot-vs')} | " + " | ".join(cells) + " |")
    return out


RENDERERS = {"transfer-floor": render_transfer_floor, "transfer-var-scale": render_transfer_var_scale, "transfer-speed": render_transfer_speed,
             "transfer-speed-targets": render_transfer_speed_targets,"transfer-cold": render_transfer_cold, "transfer-sparse": render_transfer_sparse,
             "transfer-targets": render_transfer_targets}
