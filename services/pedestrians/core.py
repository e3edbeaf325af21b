"""Pedestrian crowd core: the scenario's pedestrians walking by the Social Force Model, no I/O.

Each pedestrian follows its route (waypoints in order, then the goal; with ``loop`` the route
start -> waypoints -> goal -> start repeats). A pedestrian without ``loop`` that comes within
``params.goal_tolerance`` of its goal has arrived: its desired velocity is zero from then on (it
still yields to others). Pedestrians repel each other and the robot repels them like one more
agent (radius :data:`shared.planning.ROBOT_RADIUS`), so they react to it, except those whose
``sees_robot`` is false: their robot terms are zero (CrowdNav's invisible robot). Integration is
semi-implicit Euler with the speed capped at ``max_speed_factor`` times each one's desired speed.
Each pedestrian feels at most :data:`NEIGHBOURS` other pedestrians, the nearest at the start of
the tick (as ORCA's ``max_neighbors``), besides the robot and every obstacle, so a crowd of
hundreds costs in proportion to its size. A crowd of at most ``NEIGHBOURS + 1`` (the ``crowd``
family's 3-8 people, every SFM crowd of the reported suites) is unaffected: every pair counts.
The model has no randomness, so the same inputs give bit-identical states.

Each tick runs as one compiled loop (:mod:`services.pedestrians.kernel`, numba); ``kernel=False``
runs the same maths as numpy array operations (the reference; tests hold the two within 1e-12).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from services.pedestrians import kernel
from shared.planning import ROBOT_RADIUS
from shared.scenarios import Scenario
from shared.sfm import DEFAULT_PARAMS, PairTerms, SFMParams, WallTerms, repulsion

STATE_COLUMNS = ("x", "y", "radius", "vx", "vy")
_EMPTY_ROBOT = np.zeros(0)
_NO_OBSTACLES = np.zeros((0, 5))
NEIGHBOURS = 16
"""Other pedestrians each pedestrian reacts to (the nearest); None or 0: all of them. Chosen by the
cap's effect on `vo` among 40 SFM people (docs/benchmarks.md): 10 doubled its collisions there."""


def nearest_mask(z: np.ndarray, count: int, columns: int) -> np.ndarray:
    """(M, columns) bool: for each of the M pedestrians at ``z`` (complex), its ``count`` nearest
    others (ties to the lower index) among the first M columns, and every column after them
    (robot, obstacles). The numpy reference of :func:`services.pedestrians.kernel.nearest_others`."""
    m = len(z)
    offset = z[None, :] - z[:, None]
    distance = offset.real * offset.real + offset.imag * offset.imag
    np.fill_diagonal(distance, np.inf)
    mask = np.ones((m, columns), dtype=bool)
    mask[:, :m] = False
    mask[np.arange(m)[:, None], np.argsort(distance, axis=1, kind="stable")[:, :count]] = True
    return mask


class Routes:
    """Where each pedestrian walks and how far along it is; shared by the SFM and ORCA crowds, so
    both walk the same routes.

    A route is the waypoints then the goal, and with ``loop`` the start again; a point is reached
    within its tolerance (``waypoint_tolerance`` for waypoints, ``goal_tolerance`` else). ``target``
    (M, 2), ``tolerance`` (M,) and ``arrived`` (M,) are updated in place by :meth:`advance`, so
    views of them stay valid; an arrived pedestrian's tolerance is -1 (nothing more to reach).
    """

    def __init__(self, pedestrians, waypoint_tolerance: float, goal_tolerance: float):
        points_of, tolerances = [], []
        for p in pedestrians:
            points = [tuple(w) for w in p.waypoints] + [tuple(p.goal)]
            tol = [waypoint_tolerance] * len(p.waypoints) + [goal_tolerance]
            if p.loop:
                points.append(tuple(p.start))
                tol.append(goal_tolerance)
            points_of.append(points)
            tolerances.append(tol)
        m = len(points_of)
        length = max((len(r) for r in points_of), default=1)
        self._points = np.zeros((m, length, 2))
        self._tolerances = np.zeros((m, length))
        for i, (points, tol) in enumerate(zip(points_of, tolerances)):
            self._points[i, :len(points)] = points
            self._tolerances[i, :len(tol)] = tol
        self._length = np.array([len(r) for r in points_of], dtype=np.int64)
        self._loop = np.array([p.loop for p in pedestrians], dtype=bool)
        self._rows = np.arange(m)
        self._index = np.zeros(m, dtype=np.int64)
        self.arrived = np.zeros(m, dtype=bool)
        self.target = self._points[:, 0].copy()
        self.tolerance = self._tolerances[:, 0].copy()

    def advance(self, reached: np.ndarray) -> None:
        """Move the reached pedestrians' targets on; a non-looping one at its goal has arrived."""
        done = reached & (self._index == self._length - 1) & ~self._loop
        self.arrived |= done
        move = reached & ~done
        self._index[move] = (self._index[move] + 1) % self._length[move]
        self.target[:] = self._points[self._rows, self._index]
        self.tolerance[:] = np.where(self.arrived, -1.0, self._tolerances[self._rows, self._index])


class PedestrianCrowd:
    """All pedestrians of one scenario; :meth:`step` advances them together (vectorised)."""

    def __init__(self, scenario: Scenario, params: SFMParams = DEFAULT_PARAMS, *, kernel: bool = True,
                 neighbours: int | None = NEIGHBOURS):
        self.params = params
        self.kernel = kernel
        if neighbours is not None and (isinstance(neighbours, bool) or not isinstance(neighbours, int)
                                       or neighbours < 0):
            raise ValueError(f"PedestrianCrowd.neighbours must be a whole number >= 0 or None, got {neighbours!r}")
        self.neighbours = neighbours or 0
        """Other pedestrians each one reacts to, the nearest (0: all)."""
        peds = scenario.pedestrians
        m = len(peds)
        self._m = m
        self._room = np.array([scenario.room.x_min, scenario.room.x_max,
                               scenario.room.y_min, scenario.room.y_max])
        self._layout_key: tuple[bool, int] | None = None
        self._centres = np.array([complex(*p.start) for p in peds], dtype=np.complex128).reshape(m)
        self._other_vel = np.zeros(m, dtype=np.complex128)
        self._bind(self._centres[:m], self._other_vel[:m])
        self._radius = np.array([p.radius for p in peds], dtype=float)
        self._speed = np.array([p.speed for p in peds], dtype=float)
        self._max_speed = params.max_speed_factor * self._speed
        self._blind = np.array([not p.sees_robot for p in peds], dtype=bool)
        self._routes = Routes(peds, params.waypoint_tolerance, params.goal_tolerance)
        self._arrived, self._target, self._tol = self._routes.arrived, self._routes.target, self._routes.tolerance
        self._zt = self._target.view(np.complex128)[:, 0]
        self._active = np.ones(m)
        self._radius_column = self._radius[:, None]
        self._inv_tau = 1.0 / params.tau
        self._walls = WallTerms.build(self._room, params)
        self._terms: dict[tuple[bool, bytes], PairTerms] = {}
        self._force = np.zeros(m, dtype=np.complex128)
        self._cos_half = math.cos(params.fov_half_angle)
        self._agent = np.ascontiguousarray(np.stack([self._speed, self._max_speed, self._active, self._tol]))
        walls = self._walls
        self._wall_rows = np.ascontiguousarray(np.vstack([walls.gain, walls.offset[None], walls.push.T]))
        self._states = np.zeros((m, 5))
        self._states[:, 2] = self._radius
        self._packed: dict[tuple[bool, bytes], tuple] = {}

    def _bind(self, z: np.ndarray, v: np.ndarray) -> None:
        """Use the complex arrays ``z``, ``v`` (M,) as the positions and velocities (float views too)."""
        self._z, self._v = z, v
        self._pos = z.view(np.float64).reshape(-1, 2)
        self._vel = v.view(np.float64).reshape(-1, 2)

    def _layout(self, robot: bool, count: int) -> tuple[np.ndarray, np.ndarray]:
        """Disc centres and velocities (complex) as [pedestrians, robot?, obstacles].

        The pedestrians' own positions and velocities live in the first M entries, so they
        need no copying each step; the buffers are rebuilt when the layout changes.
        """
        key = (robot, count)
        if key != self._layout_key:
            m = self._m
            size = m + int(robot) + count
            centres = np.zeros(size, dtype=np.complex128)
            other_vel = np.zeros(size, dtype=np.complex128)
            centres[:m], other_vel[:m] = self._z, self._v
            self._bind(centres[:m], other_vel[:m])
            self._centres, self._other_vel = centres, other_vel
            self._obstacle_xy = centres[size - count:].view(np.float64).reshape(-1, 2)
            self._layout_key = key
        return self._centres, self._other_vel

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
        return np.concatenate((self._pos, self._radius_column, self._vel), axis=1)

    def _pair_terms(self, robot: bool, obstacle_radii: np.ndarray) -> PairTerms:
        """Constants for pedestrians against [pedestrians, robot?, obstacles], cached by layout."""
        key = (robot, obstacle_radii.tobytes())
        terms = self._terms.get(key)
        if terms is None:
            p = self.params
            obstacle_radii = np.ascontiguousarray(obstacle_radii, dtype=float)
            agents = self._m + int(robot)
            radii = np.concatenate((self._radius, [ROBOT_RADIUS] if robot else [], obstacle_radii))
            k = len(obstacle_radii)
            amplitude = np.r_[np.full(agents, p.agent_strength), np.full(k, p.obstacle_amplitude)]
            decay = np.r_[np.full(agents, p.agent_range), np.full(k, p.obstacle_range)]
            is_agent = np.r_[np.ones(agents, bool), np.zeros(k, bool)]
            terms = PairTerms.build(self._radius, radii, amplitude, decay, anisotropic=is_agent,
                                    body=is_agent, skip_self=True, params=p)
            if robot and self._blind.any():
                for plane in (terms.amplitude, terms.amplitude_behind, terms.fov_slope):
                    plane[self._blind, self._m] = 0.0   # the robot column: invisible to these rows
            if len(self._terms) > 64:
                self._terms.clear()
            self._terms[key] = terms
        return terms

    def step(self, dt: float, robot: np.ndarray | None, obstacles: np.ndarray | None) -> np.ndarray:
        """Advance every pedestrian by ``dt`` s and return the new states (M, 5).

        robot: (6,) x, y, theta, vx, vy, omega, or None for no robot. obstacles: (N, >=3) rows
        x, y, radius, ... (their velocities are ignored), or None.
        """
        m = self._m
        if m == 0:
            return np.zeros((0, 5))
        p = self.params
        has_robot = robot is not None
        count = 0 if obstacles is None else len(obstacles)
        centres, other_vel = self._layout(has_robot, count)
        if self.kernel:
            return self._kernel_step(dt, robot, obstacles, count)
        z, v = self._z, self._v
        delta = self._zt - z
        dist = np.abs(delta)
        reached = dist < self._tol
        if reached.any():
            self._advance(reached)
            delta = self._zt - z
            dist = np.abs(delta)
        e = delta * (self._active / np.maximum(dist, 1e-12))
        force = self._speed * e
        force -= v
        force *= self._inv_tau

        if has_robot:
            centres[m] = complex(robot[0], robot[1])
            other_vel[m] = complex(robot[3], robot[4])
        if count:
            self._obstacle_xy[:] = obstacles[:, 0:2]
            terms = self._pair_terms(has_robot, obstacles[:, 2])
        else:
            terms = self._pair_terms(has_robot, np.zeros(0))
        if 0 < self.neighbours < m - 1:
            near = nearest_mask(z, self.neighbours, len(centres))
            terms = replace(terms, amplitude=terms.amplitude * near, amplitude_behind=terms.amplitude_behind * near,
                            fov_slope=terms.fov_slope * near)
        u = v[:, None] - other_vel if p.prediction_horizon > 0.0 else None
        force += repulsion(z, centres, terms, p, e, u)
        force += self._walls.force(self._pos, p).view(np.complex128)[:, 0]

        force *= dt
        v += force
        speed = np.abs(v)
        np.maximum(speed, 1e-12, out=speed)
        scale = np.divide(self._max_speed, speed, out=speed)
        v *= np.minimum(1.0, scale, out=scale)
        z += v * dt
        return self.states()

    def _kernel_step(self, dt: float, robot, obstacles, count: int) -> np.ndarray:
        """:meth:`step` as one compiled call (:mod:`services.pedestrians.kernel`)."""
        robot = _EMPTY_ROBOT if robot is None else np.ascontiguousarray(robot, dtype=float)
        obstacles = _NO_OBSTACLES if not count else np.ascontiguousarray(obstacles, dtype=float)
        radii = obstacles[:, 2]
        key = (len(robot) == 6, radii.tobytes())
        packed = self._packed.get(key)
        if packed is None:
            terms = self._pair_terms(len(robot) == 6, radii)
            p = self.params
            pair = np.ascontiguousarray(np.stack([terms.rsum, terms.neg_inv_decay, terms.amplitude,
                                                  terms.amplitude_behind, terms.fov_slope], axis=-1))
            scalars = np.zeros(kernel.SCALARS)
            scalars[[kernel.SCALAR_INV_TAU, kernel.SCALAR_HORIZON, kernel.SCALAR_MAX_EXPONENT,
                     kernel.SCALAR_COS_HALF, kernel.SCALAR_CLIP, kernel.SCALAR_STEP_FOV,
                     kernel.SCALAR_ANISOTROPIC, kernel.SCALAR_NEIGHBOURS]] = (
                self._inv_tau, p.prediction_horizon, p.max_exponent, self._cos_half,
                float(terms.peak > p.max_exponent), float(p.fov_lambda is None), float(terms.anisotropic),
                float(self.neighbours))
            packed = self._packed[key] = (terms.tie, pair, scalars)
            if len(self._packed) > 64:
                self._packed.clear()
        tie, pair, scalars = packed
        scalars[kernel.SCALAR_DT] = dt
        args = (self._z, self._v, self._zt, self._agent, self._centres, self._other_vel, tie, pair, scalars,
                self._wall_rows, robot, obstacles, self._states, self._force)
        if not kernel.crowd_step(*args, True):
            self._advance(np.abs(self._zt - self._z) < self._tol)
            kernel.crowd_step(*args, False)
        return self._states.copy()

    def _advance(self, reached: np.ndarray) -> None:
        """Move the reached pedestrians' targets on (:class:`Routes`) and tell the kernel who still walks."""
        self._routes.advance(reached)
        self._active[:] = np.where(self._arrived, 0.0, 1.0)
        self._agent[kernel.AGENT_ACTIVE] = self._active
        self._agent[kernel.AGENT_TOLERANCE] = self._tol
