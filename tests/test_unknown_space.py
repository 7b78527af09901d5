"""Maps that know what they have not seen: the prior far from the data for every model, the
bias acting only over its data, the reach of a scan, calibration metrics."""

from __future__ import annotations

import json

import numpy as np
import pytest

from potmap.data import Scan, ScanSequence
from potmap.errors import ValidationError
from potmap.evaluation.metrics import compute_metrics, expected_calibration_error, reliability
from potmap.features import area_taper, extent_of
from potmap.models import BayesianHilbertMap
from potmap.models.kernel_map import KernelMap
from potmap.sim import simulate


def room_with_an_opening(n: int = 6) -> list[Scan]:
    """A round room of radius 3 m seen from near its centre; the beams between 0.5 and 1.0 rad
    leave through an opening and return nothing (max range 30 m)."""
    angles = np.linspace(-np.pi, np.pi, 361)[:-1]
    opening = (angles > 0.5) & (angles < 1.0)
    return [Scan([0.05 * i, 0.0, 0.0], angles,
                 np.where(opening, 30.0, 3.0 - 0.05 * i * np.cos(angles)), max_range=30.0)
            for i in range(n)]


def far_points(scans) -> np.ndarray:
    """10 m outside the hits' extent on each side, and 500 m away."""
    H = np.concatenate([s.hits() for s in scans])
    lo, hi = H.min(0), H.max(0)
    c = 0.5 * (lo + hi)
    return np.array([[hi[0] + 10, c[1]], [lo[0] - 10, c[1]], [c[0], hi[1] + 10],
                     [c[0], lo[1] - 10], [c[0] + 500, c[1]], [c[0], c[1] - 500]])


def assert_unknown(model, scans) -> None:
    p, sd = model.predict_std(far_points(scans))
    assert np.all(np.abs(p - 0.5) <= 0.05), p
    assert np.all(sd >= 0.25), sd


@pytest.fixture(scope="module")
def building():
    return simulate("indoor", n_scans=20, seed=3)


# ------------------------------------------------------------------ every model, far away
def test_bhm_far_from_data_is_the_prior(building):
    m = BayesianHilbertMap().fit_scans(building, random_state=0)
    assert m.bias and m.extent_ is not None
    assert_unknown(m, building)
    assert_unknown(m.to_kernel_map(untouched="lattice"), building)
    # inside its data the learned background holds: the middle of the building is known
    c = np.concatenate([s.hits() for s in building]).mean(0)
    assert m.bias_taper(c[None])[0] == 1.0


def test_a_global_bias_claims_the_background_everywhere(building):
    """The ablation: the same map with its bias everywhere (``bias_reach=inf``) is confident
    500 m away, which is what the fade prevents."""
    Q = far_points(building)[4:]
    glob = BayesianHilbertMap(bias_reach=np.inf).fit_scans(building, random_state=0)
    faded = BayesianHilbertMap().fit_scans(building, random_state=0)
    np.testing.assert_array_equal(glob.mean_, faded.mean_)  # the same fit
    assert abs(glob.mean_[-1]) > 0.05
    np.testing.assert_allclose(glob.predict_logit(Q)[0], glob.mean_[-1], rtol=1e-12)
    assert np.all(faded.predict_logit(Q)[0] == 0.0)


def test_full_covariance_bhm_far_from_data_is_the_prior():
    rng = np.random.default_rng(0)
    X = rng.uniform(0, 4, (300, 2))
    y = (X[:, 0] > 2).astype(int)
    m = BayesianHilbertMap(hinge_spacing=0.5, covariance="full").fit(X, y)
    p, sd = m.predict_std([[14.0, 2.0], [500.0, 2.0]])
    assert np.all(np.abs(p - 0.5) <= 0.05) and np.all(sd >= 0.25)


def test_abhm_far_from_data_is_the_prior(building):
    from potmap.api import fit_dataset

    m = fit_dataset(ScanSequence(list(building)[:6]), "abhm",
                    params={"n_steps": 5, "region_size": 6.0})
    assert_unknown(m, list(building)[:6])


def test_transport_maps_far_from_data_are_the_prior(town_transfer):
    from potmap.models.repot import RePOT
    from potmap.transport import ParameterTransport
    from potmap.transport.repot_online import OnlineRePOT

    atoms, tgt = town_transfer
    scans = list(tgt)[:5]
    pt = ParameterTransport(atoms, random_state=0).fit(scans)
    assert_unknown(pt.kernel_map_, scans)
    from potmap.data import scans_to_points

    pts = scans_to_points(scans, random_state=0)
    rep = RePOT(pt.kernel_map_).fit(pts.X, pts.y)
    assert_unknown(rep.kernel_map_, scans)
    online = OnlineRePOT(atoms, bias=True).fit(scans)
    assert_unknown(online, scans)
    assert_unknown(online.to_kernel_map(), scans)


def test_tile_store_far_from_data_is_the_prior(building, tmp_path):
    from potmap.mapping.tiles import TileStore

    km = BayesianHilbertMap().fit_scans(building, random_state=0).to_kernel_map()
    store = TileStore(tmp_path / "s", tile_size=4.0)
    store.add(km, scan_ids="all")
    assert_unknown(store, building)
    assert_unknown(TileStore(tmp_path / "s").to_kernel_map(), building)
    # the bias acts where it was learned, in the store as in the map
    c = np.concatenate([s.hits() for s in building]).mean(0)[None]
    np.testing.assert_allclose(store.predict_logit(c)[0], km.predict_logit(c)[0], atol=1e-9)


# ------------------------------------------------------------------ the bias and its extent
def test_area_taper_and_extent():
    t = area_taper(np.array([[1.0, 1.0], [5.0, 1.0], [2.0 + 30.0, 1.0]]), (0, 0, 2, 2), 3.0)
    assert t[0] == 1.0 and np.isclose(t[1], np.exp(-9 / 18)) and t[2] < 1e-20
    assert np.all(area_taper(np.zeros((2, 2)) + 1e3, None) == 1.0)
    assert np.all(area_taper(np.zeros((2, 2)) + 1e3, (0, 0, 1, 1), np.inf) == 1.0)
    assert extent_of(np.zeros((0, 2))) is None
    assert extent_of(np.zeros((0, 2)), (0, 0, 1, 1)) == (0.0, 0.0, 1.0, 1.0)


def test_the_bias_extent_grows_with_the_scans(building):
    m = BayesianHilbertMap()
    from potmap.data import scan_to_points

    first = scan_to_points(building[0], random_state=0)
    m.partial_fit(first.X, first.y)
    e0 = m.extent_
    assert e0 == extent_of(first.X)
    later = scan_to_points(building[10], random_state=0)
    m.partial_fit(later.X, later.y)
    assert m.extent_ == extent_of(np.r_[first.X, later.X])


def test_kernel_map_file_keeps_where_the_bias_acts(tmp_path):
    km = KernelMap([[0.0, 0.0]], [1.0], [2.0], [0.1], -2.0, 0.01, bias_extent=(0, 0, 1, 1),
                   bias_reach=2.0)
    back = KernelMap.load(km.save(tmp_path / "k.npz"))
    assert back.bias_extent == (0.0, 0.0, 1.0, 1.0) and back.bias_reach == 2.0
    X = np.array([[0.5, 0.5], [30.0, 0.5]])
    np.testing.assert_array_equal(back.predict_logit(X)[0], km.predict_logit(X)[0])
    mean = km.predict_logit(X)[0]
    assert mean[0] == pytest.approx(-2.0 + 2.0 * np.exp(-0.5)) and abs(mean[1]) < 1e-12
    for key in ("select", "with_lattice_kernels", "with_background"):
        other = getattr(km, key)(np.ones(1, bool)) if key == "select" else getattr(km, key)()
        assert other.bias_extent == km.bias_extent and other.bias_reach == 2.0


@pytest.mark.parametrize(("kw", "match"), [
    ({"bias_extent": (0, 0, 1)}, "bias_extent"), ({"bias_extent": (2, 0, 1, 1)}, "bias_extent"),
    ({"bias_extent": (0, 0, np.nan, 1)}, "bias_extent"), ({"bias_reach": 0}, "bias_reach"),
    ({"bias_reach": -1.0}, "bias_reach"), ({"bias_reach": "far"}, "bias_reach")])
def test_bad_bias_extent(kw, match):
    with pytest.raises(ValidationError, match=match):
        KernelMap([[0.0, 0.0]], [1.0], [2.0], [0.1], **kw)


@pytest.mark.parametrize("value", [0, -1.0, np.nan, "x"])
def test_bad_bias_reach_of_bhm(value):
    with pytest.raises(ValidationError, match="bias_reach"):
        BayesianHilbertMap(bias_reach=value).fit(np.zeros((4, 2)), np.array([0, 1, 0, 1]))


# ------------------------------------------------------------------ beams without a return
def test_reach_is_the_quantile_of_the_hit_ranges():
    angles = np.linspace(-1, 1, 11)
    ranges = np.r_[np.arange(1.0, 11.0), 30.0]  # the last beam returns nothing
    s = Scan([0.0, 0.0, 0.0], angles, ranges, max_range=30.0)
    assert np.isclose(s.reach(), np.quantile(np.arange(1.0, 11.0), 0.9))
    ends = s.observed_endpoints()
    assert np.isclose(np.hypot(*ends[-1]), s.reach())
    np.testing.assert_allclose(ends[:-1], s.endpoints()[:-1])
    blind = Scan([0.0, 0.0, 0.0], angles, np.full(11, 30.0), max_range=30.0)
    assert blind.reach() == 0.0


def test_bounds_follow_the_observed_space_not_the_sensor_range():
    scans = ScanSequence(room_with_an_opening())
    lo_x, lo_y, hi_x, hi_y = scans.bounds()
    assert max(hi_x - lo_x, hi_y - lo_y) < 7.0  # not the 30 m of the no-return beams
    x0, y0, x1, y1 = scans.bounds(max_range=30.0)
    assert y1 - y0 > 25.0


def test_cells_beyond_the_cap_of_an_opening_are_unknown(tmp_path):
    """Beams that leave through an opening return nothing: the export marks the space more
    than the cap beyond the opening unknown, not free."""
    from potmap.export import export_map, read_ros_map

    scans = room_with_an_opening()
    cap = scans[0].reach()
    assert 2.9 < cap < 3.3
    m = BayesianHilbertMap().fit_scans(scans, random_state=0)
    files = export_map(m, tmp_path / "m", "pgm", resolution=0.25,
                       area=(-20.0, -20.0, 20.0, 20.0))
    grid, res, origin = read_ros_map(files[1])
    for d, ang in ((3.0 + cap + 0.5, 0.65), (3.0 + cap + 0.5, 0.85), (12.0, 0.75)):
        x, y = d * np.cos(ang), d * np.sin(ang)
        cell = grid[int((y - origin[1]) / res), int((x - origin[0]) / res)]
        assert cell == -1, (ang, cell)
    # and free space inside the cap is mapped free
    x, y = 0.5 * cap * np.cos(0.75), 0.5 * cap * np.sin(0.75)
    cell = grid[int((y - origin[1]) / res), int((x - origin[0]) / res)]
    assert cell == 0


# ------------------------------------------------------------------ calibration
def test_ece_of_calibrated_and_of_overconfident_probabilities():
    rng = np.random.default_rng(0)
    p = rng.uniform(0, 1, 200_000)
    y = (rng.uniform(0, 1, p.size) < p).astype(int)
    assert expected_calibration_error(y, p) < 0.01
    over = np.where(p > 0.5, 1.0, 0.0)  # the same ranking, claimed certain
    assert expected_calibration_error(y, over) > 0.2
    n, conf, freq = reliability(y, p)
    assert n.sum() == p.size and n.size == 15
    assert np.nanmax(np.abs(conf - freq)) < 0.02
    assert compute_metrics(y, p).ece == pytest.approx(expected_calibration_error(y, p))


def test_evaluate_reports_ece(building):
    from potmap.evaluation.runner import evaluate

    r = evaluate(building, "bhm", protocol="beams", seed=0, measure_query=False)
    assert 0.0 <= r.ece < 0.2 and "ece" in r.as_dict()


# ------------------------------------------------------------------ the command line
def test_cli_evaluate_reports_ece_and_draws_the_reliability_diagram(tmp_path):
    from typer.testing import CliRunner

    from potmap.cli import app

    runner = CliRunner()
    data = tmp_path / "s.npz"
    assert runner.invoke(app, ["simulate", "--world", "indoor", "--scans", "8",
                               "--out", str(data)]).exit_code == 0
    png = tmp_path / "rel.png"
    r = runner.invoke(app, ["evaluate", str(data), "--plot-calibration", str(png), "--json"])
    assert r.exit_code == 0, r.output
    doc = json.loads(r.output.strip().splitlines()[-1])
    assert 0 <= doc["ece"] < 0.2 and sum(doc["reliability"]["counts"]) == doc["n_test"]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # an unwritable target is refused before any work, and nothing is written
    bad = tmp_path / "missing" / "rel.png"
    r = runner.invoke(app, ["evaluate", str(data), "--plot-calibration", str(bad)])
    assert r.exit_code == 2 and "--plot-calibration" in r.output and not bad.parent.exists()
    r = runner.invoke(app, ["evaluate", str(data), "--plot-calibration", str(tmp_path)])
    assert r.exit_code == 2 and "--plot-calibration" in r.output


def test_fit_help_names_the_no_return_cap():
    from typer.testing import CliRunner

    from potmap.cli import app

    out = CliRunner().invoke(app, ["fit", "--help"], terminal_width=200).output
    assert "reach" in out and "quantile" in out and "hit ranges" in out


def test_plot_draws_unknown_space_grey(building, tmp_path):
    """The probability panel shows unknown cells (std above the threshold) in grey, not as
    a colour of the probability scale."""
    from potmap.plotting import plot_map

    m = BayesianHilbertMap().fit_scans(building, random_state=0)
    H = np.concatenate([s.hits() for s in building])
    lo, hi = H.min(0) - 12.0, H.max(0) + 12.0
    import matplotlib.image as mpimg

    out = plot_map(m, tmp_path / "m.png", area=(lo[0], lo[1], hi[0], hi[1]), resolution=0.25)
    img = mpimg.imread(out)[..., :3]
    grey = (np.abs(img - 0.6).max(-1) < 0.02)
    assert grey.mean() > 0.2  # the margin around the building is unknown


def test_a_real_logs_export_covers_its_hits_not_its_no_return_beams(shared_data, tmp_path):
    """The default area of a map is its data's extent plus a margin: at most 1.5 x the hits'
    extent in each axis on a dev log (freiburg-campus: 15 % of its beams return nothing)."""
    from potmap.api import fit_dataset
    from potmap.data import ScanSequence
    from potmap.export import export_map, read_ros_map
    from potmap.io import load_carmen

    path = shared_data / "radish-carmen-2d" / "freiburg-campus-corrected.log.gz"
    if not path.exists():
        pytest.skip(f"{path} absent")
    seq = ScanSequence(list(load_carmen(path))[:60])
    H = np.concatenate([s.hits() for s in seq])
    extent = H.max(0) - H.min(0)
    files = export_map(fit_dataset(seq, "bhm"), tmp_path / "m", "pgm")
    grid, res, _ = read_ros_map(files[1])
    covered = np.array(grid.shape[::-1]) * res
    assert (covered <= 1.5 * extent).all(), (covered, extent)
