"""The README lists every held-out protocol the code has."""

from pathlib import Path

from potmap.data.splits import PROTOCOLS

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_protocol_section_lists_every_protocol():
    text = README.read_text()
    section = text[text.index("## Held-out protocols"):]
    section = section[:section.index("\n## ", 3)]
    listed = [line.split("`")[1] for line in section.splitlines() if line.startswith("- `")]
    assert listed == list(PROTOCOLS)
