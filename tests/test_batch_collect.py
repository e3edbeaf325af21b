"""The batch collection engine: BatchSFMExpert vs the scalar expert, the numpy rollout vs the
simulator, and ``socnav collect --engine batch`` end to end."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from helpers import socnav
from services.learning.collect import collect
from services.local_planner.expert.batch import BatchSFMExpert
from services.local_planner.expert.scalar import EXPERT_PARAMS, SFMExpert
from services.sim.batch import rollout
from services.stack.inprocess import run_episode
from shared import scenarios
from shared.dataset import Demonstrations
from shared.errors import ConfigError
from shared.planning import WorldView

DT = 0.05
TRAJECTORY_TOLERANCE = 1e-9
"""m, m/s, s: rollout vs simulator. Both do the same floating-point operations except numpy's exp
and hypot, which may differ from math's in the last bit; pymunk moves an uncontacted driven body
by exactly p + v h. Measured over 1800 paper, multi and multi-static episodes: every outcome and
length equal, at most 2.2e-14 apart."""


def test_bulk_noise_draws_are_the_one_at_a_time_draws():
    """The premise of precomputing each episode's noise: one ``standard_normal(n)`` call gives
    the numbers of n single calls, after the initial ``normal(0, std)`` of ``SFMExpert.reset``."""
    for seed in (0, 7, 2**62 + 3):
        one = np.random.default_rng(seed)
        single = [one.normal(0.0, 0.15)] + [one.standard_normal() for _ in range(300)]
        bulk = np.random.default_rng(seed)
        batch = [bulk.normal(0.0, 0.15), *bulk.standard_normal(300)]
        assert np.array_equal(single, batch)


def _random_views(rng: np.random.Generator, count: int, slots: int = 3):
    """Rooms, robot states, goals, obstacles (count, slots, 5) with a mask, and set pieces: row 0
    an obstacle exactly on the line (a side tie), row 1 one whose preferred side is walled off,
    row 2 a non-finite velocity (the command is 0)."""
    room = np.stack([rng.uniform(-5.0, -3.5, count), rng.uniform(3.5, 5.0, count),
                     rng.uniform(-2.0, -1.0, count), rng.uniform(13.0, 15.0, count)], axis=1)
    robot = np.zeros((count, 6))
    robot[:, 0], robot[:, 1] = rng.uniform(-3.0, 3.0, count), rng.uniform(0.0, 2.0, count)
    robot[:, 3:5] = rng.normal(0.0, 0.3, (count, 2))
    goal = np.stack([rng.uniform(-3.0, 3.0, count), rng.uniform(10.0, 12.5, count)], axis=1)
    n = rng.integers(0, slots + 1, count)
    mask = np.arange(slots)[None, :] < n[:, None]
    obstacles = np.zeros((count, slots, 5))
    obstacles[..., 0] = rng.uniform(-3.0, 3.0, (count, slots))
    obstacles[..., 1] = rng.uniform(3.0, 9.0, (count, slots))
    obstacles[..., 2] = rng.uniform(0.3, 0.5, (count, slots))
    moving = rng.uniform(size=(count, slots)) < 0.5
    obstacles[..., 3:5] = np.where(moving[..., None], rng.normal(0.0, 0.3, (count, slots, 2)), 0.0)
    room[:2] = (-4.0, 4.0, -1.0, 14.0)
    robot[:2], goal[:2], mask[:2], n[:2] = 0.0, 0.0, False, 1
    robot[0, :2], goal[0], obstacles[0, 0] = (0.0, 0.0), (0.0, 10.0), (0.0, 5.0, 0.4, 0.0, 0.0)
    robot[1, :2], goal[1], obstacles[1, 0] = (3.0, 0.0), (3.0, 10.0), (2.95, 5.0, 0.5, 0.0, 0.0)
    mask[:2, 0] = True
    robot[2, 3] = np.nan
    obstacles[~mask] = 0.0
    return room, robot, goal, obstacles, mask, n


@pytest.mark.parametrize("noise_std", [0.0, 0.15, 0.6])
def test_parity_sfm_expert_scalar_vs_batch(noise_std):
    """Same commands (1e-9) and the same side memory over 200 steps of a point-mass loop, with
    noise off and on; the noise horizon is short so the batch draws more on the way."""
    rng = np.random.default_rng(11)
    count, steps = 24, 200
    room, robot, goal, obstacles, mask, n = _random_views(rng, count)
    seeds = [int(s) for s in rng.integers(0, 2**63, count)]
    scalar = [SFMExpert(seed=seed, noise_std=noise_std) for seed in seeds]
    batch = BatchSFMExpert(noise_std=noise_std)
    batch.reset(seeds, obstacles.shape[1], horizon=50)
    history = []
    for k in range(steps):
        expected = np.array([[t.vx, t.vy] for t in (
            expert.step(WorldView(time=k * DT, robot=robot[b].copy(), goal=goal[b], obstacles=obstacles[b, :n[b]],
                                  pedestrians=np.zeros((0, 5)), room=room[b]))
            for b, expert in enumerate(scalar))])
        got = batch.step(robot, goal, obstacles, mask, room)
        np.testing.assert_allclose(got, expected, rtol=0.0, atol=1e-9, err_msg=f"step {k}")
        if k == 0:
            assert np.array_equal(got[2], [0.0, 0.0])
        sides = np.array([[expert._sides.get(j, 0.0) for j in range(obstacles.shape[1])] for expert in scalar])
        np.testing.assert_array_equal(batch.sides, sides, err_msg=f"step {k}")
        history.append(sides)
        robot[:, 3:5] = expected
        robot[:, :2] += expected * DT
        obstacles[..., :2] += obstacles[..., 3:5] * DT
    history = np.array(history)
    assert {-1.0, 1.0} <= set(np.unique(history))
    assert np.sum((history[:-1] != 0.0) & (history[1:] == 0.0)) >= 10, "sides are forgotten once passed"
    if noise_std == 0.0:
        assert history[0, 0, 0] == 1.0, "a tie goes to the roomier side (left here)"
        assert history[0, 1, 0] == 1.0, "the preferred right side is walled off"


SET_PIECES = [
    {"name": "turned", "seed": 3, "robot": {"start": [-1.0, 0.5], "goal": [1.5, 12.0], "start_theta": 2.5},
     "obstacles": [{"center": [0.2, 6.0], "radius": 0.45}]},
    {"name": "rammed", "seed": 4, "robot": {"start": [0.0, 0.5], "goal": [0.0, 13.0]},
     "obstacles": [{"center": [0.0, 4.0], "radius": 0.5, "velocity": [0.0, -3.0]}]},
    {"name": "short", "seed": 5, "time_limit": 2.01, "robot": {"start": [0.0, 0.5], "goal": [0.0, 13.0]}},
    {"name": "bouncing", "seed": 6, "robot": {"start": [-2.0, 0.5], "goal": [2.0, 13.0]},
     "obstacles": [{"center": [0.0, 7.0], "radius": 0.4, "velocity": [3.0, 0.4]},
                   {"center": [-2.0, 10.0], "radius": 0.3, "velocity": [-2.5, -1.5]}]},
]
"""A robot not facing +x, a moving obstacle that rams the robot, a time limit off the tick grid,
and fast obstacles bouncing off the walls."""


def _assert_same_episodes(suite, episodes, make_expert):
    for scenario, batch in zip(suite, episodes):
        sim = run_episode(scenario, make_expert(scenario))
        assert (batch.outcome, batch.collided_with, len(batch.times)) == (
            sim.outcome, sim.collided_with, len(sim.times)), scenario.name
        for name, mine, theirs in (("times", batch.times, sim.times), ("robot", batch.robot, sim.robot),
                                   ("obstacles", batch.obstacles, sim.obstacles),
                                   ("commands", batch.commands[:-1], sim.twists[:-1])):
            np.testing.assert_allclose(mine, theirs, rtol=0.0, atol=TRAJECTORY_TOLERANCE,
                                       err_msg=f"{scenario.name}: {name}")
        assert np.isnan(batch.commands[-1]).all() and batch.pedestrians.shape == (len(batch.times), 0, 5)


def test_parity_sim_core_vs_batch_rollout():
    """The batch rollout against the simulator on 20 paper, 10 multi scenarios and the set pieces:
    same outcome, length and trajectory."""
    suite = (scenarios.generate("paper", 20, 3) + scenarios.generate("multi", 10, 3)
             + scenarios.parse({"scenarios": SET_PIECES}))
    episodes = rollout(suite, BatchSFMExpert(noise_std=0.15))
    outcomes = [e.outcome.value for e in episodes]
    assert outcomes[-4:] == ["success", "collision", "timeout", "success"]
    assert episodes[-4].robot[:, 2] == pytest.approx(2.5), "omega is 0: the heading stays"
    _assert_same_episodes(suite, episodes, lambda s: SFMExpert(seed=s.seed, noise_std=0.15))


def test_rollout_reproduces_wall_collisions():
    """Without wall repulsion and with wild heading noise the robot runs into walls."""
    params = replace(EXPERT_PARAMS, wall_strength=0.0)
    suite = scenarios.generate("multi", 6, 8)
    episodes = rollout(suite, BatchSFMExpert(params, noise_std=2.0))
    assert sum(e.collided_with == "wall" for e in episodes) >= 4
    _assert_same_episodes(suite, episodes, lambda s: SFMExpert(params, seed=s.seed, noise_std=2.0))


def test_rollout_does_not_depend_on_the_chunk_size():
    suite = scenarios.generate("multi", 7, 4)
    whole = rollout(suite, BatchSFMExpert(noise_std=0.15))
    chunked = rollout(suite, BatchSFMExpert(noise_std=0.15), chunk=4)
    for a, b in zip(whole, chunked):
        assert a.outcome == b.outcome
        for name in ("times", "robot", "commands", "obstacles"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


def test_rollout_refuses_an_expert_integrating_over_another_period():
    suite = scenarios.generate("paper", 2, 4)
    with pytest.raises(ValueError, match="dt_control"):
        rollout(suite, BatchSFMExpert(), dt=0.1)
    slow = rollout(suite, BatchSFMExpert(dt_control=0.1), dt=0.1)
    assert [e.outcome.value for e in slow] == ["success", "success"]
    assert np.diff(slow[0].times[:3]) == pytest.approx([0.1, 0.1])


def test_collect_engines_give_the_same_dataset():
    suite = scenarios.generate("multi", 4, 12)
    batch = collect(suite, progress=False, engine="batch", keep_failures=True)
    sim = collect(suite, workers=1, progress=False, engine="sim", keep_failures=True)
    assert batch.meta == {**sim.meta, "engine": "batch"} and "engine" not in sim.meta
    np.testing.assert_array_equal(batch.offsets, sim.offsets)
    np.testing.assert_array_equal(batch.outcome, sim.outcome)
    for name in ("times", "robot", "commands", "obstacles", "pedestrians", "start", "goal"):
        np.testing.assert_allclose(getattr(batch, name), getattr(sim, name), rtol=0.0, atol=1e-9, err_msg=name)
    with pytest.raises(ConfigError, match="--engine batch"):
        collect(scenarios.generate("crowd", 1, 0), progress=False, engine="batch")


def test_collect_cli_batch_engine(tmp_path):
    first, second = tmp_path / "a.npz", tmp_path / "b.npz"
    for out in (first, second):
        result = socnav("collect", "--family", "paper", "--count", "20", "--seed", "5", "--out", str(out))
        assert result.returncode == 0, result.stderr
        assert "engine batch" in result.stdout and "demonstrations" in result.stderr, "a progress bar"
    assert first.read_bytes() == second.read_bytes()
    data = Demonstrations.load(first)
    assert data.meta["engine"] == "batch" and data.meta["episodes_run"] == 20
    assert len(data) == data.meta["episodes_kept"] >= 19 and set(data.outcome) == {"success"}
    assert data.pedestrians.shape[1] == 0 and data.obstacles.shape[1] == 1

    refused = socnav("collect", "--family", "crowd", "--count", "2", "--seed", "5", "--engine", "batch",
                     "--out", str(tmp_path / "c.npz"))
    assert refused.returncode == 2 and "--engine batch" in refused.stderr and "pedestrians" in refused.stderr
    assert not (tmp_path / "c.npz").exists()
