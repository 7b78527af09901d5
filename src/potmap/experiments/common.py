"""Shared machinery of ``potmap experiment NAME``: results, tables, seeds, files."""

from __future__ import annotations

import json
import os
import platform
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..io.atomic import atomic_write

__all__ = ["ExperimentResult", "mean_sd", "markdown_table", "machine_info", "shared_data_dir",
           "write_outputs"]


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


def mean_sd(values) -> str:
    """``mean ± SD`` of finite values (``n/a`` when there are none)."""
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], dtype=float)
    if v.size == 0:
        return "n/a"
    if v.size == 1:
        return f"{v[0]:.4f}"
    return f"{v.mean():.4f} ± {v.std(ddof=1):.4f}"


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
