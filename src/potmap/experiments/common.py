"""Shared machinery of ``potmap experiment NAME``: results, tables, seeds, files."""

from __future__ import annotations

import json
import os
import platform
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .._threads import torch_threads
from ..errors import ValidationError
from ..io.atomic import atomic_write
from ..sim._geometry import point_in_polygon

__all__ = ["ExperimentResult", "write_json", "mean_sd", "markdown_table", "machine_info", "shared_data_dir",
           "write_outputs", "summarise", "torch_threads", "polygon_distance", "points_in_polygon",
           "save_figure", "finite_or_none"]


@dataclass
class ExperimentResult:
    """What an experiment wrote, and its rows (one dict per table row)."""

    name: str
    out_dir: str
    rows: list[dict[str, Any]]
    table_md: str
    files: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    seconds: float = 0.0

    def as_dict(self) -> dict:
        return asdict(self)


def write_json(path: str | Path, obj: Any) -> Path:
    """Write ``obj`` as indented JSON, atomically."""
    text = json.dumps(obj, indent=2, default=float)
    return atomic_write(path, lambda tmp: tmp.write_text(text + "\n"))


def mean_sd(values, digits: int = 4) -> str:
    """``mean ± SD`` of finite values with ``digits`` decimals (``n/a`` when there are none)."""
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], dtype=float)
    if v.size == 0:
        return "n/a"
    if v.size == 1:
        return f"{v[0]:.{digits}f}"
    return f"{v.mean():.{digits}f} ± {v.std(ddof=1):.{digits}f}"


def markdown_table(rows: list[dict[str, Any]], columns: list[tuple[str, str]]) -> str:
    """A GitHub markdown table of ``rows`` with ``columns = [(key, header), ...]``."""
    head = "| " + " | ".join(h for _, h in columns) + " |"
    sep = "|" + "|".join("---" for _ in columns) + "|"
    lines = [head, sep]
    for r in rows:
        cells = []
        for k, _ in columns:
            v = r.get(k, "")
            cells.append(f"{v:.4f}" if isinstance(v, float) else str(v))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def resolve_config(config, cls: type, *, tiny: bool, tiny_config, default_config, seeds=None):
    """The experiment configuration to run: ``config``, else the tiny or default one.

    ``config`` must be an instance of ``cls`` (a frozen dataclass with a ``seeds`` field);
    ``seeds``, when given, replaces its split seeds.
    """
    from dataclasses import replace

    from .._validation import check_int

    cfg = config or (tiny_config if tiny else default_config)
    if not isinstance(cfg, cls):
        raise ValidationError(f"config must be a {cls.__name__}, got {type(cfg).__name__}")
    if seeds is not None:
        cfg = replace(cfg, seeds=tuple(check_int("seeds", s) for s in seeds))
    return cfg


def machine_info() -> dict[str, Any]:
    return {"platform": platform.platform(), "python": platform.python_version(),
            "cpus": os.cpu_count(), "date": time.strftime("%Y-%m-%d")}


def shared_data_dir() -> Path:
    """``$POTMAP_SHARED_DATA`` or ``../shared/data`` next to the working directory's repo."""
    env = os.environ.get("POTMAP_SHARED_DATA")
    if env:
        return Path(env)
    here = Path(__file__).resolve()
    for parent in here.parents:
        cand = parent.parent / "shared" / "data"
        if (parent / "pyproject.toml").exists() and cand.is_dir():
            return cand
    return Path.cwd().parent / "shared" / "data"


def write_outputs(out: Path, name: str, title: str, rows: list[dict], columns, *,
                  notes: str = "", command: str = "", extra: dict | None = None,
                  skipped: list[str] | None = None, files: list[str] | None = None,
                  seconds: float = 0.0) -> ExperimentResult:
    """Write ``<name>.md`` (table, command, notes) and ``<name>.json`` into ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    table = markdown_table(rows, columns)
    md = [f"# {title}", "", table]
    if command:
        md += ["Regenerate with:", "", "```bash", command, "```", ""]
    if skipped:
        md += ["Skipped: " + "; ".join(skipped), ""]
    if notes:
        md += [notes, ""]
    info = machine_info()
    md += [f"Machine: {info['platform']}, {info['cpus']} CPUs, Python {info['python']}, "
           f"{info['date']}; {seconds:.0f} s.", ""]
    mdp = atomic_write(out / f"{name}.md", lambda t: t.write_text("\n".join(md)))
    payload = {"name": name, "rows": rows, "machine": info, "command": command,
               "skipped": skipped or [], "seconds": seconds, **(extra or {})}
    jp = atomic_write(out / f"{name}.json",
                      lambda t: t.write_text(json.dumps(payload, indent=2, default=float)))
    return ExperimentResult(name, str(out), rows, table, [str(mdp), str(jp), *(files or [])],
                            skipped or [], seconds)


def finite_or_none(x) -> float | None:
    """``float(x)`` when finite, else None (JSON-friendly)."""
    if x is None:
        return None
    x = float(x)
    return x if np.isfinite(x) else None


def summarise(raw: Sequence[dict[str, Any]], group: Sequence[str], values: Sequence[str],
              digits: dict[str, int] | None = None) -> list[dict[str, Any]]:
    """One row per distinct ``group`` key tuple: ``mean ± SD`` of each ``values`` key.

    Rows keep the order in which their group first appears in ``raw``; ``n_seeds`` counts the
    runs in the group. Missing or non-finite values are ignored (``n/a`` when none is left).

    Parameters
    ----------
    raw : sequence of dict
        One dict per run (e.g. per seed and model).
    group : sequence of str
        Keys that identify a table row (e.g. ``("setting", "model")``).
    values : sequence of str
        Keys to summarise.
    digits : dict, optional
        Decimals per key (default 4).

    Examples
    --------
    >>> rows = summarise([{"m": "a", "auc": 0.9}, {"m": "a", "auc": 0.8}], ["m"], ["auc"])
    >>> rows[0]["auc"], rows[0]["n_seeds"]
    ('0.8500 ± 0.0707', 2)
    """
    order: dict[tuple, list[dict]] = {}
    for r in raw:
        order.setdefault(tuple(r.get(k) for k in group), []).append(r)
    out = []
    for key, rs in order.items():
        row: dict[str, Any] = dict(zip(group, key, strict=True))
        for v in values:
            row[v] = mean_sd([r.get(v) for r in rs], (digits or {}).get(v, 4))
        row["n_seeds"] = len(rs)
        out.append(row)
    return out


def polygon_distance(points, polygon) -> np.ndarray:
    """Distance (m) from each point to the boundary of a closed polygon.

    Parameters
    ----------
    points : array-like of shape (n, 2)
    polygon : array-like of shape (k, 2), k >= 2
        Vertices in order; the last vertex connects to the first.

    Returns
    -------
    ndarray of shape (n,)

    Examples
    --------
    >>> sq = [[0, 0], [1, 0], [1, 1], [0, 1]]
    >>> polygon_distance([[0.5, 0.5], [2.0, 0.0], [0.5, 0.0]], sq).round(3).tolist()
    [0.5, 1.0, 0.0]
    """
    P = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    V = np.asarray(polygon, dtype=np.float64)
    if V.ndim != 2 or V.shape[1] != 2 or V.shape[0] < 2:
        raise ValidationError(f"polygon must be a (k, 2) array with k >= 2, got shape {V.shape}")
    A, B = V, np.roll(V, -1, axis=0)
    AB = B - A                                                   # (k, 2)
    L2 = np.maximum((AB * AB).sum(1), 1e-18)
    AP = P[:, None, :] - A[None]                                 # (n, k, 2)
    u = np.clip((AP * AB[None]).sum(-1) / L2[None], 0.0, 1.0)    # (n, k)
    D = AP - u[..., None] * AB[None]
    return np.sqrt((D * D).sum(-1).min(1)) if P.shape[0] else np.zeros(0)


def points_in_polygon(points, polygon) -> np.ndarray:
    """Whether each point lies inside a simple polygon (even-odd rule; boundary undefined).

    Examples
    --------
    >>> sq = [[0, 0], [1, 0], [1, 1], [0, 1]]
    >>> points_in_polygon([[0.5, 0.5], [1.5, 0.5]], sq).tolist()
    [True, False]
    """
    P = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    V = np.asarray(polygon, dtype=np.float64)
    if V.ndim != 2 or V.shape[1] != 2 or V.shape[0] < 3:
        raise ValidationError(f"polygon must be a (k, 2) array with k >= 3, got shape {V.shape}")
    return point_in_polygon(P, V)  # the simulator's crossing-number test (the same rule)


def save_figure(fig, path: str | Path, *, dpi: int = 80) -> Path:
    """Write ``fig`` (a :func:`potmap.plotting.new_figure`) as a PNG, atomically, tight box."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return atomic_write(path, lambda t: fig.savefig(t, format="png", dpi=dpi,
                                                    bbox_inches="tight"))
