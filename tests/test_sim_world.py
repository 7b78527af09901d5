"""Worlds, presets, routes, agents and the LIDAR model of potmap.sim."""

from __future__ import annotations

import json

import numpy as np
import pytest

from potmap.data import Scan
from potmap.errors import ValidationError
from potmap.sim import (
    Agent,
    Lidar,
    World,
    brute_force_cast,
    car_footprint,
    make_route,
    make_world,
    route_from_waypoints,
)
from potmap.sim._geometry import point_segment_distance, poly_segments, thick_segment

BOX = [[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0]]


# ----------------------------------------------------------------------------- presets
@pytest.mark.parametrize("name", ["town1", "town2", "indoor"])
def test_presets_are_deterministic_for_a_seed(name):
    a, b, c = make_world(name, seed=5), make_world(name, seed=5), make_world(name, seed=6)
    assert a.n_segments == b.n_segments
    np.testing.assert_array_equal(a.static_segments(0.0), b.static_segments(0.0))
    assert a.kinds == b.kinds
    assert a.n_segments != c.n_segments or not np.array_equal(
        a.static_segments(0.0), c.static_segments(0.0))
    json.dumps(a.describe())  # JSON-serialisable


def test_town1_is_a_regular_grid_with_all_the_furniture_of_a_street():
    w = make_world("town1", seed=0)
    x0, y0, x1, y1 = w.bounds
    assert 280 <= x1 - x0 <= 360 and 280 <= y1 - y0 <= 360
    kinds = w.kind_counts()
    for k in ("building", "kerb", "wall", "fence", "parked_car", "pole", "tree"):
        assert kinds.get(k, 0) > 0, k
    assert w.static_segments().shape[0] >= 5000
    net = w.roads
    assert all(len(r.centerline) == 2 for r in net.roads)  # straight streets
    deg = [net.degree(i) for i in range(len(net.nodes))]
    assert sorted(set(deg)) == [2, 3, 4]  # corners, edges, interior crossings
    xs = np.unique(net.nodes[:, 0].round(6))
    assert np.allclose(np.diff(xs), np.diff(xs)[0])  # equal blocks
    # buildings are set back from the kerbs: no building vertex on a street
    cl = net.centerline_segments()
    bverts = np.vstack([p for p, k in zip(w.polygons, w.kinds, strict=True) if k == "building"])
    assert point_segment_distance(bverts, cl).min() >= 0.5 * 14.0 + 4.0


def test_town2_has_uneven_blocks_t_junctions_and_a_curved_road():
    w = make_world("town2", seed=0)
    net = w.roads
    xs = np.unique(net.nodes[:, 0].round(6))
    assert np.ptp(np.diff(xs)) > 10  # different block sizes
    interior = [i for i in range(len(net.nodes)) if net.degree(i) == 3
                and w.bounds[0] + 30 < net.nodes[i, 0] < w.bounds[2] - 30
                and w.bounds[1] + 30 < net.nodes[i, 1] < w.bounds[3] - 30]
    assert len(interior) >= 2  # T-junctions inside the town
    assert any(len(r.centerline) > 2 for r in net.roads)  # the curved road
    assert w.static_segments().shape[0] >= 5000


def test_indoor_has_rooms_corridors_doorways_and_furniture():
    w = make_world("indoor", seed=0)
    kinds = w.kind_counts()
    assert kinds["wall"] > 20 and kinds["furniture"] > 10
    net = w.roads
    doors = [r for r in net.roads if r.kind == "door"]
    assert len(doors) >= 15 and all(r.width == pytest.approx(0.9) for r in doors)
    assert all(r.width == pytest.approx(2.0) for r in net.roads if r.kind == "corridor")
    # a doorway is open: the middle of each door stub's wall crossing is free space
    door_pts = np.array([r.centerline[1] for r in doors])
    assert not w.occupied(door_pts, height=0.0).any()
    # room centres are free; corridor centrelines are free
    centres = np.array([r.centerline[-1] for r in doors])
    assert not w.occupied(centres, height=0.0).any()


def test_overrides_change_the_world_and_bad_ones_raise():
    w = make_world("town1", seed=0, street_width=16.0, tree_prob=0.0, spacing_x=[80.0] * 3)
    assert w.params["street_width"] == 16.0
    assert "tree" not in w.kind_counts()
    assert make_world("indoor", seed=0, cross_corridors=2).params["cross_corridors"] == 2
    with pytest.raises(ValidationError, match="unknown parameter 'bogus'.*allowed"):
        make_world("town1", bogus=1)
    with pytest.raises(ValidationError, match="street_width"):
        make_world("town1", street_width=-3.0)
    with pytest.raises(ValidationError, match="world must be one of"):
        make_world("town9")
    with pytest.raises(ValidationError, match="room_width"):
        make_world("indoor", room_width=(6.0, 4.0))
    with pytest.raises(ValidationError, match="too small"):
        make_world("indoor", width=12.0)


# ----------------------------------------------------------------------------- world
def test_occupied_ground_truth_and_heights():
    kerb = [[5.0, 0.0], [6.0, 0.0], [6.0, 0.2], [5.0, 0.2]]
    w = World([BOX, kerb], kinds=["building", "kerb"], heights=[10.0, 0.15])
    got = w.occupied([[2.0, 2.0], [4.5, 2.0], [5.5, 0.1], [-1.0, 0.0]])
    assert got.tolist() == [True, False, False, False]  # a kerb is below the scan plane
    assert w.occupied([[5.5, 0.1]], height=0.0).tolist() == [True]
    assert w.static_segments().shape == (4, 4)
    assert w.static_segments(0.0).shape == (8, 4)


def test_empty_and_bad_worlds_raise():
    with pytest.raises(ValidationError, match="empty"):
        World([])
    with pytest.raises(ValidationError, match=r"polygons\[0\]"):
        World([[[0, 0], [1, 1]]])
    with pytest.raises(ValidationError, match="kinds"):
        World([BOX], kinds=["a", "b"])
    with pytest.raises(ValidationError, match="heights"):
        World([BOX], heights=[-1.0])
    with pytest.raises(ValidationError, match="bounds"):
        World([BOX], bounds=(1, 1, 0, 0))
    w = World([BOX], heights=[0.2])
    with pytest.raises(ValidationError, match="no polygon is taller"):
        Lidar().scan(w, (10.0, 10.0, 0.0))


# ----------------------------------------------------------------------------- routes
def test_town_route_keeps_right_at_a_fixed_rate_and_turns():
    w = make_world("town1", seed=0)
    r = make_route(w, 1500, random_state=2)
    assert r.poses.shape == (1500, 3)
    np.testing.assert_allclose(np.diff(r.times), 0.1)
    step = np.hypot(*np.diff(r.poses[:, :2], axis=0).T)
    assert np.all(step <= 0.8 + 1e-9) and np.all(step > 0.75)  # 8 m/s * 0.1 s (chords on turns)
    d = point_segment_distance(r.poses[:, :2], w.roads.centerline_segments())
    assert np.median(d) == pytest.approx(1.75, abs=1e-6)  # right-hand lane centre
    # keeps to the right: the centreline is on the vehicle's left
    left = np.column_stack([-np.sin(r.poses[:, 2]), np.cos(r.poses[:, 2])])
    probe = r.poses[:, :2] + 1.75 * left
    assert np.median(point_segment_distance(probe, w.roads.centerline_segments())) < 0.1
    turn = np.abs(np.angle(np.exp(1j * (r.poses[-1, 2] - r.poses[0, 2]))))
    heading_changes = np.abs(np.angle(np.exp(1j * np.diff(r.poses[:, 2])))).sum()
    assert heading_changes > np.pi / 2 or turn > 0.5  # it turned at junctions
    assert w.inside_bounds(r.poses[:, :2]).all()
    assert not w.occupied(r.poses[:, :2], height=0.0).any()


def test_indoor_route_walks_corridors_and_visits_rooms():
    w = make_world("indoor", seed=1)
    r = make_route(w, 1500, random_state=0)
    np.testing.assert_allclose(np.diff(r.times), 0.2)
    assert not w.occupied(r.poses[:, :2], height=0.0).any()
    corr = w.roads.centerline_segments(kinds=("corridor",))
    d = point_segment_distance(r.poses[:, :2], corr)
    assert np.mean(d < 0.05) > 0.3  # mostly on corridor centrelines
    assert d.max() > 2.0  # and into rooms


def test_route_determinism_and_errors():
    w = make_world("town2", seed=0)
    a, b = make_route(w, 50, random_state=3), make_route(w, 50, random_state=3)
    np.testing.assert_array_equal(a.poses, b.poses)
    with pytest.raises(ValidationError, match="n_poses"):
        make_route(w, 0)
    with pytest.raises(ValidationError, match="speed"):
        make_route(w, 10, speed=-1.0)
    box = World([BOX], bounds=(-5, -5, 10, 10))
    with pytest.raises(ValidationError, match="leaves the map"):
        route_from_waypoints(box, [[-4.0, -3.0], [20.0, -3.0]], speed=1.0, dt=0.5)
    with pytest.raises(ValidationError, match="obstacle"):
        route_from_waypoints(box, [[-4.0, 2.0], [8.0, 2.0]], speed=1.0, dt=0.5)
    with pytest.raises(ValidationError, match="road network"):
        make_route(box, 10)
    ok = route_from_waypoints(box, [[-4.0, -3.0], [8.0, -3.0]], speed=1.0, dt=0.5)
    assert len(ok) == 25 and ok.poses[0, 2] == pytest.approx(0.0)


# ----------------------------------------------------------------------------- agents
def test_agent_is_where_it_should_be_at_time_t():
    a = Agent(car_footprint(4.0, 2.0), [[-20.0, 10.0], [40.0, 10.0]], speed=5.0, s0=0.0)
    np.testing.assert_allclose(a.pose(0.0), [-20.0, 10.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(a.pose(4.0), [0.0, 10.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(a.pose(100.0)[:2], [40.0, 10.0])  # stops at the end
    walls = [thick_segment(p, q, 0.2) for p, q in (((-30, -30), (50, -30)), ((50, -30), (50, 30)),
                                                  ((50, 30), (-30, 30)), ((-30, 30), (-30, -30)))]
    w = World(walls + [np.array(BOX) + [10.0, -20.0]], bounds=(-31, -31, 51, 31), agents=[a])
    assert w.occupied([[0.0, 10.0]], t=4.0).tolist() == [True]
    assert w.occupied([[0.0, 10.0]], t=0.0).tolist() == [False]
    assert w.occupied([[0.0, 10.0]], t=4.0, dynamic=False).tolist() == [False]
    lidar = Lidar(n_beams=4, fov=2 * np.pi, max_range=60.0, range_noise_std=0.0)
    # beam i=3 points at +pi/2 from heading 0: straight up at the agent's position
    s_at = lidar.scan(w, (0.0, 0.0, 0.0), t=4.0)
    s_before = lidar.scan(w, (0.0, 0.0, 0.0), t=0.0)
    up = int(np.argmin(np.abs(lidar.angles - np.pi / 2)))
    assert s_at.ranges[up] == pytest.approx(9.0)  # the car's near side (y = 10 - 1)
    assert s_before.ranges[up] == pytest.approx(29.9)  # the room wall
    assert s_at.time == 4.0


def test_dynamic_scans_equal_brute_force_against_geometry_at_t():
    w = make_world("town1", seed=0, dynamic=120)
    route = make_route(w, 60, random_state=1)
    lidar = Lidar(n_beams=120, range_noise_std=0.0)
    seen = 0
    for pose, t in zip(route.poses[::6], route.times[::6], strict=True):
        s = lidar.scan(w, pose, t)
        near = [poly_segments(a.polygon(t)) for a in w.agents
                if not w.with_agents([a]).occupied(s.origin[None], t)[0]]
        seg = np.vstack([w.static_segments()] + near)
        ref = brute_force_cast(seg, s.origin, s.world_angles(), lidar.max_range)
        assert np.max(np.abs(ref - s.ranges)) <= 1e-9
        static = w.caster().cast(s.origin, s.world_angles(), lidar.max_range)
        seen += int((np.abs(static - s.ranges) > 1e-6).sum())
    assert seen > 0  # some beams did hit moving agents


# ----------------------------------------------------------------------------- lidar
def test_lidar_beams_noise_dropouts_and_mount_offset():
    room = [[-10, -10], [10, -10], [10, 10], [-10, 10]]
    w = World([room], bounds=(-11, -11, 11, 11))
    lid = Lidar(n_beams=360, max_range=30.0, range_noise_std=0.5, dropout_prob=0.2)
    s = lid.scan(w, (0.0, 0.0, 0.3), rng=0)
    assert isinstance(s, Scan) and s.n_beams == 360
    hit = s.ranges < 30.0
    assert 0.7 < hit.mean() < 0.9  # 20% dropouts
    assert np.all(s.ranges[~hit] == 30.0)  # no return: exactly max_range
    assert np.all(s.ranges >= 0) and np.all(s.ranges[hit] < 30.0)
    # huge noise can't push a return below 0 or out to max_range (no return)
    loud = Lidar(n_beams=90, max_range=15.0, range_noise_std=5.0).scan(w, (0.0, 0.0, 0.0), rng=1)
    assert loud.returned.all() and np.all(loud.ranges > 0) and np.all(loud.ranges < 15.0)
    # angles: full circle spaced 2 pi / n; partial fov end to end
    np.testing.assert_allclose(np.diff(Lidar(n_beams=8).angles), np.pi / 4)
    a = Lidar(n_beams=5, fov=np.pi).angles
    assert a[0] == pytest.approx(-np.pi / 2) and a[-1] == pytest.approx(np.pi / 2)
    # mounting offset: 1 m ahead of a vehicle facing +y
    m = Lidar(n_beams=4, mount_offset=(1.0, 0.0, np.pi / 2), range_noise_std=0.0)
    sp = m.sensor_pose((0.0, 0.0, np.pi / 2))
    np.testing.assert_allclose(sp[:2], [0.0, 1.0], atol=1e-12)
    assert np.cos(sp[2]) == pytest.approx(-1.0)  # facing -x
    sc = m.scan(w, (0.0, 0.0, np.pi / 2))
    np.testing.assert_allclose(sc.pose, sp, atol=1e-12)
    assert sc.ranges[0] == pytest.approx(10.0)  # angle -pi relative to heading pi: +x wall


@pytest.mark.parametrize("kwargs, name", [
    ({"n_beams": 0}, "n_beams"), ({"max_range": -5.0}, "max_range"), ({"fov": 7.0}, "fov"),
    ({"fov": 0.0}, "fov"), ({"range_noise_std": -0.1}, "range_noise_std"),
    ({"dropout_prob": 1.5}, "dropout_prob"), ({"mount_offset": (0.0, 1.0)}, "mount_offset"),
])
def test_lidar_bad_parameters_raise(kwargs, name):
    with pytest.raises(ValidationError, match=name):
        Lidar(**kwargs)
