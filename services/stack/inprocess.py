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

from collections import Counter
from collections.abc import Callable

from services.pedestrians.crowd import Crowd, make_crowd
from services.sim.core import Simulator
from shared.episode import DEFAULT_DT, EpisodeRecorder, EpisodeResult, tick_limit
from shared.outcomes import Outcome
from shared.planning import LocalPlanner, world_to_base
from shared.scenarios import Scenario

CrowdFactory = Callable[[Scenario], Crowd]
"""Builds a scenario's crowd (default: :func:`services.pedestrians.make_crowd`)."""


def default_crowd(scenario: Scenario) -> Crowd:
    """The scenario's crowd, SFM or ORCA by its ``pedestrian_model`` (services.pedestrians.make_crowd,
    as the pedestrians node builds it)."""
    return make_crowd(scenario)


def run_episode(scenario: Scenario, planner: LocalPlanner, crowd_factory: CrowdFactory | None = None,
                dt: float = DEFAULT_DT, substeps: int | None = None, global_planner=None) -> EpisodeResult:
    """Run one episode to its outcome and return the record with its metrics.

    ``global_planner`` (a services.global_planner.node.Replanner) gives the local planner a path,
    planned from view_k exactly as the lockstep global-planner service does.
    """
    sim = Simulator(scenario, dt=dt) if substeps is None else Simulator(scenario, dt=dt, substeps=substeps)
    crowd = None
    if scenario.pedestrians or crowd_factory is not None:
        crowd = (crowd_factory or default_crowd)(scenario)
        sim.place_pedestrians(crowd.states())
    planner.reset()
    if global_planner is not None:
        global_planner.reset()

    limit = tick_limit(scenario, dt)
    recorder = EpisodeRecorder(scenario, limit + 1)
    drivers: Counter[str] = Counter()
    reports_source = hasattr(planner, "last_source")
    expert = getattr(planner, "expert", None) if reports_source else None
    k = 0
    while True:
        view = sim.view()
        recorder.add(view, sim.pedestrians())
        if sim.done or k >= limit:
            break
        if global_planner is not None:
            if global_planner.update(view):
                recorder.path(k, global_planner.points, global_planner.sigmas)
            view = global_planner.with_path(view)
        twist = planner.step(view)
        if reports_source:
            drivers[str(planner.last_source)] += 1
            recorder.source(k, str(planner.last_source))
        vx, vy = world_to_base(twist.vx, twist.vy, float(view.robot[2]))
        command = (vx, vy, float(twist.omega))
        recorder.command(k, command, (twist.vx, twist.vy, twist.omega))
        if crowd is not None:
            sim.set_pedestrians(crowd.step(dt, view.robot, view.obstacles))
        sim.step(command)
        k += 1
    outcome = sim.outcome if sim.outcome is not None else Outcome.TIMEOUT
    info = {"drivers": dict(drivers)} if reports_source else {}
    return recorder.result(outcome, sim.collided_with, sim.rejected_commands, info=info,
                           fallback_source=None if expert is None else str(expert.name))


