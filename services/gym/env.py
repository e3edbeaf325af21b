"""``socnav/Navigate-v0``: the in-process simulator and crowd (:class:`services.stack.inprocess.Episode`)
stepped by an agent's velocity commands.

- **Scenes**: a scenario family (``family``, with the crowd families' ``humans`` and ``visible``),
  one scene drawn per :meth:`~NavigateEnv.reset` from the environment's seeded generator, or the
  scenarios of a file or list (``scenarios``), drawn the same way; ``reset(options={"scenario": s})``
  runs ``s``. ``reset(seed=S)`` gives the same scenes and states for the same ``S``.
- **Observation** (a ``Dict``, float32, world frame REP-103, SI units): ``robot`` (x, y, theta,
  vx, vy, omega), ``goal`` (x, y), ``room`` (x_min, x_max, y_min, y_max), ``agents`` the nearest
  ``max_agents`` people (x, y, radius, vx, vy; nearest first) with ``agents_mask`` (1 where a row
  is a person), ``obstacles`` the nearest ``max_obstacles`` obstacles with ``obstacles_mask``, and
  with ``global_planner`` set, ``path``: that planner's path, ``path_points`` points, planned as
  the stack's global planner plans it.
- **Action**: a world-frame twist (vx, vy, omega) in m/s and rad/s, the box of the Robotino's
  limits; the simulator's wheel limiter keeps every command within them, as for any planner.
- **Reward** (:class:`Reward`, CrowdNav's terms): the outcome's reward at the end, and on every
  tick a discomfort penalty while the robot's disc is closer than ``discomfort_distance`` to a
  person's, plus an optional progress term towards the goal.
- ``terminated`` on success or collision, ``truncated`` on the time limit; ``info`` holds
  ``time`` and ``tick``, and at the end ``outcome``, ``collided_with`` and ``metrics`` (the episode
  metrics of ``socnav evaluate``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces

from services.global_planner.registry import make_replanner
from services.stack.inprocess import Episode
from shared import scenarios as scenario_lib
from shared.episode import DEFAULT_DT, EpisodeResult
from shared.outcomes import Outcome
from shared.planning import DEFAULT_MAX_OMEGA, DEFAULT_MAX_SPEED, ROBOT_RADIUS, Twist, WorldView
from shared.scenarios import FamilyOptions, Scenario

SCENE_SEEDS = 2**31 - 1
"""Scene seeds are drawn from [0, SCENE_SEEDS)."""


@dataclass(frozen=True)
class Reward:
    """The reward's terms (CrowdNav's, Chen et al. 2019, by default): ``success`` on reaching the
    goal, ``collision`` on touching anything, ``timeout`` at the time limit; each tick the robot's
    disc is within ``discomfort_distance`` m of a person's, ``discomfort * (gap - discomfort_distance) * dt``
    (negative); and ``progress`` per metre the robot came nearer the goal over the tick (0: off)."""

    success: float = 1.0
    collision: float = -0.25
    timeout: float = 0.0
    discomfort_distance: float = 0.2
    discomfort: float = 0.5
    progress: float = 0.0

    def __post_init__(self):
        for name in ("success", "collision", "timeout", "discomfort_distance", "discomfort", "progress"):
            if not np.isfinite(getattr(self, name)):
                raise ValueError(f"reward.{name}: must be finite, got {getattr(self, name)!r}")
        if self.discomfort_distance < 0.0:
            raise ValueError(f"reward.discomfort_distance: must be >= 0, got {self.discomfort_distance!r}")


class NavigateEnv(gymnasium.Env):
    """The Robotino among a scene's obstacles and people, driven by the agent (module docstring)."""

    metadata = {"render_modes": []}

    def __init__(self, family: str = "circle-crossing", humans: int | None = None, visible: bool | None = None,
                 dt: float = DEFAULT_DT, scenarios: str | Path | list[Scenario] | None = None, max_agents: int = 10,
                 max_obstacles: int = 8, global_planner: str | None = None, path_points: int = 32,
                 reward: Reward | dict | None = None, render_mode: str | None = None):
        if not (np.isfinite(dt) and 0.0 < dt <= 1.0):
            raise ValueError(f"dt: the control period must be in (0, 1] s, got {dt!r}")
        for name, value in (("max_agents", max_agents), ("max_obstacles", max_obstacles), ("path_points", path_points)):
            if int(value) != value or value < 1:
                raise ValueError(f"{name}: must be a positive integer, got {value!r}")
        if render_mode is not None:
            raise ValueError(f"render_mode: socnav/Navigate-v0 renders nothing, got {render_mode!r}")
        self.dt, self.max_agents, self.max_obstacles, self.path_points = float(dt), max_agents, max_obstacles, path_points
        self.reward_terms = reward if isinstance(reward, Reward) else Reward(**(reward or {}))
        if scenarios is not None:
            self.scenes = scenario_lib.load(scenarios) if isinstance(scenarios, (str, Path)) else list(scenarios)
            if not self.scenes:
                raise ValueError("scenarios: no scenario given")
            self.family, self.options = None, None
        else:
            self.scenes, self.family = None, family
            self.options = FamilyOptions(humans, visible) if (humans, visible) != (None, None) else None
            scenario_lib.generate(family, 1, 0, self.options)   # a bad family or option is an error now
        self.global_planner = global_planner
        self._replanner = make_replanner(global_planner, points=path_points) if global_planner else None
        box = lambda *shape: spaces.Box(-np.inf, np.inf, shape=shape, dtype=np.float32)  # noqa: E731
        observation = {"robot": box(6), "goal": box(2), "room": box(4),
                       "agents": box(max_agents, 5), "agents_mask": spaces.MultiBinary(max_agents),
                       "obstacles": box(max_obstacles, 5), "obstacles_mask": spaces.MultiBinary(max_obstacles)}
        if global_planner:
            observation["path"] = box(path_points, 2)
        self.observation_space = spaces.Dict(observation)
        limit = np.array([DEFAULT_MAX_SPEED, DEFAULT_MAX_SPEED, DEFAULT_MAX_OMEGA], dtype=np.float32)
        self.action_space = spaces.Box(-limit, limit, dtype=np.float32)
        self.episode: Episode | None = None
        self.scenario: Scenario | None = None
        self.result: EpisodeResult | None = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = options or {}
        if "scenario" in options:
            scenario = options["scenario"]
        elif self.scenes is not None:
            scenario = self.scenes[int(self.np_random.integers(len(self.scenes)))]
        else:
            scene_seed = int(self.np_random.integers(SCENE_SEEDS))
            scenario = scenario_lib.generate(self.family, 1, scene_seed, self.options)[0]
        self.scenario, self.result = scenario, None
        self.episode = Episode(scenario, dt=self.dt, global_planner=self._replanner)
        self._distance = self._to_goal(self.episode.view)
        return self._observation(self.episode.view), self._info()

    @property
    def view(self) -> WorldView:
        """The current tick's view, as a socnav planner reads it (with the path where planned)."""
        if self.episode is None:
            raise RuntimeError("call reset() before reading the view")
        return self.episode.view

    def step(self, action):
        if self.episode is None or self.result is not None:
            raise RuntimeError("call reset() before step() (the episode has ended)" if self.episode else
                               "call reset() before step()")
        vx, vy, omega = (float(value) for value in np.asarray(action, dtype=np.float64).reshape(3))
        view = self.episode.advance(Twist(vx, vy, omega))
        people, distance = _present(view.pedestrians, view.robot)
        reward = self._reward(view, people, distance)
        terminated = truncated = False
        info = self._info()
        if self.episode.done:
            self.result = self.episode.result()
            outcome = self.result.outcome
            terminated, truncated = outcome is not Outcome.TIMEOUT, outcome is Outcome.TIMEOUT
            reward += {Outcome.SUCCESS: self.reward_terms.success, Outcome.COLLISION: self.reward_terms.collision,
                       Outcome.TIMEOUT: self.reward_terms.timeout}[outcome]
            info |= {"outcome": outcome.value, "collided_with": self.result.collided_with,
                     "metrics": self.result.metrics}
        return self._observation(view, people, distance), float(reward), terminated, truncated, info

    def _reward(self, view: WorldView, people: np.ndarray, distance: np.ndarray) -> float:
        """The tick's discomfort and progress terms (the people present and their distances given)."""
        terms, reward = self.reward_terms, 0.0
        if len(people) and terms.discomfort:
            gap = float(np.min(distance - people[:, 2])) - ROBOT_RADIUS
            if gap < terms.discomfort_distance:
                reward += terms.discomfort * (gap - terms.discomfort_distance) * self.dt
        to_goal = self._to_goal(view)
        reward += terms.progress * (self._distance - to_goal)
        self._distance = to_goal
        return reward

    @staticmethod
    def _to_goal(view: WorldView) -> float:
        return math.hypot(float(view.goal[0] - view.robot[0]), float(view.goal[1] - view.robot[1]))

    def _info(self) -> dict[str, Any]:
        return {"time": float(self.episode.view.time), "tick": self.episode.tick}

    def _observation(self, view: WorldView, people: np.ndarray | None = None,
                     distance: np.ndarray | None = None) -> dict[str, np.ndarray]:
        if people is None:
            people, distance = _present(view.pedestrians, view.robot)
        agents, agents_mask = _nearest(people, distance, self.max_agents)
        obstacles, obstacles_mask = _nearest(*_present(view.obstacles, view.robot), self.max_obstacles)
        observation = {"robot": np.asarray(view.robot, dtype=np.float32), "goal": np.asarray(view.goal, dtype=np.float32),
                       "room": np.asarray(view.room, dtype=np.float32), "agents": agents, "agents_mask": agents_mask,
                       "obstacles": obstacles, "obstacles_mask": obstacles_mask}
        if self.global_planner:
            path = np.zeros((self.path_points, 2), dtype=np.float32)
            if view.path is not None and len(view.path):
                points = np.asarray(view.path, dtype=np.float32)[:self.path_points]
                path[:len(points)], path[len(points):] = points, points[-1]
            observation["path"] = path
        return observation


def _present(discs: np.ndarray, robot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The discs with radius > 0 and their centres' distances to the robot."""
    discs = np.asarray(discs, dtype=np.float64).reshape(-1, 5)
    if not len(discs):
        return discs, np.zeros(0)
    discs = discs[discs[:, 2] > 0.0]
    return discs, np.hypot(discs[:, 0] - robot[0], discs[:, 1] - robot[1])


def _nearest(discs: np.ndarray, distance: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``count`` nearest of the present ``discs`` (their ``distance`` given), nearest first,
    zero-padded, and their mask."""
    rows = np.zeros((count, 5), dtype=np.float32)
    mask = np.zeros(count, dtype=np.int8)
    if len(discs):
        order = np.argsort(distance, kind="stable")[:count]
        rows[:len(order)], mask[:len(order)] = discs[order], 1
    return rows, mask
