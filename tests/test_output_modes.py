"""Outputs follow the user's umask (0644 under umask 022), as a plain ``open(path, "w")``
would, while still being written atomically."""

import os
import stat

import pytest
from typer.testing import CliRunner

from potmap.cli import app
from potmap.experiments.common import write_outputs
from potmap.io.atomic import atomic_write, current_umask

runner = CliRunner()


@pytest.fixture
def umask():
    def set_mask(mask: int) -> None:
        os.umask(mask)

    old = os.umask(0o022)
    yield set_mask
    os.umask(old)


def _mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


def test_current_umask_reads_the_mask(umask):
    umask(0o027)
    assert current_umask() == 0o027
    umask(0o022)
    assert current_umask() == 0o022


def test_atomic_write_follows_the_umask(umask, tmp_path):
    p = atomic_write(tmp_path / "a.txt", lambda t: t.write_text("x"))
    assert _mode(p) == 0o644
    umask(0o077)
    q = atomic_write(tmp_path / "b.txt", lambda t: t.write_text("x"))
    assert _mode(q) == 0o600
    assert sorted(f.name for f in tmp_path.iterdir()) == ["a.txt", "b.txt"]  # no temp left


def test_every_output_kind_is_0644_under_umask_022(umask, tmp_path):
    scans = tmp_path / "s.npz"
    model = tmp_path / "m.npz"
    runs = [["simulate", "--world", "indoor", "--scans", "6", "--seed", "0", "--out", str(scans)],
            ["fit", str(scans), "--out", str(model), "--hinge-spacing", "0.5"],
            ["plot", str(model), "--out", str(tmp_path / "m.png"), "--resolution", "0.2"],
            ["plot-world", str(scans), "--out", str(tmp_path / "w.png")],
            ["export", str(model), "--format", "pgm", "--out", str(tmp_path / "ros"),
             "--resolution", "0.2"],
            ["export", str(model), "--format", "png", "--out", str(tmp_path / "e.png"),
             "--resolution", "0.2"]]
    for args in runs:
        r = runner.invoke(app, args)
        assert r.exit_code == 0, (args, r.output)
    res = write_outputs(tmp_path / "exp", "table", "A table", [{"a": 1}], [("a", "a")])
    files = [scans, model, tmp_path / "m.png", tmp_path / "w.png", tmp_path / "ros.pgm",
             tmp_path / "ros.yaml", tmp_path / "e.png", *res.files]
    assert {os.path.splitext(str(f))[1] for f in files} == {".npz", ".png", ".pgm", ".yaml",
                                                             ".md", ".json"}
    assert {str(f): oct(_mode(f)) for f in files} == {str(f): "0o644" for f in files}
