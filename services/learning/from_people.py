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
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from services.learning.collect import room_of
from services.local_planner.inputs import MAX_AGENTS
from services.pedestrians.replay import ReplayCrowd
from shared import people
from shared.dataset import Demonstrations, from_episode
from shared.episode import DEFAULT_DT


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


def collect_people(scenes: list[str], dt: float = DEFAULT_DT, root: Path | str = people.DATA) -> Demonstrations:
    """Every person of ``scenes`` a robot can take the place of (:func:`shared.people.eligible` with
    no crowd asked for) as demonstrations, scene by scene in person order."""
    parts = []
    for name in scenes:
        scene = people.load_scene(name, root)
        parts += [demonstration(scene, person, dt) for person in people.eligible(scene, crowd=0)]
    return Demonstrations.concatenate(parts, meta={"source": "people", "scenes": list(scenes), "dt": dt,
                                                  "episodes_run": len(parts), "episodes_kept": len(parts)})


HELD_OUT = "zara02"
"""The scene the shipped ``cnp-human`` weights never saw (the trajectory-prediction protocol:
leave one scene out, train on the other four)."""
HUMAN_TRAINING = {"agent_token": "approach", "components": 3, "steps": 4000, "threads": 1}
"""``crowd-local``'s options for ``cnp-human``: the crowd model's network (:data:`services.learning.
crowd_recipe.GAUSSIAN_RECIPE`), 4000 steps, one thread (the same weights on any machine with the
same torch build), seed 0."""


def rebuild_human(work: str | Path, out: str | Path, held_out: str = HELD_OUT, progress: bool = True,
                  seed: int = 0, root: Path | str = people.DATA, **overrides) -> dict:
    """``cnp-human`` of the fold without ``held_out``: the other four scenes' people (of ``root``)
    collected into ``work`` (reused when there), a ``crowd-local`` model trained on them written to ``out``."""
    from services.learning.train import train

    if held_out not in people.SCENES:
        raise ValueError(f"held_out: {held_out!r} is not one of {', '.join(people.SCENES)}")
    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    scenes = [name for name in people.SCENES if name != held_out]
    data = work / f"people-without-{held_out}.npz"
    if not data.exists():
        collect_people(scenes, root=root).save(data)
    began = time.perf_counter()
    meta = train("crowd-local", str(data), str(out), seed=seed, progress=progress, **{**HUMAN_TRAINING, **overrides})
    return {"out": str(out), "held_out": held_out, "scenes": scenes, "seconds": round(time.perf_counter() - began, 1),
            "metrics": meta["metrics"]}
