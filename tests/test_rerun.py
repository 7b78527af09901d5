"""rerun recordings of scans, transported kernels and maps."""

from __future__ import annotations

import sys

import numpy as np
import pytest
from typer.testing import CliRunner

from potmap.cli import app
from potmap.errors import PotmapError, ValidationError
from potmap.io import save_scans
from potmap.models import KernelMap
from potmap.rerun_log import RRD_MAGIC, RerunLog
from potmap.sim import simulate

rr = pytest.importorskip("rerun")


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


@pytest.fixture(scope="module")
def scans():
    return simulate("town2", n_scans=3, n_beams=360, seed=1)


@pytest.fixture(scope="module")
def kernels() -> KernelMap:
    return KernelMap([[10.0, 20.0], [12.0, 22.0], [11.0, 19.0]], [2.0, 0.5, 8.0],
                     [3.0, -1.0, 0.5], [0.1, 0.2, 0.1])


def _summary(path) -> dict[str, str]:
    """Entity path -> its summary line, read back with rerun's own reader (rerun-sdk >= 0.41
    has one; older ones skip the read-back)."""
    RrdReader = getattr(pytest.importorskip("rerun.chunk"), "RrdReader", None)
    if RrdReader is None:
        pytest.skip("this rerun-sdk has no rerun.chunk.RrdReader to read a recording back")

    lines = str(RrdReader(str(path)).store().summary()).splitlines()
    return {ln.split()[0]: ln for ln in lines if ln.strip()}


def test_recording_is_written_atomically_and_reads_back(scans, kernels, tmp_path):
    path = tmp_path / "sub" / "drive.rrd"
    with RerunLog(path) as rl:
        for i, s in enumerate(scans):
            rl.log_scan(i, s)
            rl.log_kernels(i, kernels)
        rl.log_map(kernels, resolution=0.5)
        assert not path.exists()                    # streamed to a temporary file first
    data = path.read_bytes()
    assert len(data) > 1000 and data.startswith(RRD_MAGIC)
    assert [p.name for p in path.parent.iterdir()] == ["drive.rrd"]   # no temporary left
    entities = _summary(path)
    for e in ("/world/scan/hits", "/world/scan/free", "/world/scan/sensor", "/world/kernels",
              "/map/probability", "/map/std"):
        assert e in entities, sorted(entities)
    assert "rows=3" in entities["/world/scan/hits"] and "scan" in entities["/world/scan/hits"]
    assert "Points2D:radii" in entities["/world/kernels"]
    assert "Image:buffer" in entities["/map/probability"]
    assert repr(rl).endswith("closed, 3 scans)") and rl.close() == path


def test_an_error_leaves_no_file_and_keeps_the_old_one(scans, tmp_path):
    path = tmp_path / "drive.rrd"
    path.write_bytes(b"old")
    with pytest.raises(RuntimeError), RerunLog(path) as rl:
        rl.log_scan(0, scans[0])
        raise RuntimeError("boom")
    assert path.read_bytes() == b"old" and [p.name for p in tmp_path.iterdir()] == ["drive.rrd"]
    with pytest.raises(PotmapError, match="closed"):
        rl.log_scan(1, scans[1])


def test_bad_input(scans, tmp_path, monkeypatch):
    with RerunLog(tmp_path / "a.rrd") as rl:
        with pytest.raises(ValidationError, match="scan must be a Scan"):
            rl.log_scan(0, "scan")
        with pytest.raises(ValidationError, match="index must be >= 0"):
            rl.log_scan(-1, scans[0])
        with pytest.raises(ValidationError, match="KernelMap"):
            rl.log_kernels(0, np.zeros((3, 2)))
    with pytest.raises(ValidationError, match="is a folder"):
        RerunLog(tmp_path)
    with pytest.raises(ValidationError, match="free_density"):
        RerunLog(tmp_path / "b.rrd", free_density=-1)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(PotmapError, match="cannot write the rerun recording"):
        RerunLog(blocker / "c.rrd")
    monkeypatch.setitem(sys.modules, "rerun", None)
    with pytest.raises(PotmapError, match=r"pip install 'potmap\[rerun\]'"):
        RerunLog(tmp_path / "d.rrd")


def test_cli_transfer_writes_a_recording(tmp_path):
    from potmap.transport import build_atoms

    src = simulate("town1", n_scans=30, n_beams=180, seed=0)
    atoms = build_atoms([src], n_atoms=4, source_model="bhm", hinge_spacing=1.0)
    data = tmp_path / "town2.npz"
    save_scans(data, simulate("town2", n_scans=2, n_beams=360, seed=1))
    apath = atoms.save(tmp_path / "atoms.npz")
    rrd = tmp_path / "t.rrd"
    r = CliRunner().invoke(app, ["transfer", str(data), "--atoms", str(apath), "--out",
                                 str(tmp_path / "m.npz"), "--rerun", str(rrd)])
    assert r.exit_code == 0, r.output
    assert "wrote the rerun recording" in r.output
    assert rrd.read_bytes().startswith(RRD_MAGIC)
    entities = _summary(rrd)
    assert "rows=2" in entities["/world/kernels"] and "/map/probability" in entities
