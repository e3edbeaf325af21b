"""``socnav/Navigate-v0``: Gymnasium's checker, the same episodes as ``socnav run`` when driven by a
socnav planner's commands, seeded resets, vector environments, observations, rewards and errors."""

from __future__ import annotations

import contextlib
import io
import json
import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from helpers import REPO

import services.gym  # noqa: F401  registers socnav/Navigate-v0
from services.cli import main as socnav
from services.global_planner.registry import make_replanner
from services.gym.env import NavigateEnv, Reward
from services.planners import make_local_planner
from services.tools import bench_cmd, bench_gym
from shared import scenarios
from shared.planning import ROBOT_RADIUS

ENV_ID = "socnav/Navigate-v0"


def test_gymnasiums_checker_passes():
    for env in (NavigateEnv(family="circle-crossing", humans=5), NavigateEnv(family="paper", global_planner="astar")):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)   # its advice: normalised action and finite observation bounds
            check_env(env, skip_render_check=True)


def drive(env: NavigateEnv, planner_name: str = "sfm") -> list[dict]:
    """Drive ``env`` from its current reset with a socnav planner's commands to the episode's end."""
    planner = make_local_planner(planner_name)
    planner.reset()
    infos = []
    while True:
        twist = planner.step(env.view)
        _, _, terminated, truncated, info = env.step(np.array([twist.vx, twist.vy, twist.omega]))
        infos.append(info)
        if terminated or truncated:
            return infos


@pytest.mark.parametrize("family, global_planner", [("circle-crossing", None), ("multi", "cnp")])
def test_driven_by_sfm_it_is_socnav_runs_episode_bit_for_bit(tmp_path, family, global_planner):
    suite = tmp_path / "suite.json"
    scenarios.save(scenarios.generate(family, 1, 2026), suite)
    env = gymnasium.make(ENV_ID, scenarios=str(suite), global_planner=global_planner, path_points=101).unwrapped
    env.reset(seed=0)
    infos = drive(env)
    argv = ["run", "--scenario", str(suite), "--planner", "sfm", "--out", str(tmp_path / "run"), "--no-gif"]
    assert socnav(argv + (["--global-planner", global_planner] if global_planner else [])) == 0
    run = np.load(tmp_path / "run" / "trajectory.npz")
    assert np.array_equal(env.result.robot, run["robot"]) and len(run["robot"]) > 20
    assert np.array_equal(env.result.pedestrians, run["pedestrians"])
    assert infos[-1]["outcome"] == env.result.outcome.value and infos[-1]["tick"] == len(run["robot"]) - 1
    assert infos[-1]["metrics"]["path_length"] == pytest.approx(env.result.metrics["path_length"])


def test_the_path_in_the_observation_is_the_global_planners():
    env = NavigateEnv(family="paper", global_planner="astar", path_points=16)
    observation, _ = env.reset(seed=4)
    replanner = make_replanner("astar", points=16)
    replanner.reset()
    replanner.update(env.view)
    assert observation["path"].shape == (16, 2)
    assert np.allclose(observation["path"], replanner.points, atol=1e-6)
    assert np.allclose(observation["path"][-1], env.scenario.robot.goal, atol=0.3)


def test_reset_with_a_seed_gives_the_same_scenes_and_states():
    def rollout(seed):
        env = NavigateEnv(family="crowd", humans=4)
        env.action_space.seed(seed)
        observations = [env.reset(seed=seed)[0]]
        names = [env.scenario]
        for _ in range(30):
            observations.append(env.step(env.action_space.sample())[0])
        observations.append(env.reset()[0])   # the next scene, from the same generator
        names.append(env.scenario)
        return names, observations

    a, b, c = rollout(7), rollout(7), rollout(8)
    assert a[0] == b[0] and a[0] != c[0] and a[0][0] != a[0][1]
    for x, y in zip(a[1], b[1]):
        assert all(np.array_equal(x[key], y[key]) for key in x)


def test_observation_the_nearest_people_first_with_a_mask():
    env = NavigateEnv(family="circle-crossing", humans=6, max_agents=4)
    observation, _ = env.reset(seed=3)
    people = env.view.pedestrians[env.view.pedestrians[:, 2] > 0]
    distance = np.hypot(*(people[:, :2] - env.view.robot[:2]).T)
    assert observation["agents_mask"].tolist() == [1, 1, 1, 1]
    assert np.allclose(observation["agents"], people[np.argsort(distance)[:4]], atol=1e-6)
    assert env.observation_space.contains(observation)
    few = NavigateEnv(family="circle-crossing", humans=2, max_agents=4).reset(seed=3)[0]
    assert few["agents_mask"].tolist() == [1, 1, 0, 0] and not few["agents"][2:].any()
    assert few["obstacles_mask"].sum() == 0, "circle-crossing has no obstacles"


def test_reward_terms_discomfort_progress_and_the_outcome():
    scene = scenarios.parse({"name": "one-person", "room": {"x_min": -4, "x_max": 4, "y_min": -4, "y_max": 4},
                             "robot": {"start": [-2.0, 0.0], "goal": [2.0, 0.0]},
                             "pedestrians": [{"start": [-1.35, 0.0], "goal": [-1.35, 0.0], "radius": 0.3}],
                             "time_limit": 20.0})[0]
    terms = Reward(progress=2.0)
    env = NavigateEnv(scenarios=[scene], reward=terms)
    env.reset(seed=0)
    def expected_reward(robot):   # the terms for the tick that moved the robot from ``robot``
        person = env.view.pedestrians[0]
        gap = np.hypot(*(person[:2] - env.view.robot[:2])) - person[2] - ROBOT_RADIUS
        progress = np.hypot(*(scene.robot.goal - robot)) - np.hypot(*(scene.robot.goal - env.view.robot[:2]))
        return min(0.0, terms.discomfort * (gap - terms.discomfort_distance) * env.dt), terms.progress * progress

    robot = env.view.robot[:2].copy()
    _, reward, terminated, _, _ = env.step(np.array([0.5, 0.0, 0.0]))
    discomfort, progress = expected_reward(robot)
    assert discomfort < 0.0 and progress > 0.0, "near the person, nearer the goal"
    assert reward == pytest.approx(discomfort + progress)
    while not terminated:
        robot = env.view.robot[:2].copy()
        _, reward, terminated, truncated, info = env.step(np.array([1.2, 0.0, 0.0]))
    assert info["outcome"] == "collision" and info["collided_with"].startswith("pedestrian") and not truncated
    assert reward == pytest.approx(terms.collision + sum(expected_reward(robot)))


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_a_vector_environment_runs(mode):
    envs = gymnasium.make_vec(ENV_ID, num_envs=2, vectorization_mode=mode, family="circle-crossing", humans=3)
    try:
        observations, _ = envs.reset(seed=11)
        assert observations["agents"].shape == (2, 10, 5) and observations["agents_mask"][:, :3].all()
        assert not np.array_equal(observations["agents"][0], observations["agents"][1]), "each its own scene"
        for _ in range(20):
            observations, rewards, terminated, truncated, infos = envs.step(envs.action_space.sample())
        assert rewards.shape == (2,) and np.isfinite(rewards).all() and observations["robot"].shape == (2, 6)
    finally:
        envs.close()


def test_bad_options_name_the_field():
    for options, field in [({"family": "nowhere"}, "--family"), ({"dt": 0.0}, "dt"), ({"max_agents": 0}, "max_agents"),
                           ({"reward": {"collision": float("nan")}}, "reward.collision"),
                           ({"family": "paper", "humans": 3}, "--humans"), ({"scenarios": []}, "scenarios")]:
        with pytest.raises(Exception, match=field):
            NavigateEnv(**options)
    env = NavigateEnv(family="circle-crossing", humans=1)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(env.action_space.sample())


def test_the_docs_example_runs():
    """docs/gym.md's first Python block, run as written."""
    text = (REPO / "docs" / "gym.md").read_text()
    example = text.split("```python\n", 1)[1].split("```", 1)[0]
    output = io.StringIO()
    with contextlib.redirect_stdout(output):
        exec(compile(example, "docs/gym.md", "exec"), {})
    outcome, time_s, unit = output.getvalue().split()
    assert outcome in {"success", "collision", "timeout"} and float(time_s) > 0 and unit == "s"


def test_the_bench_group_measures_the_environment(monkeypatch):
    monkeypatch.setattr(bench_gym, "SCENES", 1)
    monkeypatch.setattr(bench_gym, "VECTOR_STEPS", 5)
    figures = bench_cmd.GROUPS["gym"](1)
    assert set(figures) == {"gym_env_steps_per_s", "gym_inprocess_ticks_per_s", "gym_evaluate_episodes_per_s",
                            "gym_vector_sync_steps_per_s", "gym_vector_async_steps_per_s"}
    assert all(entry["value"] > 0 for entry in figures.values())
    assert figures["gym_env_steps_per_s"]["floor"] == pytest.approx(
        bench_gym.ENV_FLOOR * figures["gym_inprocess_ticks_per_s"]["value"])


@pytest.mark.slow  # 10 s of PPO; the documented run (docs/gym.md) is the long one
def test_a_short_ppo_run_writes_its_learning_curve(tmp_path):
    from services.gym import ppo

    evaluation = ppo.main(["--steps", "2048", "--envs", "2", "--eval", "3", "--out", str(tmp_path)])
    curve = json.loads((tmp_path / "curve.json").read_text())
    assert curve["episodes"] and all(e["outcome"] in {"success", "collision", "timeout"} for e in curve["episodes"])
    assert [e["step"] for e in curve["episodes"]] == sorted(e["step"] for e in curve["episodes"])
    assert evaluation["scenes"] == 3 and sum(evaluation[f"{k}_rate"] for k in ("success", "collision", "timeout")) == 1
    assert (tmp_path / "curve.png").stat().st_size > 10_000 and (tmp_path / "ppo.zip").exists()
