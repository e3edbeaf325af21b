"""Global planner cores: start, goal, obstacles, room in; a path with per-point sigma out. No I/O.

Every planner has ``plan(start, goal, obstacles, room) -> (points (K, 2), sigmas (K, 2))`` in
world metres, with ``obstacles`` (N, 5) rows x, y, radius, vx, vy (rows of radius <= 0 are
padding; the global planner treats obstacles as static) and ``room`` (4,) x_min, x_max, y_min,
y_max. Planners:

- ``cnp``: the global CNP with mode selection; ``cnp-plain``: the same CNP conditioned on start
  (t = 0) and goal (t = 1) only; ``ffnn``: the 5-layer baseline (``learned.py``).
- ``straight``: the straight line, sigma 0 (here).

:class:`Replanner` decides when to plan (a new goal, a period, stalled progress, leaving the
path's corridor, an unknown static obstacle on the path, a moving one about to cross it;
:class:`ReplanConfig`), plans round moving obstacles where they will be, and which plan to keep
(usable and clear of known static obstacles and walls by ``CLEARANCE_MARGIN``).

The path geometry they share (clearance, repair) is ``geometry.py``; this module also names the
learned planners and that geometry, so ``core.CNPPlanner`` or ``core.clearance`` reach them.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, replace
from enum import StrEnum

import numpy as np

from services.global_planner.geometry import (
    CLEARANCE_MARGIN,
    DEFAULT_ROOM,
    STATIC_SPEED,
    clearance,
    real_obstacles,
    repair,
    segment_distance,
)
from services.global_planner.learned import WEIGHTS, Candidate, CNPPlanner, FFNNPlanner, feature_spec, task_parameters
from shared.errors import ConfigError, require_numbers
from shared.messages import PlannedPath
from shared.planning import PATH_END_TOLERANCE, ROBOT_RADIUS, WorldView
from shared.polyline import project

__all__ = [
    "CLEARANCE_MARGIN", "DEFAULT_ROOM", "ROBOT_RADIUS", "STATIC_SPEED", "WEIGHTS", "Candidate", "CNPPlanner", "FFNNPlanner",
    "ReplanConfig", "ReplanReason", "Replanner", "StraightPlanner", "clearance", "feature_spec", "repair",
    "segment_distance", "static_obstacles", "task_parameters", "usable",
]


class StraightPlanner:
    """The straight start-goal line (the no-learning reference); sigma 0."""

    name = "straight"

    def __init__(self, points: int = 101):
        self.t = np.linspace(0.0, 1.0, points)

    def plan(self, start, goal, obstacles, room=DEFAULT_ROOM) -> tuple[np.ndarray, np.ndarray]:
        start, goal = np.asarray(start, float), np.asarray(goal, float)
        points = start + self.t[:, None] * (goal - start)
        return points, np.zeros_like(points)


GOAL_MOVED = 0.05
END_TOLERANCE = PATH_END_TOLERANCE


def static_obstacles(obstacles: np.ndarray) -> np.ndarray:
    """The real obstacle rows (N, 5) moving slower than STATIC_SPEED."""
    real = real_obstacles(obstacles)
    return real[np.hypot(real[:, 3], real[:, 4]) < STATIC_SPEED]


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


class ReplanReason(StrEnum):
    """Why the Replanner planned; equal to (and serialised as) its string value."""

    NEW_GOAL = "new_goal"
    PERIOD = "period"
    STALLED = "stalled"
    OFF_CORRIDOR = "off_corridor"
    BLOCKED = "blocked"
    CROSSING = "crossing"


@dataclass(frozen=True)
class ReplanConfig:
    """When a plan stops being useful (SI units, sim time).

    stall_time, stall_distance: replan when progress along the path (arc length of its nearest
    point) has not grown by more than stall_distance for stall_time while the robot is farther
    than goal_radius from the goal. corridor, corridor_sigma: replan when the robot is farther
    from the path than corridor + corridor_sigma * |sigma| of the nearest path point (a path the
    planner is unsure of gets a wider corridor). block_margin: replan when a static obstacle not
    among those planned with (centre and radius within known_tolerance) comes closer than the
    robot radius + block_margin to the path ahead of the robot. min_interval: no replan for these
    triggers sooner than this after the last plan (a new goal or the period are not held back).
    clearance_margin: a plan closer than the robot radius + this to a static obstacle or wall is
    rejected. moving_horizon, moving_speed, moving_sweep: a moving obstacle is planned round where
    it will be when the robot, at moving_speed, could reach it (at most moving_horizon ahead), as
    one disc covering its next moving_sweep seconds, so the path passes behind it
    (:meth:`Replanner.predicted`); moving_margin: replan when that disc comes within the robot
    radius + this of the path ahead. Zero disables a trigger.
    """

    stall_time: float = 3.0
    stall_distance: float = 0.2
    goal_radius: float = 0.3
    corridor: float = 0.6
    corridor_sigma: float = 2.0
    block_margin: float = 0.05
    known_tolerance: float = 0.1
    min_interval: float = 1.0
    clearance_margin: float = CLEARANCE_MARGIN
    moving_horizon: float = 3.0
    moving_speed: float = 0.8
    moving_sweep: float = 1.5
    moving_margin: float = 0.05

    def __post_init__(self):
        require_numbers("ReplanConfig", {name: getattr(self, name) for name in (
            "stall_time", "stall_distance", "goal_radius", "corridor", "corridor_sigma", "block_margin",
            "known_tolerance", "min_interval", "clearance_margin", "moving_horizon", "moving_speed", "moving_sweep",
            "moving_margin")}, strict=False)


class Replanner:
    """When to plan, and the current plan; no I/O. ``planner`` has ``plan(start, goal, obstacles, room)``.

    Every trigger is a pure function of the views given to :meth:`update` (never wall time), so
    the service and the in-process runner replan on the same ticks. ``reasons`` counts the plans
    by :class:`ReplanReason`; ``rejected`` counts plans refused (unusable or too close).
    """

    def __init__(self, planner, replan_period: float = 0.0, fallback=None, config: ReplanConfig | None = None):
        if not (np.isfinite(replan_period) and replan_period >= 0.0):
            raise ConfigError(f"replan_period: must be finite and >= 0, got {replan_period!r}")
        self.planner, self.replan_period = planner, replan_period
        self.fallback = fallback or StraightPlanner()
        self.config = config or ReplanConfig()
        self.reset()

    def reset(self) -> None:
        self.planned_goal: np.ndarray | None = None
        self.planned_at = -np.inf
        self.planned_obstacles = np.zeros((0, 5))
        self.points: np.ndarray | None = None
        self.sigmas: np.ndarray | None = None
        self.source = ""
        self.plans = self.rejected = 0
        self.reasons: Counter[ReplanReason] = Counter()
        self.last_reason: ReplanReason | None = None
        self._progress, self._progress_at = -np.inf, -np.inf

    def stalled(self, view: WorldView) -> bool:
        """Progress along the path has not grown by stall_distance for stall_time, away from the goal.

        Keeps the last time progress grew that much (so call it on every view, as update does)."""
        config = self.config
        if self.points is None or config.stall_time <= 0.0:
            return False
        robot = np.asarray(view.robot[:2], dtype=float)
        _, along, _, _ = project(self.points, robot)
        if along > self._progress + config.stall_distance or self._progress_at == -np.inf:
            self._progress, self._progress_at = along, view.time
            return False
        away = np.hypot(*(np.asarray(view.goal, dtype=float) - robot)) > config.goal_radius
        return bool(away and view.time - self._progress_at >= config.stall_time)

    def off_corridor(self, view: WorldView) -> bool:
        """The robot is farther from the path than corridor + corridor_sigma * |sigma| there."""
        if self.points is None or self.config.corridor <= 0.0:
            return False
        distance, _, i, _ = project(self.points, np.asarray(view.robot[:2], dtype=float))
        sigma = float(np.hypot(*self.sigmas[i:i + 2].T).max())
        return bool(distance > self.config.corridor + self.config.corridor_sigma * sigma)

    def blocked(self, view: WorldView) -> bool:
        """A static obstacle unknown at plan time comes within robot radius + block_margin of the path ahead."""
        if self.points is None or self.config.block_margin <= 0.0:
            return False
        found = static_obstacles(view.obstacles)
        known = self.planned_obstacles
        if len(known) and len(found):
            near = (np.linalg.norm(found[:, None, :2] - known[None, :, :2], axis=-1) <= self.config.known_tolerance) \
                & (np.abs(found[:, None, 2] - known[None, :, 2]) <= self.config.known_tolerance)
            found = found[~near.any(axis=1)]
        return bool(len(found) and self._gap_ahead(view, found) < self.config.block_margin)

    def _gap_ahead(self, view: WorldView, discs: np.ndarray) -> float:
        """The smallest gap (m, beyond the robot radius) between the path ahead of the robot and ``discs``."""
        _, _, i, nearest = project(self.points, np.asarray(view.robot[:2], dtype=float))
        ahead = np.vstack([nearest, self.points[i + 1:]])
        a, b = (ahead[:-1], ahead[1:]) if len(ahead) > 1 else (ahead, ahead)
        return float((segment_distance(a, b, discs[:, :2]) - discs[None, :, 2] - ROBOT_RADIUS).min())

    def predicted(self, view: WorldView) -> np.ndarray:
        """The obstacles (N, 5) to plan with: static ones as they are; each moving one as a disc
        over where it will be from when the robot could reach it (its gap over moving_speed plus
        the closing speed, at most moving_horizon) for moving_sweep seconds, its centre kept in
        the room (obstacles bounce off walls). Without it a path planned round where a crossing
        obstacle is now runs into where it is going."""
        real = real_obstacles(view.obstacles)
        horizon = self.config.moving_horizon
        if horizon <= 0.0 or not len(real):
            return real
        speed = np.hypot(real[:, 3], real[:, 4])
        moving = speed >= STATIC_SPEED
        if not moving.any():
            return real
        robot = np.asarray(view.robot[:2], dtype=float)
        offset = real[:, :2] - robot
        distance = np.hypot(offset[:, 0], offset[:, 1])
        gap = np.maximum(distance - real[:, 2] - ROBOT_RADIUS, 0.0)
        closing = np.maximum(-(offset * real[:, 3:5]).sum(1) / np.maximum(distance, 1e-9), 0.0)
        tau = np.minimum(gap / (self.config.moving_speed + closing), horizon)
        out = real.copy()
        x_min, x_max, y_min, y_max = view.room
        sweep = self.config.moving_sweep
        centre = real[:, :2] + real[:, 3:5] * (tau + 0.5 * sweep)[:, None]
        radius = real[:, 2] + 0.5 * sweep * speed
        low = np.stack([x_min + real[:, 2], y_min + real[:, 2]], 1)
        high = np.stack([x_max - real[:, 2], y_max - real[:, 2]], 1)
        out[moving, :2] = np.clip(centre, low, high)[moving]
        out[moving, 2] = radius[moving]
        return out

    def crossing(self, view: WorldView) -> bool:
        """A moving obstacle, where it will be (:meth:`predicted`), comes within robot radius +
        moving_margin of the path ahead."""
        if self.points is None or self.config.moving_horizon <= 0.0 or self.config.moving_margin <= 0.0:
            return False
        predicted = self.predicted(view)
        moving = predicted[np.hypot(predicted[:, 3], predicted[:, 4]) >= STATIC_SPEED]
        return bool(len(moving) and self._gap_ahead(view, moving) < self.config.moving_margin)

    def due(self, view: WorldView) -> ReplanReason | None:
        """Why to plan for ``view`` now, or None: a new goal, the period, then (after min_interval)
        a blocked path, a moving obstacle crossing it, leaving the corridor, stalled progress."""
        goal = np.asarray(view.goal, dtype=float)
        if self.planned_goal is None or np.hypot(*(goal - self.planned_goal)) > GOAL_MOVED:
            return ReplanReason.NEW_GOAL
        stalled = self.stalled(view)
        if self.replan_period > 0.0 and view.time - self.planned_at >= self.replan_period:
            return ReplanReason.PERIOD
        if view.time - self.planned_at < self.config.min_interval:
            return None
        if self.blocked(view):
            return ReplanReason.BLOCKED
        if self.crossing(view):
            return ReplanReason.CROSSING
        if self.off_corridor(view):
            return ReplanReason.OFF_CORRIDOR
        return ReplanReason.STALLED if stalled else None

    def clear(self, points: np.ndarray, obstacles: np.ndarray, room) -> float:
        """The plan's clearance (m) from the static obstacles and walls, beyond the robot radius."""
        return clearance(points, static_obstacles(obstacles), room)

    def update(self, view: WorldView) -> bool:
        """Plan for ``view`` (robot, goal, obstacles, room, time) if due; True if a plan was made.

        The planner's plan is used if usable and clear by clearance_margin, else the fallback's;
        if neither is clear, the usable one with the most clearance (a path is better than none).
        """
        reason = self.due(view)
        if reason is None:
            return False
        goal = np.asarray(view.goal, dtype=float)
        self.planned_goal, self.planned_at = goal.copy(), view.time
        self.planned_obstacles = static_obstacles(view.obstacles)
        self._progress, self._progress_at = -np.inf, -np.inf
        self.reasons[reason] += 1
        self.last_reason = reason
        start = np.asarray(view.robot[:2], dtype=float)
        obstacles = self.predicted(view)
        best = None
        for planner in (self.planner, self.fallback):
            points, sigmas = planner.plan(start, goal, obstacles, view.room)
            points, sigmas = np.asarray(points, dtype=float), np.abs(np.asarray(sigmas, dtype=float))
            if not usable(points, sigmas, start, goal, view.room):
                self.rejected += 1
                continue
            gap = self.clear(points, view.obstacles, view.room)
            if best is None or gap > best[3]:
                best = (points, sigmas, planner.name, gap)
            if gap >= self.config.clearance_margin:
                break
            self.rejected += 1
        if best is None:
            return False
        self.points, self.sigmas, self.source, _ = best
        self.plans += 1
        self.stalled(view)
        return True

    def message(self, stamp: float, seq: int) -> PlannedPath | None:
        """The current plan as a Path message (None before the first usable plan)."""
        if self.points is None:
            return None
        return PlannedPath(stamp=stamp, seq=seq, points=tuple(map(tuple, self.points.tolist())),
                    sigmas=tuple(map(tuple, self.sigmas.tolist())), planner=self.source)

    def with_path(self, view: WorldView) -> WorldView:
        """``view`` with the current plan as its path (after :meth:`update`): what a local planner sees."""
        return replace(view, path=self.points, path_sigma=self.sigmas)
