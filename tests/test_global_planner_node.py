"""The global planner service: its replanning core directly, and a `socnav global-planner` process."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from services.global_planner import core
from services.global_planner.node import Replanner
from shared import keys
from shared.bus import RELIABLE, Bus, ZenohOptions
from shared.messages import Goal, ObstacleState, Obstacles, Path, Room, RobotState

from conftest import zenoh_cli_flags

ROBOT = keys.RobotKeys()
ROOM = Room(x_min=-4.0, x_max=4.0, y_min=-1.0, y_max=14.0)
BLOCKING = Obstacles(stamp=0.0, seq=0, room=ROOM, obstacles=(ObstacleState(id=0, x=0.05, y=6.0, radius=0.45),))


def _state(x=0.0, y=0.0, stamp=0.0) -> RobotState:
    return RobotState(stamp=stamp, seq=0, x=x, y=y, theta=0.0, vx=0.0, vy=0.0, omega=0.0)


def _goal(x=0.0, y=13.0) -> Goal:
    return Goal(stamp=0.0, seq=0, x=x, y=y)


def test_replanner_plans_for_a_new_goal_and_not_again_for_the_same():
    replanner = Replanner(core.load_planner("cnp"))
    assert not replanner.due(_goal(), None, 0.0) and not replanner.due(None, _state(), 0.0)
    assert replanner.due(_goal(), _state(), 0.0)
    path = replanner.plan(_goal(), _state(), BLOCKING, 0.0)
    points = np.array(path.points)
    assert path.planner == "cnp" and path.seq == 0 and len(points) == 101 and len(path.sigmas) == 101
    assert np.linalg.norm(points[-1] - [0.0, 13.0]) < 0.2
    assert core.clearance(points, np.array([[0.05, 6.0, 0.45, 0.0, 0.0]])) > 0  # goes round the blocker
    assert Path.from_msgpack(path.to_msgpack()) == path
    assert not replanner.due(_goal(0.02, 13.0), _state(1.0, 2.0), 5.0)
    assert replanner.due(_goal(2.0, 13.0), _state(1.0, 2.0), 5.0)


class _Returns:
    """A planner that returns fixed points (a stand-in for a model extrapolating badly)."""

    name = "fixed"

    def __init__(self, points):
        self.points = np.asarray(points, dtype=float)

    def plan(self, start, goal, obstacles, room):
        return self.points, np.full_like(self.points, 0.1)


def test_replanner_replans_on_its_period():
    replanner = Replanner(core.load_planner("straight"), replan_period=1.0)
    replanner.plan(_goal(), _state(), None, 0.0)
    assert not replanner.due(_goal(), _state(), 0.5) and replanner.due(_goal(), _state(), 1.0)


@pytest.mark.parametrize("points", [
    [[0.0, 0.0], [234.6, -86.7], [0.0, 13.0]],      # leaves the room (what the CNP did mid-room)
    [[0.0, 0.0], [0.5, 6.0], [1.5, 12.0]],          # misses the goal
    [[2.0, 0.0], [0.5, 6.0], [0.0, 13.0]],          # does not start at the robot
    [[0.0, 0.0], [np.nan, 6.0], [0.0, 13.0]],       # not finite
])
def test_an_unusable_plan_is_replaced_by_the_straight_line(points):
    replanner = Replanner(_Returns(points))
    path = replanner.plan(_goal(), _state(), BLOCKING, 0.0)
    assert path.planner == "straight" and replanner.rejected == 1
    assert np.array(path.points)[[0, -1]].tolist() == [[0.0, 0.0], [0.0, 13.0]]
    both_bad = Replanner(_Returns(points), fallback=_Returns(points))
    assert both_bad.plan(_goal(), _state(), BLOCKING, 0.0) is None and both_bad.rejected == 2


def test_the_service_publishes_a_path_for_each_new_goal(processes, zenoh_endpoint):
    planner = processes.socnav("--log-level", "WARNING", "global-planner", "--planner", "cnp",
                               *zenoh_cli_flags(zenoh_endpoint, "connect"))
    paths: list[Path] = []
    arrived = threading.Condition()

    def on_path(_key, message: Path) -> None:
        with arrived:
            paths.append(message)
            arrived.notify_all()

    with Bus.open(ZenohOptions(listen=[zenoh_endpoint], multicast=False)) as bus:
        alive = threading.Event()
        bus.watch_liveliness(keys.alive("global-planner"), lambda _k, up: up and alive.set())
        assert alive.wait(30.0), "the global planner never came alive"
        bus.subscribe(ROBOT.path, Path, on_path)
        state = bus.publisher(ROBOT.state, RobotState)
        goal = bus.publisher(ROBOT.goal, Goal, RELIABLE)
        obstacles = bus.publisher(keys.OBSTACLES, Obstacles, RELIABLE)
        for publisher in (state, goal, obstacles):
            assert publisher.wait_for_subscribers(10.0)
        obstacles.put(BLOCKING)
        state.put(_state(0.0, 0.0, stamp=1.5))
        goal.put(_goal())
        with arrived:
            assert arrived.wait_for(lambda: len(paths) >= 1, 15.0), "no path"
        goal.put(_goal())  # the same goal again: no new plan
        state.put(_state(1.0, 0.0, stamp=2.0))
        goal.put(_goal(-2.0, 13.0))
        with arrived:
            assert arrived.wait_for(lambda: len(paths) >= 2, 15.0), "no path for the new goal"
        state.put(_state(-1.0, 5.0, stamp=9.0))  # mid-room: outside the CNP's training starts
        goal.put(_goal(2.5, 12.0))
        with arrived:
            assert arrived.wait_for(lambda: len(paths) >= 3, 15.0), "no path from mid-room"
    assert [p.seq for p in paths] == [0, 1, 2] and paths[0].stamp == 1.5
    assert [p.planner for p in paths[:2]] == ["cnp", "cnp"]
    for path, start, end in zip(paths, ([0.0, 0.0], [1.0, 0.0], [-1.0, 5.0]), ([0.0, 13.0], [-2.0, 13.0], [2.5, 12.0])):
        points = np.array(path.points)
        assert np.hypot(*(points[0] - start)) <= 0.5 and np.hypot(*(points[-1] - end)) <= 0.5
        assert np.all(np.abs(points[:, 0]) <= 4.0) and np.all((points[:, 1] >= -1.0) & (points[:, 1] <= 14.0))
    assert core.clearance(np.array(paths[0].points), np.array([[0.05, 6.0, 0.45, 0.0, 0.0]])) > 0
    planner.terminate()
    assert planner.wait(timeout=15) == 0
