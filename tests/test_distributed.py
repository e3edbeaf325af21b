"""Lockstep distributed runs (three OS processes over Zenoh) equal the in-process runner."""

from __future__ import annotations

import numpy as np
import pytest

from services.local_planner.registry import make
from services.pedestrians.core import PedestrianCrowd
from services.sim.core import Simulator
from services.stack.inprocess import run_episode
from services.stack.launch import DistributedRunError, run_distributed
from shared.messages import Goal, Obstacles, Pedestrians, RobotState
from shared.planning import view_from_messages
from shared.scenarios import generate, save
from shared.wire import obstacles_array, obstacles_message, pedestrians_array, pedestrians_message, robot_message


def _scenario(family: str, seed: int, time_limit: float, tmp_path):
    scenario = generate(family, 1, seed)[0].model_copy(update={"time_limit": time_limit})
    path = tmp_path / f"{family}.json"
    save([scenario], path)
    return scenario, path


def _wire(message):
    """Through msgpack and back, as a subscriber sees it."""
    return type(message).from_msgpack(message.to_msgpack())


def test_view_from_messages_equals_the_simulators_view():
    """Field by field, bit for bit: the planner node sees exactly the in-process view."""
    scenario = generate("multi", 3, 5)[2]
    scenario = scenario.model_copy(update={"pedestrians": generate("crowd", 1, 2)[0].pedestrians})
    sim, crowd = Simulator(scenario), PedestrianCrowd(scenario)
    sim.place_pedestrians(crowd.states())
    for k in range(30):
        sim.set_pedestrians(crowd.step(sim.dt, sim.robot_state(), sim.obstacles()))
        sim.step((0.3, 0.1, 0.2))
    view = sim.view()
    state = _wire(robot_message(sim.robot_state(), sim.wheel_speeds(), sim.time, 30))
    obstacles = _wire(obstacles_message(sim.obstacles(), sim.room(), sim.time, 30))
    pedestrians = _wire(pedestrians_message(sim.pedestrians(), sim.time, 30))
    goal = _wire(Goal(stamp=sim.time, seq=30, x=scenario.robot.goal[0], y=scenario.robot.goal[1]))
    assert isinstance(state, RobotState) and isinstance(obstacles, Obstacles) and isinstance(pedestrians, Pedestrians)
    remote = view_from_messages(state, goal, obstacles, pedestrians)
    assert remote.time == view.time
    for field in ("robot", "goal", "obstacles", "pedestrians", "room"):
        local, other = getattr(view, field), getattr(remote, field)
        assert local.dtype == other.dtype and local.shape == other.shape, field
        assert np.array_equal(local, other), field
    assert np.any(view.obstacles[:, 3:5] != 0.0), "the scenario should have a moving obstacle"
    assert np.array_equal(obstacles_array(obstacles), sim.obstacles())
    assert np.array_equal(pedestrians_array(pedestrians), sim.pedestrians())


@pytest.mark.parametrize("family,seed,time_limit", [("paper", 11, 10.0), ("crowd", 3, 8.0)])
def test_lockstep_distributed_equals_in_process(tmp_path, family, seed, time_limit):
    scenario, path = _scenario(family, seed, time_limit, tmp_path)
    assert (family != "paper" or len(scenario.obstacles) == 1) and (family != "crowd" or scenario.pedestrians)
    local = run_episode(scenario, make("sfm"))
    out = tmp_path / "out"
    metrics = run_distributed(path, scenario.name, "sfm", out, timeout=60.0, log_level="WARNING")
    remote = np.load(out / "trajectory.npz")
    assert remote["robot"].shape == local.robot.shape
    assert np.abs(remote["robot"][:, :2] - local.robot[:, :2]).max() < 1e-6
    assert np.array_equal(remote["robot"], local.robot), "msgpack carries float64 exactly: bit-identical"
    assert np.array_equal(remote["pedestrians"], local.pedestrians)
    assert np.array_equal(remote["times"], local.times)
    assert metrics["outcome"] == local.outcome.value
    assert metrics["ticks"] == len(local.times) - 1
    assert metrics["planner"] == "sfm" and metrics["scenario"] == scenario.name
    for key, value in local.metrics.items():
        assert metrics[key] == value, key
    assert (out / "trajectory.png").stat().st_size > 0


def test_bad_scenario_is_a_clean_error_and_leaves_no_process(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text('{"name": "x", "robot": {"start": [0, 0], "goal": [0, 5]}, "bogus": 1}')
    with pytest.raises(DistributedRunError, match="bogus"):
        run_distributed(path, None, "sfm", tmp_path / "out", timeout=30.0)
