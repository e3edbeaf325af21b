"""The shortest way round discs that stand still: a visibility graph, searched in one compiled loop.

A planner that only scores velocities (``vo``) has local minima among people who stopped: in a
ring of people standing at their goals the straight line is blocked, every nearby velocity looks
as bad, and a turn towards one gap is undone by the next tick's turn towards another. This module
gives such a planner the first waypoint of the shortest route to the goal round every standing
disc, so its wished direction points at a gap that leads somewhere.

The graph: the start, the goal, and ``sides`` points round each disc on the polygon that
circumscribes it (so an edge between two neighbouring points stays outside it); points inside
another disc or closer than ``wall_clearance`` to a wall are left out. Two nodes are joined when
the segment between them keeps clear of every disc. Dijkstra from the goal over that graph (dense,
every pair tested when needed; a few hundred nodes) gives the start's next node. A disc that
already holds the start or the goal is shrunk to just leave it out, so the robot may leave it
and reach a goal a person stands next to.

It is compiled when first imported and cached on disk (``cache=True``), like the other kernels;
``tests/test_route.py`` holds it to networkx's Dijkstra over the same graph built in Python.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

CLEARANCE_TOLERANCE = 1e-9
"""m: a segment that grazes a disc within this counts as clear (the polygon's points lie on it)."""
SHRINK = 1e-3
"""m: a disc holding the start or goal is shrunk to this much less than its distance to it."""


@njit("boolean(float64, float64, float64, float64, float64[:, ::1], float64[::1])", cache=True, nogil=True)
def segment_clear(ax, ay, bx, by, centres, radii):
    """Whether the segment from (ax, ay) to (bx, by) keeps at least each disc's radius from its centre."""
    dx, dy = bx - ax, by - ay
    length_sq = dx * dx + dy * dy
    for k in range(centres.shape[0]):
        cx, cy = centres[k, 0] - ax, centres[k, 1] - ay
        t = 0.0
        if length_sq > 0.0:
            t = min(1.0, max(0.0, (cx * dx + cy * dy) / length_sq))
        ex, ey = cx - t * dx, cy - t * dy
        limit = radii[k] - CLEARANCE_TOLERANCE
        if ex * ex + ey * ey < limit * limit:
            return False
    return True


@njit("int64(float64[:, ::1], float64[:, ::1], float64[::1], int64[::1])", cache=True, nogil=True)
def _dijkstra_from_goal(nodes, centres, radii, parent):
    """Dijkstra from node 1 (the goal) on the visibility graph of ``nodes``; fills ``parent`` (the next
    node towards the goal) and returns the start's (node 0's) next node, -1 if none."""
    count = nodes.shape[0]
    dist = np.full(count, np.inf)
    done = np.zeros(count, dtype=np.bool_)
    dist[1] = 0.0
    for i in range(count):
        parent[i] = -1
    for _ in range(count):
        u = -1
        best = np.inf
        for i in range(count):
            if not done[i] and dist[i] < best:
                best, u = dist[i], i
        if u < 0:
            return -1
        if u == 0:
            return parent[0]
        done[u] = True
        ux, uy = nodes[u, 0], nodes[u, 1]
        for v in range(count):
            if done[v]:
                continue
            step = math.hypot(nodes[v, 0] - ux, nodes[v, 1] - uy)
            if dist[u] + step < dist[v] and segment_clear(ux, uy, nodes[v, 0], nodes[v, 1], centres, radii):
                dist[v] = dist[u] + step
                parent[v] = u
    return -1


def graph_nodes(start: np.ndarray, goal: np.ndarray, centres: np.ndarray, radii: np.ndarray,
                room: np.ndarray, wall_clearance: float, sides: int) -> np.ndarray:
    """(M, 2) the start, the goal, then every polygon point round the discs that lies outside all of
    them and ``wall_clearance`` inside the room (``room`` x_min, x_max, y_min, y_max)."""
    angles = np.linspace(0.0, 2.0 * math.pi, sides, endpoint=False)
    ring = np.stack([np.cos(angles), np.sin(angles)], axis=-1) / math.cos(math.pi / sides)
    points = (centres[:, None, :] + radii[:, None, None] * (1.0 + 1e-6) * ring[None]).reshape(-1, 2)
    inside = (np.hypot(points[:, None, 0] - centres[None, :, 0], points[:, None, 1] - centres[None, :, 1])
              < radii[None, :] - CLEARANCE_TOLERANCE).any(axis=1)
    x_min, x_max, y_min, y_max = (float(v) for v in room)
    in_room = ((points[:, 0] >= x_min + wall_clearance) & (points[:, 0] <= x_max - wall_clearance)
               & (points[:, 1] >= y_min + wall_clearance) & (points[:, 1] <= y_max - wall_clearance))
    return np.ascontiguousarray(np.vstack([start[None], goal[None], points[~inside & in_room]]), dtype=np.float64)


def leave_out_ends(start: np.ndarray, goal: np.ndarray, centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """``radii`` with every disc that holds the start or the goal shrunk to just leave it out."""
    radii = np.array(radii, dtype=np.float64)
    for end in (start, goal):
        distance = np.hypot(centres[:, 0] - end[0], centres[:, 1] - end[1])
        radii = np.where(distance < radii, np.maximum(distance - SHRINK, 0.0), radii)
    return radii


def first_waypoint(start, goal, centres, radii, room, wall_clearance: float = 0.0,
                   sides: int = 12) -> np.ndarray | None:
    """The first point after ``start`` on the shortest route to ``goal`` that keeps ``radii`` from
    each of ``centres`` (N, 2), or None when the straight line is clear or no route exists."""
    start = np.asarray(start, dtype=np.float64).reshape(2)
    goal = np.asarray(goal, dtype=np.float64).reshape(2)
    centres = np.ascontiguousarray(np.asarray(centres, dtype=np.float64).reshape(-1, 2))
    if not len(centres):
        return None
    radii = np.ascontiguousarray(leave_out_ends(start, goal, centres, np.asarray(radii, dtype=np.float64).reshape(-1)))
    if segment_clear(start[0], start[1], goal[0], goal[1], centres, radii):
        return None
    nodes = graph_nodes(start, goal, centres, radii, np.asarray(room, dtype=np.float64).reshape(4), wall_clearance, sides)
    parent = np.empty(len(nodes), dtype=np.int64)
    following = _dijkstra_from_goal(nodes, centres, radii, parent)
    return None if following < 0 else nodes[following].copy()
