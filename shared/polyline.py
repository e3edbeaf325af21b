"""Polyline geometry: a path as (K, 2) points in metres, walked by arc length. No I/O.

One implementation of each operation the planners share: the cumulative arc length, the point and
the tangent at an arc length, the projection of a point onto the path, even respacing, and the
look-ahead point a path follower steers to. The local planners follow the global planner's path
with them, the global planner respaces, measures and tracks its own paths with them, and
``cnp-path``'s training builds its path context by the same maths as run time.

Segment lengths come in two roundings, kept apart because results recorded with each must replay
bit for bit: ``np.hypot`` (``"hypot"``: the local planners and ``cnp-path``'s context) and the
square root of the summed squares (``"norm"``, ``np.linalg.norm``: the global planner's
respacing, lengths and progress). They differ in the last bit of about one length in ten.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

LENGTH_METHODS = ("hypot", "norm")
"""The two roundings of a segment's length (module docstring)."""


def _lengths(points: np.ndarray, method: str) -> np.ndarray:
    steps = np.diff(points, axis=0)
    if method == "hypot":
        return np.hypot(*steps.T)
    if method == "norm":
        return np.linalg.norm(steps, axis=1)
    raise ValueError(f"method: one of {LENGTH_METHODS}, got {method!r}")


def arc_length(points: np.ndarray, method: str = "hypot") -> np.ndarray:
    """(K,) arc length of each point of the polyline (K, 2), m: 0 at the first, the running sum
    of the segment lengths (rounded by ``method``, ``"hypot"`` or ``"norm"``) after it."""
    return np.concatenate([[0.0], np.cumsum(_lengths(points, method))])


def length(points: np.ndarray) -> float:
    """Total length of the polyline (K, 2), m: the ``"norm"`` segment lengths summed by numpy's
    pairwise sum, so it may differ from ``arc_length(points, "norm")[-1]`` in the last bits."""
    return float(_lengths(points, "norm").sum())


def along(points: np.ndarray, s: np.ndarray, query) -> np.ndarray:
    """The points (query.shape + (2,)) at arc lengths ``query`` of the polyline (K, 2) whose
    arc lengths are ``s`` (K,), linear between vertices; a query off the path takes its nearer end."""
    query = np.clip(query, 0.0, s[-1])
    return np.stack([np.interp(query, s, points[:, 0]), np.interp(query, s, points[:, 1])], axis=-1)


def tangents(points: np.ndarray, s: np.ndarray, query, chord: float) -> np.ndarray:
    """Unit tangents (query.shape + (2,)) at arc lengths ``query`` (clamped to the path): the
    direction of the chord from ``chord`` m before to ``chord`` m after (clamped to the ends);
    zero on a path of no length.

    A segment's own direction jumps at every vertex of a coarse path; the chord's turns
    continuously as the query slides, so what is built from it does not jitter.
    """
    query = np.clip(query, 0.0, s[-1])
    if len(points) < 2 or s[-1] <= 0.0:
        return np.zeros(np.shape(query) + (2,))
    step = along(points, s, np.minimum(query + chord, s[-1])) - along(points, s, np.maximum(query - chord, 0.0))
    norm = np.hypot(step[..., 0], step[..., 1])[..., None]
    return np.where(norm > 1e-9, step / np.maximum(norm, 1e-9), 0.0)


class Projection(NamedTuple):
    """The point of a polyline nearest another point."""

    distance: float
    """m from ``position`` to the nearest point."""
    arc: float
    """m along the polyline to the nearest point."""
    segment: int
    """Index i of the segment points[i] - points[i + 1] holding it (0 on a one-point polyline)."""
    point: np.ndarray
    """(2,) the nearest point."""


def project(points: np.ndarray, position: np.ndarray, s: np.ndarray | None = None, *,
            floor: float = 1e-12) -> Projection:
    """The point of the polyline (K >= 1, 2) nearest ``position`` (2,), the first segment's on a tie.

    Its arc length is interpolated in ``s`` (the polyline's :func:`arc_length`) when given,
    else the ``"norm"`` lengths of the segments before it summed plus its share of its own (the
    global planner's progress); the two agree to rounding. ``floor`` (m^2) bounds a segment's
    squared length below in the division that places the point on it, so a repeated point
    divides by no zero.
    """
    if len(points) == 1:
        return Projection(float(np.hypot(*(position - points[0]))), 0.0, 0, points[0])
    a, b = points[:-1], points[1:]
    ab = b - a
    length2 = np.maximum((ab ** 2).sum(-1), floor)
    t = np.clip(((position - a) * ab).sum(-1) / length2, 0.0, 1.0)
    nearest = a + t[:, None] * ab
    distance = np.hypot(*(nearest - position).T)
    i = int(np.argmin(distance))
    if s is None:
        arc = float(np.linalg.norm(ab[:i], axis=1).sum() + t[i] * np.sqrt(length2[i]))
    else:
        arc = float(s[i] + t[i] * (s[i + 1] - s[i]))
    return Projection(float(distance[i]), arc, i, nearest[i])


def resample(points: np.ndarray, count: int | None = None, *, min_length: float = 0.0) -> np.ndarray:
    """``count`` points (its own point count by default) evenly spaced by arc length (``"norm"``)
    along the polyline (K, 2), its ends kept exactly.

    A polyline no longer than ``min_length`` m has nothing to spread: it comes back as it is when
    ``count`` is its point count, else as ``count`` copies of its first point.
    """
    points = np.asarray(points, dtype=np.float64)
    count = len(points) if count is None else count
    s = arc_length(points, "norm")
    if s[-1] <= min_length:
        return points.copy() if count == len(points) else np.repeat(points[:1], count, axis=0)
    even = along(points, s, np.linspace(0.0, s[-1], count))
    even[0], even[-1] = points[0], points[-1]
    return even


def lookahead_point(points: np.ndarray | None, position: np.ndarray, distance: float, end: np.ndarray) -> np.ndarray:
    """The point ``distance`` m along the polyline after its vertex nearest ``position``: what a
    path follower steers to. ``end`` (the goal) without a polyline of two points or more, or
    when it ends sooner."""
    if points is None or len(points) < 2:
        return end
    points = np.asarray(points, dtype=float).reshape(-1, 2)
    ahead = points[int(np.argmin(np.hypot(*(points - position).T))):]
    s = arc_length(ahead)
    if s[-1] < distance:
        return end
    return along(ahead, s, distance)


def lookahead_vertex(points: np.ndarray | None, position, distance: float) -> np.ndarray | None:
    """The first vertex after the one nearest ``position`` that lies ``distance`` m or more from it
    in a straight line (the SFM expert's target); None without a polyline of two points or more,
    or when no vertex is that far.

    Unlike :func:`lookahead_point` it measures straight from the robot and interpolates nothing.
    """
    if points is None or len(points) < 2:
        return None
    points = np.asarray(points, dtype=float).reshape(-1, 2)
    dist = np.hypot(*(points - np.asarray(position, dtype=float)).T)
    nearest = int(np.argmin(dist))
    ahead = np.flatnonzero(dist[nearest + 1:] >= distance)
    return points[nearest + 1 + ahead[0]] if len(ahead) else None
