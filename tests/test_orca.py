"""ORCA through the real RVO2 library: the ORCA crowd (services.pedestrians.orca), the crowd factory,
the ``orca`` local planner, and ORCA scenarios end to end (in-process and lockstep distributed)."""

from __future__ import annotations

import inspect
import subprocess
import sys

import numpy as np
import pytest

from services.local_planner.registry import make
from services.pedestrians import Crowd, make_crowd
from services.pedestrians.core import PedestrianCrowd
from services.pedestrians.orca import DEFAULT_ORCA, OrcaCrowd
from services.stack.inprocess import run_episode
from services.stack.launch import run_distributed
from shared.checks import check_local_planner
from shared.outcomes import Outcome
from shared.planning import ROBOT_RADIUS, Twist
from shared.scenarios import FamilyOptions, generate, parse, save

DT = 0.05
OPEN = {"x_min": -6.0, "x_max": 6.0, "y_min": -6.0, "y_max": 6.0}


def _scenario(pedestrians, obstacles=(), model="orca"):
    return parse({"name": "t", "room": OPEN, "robot": {"start": [0.0, -5.0], "goal": [0.0, 5.0]},
                  "pedestrians": list(pedestrians), "obstacles": list(obstacles), "pedestrian_model": model})[0]


def _walk(crowd, steps, robot=None, obstacles=None):
    return np.array([crowd.step(DT, robot, obstacles) for _ in range(steps)])


def _min_pair_gap(states: np.ndarray) -> float:
    """Smallest edge-to-edge distance between two pedestrians over (T, M, 5) states."""
    xy, radius = states[..., :2], states[0, :, 2]
    d = np.linalg.norm(xy[:, :, None] - xy[:, None, :], axis=-1) - (radius[:, None] + radius[None, :])
    d[:, np.arange(d.shape[1]), np.arange(d.shape[1])] = np.inf
    return float(d.min())


@pytest.mark.parametrize("model", ["sfm", "orca"])
def test_both_crowds_implement_the_one_crowd_protocol(model):
    """Every member the runner, the node and the benchmarks call, with the protocol's signature,
    and what it returns shaped as the protocol says."""
    crowd = make_crowd(_scenario([{"start": [-1.0, 0.0], "goal": [1.0, 0.0]},
                                  {"start": [1.0, 2.0], "goal": [-1.0, 2.0]}], model=model))
    assert isinstance(crowd, Crowd) and type(crowd) is {"sfm": PedestrianCrowd, "orca": OrcaCrowd}[model]
    for name in ("count", "arrived", "targets"):
        assert isinstance(getattr(type(crowd), name), property), name
    for name in ("states", "step"):
        assert inspect.signature(getattr(type(crowd), name)) == inspect.signature(getattr(Crowd, name)), name
    robot, obstacles = np.array([0.0, -3.0, 0.0, 0.0, 0.5, 0.0]), np.array([[0.0, 4.0, 0.3, 0.0, 0.0]])
    for states in (crowd.states(), crowd.step(DT, robot, obstacles), crowd.step(DT, None, None)):
        assert states.shape == (crowd.count, 5) == (2, 5) and states.dtype == np.float64
    assert crowd.arrived.shape == (2,) and crowd.arrived.dtype == bool and crowd.targets.shape == (2, 2)


@pytest.mark.parametrize("humans", [5, 20])
def test_orca_humans_cross_the_circle_to_their_goals_without_touching(humans):
    scenario = generate("circle-crossing", 1, 7, FamilyOptions(humans=humans))[0]
    crowd = make_crowd(scenario)
    assert isinstance(crowd, OrcaCrowd) and crowd.count == humans
    states = _walk(crowd, 600)
    assert crowd.arrived.all()
    goals = np.array([p.goal for p in scenario.pedestrians])
    assert np.all(np.hypot(*(states[-1, :, :2] - goals).T) < DEFAULT_ORCA.goal_tolerance)
    assert _min_pair_gap(states) >= -1e-3
    speeds = np.hypot(states[..., 3], states[..., 4])
    assert speeds.max() <= 1.0 + 1e-5 and np.all(np.isfinite(states))


def test_a_pedestrian_that_sees_the_robot_yields_and_one_that_does_not_walks_through():
    robot = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    paths = {}
    for sees in (True, False):
        crowd = OrcaCrowd(_scenario([{"start": [0.05, 4.0], "goal": [0.05, -4.0], "speed": 1.0, "sees_robot": sees}]))
        paths[sees] = _walk(crowd, 200, robot=robot)[:, 0]
        assert crowd.arrived.all()
    gap = {sees: np.hypot(*p[:, :2].T) - 0.3 - ROBOT_RADIUS for sees, p in paths.items()}
    assert gap[True].min() > 0.0 and np.abs(paths[True][:, 0] - 0.05).max() > 0.3
    assert gap[False].min() < -0.4 and np.abs(paths[False][:, 0] - 0.05).max() == 0.0
    alone = _walk(OrcaCrowd(_scenario([{"start": [0.05, 4.0], "goal": [0.05, -4.0], "speed": 1.0}])), 200)[:, 0]
    np.testing.assert_array_equal(paths[False], alone)


def test_orca_pedestrians_avoid_obstacles_moving_and_still_and_keep_inside_the_walls():
    obstacles = np.array([[0.0, 0.0, 0.4, 0.0, 0.0], [2.0, 2.0, 0.3, -0.3, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0]])
    crowd = OrcaCrowd(_scenario([{"start": [0.02, 4.0], "goal": [0.02, -4.0], "speed": 1.0},
                                 {"start": [-4.0, 2.0], "goal": [4.0, 2.0], "speed": 1.0},
                                 {"start": [-5.5, -5.5], "goal": [5.5, 5.5], "waypoints": [[5.5, -5.5]]}]))
    states = []
    for _ in range(400):
        s = crowd.step(DT, None, obstacles)
        obstacles[:, :2] += obstacles[:, 3:5] * DT
        gap = np.hypot(s[:, None, 0] - obstacles[None, :2, 0], s[:, None, 1] - obstacles[None, :2, 1])
        assert (gap - s[:, None, 2] - obstacles[None, :2, 2]).min() > 0.0
        states.append(s)
    states = np.array(states)
    assert crowd.arrived[:2].all() and not crowd.arrived[2]
    edge = states[..., 2]
    assert np.all(np.abs(states[..., 0]) + edge < 6.0) and np.all(np.abs(states[..., 1]) + edge < 6.0)
    assert np.hypot(*(states[:, 2, :2] - [5.5, -5.5]).T).min() < DEFAULT_ORCA.waypoint_tolerance
    assert crowd.targets[2].tolist() == [5.5, 5.5]      # past its waypoint, on to the corner goal


def test_orca_routes_waypoints_loop_and_arrival_as_the_sfm_crowd():
    spec = [{"start": [-2.0, -2.0], "goal": [2.0, -2.0], "waypoints": [[-2.0, 2.0], [2.0, 2.0]]},
            {"start": [-3.0, -4.0], "goal": [3.0, -4.0], "loop": True}]
    orca, sfm = OrcaCrowd(_scenario(spec)), PedestrianCrowd(_scenario(spec, model="sfm"))
    assert np.array_equal(orca.targets, sfm.targets) and orca.states().shape == (2, 5)
    np.testing.assert_array_equal(orca.states(), sfm.states())
    states = _walk(orca, 500)
    assert orca.arrived.tolist() == [True, False]
    assert np.hypot(*states[-1, 0, 3:5]) < 1e-6     # arrived: stands still
    xy = states[:, 0, :2]
    hits = [int(np.argmax(np.hypot(*(xy - p).T) < 0.5)) for p in ([-2.0, 2.0], [2.0, 2.0])]
    assert 0 < hits[0] < hits[1]
    assert np.hypot(*states[-1, 1, 3:5]) > 0.5       # the looping one keeps walking
    assert make_crowd(_scenario([])).step(DT, None, None).shape == (0, 5)


def test_orca_crowd_is_deterministic_bit_for_bit():
    scenario = generate("circle-crossing", 1, 3, FamilyOptions(humans=12))[0]
    pedestrians = [p.model_copy(update={"sees_robot": i % 2 == 0}) for i, p in enumerate(scenario.pedestrians)]
    scenario = scenario.model_copy(update={"pedestrians": pedestrians})
    runs = []
    for _ in range(2):
        crowd = make_crowd(scenario)
        robot = np.array([0.0, -4.0, 0.0, 0.0, 0.8, 0.0])
        out = []
        for k in range(200):
            robot[1] = -4.0 + 0.04 * k
            obstacles = np.array([[1.0, 1.0 - 0.01 * k, 0.4, 0.0, -0.2]])
            out.append(crowd.step(DT, None if k % 40 == 39 else robot, obstacles if k % 9 else None))
        runs.append(np.array(out))
    assert runs[0].tobytes() == runs[1].tobytes()


def test_make_crowd_picks_the_model_and_sfm_runs_never_import_rvo2():
    sfm = generate("circle-crossing", 1, 1, FamilyOptions(model="sfm"))[0]
    assert isinstance(make_crowd(sfm), PedestrianCrowd)
    assert isinstance(make_crowd(generate("circle-crossing", 1, 1)[0]), OrcaCrowd)
    code = ("import sys; from services.pedestrians import make_crowd; from shared.scenarios import generate;"
            "from services.stack.inprocess import run_episode; from services.local_planner.registry import make;"
            "run_episode(generate('crowd', 1, 2)[0].model_copy(update={'time_limit': 1.0}), make('sfm'));"
            "assert 'rvo2' not in sys.modules, 'rvo2 imported'")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_a_circle_crossing_episode_in_process_ends_with_an_outcome():
    scenario = generate("circle-crossing", 1, 5, FamilyOptions(humans=5))[0]
    result = run_episode(scenario, make("sfm"))
    assert result.outcome in (Outcome.SUCCESS, Outcome.COLLISION, Outcome.TIMEOUT)
    assert result.pedestrians.shape[1:] == (5, 5) and np.all(np.isfinite(result.pedestrians))
    moved = np.hypot(*(result.pedestrians[-1, :, :2] - result.pedestrians[0, :, :2]).T)
    assert moved.min() > 0.5


class Straight:
    """Heads for the goal at 1 m/s, blind to everything: the collision the orca planner must avoid."""

    name = "straight"

    def reset(self) -> None:
        pass

    def step(self, view):
        delta = view.goal - view.robot[:2]
        v = delta / max(float(np.hypot(*delta)), 1.0)
        return Twist(float(v[0]), float(v[1]))


def test_the_orca_planner_keeps_the_contract_and_avoids_an_invisible_human_crossing_its_path():
    check_local_planner(lambda: make("orca"))
    crossing = {"start": [-4.0, 0.0], "goal": [4.0, 0.0], "speed": 1.0, "sees_robot": False}
    scenario = _scenario([crossing]).model_copy(update={"time_limit": 20.0})
    scenario = scenario.model_copy(update={"robot": scenario.robot.model_copy(update={"start": (0.0, -4.0),
                                                                                       "goal": (0.0, 4.0)})})
    straight = run_episode(scenario, Straight())
    assert straight.outcome is Outcome.COLLISION
    result = run_episode(scenario, make("orca"))
    assert result.outcome is Outcome.SUCCESS
    assert result.metrics["min_pedestrian_distance"] > 0.0
    assert np.abs(result.robot[:, 0]).max() > 0.2        # it went round the human


def test_a_lockstep_distributed_orca_run_equals_the_in_process_run(tmp_path):
    """The pedestrians node builds the ORCA crowd as default_crowd does: bit-identical trajectories."""
    options = FamilyOptions(humans=5, visible=True)
    scenario = generate("circle-crossing", 1, 2, options)[0].model_copy(update={"time_limit": 4.0})
    assert scenario.pedestrian_model == "orca" and all(p.sees_robot for p in scenario.pedestrians)
    path = tmp_path / "orca.json"
    save([scenario], path)
    local = run_episode(scenario, make("sfm"))
    out = tmp_path / "out"
    metrics = run_distributed(path, scenario.name, "sfm", out, timeout=60.0, log_level="WARNING")
    remote = np.load(out / "trajectory.npz")
    assert np.array_equal(remote["robot"], local.robot)
    assert np.array_equal(remote["pedestrians"], local.pedestrians)
    assert metrics["outcome"] == local.outcome.value
