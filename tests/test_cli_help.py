"""What ``potmap ... --help`` prints: units and extras as written, clean usage lines."""

import re

import pytest
from typer.testing import CliRunner

from potmap.cli import app

runner = CliRunner()

COMMANDS = [[], ["demo"], ["fit"], ["evaluate"], ["plot"], ["info"], ["simulate"], ["plot-world"],
            ["convert"], ["export"], ["transfer"], ["experiment"], ["atoms"], ["atoms", "build"]]


def _help(args: list[str]) -> str:
    r = runner.invoke(app, [*args, "--help"], terminal_width=100)
    assert r.exit_code == 0, r.output
    return r.output


def test_help_keeps_square_brackets():
    fit = _help(["fit"])
    assert "BHM hinge spacing [m]" in fit and "free length [m]" in fit
    export = _help(["export"])
    assert "potmap[ros]" in export and "cell size [m]" in export
    transfer = _help(["transfer"])
    assert "potmap[distributed]" in transfer and "potmap[rerun]" in transfer
    assert "OctoMap resolution [m]" in _help(["evaluate"])


@pytest.mark.parametrize("args", COMMANDS, ids=lambda a: " ".join(a) or "potmap")
def test_usage_line_is_clean(args):
    out = _help(args)
    usage = next(line for line in out.splitlines() if line.startswith("Usage:"))
    assert "{" not in usage and "<" not in usage, usage
    assert "<bool>" not in out
    if args in (["fit"], ["evaluate"]):
        assert usage.endswith("[OPTIONS] DATA"), usage
    if args == ["atoms", "build"]:
        assert usage.endswith("[OPTIONS] SOURCES..."), usage


def test_physical_options_carry_units():
    # every option whose help speaks of a length, spacing, range, resolution, area or time
    # states its unit in brackets
    physical = re.compile(r"spacing|lengthscale|range|resolution|area|cell size|tile edge|"
                          r"per metre|to wait", re.I)
    for args in COMMANDS:
        out = _help(args)
        for entry in re.split(r"\n  (?=-)", out.split("Options:")[-1]):
            text = " ".join(entry.split())
            if physical.search(text.split(" ", 1)[-1]) and "--protocol" not in text:
                assert re.search(r"\[(m|s|1/m)\]", text), (args, text)
