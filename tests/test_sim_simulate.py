"""simulate(), scan files, world regeneration, plotting and the end-to-end BHM check."""

from __future__ import annotations

import json

import numpy as np
import pytest

from potmap.data import ScanSequence
from potmap.errors import ValidationError
from potmap.io.scanfile import load_scans, save_scans
from potmap.sim import Lidar, World, make_world, plot_world, simulate, world_from_metadata


def test_simulate_returns_scans_with_metadata_to_regenerate_the_world():
    seq = simulate("town1", n_scans=20, n_beams=90, seed=3)
    assert isinstance(seq, ScanSequence) and len(seq) == 20
    assert all(s.n_beams == 90 and s.max_range == 50.0 for s in seq)
    np.testing.assert_allclose(np.diff(seq.times), 0.1)
    meta = seq.metadata
    json.dumps(meta)  # JSON-serialisable, no pickle needed
    assert meta["world"] == "town1" and meta["seed"] == 3 and meta["lidar"]["n_beams"] == 90
    w = world_from_metadata(meta)
    assert w.n_segments == meta["n_segments"]
    np.testing.assert_array_equal(w.static_segments(), make_world("town1", 3).static_segments())
    hit = np.concatenate([s.ranges < s.max_range for s in seq])
    assert 0.3 < hit.mean() < 1.0


def test_simulate_is_deterministic_for_a_seed():
    a = simulate("town2", n_scans=15, n_beams=60, seed=7, dynamic=5)
    b = simulate("town2", n_scans=15, n_beams=60, seed=7, dynamic=5)
    c = simulate("town2", n_scans=15, n_beams=60, seed=8, dynamic=5)
    np.testing.assert_array_equal(np.stack([s.ranges for s in a]),
                                  np.stack([s.ranges for s in b]))
    np.testing.assert_array_equal(a.poses, b.poses)
    assert not np.array_equal(a.poses, c.poses)


def test_indoor_defaults_and_overrides():
    seq = simulate("indoor", n_scans=10, seed=1, room_width=(5.0, 7.0))
    s = seq[0]
    assert s.n_beams == 360 and s.max_range == 30.0
    assert np.ptp(s.angles) == pytest.approx(np.radians(270.0))
    assert seq.metadata["params"]["room_width"] == [5.0, 7.0]
    assert world_from_metadata(seq.metadata).params["room_width"] == [5.0, 7.0]
    assert np.mean(s.returned) > 0.9  # walls all around


def test_file_round_trip(tmp_path):
    seq = simulate("town1", n_scans=8, n_beams=45, seed=2, dynamic=3)
    path = save_scans(tmp_path / "sim.npz", seq)
    back = load_scans(path)
    assert len(back) == 8
    np.testing.assert_array_equal(back.poses, seq.poses)
    np.testing.assert_array_equal(np.stack([s.ranges for s in back]),
                                  np.stack([s.ranges for s in seq]))
    np.testing.assert_array_equal(back.times, seq.times)
    assert back.metadata == json.loads(json.dumps(seq.metadata))
    w = world_from_metadata(back.metadata)
    assert len(w.agents) == 3
    with np.load(path, allow_pickle=False) as z:  # plain arrays, loadable without pickle
        assert {"poses", "angles", "ranges", "times", "max_range"} <= set(z.files)


def test_simulating_a_world_object_records_how_to_rebuild_it():
    w = make_world("town2", seed=4)
    seq = simulate(w, n_scans=5, n_beams=30, seed=9, dynamic=3)
    assert not w.agents  # the caller's world is not modified
    meta = seq.metadata
    assert meta["world"] == "town2" and meta["world_seed"] == 4 and meta["seed"] == 9
    back = world_from_metadata(meta)
    assert len(back.agents) == 3
    t = seq[2].time
    again = simulate(back, n_scans=5, n_beams=30, seed=9)
    np.testing.assert_array_equal(again[2].ranges, seq[2].ranges)
    np.testing.assert_allclose(back.agents[0].pose(t), world_from_metadata(meta).agents[0].pose(t))
    custom = World([[[0, 0], [1, 0], [1, 1], [0, 1]]], roads=w.roads, bounds=w.bounds)
    s2 = simulate(custom, n_scans=3, n_beams=10, seed=0)
    assert s2.metadata["world"] is None
    with pytest.raises(ValidationError, match="preset"):
        world_from_metadata(s2.metadata)


def test_plot_world(tmp_path):
    seq = simulate("town2", n_scans=10, n_beams=60, seed=0, dynamic=4)
    path = save_scans(tmp_path / "s.npz", seq)
    out = plot_world(load_scans(path), tmp_path / "world.png", n_scans=3)
    assert out.exists() and out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    out2 = plot_world(make_world("indoor", 0), tmp_path / "indoor.png")
    assert out2.stat().st_size > 10_000
    with pytest.raises(ValidationError, match="world_or_scans"):
        plot_world(42, tmp_path / "x.png")


def test_simulate_bad_parameters_raise():
    with pytest.raises(ValidationError, match="n_beams"):
        simulate("town1", n_scans=2, n_beams=0)
    with pytest.raises(ValidationError, match="n_scans"):
        simulate("town1", n_scans=0)
    with pytest.raises(ValidationError, match="world must be one of"):
        simulate("mars", n_scans=2)
    with pytest.raises(ValidationError, match="max_range"):
        simulate("town1", n_scans=2, lidar=Lidar(max_range=-1.0))
    with pytest.raises(ValidationError, match="dynamic"):
        simulate("town1", n_scans=2, dynamic=-1)
    with pytest.raises(ValidationError, match="preset"):
        world_from_metadata({"world": "town1"})
    box = World([[[0, 0], [1, 0], [1, 1], [0, 1]]])
    with pytest.raises(ValidationError, match="road network"):
        simulate(box, n_scans=2)


def test_end_to_end_town1_bhm_auc_on_held_out_beams():
    from potmap.evaluation.runner import evaluate

    seq = simulate("town1", n_scans=60, seed=0)
    r = evaluate(seq, "bhm", protocol="beams", seed=0, measure_query=False)
    assert r.n_test > 5000
    assert r.auc >= 0.95 and r.nll < 0.3
