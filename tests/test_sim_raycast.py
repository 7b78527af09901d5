"""Ray casting: the grid caster equals the numpy brute-force caster to 1e-9 m."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from potmap.errors import ValidationError
from potmap.sim import RayCaster, brute_force_cast, make_route, make_world
from potmap.sim._geometry import poly_segments

TOL = 1e-9


def _segments(polys):
    return np.vstack([poly_segments(np.asarray(p, dtype=float)) for p in polys])


def _both(seg, origins, angles, max_range, cell_size=None):
    rc = RayCaster(seg, cell_size=cell_size)
    return rc.cast(origins, angles, max_range), brute_force_cast(seg, origins, angles, max_range)


UNIT_BOX = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]


def test_box_from_outside_inside_and_on_the_boundary():
    seg = _segments([UNIT_BOX])
    rc = RayCaster(seg)
    # outside, straight on
    assert rc.cast([-1.0, 0.5], [0.0], 10.0)[0] == pytest.approx(1.0, abs=1e-12)
    # inside: the beam hits the polygon's own boundary
    r = rc.cast([0.5, 0.5], [0.0, np.pi / 2, np.pi, -np.pi / 2], 10.0)
    np.testing.assert_allclose(r, 0.5, atol=1e-12)
    # on the boundary: range 0
    assert rc.cast([0.5, 0.0], [np.pi / 2], 10.0)[0] == 0.0
    # nothing there: exactly max_range
    assert rc.cast([-1.0, 0.5], [np.pi], 7.5)[0] == 7.5


@pytest.mark.parametrize("origin, angle, expected", [
    ((-1.0, -1.0), np.pi / 4, np.sqrt(2.0)),   # aimed exactly at a corner
    ((-1.0, 0.0), 0.0, 1.0),                   # along the line of the bottom edge
    ((-1.0, 1.0), 0.0, 1.0),                   # along the line of the top edge
    ((2.0, 2.0), -3 * np.pi / 4, np.sqrt(2.0)),  # at the far corner from the other side
    ((0.5, -1.0), np.pi / 2, 1.0),
])
def test_beams_that_graze_corners(origin, angle, expected):
    seg = _segments([UNIT_BOX])
    got, ref = _both(seg, origin, [angle], 10.0)
    assert got[0] == pytest.approx(expected, abs=1e-9)
    assert abs(got[0] - ref[0]) <= TOL


def test_beam_through_a_triangle_tip():
    seg = _segments([[[0.0, 0.0], [2.0, 1.0], [2.0, -1.0]]])
    got, ref = _both(seg, [-1.0, 0.0], [0.0], 10.0)
    assert got[0] == pytest.approx(1.0, abs=1e-12) and abs(got[0] - ref[0]) <= TOL


def test_rays_along_grid_lines_and_through_cell_corners():
    # boxes on integer coordinates, cell size 1: many beams run along cell boundaries
    polys = [[[x, y], [x + 1, y], [x + 1, y + 1], [x, y + 1]]
             for x in range(-6, 7, 3) for y in range(-6, 7, 4)]
    seg = _segments(polys)
    rc = RayCaster(seg, cell_size=1.0)
    o, a = [], []
    for k in np.arange(-8, 9, 1.0):
        for ang in (0.0, np.pi / 2, np.pi, -np.pi / 2, np.pi / 4, -np.pi / 4, 3 * np.pi / 4):
            o.append((k, -8.0 + 0.0 * k))
            a.append(ang)
            o.append((-8.0, k))
            a.append(ang)
    o, a = np.array(o), np.array(a)
    got = rc.cast(o, a, 40.0)
    ref = brute_force_cast(seg, o, a, 40.0)
    np.testing.assert_allclose(got, ref, atol=TOL, rtol=0)
    assert (got < 40.0).mean() > 0.2


@st.composite
def worlds_and_rays(draw):
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    n_poly = draw(st.integers(1, 12))
    polys = []
    for _ in range(n_poly):
        c = rng.uniform(-20, 20, 2)
        if rng.random() < 0.3:  # an axis-aligned box (edges parallel to grid lines)
            w, h = rng.uniform(0.1, 6, 2)
            polys.append(np.array([[0, 0], [w, 0], [w, h], [0, h]]) + c)
        else:  # a star-shaped polygon
            k = int(rng.integers(3, 11))
            th = np.sort(rng.uniform(0, 2 * np.pi, k))
            r = rng.uniform(0.1, 5.0, k)
            polys.append(c + np.column_stack([r * np.cos(th), r * np.sin(th)]))
    seg = _segments(polys)
    verts = np.vstack(polys)
    n = draw(st.integers(1, 200))
    kind = rng.integers(0, 5, n)
    origins = rng.uniform(-30, 30, (n, 2))
    # inside geometry (polygon centroids), exactly on vertices
    cents = np.array([p.mean(0) for p in polys])
    origins[kind == 1] = cents[rng.integers(len(polys), size=(kind == 1).sum())]
    origins[kind == 2] = verts[rng.integers(len(verts), size=(kind == 2).sum())]
    angles = rng.uniform(-np.pi, np.pi, n)
    # aimed exactly at a vertex (grazing corners)
    aim = kind >= 3
    tgt = verts[rng.integers(len(verts), size=aim.sum())]
    d = tgt - origins[aim]
    angles[aim] = np.arctan2(d[:, 1], d[:, 0])
    # a few beams along the axes (parallel to box edges)
    axis = rng.random(n) < 0.15
    angles[axis] = rng.choice([0.0, np.pi / 2, np.pi, -np.pi / 2], axis.sum())
    max_range = draw(st.floats(0.5, 80.0))
    cell = draw(st.one_of(st.none(), st.floats(0.2, 15.0)))
    return seg, origins, angles, max_range, cell


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(worlds_and_rays())
def test_grid_caster_equals_brute_force_on_random_worlds(case):
    seg, origins, angles, max_range, cell = case
    got, ref = _both(seg, origins, angles, max_range, cell)
    assert got.shape == ref.shape
    assert np.all(got <= max_range) and np.all(got >= 0)
    assert np.max(np.abs(got - ref)) <= TOL


def test_extra_segments_are_cast_too():
    seg = _segments([UNIT_BOX])
    rc = RayCaster(seg)
    extra = _segments([[[-3, -1], [-2, -1], [-2, 1], [-3, 1]]])
    r = rc.cast([0.5, 0.5], [np.pi], 10.0, extra_segments=extra)
    assert r[0] == pytest.approx(0.5)  # the box wall is nearer
    r = rc.cast([-1.0, 0.0], [np.pi], 10.0, extra_segments=extra)
    assert r[0] == pytest.approx(1.0)
    ref = brute_force_cast(np.vstack([seg, extra]), [-1.0, 0.0], [np.pi], 10.0)
    assert abs(r[0] - ref[0]) <= TOL


def test_town_scale_equals_brute_force_and_has_enough_segments():
    w = make_world("town1", seed=0)
    seg = w.static_segments()
    assert seg.shape[0] >= 5000
    route = make_route(w, 20, random_state=4)
    ang = np.linspace(-np.pi, np.pi, 90, endpoint=False)
    o = np.repeat(route.poses[:, :2], ang.size, axis=0)
    a = (route.poses[:, 2:3] + ang).reshape(-1)
    got = w.caster().cast(o, a, 50.0)
    ref = brute_force_cast(seg, o, a, 50.0)
    assert np.max(np.abs(got - ref)) <= TOL
    assert (got < 50.0).mean() > 0.5


@pytest.mark.parametrize("segments", [np.zeros((0, 4)), [], [[0, 0, 1]], [[0, 0, np.nan, 1]]])
def test_bad_segments_raise(segments):
    with pytest.raises(ValidationError, match="segments"):
        RayCaster(segments)


def test_bad_cast_arguments_raise():
    rc = RayCaster([[0.0, -1.0, 0.0, 1.0]])
    with pytest.raises(ValidationError, match="max_range"):
        rc.cast([-1.0, 0.0], [0.0], -5.0)
    with pytest.raises(ValidationError, match="max_range"):
        rc.cast([-1.0, 0.0], [0.0], 0.0)
    with pytest.raises(ValidationError, match="origins"):
        rc.cast([[0.0, 0.0], [1.0, 1.0]], [0.0, 1.0, 2.0], 5.0)
    with pytest.raises(ValidationError, match="finite"):
        rc.cast([-1.0, 0.0], [np.nan], 5.0)
    with pytest.raises(ValidationError, match="cell_size"):
        RayCaster([[0.0, -1.0, 0.0, 1.0]], cell_size=-1.0)
    with pytest.raises(ValidationError, match="max_range"):
        brute_force_cast([[0.0, -1.0, 0.0, 1.0]], [-1.0, 0.0], [0.0], -1.0)
