"""The in-process episode runner: simulator, crowd and a local planner in one loop, no Zenoh.

Tick order (a distributed lockstep run reproduces it exactly). At tick k the simulator holds
state_k (robot_k, obstacles_k, peds_k, time t_k = k dt):

1. ``view_k = sim.view()``
2. ``twist_k = planner.step(view_k)``: a world-frame twist, turned into the base-frame
   ``command_k`` with ``world_to_base`` at robot_k's heading;
3. ``peds_{k+1} = crowd.step(dt, robot_k, obstacles_k)``;
4. ``sim.set_pedestrians(peds_{k+1})`` then ``sim.step(command_k)``, which moves the pedestrians
   to peds_{k+1} over the tick and gives state_{k+1}.

The loop ends when the simulator reports an outcome. At the start the simulator's pedestrians
are placed at the crowd's initial states. A planner that says who drove each tick (a
``last_source`` attribute, like the fallback planner) has its ticks per source counted in
``info["drivers"]``, as ``socnav demo`` counts them from the recorded commands, and its source per
tick recorded (``EpisodeResult.sources``; the guard's ``expert`` is the fallback source). Each
new global path is recorded from the tick it is first used at. Recording reads the planners and
changes nothing they compute.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable

import numpy as np

from services.pedestrians.crowd import Crowd, make_crowd
from services.sim.core import Simulator
from shared.episode import DEFAULT_DT, EpisodeRecorder, EpisodeResult, tick_limit
from shared.outcomes import Outcome
from shared.planning import LocalPlanner, Twist, WorldView, world_to_base
from shared.scenarios import Scenario

CrowdFactory = Callable[[Scenario], Crowd]
"""Builds a scenario's crowd (default: :func:`services.pedestrians.make_crowd`)."""


def default_crowd(scenario: Scenario) -> Crowd:
    """The scenario's crowd, SFM or ORCA by its ``pedestrian_model`` (services.pedestrians.make_crowd,
    as the pedestrians node builds it)."""
    return make_crowd(scenario)


def roll_crowd(scenario: Scenario, dt: float, ticks: int, crowd_factory: CrowdFactory | None = None):
    """(ticks + 1, M, 5): the scenario's crowd stepped ``ticks`` times at ``dt`` without the robot,
    beside the obstacles of a simulator whose robot stands still (rows x, y, radius, vx, vy). For
    people who do not see the robot it is what they do in any episode of the scenario at ``dt``."""
    crowd = (crowd_factory or default_crowd)(scenario)
    sim = Simulator(scenario, dt=dt)
    states = [crowd.states()]
    sim.place_pedestrians(states[0])
    for _ in range(ticks):
        states.append(crowd.step(dt, None, sim.view().obstacles))
        sim.set_pedestrians(states[-1])
        sim.step(None)
    return np.stack(states)


class Episode:
    """One episode stepped from outside, in the tick order above: read :attr:`view` (with the global
    path when there is a ``global_planner``), :meth:`advance` with a world-frame twist, until
    :attr:`done`; then :meth:`result`. :func:`run_episode` is this loop with a planner; the
    Gymnasium environment (:mod:`services.gym`) is it with an agent's actions."""

    def __init__(self, scenario: Scenario, crowd_factory: CrowdFactory | None = None, dt: float = DEFAULT_DT,
                 substeps: int | None = None, global_planner=None):
        self.scenario, self.dt, self.global_planner = scenario, dt, global_planner
        self.sim = sim = Simulator(scenario, dt=dt) if substeps is None else Simulator(scenario, dt=dt,
                                                                                        substeps=substeps)
        self.crowd = None
        if scenario.pedestrians or crowd_factory is not None:
            self.crowd = (crowd_factory or default_crowd)(scenario)
            sim.place_pedestrians(self.crowd.states())
        if global_planner is not None:
            global_planner.reset()
        self.limit = tick_limit(scenario, dt)
        self.recorder = EpisodeRecorder(scenario, self.limit + 1)
        self.tick = 0
        self.view = self._observe()

    @property
    def done(self) -> bool:
        """Whether the simulator reported an outcome or the tick limit is reached."""
        return self.sim.done or self.tick >= self.limit

    def _observe(self) -> WorldView:
        view = self.sim.view()
        self.recorder.add(view, self.sim.pedestrians())
        if self.global_planner is not None and not self.done:
            if self.global_planner.update(view):
                self.recorder.path(self.tick, self.global_planner.points, self.global_planner.sigmas)
            view = self.global_planner.with_path(view)
        return view

    def advance(self, twist: Twist, source: str | None = None) -> WorldView:
        """Send ``twist`` (world frame, turned into the base-frame command at the robot's heading),
        step the crowd and the simulator one tick, and return the next view. ``source``: who drove."""
        if source is not None:
            self.recorder.source(self.tick, source)
        view = self.view
        vx, vy = world_to_base(twist.vx, twist.vy, float(view.robot[2]))
        command = (vx, vy, float(twist.omega))
        self.recorder.command(self.tick, command, (twist.vx, twist.vy, twist.omega))
        if self.crowd is not None:
            self.sim.set_pedestrians(self.crowd.step(self.dt, view.robot, view.obstacles))
        self.sim.step(command)
        self.tick += 1
        self.view = self._observe()
        return self.view

    @property
    def outcome(self) -> Outcome:
        """The simulator's outcome, or a timeout once the tick limit is reached first."""
        return self.sim.outcome if self.sim.outcome is not None else Outcome.TIMEOUT

    def result(self, info: dict | None = None, fallback_source: str | None = None) -> EpisodeResult:
        """The record so far with its metrics."""
        return self.recorder.result(self.outcome, self.sim.collided_with, self.sim.rejected_commands,
                                    info=info or {}, fallback_source=fallback_source)


def run_episode(scenario: Scenario, planner: LocalPlanner, crowd_factory: CrowdFactory | None = None,
                dt: float = DEFAULT_DT, substeps: int | None = None, global_planner=None) -> EpisodeResult:
    """Run one episode to its outcome and return the record with its metrics.

    ``global_planner`` (a services.global_planner.node.Replanner) gives the local planner a path,
    planned from view_k exactly as the lockstep global-planner service does.
    """
    planner.reset()
    if getattr(planner, "privileged", False):  # a teacher told the crowd's future (vo-privileged)
        ticks = tick_limit(scenario, dt) + math.ceil(planner.foresight / dt) + 1
        planner.foresee(roll_crowd(scenario, dt, ticks, crowd_factory) if scenario.pedestrians else None, dt)
    episode = Episode(scenario, crowd_factory, dt, substeps, global_planner)
    drivers: Counter[str] = Counter()
    reports_source = hasattr(planner, "last_source")
    expert = getattr(planner, "expert", None) if reports_source else None
    while not episode.done:
        twist = planner.step(episode.view)
        source = str(planner.last_source) if reports_source else None
        if source is not None:
            drivers[source] += 1
        episode.advance(twist, source)
    return episode.result({"drivers": dict(drivers)} if reports_source else {},
                          None if expert is None else str(expert.name))
