"""Grid A* on the known static map: the classical global planner ``astar`` (no I/O).

The room is rasterised into square cells of ``resolution`` metres. A cell is free when its centre
is at least ``ROBOT_RADIUS + clearance`` from every static obstacle disc (velocity 0) and every
wall, i.e. the map is inflated by the robot radius plus a margin, as a Nav2 costmap's lethal plus
inscribed layers. A* (networkx ``astar_path``, 8-connected, edge cost the Euclidean step,
Euclidean heuristic, so admissible) searches the free cells; the cell path is then shortcut by
line-of-sight pruning (from each kept vertex, jump to the furthest later vertex whose straight
segment keeps the same clearance, checked exactly against the discs) and resampled to ``points``
points evenly spaced along its length. Sigmas are 0.

Edge cases:

- a start or goal inside the inflation (or outside the grid) is joined to the nearest free cell;
  the path still begins at the start and ends at the goal exactly;
- when no path exists with the margin, the search is repeated with ``clearance`` 0 (the bare robot
  radius), so a narrow but passable gap is still used;
- when there is still no path (or the room is unbounded), the straight start-goal line is
  returned and the Replanner's usual checks and fallback apply.

Moving obstacles are left out of the map: the local planner handles them.
"""

from __future__ import annotations

import math

import networkx as nx
import numpy as np

from shared.errors import ConfigError
from shared.planning import ROBOT_RADIUS
from shared.polyline import resample

MAX_CELLS = 250_000
"""Upper bound on grid cells; a larger room is rasterised more coarsely to stay within it."""
STEPS = ((0, 1, 1.0), (1, 0, 1.0), (1, 1, math.sqrt(2.0)), (1, -1, math.sqrt(2.0)))
"""Half of the 8-neighbourhood (row, column offset, length in cells); the graph is undirected."""


def _segment_gap(a: np.ndarray, b: np.ndarray, discs: np.ndarray) -> np.ndarray:
    """Smallest distance from each segment a[i]-b[i] (S, 2) to the edge of any disc (N, 3): (S,)."""
    if not len(discs):
        return np.full(len(a), np.inf)
    ab = (b - a)[:, None, :]
    ac = discs[None, :, :2] - a[:, None, :]
    s = np.clip((ac * ab).sum(-1) / np.maximum((ab ** 2).sum(-1), 1e-12), 0.0, 1.0)
    return (np.linalg.norm(ac - s[..., None] * ab, axis=-1) - discs[None, :, 2]).min(axis=1)


def _wall_gap(points: np.ndarray, room: np.ndarray) -> np.ndarray:
    x_min, x_max, y_min, y_max = room
    return np.minimum(np.minimum(points[:, 0] - x_min, x_max - points[:, 0]),
                      np.minimum(points[:, 1] - y_min, y_max - points[:, 1]))


class AStarPlanner:
    """8-connected grid A* around the inflated static map, shortcut and resampled
    (:class:`shared.planning.GlobalPlanner`, name ``astar``).

    points: path length K. resolution: m, cell size (coarsened when the room needs more than
    MAX_CELLS cells). clearance: m, free space kept beyond the robot radius from obstacles and walls.
    """

    name = "astar"

    def __init__(self, points: int = 101, resolution: float = 0.1, clearance: float = 0.15):
        if not (isinstance(points, int) and points >= 2):
            raise ConfigError(f"points: must be an integer >= 2, got {points!r}")
        if not (math.isfinite(resolution) and resolution > 0.0):
            raise ConfigError(f"resolution: must be a positive number of metres, got {resolution!r}")
        if not (math.isfinite(clearance) and clearance >= 0.0):
            raise ConfigError(f"clearance: must be >= 0 m, got {clearance!r}")
        self.points, self.resolution, self.clearance = points, float(resolution), float(clearance)

    def plan(self, start, goal, obstacles, room) -> tuple[np.ndarray, np.ndarray]:
        start, goal = np.asarray(start, float).reshape(2), np.asarray(goal, float).reshape(2)
        room = np.asarray(room, float).reshape(4)
        rows = np.asarray(obstacles, float).reshape(-1, 5)
        static = rows[(rows[:, 2] > 0.0) & (rows[:, 3] == 0.0) & (rows[:, 4] == 0.0), :3]
        polyline = None
        if np.all(np.isfinite(room)) and np.all(np.isfinite(start)) and np.all(np.isfinite(goal)):
            for margin in dict.fromkeys((self.clearance, 0.0)):
                polyline = self.search(start, goal, static, room, ROBOT_RADIUS + margin)
                if polyline is not None:
                    break
        if polyline is None:
            polyline = np.stack([start, goal])
        points = resample(polyline, self.points)
        return points, np.zeros_like(points)

    def search(self, start: np.ndarray, goal: np.ndarray, discs: np.ndarray, room: np.ndarray,
               keep: float) -> np.ndarray | None:
        """The shortcut polyline start -> goal keeping ``keep`` m from discs (N, 3) and walls, or None."""
        x_min, x_max, y_min, y_max = room
        res = max(self.resolution, math.sqrt((x_max - x_min) * (y_max - y_min) / MAX_CELLS))
        nx_cells, ny_cells = int((x_max - x_min) // res), int((y_max - y_min) // res)
        if nx_cells < 1 or ny_cells < 1:
            return None
        xs = x_min + (np.arange(nx_cells) + 0.5) * res
        ys = y_min + (np.arange(ny_cells) + 0.5) * res
        centres = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1).reshape(-1, 2)
        gap = _wall_gap(centres, room)
        if len(discs):
            gap = np.minimum(gap, (np.linalg.norm(centres[:, None, :] - discs[None, :, :2], axis=-1)
                                   - discs[None, :, 2]).min(axis=1))
        free = (gap >= keep).reshape(nx_cells, ny_cells)
        if not free.any():
            return None
        graph = nx.Graph()
        index = np.arange(free.size).reshape(free.shape)
        for di, dj, length in STEPS:
            here = (slice(0, nx_cells - di), slice(max(0, -dj), ny_cells - max(0, dj)))
            there = (slice(di, nx_cells), slice(max(0, dj), ny_cells - max(0, -dj)))
            u = index[here][free[here] & free[there]]
            graph.add_weighted_edges_from(zip(u.tolist(), (u + di * ny_cells + dj).tolist(), [length * res] * len(u)))
        free_ids = index[free]
        graph.add_nodes_from(free_ids.tolist())
        first, last = (int(free_ids[np.argmin(np.hypot(*(centres[free_ids] - p).T))]) for p in (start, goal))

        def heuristic(a: int, b: int) -> float:
            return math.dist(centres[a], centres[b])

        try:
            cells = nx.astar_path(graph, first, last, heuristic=heuristic, weight="weight")
        except nx.NetworkXNoPath:
            return None
        return self.shortcut(np.vstack([start, centres[cells], goal]), discs, room, keep)

    @staticmethod
    def shortcut(polyline: np.ndarray, discs: np.ndarray, room: np.ndarray, keep: float) -> np.ndarray:
        """Line-of-sight pruning: from each kept vertex, the furthest later one in clear sight."""
        kept, i, last = [0], 0, len(polyline) - 1
        while i < last:
            later = polyline[i + 1:]
            gaps = np.minimum(_segment_gap(np.repeat(polyline[i:i + 1], len(later), axis=0), later, discs),
                              np.minimum(_wall_gap(later, room), _wall_gap(polyline[i:i + 1], room)))
            seen = np.nonzero(gaps >= keep)[0]
            i = i + 1 + (int(seen[-1]) if len(seen) else 0)
            kept.append(i)
        return polyline[kept]
