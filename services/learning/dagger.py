"""Demonstrations on the learner's own states (DAgger; Ross, Gordon & Bagnell 2011).

A model trained only on the expert's trajectories meets, in closed loop, states the expert never
visited (a little closer to an obstacle, a little off its line), and its errors compound there.
DAgger fixes the data rather than the model: a *driver* (a navigator, usually the learned one)
drives each episode, and the expert (the SFM expert, or ``vo`` in crowds: ``--expert``), stepped
on every view beside it, labels each visited state with the command it would give. The expert sees the view without the global path, as in
its own demonstrations, so the labels come from the same teacher as the original data. Failed
episodes are kept: the states before a collision are the ones the model most needs labelled.

The result is an ordinary dataset (``shared.dataset``) whose ``commands`` are the expert's labels
and whose trajectories are the driver's, to be trained on together with the expert's own
demonstrations (``socnav train path-local --data EXPERT.npz DAGGER.npz``).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from services.learning.collect import EXPERTS, make_expert, room_of, run_episodes
from shared import scenarios
from shared.dataset import Demonstrations, from_episode
from shared.episode import DEFAULT_DT
from shared.errors import ConfigError
from shared.outcomes import Outcome
from shared.planning import LocalPlanner, Twist, WorldView


class ExpertLabels:
    """A local planner that drives with ``driver`` and records what ``expert`` would command.

    ``labels`` holds one world-frame (vx, vy, omega) row per step, the expert's answer for the
    view the driver was given, minus the path.
    """

    def __init__(self, driver: LocalPlanner, expert: LocalPlanner):
        self.driver, self.expert = driver, expert
        self.name = driver.name
        self.reset()

    def reset(self) -> None:
        self.driver.reset()
        self.expert.reset()
        self.labels: list[tuple[float, float, float]] = []

    @property
    def privileged(self) -> bool:
        """Whether the expert is told the crowd's future (``vo-privileged``): the runner then rolls it."""
        return bool(getattr(self.expert, "privileged", False))

    @property
    def foresight(self) -> float:
        return float(getattr(self.expert, "foresight", 0.0))

    def foresee(self, tracks, dt: float) -> None:
        self.expert.foresee(tracks, dt)

    def step(self, view: WorldView) -> Twist:
        label = self.expert.step(replace(view, path=None, path_sigma=None))
        self.labels.append((label.vx, label.vy, label.omega))
        return self.driver.step(view)


def build_driver(driver: str, global_planner: str | None = None, driver_weights: str | None = None):
    """The driver navigator's local planner (``driver_weights`` the checkpoint of its learned
    model if given: the crowd model of a scene switch) and the Replanner of its global planner (a
    composite's own, else ``global_planner``; or None)."""
    from services.local_planner.registry import weights_option
    from services.planners import build_navigator, navigator

    spec = navigator(driver, global_planner)
    options = {} if driver_weights is None else {weights_option(spec.local_planner): driver_weights}
    return build_navigator(spec, **options)


def label_episode(scenario: scenarios.Scenario, driver: str, global_planner: str | None = None,
                  driver_weights: str | None = None, expert: str = "sfm", dt: float = DEFAULT_DT) -> Demonstrations:
    """One episode of ``scenario`` driven by navigator ``driver`` every ``dt`` s, labelled by
    ``expert`` (noise-free)."""
    from services.stack.inprocess import run_episode

    planner, replanner = build_driver(driver, global_planner, driver_weights)
    labelled = ExpertLabels(planner, make_expert(expert, scenario))
    result = run_episode(scenario, labelled, global_planner=replanner, dt=dt)
    labels = np.full((len(result.times), 3), np.nan)
    labels[:len(labelled.labels)] = labelled.labels
    return from_episode(result.times, result.robot, labels, result.obstacles, result.pedestrians,
                        scenario.robot.start, scenario.robot.goal, result.outcome.value, scenario.name,
                        room=room_of(scenario))


def _label(job: tuple[scenarios.Scenario, str, str | None, str | None, str, float]) -> Demonstrations:
    return label_episode(*job)


def collect_dagger(suite: list[scenarios.Scenario], driver: str, global_planner: str | None = None,
                   driver_weights: str | Path | None = None, workers: int | None = None, progress: bool = True,
                   meta: dict | None = None, expert: str = "sfm", dt: float = DEFAULT_DT) -> Demonstrations:
    """Expert-labelled episodes of ``driver`` on every scenario, in suite order (any worker count)."""
    if expert not in EXPERTS:
        raise ConfigError(f"--expert: unknown expert {expert!r} (known: {', '.join(EXPERTS)})")
    weights = None if driver_weights is None else str(driver_weights)
    jobs = [(scenario, driver, global_planner, weights, expert, dt) for scenario in suite]
    parts = run_episodes(_label, jobs, workers, "labelled episodes", progress, chunksize=4)
    outcomes = [str(p.outcome[0]) for p in parts]
    info = {"source": "dagger", "expert": expert, "driver": driver, "global_planner": global_planner,
            "driver_weights": weights,
            "episodes_run": len(parts), "episodes_kept": len(parts),
            "driver_success_rate": outcomes.count(Outcome.SUCCESS) / max(len(parts), 1),
            **({} if dt == DEFAULT_DT else {"dt": dt}), **(meta or {})}
    return Demonstrations.concatenate(parts, meta=info)
