"""ORCA (optimal reciprocal collision avoidance, van den Berg et al. 2011) as the robot's local
planner ``orca``: CrowdNav's ORCA robot baseline, through the reference RVO2 library (no I/O).

Per control tick the robot is one RVO2 agent (radius ROBOT_RADIUS + ``safety``, speed limit
``max_speed``) among the view's pedestrians and obstacles, each an agent whose velocity and
preferred velocity are its own (CrowdNav's ORCA policy); the room's walls are a bounding polygon.
The robot prefers ``delta / max(|delta|, slow_radius) * max_speed`` towards its target: the point
``lookahead`` m along ``view.path`` when one is given (shared.polyline.lookahead_point), else the goal. One RVO2 step
of the control period (from ``view.time``, shared.planning.ControlPeriod) gives the robot's new
velocity, returned as the world-frame twist (omega 0: the heading is kept).

ORCA assumes every other agent takes half of the avoidance; pedestrians that do not see the robot
take none, which is why CrowdNav's ORCA robot collides more in the invisible setting.

A fresh simulator is built each tick, centred on the robot (RVO2 computes in float32, so
coordinates far from the origin would lose centimetres), which makes the output a function of the
view and the period alone: deterministic, and the same after ``reset()`` as fresh.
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
class ORCAConfig:
    """Settings of the ORCA planner (SI units; RVO2 parameters as CrowdNav's ORCA robot).

    max_speed: m/s. neighbor_dist: m, agents farther away are ignored. max_neighbors: at most
    this many nearest count. time_horizon, time_horizon_obst: s, how far ahead collisions with
    agents and with walls are avoided. safety: m added to every radius (CrowdNav: 0.01).
    slow_radius: m, the preferred speed falls linearly within this of the target.
    lookahead: m, distance along the global path of the followed point.
    dt_control: s, the period of the first step after a reset (later ones come from view.time).
    """

    max_speed: float = 1.0
    neighbor_dist: float = 10.0
    max_neighbors: int = 10
    time_horizon: float = 5.0
    time_horizon_obst: float = 5.0
    safety: float = 0.01
    slow_radius: float = 1.0
    lookahead: float = 1.0
    dt_control: float = DEFAULT_DT

    def __post_init__(self) -> None:
        require_numbers("orca", {name: getattr(self, name) for name in (
            "max_speed", "neighbor_dist", "time_horizon", "time_horizon_obst", "slow_radius", "lookahead",
            "dt_control")})
        require_numbers("orca", {"safety": self.safety}, strict=False)
        if not (isinstance(self.max_neighbors, int) and self.max_neighbors >= 1):
            raise ConfigError(f"orca max_neighbors: must be an integer >= 1, got {self.max_neighbors!r}")


class ORCAPlanner:
    """The robot as an ORCA agent (:class:`shared.planning.LocalPlanner`, name ``orca``)."""

    name = "orca"

    def __init__(self, config: ORCAConfig | None = None, **overrides: float):
        """``overrides`` set :class:`ORCAConfig` fields by name (e.g. ``max_speed=0.8``)."""
        import rvo2
        self._rvo2 = rvo2
        self.config = replace(config or ORCAConfig(), **overrides)
        self.reset()

    def reset(self) -> None:
        """Start a new episode: forget the previous view's time."""
        self._period = ControlPeriod(self.config.dt_control)

    def step(self, view: WorldView) -> Twist:
        cfg = self.config
        dt = self._period(float(view.time))
        robot = np.asarray(view.robot, dtype=float).reshape(6)
        origin = robot[:2]
        goal = np.asarray(view.goal, dtype=float).reshape(2)
        delta = polyline.lookahead_point(view.path, origin, cfg.lookahead, goal) - origin
        distance = float(np.hypot(*delta))
        pref = delta * (cfg.max_speed / max(distance, cfg.slow_radius))
        discs = np.vstack([np.asarray(view.pedestrians, dtype=float).reshape(-1, 5),
                           np.asarray(view.obstacles, dtype=float).reshape(-1, 5)])
        discs = discs[(discs[:, 2] > 0.0) & np.all(np.isfinite(discs), axis=1)]
        discs[:, :2] -= origin
        near = np.hypot(discs[:, 0], discs[:, 1]) - discs[:, 2] < cfg.neighbor_dist
        discs = discs[near]

        sim = self._rvo2.PyRVOSimulator(dt, cfg.neighbor_dist, cfg.max_neighbors, cfg.time_horizon,
                                        cfg.time_horizon_obst, ROBOT_RADIUS + cfg.safety, cfg.max_speed)
        velocity = robot[3:5]
        if not np.all(np.isfinite(velocity)):
            velocity = np.zeros(2)
        sim.addAgent((0.0, 0.0), cfg.neighbor_dist, cfg.max_neighbors, cfg.time_horizon, cfg.time_horizon_obst,
                     ROBOT_RADIUS + cfg.safety, cfg.max_speed, (float(velocity[0]), float(velocity[1])))
        sim.setAgentPrefVelocity(0, (float(pref[0]), float(pref[1])))
        for x, y, radius, vx, vy in discs.tolist():
            agent = sim.addAgent((x, y), cfg.neighbor_dist, cfg.max_neighbors, cfg.time_horizon,
                                 cfg.time_horizon_obst, radius + cfg.safety, max(math.hypot(vx, vy), cfg.max_speed),
                                 (vx, vy))
            sim.setAgentPrefVelocity(agent, (vx, vy))
        walls = _walls(np.asarray(view.room, dtype=float).reshape(4), origin, cfg.neighbor_dist)
        if walls:
            for wall in walls:
                sim.addObstacle(wall)
            sim.processObstacles()
        sim.doStep()
        vx, vy = sim.getAgentVelocity(0)
        speed = math.hypot(vx, vy)
        if not math.isfinite(speed):
            return Twist(0.0, 0.0, 0.0)
        if speed > cfg.max_speed:
            vx, vy = vx * cfg.max_speed / speed, vy * cfg.max_speed / speed
        return Twist(float(vx), float(vy), 0.0)


def _walls(room: np.ndarray, origin: np.ndarray, reach: float) -> list[list[tuple[float, float]]]:
    """The room's walls relative to ``origin`` as RVO2 polygons: one bounding polygon (clockwise).

    An unbounded side (infinite bound) is pushed out beyond ``reach`` so the polygon stays finite;
    an entirely unbounded room has no walls.
    """
    x_min, x_max, y_min, y_max = room
    if not np.any(np.isfinite(room)):
        return []
    far = 2.0 * reach + 1.0
    x_min = x_min - origin[0] if math.isfinite(x_min) else -far
    x_max = x_max - origin[0] if math.isfinite(x_max) else far
    y_min = y_min - origin[1] if math.isfinite(y_min) else -far
    y_max = y_max - origin[1] if math.isfinite(y_max) else far
    return [[(x_min, y_min), (x_min, y_max), (x_max, y_max), (x_max, y_min)]]
