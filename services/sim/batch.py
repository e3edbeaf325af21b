"""Batch rollout: many scenarios' worlds stepped together in numpy, by the simulator's rules.

``socnav collect --engine batch`` uses it to drive the SFM expert
(``services.local_planner.expert.batch.BatchSFMExpert``) in B episodes at once instead of one
pymunk world per episode. The contact test (:func:`services.sim.core.closest_sq`) and the wheel
limits (:func:`services.sim.kinematics.limit_speed`, :func:`~services.sim.kinematics.limit_change`)
are the simulator's own functions, applied to arrays. Per tick of ``dt`` (``substeps`` physics
steps), for every episode still running, exactly as :class:`services.sim.core.Simulator` and
:func:`services.stack.inprocess.run_episode` do:

- the expert's world-frame twist at state_k is turned into a base-frame command at the robot's
  heading; its wheel targets are speed-limited, and each substep moves the wheels towards them
  under the wheel acceleration limit and sets the body velocity from them;
- the robot moves by that velocity (pymunk integrates a driven body with no contact as
  ``p + v h``; omega is 0 up to rounding, integrated as pymunk does, so theta stays put);
- moving obstacles move at constant velocity, the component into a wall reflected when the
  disc touches it;
- after each substep: collision if the robot disc touched an obstacle (closest approach over the
  substep) or a wall, else success if the centre came within the goal tolerance; timeout at the
  time limit; an outcome after the time limit does not count. An episode with an outcome stops
  at the end of that substep and is dropped from the batch (its record is final).

No pedestrians (a scenario with any is refused). Pymunk's own contact callbacks, a second
collision detector in the simulator, have no counterpart here: they fire only on overlap, which
the exact test has already reported.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Protocol, Sequence

import numpy as np

from services.sim.core import DEFAULT_DT, DEFAULT_SUBSTEPS, REACH_MARGIN, closest_sq
from services.sim.kinematics import RobotinoKinematics, limit_change, limit_speed
from shared.episode import tick_limit
from shared.outcomes import Outcome
from shared.planning import ROBOT_RADIUS
from shared.scenarios import GOAL_TOLERANCE, Scenario


class BatchPlanner(Protocol):
    """A planner of B episodes at once, episodes along the last axis (the batch SFM expert is one)."""

    def reset(self, seeds: Sequence[int], slots: int, horizon: int = 1024) -> None: ...

    def keep(self, rows: np.ndarray) -> None: ...

    def step_columns(self, x, y, vx, vy, gx, gy, obstacles, mask, room) -> tuple[np.ndarray, np.ndarray]: ...


_NONE, _SUCCESS, _COLLISION, _TIMEOUT = 0, 1, 2, 3
_OUTCOMES = {_SUCCESS: Outcome.SUCCESS, _COLLISION: Outcome.COLLISION, _TIMEOUT: Outcome.TIMEOUT}


@dataclass
class RolloutEpisode:
    """One episode's record, T samples (state_0 ... state_end), float64, as the runner records it.

    times (T,); robot (T, 6) x, y, theta, vx, vy, omega; commands (T, 3) the expert's world-frame
    twist at each state (last row NaN: none follows the final state); obstacles (T, N, 5);
    pedestrians (T, 0, 5). These are the arrays ``shared.dataset.from_episode`` takes.
    """

    scenario: str
    outcome: Outcome
    collided_with: str | None
    times: np.ndarray
    robot: np.ndarray
    commands: np.ndarray
    obstacles: np.ndarray
    pedestrians: np.ndarray


class _Worlds:
    """The simulator state of B episodes, episodes along the last axis; rows drop out as they end."""

    _ARRAYS = ("index", "x", "y", "theta", "wheels", "twist", "obstacles", "mask", "moving", "goal",
               "room", "time", "time_limit", "limit", "outcome", "hit")

    def __init__(self, suite: list[Scenario], kinematics: RobotinoKinematics, dt: float, substeps: int):
        count = len(suite)
        slots = max(len(s.obstacles) for s in suite)
        self.kinematics, self.dt, self.substeps, self.slots = kinematics, dt, substeps, slots
        self.speed_bound = kinematics.max_body_speed()
        self.index = np.arange(count)
        self.x = np.array([float(s.robot.start[0]) for s in suite])
        self.y = np.array([float(s.robot.start[1]) for s in suite])
        self.theta = np.array([float(s.robot.start_theta) for s in suite])
        self.wheels = np.zeros((3, count))
        self.twist = np.zeros((3, count))
        self.obstacles = np.zeros((5, slots, count))
        self.mask = np.zeros((slots, count), dtype=bool)
        self.moving = np.zeros((slots, count), dtype=bool)
        for b, scenario in enumerate(suite):
            for k, o in enumerate(scenario.obstacles):
                self.obstacles[:, k, b] = (o.center[0], o.center[1], o.radius, o.velocity[0], o.velocity[1])
                self.mask[k, b], self.moving[k, b] = True, o.moving
        self.goal = np.array([s.robot.goal for s in suite], dtype=float).reshape(count, 2).T.copy()
        self.room = np.array([(s.room.x_min, s.room.x_max, s.room.y_min, s.room.y_max) for s in suite],
                             dtype=float).reshape(count, 4).T.copy()
        self.time = np.zeros(count)
        self.time_limit = np.array([float(s.time_limit) for s in suite])
        self.limit = np.array([tick_limit(s, dt) for s in suite])
        self.outcome = np.full(count, _NONE)
        self.hit = np.full(count, -1)

    def __len__(self) -> int:
        return len(self.index)

    def keep(self, rows: np.ndarray) -> None:
        """Go on with only these episodes (indices into the current ones)."""
        for name in self._ARRAYS:
            setattr(self, name, getattr(self, name)[..., rows])

    def robot_state(self) -> np.ndarray:
        """(6, B) as ``Simulator.robot_state``: theta wrapped, world velocity from the base twist."""
        theta = np.arctan2(np.sin(self.theta), np.cos(self.theta))
        c, s = np.cos(theta), np.sin(theta)
        bx, by, omega = self.twist
        return np.stack([self.x, self.y, theta, c * bx - s * by, s * bx + c * by, omega])

    def _accelerated(self, target: np.ndarray, h: float) -> np.ndarray:
        """The wheels moved towards ``target`` over ``h`` s under the acceleration limit, (3, B)."""
        return np.array(limit_change(target, self.wheels, self.kinematics.max_wheel_acceleration * h))

    def step(self, tick: int, vx: np.ndarray, vy: np.ndarray) -> None:
        """Advance every episode one tick (to ``tick``) under base-frame commands (vx, vy, omega 0).

        Contacts and arrival are tested only for the episodes a tick's motion could bring there (a
        conservative bound, as the simulator's ``_nearby``), which gives the same outcomes.
        """
        kin, dt, n = self.kinematics, self.dt, self.substeps
        h = dt / n
        target = np.array(kin.wheels_of(vx, vy, 0.0))
        target = np.where(np.isfinite(target[0] + target[1] + target[2]), target, 0.0)
        target = np.array(limit_speed(target, kin.max_wheel_speed))
        outcome = np.full(len(self), _NONE)
        hit = np.full(len(self), -1)
        done_substeps = np.full(len(self), n)
        ox, oy, radius, ovx, ovy = self.obstacles
        x0, x1, y0, y1 = self.room
        gx, gy = self.goal
        travel = self.speed_bound * dt + REACH_MARGIN
        near_goal = np.nonzero(np.hypot(self.x - gx, self.y - gy) <= travel + GOAL_TOLERANCE)[0]
        gap = np.hypot(ox - self.x, oy - self.y) - radius - ROBOT_RADIUS
        near = self.mask & (gap <= travel + np.hypot(ovx, ovy) * dt)
        near_obstacle = np.nonzero(near.any(axis=0))[0]
        near = near[:, near_obstacle]
        reach = ROBOT_RADIUS + radius[:, near_obstacle]
        reach = reach * reach
        moving = self.moving.any()
        for sub in range(n):
            going = outcome == _NONE
            frozen = not going.all()
            wheels = self._accelerated(target, h)
            twist = np.array(kin.twist_of(*wheels))
            c, s = np.cos(self.theta), np.sin(self.theta)
            bx, by, omega = twist
            px, py = self.x, self.y
            x, y, theta = px + (c * bx - s * by) * h, py + (s * bx + c * by) * h, self.theta + omega * h
            if frozen:
                x, y, theta = np.where(going, x, px), np.where(going, y, py), np.where(going, theta, self.theta)
                wheels, twist = np.where(going, wheels, self.wheels), np.where(going, twist, self.twist)
            self.x, self.y, self.theta, self.wheels, self.twist = x, y, theta, wheels, twist

            nx, ny = ox, oy
            if moving:
                moves = self.moving & going
                nx, ny = np.where(moves, ox + ovx * h, ox), np.where(moves, oy + ovy * h, oy)
                ovx = np.where(moves & (((nx - radius <= x0) & (ovx < 0.0)) | ((nx + radius >= x1) & (ovx > 0.0))),
                               -ovx, ovx)
                ovy = np.where(moves & (((ny - radius <= y0) & (ovy < 0.0)) | ((ny + radius >= y1) & (ovy > 0.0))),
                               -ovy, ovy)
            collided = going & ((x - ROBOT_RADIUS <= x0) | (x + ROBOT_RADIUS >= x1)
                                | (y - ROBOT_RADIUS <= y0) | (y + ROBOT_RADIUS >= y1))
            touched = np.zeros(len(self), dtype=bool)
            if len(near_obstacle):
                i = near_obstacle
                touch = near & (closest_sq(px[i] - ox[:, i], py[i] - oy[:, i], x[i] - nx[:, i], y[i] - ny[:, i])
                                <= reach)
                touched[i] = touch.any(axis=0) & going[i]
                if touched.any():
                    hit[i] = np.where(touched[i], _first_hit(touch, self.moving[:, i]), hit[i])
            collided |= touched
            hit = np.where(collided & ~touched, self.slots, hit)
            arrived = np.zeros(len(self), dtype=bool)
            if len(near_goal):
                j = near_goal
                arrived[j] = going[j] & ~collided[j] & (
                    closest_sq(px[j] - gx[j], py[j] - gy[j], x[j] - gx[j], y[j] - gy[j])
                    <= GOAL_TOLERANCE * GOAL_TOLERANCE)
            outcome = np.where(collided, _COLLISION, np.where(arrived, _SUCCESS, outcome))
            done_substeps = np.where(collided | arrived, sub + 1, done_substeps)
            ox, oy = nx, ny
        self.obstacles = np.stack([ox, oy, radius, ovx, ovy])

        ended = outcome != _NONE
        self.time = np.where(ended, self.time + done_substeps * h, tick * dt)
        late = ended & (self.time > self.time_limit + 1e-9)
        outcome = np.where(late, _NONE, outcome)
        self.hit = np.where(late, -1, hit)
        self.outcome = np.where((outcome == _NONE) & (self.time >= self.time_limit - 1e-9), _TIMEOUT, outcome)


def _first_hit(touch: np.ndarray, moving: np.ndarray) -> np.ndarray:
    """(B,) the obstacle the simulator names for a contact: the first static one touched, else the first moving one."""
    static = touch & ~moving
    return np.where(static.any(axis=0), np.argmax(static, axis=0), np.argmax(touch, axis=0))


def rollout(suite: list[Scenario], expert: BatchPlanner, dt: float = DEFAULT_DT,
            substeps: int = DEFAULT_SUBSTEPS, kinematics: RobotinoKinematics | None = None,
            chunk: int = 1024, progress: Callable[[int], object] | None = None) -> list[RolloutEpisode]:
    """Every scenario's episode driven by ``expert`` (seeded per scenario), in suite order.

    Runs ``chunk`` episodes at a time; ``progress(n)`` is called as n more episodes end (e.g. a
    tqdm bar's ``update``). Raises ValueError for a scenario with pedestrians, or an expert whose
    fixed control period (``config.dt_control``: the batch expert has no view times to measure it
    from) is not ``dt``.
    """
    crowded = [s.name for s in suite if s.pedestrians]
    if crowded:
        raise ValueError(f"the batch rollout has no pedestrians; scenario {crowded[0]!r} has some")
    period = getattr(getattr(expert, "config", None), "dt_control", dt)
    if abs(period - dt) > 1e-12:
        raise ValueError(f"dt: the batch expert integrates over its dt_control {period} s, not this rollout's "
                         f"{dt} s; build it with dt_control={dt}")
    kinematics = kinematics or RobotinoKinematics()
    episodes: list[RolloutEpisode] = []
    for first in range(0, len(suite), chunk):
        episodes += _rollout_chunk(suite[first:first + chunk], expert, dt, substeps, kinematics, progress)
    return episodes


def _rollout_chunk(suite, expert, dt, substeps, kinematics, progress) -> list[RolloutEpisode]:
    worlds = _Worlds(suite, kinematics, dt, substeps)
    expert.reset([s.seed for s in suite], worlds.slots, int(worlds.limit.max()) + 1)
    records: dict[str, list[np.ndarray]] = {name: [] for name in ("index", "times", "robot", "obstacles", "commands")}
    final: dict[int, tuple[int, int]] = {}
    tick = 0
    while len(worlds):
        state = worlds.robot_state()
        commands = np.full((3, len(worlds)), np.nan)
        for name, value in (("index", worlds.index), ("times", worlds.time), ("robot", state),
                            ("obstacles", worlds.obstacles), ("commands", commands)):
            records[name].append(value)
        ending = (worlds.outcome != _NONE) | (tick >= worlds.limit)
        going = ~ending
        if ending.any():
            for b, outcome, hit in zip(worlds.index[ending].tolist(), worlds.outcome[ending].tolist(),
                                       worlds.hit[ending].tolist()):
                final[b] = (outcome if outcome != _NONE else _TIMEOUT, hit)
            if progress is not None:
                progress(int(ending.sum()))
            rows = np.nonzero(going)[0]
            worlds.keep(rows)
            expert.keep(rows)
            state = state[:, rows]
            if not len(worlds):
                break
        x, y, theta, vx, vy, _ = state
        cx, cy = expert.step_columns(x, y, vx, vy, worlds.goal[0], worlds.goal[1], worlds.obstacles[:3],
                                     worlds.mask, worlds.room)
        commands[0, going], commands[1, going], commands[2, going] = cx, cy, 0.0
        c, s = np.cos(theta), np.sin(theta)
        tick += 1
        worlds.step(tick, c * cx + s * cy, -s * cx + c * cy)
    return _episodes(suite, records, final, worlds.slots)


def _episodes(suite, records, final, slots) -> list[RolloutEpisode]:
    """Per-episode (T, ...) arrays from the per-tick records (an episode's rows in tick order)."""
    index = np.concatenate(records["index"])
    order = np.argsort(index, kind="stable")
    bounds = np.concatenate([[0], np.cumsum(np.bincount(index, minlength=len(suite)))])
    times = np.concatenate(records["times"])[order]
    robot = np.concatenate(records["robot"], axis=1)[:, order].T
    commands = np.concatenate(records["commands"], axis=1)[:, order].T
    obstacles = np.concatenate(records["obstacles"], axis=2)[:, :, order].transpose(2, 1, 0)
    episodes = []
    for b, scenario in enumerate(suite):
        a, z = bounds[b], bounds[b + 1]
        outcome, hit = final[b]
        label = None if hit < 0 else ("wall" if hit == slots else f"obstacle:{hit}")
        episodes.append(RolloutEpisode(
            scenario=scenario.name, outcome=_OUTCOMES[outcome], collided_with=label,
            times=times[a:z], robot=robot[a:z], commands=commands[a:z],
            obstacles=obstacles[a:z, :len(scenario.obstacles)], pedestrians=np.zeros((z - a, 0, 5))))
    return episodes
