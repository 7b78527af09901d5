"""Atomic, versioned files: a failed write leaves the old file intact and no stray file."""

import numpy as np
import pytest

from potmap.errors import FileFormatError
from potmap.io.atomic import atomic_write, load_npz, read_header, save_npz


def test_failed_write_keeps_old_file(tmp_path):
    path = tmp_path / "f.npz"
    save_npz(path, kind="test", version=1, meta={"a": 1}, arrays={"x": np.arange(3)})

    def boom(tmp):
        tmp.write_bytes(b"partial")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        atomic_write(path, boom)
    meta, arr = load_npz(path, kind="test", versions=(1,))
    assert meta == {"a": 1} and arr["x"].tolist() == [0, 1, 2]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f.npz"]


def test_object_arrays_refused(tmp_path):
    with pytest.raises(TypeError, match="pickle"):
        save_npz(tmp_path / "o.npz", kind="t", version=1, meta={},
                 arrays={"x": np.array([None, 1], dtype=object)})
    assert not (tmp_path / "o.npz").exists()


def test_kind_and_version_checked(tmp_path):
    path = save_npz(tmp_path / "k.npz", kind="bhm", version=3, meta={}, arrays={})
    with pytest.raises(FileFormatError, match="expected a potmap 'kernel-map'"):
        load_npz(path, kind="kernel-map", versions=(1,))
    with pytest.raises(FileFormatError, match="version 3"):
        load_npz(path, kind="bhm", versions=(1, 2))
    assert read_header(path)["kind"] == "bhm"
    assert read_header(tmp_path / "missing.npz") is None
    with pytest.raises(FileFormatError, match="no such file"):
        load_npz(tmp_path / "missing.npz", kind="bhm", versions=(1,))


def test_truncated_file(tmp_path):
    path = save_npz(tmp_path / "t.npz", kind="bhm", version=1, meta={},
                    arrays={"x": np.random.default_rng(0).normal(size=10000)})
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(FileFormatError, match="corrupt"):
        load_npz(path, kind="bhm", versions=(1,))
