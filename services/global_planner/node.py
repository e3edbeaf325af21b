"""``socnav global-planner``: a global planner core (cnp, cnp-plain, ffnn, straight) as a Zenoh service.

Reads the robot's ``goal``, ``state`` and ``obstacles``; writes ``path`` (points with per-point
sigma, RELIABLE: a path is rare and must not be lost). :class:`Replanner` is the pure part: it
plans from the robot's newest position when a goal arrives that differs from the one planned
for (by more than ``GOAL_MOVED`` m), and again every ``--replan`` s if that is set. Planning runs
on the node's own thread, not in Zenoh's callbacks. A goal before any robot state waits for the
first state.

A learned planner asked about a start or goal far from its training data can return a path
that leaves the room or misses its ends (the shipped CNP does for a start mid-room). A plan is
used only if it is finite, stays in the room and starts and ends within ``END_TOLERANCE`` of the
robot and the goal; otherwise the straight line is published instead (``Path.planner`` says
which), and ``rejected`` counts it.

Runs on the newest data (realtime); it is not a lockstep participant, so in lockstep a local
planner sees the path from the tick it arrives at.
"""

from __future__ import annotations

import argparse
import logging
import threading
import time

import numpy as np

from services.global_planner import core
from services.lockstep import obstacles_array, stop_event
from shared import keys
from shared.bus import RELIABLE, Bus, add_zenoh_arguments, options_from_args
from shared.errors import ConfigError
from shared.messages import Goal, Obstacles, Path, RobotState

log = logging.getLogger("socnav.global_planner")

SERVICE = "global-planner"
GOAL_MOVED = 0.05
END_TOLERANCE = 0.5


def usable(points: np.ndarray, sigmas: np.ndarray, start: np.ndarray, goal: np.ndarray, room) -> bool:
    """Finite, inside the room, and from within END_TOLERANCE of start to within it of goal."""
    if not len(points) or points.shape != sigmas.shape:
        return False
    if not (np.all(np.isfinite(points)) and np.all(np.isfinite(sigmas))):
        return False
    x_min, x_max, y_min, y_max = room
    inside = (points[:, 0] >= x_min) & (points[:, 0] <= x_max) & (points[:, 1] >= y_min) & (points[:, 1] <= y_max)
    return bool(inside.all() and np.hypot(*(points[0] - start)) <= END_TOLERANCE
                and np.hypot(*(points[-1] - goal)) <= END_TOLERANCE)


class Replanner:
    """When to plan and what to publish; no I/O. ``planner`` has ``plan(start, goal, obstacles, room)``."""

    def __init__(self, planner, replan_period: float = 0.0, fallback=None):
        self.planner, self.replan_period = planner, replan_period
        self.fallback = fallback or core.StraightPlanner()
        self.planned_goal: np.ndarray | None = None
        self.planned_at = -np.inf
        self.seq = 0
        self.rejected = 0

    def due(self, goal: Goal | None, state: RobotState | None, now: float) -> bool:
        """Whether to plan now: a new goal (and a known robot), or the replan period passed."""
        if goal is None or state is None:
            return False
        target = np.array([goal.x, goal.y])
        if self.planned_goal is None or np.hypot(*(target - self.planned_goal)) > GOAL_MOVED:
            return True
        return self.replan_period > 0.0 and now - self.planned_at >= self.replan_period

    def plan(self, goal: Goal, state: RobotState, obstacles: Obstacles | None, now: float) -> Path | None:
        """The path from the robot to the goal around the obstacles, or None if the plan is unusable."""
        self.planned_goal, self.planned_at = np.array([goal.x, goal.y]), now
        obstacle_rows = obstacles_array(obstacles) if obstacles is not None else np.zeros((0, 5))
        room = (np.array([obstacles.room.x_min, obstacles.room.x_max, obstacles.room.y_min, obstacles.room.y_max])
                if obstacles is not None else core.DEFAULT_ROOM)
        start = np.array([state.x, state.y])
        for planner in (self.planner, self.fallback):
            points, sigmas = planner.plan(start, self.planned_goal, obstacle_rows, room)
            points, sigmas = np.asarray(points, dtype=float), np.asarray(sigmas, dtype=float)
            if usable(points, sigmas, start, self.planned_goal, room):
                break
            self.rejected += 1
        else:
            return None
        message = Path(stamp=state.stamp, seq=self.seq, points=tuple(map(tuple, points.tolist())),
                       sigmas=tuple(map(tuple, np.abs(sigmas).tolist())), planner=planner.name)
        self.seq += 1
        return message


class GlobalPlannerNode:
    """Wires a :class:`Replanner` to the bus; ``run`` plans on this thread until ``stop`` is set."""

    def __init__(self, bus: Bus, replanner: Replanner, robot: str, stop: threading.Event, poll: float = 0.02):
        robot_keys = keys.RobotKeys(robot)
        self.replanner, self.stop, self.poll = replanner, stop, poll
        self._wake = threading.Event()
        self.goal = bus.latest(robot_keys.goal, Goal)
        self.state = bus.latest(robot_keys.state, RobotState)
        self.obstacles = bus.latest(keys.OBSTACLES, Obstacles)
        bus.subscribe(robot_keys.goal, Goal, lambda _k, _m: self._wake.set())
        self.publisher = bus.publisher(robot_keys.path, Path, RELIABLE)
        self.published = 0
        bus.liveliness_token(keys.alive(SERVICE))

    def run(self) -> int:
        while not self.stop.is_set():
            self._wake.wait(self.poll)
            self._wake.clear()
            goal, state = self.goal.get()[0], self.state.get()[0]
            now = time.monotonic()
            if not self.replanner.due(goal, state, now):
                continue
            rejected = self.replanner.rejected
            path = self.replanner.plan(goal, state, self.obstacles.get()[0], now)
            if self.replanner.rejected > rejected:
                log.warning("unusable plan for goal (%.2f, %.2f) from (%.2f, %.2f): %s (%d so far)", goal.x, goal.y,
                            state.x, state.y, "not published" if path is None else f"sent {path.planner}'s",
                            self.replanner.rejected)
            if path is None:
                continue
            self.publisher.put(path)
            self.published += 1
            log.info("path %d to (%.2f, %.2f): %d points", path.seq, goal.x, goal.y, len(path.points))
        return 0


def build_parser(prog: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=prog, description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--planner", default="cnp", choices=core.PLANNERS, help="global planner (default cnp)")
    parser.add_argument("--weights", default=None, help="checkpoint for cnp/cnp-plain/ffnn (default: shipped)")
    parser.add_argument("--points", type=int, default=101, help="path points (default 101)")
    parser.add_argument("--replan", type=float, default=0.0, metavar="S",
                        help="also re-plan every S seconds (default 0: only for a new goal)")
    parser.add_argument("--robot", default=keys.DEFAULT_ROBOT, help=f"robot id (default {keys.DEFAULT_ROBOT})")
    add_zenoh_arguments(parser)
    return parser


def run(args: argparse.Namespace) -> int:
    if not 2 <= args.points <= 2048 or args.replan < 0:
        raise ConfigError("--points must be in [2, 2048] and --replan >= 0")
    replanner = Replanner(core.load_planner(args.planner, args.weights, args.points), args.replan,
                          core.StraightPlanner(args.points))
    stop = stop_event()
    with Bus.open(options_from_args(args)) as bus:
        return GlobalPlannerNode(bus, replanner, args.robot, stop).run()
