"""Pedestrian crowd core by ORCA (optimal reciprocal collision avoidance), no I/O: CrowdNav's humans.

The reference RVO2 library (van den Berg et al. 2011, through Python-RVO2, package
``pyrvo2-danieldugas``) chooses each pedestrian's velocity; this module keeps the states. Routes,
arrival and :meth:`OrcaCrowd.step`'s interface are :class:`services.pedestrians.core.PedestrianCrowd`'s,
so the two crowds are interchangeable (:func:`services.pedestrians.make_crowd`).

Per tick every pedestrian prefers ``delta / max(|delta|, slow_radius) * speed`` towards its target
(CrowdNav slows within 1 m of the goal; an arrived one prefers standing still but still gives way),
with RVO2 parameters as CrowdNav's humans (:class:`OrcaParams`). Obstacle discs (rows x, y,
radius, vx, vy) and the robot are RVO2 agents whose velocity and preferred velocity are their
own; their new velocities are discarded, so they do not react. ORCA shares avoidance between
agents, so a pedestrian takes half of it against these too, as it does against the robot in
CrowdNav. The room's walls are one RVO2 polygon listed clockwise (a bounding obstacle; RVO2
takes counterclockwise polygons as solid from outside).

Pedestrians with ``sees_robot`` are computed in a simulator that holds the robot, the others in
one without it; every pedestrian is in both, so each still sees every other. The simulators are
built on first use of a layout (robot or not, the obstacles' radii) and kept: each tick sets every
agent's position, velocity and preferred velocity from the numpy state, steps, and reads back the
new velocities; positions are integrated here (``pos += v dt``, float64), so the arrays stay the
truth and RVO2's own integration (float32) is never used. RVO2 has no randomness and is built
without OpenMP, so the same inputs give bit-identical states.

rvo2 is imported when the first ORCA crowd is built, so SFM-only runs never need it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.pedestrians.core import Routes
from shared.planning import ROBOT_RADIUS
from shared.scenarios import Scenario
from shared.sfm import DEFAULT_PARAMS


@dataclass(frozen=True)
class OrcaParams:
    """RVO2 settings of the ORCA crowd (CrowdNav's humans) and its route tolerances.

    neighbor_dist: m, agents farther than this are ignored. max_neighbors: at most this many
    nearest are considered. time_horizon, time_horizon_obst: s, how far ahead collisions with
    agents and with walls are avoided. safety: m added to every disc's radius (CrowdNav: 0.01).
    slow_radius: m, the preferred speed falls linearly within this distance of the target.
    waypoint_tolerance, goal_tolerance: m, as the SFM crowd's (shared.sfm.SFMParams).
    """

    neighbor_dist: float = 10.0
    max_neighbors: int = 10
    time_horizon: float = 5.0
    time_horizon_obst: float = 5.0
    safety: float = 0.01
    slow_radius: float = 1.0
    waypoint_tolerance: float = DEFAULT_PARAMS.waypoint_tolerance
    goal_tolerance: float = DEFAULT_PARAMS.goal_tolerance


DEFAULT_ORCA = OrcaParams()


def room_polygon(x_min: float, x_max: float, y_min: float, y_max: float) -> list[tuple[float, float]] | None:
    """The room's walls as an RVO2 bounding polygon (clockwise), or None for an unbounded room."""
    if not all(math.isfinite(v) for v in (x_min, x_max, y_min, y_max)):
        return None
    return [(x_min, y_min), (x_min, y_max), (x_max, y_max), (x_max, y_min)]


class _Layout:
    """One RVO2 simulator for [pedestrians, robot?, obstacles] with its wall polygon, kept across ticks."""

    def __init__(self, crowd: "OrcaCrowd", robot: bool, obstacle_radii: np.ndarray):
        import rvo2
        p = crowd.params
        self.sim = sim = rvo2.PyRVOSimulator(0.05, p.neighbor_dist, p.max_neighbors, p.time_horizon,
                                             p.time_horizon_obst, 0.3, 1.0)
        others = ([ROBOT_RADIUS] if robot else []) + list(obstacle_radii)
        for radius, speed in [*zip(crowd._radius, crowd._speed), *((r, 1.0) for r in others)]:
            sim.addAgent((0.0, 0.0), p.neighbor_dist, p.max_neighbors, p.time_horizon, p.time_horizon_obst,
                         float(radius) + p.safety, float(speed), (0.0, 0.0))
        if crowd._walls is not None:
            sim.addObstacle(crowd._walls)
            sim.processObstacles()

    def velocities(self, dt: float, rows: np.ndarray, others: np.ndarray, crowd: "OrcaCrowd",
                   pref: np.ndarray) -> list[tuple[float, float]]:
        """New velocities of the pedestrians ``rows`` after one ORCA step of ``dt``.

        others: (K, 4) x, y, vx, vy of the robot (if in this layout) and the obstacles.
        """
        sim = self.sim
        sim.setTimeStep(dt)
        m = crowd.count
        pos, vel = crowd._pos.tolist(), crowd._vel.tolist()
        for i, (xy, v, u) in enumerate(zip(pos, vel, pref.tolist())):
            sim.setAgentPosition(i, tuple(xy))
            sim.setAgentVelocity(i, tuple(v))
            sim.setAgentPrefVelocity(i, tuple(u))
        for j, (x, y, vx, vy) in enumerate(others.tolist(), start=m):
            sim.setAgentPosition(j, (x, y))
            sim.setAgentVelocity(j, (vx, vy))
            sim.setAgentPrefVelocity(j, (vx, vy))
            sim.setAgentMaxSpeed(j, max(math.hypot(vx, vy), 1.0))
        sim.doStep()
        return [sim.getAgentVelocity(i) for i in rows.tolist()]


class OrcaCrowd:
    """All pedestrians of one scenario walking by ORCA; the interface of PedestrianCrowd."""

    def __init__(self, scenario: Scenario, params: OrcaParams = DEFAULT_ORCA):
        self.params = params
        peds = scenario.pedestrians
        m = self._m = len(peds)
        self._pos = np.array([p.start for p in peds], dtype=float).reshape(m, 2)
        self._vel = np.zeros((m, 2))
        self._radius = np.array([p.radius for p in peds], dtype=float)
        self._speed = np.array([p.speed for p in peds], dtype=float)
        self._sees = np.array([p.sees_robot for p in peds], dtype=bool)
        self._rows = np.arange(m)
        self._routes = Routes(peds, params.waypoint_tolerance, params.goal_tolerance)
        self._arrived, self._target, self._tol = self._routes.arrived, self._routes.target, self._routes.tolerance
        self._walls = room_polygon(*scenario.room.bounds())
        self._layouts: dict[tuple[bool, bytes], _Layout] = {}

    @property
    def count(self) -> int:
        return self._m

    @property
    def arrived(self) -> np.ndarray:
        """(M,) bool: which pedestrians have reached their final goal and stopped."""
        return self._arrived.copy()

    @property
    def targets(self) -> np.ndarray:
        """(M, 2) the point each pedestrian currently walks towards."""
        return self._target.copy()

    def states(self) -> np.ndarray:
        """(M, 5) float64: x, y, radius, vx, vy."""
        return np.concatenate((self._pos, self._radius[:, None], self._vel), axis=1)

    def _layout(self, robot: bool, obstacle_radii: np.ndarray) -> _Layout:
        key = (robot, obstacle_radii.tobytes())
        layout = self._layouts.get(key)
        if layout is None:
            if len(self._layouts) >= 8:
                self._layouts.clear()
            layout = self._layouts[key] = _Layout(self, robot, obstacle_radii)
        return layout

    def step(self, dt: float, robot: np.ndarray | None, obstacles: np.ndarray | None) -> np.ndarray:
        """Advance every pedestrian by ``dt`` s and return the new states (M, 5).

        robot: (6,) x, y, theta, vx, vy, omega, or None for no robot. obstacles: (N, >=3) rows
        x, y, radius, vx, vy (velocity 0 when absent; rows of radius 0 are padding and ignored), or None.
        """
        m = self._m
        if m == 0:
            return np.zeros((0, 5))
        delta = self._target - self._pos
        reached = np.hypot(delta[:, 0], delta[:, 1]) < self._tol
        if reached.any():
            self._routes.advance(reached)
            delta = self._target - self._pos
        dist = np.hypot(delta[:, 0], delta[:, 1])
        scale = np.where(self._arrived, 0.0, self._speed / np.maximum(dist, self.params.slow_radius))
        pref = delta * scale[:, None]

        rows = np.zeros((0, 5)) if obstacles is None else np.asarray(obstacles, dtype=float)
        if rows.shape[1] < 5:     # x, y, radius only: standing still
            rows = np.hstack([rows, np.zeros((len(rows), 5 - rows.shape[1]))])
        rows = rows[rows[:, 2] > 0.0]
        obstacle_states = rows[:, [0, 1, 3, 4]]
        new = np.empty((m, 2))
        seeing = self._sees if robot is not None else np.zeros(m, dtype=bool)
        if seeing.any():
            r = np.asarray(robot, dtype=float)
            others = np.vstack([[r[0], r[1], r[3], r[4]], obstacle_states])
            which = self._rows[seeing]
            new[which] = self._layout(True, rows[:, 2]).velocities(dt, which, others, self, pref)
        if not seeing.all():
            which = self._rows[~seeing]
            new[which] = self._layout(False, rows[:, 2]).velocities(dt, which, obstacle_states, self, pref)
        self._vel[:] = new
        self._pos += new * dt
        return self.states()
