"""The Dynamic Window Approach (Fox, Burgard & Thrun 1997) for the omnidirectional Robotino: the
classical local planner ``dwa`` (no I/O).

Per control tick, with period dt measured from consecutive ``view.time`` values:

1. **Dynamic window.** World-frame velocities (vx, vy) reachable within one period from the
   current velocity under ``max_accel`` per axis, sampled on a ``samples`` x ``samples`` grid,
   and limited to the admissible speed ``min(max_speed, sqrt(2 stop_decel d))`` at goal distance
   d (samples beyond it are scaled back onto it, so the robot can brake onto the goal).
2. **Forward simulation.** Each sample is held for ``horizon`` seconds while obstacles and
   pedestrians keep their velocities (``view.obstacles`` / ``view.pedestrians`` columns x, y,
   radius, vx, vy). The smallest gap between the robot disc and any of them over the horizon is the
   exact closest approach of the relative linear motion; the gap to the walls (``view.room``) is
   smallest at an end of the straight trajectory. A sample whose gap falls below ``margin`` is
   discarded; if every one is, the sample with the largest gap is taken (brake or back away).
3. **Objective** (the paper's weighted sum, each term normalised to [0, 1] or [-1, 1]):
   ``heading * (v . e) / max_speed + distance * min(gap, gap_cap) / gap_cap
   + velocity * |v| / max_speed``, e the unit vector to the target. For a holonomic robot the
   heading term is the velocity's progress towards the target rather than the body's alignment.

The target is the point ``lookahead`` metres along ``view.path`` ahead of the path point nearest
the robot when a path is given (the goal when that runs past the path's end), else the goal.
All samples are scored at once in numpy. Omega is 0: the robot keeps its heading.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from shared import polyline
from shared.episode import DEFAULT_DT
from shared.errors import ConfigError, require_numbers
from shared.planning import ROBOT_RADIUS, ControlPeriod, Twist, WorldView


@dataclass(frozen=True)
class DWAConfig:
    """Settings of the DWA planner (SI units).

    max_speed: m/s, speed limit. max_accel: m/s^2, per-axis acceleration bounding the window.
    dt_control: s, period of the first step after a reset (later ones come from view.time).
    samples: velocity samples per axis of the window (samples**2 in all).
    horizon: s, forward-simulation time of each sample.
    margin: m, smallest admissible gap between the robot disc and an obstacle, pedestrian or wall.
    gap_cap: m, gaps beyond this score the same in the distance term.
    heading, distance, velocity: weights of the three terms of the objective.
    stop_decel: m/s^2, deceleration of the arrival profile near the goal.
    lookahead: m, distance along the global path of the followed point.
    """

    max_speed: float = 0.8
    max_accel: float = 1.5
    dt_control: float = DEFAULT_DT
    samples: int = 21
    horizon: float = 1.5
    margin: float = 0.05
    gap_cap: float = 1.0
    heading: float = 1.0
    distance: float = 0.2
    velocity: float = 0.1
    stop_decel: float = 0.5
    lookahead: float = 1.0

    def __post_init__(self) -> None:
        require_numbers("dwa", {name: getattr(self, name) for name in (
            "max_speed", "max_accel", "dt_control", "horizon", "gap_cap", "stop_decel", "lookahead")})
        require_numbers("dwa", {name: getattr(self, name) for name in ("margin", "heading", "distance", "velocity")},
                        strict=False)
        if not (isinstance(self.samples, int) and self.samples >= 2):
            raise ConfigError(f"dwa samples: must be an integer >= 2, got {self.samples!r}")


class DWAPlanner:
    """Dynamic Window Approach for a holonomic robot (:class:`shared.planning.LocalPlanner`, name ``dwa``)."""

    name = "dwa"

    def __init__(self, config: DWAConfig | None = None, **overrides: float):
        """``overrides`` set :class:`DWAConfig` fields by name (e.g. ``horizon=2.0``)."""
        self.config = replace(config or DWAConfig(), **overrides)
        self._grid = np.linspace(-1.0, 1.0, self.config.samples)
        self.reset()

    def reset(self) -> None:
        """Start a new episode: forget the previous view's time."""
        self._period = ControlPeriod(self.config.dt_control)

    def step(self, view: WorldView) -> Twist:
        cfg = self.config
        dt = self._period(float(view.time))
        robot = np.asarray(view.robot, dtype=float).reshape(6)
        position, velocity = robot[:2], robot[3:5]
        goal = np.asarray(view.goal, dtype=float).reshape(2)
        goal_dist = float(np.hypot(*(goal - position)))
        to_target = polyline.lookahead_point(view.path, position, cfg.lookahead, goal) - position
        norm = float(np.hypot(*to_target))
        direction = to_target / norm if norm > 1e-9 else np.zeros(2)

        reach = cfg.max_accel * dt
        vx, vy = np.meshgrid(velocity[0] + reach * self._grid, velocity[1] + reach * self._grid, indexing="ij")
        samples = np.column_stack([vx.ravel(), vy.ravel()])
        limit = min(cfg.max_speed, math.sqrt(2.0 * cfg.stop_decel * goal_dist))
        speed = np.hypot(samples[:, 0], samples[:, 1])
        over = speed > limit
        samples[over] *= (limit / speed[over])[:, None]
        speed = np.minimum(speed, limit)

        gap = self._gap(position, samples, view)
        score = (cfg.heading * (samples @ direction) / cfg.max_speed
                 + cfg.distance * np.minimum(gap, cfg.gap_cap) / cfg.gap_cap
                 + cfg.velocity * speed / cfg.max_speed)
        admissible = gap >= cfg.margin
        best = int(np.argmax(np.where(admissible, score, -np.inf))) if admissible.any() else int(np.argmax(gap))
        command = samples[best]
        if not np.all(np.isfinite(command)):
            return Twist(0.0, 0.0, 0.0)
        return Twist(float(command[0]), float(command[1]), 0.0)

    def _gap(self, position: np.ndarray, samples: np.ndarray, view: WorldView) -> np.ndarray:
        """Per sample (S,): the smallest gap (m) between the robot disc and any disc or wall over the horizon."""
        horizon = self.config.horizon
        discs = view.discs()
        gap = np.full(len(samples), np.inf)
        if len(discs):
            offset = (position - discs[:, :2])[None, :, :]
            relative = samples[:, None, :] - discs[None, :, 3:5]
            speed2 = (relative ** 2).sum(-1)
            t = np.clip(-(offset * relative).sum(-1) / np.maximum(speed2, 1e-12), 0.0, horizon)
            closest = np.linalg.norm(offset + relative * t[..., None], axis=-1)
            gap = (closest - discs[None, :, 2]).min(axis=1)
        x_min, x_max, y_min, y_max = np.asarray(view.room, dtype=float).reshape(4)
        for end in (np.broadcast_to(position, samples.shape), position + samples * horizon):
            walls = np.minimum(np.minimum(end[:, 0] - x_min, x_max - end[:, 0]),
                               np.minimum(end[:, 1] - y_min, y_max - end[:, 1]))
            gap = np.minimum(gap, walls)
        return gap - ROBOT_RADIUS
