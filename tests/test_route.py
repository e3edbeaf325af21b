"""The route round standing discs (services.local_planner.route) against networkx on the same graph."""

from __future__ import annotations

import itertools
import math

import networkx as nx
import numpy as np
import pytest

from services.local_planner.route import first_waypoint, graph_nodes, leave_out_ends

ROOM = np.array([-6.0, 6.0, -6.0, 6.0])
WALL = 0.345


def _clear_matrix(starts, ends, centres, radii) -> np.ndarray:
    """(M, K): whether each segment starts[i]-ends[j] keeps each disc's radius from its centre, by
    the closed-form distance of a point to a segment in numpy (independent of the compiled loop)."""
    a, b = starts[:, None, None, :], ends[None, :, None, :]
    c = centres[None, None, :, :]
    d = b - a
    length_sq = (d ** 2).sum(-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.clip(np.where(length_sq > 0.0, ((c - a) * d).sum(-1) / length_sq, 0.0), 0.0, 1.0)
    gap = np.hypot(*np.moveaxis(a + t[..., None] * d - c, -1, 0))
    return np.all(gap >= radii - 1e-9, axis=-1)


def _clear(a, b, centres, radii) -> bool:
    return bool(_clear_matrix(np.asarray(a, float)[None], np.asarray(b, float)[None], centres, radii)[0, 0])


def _reference(start, goal, centres, radii, sides=12):
    """Shortest route lengths to the goal from every node, by networkx over the graph built in Python."""
    radii = leave_out_ends(start, goal, centres, radii)
    nodes = graph_nodes(start, goal, centres, radii, ROOM, WALL, sides)
    clear = _clear_matrix(nodes, nodes, centres, radii)
    graph = nx.Graph()
    graph.add_nodes_from(range(len(nodes)))
    for i, j in itertools.combinations(range(len(nodes)), 2):
        if clear[i, j]:
            graph.add_edge(i, j, weight=float(np.hypot(*(nodes[i] - nodes[j]))))
    return nodes, nx.single_source_dijkstra_path_length(graph, 1), radii


@pytest.mark.parametrize("seed", range(12))
def test_the_first_waypoint_starts_a_shortest_route(seed):
    rng = np.random.default_rng(seed)
    count = int(rng.integers(3, 14))
    centres = rng.uniform(-3.5, 3.5, (count, 2))
    radii = rng.uniform(0.4, 0.8, count)
    start, goal = np.array([0.0, -4.0]), np.array([0.0, 4.0])
    waypoint = first_waypoint(start, goal, centres, radii, ROOM, WALL)
    nodes, to_goal, shrunk = _reference(start, goal, centres, radii)
    if _clear(start, goal, centres, shrunk):
        assert waypoint is None
        return
    if 0 not in to_goal:
        assert waypoint is None
        return
    assert waypoint is not None
    index = int(np.argmin(np.hypot(*(nodes - waypoint).T)))
    assert np.allclose(nodes[index], waypoint)
    assert _clear(start, waypoint, centres, shrunk)
    via = float(np.hypot(*(waypoint - start))) + to_goal[index]
    assert via == pytest.approx(to_goal[0], abs=1e-6)


def test_a_single_disc_is_passed_on_its_polygon():
    waypoint = first_waypoint([0.0, 0.0], [0.0, 4.0], [[0.0, 2.0]], [0.6], ROOM)
    assert waypoint is not None and abs(waypoint[0]) > 0.5
    assert math.hypot(waypoint[0], waypoint[1] - 2.0) >= 0.6


def test_no_route_through_a_closed_ring_and_none_needed_on_a_clear_line():
    angles = np.linspace(0.0, 2.0 * math.pi, 16, endpoint=False)
    ring = 2.0 * np.column_stack([np.cos(angles), np.sin(angles)]) + [0.0, 4.0]
    assert first_waypoint([0.0, -4.0], [0.0, 4.0], ring, np.full(16, 0.5), ROOM) is None
    assert first_waypoint([0.0, -4.0], [0.0, 4.0], [[2.0, 0.0]], [0.5], ROOM) is None
    assert first_waypoint([0.0, -4.0], [0.0, 4.0], np.zeros((0, 2)), np.zeros(0), ROOM) is None


def test_a_disc_holding_the_start_or_goal_is_left_by_the_route():
    """The robot already inside someone's clearance may leave it, and a person standing next to the
    goal does not wall it in."""
    waypoint = first_waypoint([0.0, -4.0], [0.0, 4.0], [[0.0, -3.7], [0.0, 3.7], [0.0, 0.0]], [0.6, 0.6, 0.6], ROOM)
    assert waypoint is not None
