"""The global planner service: its replanning core directly, a `socnav global-planner` process in
realtime, and a lockstep run with it that equals the in-process run."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from helpers import connect_flags, wait_alive
from services.global_planner import core, registry
from services.global_planner.core import Replanner
from services.global_planner.registry import make_replanner
from services.local_planner.registry import make
from services.stack.inprocess import run_episode
from services.stack.launch import run_distributed
from shared import keys
from shared.bus import RELIABLE
from shared.messages import Goal, Obstacles, ObstacleState, PlannedPath, RobotState, Room
from shared.planning import WorldView
from shared.scenarios import generate, save

ROBOT = keys.RobotKeys()
ROOM = Room(x_min=-4.0, x_max=4.0, y_min=-1.0, y_max=14.0)
BLOCKER = (0.05, 6.0, 0.45, 0.0, 0.0)
BLOCKING = Obstacles(stamp=0.0, seq=0, room=ROOM, obstacles=(ObstacleState(id=0, x=0.05, y=6.0, radius=0.45),))


def _view(robot=(0.0, 0.0), goal=(0.0, 13.0), time=0.0, obstacles=(BLOCKER,)) -> WorldView:
    return WorldView(time=time, robot=np.array([*robot, 0.0, 0.0, 0.0, 0.0]), goal=np.array(goal, float),
                     obstacles=np.array(obstacles, float).reshape(-1, 5), pedestrians=np.zeros((0, 5)),
                     room=core.DEFAULT_ROOM)


def test_replanner_plans_for_a_new_goal_and_not_again_for_the_same():
    replanner = make_replanner("cnp")
    assert replanner.message(0.0, 0) is None
    assert replanner.update(_view())
    path = replanner.message(1.5, 7)
    points = np.array(path.points)
    assert path.planner == "cnp" and path.seq == 7 and path.stamp == 1.5 and len(points) == 101
    assert np.linalg.norm(points[-1] - [0.0, 13.0]) < 0.2 and core.clearance(points, np.array([BLOCKER])) > 0
    assert PlannedPath.from_msgpack(path.to_msgpack()) == path
    assert not replanner.update(_view(robot=(1.0, 2.0), goal=(0.02, 13.0), time=5.0))
    assert replanner.update(_view(robot=(1.0, 0.0), goal=(-2.0, 13.0), time=5.0)) and replanner.plans == 2
    seen = replanner.with_path(_view())
    assert seen.path is replanner.points and seen.path_sigma is replanner.sigmas


def test_replanner_replans_on_its_period():
    replanner = Replanner(registry.make("straight"), replan_period=1.0)
    assert replanner.update(_view(time=0.0))
    assert not replanner.update(_view(time=0.5)) and replanner.update(_view(time=1.0))


class _Returns:
    """A planner that returns fixed points (a stand-in for a model extrapolating badly)."""

    name = "fixed"

    def __init__(self, points):
        self.points = np.asarray(points, dtype=float)

    def plan(self, start, goal, obstacles, room):
        return self.points, np.full_like(self.points, 0.1)


@pytest.mark.parametrize("points", [
    [[0.0, 0.0], [234.6, -86.7], [0.0, 13.0]],      # leaves the room (what the CNP did from mid-room)
    [[0.0, 0.0], [0.5, 6.0], [1.5, 12.0]],          # misses the goal
    [[2.0, 0.0], [0.5, 6.0], [0.0, 13.0]],          # does not start at the robot
    [[0.0, 0.0], [np.nan, 6.0], [0.0, 13.0]],       # not finite
])
def test_an_unusable_plan_is_replaced_by_the_straight_line(points):
    replanner = Replanner(_Returns(points))
    assert replanner.update(_view(obstacles=()))
    assert replanner.source == "straight" and replanner.rejected == 1
    assert replanner.points[[0, -1]].tolist() == [[0.0, 0.0], [0.0, 13.0]]
    both_bad = Replanner(_Returns(points), fallback=_Returns(points))
    assert not both_bad.update(_view(obstacles=())) and both_bad.rejected == 2 and both_bad.message(0.0, 0) is None


def _state(x=0.0, y=0.0, stamp=0.0) -> RobotState:
    return RobotState(stamp=stamp, seq=0, x=x, y=y, theta=0.0, vx=0.0, vy=0.0, omega=0.0)


def _goal(x=0.0, y=13.0) -> Goal:
    return Goal(stamp=0.0, seq=0, x=x, y=y)


def test_the_realtime_service_publishes_a_path_for_each_new_goal(processes, zenoh_hub):
    bus, endpoint = zenoh_hub
    planner = processes.socnav("--log-level", "WARNING", "global-planner", "--planner", "cnp", "--timing",
                               "realtime", *connect_flags(endpoint))
    paths: list[PlannedPath] = []
    arrived = threading.Condition()

    def on_path(_key, message: PlannedPath) -> None:
        with arrived:
            paths.append(message)
            arrived.notify_all()

    wait_alive(bus, "global-planner")
    bus.subscribe(ROBOT.path, PlannedPath, on_path)
    state = bus.publisher(ROBOT.state, RobotState, RELIABLE)
    goal = bus.publisher(ROBOT.goal, Goal, RELIABLE)
    obstacles = bus.publisher(keys.OBSTACLES, Obstacles, RELIABLE)
    for publisher in (state, goal, obstacles):
        assert publisher.wait_for_subscribers(10.0)
    obstacles.put(BLOCKING)

    def for_goal(robot_xy, new_goal: Goal) -> list[PlannedPath]:
        """The paths from robot_xy to new_goal (a state that beats the goal may be replanned for the
        old goal first, when it is off that path's corridor)."""
        return [p for p in paths if np.hypot(p.points[0][0] - robot_xy[0], p.points[0][1] - robot_xy[1]) <= 0.5
                and np.hypot(p.points[-1][0] - new_goal.x, p.points[-1][1] - new_goal.y) <= 0.5]

    def drive(robot_xy, stamp: float, new_goal: Goal) -> PlannedPath:
        """Publish the goal and then states every 0.05 s of wall time until its path arrives (messages
        on different keys are not ordered, so the first state may beat the goal); the stamps advance
        0.005 s each, so 15 s of waiting stays within the stall trigger's 3 s of sim time."""
        goal.put(new_goal)
        deadline = stamp + 1.5
        while stamp < deadline:
            state.put(_state(*robot_xy, stamp=stamp))
            with arrived:
                if arrived.wait_for(lambda: for_goal(robot_xy, new_goal), 0.05):
                    return for_goal(robot_xy, new_goal)[0]
            stamp += 0.005
        pytest.fail(f"no path to ({new_goal.x}, {new_goal.y})")

    first = [drive((0.0, 0.0), 1.5, _goal()), drive((1.0, 0.0), 20.0, _goal(-2.0, 13.0)),
             drive((-1.0, 5.0), 40.0, _goal(2.5, 12.0))]  # mid-room: outside the CNP's training starts
    bus.subscribe(ROBOT.path, PlannedPath, on_path)  # a late subscriber gets the current path again
    state.put(_state(-1.0, 5.0, stamp=42.0))  # before the stall trigger (3 s without progress) would replan
    with arrived:
        assert arrived.wait_for(lambda: paths[-1].stamp == 42.0, 10.0), "the current path is not re-sent"
    assert paths[-1].seq == first[2].seq and 1.5 <= first[0].stamp < 3.0
    assert first[0].seq < first[1].seq < first[2].seq and [p.planner for p in first[:2]] == ["cnp", "cnp"]
    for path in first:
        points = np.array(path.points)
        assert np.all(np.abs(points[:, 0]) <= 4.0) and np.all((points[:, 1] >= -1.0) & (points[:, 1] <= 14.0))
    planner.terminate()
    assert planner.wait(timeout=15) == 0


def test_lockstep_with_a_global_planner_equals_in_process(tmp_path):
    """The SFM expert following the CNP's path: four processes give the in-process trajectory."""
    scenario = generate("paper", 1, 11)[0].model_copy(update={"time_limit": 8.0})
    save([scenario], tmp_path / "s.json")
    replanner = make_replanner("cnp")
    local = run_episode(scenario, make("sfm"), global_planner=replanner)
    assert replanner.plans == 1 and replanner.source == "cnp"
    without_path = run_episode(scenario, make("sfm"))
    assert not np.array_equal(without_path.robot, local.robot), "following the path must change the run"
    out = tmp_path / "out"
    metrics = run_distributed(tmp_path / "s.json", scenario.name, "sfm", out, timeout=90.0, log_level="WARNING",
                              global_planner="cnp")
    remote = np.load(out / "trajectory.npz")
    assert metrics["ticks"] == len(local.times) - 1 and metrics["stats"]["resends"] == 0
    assert np.abs(remote["robot"] - local.robot).max() < 1e-6
