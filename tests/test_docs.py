"""The documents cannot drift from their JSON: every table in docs/*.md is rendered from
docs/figures/ by benchmarks/report.py."""

from __future__ import annotations

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _report():
    spec = importlib.util.spec_from_file_location("potmap_report", ROOT / "benchmarks" / "report.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_docs_tables_match_their_json():
    report = _report()
    problems = report.check(ROOT / "docs", ROOT / "docs" / "figures")
    assert not problems, "run `python benchmarks/report.py`:\n" + "\n".join(problems)


def test_the_check_catches_drift_and_stray_tables(tmp_path):
    report = _report()
    figures = ROOT / "docs" / "figures"
    doc = "# t\n\n<!-- table: bhm-octomap -->\n<!-- /table -->\n"
    rendered, problems = report.render_document(doc, figures)
    assert not problems and rendered.count("\n|") > 3
    (tmp_path / "figures").symlink_to(figures)
    (tmp_path / "a.md").write_text(rendered.replace("| bhm |", "| BHM |", 1))
    assert any("differ" in p for p in report.check(tmp_path, tmp_path / "figures"))
    (tmp_path / "a.md").write_text(rendered + "\n| a | b |\n|---|---|\n| 1 | 2 |\n")
    assert any("outside the markers" in p for p in report.check(tmp_path, tmp_path / "figures"))
    (tmp_path / "a.md").write_text(rendered + "\n<!-- static table -->\n| a | b |\n|---|---|\n")
    assert report.check(tmp_path, tmp_path / "figures") == []
    _, problems = report.render_document("<!-- table: no-such-table -->\n<!-- /table -->\n",
                                         figures)
    assert any("unknown table 'no-such-table'" in p for p in problems)


def test_cli_reference_page_matches_the_commands():
    spec = importlib.util.spec_from_file_location("cli_reference",
                                                  ROOT / "tools" / "cli_reference.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    text = (ROOT / "docs" / "cli.md").read_text()
    assert mod.updated(text) == text, "run `python tools/cli_reference.py`"
    for path in mod.commands():  # every command has its section
        assert f"### `potmap {' '.join(path)}`" in text


def test_site_nav_lists_every_page():
    import re

    nav = set(re.findall(r":\s*(\S+\.md)\s*$", (ROOT / "mkdocs.yml").read_text(), re.M))
    pages = {p.name for p in (ROOT / "docs").glob("*.md")}
    assert nav == pages



def test_docs_speak_to_users_not_of_the_project_history():
    import re

    # the project's work items and who did them mean nothing to a reader (the figures' JSON,
    # whose notes and commands a reader opens, included)
    bad = re.compile(r"\bissues? ?\d+|\bthe issue\b|\bissue's|\bsessions?\b|\bhelpers?'s?\b"
                     r"|\ba helper\b", re.I)
    hits = [f"{p.name}:{i}: {line.strip()[:100]}"
            for p in [*sorted((ROOT / "docs").glob("*.md")), ROOT / "README.md",
                      *sorted((ROOT / "docs" / "figures").glob("*.json"))]
            for i, line in enumerate(p.read_text().splitlines(), 1) if bad.search(line)]
    assert not hits, "\n".join(hits)
