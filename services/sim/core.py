"""The simulator core: a pymunk world with the Robotino, walls, obstacles and pedestrians. No I/O.

World (REP-103, SI units): a rectangular room whose four sides are static wall segments;
circular obstacles, static ones fixed, moving ones kinematic bodies at constant velocity that
bounce off the walls (the velocity component into a wall is reflected when the disc touches it);
pedestrians as kinematic discs whose states come from outside (:meth:`Simulator.set_pedestrians`);
the robot as a dynamic 20 kg disc of radius 0.225 m.

One tick of ``dt`` is ``substeps`` physics steps. The base-frame command fixes target wheel
speeds (speed-limited); each substep moves the wheels towards them under the acceleration
limit, turns them back into a base twist, rotates it into the world frame with the current
heading and sets it as the robot body's velocity; pymunk then integrates and resolves contacts.

Pedestrians: :meth:`set_pedestrians` gives their states at the END of the next tick. Over the
tick each pedestrian body moves in a straight line from its current position to that target (its
body velocity is the displacement over ``dt``); afterwards :meth:`pedestrians` returns the target
exactly. Without a new target a pedestrian keeps its last velocity (dead reckoning). A state
of radius 0 is a pedestrian not in the scene (a replayed person before it appears or after it
left; other crowds' radii must be positive): it touches nothing, and :meth:`view` leaves it out,
so planners see only who is there.

Outcomes (the contract in ARCHITECTURE.md), checked after every substep:

- collision: the robot disc touches an obstacle, a pedestrian or a wall. An exact geometric test
  finds the minimum distance over each substep of the robot and each nearby disc (both move in a
  straight line within a substep), so a touching contact is never missed, not even a graze
  between substeps; pymunk's own contact callbacks are a second detector.
- success: the robot centre comes within 0.2 m of the goal (also tested over the substep), with
  no collision in the same substep or before.
- timeout: at the end of a tick, time >= time_limit (also when the tick's collision or success
  came after time_limit, for a time_limit that is not a whole number of ticks).

An outcome ends the episode at the end of that substep: ``time`` is that substep's end (every
other tick ends on the tick grid, ``tick * dt``) and the pedestrians are left part way.

Determinism: bodies are created in a fixed order, nothing is random, and all state updates are
done in a fixed order, so the same scenario and commands give a bit-identical trajectory.
"""

from __future__ import annotations

import math

import numpy as np
import pymunk
import pymunk.batch as pmbatch
from pymunk._chipmunk import lib as _cp

from services.sim.elementwise import unit_ratio
from services.sim.kinematics import RobotinoKinematics
from shared.episode import DEFAULT_DT
from shared.outcomes import Outcome
from shared.planning import ROBOT_RADIUS, WorldView
from shared.scenarios import GOAL_TOLERANCE, REPLAY, Scenario, initial_pedestrian_states

ROBOT_MASS = 20.0
DEFAULT_SUBSTEPS = 2

_ROBOT, _WALL, _OBSTACLE, _PEDESTRIAN = 1, 2, 3, 4
_BATCH_FIELDS = pmbatch.BodyFields.POSITION | pmbatch.BodyFields.VELOCITY
_PRESENT = pymunk.ShapeFilter()
_ABSENT = pymunk.ShapeFilter(categories=0, mask=0)
"""Shape filters of a pedestrian in the scene and of one not in it (radius 0: touches nothing)."""
REACH_MARGIN = 0.05
"""m: slack on the distance a tick's motion can cover, for the nearby-disc bound."""


def _wrap(angle: float) -> float:
    """An angle in [-pi, pi]."""
    return math.atan2(math.sin(angle), math.cos(angle))


def closest_sq(dx0, dy0, dx1, dy1):
    """Squared minimum over s in [0, 1] of |d0 + s (d1 - d0)|: the closest approach in a substep.

    ``d0``/``d1``: the offset between two points (or a point and a disc centre) at the start and
    the end of a substep, both moving in a straight line. Floats, or arrays element-wise (the batch
    rollout's episodes).
    """
    ex, ey = dx1 - dx0, dy1 - dy0
    s = unit_ratio(-(dx0 * ex + dy0 * ey), ex * ex + ey * ey)
    dx0, dy0 = dx0 + s * ex, dy0 + s * ey
    return dx0 * dx0 + dy0 * dy0


class Simulator:
    """A scenario's world, stepped one tick of ``dt`` seconds at a time."""

    def __init__(self, scenario: Scenario, dt: float = DEFAULT_DT, substeps: int = DEFAULT_SUBSTEPS,
                 kinematics: RobotinoKinematics | None = None):
        if not (math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"dt must be a positive number of seconds, got {dt!r}")
        if int(substeps) != substeps or substeps < 1:
            raise ValueError(f"substeps must be a positive integer, got {substeps!r}")
        self.scenario = scenario
        self.dt = float(dt)
        self.substeps = int(substeps)
        self.kinematics = kinematics or RobotinoKinematics()
        self.time = 0.0
        self.tick = 0
        self.done = False
        self.outcome: Outcome | None = None
        self.collided_with: str | None = None
        self.rejected_commands = 0

        room = scenario.room
        self._room = (float(room.x_min), float(room.x_max), float(room.y_min), float(room.y_max))
        self._goal = (float(scenario.robot.goal[0]), float(scenario.robot.goal[1]))
        self._goal_sq = GOAL_TOLERANCE * GOAL_TOLERANCE
        self._goal_array = np.array(self._goal)
        self._room_array = np.array(self._room)
        self._time_limit = float(scenario.time_limit)
        self._wheels: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._base_twist: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._speed_bound = self.kinematics.max_body_speed()
        self._pymunk_contact: str | None = None

        self._obstacles = np.array([(o.center[0], o.center[1], o.radius, o.velocity[0], o.velocity[1])
                                    for o in scenario.obstacles], dtype=float).reshape(-1, 5)
        self._moving = [i for i, o in enumerate(scenario.obstacles) if o.moving]
        self._pedestrians = initial_pedestrian_states(scenario)
        self._ped_target: np.ndarray | None = None
        self._replayed = scenario.pedestrian_model == REPLAY
        self._build_space(scenario)
        self._static_obstacles = [(i, x, y, r) for i, (x, y, r, _, _) in enumerate(self._obstacles.tolist())
                                  if i not in self._moving]
        self._moving_state = [[i, self._obstacle_bodies[i], *self._obstacles[i].tolist()] for i in self._moving]
        self._moving_by_index = {entry[0]: entry for entry in self._moving_state}

    # ------------------------------------------------------------------------------------------
    # Construction

    def _build_space(self, scenario: Scenario) -> None:
        """Bodies in a fixed order: robot, walls, obstacles, pedestrians (determinism)."""
        space = pymunk.Space()
        space.gravity = (0.0, 0.0)
        space.collision_slop = 0.001
        self._space = space
        self._labels: dict[pymunk.Shape, str] = {}

        robot = pymunk.Body(ROBOT_MASS, pymunk.moment_for_circle(ROBOT_MASS, 0.0, ROBOT_RADIUS))
        robot.position = (float(scenario.robot.start[0]), float(scenario.robot.start[1]))
        robot.angle = float(scenario.robot.start_theta)
        robot_shape = pymunk.Circle(robot, ROBOT_RADIUS)
        robot_shape.collision_type = _ROBOT
        robot_shape.friction = 0.5
        space.add(robot, robot_shape)
        self._robot = robot
        self._robot_cp = robot._body
        self._x, self._y = robot.position
        self._theta = robot.angle

        x0, x1, y0, y1 = self._room
        static = space.static_body
        for a, b in (((x0, y0), (x1, y0)), ((x1, y0), (x1, y1)), ((x1, y1), (x0, y1)), ((x0, y1), (x0, y0))):
            wall = pymunk.Segment(static, a, b, 0.0)
            wall.collision_type = _WALL
            space.add(wall)
            self._labels[wall] = "wall"

        self._obstacle_bodies: dict[int, pymunk.Body] = {}
        for i, (x, y, r, vx, vy) in enumerate(self._obstacles.tolist()):
            if i in self._moving:
                body = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
                body.position = (x, y)
                body.velocity = (vx, vy)
                shape = pymunk.Circle(body, r)
                space.add(body, shape)
                self._obstacle_bodies[i] = body
            else:
                shape = pymunk.Circle(static, r, offset=(x, y))
                space.add(shape)
            shape.collision_type = _OBSTACLE
            self._labels[shape] = f"obstacle:{i}"

        self._ped_shapes: list[pymunk.Circle] = []
        for j, (x, y, r, _, _) in enumerate(self._pedestrians.tolist()):
            body = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
            body.position = (x, y)
            shape = pymunk.Circle(body, r)
            shape.collision_type = _PEDESTRIAN
            if r <= 0.0:
                shape.filter = _ABSENT
            space.add(body, shape)
            self._ped_shapes.append(shape)
            self._labels[shape] = f"pedestrian:{j}"

        for other in (_WALL, _OBSTACLE, _PEDESTRIAN):
            space.on_collision(_ROBOT, other, begin=self._on_contact)
        self._init_batch()

    def _init_batch(self) -> None:
        """One buffer row (x, y, vx, vy) per body, in pymunk's iteration order, checked here."""
        probe = pmbatch.Buffer()
        pmbatch.get_space_bodies(self._space, _BATCH_FIELDS, probe)
        rows = np.frombuffer(probe.float_buf(), dtype=np.float64).reshape(-1, 4).copy()
        n_moving, n_peds = len(self._moving), len(self._pedestrians)
        expected = np.zeros((1 + n_moving + n_peds, 2))
        expected[0] = (self._x, self._y)
        expected[1:1 + n_moving] = self._obstacles[self._moving, :2]
        expected[1 + n_moving:] = self._pedestrians[:, :2]
        if len(rows) < len(expected) or not np.array_equal(rows[:len(expected), :2], expected):
            raise RuntimeError("pymunk body iteration order is not the creation order")
        self._batch_rows = rows
        self._ped_rows = slice(1 + n_moving, 1 + n_moving + n_peds)
        self._batch = pmbatch.Buffer()
        self._batch.set_float_buf(self._batch_rows.reshape(-1))

    def _on_contact(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data) -> None:
        a, b = arbiter.shapes
        label = self._labels.get(b) or self._labels.get(a)
        if self._pymunk_contact is None and label is not None:
            self._pymunk_contact = label

    # ------------------------------------------------------------------------------------------
    # State

    def robot_state(self) -> np.ndarray:
        """(6,) x, y, theta in [-pi, pi], vx, vy (world frame, m/s), omega (rad/s)."""
        bx, by, omega = self._base_twist
        c, s = math.cos(self._theta), math.sin(self._theta)
        return np.array([self._x, self._y, _wrap(self._theta), c * bx - s * by, s * bx + c * by, omega])

    def wheel_speeds(self) -> np.ndarray:
        """(3,) current wheel angular speeds, rad/s."""
        return np.array(self._wheels)

    def obstacles(self) -> np.ndarray:
        """(N, 5) x, y, radius, vx, vy."""
        return self._obstacles.copy()

    def pedestrians(self) -> np.ndarray:
        """(M, 5) x, y, radius, vx, vy."""
        return self._pedestrians.copy()

    def room(self) -> np.ndarray:
        """(4,) x_min, x_max, y_min, y_max."""
        return np.array(self._room)

    def view(self, path: np.ndarray | None = None, path_sigma: np.ndarray | None = None) -> WorldView:
        """The planners' view of the current state: the pedestrians in the scene (radius > 0), in
        order; :meth:`pedestrians` has every row."""
        pedestrians = self._pedestrians
        pedestrians = pedestrians.copy() if pedestrians[:, 2].all() else pedestrians[pedestrians[:, 2] > 0.0]
        return WorldView(time=self.time, robot=self.robot_state(), goal=self._goal_array.copy(),
                         obstacles=self._obstacles.copy(), pedestrians=pedestrians,
                         room=self._room_array.copy(), path=path, path_sigma=path_sigma)

    # ------------------------------------------------------------------------------------------
    # Inputs

    def _checked_pedestrians(self, states) -> np.ndarray:
        states = np.array(states, dtype=float)
        if states.size == 0 and len(self._pedestrians) == 0:
            return np.zeros((0, 5))
        if states.shape != self._pedestrians.shape:
            raise ValueError(f"expected {len(self._pedestrians)} pedestrian states of 5 values, "
                             f"got shape {states.shape}")
        if not np.isfinite(states).all():
            raise ValueError("pedestrian states must be finite")
        lowest = states[:, 2].min()
        if lowest < 0.0 or (lowest == 0.0 and not self._replayed):
            raise ValueError("pedestrian radii must be positive (0, not in the scene, only for replayed people)")
        return states

    def set_pedestrians(self, states) -> None:
        """Pedestrian states (M, 5: x, y, radius, vx, vy) for the end of the next tick."""
        self._ped_target = self._checked_pedestrians(states)

    def place_pedestrians(self, states) -> None:
        """Put the pedestrians at ``states`` now (no motion): for initial states from a crowd model."""
        states = self._checked_pedestrians(states)
        self._update_ped_radii(states)
        self._pedestrians = states
        self._ped_target = None
        for shape, (x, y) in zip(self._ped_shapes, states[:, :2].tolist()):
            shape.body.position = (x, y)
            shape.body.velocity = (0.0, 0.0)

    def _update_ped_radii(self, states: np.ndarray) -> None:
        if len(states) and (states[:, 2] != self._pedestrians[:, 2]).any():
            for shape, radius in zip(self._ped_shapes, states[:, 2].tolist()):
                if radius <= 0.0:
                    shape.filter = _ABSENT
                    continue
                if shape.filter != _PRESENT:
                    shape.filter = _PRESENT
                if shape.radius != radius:
                    shape.unsafe_set_radius(radius)

    # ------------------------------------------------------------------------------------------
    # Stepping

    def brake(self) -> None:
        """Emergency stop: zero the wheel speeds at once, bypassing the acceleration ramp (watchdog)."""
        self._wheels = (0.0, 0.0, 0.0)
        self._base_twist = (0.0, 0.0, 0.0)

    def _target_wheels(self, command) -> tuple[float, float, float]:
        """Speed-limited wheel targets for a command; zero for None, non-finite or malformed ones."""
        if command is None:
            return (0.0, 0.0, 0.0)
        try:
            vx, vy, omega = command
            wheels = self.kinematics.wheels_of(float(vx), float(vy), float(omega))
        except (TypeError, ValueError):
            wheels = (math.nan, 0.0, 0.0)
        if not math.isfinite(wheels[0] + wheels[1] + wheels[2]):
            self.rejected_commands += 1
            return (0.0, 0.0, 0.0)
        return self.kinematics.limit_of(wheels, None, None)

    def step(self, command: tuple[float, float, float] | None) -> None:
        """Advance one tick under a base-frame (vx, vy, omega) command; None means stop."""
        if self.done:
            return
        target = self._target_wheels(command)
        dt, n = self.dt, self.substeps
        h = dt / n

        peds = self._pedestrians
        ped_next = self._ped_target
        self._ped_target = None
        if ped_next is None:
            ped_next = peds.copy()
            ped_next[:, :2] += peds[:, 3:5] * dt
        else:
            self._update_ped_radii(ped_next)
        ped_disp = ped_next[:, :2] - peds[:, :2]

        rows = self._batch_rows
        rows[0] = (self._x, self._y, 0.0, 0.0)
        for k, entry in enumerate(self._moving_state, start=1):
            rows[k] = (entry[2], entry[3], entry[5], entry[6])
        if len(peds):
            rows[self._ped_rows, :2] = peds[:, :2]
            np.divide(ped_disp, dt, out=rows[self._ped_rows, 2:])
        pmbatch.set_space_bodies(self._space, _BATCH_FIELDS, self._batch)

        near_static, near_moving, near_peds = self._nearby(peds, ped_disp)
        outcome = None
        done_substeps = n
        for sub in range(n):
            px, py = self._integrate(target, h)
            old_moving = self._move_obstacles(h)
            hit = self._collision(px, py, sub, n, near_static, near_moving, old_moving, near_peds)
            if hit is not None:
                outcome, self.collided_with = Outcome.COLLISION, hit
            else:
                gx, gy = self._goal
                if closest_sq(px - gx, py - gy, self._x - gx, self._y - gy) <= self._goal_sq:
                    outcome = Outcome.SUCCESS
            if outcome is not None:
                done_substeps = sub + 1
                break

        for i, _, ox, oy, r, vx, vy in self._moving_state:
            self._obstacles[i] = (ox, oy, r, vx, vy)
        if done_substeps == n:
            self._pedestrians = ped_next
        else:
            partial = ped_next.copy()
            partial[:, :2] = peds[:, :2] + ped_disp * (done_substeps / n)
            self._pedestrians = partial

        start_time = self.time
        self.tick += 1
        self.time = self.tick * dt if outcome is None else start_time + done_substeps * h
        if outcome is not None and self.time > self._time_limit + 1e-9:
            outcome, self.collided_with = None, None  # it came after the time limit
        if outcome is None and self.time >= self._time_limit - 1e-9:
            outcome = Outcome.TIMEOUT
        if outcome is not None:
            self.outcome, self.done = outcome, True

    def _integrate(self, target: tuple[float, float, float], h: float) -> tuple[float, float]:
        """One physics substep with the robot driven by its wheels; returns its previous position.

        The robot body is driven through pymunk's cffi functions directly: the same calls as its
        property setters and getters, at a third of the cost, in the simulator's hottest loop.
        """
        kin, body = self.kinematics, self._robot_cp
        wheels = self._wheels
        if wheels != target:
            wheels = kin.limit_of(target, wheels, h)
            self._wheels = wheels
            self._base_twist = kin.twist_of(*wheels)
        bx, by, omega = self._base_twist
        c, s = math.cos(self._theta), math.sin(self._theta)
        _cp.cpBodySetVelocity(body, (c * bx - s * by, s * bx + c * by))
        _cp.cpBodySetAngularVelocity(body, omega)
        self._pymunk_contact = None
        self._space.step(h)
        px, py = self._x, self._y
        position = _cp.cpBodyGetPosition(body)
        self._x, self._y = position.x, position.y
        self._theta = _cp.cpBodyGetAngle(body)
        return px, py

    def _move_obstacles(self, h: float) -> dict[int, tuple[float, float]]:
        """Advance the moving obstacles by one substep, reflecting off walls; returns old positions."""
        x0, x1, y0, y1 = self._room
        old: dict[int, tuple[float, float]] = {}
        for entry in self._moving_state:
            i, body, ox, oy, r, vx, vy = entry
            old[i] = (ox, oy)
            ox, oy = ox + vx * h, oy + vy * h
            bounced = False
            if (ox - r <= x0 and vx < 0.0) or (ox + r >= x1 and vx > 0.0):
                vx, bounced = -vx, True
            if (oy - r <= y0 and vy < 0.0) or (oy + r >= y1 and vy > 0.0):
                vy, bounced = -vy, True
            entry[2:] = (ox, oy, r, vx, vy)
            if bounced:
                body.position = (ox, oy)
                body.velocity = (vx, vy)
        return old

    def _nearby(self, peds: np.ndarray, ped_disp: np.ndarray):
        """Discs that could touch the robot this tick, by a conservative bound on both motions."""
        x, y, dt = self._x, self._y, self.dt
        reach = self._speed_bound * dt + REACH_MARGIN + ROBOT_RADIUS
        hypot = math.hypot
        near_static = [(i, ox, oy, r) for i, ox, oy, r in self._static_obstacles
                       if hypot(ox - x, oy - y) - r <= reach]
        near_moving = [entry[0] for entry in self._moving_state
                       if hypot(entry[2] - x, entry[3] - y) - entry[4] <= reach + hypot(entry[5], entry[6]) * dt]
        near_peds = []
        if len(peds):
            for j, ((qx, qy, r, _, _), (dx, dy)) in enumerate(zip(peds.tolist(), ped_disp.tolist())):
                if r > 0.0 and hypot(qx - x, qy - y) - r <= reach + hypot(dx, dy):
                    near_peds.append((j, qx, qy, r, dx, dy))
        return near_static, near_moving, near_peds

    def _collision(self, px, py, sub, n, near_static, near_moving, old_moving, near_peds) -> str | None:
        """What the robot disc touched during the last substep (exact for linear motion), or None."""
        x, y, radius = self._x, self._y, ROBOT_RADIUS
        for i, ox, oy, r in near_static:
            limit = radius + r
            if closest_sq(px - ox, py - oy, x - ox, y - oy) <= limit * limit:
                return f"obstacle:{i}"
        for i in near_moving:
            (ox0, oy0), entry = old_moving[i], self._moving_by_index[i]
            limit = radius + entry[4]
            if closest_sq(px - ox0, py - oy0, x - entry[2], y - entry[3]) <= limit * limit:
                return f"obstacle:{i}"
        f0, f1 = sub / n, (sub + 1) / n
        for j, qx, qy, r, dx, dy in near_peds:
            limit = radius + r
            if closest_sq(px - (qx + f0 * dx), py - (qy + f0 * dy),
                           x - (qx + f1 * dx), y - (qy + f1 * dy)) <= limit * limit:
                return f"pedestrian:{j}"
        x0, x1, y0, y1 = self._room
        if x - radius <= x0 or x + radius >= x1 or y - radius <= y0 or y + radius >= y1:
            return "wall"
        return self._pymunk_contact
