"""Atoms, sectors, automatic selection and the atom-dictionary file."""

from __future__ import annotations

import hashlib
import math
import zipfile

import numpy as np
import pytest
import torch

from conftest import digests_under_hash_seeds
from potmap.data import Scan, ScanSequence
from potmap.errors import FileFormatError, ValidationError
from potmap.io.atomic import save_npz
from potmap.models.kernel_map import KernelMap
from potmap.sim import simulate
from potmap.transport.atoms import (
    Atom,
    AtomDictionary,
    build_atoms,
    scan_sectors,
    select_sectors,
)


def _room_scan(pose=(0.0, 0.0, 0.0), n=360, size=8.0, max_range=30.0):
    """A square room of half-width ``size`` around the origin, seen from ``pose``."""
    ang = np.linspace(-math.pi, math.pi, n, endpoint=False)
    wa = ang + pose[2]
    d = np.stack([np.cos(wa), np.sin(wa)], 1)
    o = np.asarray(pose[:2])
    with np.errstate(divide="ignore"):
        tx = np.where(d[:, 0] > 0, (size - o[0]) / d[:, 0], (-size - o[0]) / d[:, 0])
        ty = np.where(d[:, 1] > 0, (size - o[1]) / d[:, 1], (-size - o[1]) / d[:, 1])
    r = np.minimum(np.abs(tx), np.abs(ty))
    return Scan(pose, ang, r, max_range)


@pytest.fixture(scope="module")
def town():
    return simulate("town1", n_scans=40, n_beams=180, seed=0)


def test_scan_sectors_tile_the_field_of_view():
    s = _room_scan()
    secs = scan_sectors(s, n_sectors=5, radius=20.0, random_state=0)
    assert secs.n_sectors == 5
    assert secs.width == pytest.approx(2 * math.pi / 5)
    assert secs.hits.shape[0] == 360 and np.bincount(secs.hit_sector).tolist() == [72] * 5
    # free points are inside the radius and labelled by their beam's sector
    assert (np.hypot(*secs.free.T) <= 20.0).all()
    half = Scan([0, 0, 0], np.linspace(-math.pi / 2, math.pi / 2, 181), np.full(181, 5.0), 30.0)
    assert scan_sectors(half, n_sectors=5, random_state=0).n_sectors == 3
    far = _room_scan(size=40.0, max_range=100.0)  # every hit beyond the radius: sectors hold free points only
    secs = scan_sectors(far, radius=20.0, random_state=0)
    assert secs.hits.shape[0] == 0 and secs.free.shape[0] > 0


def test_atom_normalisation_round_trip():
    s = _room_scan(pose=(1.0, -2.0, 0.4))
    rng = np.random.default_rng(0)
    H = rng.uniform(-8, 8, size=(50, 2))
    km = KernelMap(H, np.full(50, 2.0), rng.normal(size=50), np.full(50, 0.3))
    atom = Atom.from_scan(s, 2, km, radius=20.0, random_state=0)
    assert atom.n_kernels > 0
    d = H - [1.0, -2.0]
    w = 2 * math.pi / 5
    rel = np.mod(np.arctan2(d[:, 1], d[:, 0]) - 0.4 - (-math.pi + 2 * w), 2 * math.pi)
    inside = (np.hypot(*d.T) <= 20.0) & (rel < w)
    got = atom.world_hinges()
    np.testing.assert_allclose(got[np.lexsort(got.T)], H[inside][np.lexsort(H[inside].T)],
                               atol=1e-9)
    # normalised hits are centred on their centroid and scaled by 1/50
    np.testing.assert_allclose(atom.hits.mean(0), 0.0, atol=1e-12)
    assert np.abs(atom.hits).max() <= 2 * 20.0 / 50.0
    assert atom.scale_m == 50.0 and atom.scan == -1 and atom.sector == 2


def test_dictionary_round_trip(tmp_path, town):
    atoms = build_atoms([town], n_atoms=3, source_model="bhm", hinge_spacing=1.5,
                        random_state=0)
    assert len(atoms) == 3 and atoms.n_kernels > 0
    p = atoms.save(tmp_path / "atoms.npz")
    back = AtomDictionary.load(p)
    assert len(back) == len(atoms) and back.params == atoms.params
    for a, b in zip(atoms, back, strict=True):
        for name in ("hits", "free", "hinges", "gammas", "weight_mean", "weight_var", "center",
                     "pose"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        assert (a.heading, a.scale_m, a.radius, a.bearing, a.source, a.scan, a.sector) == (
            b.heading, b.scale_m, b.radius, b.bearing, b.source, b.scan, b.sector)
    # atomic write: no temporary files left behind
    assert [q.name for q in tmp_path.iterdir()] == ["atoms.npz"]


def test_corrupt_and_foreign_files_are_rejected(tmp_path, town):
    atoms = build_atoms([town], n_atoms=2, source_model="bhm", hinge_spacing=1.5)
    good = atoms.save(tmp_path / "a.npz")
    raw = good.read_bytes()
    (tmp_path / "trunc.npz").write_bytes(raw[: len(raw) // 2])
    (tmp_path / "junk.npz").write_bytes(b"not a zip file at all")
    np.savez(tmp_path / "plain.npz", x=np.zeros(3))
    save_npz(tmp_path / "other.npz", kind="kernel-map", version=1, meta={}, arrays={})
    save_npz(tmp_path / "future.npz", kind="atom-dictionary", version=99, meta={}, arrays={})
    for name in ("trunc", "junk", "plain", "other", "future", "missing"):
        with pytest.raises(FileFormatError):
            AtomDictionary.load(tmp_path / f"{name}.npz")
    # a file with the right header but inconsistent arrays
    with zipfile.ZipFile(good) as z:
        arrays = {n[:-4]: np.load(z.open(n)) for n in z.namelist()}
    import json

    meta = json.loads(str(arrays.pop("__format__")[()]))["meta"]
    arrays["hits_count"] = arrays["hits_count"] + 1
    save_npz(tmp_path / "bad.npz", kind="atom-dictionary", version=1, meta=meta, arrays=arrays)
    with pytest.raises(FileFormatError, match="counts"):
        AtomDictionary.load(tmp_path / "bad.npz")


def test_selection_covers_varied_geometry():
    # three kinds of places: a small room, a large room and open space with one wall
    scans = [_room_scan(size=4.0) for _ in range(5)] + [_room_scan(size=14.0) for _ in range(5)]
    ang = np.linspace(-math.pi, math.pi, 360, endpoint=False)
    r = np.where(np.abs(ang) < 0.3, 15.0 / np.maximum(np.cos(ang), 1e-3), 30.0)
    scans += [Scan([0, 0, 0], ang, np.minimum(r, 30.0), 30.0) for _ in range(5)]
    seq = ScanSequence(scans, source="rooms")
    chosen = select_sectors([seq], n_atoms=3, min_hits=5, scan_stride=1)
    kinds = {t // 5 for _, t, _ in chosen}
    assert kinds == {0, 1, 2}
    fps = select_sectors([seq], n_atoms=3, min_hits=5, scan_stride=1, selection="fps")
    assert {t // 5 for _, t, _ in fps} == {0, 1, 2}


def test_build_atoms_variants_and_errors(town):
    from potmap.models import BayesianHilbertMap

    bhm = BayesianHilbertMap(hinge_spacing=1.5).fit_scans(town[:10])
    atoms = build_atoms([town[:10]], [bhm.to_kernel_map()], sectors=[(0, 3, 1), (0, 7, 4)])
    assert [(a.scan, a.sector) for a in atoms] == [(3, 1), (7, 4)]
    assert atoms.params["selection"] == "explicit"
    assert all(a.n_kernels > 0 for a in atoms)
    with pytest.raises(ValidationError, match="at least one source"):
        build_atoms([])
    with pytest.raises(ValidationError, match="one kernel map per source"):
        build_atoms([town], [])
    with pytest.raises(ValidationError, match="out of range"):
        build_atoms([town], sectors=[(0, 999, 0)], source_model="bhm")
    empty = ScanSequence([Scan([0, 0, 0], np.linspace(-3, 3, 50), np.full(50, 30.0), 30.0)])
    with pytest.raises(ValidationError, match="min_hits"):
        build_atoms([empty], source_model="bhm")
    with pytest.raises(ValidationError, match="source_model"):
        build_atoms([town], source_model="gp")
    with pytest.raises(ValidationError, match="no atoms"):
        AtomDictionary([]).check_nonempty()


# ---------------------------------------------------------------------------- reproducibility
_ABHM_ATOMS = dict(n_atoms=1, source_model="abhm", fit_window=2,
                   source_params=dict(n_steps=10, tol=None, hinge_spacing=2.0))


def _digest(atoms: AtomDictionary) -> str:
    arrays = [x for a in atoms for x in (a.hits, a.free, a.hinges, a.gammas, a.weight_mean,
                                         a.weight_var)]
    return hashlib.sha256(b"".join(np.ascontiguousarray(x).tobytes() for x in arrays)).hexdigest()


@pytest.mark.filterwarnings("ignore::potmap.errors.ConvergenceWarning")
def test_abhm_atoms_follow_random_state():
    """build_atoms seeds the ABHM source fits from its random_state (they were unseeded)."""
    seq = simulate("town1", n_scans=10, n_beams=90, seed=0)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        a, b, c = (_digest(build_atoms([seq], random_state=r, **_ABHM_ATOMS)) for r in (0, 0, 1))
    finally:
        torch.set_num_threads(threads)
    assert a == b
    assert a != c


_ATOMS_DIGEST = f"""
import hashlib, warnings, numpy as np, torch
torch.set_num_threads(1)
warnings.simplefilter("ignore")
from potmap.sim import simulate
from potmap.transport.atoms import build_atoms
seq = simulate("town1", n_scans=10, n_beams=90, seed=0)
d = build_atoms([seq], random_state=0, **{_ABHM_ATOMS!r})
arrays = [x for a in d for x in (a.hits, a.free, a.hinges, a.gammas, a.weight_mean,
                                 a.weight_var)]
print(hashlib.sha256(b"".join(np.ascontiguousarray(x).tobytes() for x in arrays)).hexdigest())
"""


def test_abhm_atoms_identical_in_separate_processes():
    """Same inputs and random_state: bit-identical ABHM atoms under different hash seeds."""
    digests = digests_under_hash_seeds(_ATOMS_DIGEST)
    assert digests[0] == digests[1]
