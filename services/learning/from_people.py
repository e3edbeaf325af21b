"""Demonstrations from real people: each person's own walk, seen from where the robot would be.

For a person of an ETH/UCY scene (:mod:`shared.people`) the episode is the one in which the robot
takes its place (:func:`shared.people.replacement_scenario`), sampled every control period from
the person's start to its end: the robot's state is the person's position and velocity, the other
people are the replayed crowd of that episode, the nearest ``MAX_AGENTS`` in the scene at each
sample (all a local planner reads; rows of radius 0 pad), and the label is the person's velocity
over the next period (a world-frame twist, omega 0) - what the person did, in the dataset format
the local planners train on
(:mod:`shared.dataset`). People walk faster than the Robotino may drive; labels are kept as
walked, and the planners' speed limit applies when they drive.

People pass each other closer than a robot may (a real crowd's discs touch), and the one they pass
sees them. With ``keep_clear`` (:class:`KeepClear`), a sample whose label, held for ``horizon`` s,
would bring the robot's disc within ``margin`` of someone or of the room's wall (the guard's own check,
:func:`services.local_planner.fallback.collision_ahead`) takes ``vo``'s command for that view
instead: the people's way of walking, with the robot's margin kept.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.learning.collect import room_of
from services.local_planner.fallback import collision_ahead
from services.local_planner.inputs import MAX_AGENTS
from services.local_planner.vo import VOPlanner
from services.pedestrians.replay import ReplayCrowd
from shared import people
from shared.dataset import Demonstrations, from_episode
from shared.episode import DEFAULT_DT
from shared.errors import require_numbers
from shared.planning import WorldView


@dataclass(frozen=True)
class KeepClear:
    """Where a person's velocity, held ``horizon`` s, brings the robot's disc within ``margin`` m
    of someone or of a wall, ``vo`` labels the sample instead."""

    horizon: float = 1.0
    margin: float = 0.05

    def __post_init__(self) -> None:
        require_numbers("keep clear", {"horizon": self.horizon})
        require_numbers("keep clear", {"margin": self.margin}, strict=False)


def keep_clear_labels(demo: Demonstrations, keep_clear: KeepClear) -> int:
    """Relabel, in place, ``demo``'s samples (one episode) whose label would not keep the robot clear
    (:class:`KeepClear`) with ``vo``'s command for that view; how many were."""
    expert = VOPlanner()
    expert.reset()
    room, goal, empty = demo.room[0], demo.goal[0], np.zeros((0, 5))
    relabelled = 0
    for k in range(len(demo.times)):
        view = WorldView(time=float(demo.times[k]), robot=demo.robot[k], goal=goal, obstacles=empty,
                         pedestrians=demo.pedestrians[k], room=room)
        expert.observe(view)
        vx, vy = demo.commands[k, :2]
        if collision_ahead(view, float(vx), float(vy), keep_clear.horizon, keep_clear.margin) is not None:
            twist = expert.step(view)
            demo.commands[k] = (twist.vx, twist.vy, twist.omega)
            relabelled += 1
    return relabelled


def demonstration(scene: people.Scene, person: int, dt: float = DEFAULT_DT) -> Demonstrations:
    """``person``'s walk in ``scene`` as one demonstration episode at control period ``dt``."""
    scenario = people.replacement_scenario(scene, person)
    track = scene.tracks[person]
    duration = track.duration
    ticks = int(np.floor(duration / dt + 1e-9))
    times = np.arange(ticks + 1) * dt
    position = track.position_at(track.start + times)
    ahead = track.position_at(track.start + np.minimum(times + dt, duration))
    label = (ahead - position) / dt
    if ticks >= 1:   # nothing ahead of the last sample: it keeps the velocity it came with
        label[-1] = label[-2]
    robot = np.zeros((len(times), 6))
    robot[:, :2] = position
    robot[:, 2] = scenario.robot.start_theta
    robot[1:, 3:5] = label[:-1]
    robot[0, 3:5] = label[0]
    commands = np.zeros((len(times), 3))
    commands[:, :2] = label
    crowd = ReplayCrowd(scenario)
    pedestrians = np.zeros((len(times), MAX_AGENTS, 5))
    for k in range(len(times)):
        states = crowd.states() if k == 0 else crowd.step(dt, None, None)
        there = states[states[:, 2] > 0.0]
        nearest = there[np.argsort(np.hypot(*(there[:, :2] - position[k]).T), kind="stable")[:MAX_AGENTS]]
        pedestrians[k, :len(nearest)] = nearest
    return from_episode(times, robot, commands, np.zeros((len(times), 0, 5)), pedestrians,
                        scenario.robot.start, scenario.robot.goal, "success", scenario.name,
                        room=room_of(scenario))


def collect_people(scenes: list[str], dt: float = DEFAULT_DT, root: Path | str = people.DATA,
                   keep_clear: KeepClear | None = None) -> Demonstrations:
    """Every person of ``scenes`` a robot can take the place of (:func:`shared.people.eligible` with
    no crowd asked for) as demonstrations, scene by scene in person order; with ``keep_clear``,
    the samples that would not keep the robot clear labelled by ``vo`` (:func:`keep_clear_labels`)."""
    parts = []
    relabelled = 0
    for name in scenes:
        scene = people.load_scene(name, root)
        for person in people.eligible(scene, crowd=0):
            part = demonstration(scene, person, dt)
            if keep_clear is not None:
                relabelled += keep_clear_labels(part, keep_clear)
            parts.append(part)
    meta = {"source": "people", "scenes": list(scenes), "dt": dt, "episodes_run": len(parts), "episodes_kept": len(parts)}
    if keep_clear is not None:
        meta["keep_clear"] = {"horizon": keep_clear.horizon, "margin": keep_clear.margin, "expert": "vo",
                              "relabelled": relabelled}
    return Demonstrations.concatenate(parts, meta=meta)


HELD_OUT = "zara02"
"""The scene the shipped ``cnp-human`` weights never saw (the trajectory-prediction protocol:
leave one scene out, train on the other four)."""
HUMAN_TRAINING = {"agent_token": "approach", "components": 3, "steps": 4000, "threads": 1}
"""``crowd-local``'s options for ``cnp-human``: the crowd model's network (:data:`services.learning.
crowd_recipe.GAUSSIAN_RECIPE`), 4000 steps, one thread (the same weights on any machine with the
same torch build), seed 0."""
HUMAN_KEEP_CLEAR: KeepClear | None = KeepClear(1.0, 0.05)
"""``cnp-human``'s people relabelled by ``vo`` where they would not keep the robot clear (docs/people.md)."""


def rebuild_human(work: str | Path, out: str | Path, held_out: str = HELD_OUT, progress: bool = True,
                  seed: int = 0, root: Path | str = people.DATA, keep_clear: KeepClear | None = HUMAN_KEEP_CLEAR,
                  **overrides) -> dict:
    """``cnp-human`` of the fold without ``held_out``: the other four scenes' people (of ``root``)
    collected into ``work`` (reused when there; ``keep_clear`` as :func:`collect_people`), a
    ``crowd-local`` model trained on them written to ``out``."""
    from services.learning.train import train

    if held_out not in people.SCENES:
        raise ValueError(f"held_out: {held_out!r} is not one of {', '.join(people.SCENES)}")
    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    scenes = [name for name in people.SCENES if name != held_out]
    kept = "" if keep_clear is None else f"-keep-clear-{keep_clear.horizon:g}-{keep_clear.margin:g}"
    data = work / f"people-without-{held_out}{kept}.npz"
    if not data.exists():
        collect_people(scenes, root=root, keep_clear=keep_clear).save(data)
    began = time.perf_counter()
    meta = train("crowd-local", str(data), str(out), seed=seed, progress=progress, **{**HUMAN_TRAINING, **overrides})
    return {"out": str(out), "held_out": held_out, "scenes": scenes, "seconds": round(time.perf_counter() - began, 1),
            "metrics": meta["metrics"]}
