"""Inputs that never crash.

* Every loader returns a valid object or raises FileFormatError, nothing else (hypothesis
  contract tests, derandomised so that CI is repeatable).
* Every CLI command given a missing file, a folder, a foreign or malformed npz, junk bytes or
  an unwritable ``--out`` exits 2 with one ``error:`` line, no traceback, and writes nothing.
* The defects found by trying bad inputs stay fixed.
"""

from __future__ import annotations

import functools
import gzip
import json
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from typer.testing import CliRunner

from potmap.cli import app
from potmap.data.kernels import KernelParams
from potmap.data.points import LabelledPoints
from potmap.data.scan import ScanSequence
from potmap.errors import FileFormatError
from potmap.io import (
    load,
    load_bhm_csv,
    load_carla,
    load_carmen,
    load_kitti,
    load_scans,
    save_scans,
)
from potmap.io.atomic import save_npz
from potmap.models import KernelMap, load_model

runner = CliRunner()
CONTRACT = settings(derandomize=True, max_examples=60, deadline=None, database=None,
                    suppress_health_check=[HealthCheck.too_slow])


def _contract(loader, path: Path, types) -> None:
    """``loader(path)`` returns one of ``types`` or raises FileFormatError; nothing else."""
    try:
        obj = loader(path)
    except FileFormatError as exc:
        assert str(path) in str(exc) or path.name in str(exc), exc
        return
    assert isinstance(obj, types), type(obj)
    assert len(obj) > 0
    if isinstance(obj, ScanSequence):
        for s in obj:
            assert np.isfinite(s.ranges).all() and np.isfinite(s.pose).all()
            assert 0 < s.max_range < np.inf
    if isinstance(obj, LabelledPoints):
        assert np.isfinite(obj.X).all()
        assert set(np.unique(obj.y).tolist()) <= {0, 1}


def _file(data: bytes, name: str) -> Path:
    d = Path(tempfile.mkdtemp(prefix="potmap-contract-"))
    p = d / name
    p.write_bytes(data)
    return p


# -- text loaders ----------------------------------------------------------------------------
NUMBER = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64),
                   st.sampled_from([0.0, 81.91, 1e308, -1.0, 1e-300, 2.0**62, 1e300]),
                   st.integers(-10, 10))
TOKEN = st.one_of(NUMBER.map(repr), st.sampled_from(["nan", "inf", "-inf", "x", "", "1e400",
                                                     "\ufeff0", "0x10", "1,5"]))


@st.composite
def flaser_line(draw) -> str:
    n = draw(st.integers(-1, 6))
    k = max(n, 0) + 9 + draw(st.sampled_from([0, 0, 0, -1, 1]))
    fields = [draw(TOKEN) for _ in range(k)]
    return " ".join(["FLASER", str(n), *fields])


CARMEN_TEXT = st.lists(st.one_of(flaser_line(), st.sampled_from(
    ["# comment", "", "ODOM 1 2 3", "PARAM robot_frontlaser_offset 0", "??? bad"])),
    max_size=6).map("\n".join)


@CONTRACT
@given(st.one_of(CARMEN_TEXT.map(lambda t: t.encode("latin-1", "replace")), st.binary(max_size=300)),
       st.sampled_from(["a.log", "a.log.gz"]), st.booleans())
def test_carmen_contract(data, name, compress):
    if compress:
        data = gzip.compress(data)
    _contract(load_carmen, _file(data, name), ScanSequence)


CSV_ROW = st.lists(TOKEN, min_size=3, max_size=5).map(",".join)
CSV_TEXT = st.lists(st.one_of(CSV_ROW, st.sampled_from(["t,x,y,occupied", "\ufefft,x,y,occupied",
                                                        "0,1,2,1", "1,2.5,3,0"])),
                    max_size=6).map("\n".join)


@CONTRACT
@given(st.one_of(CSV_TEXT.map(lambda t: t.encode("utf-8")), st.binary(max_size=300)))
def test_bhm_csv_contract(data):
    _contract(load_bhm_csv, _file(data, "a.csv"), LabelledPoints)


# -- npz loaders -----------------------------------------------------------------------------
DTYPES = st.sampled_from([np.float64, np.float32, np.int64, np.int8, np.bool_, np.uint8])


def array(max_dims=2):
    return DTYPES.flatmap(lambda dt: hnp.arrays(
        dt, hnp.array_shapes(min_dims=0, max_dims=max_dims, min_side=0, max_side=4),
        elements=None if dt is not np.float64 else st.one_of(
            st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([1e300, -1e300]))))


def _npz(arrays: dict) -> Path:
    d = Path(tempfile.mkdtemp(prefix="potmap-contract-"))
    p = d / "a.npz"
    np.savez(p, **arrays)
    return p


def keyed(keys, optional=()):
    return st.fixed_dictionaries({k: array() for k in keys},
                                 optional={k: array() for k in optional})


@CONTRACT
@given(st.one_of(keyed(["ranges", "angles", "pose_xyyaw"], ["frame"]),
                 st.builds(lambda f, b, pose_ok: {
                     "ranges": np.full((f, b), 5.0), "angles": np.linspace(0, 1, b),
                     "pose_xyyaw": np.zeros((f, 3)) if pose_ok else np.full((f, 3), np.nan)},
                     st.integers(0, 3), st.integers(0, 3), st.booleans())))
def test_kitti_contract(arrays):
    _contract(load_kitti, _npz(arrays), ScanSequence)


@CONTRACT
@given(st.one_of(keyed(["qhinge_mean", "qgamma_mean_forward", "qw_mean", "qw_var"],
                       ["t_transfer_idxs"]),
                 keyed(["X_test", "Y_test"]),
                 st.builds(lambda n, t: {"X_test": np.column_stack([np.full(n, t), np.ones((n, 2))]),
                                         "Y_test": np.ones(n)},
                           st.integers(0, 3), st.sampled_from([0.0, 1e300, -1e300, 0.5]))))
def test_carla_contract(arrays):
    _contract(load_carla, _npz(arrays), (KernelParams, LabelledPoints))


HEADERS = st.one_of(
    st.sampled_from(['[1, 2]', '"text"', '3', 'null', '{nope', '{"kind": "scan-sequence"}',
                     '{"kind": "scan-sequence", "version": 1, "meta": []}',
                     '{"kind": "scan-sequence", "version": 1, "meta": {}}',
                     '{"kind": "kernel-map", "version": 1, "meta": {}}',
                     '{"kind": "bhm", "version": 1, "meta": {}}']),
    st.dictionaries(st.text(max_size=5), st.integers(), max_size=3).map(json.dumps))


@CONTRACT
@given(HEADERS, keyed([], ["poses", "angles", "ranges", "times", "max_range", "hinges",
                           "gammas", "mu", "sigma2"]))
def test_potmap_npz_contract(header, arrays):
    p = _npz({"__format__": np.array(header), **arrays})
    _contract(load_scans, p, ScanSequence)
    _contract(load, p, (ScanSequence, KernelParams))
    try:
        load_model(p)
    except FileFormatError:
        pass


@CONTRACT
@given(st.binary(max_size=400), st.sampled_from(["a.npz", "a.bag", "a.mcap", "a.db3", "a.csv",
                                                 "a.log", "a.txt", "a.log.gz"]))
def test_dispatch_contract_on_junk_bytes(data, name):
    pytest.importorskip("rosbags")
    _contract(load, _file(data, name), (ScanSequence, LabelledPoints, KernelParams))


@CONTRACT
@given(st.binary(max_size=400), st.sampled_from([b"#ROSBAG V2.0\n", b"\x89MCAP0\r\n",
                                                 b"SQLite format 3\x00", b""]))
def test_rosbag_contract(data, magic):
    pytest.importorskip("rosbags")
    from potmap.io import load_rosbag

    _contract(load_rosbag, _file(magic + data, "b.bag" if magic.startswith(b"#") else "b.mcap"),
              ScanSequence)


# -- the defects found -----------------------------------------------------------------------
def test_non_object_format_header(tmp_path):
    p = tmp_path / "m.npz"
    np.savez(p, __format__=np.array("[1, 2]"))
    for loader in (load_model, load_scans, load, KernelMap.load):
        with pytest.raises(FileFormatError, match="not an object|not a JSON object"):
            loader(p)


def test_foreign_kind_is_named_not_corrupt(tmp_path):
    km = KernelMap([[0.0, 0.0]], [1.0], [1.0], [1.0]).save(tmp_path / "km.npz")
    with pytest.raises(FileFormatError, match="holds a 'kernel-map' file") as e:
        load_scans(km)
    assert "corrupt" not in str(e.value)
    log = tmp_path / "a.log"
    log.write_text("FLASER 2 1.0 2.0 0 0 0 0 0 0 0 h 0\n")
    with pytest.raises(FileFormatError, match="it is a carmen dataset file") as e:
        load_model(log)
    assert "corrupt" not in str(e.value)
    p = tmp_path / "k.npz"
    np.savez(p, ranges=np.ones((1, 2)), angles=np.zeros(2), pose_xyyaw=np.zeros((1, 3)))
    with pytest.raises(FileFormatError, match="it is a kitti dataset file"):
        load_model(p)


def test_carmen_huge_reading_does_not_set_max_range(tmp_path):
    p = tmp_path / "big.log"
    p.write_text("FLASER 3 1.0 1e308 81.91 0 0 0 0 0 0 0 h 0\n"
                 "FLASER 3 2.0 81.91 3.0 0 0 0 0 0 0 0 h 0\n")
    seq = load_carmen(p)
    assert seq.max_range == 81.91 and seq.metadata["implausible_readings"] == 1
    assert seq[0].returned.tolist() == [True, False, False]   # 1e308 and 81.91: no return
    assert seq[1].returned.tolist() == [True, False, True]
    from potmap.api import fit_dataset

    fit_dataset(seq, "bhm")   # used to crash: "repeats may not contain negative values"
    p.write_text("FLASER 2 1e308 1e307 0 0 0 0 0 0 0 h 0\n")
    with pytest.raises(FileFormatError, match="above 10000 m"):
        load_carmen(p)


def test_carla_huge_time(tmp_path):
    p = tmp_path / "c.npz"
    np.savez(p, X_test=np.array([[1e300, 1.0, 2.0], [0.0, 1.0, 1.0]]), Y_test=np.array([1.0, 0]))
    with pytest.raises(FileFormatError, match="out of range"):
        load_carla(p)


def test_empty_kitti_and_carla_raise(tmp_path):
    k = tmp_path / "k.npz"
    np.savez(k, ranges=np.zeros((0, 4), np.float32), angles=np.zeros(4), pose_xyyaw=np.zeros((0, 3)))
    with pytest.raises(FileFormatError, match="no scans"):
        load_kitti(k)
    c = tmp_path / "c.npz"
    np.savez(c, X_test=np.zeros((0, 3)), Y_test=np.zeros(0))
    with pytest.raises(FileFormatError, match="no points"):
        load_carla(c)
    q = tmp_path / "q.npz"
    np.savez(q, qhinge_mean=np.zeros((0, 2)), qgamma_mean_forward=np.zeros((1, 0)),
             qw_mean=np.zeros((0, 1)), qw_var=np.zeros((0, 1)))
    with pytest.raises(FileFormatError, match="no kernels"):
        load_carla(q)


@pytest.mark.parametrize("first", ["0,1.0,2.O,1", "\ufeff0,1.0,2.0,1", "0,1.0,,1"])
def test_bhm_csv_first_row_is_not_a_header(tmp_path, first):
    p = tmp_path / "a.csv"
    p.write_bytes((first + "\n1,3.0,4.0,0\n").encode("utf-8"))
    if first.startswith("\ufeff"):
        pts = load_bhm_csv(p)          # the BOM is ignored, the row is data
        assert len(pts) == 2 and pts.X[0].tolist() == [1.0, 2.0]
    else:
        with pytest.raises(FileFormatError, match="line 1"):
            load_bhm_csv(p)
    p.write_bytes("\ufefft,x,y,occupied\n0,1,2,1\n".encode("utf-8"))
    assert len(load_bhm_csv(p)) == 1


# -- the CLI error matrix --------------------------------------------------------------------
def _bad_inputs(root: Path) -> dict[str, Path]:
    bad = root / "bad"
    bad.mkdir()
    junk = np.random.default_rng(0).bytes(2000)
    good = save_npz(bad / "good.npz", kind="kernel-map", version=1, meta={},
                    arrays={"x": np.arange(5000.0)})
    files = {
        "missing": bad / "missing.npz",
        "folder": bad / "folder",
        "foreign npz": bad / "foreign.npz",
        "header list": bad / "hlist.npz",
        "header junk": bad / "hjunk.npz",
        "truncated npz": bad / "trunc.npz",
        "npy named npz": bad / "array.npz",
        "junk .npz": bad / "junk.npz",
        "junk .log": bad / "junk.log",
        "junk .log.gz": bad / "junk.log.gz",
        "junk .csv": bad / "junk.csv",
        "junk .bag": bad / "junk.bag",
        "junk .mcap": bad / "junk.mcap",
        "bad bag folder": bad / "bagdir",
    }
    files["folder"].mkdir()
    np.savez(files["foreign npz"], a=np.arange(3))
    np.savez(files["header list"], __format__=np.array("[1, 2]"))
    np.savez(files["header junk"], __format__=np.array("{nope"))
    files["truncated npz"].write_bytes(good.read_bytes()[:3000])
    with open(files["npy named npz"], "wb") as fh:
        np.save(fh, np.arange(4))
    for k in ("junk .npz", "junk .log", "junk .bag", "junk .mcap"):
        files[k].write_bytes(junk)
    files["junk .log.gz"].write_bytes(b"\x1f\x8b" + junk)
    files["junk .csv"].write_bytes(junk.replace(b"\x00", b"a"))
    files["bad bag folder"].mkdir()
    (files["bad bag folder"] / "metadata.yaml").write_text("rosbag2_bagfile_information: [1\n")
    good.unlink()
    return files


def _commands(data: Path, model: Path, atoms: Path, out: Path, scans: Path) -> dict[str, list]:
    o = str(out)
    return {
        "fit": ["fit", str(data), "--out", o],
        "evaluate": ["evaluate", str(data)],
        "transfer": ["transfer", str(data), "--atoms", str(atoms), "--out", o],
        "transfer --atoms": ["transfer", str(scans), "--atoms", str(atoms), "--out", o],
        "atoms build": ["atoms", "build", str(data), "--out", o],
        "convert": ["convert", str(data), "--out", o],
        "plot": ["plot", str(model), "--out", o],
        "info": ["info", str(model)],
        "plot-world": ["plot-world", str(data), "--out", o],
        "export": ["export", str(model), "--out", o],
        "export mcap": ["export", str(model), "--format", "mcap", "--out", o],
    }


def _tree(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


def _assert_one_error_line(r, what: str) -> None:
    assert r.exit_code == 2, (what, r.exit_code, r.output, r.exception)
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), (what, r.output)
    assert "Traceback" not in r.output


@pytest.fixture(scope="module")
def matrix_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("matrix")
    files = _bad_inputs(root)
    from potmap.sim import simulate

    scans = save_scans(root / "scans.npz", simulate("indoor", n_scans=3, seed=0))
    model = KernelMap([[0.0, 0.0], [1.0, 1.0]], [1.0, 1.0], [3.0, -3.0], [0.1, 0.1]).save(
        root / "model.npz")
    return root, files, scans, model


@pytest.mark.parametrize("kind", ["missing", "folder", "foreign npz", "header list",
                                  "header junk", "truncated npz", "npy named npz", "junk .npz",
                                  "junk .log", "junk .log.gz", "junk .csv", "junk .bag",
                                  "junk .mcap", "bad bag folder"])
def test_cli_bad_input_matrix(matrix_root, kind):
    root, files, scans, _ = matrix_root
    path = files[kind]
    before = _tree(root)
    out = root / "out" / "result.npz"
    for cmd, args in _commands(path, path, path, out, scans).items():
        if kind.startswith("junk .bag") or kind.startswith("junk .mcap") or kind == "bad bag folder":
            pytest.importorskip("rosbags")
        r = runner.invoke(app, args)
        _assert_one_error_line(r, f"{cmd} on {kind}")
        assert _tree(root) == before, f"{cmd} on {kind} wrote files"


@pytest.mark.parametrize("target", ["under a file", "a folder"])
def test_cli_unwritable_out(matrix_root, target):
    root, _, scans, model = matrix_root
    blocker = root / "a_file"
    blocker.write_text("x")
    busy = root / "busy"
    busy.mkdir(exist_ok=True)
    before = _tree(root)
    for name, args in {
        "fit": ["fit", str(scans), "--out"],
        "simulate": ["simulate", "--scans", "2", "--out"],
        "convert": ["convert", str(scans), "--out"],
        "plot": ["plot", str(model), "--resolution", "0.5", "--out"],
        "plot-world": ["plot-world", str(scans), "--out"],
        "export": ["export", str(model), "--resolution", "0.5", "--out"],
        "export mcap": ["export", str(model), "--format", "mcap", "--resolution", "0.5",
                        "--out"],
    }.items():
        if name == "convert" or name == "export mcap":
            pytest.importorskip("rosbags")
        ext = {"fit": ".npz", "simulate": ".npz", "convert": ".bag", "plot": ".png",
               "plot-world": ".png", "export": "", "export mcap": ".mcap"}[name]
        if target == "under a file":
            out = blocker / "sub" / f"out{ext}"
        else:  # a folder where the output file would go
            out = busy / f"x{ext}"
            (busy / f"x{ext or '.pgm'}").mkdir(exist_ok=True)
            before = _tree(root)
        r = runner.invoke(app, [*args, str(out)])
        _assert_one_error_line(r, f"{name} --out {out}")
        assert str(out.name) in r.output or "a_file" in r.output or "busy" in r.output, r.output
        assert ".tmp" not in r.output                 # the destination is named, not a temp
        assert _tree(root) == before, f"{name} wrote files"


# -- model files: mutations of valid files ---------------------------------------------------
JSON = st.recursive(st.one_of(st.none(), st.booleans(), st.integers(-3, 10**6),
                              st.floats(allow_nan=False), st.text(max_size=4)),
                    lambda inner: st.one_of(st.lists(inner, max_size=3),
                                            st.dictionaries(st.text(max_size=6), inner,
                                                            max_size=3)),
                    max_leaves=6)


@functools.cache
def _valid_model_files() -> dict[str, Path]:
    from potmap.api import fit_dataset
    from potmap.sim import simulate

    d = Path(tempfile.mkdtemp(prefix="potmap-models-"))
    km = KernelMap([[0.0, 0.0], [1.0, 1.0]], [1.0, 2.0], [3.0, -3.0], [0.1, 0.1],
                   extra={"time": np.array([0.0, 1.0])})
    bhm = fit_dataset(simulate("indoor", n_scans=2, seed=0), "bhm",
                      params={"hinge_spacing": 2.0})
    return {"kernel-map": km.save(d / "km.npz"), "bhm": bhm.save(d / "bhm.npz")}



@st.composite
def mutated_model(draw):
    valid = _valid_model_files()
    kind = draw(st.sampled_from(sorted(valid)))
    with np.load(valid[kind], allow_pickle=False) as z:
        header = json.loads(str(z["__format__"][()]))
        arrays = {k: z[k] for k in z.files if k != "__format__"}
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["drop", "array", "meta", "meta-key", "version"]))
        if op == "drop" and arrays:
            arrays.pop(draw(st.sampled_from(sorted(arrays))))
        elif op == "array" and arrays:
            arrays[draw(st.sampled_from(sorted(arrays)))] = draw(array())
        elif op == "meta":
            header["meta"] = draw(JSON)
        elif op == "meta-key" and isinstance(header.get("meta"), dict) and header["meta"]:
            header["meta"][draw(st.sampled_from(sorted(header["meta"])))] = draw(JSON)
        elif op == "version":
            header["version"] = draw(JSON)
    return kind, json.dumps(header), arrays


@CONTRACT
@given(mutated_model())
def test_model_file_contract(case):
    from potmap.models import BayesianHilbertMap

    kind, header, arrays = case
    p = _npz({"__format__": np.array(header), **arrays})
    loader = {"kernel-map": KernelMap.load, "bhm": BayesianHilbertMap.load}[kind]
    for f in (loader, load_model):
        try:
            m = f(p)
        except FileFormatError:
            continue
        assert isinstance(m, (KernelMap, BayesianHilbertMap))


@CONTRACT
@given(JSON, keyed([], ["hits", "free", "hinges", "gammas", "weight_mean", "weight_var",
                        "center", "scalars", "pose", "index", "hits_count", "free_count",
                        "hinges_count"]))
def test_atom_dictionary_contract(meta, arrays):
    from potmap.transport import AtomDictionary

    header = json.dumps({"kind": "atom-dictionary", "version": 1, "meta": meta})
    p = _npz({"__format__": np.array(header), **arrays})
    try:
        AtomDictionary.load(p)
    except FileFormatError:
        pass
