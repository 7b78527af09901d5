"""Render the reference part of ``docs/cli.md`` from the CLI's own ``--help`` texts.

    python tools/cli_reference.py           # rewrite docs/cli.md between its markers
    python tools/cli_reference.py --check   # change nothing; exit 1 when the page is stale

``tests/test_docs.py`` runs the check, so the page cannot drift from the commands.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "cli.md"
BEGIN, END = "<!-- cli-reference -->", "<!-- /cli-reference -->"


def commands() -> list[list[str]]:
    """Every command path, in the order ``potmap --help`` lists them (groups expanded)."""
    import typer.main

    from potmap.cli import app

    out = []
    group = typer.main.get_command(app)

    def walk(cmd, path):
        sub = getattr(cmd, "commands", None)
        if sub is None:
            out.append(path)
            return
        for name in cmd.list_commands(None):
            walk(sub[name], [*path, name])

    walk(group, [])
    return out


def render() -> str:
    from typer.testing import CliRunner

    from potmap.cli import app

    runner = CliRunner()
    parts = [BEGIN, ""]
    for path in commands():
        r = runner.invoke(app, [*path, "--help"], prog_name="potmap", terminal_width=100)
        if r.exit_code != 0:
            raise SystemExit(f"potmap {' '.join(path)} --help failed:\n{r.output}")
        parts += [f"### `potmap {' '.join(path)}`", "", "```text", r.output.rstrip(), "```", ""]
    parts.append(END)
    return "\n".join(parts)


def updated(text: str) -> str:
    i, j = text.index(BEGIN), text.index(END) + len(END)
    return text[:i] + render() + text[j:]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="change nothing; exit 1 when stale")
    args = ap.parse_args(argv)
    text = PAGE.read_text()
    new = updated(text)
    if args.check:
        if new != text:
            print(f"{PAGE} is stale: run python tools/cli_reference.py", file=sys.stderr)
            return 1
        return 0
    if new != text:
        PAGE.write_text(new)
        print(f"wrote {PAGE}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
