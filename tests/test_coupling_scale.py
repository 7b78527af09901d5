"""The coupling eps in absolute units (m^2), tied to the kernels' widths.

* a patch moved by a known rigid motion is recovered: the hinges the transport moves
  (``ParameterTransport.move_hinges``: the debiased hit and free-point couplings and the
  out-of-sample map, as a transfer moves them) land within 0.05 m RMS of where the motion puts
  them at the default ``hq_eps="auto"``, and not with an eps that smooths over a metre;
* ``"auto"`` scales with the kernels' width, and bad eps values are clear errors;
* an eps in m^2 is the relative eps of earlier releases times the problem's largest cost;
* settings and files of earlier releases keep their relative eps.
"""

from __future__ import annotations

import dataclasses
import json
import warnings

import numpy as np
import pytest

from potmap.errors import ConvergenceWarning, ValidationError
from potmap.io.atomic import load_npz, save_npz
from potmap.transport import (
    Atom,
    AtomDictionary,
    CouplingConfig,
    HingeMapConfig,
    OnlineRePOT,
    ParameterTransport,
)
from potmap.transport.atoms import rotation_matrix
from potmap.transport.config import (
    AUTO_EPS_FACTOR,
    LEGACY_HQ_EPS,
    auto_eps,
    legacy_coupling,
)
from potmap.transport.settings import settings_from_json, settings_to_json

#: an open patch of walls (an L-shaped corner and a separate wall), metres, seen from SENSOR
SEGMENTS = [((0.0, 0.0), (6.0, 0.0)), ((0.0, 0.0), (0.0, 4.0)), ((3.0, 5.5), (6.0, 6.5))]
SENSOR = np.array([4.0, 2.5])
LENGTHSCALE = 0.1
SCALE_M = 50.0


def _walls(step: float, offset: float = 0.0) -> np.ndarray:
    pts = []
    for a, b in SEGMENTS:
        a, b = np.array(a), np.array(b)
        length = np.linalg.norm(b - a)
        s = np.arange(offset * step, length, step)
        pts.append(a + s[:, None] / length * (b - a))
    return np.vstack(pts)


def _along_beams(ends: np.ndarray, fractions) -> np.ndarray:
    return np.vstack([SENSOR + f * (ends - SENSOR) for f in fractions])


def _patch(lengthscale: float = LENGTHSCALE):
    """One atom: hits every 0.1 m on the walls, free points along beams from the sensor,
    kernels on the walls (0.1 m apart) and in the free space between (world frame, metres)."""
    hits = _walls(0.1)
    free = _along_beams(_walls(0.25), (0.2, 0.45, 0.7, 0.9))
    wall_hinges = _walls(0.1, 0.5)
    hinges = np.vstack([wall_hinges, _along_beams(_walls(0.5, 0.5), (0.3, 0.6, 0.85))])
    c = hits.mean(0)

    def norm(P):
        return (P - c) / SCALE_M

    k = hinges.shape[0]
    gammas = np.full(k, 1.0 / (2.0 * lengthscale ** 2))
    atom = Atom(norm(hits), norm(free), norm(hinges), gammas, np.ones(k), np.full(k, 0.1), c,
                0.0, SCALE_M, 20.0, (0.0, 1.0), [*SENSOR, 0.0], "walls")
    return AtomDictionary([atom]), hits - c, free - c, hinges - c, wall_hinges.shape[0]


def _moved_hinges(coupling: CouplingConfig, degrees: float, shift) -> tuple[float, float, float]:
    """RMS displacement error (all hinges, wall hinges) and the kept fraction, for the patch
    moved by ``degrees`` about its hit centroid and ``shift`` metres (0.01 m sensor noise)."""
    atoms, hits, free, hinges, n_wall = _patch()
    R, t = rotation_matrix(np.deg2rad(degrees)), np.asarray(shift, dtype=float)
    rng = np.random.default_rng(0)

    def move(P):
        return P @ R.T + t + rng.normal(scale=0.01, size=P.shape)

    pt = ParameterTransport(atoms, coupling=coupling)
    moved, keep = pt.move_hinges(0, move(hits), move(free))
    err = ((moved - (hinges @ R.T + t)) ** 2).sum(1)
    return float(np.sqrt(err[keep].mean())), float(np.sqrt(err[:n_wall].mean())), keep.mean()


MOTIONS = [(5.0, (0.3, 0.1)), (-5.0, (-0.25, 0.3)), (7.0, (0.4, -0.2)), (-7.0, (0.1, 0.45))]


@pytest.mark.parametrize(("degrees", "shift"), MOTIONS)
def test_a_rigidly_moved_patch_is_recovered_at_the_default_eps(degrees, shift):
    assert 0.3 <= np.hypot(*shift) <= 0.5
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConvergenceWarning)   # it converges, nothing hidden
        rms, walls, kept = _moved_hinges(CouplingConfig(), degrees, shift)
    assert kept == 1.0
    assert rms <= 0.05, rms
    assert walls <= 0.02, walls


@pytest.mark.parametrize(("degrees", "shift"), MOTIONS)
def test_an_eps_that_smooths_over_a_metre_does_not_recover_it(degrees, shift):
    # 1 m^2: the displacement field blurred over about 1 m, ten kernel widths
    rms, _, _ = _moved_hinges(CouplingConfig(hq_eps=1.0), degrees, shift)
    assert rms > 0.05, rms


def test_auto_eps_is_the_squared_kernel_width_times_the_factor():
    atoms, *_ = _patch(0.1)
    wide, *_ = _patch(0.2)   # every lengthscale doubled
    eps, free_eps = CouplingConfig().eps_for(atoms)
    assert eps == free_eps == pytest.approx((AUTO_EPS_FACTOR * 0.1) ** 2)
    assert CouplingConfig().eps_for(wide)[0] == pytest.approx(4.0 * eps)
    assert atoms.median_lengthscale == pytest.approx(0.1)
    assert atoms.summary()["auto_hq_eps_m2"] == pytest.approx(eps)
    assert auto_eps(0.2, factor=3.0) == pytest.approx(0.36)
    # the transport uses it, hits and free points alike
    pt = ParameterTransport(wide).prepare()
    assert pt.coupling_eps_ == pytest.approx((4.0 * eps, 4.0 * eps))
    # an explicit number is an absolute eps, as given; a free-point eps of its own
    pt = ParameterTransport(wide, coupling=CouplingConfig(hq_eps=0.03, hq_free_eps="auto"))
    assert pt.prepare().coupling_eps_ == pytest.approx((0.03, 4.0 * eps))


@pytest.mark.parametrize(("coupling", "message"), [
    (CouplingConfig(hq_eps="Auto"), r"coupling\.hq_eps must be 'auto' or a finite number > 0 "
                                    r"\(squared metres.*got 'Auto'"),
    (CouplingConfig(hq_eps="0.01"), r"coupling\.hq_eps must be 'auto' or .*got '0\.01'"),
    (CouplingConfig(hq_eps=0.0), r"coupling\.hq_eps must be .*> 0.*got 0\.0"),
    (CouplingConfig(hq_eps=-1e-3), r"coupling\.hq_eps must be .*got -0\.001"),
    (CouplingConfig(hq_eps=float("nan")), r"coupling\.hq_eps must be .*got nan"),
    (CouplingConfig(hq_eps=float("inf")), r"coupling\.hq_eps must be .*got inf"),
    (CouplingConfig(hq_eps=True), r"coupling\.hq_eps must be .*got True"),
    (CouplingConfig(hq_eps=None), r"coupling\.hq_eps must be .*got None"),
    (CouplingConfig(hq_free_eps=[0.01]), r"coupling\.hq_free_eps must be .*got \[0\.01\]"),
    (CouplingConfig(eps_units="metres"),
     r"coupling\.eps_units must be one of \('m2', 'max-cost'\), got 'metres'"),
    (CouplingConfig(eps_units="max-cost"),
     r"coupling\.hq_eps must be a finite number > 0 \(a fraction of each problem's largest "
     r"cost, eps_units='max-cost'\), got 'auto'"),
])
def test_bad_eps_values_are_clear_errors_before_any_work(coupling, message):
    atoms, *_ = _patch()
    with pytest.raises(ValidationError, match=message):
        ParameterTransport(atoms, coupling=coupling).prepare()


def test_auto_eps_without_kernels_asks_for_a_number():
    atoms, *_ = _patch()
    a = atoms[0]
    bare = AtomDictionary([dataclasses.replace(
        a, hinges=np.zeros((0, 2)), gammas=np.zeros(0), weight_mean=np.zeros(0),
        weight_var=np.zeros(0))])
    with pytest.raises(ValidationError, match=r"hq_eps='auto' needs kernels.*give an eps in m\^2"):
        ParameterTransport(bare).prepare()
    assert ParameterTransport(bare, coupling=CouplingConfig(hq_eps=0.01)).prepare().coupling_eps_ \
        == (0.01, 0.01)


def test_an_eps_in_m2_is_the_relative_eps_times_the_largest_cost():
    # one hit coupling (no free points, no debiasing): eps e m^2 is the relative eps
    # e / max_ij |x_i - y_j|^2 (metres) of earlier releases
    atoms, hits, _, _, _ = _patch()
    R = rotation_matrix(np.deg2rad(6.0))
    target = hits @ R.T + [0.3, -0.2]
    max_cost = float(((hits[:, None, :] - target[None, :, :]) ** 2).sum(-1).max())
    hm = HingeMapConfig(oos_points="hits")
    out = []
    for cfg in (CouplingConfig(hq_eps=0.02, debias=False),
                CouplingConfig(hq_eps=0.02 / max_cost, eps_units="max-cost", debias=False)):
        out.append(ParameterTransport(atoms, coupling=cfg, hinge_map=hm).move_hinges(0, target))
    np.testing.assert_allclose(out[0][0], out[1][0], atol=1e-6)
    # and the relative one is not an eps in m^2 (a different coupling)
    other = ParameterTransport(atoms, coupling=CouplingConfig(hq_eps=0.02 / max_cost,
                                                              debias=False), hinge_map=hm)
    assert np.abs(other.move_hinges(0, target)[0] - out[0][0]).max() > 1e-3


def test_settings_of_earlier_releases_keep_their_relative_eps():
    # a coupling dict as to_dict wrote it before eps_units existed
    old = {k: v for k, v in CouplingConfig(hq_eps=5e-4).to_dict().items() if k != "eps_units"}
    cfg = CouplingConfig.from_dict(old)
    assert (cfg.hq_eps, cfg.eps_units) == (5e-4, "max-cost")
    # a partial dict without an eps is not of an earlier release
    assert CouplingConfig.from_dict({"hq_samples": 400}) == CouplingConfig(hq_samples=400)
    # this release's settings go through JSON unchanged
    for c in (CouplingConfig(), CouplingConfig(hq_eps=0.02, hq_free_eps=0.05)):
        js = json.loads(json.dumps(settings_to_json({"coupling": c})))
        assert js["coupling"]["eps_units"] == "m2"
        assert settings_from_json(js)["coupling"] == c
    # flat keywords (files from before the configs): the relative eps they meant
    got = settings_from_json({"hq_eps": 5e-4, "calibrate": "walls"})
    assert got["coupling"] == CouplingConfig(hq_eps=5e-4, eps_units="max-cost")
    assert got["hinge_map"].calibrate == "walls"
    # a file known to predate the change: its unnamed eps is the default of then
    got = settings_from_json({"coupling": {"hq_samples": 400}}, legacy_eps=True)
    assert got["coupling"] == CouplingConfig(hq_samples=400, hq_eps=LEGACY_HQ_EPS,
                                             eps_units="max-cost")
    assert legacy_coupling(got["coupling"]) == got["coupling"]
    assert "coupling" not in settings_from_json({"calibrate": "walls"})


def test_an_online_repot_file_of_the_previous_version_keeps_its_relative_eps(tmp_path,
                                                                            town_transfer):
    atoms, tgt = town_transfer
    model = OnlineRePOT(atoms, hinge_spacing=1.0).fit(tgt[:2])
    new = model.save(tmp_path / "new.npz")
    back = OnlineRePOT.load(new, atoms)
    assert back.transport_params is None or "coupling" not in back.transport_params
    # the same file as the previous version wrote it (its transport settings as they were)
    meta, arrays = load_npz(new, kind="online-repot", versions=(2,))
    old = save_npz(tmp_path / "old.npz", kind="online-repot", version=1, meta=meta,
                   arrays=arrays)
    back = OnlineRePOT.load(old, atoms)
    assert back.transport_params["coupling"] == CouplingConfig(
        hq_samples=400, hq_eps=LEGACY_HQ_EPS, eps_units="max-cost")
