"""Paths among circular obstacles in a rectangular room: the swept clearance of the robot disc
along a polyline and an elastic-band repair. No I/O, no models; the global planners
(``learned.py``) and the :class:`~services.global_planner.core.Replanner` share them. A
polyline's length, respacing and projection are ``shared.polyline``.

Obstacles are (N, 5) rows x, y, radius, vx, vy (rows of radius <= 0 are padding); a room is (4,)
x_min, x_max, y_min, y_max.
"""

from __future__ import annotations

import numpy as np

from shared import scenarios
from shared.errors import require_numbers
from shared.planning import ROBOT_RADIUS
from shared.polyline import resample

DEFAULT_ROOM = np.array(scenarios.DEFAULT_ROOM)
CLEARANCE_MARGIN = 0.05
"""m beyond the robot radius a plan keeps from every known static obstacle and wall."""
STATIC_SPEED = 0.05
"""m/s; an obstacle slower than this is static (the global planner's map)."""


def real_obstacles(obstacles: np.ndarray) -> np.ndarray:
    """The obstacle rows (N, 5) of radius > 0 (the rest is padding)."""
    obstacles = np.asarray(obstacles, dtype=np.float64).reshape(-1, 5)
    return obstacles[obstacles[:, 2] > 0]


def segment_distance(a: np.ndarray, b: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Distance from each segment a[i]-b[i] (..., S, 2) to each centre (N, 2): (..., S, N)."""
    ab = (b - a)[..., None, :]
    ac = centres - a[..., None, :]
    length2 = np.maximum((ab ** 2).sum(-1), 1e-12)
    s = np.clip((ac * ab).sum(-1) / length2, 0.0, 1.0)
    return np.linalg.norm(ac - s[..., None] * ab, axis=-1)


def clearances(paths: np.ndarray, obstacles: np.ndarray, room=DEFAULT_ROOM) -> np.ndarray:
    """:func:`clearance` of each path of a batch (C, K, 2), K >= 2, in one set of array operations
    (the same per element, so bit for bit the same figures): (C,)."""
    paths = np.asarray(paths, dtype=np.float64)
    x_min, x_max, y_min, y_max = np.asarray(room, dtype=np.float64)
    walls = np.minimum(np.minimum((paths[..., 0] - x_min).min(-1), (x_max - paths[..., 0]).min(-1)),
                       np.minimum((paths[..., 1] - y_min).min(-1), (y_max - paths[..., 1]).min(-1))) - ROBOT_RADIUS
    real = real_obstacles(obstacles)
    if not len(real):
        return walls
    gaps = segment_distance(paths[:, :-1], paths[:, 1:], real[:, :2]) - real[:, 2] - ROBOT_RADIUS
    return np.minimum(walls, gaps.min(axis=(1, 2)))


def clearance(points: np.ndarray, obstacles: np.ndarray, room=DEFAULT_ROOM) -> float:
    """Smallest gap (m) between the robot disc swept along the polyline and any obstacle or wall.

    Exact per segment (the limit of dense interpolation); negative means a collision.
    """
    points = np.asarray(points, dtype=np.float64)
    x_min, x_max, y_min, y_max = np.asarray(room, dtype=np.float64)
    walls = min((points[:, 0] - x_min).min(), (x_max - points[:, 0]).min(),
                (points[:, 1] - y_min).min(), (y_max - points[:, 1]).min()) - ROBOT_RADIUS
    real = real_obstacles(obstacles)
    if not len(real):
        return float(walls)
    a, b = points[:-1], points[1:]
    if len(points) == 1:
        a = b = points
    gaps = segment_distance(a, b, real[:, :2]) - real[None, :, 2] - ROBOT_RADIUS
    return float(min(walls, gaps.min()))


def repair(points: np.ndarray, obstacles: np.ndarray, room=DEFAULT_ROOM, margin: float = CLEARANCE_MARGIN,
           extra: float = 0.02, iterations: int = 60, relax: int = 10, smoothing: float = 0.5) -> np.ndarray:
    """An elastic band: the path deformed until its swept clearance exceeds ``margin`` (m).

    Each iteration spaces the points evenly along the path (so pushed points leave no long
    segment), pushes every interior point closer than ROBOT_RADIUS + margin + extra to an
    obstacle disc radially out to that distance (``extra`` covers the chord between two points on
    the arc), keeps it that far inside the room, measures the exact :func:`clearance`, then takes
    a Laplacian step (``smoothing`` of the way to its neighbours' mean) that pulls the interior
    taut. The ends never move. Once clear, up to ``relax`` more iterations smooth the kinks the
    pushes leave, as long as the path stays clear. Returns the last clear iterate; a path already
    clear is returned unchanged; if no iterate is clear within ``iterations`` (a gap too narrow,
    an end too close), the one of most clearance, so the caller checks :func:`clearance`.
    """
    require_numbers("repair", {"margin": margin, "extra": extra, "iterations": iterations, "relax": relax,
                               "smoothing": smoothing}, strict=False)
    points = np.asarray(points, dtype=np.float64)
    real = real_obstacles(obstacles)
    best_gap = clearance(points, real, room)
    if best_gap > margin or len(points) < 3:
        return points
    x_min, x_max, y_min, y_max = np.asarray(room, dtype=np.float64)
    keep = ROBOT_RADIUS + margin + extra
    low, high = np.array([x_min + keep, y_min + keep]), np.array([x_max - keep, y_max - keep])
    reach = real[:, 2] + keep
    band, best, clear, relaxed = points.copy(), points, None, 0
    for _ in range(int(iterations)):
        band = resample(band, min_length=1e-9)
        inner = band[1:-1]
        offset = inner[:, None, :] - real[None, :, :2]
        distance = np.linalg.norm(offset, axis=-1)
        tangent = band[2:] - band[:-2]
        normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-9)
        away = np.where(distance[..., None] > 1e-9, offset / np.maximum(distance, 1e-9)[..., None],
                        normal[:, None, :])
        inner = inner + (np.maximum(reach[None, :] - distance, 0.0)[..., None] * away).sum(axis=1)
        band[1:-1] = np.clip(inner, low, high)
        gap = clearance(band, real, room)
        if gap > margin:
            clear, relaxed = band.copy(), relaxed + 1
            if relaxed > relax:
                break
        elif clear is not None:
            break
        elif gap > best_gap:
            best, best_gap = band.copy(), gap
        band[1:-1] += smoothing * (0.5 * (band[:-2] + band[2:]) - band[1:-1])
    return best if clear is None else clear
