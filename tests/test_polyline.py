"""shared.polyline: the path geometry every planner uses, checked as properties over random
polylines (repeated and single points among them) and on hand-made cases."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared import polyline
from shared.polyline import along, arc_length, length, lookahead_point, lookahead_vertex, project, resample, tangents

coord = st.floats(-10.0, 10.0, allow_nan=False)
point = st.tuples(coord, coord)


@st.composite
def polylines(draw, min_size: int = 1) -> np.ndarray:
    """(K, 2) polylines of up to 12 points, some of them repeated."""
    points = draw(st.lists(point, min_size=min_size, max_size=12))
    repeats = draw(st.lists(st.integers(1, 3), min_size=len(points), max_size=len(points)))
    return np.repeat(np.array(points, dtype=float), repeats, axis=0)


def dense(points: np.ndarray, per_segment: int = 200) -> np.ndarray:
    """Points every 1/per_segment of each segment, the vertices among them."""
    if len(points) == 1:
        return points
    t = np.linspace(0.0, 1.0, per_segment + 1)[:, None, None]
    return (points[:-1] + t * (points[1:] - points[:-1])).reshape(-1, 2)


@settings(max_examples=200)
@given(polylines())
def test_arc_length_starts_at_zero_grows_and_ends_at_the_length(points):
    for method in polyline.LENGTH_METHODS:
        s = arc_length(points, method)
        assert s.shape == (len(points),) and s[0] == 0.0 and np.all(np.diff(s) >= 0.0)
        assert s[-1] == pytest.approx(length(points), rel=1e-12, abs=1e-12)
    np.testing.assert_allclose(arc_length(points, "hypot"), arc_length(points, "norm"), rtol=1e-12, atol=1e-12)


@settings(max_examples=300)
@given(polylines(), point, st.booleans())
def test_along_the_projection_is_the_closest_point(points, position, with_s):
    position = np.array(position)
    s = arc_length(points)
    found = project(points, position, s if with_s else None)
    assert found.distance == pytest.approx(float(np.hypot(*(found.point - position))), abs=1e-9)
    assert found.distance <= np.hypot(*(dense(points) - position).T).min() + 1e-9
    assert 0.0 <= found.arc <= s[-1] + 1e-9 and 0 <= found.segment <= max(len(points) - 2, 0)
    np.testing.assert_allclose(along(points, s, found.arc), found.point, atol=1e-7)
    assert found.arc == pytest.approx(project(points, position, s if not with_s else None).arc, abs=1e-9)


@settings(max_examples=200)
@given(polylines(), st.lists(st.floats(-5.0, 60.0, allow_nan=False), min_size=1, max_size=8))
def test_along_stays_on_the_path_and_tangents_are_unit_or_zero(points, query):
    s, query = arc_length(points), np.array(query)
    on = along(points, s, query)
    assert on.shape == (len(query), 2)
    np.testing.assert_allclose(along(points, s, np.clip(query, 0.0, s[-1])), on)
    for p in on:
        assert project(points, p).distance < 1e-7
    norms = np.hypot(*tangents(points, s, query, 0.25).T)
    assert np.all((np.abs(norms - 1.0) < 1e-9) | (norms == 0.0))
    if s[-1] == 0.0:
        assert np.all(norms == 0.0)


@settings(max_examples=200)
@given(polylines(), st.integers(2, 40))
def test_resample_keeps_the_ends_stays_on_the_path_and_spaces_evenly(points, count):
    out = resample(points, count)
    assert out.shape == (count, 2)
    np.testing.assert_array_equal(out[0], points[0])
    s = arc_length(points, "norm")
    if s[-1] == 0.0:
        np.testing.assert_array_equal(out, np.repeat(points[:1], count, axis=0))
        return
    np.testing.assert_array_equal(out[-1], points[-1])
    np.testing.assert_allclose(out, along(points, s, np.linspace(0.0, s[-1], count)), atol=1e-12)
    assert length(out) <= length(points) + 1e-9
    for p in out:
        assert project(points, p).distance < 1e-7


@settings(max_examples=100)
@given(st.lists(st.floats(0.0, 1.0), min_size=2, max_size=12), point, point, st.integers(2, 30))
def test_resampling_a_straight_line_keeps_its_length_and_spaces_it_evenly(fractions, a, b, count):
    a, b = np.array(a), np.array(b)
    t = np.sort(np.concatenate([[0.0, 1.0], fractions]))
    out = resample(a + t[:, None] * (b - a), count)
    assert length(out) == pytest.approx(float(np.hypot(*(b - a))), abs=1e-9)
    np.testing.assert_allclose(np.hypot(*np.diff(out, axis=0).T), np.hypot(*(b - a)) / (count - 1), atol=1e-9)


def test_degenerate_polylines():
    one = np.array([[1.0, 2.0]])
    assert list(arc_length(one)) == [0.0] and length(one) == 0.0
    found = project(one, np.array([4.0, 6.0]))
    assert (found.distance, found.arc, found.segment) == (5.0, 0.0, 0) and list(found.point) == [1.0, 2.0]
    np.testing.assert_array_equal(resample(one, 3), np.repeat(one, 3, axis=0))
    np.testing.assert_array_equal(tangents(one, arc_length(one), np.array([0.0, 1.0]), 0.25), np.zeros((2, 2)))
    repeated = np.repeat(one, 4, axis=0)
    assert project(repeated, np.array([1.0, 3.0])).distance == 1.0
    np.testing.assert_array_equal(resample(repeated), repeated)
    almost = one + np.array([[0.0, 0.0], [1e-12, 0.0], [0.0, 1e-12]])
    np.testing.assert_array_equal(resample(almost, min_length=1e-9), almost)
    np.testing.assert_array_equal(resample(almost, 5, min_length=1e-9), np.repeat(one, 5, axis=0))
    with pytest.raises(ValueError, match="method"):
        arc_length(one, "manhattan")


def test_lookahead_point_follows_the_path_from_its_nearest_vertex():
    path = np.array([[0.0, 0.0], [0.0, 1.0], [0.0, 2.0], [1.0, 2.0]])
    goal = np.array([5.0, 5.0])
    np.testing.assert_allclose(lookahead_point(path, np.array([0.3, 0.9]), 1.5, goal), [0.5, 2.0])
    assert lookahead_point(path, np.array([0.3, 0.9]), 2.5, goal) is goal
    assert lookahead_point(None, np.zeros(2), 1.0, goal) is goal
    assert lookahead_point(path[:1], np.zeros(2), 0.0, goal) is goal


@settings(max_examples=200)
@given(polylines(min_size=2), point, st.floats(0.0, 20.0))
def test_lookahead_point_is_that_far_along_the_rest_of_the_path(points, position, distance):
    position, end = np.array(position), np.array([100.0, 100.0])
    nearest = int(np.argmin(np.hypot(*(points - position).T)))
    rest = arc_length(points[nearest:])
    target = lookahead_point(points, position, distance, end)
    if rest[-1] < distance:
        assert target is end
    else:
        np.testing.assert_allclose(target, along(points[nearest:], rest, distance))


def test_lookahead_vertex_is_the_first_vertex_far_enough_in_a_straight_line():
    path = np.array([[0.0, 0.0], [0.0, 0.5], [0.0, 1.0], [0.0, 1.5]])
    np.testing.assert_array_equal(lookahead_vertex(path, (0.1, 0.1), 0.9), [0.0, 1.0])
    assert lookahead_vertex(path, (0.1, 0.1), 2.0) is None
    assert lookahead_vertex(None, (0.0, 0.0), 1.0) is None
    assert lookahead_vertex(path[:1], (0.0, 0.0), 0.0) is None
