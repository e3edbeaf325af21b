"""What a planner sees and returns: the pure-core interfaces of both planner kinds.

A :class:`LocalPlanner` turns one tick's :class:`WorldView` into a world-frame :class:`Twist`; a
:class:`GlobalPlanner` turns start, goal, obstacles and room into a path with per-point sigma.
Both are plugged in by name through a registry (``shared.registry``) and checked by
``shared.checks``. A planner core never does I/O. The in-process runner builds a :class:`WorldView` from the
simulator's state; a planner node builds the same view from bus messages
(:func:`view_from_messages`), so a planner behaves identically in both.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from shared.messages import Goal, Obstacles, Pedestrians, PlannedPath, RobotState, VelocityCommand

ROBOT_RADIUS = 0.225
PATH_END_TOLERANCE = 0.5
"""m: a global path must start and end within this of the start and the goal."""


@dataclass(frozen=True)
class Twist:
    """A velocity in the world frame: vx, vy (m/s), omega (rad/s)."""

    vx: float
    vy: float
    omega: float = 0.0

    def is_finite(self) -> bool:
        return math.isfinite(self.vx) and math.isfinite(self.vy) and math.isfinite(self.omega)


@dataclass(frozen=True)
class WorldView:
    """One tick's observation. Arrays are float64; shapes are given per field.

    robot: (6,) x, y, theta, vx, vy, omega (world frame)
    goal: (2,) x, y
    obstacles: (N, 5) x, y, radius, vx, vy
    pedestrians: (M, 5) x, y, radius, vx, vy
    room: (4,) x_min, x_max, y_min, y_max
    path: (K, 2) global path points or None; path_sigma: (K, 2) or None
    """

    time: float
    robot: np.ndarray
    goal: np.ndarray
    obstacles: np.ndarray
    pedestrians: np.ndarray
    room: np.ndarray
    path: np.ndarray | None = None
    path_sigma: np.ndarray | None = None

    def discs(self) -> np.ndarray:
        """(K, 5) every obstacle then every pedestrian (rows x, y, radius, vx, vy); padding rows
        (radius <= 0) left out. What a planner that treats both alike avoids."""
        discs = np.concatenate([np.asarray(self.obstacles, dtype=np.float64).reshape(-1, 5),
                                np.asarray(self.pedestrians, dtype=np.float64).reshape(-1, 5)])
        return discs[discs[:, 2] > 0.0]


def people_in_view(view: WorldView) -> bool:
    """Whether the view holds any pedestrian (padding rows of radius 0 do not count)."""
    pedestrians = np.asarray(view.pedestrians, dtype=np.float64).reshape(-1, 5)
    return bool(np.any(pedestrians[:, 2] > 0.0))


class ControlPeriod:
    """The control period from consecutive view times, for planners that integrate over it.

    Rounded to 1e-9 s (time stamps are nanoseconds on a robot), so ``k dt - (k - 1) dt`` gives back
    exactly ``dt``; ``default`` for the first view after :meth:`reset` or a time that does not advance.
    """

    DIGITS = 9

    def __init__(self, default: float):
        self.default = default
        self.reset()

    def reset(self) -> None:
        self._last: float | None = None

    def __call__(self, time: float) -> float:
        last, self._last = self._last, time
        if last is None:
            return self.default
        dt = round(time - last, self.DIGITS)
        return dt if dt > 0.0 and math.isfinite(dt) else self.default


class LocalPlanner(Protocol):
    """A local planner core: a world view in, a world-frame twist out, no I/O."""

    name: str

    def reset(self) -> None: ...

    def step(self, view: WorldView) -> Twist:
        """The command for ``view``: finite, |v| <= DEFAULT_MAX_SPEED, the same for the same views
        after a reset. Anything integrated over time uses the period between consecutive
        ``view.time`` values (the rate is the caller's choice, not assumed)."""
        ...


class GlobalPlanner(Protocol):
    """A global planner core: a path from start to goal around static discs, no I/O.

    ``plan(start (2,), goal (2,), obstacles (N, 5) x, y, radius, vx, vy (rows of radius <= 0 are
    padding), room (4,) x_min, x_max, y_min, y_max)`` -> ``(points (K, 2), sigmas (K, 2))`` in
    world metres: finite, from start to goal, inside the room, sigmas >= 0, and the same for the
    same inputs.
    """

    name: str

    def plan(self, start, goal, obstacles, room) -> tuple[np.ndarray, np.ndarray]: ...


def world_to_base(vx: float, vy: float, theta: float) -> tuple[float, float]:
    """Rotate a world-frame velocity into the base frame of a robot at heading theta."""
    c, s = math.cos(theta), math.sin(theta)
    return c * vx + s * vy, -s * vx + c * vy


def base_to_world(vx: float, vy: float, theta: float) -> tuple[float, float]:
    c, s = math.cos(theta), math.sin(theta)
    return c * vx - s * vy, s * vx + c * vy


def twist_to_command(twist: Twist, theta: float, stamp: float, seq: int, source: str,
                     reason: str = "") -> VelocityCommand:
    """A world-frame twist as a base-frame ``cmd_vel`` message (``reason``: why a guard's expert drove)."""
    vx, vy = world_to_base(twist.vx, twist.vy, theta)
    return VelocityCommand(stamp=stamp, seq=seq, vx=vx, vy=vy, omega=twist.omega, source=source, reason=reason)


DEFAULT_MAX_SPEED = 1.2
"""m/s: the local planner node's default speed limit on every command."""
DEFAULT_MAX_OMEGA = 4.0
"""rad/s: its default turn-rate limit."""


def safe_twist(twist: Twist, max_speed: float, max_omega: float) -> Twist:
    """A finite twist with |v| <= max_speed and |omega| <= max_omega (scaled, direction kept)."""
    if not twist.is_finite():
        return Twist(0.0, 0.0, 0.0)
    vx, vy, omega = twist.vx, twist.vy, twist.omega
    speed = math.hypot(vx, vy)
    if speed > max_speed:
        vx, vy = vx * (max_speed / speed), vy * (max_speed / speed)
    omega = max(-max_omega, min(max_omega, omega))
    if (vx, vy, omega) == (twist.vx, twist.vy, twist.omega):
        return twist
    return Twist(vx, vy, omega)


def view_from_messages(state: RobotState, goal: Goal, obstacles: Obstacles | None,
                       pedestrians: Pedestrians | None, path: PlannedPath | None = None) -> WorldView:
    """Build the planner's view from the latest bus messages."""
    obstacle_rows = [] if obstacles is None else [
        (o.x, o.y, o.radius, o.vx, o.vy) for o in obstacles.obstacles]
    pedestrian_rows = [] if pedestrians is None else [
        (p.x, p.y, p.radius, p.vx, p.vy) for p in pedestrians.pedestrians]
    room = (np.array([obstacles.room.x_min, obstacles.room.x_max, obstacles.room.y_min,
                      obstacles.room.y_max]) if obstacles is not None
            else np.array([-np.inf, np.inf, -np.inf, np.inf]))
    return WorldView(
        time=state.stamp,
        robot=np.array([state.x, state.y, state.theta, state.vx, state.vy, state.omega]),
        goal=np.array([goal.x, goal.y]),
        obstacles=np.array(obstacle_rows, dtype=float).reshape(-1, 5),
        pedestrians=np.array(pedestrian_rows, dtype=float).reshape(-1, 5),
        room=room,
        path=None if path is None else np.array(path.points, dtype=float).reshape(-1, 2),
        path_sigma=None if path is None else np.array(path.sigmas, dtype=float).reshape(-1, 2),
    )
