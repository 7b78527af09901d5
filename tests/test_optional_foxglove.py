"""potmap without its foxglove extra: everything imports, plain commands work, and the
Foxglove options say how to install it (run with the SDK hidden, installed or not)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

_CODE = r"""
import sys
for name in ("foxglove", "foxglove.channels", "foxglove.messages", "foxglove.layouts",
             "mcap", "mcap.reader"):
    sys.modules[name] = None  # as if not installed
import potmap, potmap.api, potmap.cli, potmap.export
import potmap.export.foxglove_live, potmap.export.foxglove_mcap
from typer.testing import CliRunner
from potmap.io import save_scans
from potmap.sim import simulate

runner = CliRunner()
data = str(save_scans(sys.argv[1] + "/s.npz", simulate("indoor", n_scans=3, n_beams=60, seed=0)))
out = sys.argv[1] + "/m.npz"
r = runner.invoke(potmap.cli.app, ["fit", data, "--out", out, "--hinge-spacing", "1.0"])
print("fit", r.exit_code)
r = runner.invoke(potmap.cli.app, ["export", out, "--format", "pgm", "--out", sys.argv[1] + "/m"])
print("export-pgm", r.exit_code)
for args in (["fit", data, "--out", sys.argv[1] + "/n.npz", "--live"],
             ["export", out, "--format", "foxglove", "--out", sys.argv[1] + "/f"]):
    r = runner.invoke(potmap.cli.app, args)
    print(args[0] + "-foxglove", r.exit_code, " ".join(r.output.split()))
"""


def test_potmap_works_without_the_foxglove_extra(tmp_path):
    proc = subprocess.run([sys.executable, "-c", _CODE, str(tmp_path)], capture_output=True,
                          text=True, timeout=300,
                          env={**os.environ, "PYTHONPATH": str(ROOT / "src")})
    assert proc.returncode == 0, proc.stderr
    lines = dict(line.split(" ", 1) for line in proc.stdout.strip().splitlines())
    assert lines["fit"] == "0" and lines["export-pgm"] == "0"
    for key in ("fit-foxglove", "export-foxglove"):
        code, msg = lines[key].split(" ", 1)
        assert code == "2" and "pip install 'potmap[foxglove]'" in msg, lines[key]
    assert (tmp_path / "m.npz").exists() and not (tmp_path / "n.npz").exists()
    assert not (tmp_path / "f.mcap").exists()
