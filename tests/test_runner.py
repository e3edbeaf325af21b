"""In-process episode runner, its tick order, the episode plot, and the episode metrics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.stack.inprocess import run_episode
from shared.episode import EpisodeResult, plot_episode
from shared.metrics import EPISODE_KEYS, EXTRA_KEYS, episode_metrics, summarize
from shared.outcomes import Outcome
from shared.planning import ROBOT_RADIUS, Twist, WorldView
from shared.scenarios import parse


class StraightPlanner:
    """Drive straight at the goal at a constant speed (world frame)."""

    name = "straight"

    def __init__(self, speed: float = 0.6):
        self.speed = speed
        self.resets = 0

    def reset(self) -> None:
        self.resets += 1

    def step(self, view: WorldView) -> Twist:
        d = view.goal - view.robot[:2]
        dist = float(np.hypot(*d))
        scale = self.speed / max(dist, 1e-9)
        return Twist(float(d[0]) * scale, float(d[1]) * scale, 0.0)


class ConstantPlanner:
    name = "constant"

    def __init__(self, vx: float, vy: float, omega: float = 0.0):
        self.twist = Twist(vx, vy, omega)

    def reset(self) -> None:
        pass

    def step(self, view: WorldView) -> Twist:
        return self.twist


class StraightCrowd:
    """Test stand-in for the SFM crowd: each pedestrian walks straight to its goal and stops."""

    def __init__(self, scenario):
        self.pos = np.array([p.start for p in scenario.pedestrians], dtype=float).reshape(-1, 2)
        self.goal = np.array([p.goal for p in scenario.pedestrians], dtype=float).reshape(-1, 2)
        self.speed = np.array([p.speed for p in scenario.pedestrians], dtype=float)
        self.radius = np.array([p.radius for p in scenario.pedestrians], dtype=float)
        self.vel = np.zeros_like(self.pos)
        self.calls: list[tuple[np.ndarray, np.ndarray]] = []

    def states(self) -> np.ndarray:
        return np.column_stack((self.pos, self.radius, self.vel))

    def step(self, dt, robot, obstacles) -> np.ndarray:
        self.calls.append((np.array(robot), np.array(obstacles)))
        d = self.goal - self.pos
        dist = np.hypot(d[:, 0], d[:, 1])
        step = np.minimum(self.speed * dt, dist)
        unit = d / np.maximum(dist, 1e-12)[:, None]
        self.vel = unit * (step / dt)[:, None]
        self.pos = self.pos + unit * step[:, None]
        return self.states()


def make(**fields):
    body = {"name": "runner-test", "time_limit": 40.0, "robot": {"start": [0.0, 0.0], "goal": [0.0, 6.0]}}
    body.update(fields)
    return parse(body)[0]


def test_success_in_an_empty_room():
    planner = StraightPlanner(0.6)
    result = run_episode(make(), planner)
    assert isinstance(result, EpisodeResult) and planner.resets == 1
    assert result.outcome is Outcome.SUCCESS and result.collided_with is None
    m = result.metrics
    assert set(m) == {*EPISODE_KEYS, *EXTRA_KEYS}
    assert m["outcome"] == "success"
    assert m["time"] == pytest.approx((6.0 - 0.2) / 0.6, abs=0.3)
    assert m["path_length"] == pytest.approx(5.8, abs=0.05)
    assert m["min_pedestrian_distance"] is None and m["min_obstacle_distance"] is None
    assert m["personal_space_time"] == 0.0 and m["jerk"] >= 0.0
    steps = len(result.times)
    assert result.robot.shape == (steps, 6) and result.commands.shape == (steps, 3)
    assert result.pedestrians.shape == (steps, 0, 5) and result.obstacles.shape == (steps, 0, 5)
    assert np.isnan(result.commands[-1]).all() and np.isfinite(result.commands[:-1]).all()
    assert result.times[0] == 0.0 and result.times[-1] == pytest.approx(m["time"])


def test_collision_when_driving_into_an_obstacle():
    result = run_episode(make(obstacles=[{"center": [0.0, 3.0], "radius": 0.4}]), StraightPlanner(0.6))
    assert result.outcome is Outcome.COLLISION and result.collided_with == "obstacle:0"
    assert result.metrics["min_obstacle_distance"] == pytest.approx(0.0, abs=0.02)


def test_timeout_with_a_zero_planner():
    result = run_episode(make(time_limit=5.0), ConstantPlanner(0.0, 0.0))
    assert result.outcome is Outcome.TIMEOUT
    assert len(result.times) == 101 and result.times[-1] == pytest.approx(5.0)
    assert result.metrics["path_length"] == 0.0 and result.metrics["time"] == pytest.approx(5.0)


def test_wall_collision():
    result = run_episode(make(), ConstantPlanner(-0.7, 0.0))
    assert result.outcome is Outcome.COLLISION and result.collided_with == "wall"
    assert result.robot[-1, 0] - ROBOT_RADIUS <= -4.0 + 1e-9


def test_commands_are_in_the_base_frame():
    sc = make(robot={"start": [0.0, 0.0], "goal": [0.0, 6.0], "start_theta": math.pi / 2})
    result = run_episode(sc, ConstantPlanner(0.0, 0.5), dt=0.05)
    assert result.twists[0] == pytest.approx([0.0, 0.5, 0.0])
    assert result.commands[0] == pytest.approx([0.5, 0.0, 0.0], abs=1e-12)
    assert result.outcome is Outcome.SUCCESS


def crowd_scenario():
    return make(time_limit=20.0, robot={"start": [0.0, 0.0], "goal": [0.0, 12.0]},
                obstacles=[{"center": [2.0, 5.0], "radius": 0.4},
                           {"center": [3.0, 2.0], "radius": 0.3, "velocity": [0.0, 0.6]}],
                pedestrians=[{"start": [3.5, 6.0], "goal": [-3.5, 6.5], "speed": 1.0},
                             {"start": [-3.0, 11.0], "goal": [-3.0, 2.0], "speed": 1.2}])


def test_tick_order():
    """crowd.step sees robot_k and obstacles_k from view_k; the sim then shows peds_{k+1}."""
    crowds: list[StraightCrowd] = []

    def factory(sc):
        crowds.append(StraightCrowd(sc))
        return crowds[-1]

    result = run_episode(crowd_scenario(), StraightPlanner(0.8), crowd_factory=factory)
    calls = crowds[0].calls
    assert len(calls) == len(result.times) - 1
    for k, (robot, obstacles) in enumerate(calls):
        assert np.array_equal(robot, result.robot[k])
        assert np.array_equal(obstacles, result.obstacles[k])
    replay = StraightCrowd(crowd_scenario())
    assert np.array_equal(result.pedestrians[0], replay.states())
    for k in range(len(calls) - 1):
        assert np.array_equal(result.pedestrians[k + 1], replay.step(0.05, result.robot[k], result.obstacles[k]))


def test_episode_is_bit_identical_twice():
    first = run_episode(crowd_scenario(), StraightPlanner(0.8), crowd_factory=StraightCrowd)
    second = run_episode(crowd_scenario(), StraightPlanner(0.8), crowd_factory=StraightCrowd)
    assert first.outcome == second.outcome and first.metrics == second.metrics
    for name in ("times", "robot", "pedestrians", "obstacles", "commands", "twists"):
        assert getattr(first, name).tobytes() == getattr(second, name).tobytes(), name
    assert len(first.times) > 100


def test_with_the_sfm_crowd():
    first = run_episode(crowd_scenario(), StraightPlanner(0.8))
    second = run_episode(crowd_scenario(), StraightPlanner(0.8))
    assert first.pedestrians.shape[1] == 2
    assert first.robot.tobytes() == second.robot.tobytes()
    assert first.pedestrians.tobytes() == second.pedestrians.tobytes()
    walked = np.hypot(*(first.pedestrians[-1, :, :2] - first.pedestrians[0, :, :2]).T)
    assert walked.min() > 1.0, "the crowd does not walk"


def test_plot_episode_writes_a_png(tmp_path):
    sc = crowd_scenario()
    result = run_episode(sc, StraightPlanner(0.8), crowd_factory=StraightCrowd)
    out = tmp_path / "episode.png"
    plot_episode(result, sc, out)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert out.stat().st_size > 10_000


# ---------------------------------------------------------------------------------------------
# Metrics


def test_metrics_of_a_straight_constant_speed_run():
    times = np.arange(0.0, 10.01, 0.1)
    xy = np.column_stack((np.zeros_like(times), 0.5 * times))
    peds = np.zeros((len(times), 1, 5))
    peds[:, 0] = (1.0, 2.5, 0.3, 0.0, 0.0)  # gap to the robot's edge: 1.0 - 0.3 - 0.225 at closest
    obstacles = np.tile([[-2.0, 0.0, 0.5, 0.0, 0.0]], (len(times), 1, 1))
    m = episode_metrics(times, xy, peds, obstacles, Outcome.TIMEOUT, (0.0, 6.0))
    assert m["outcome"] == "timeout" and m["time"] == pytest.approx(10.0)
    assert m["path_length"] == pytest.approx(5.0)
    assert m["min_pedestrian_distance"] == pytest.approx(1.0 - 0.3 - ROBOT_RADIUS)
    assert m["min_obstacle_distance"] == pytest.approx(2.0 - 0.5 - ROBOT_RADIUS)
    # Within 0.5 m of the pedestrian's disc while |y - 2.5| < sqrt(1.025^2 - 1): about 0.45 m of
    # the path, i.e. ~0.9 s at 0.5 m/s.
    assert m["personal_space_time"] == pytest.approx(2 * math.sqrt(1.025 ** 2 - 1.0) / 0.5, abs=0.1)
    assert m["jerk"] == pytest.approx(0.0, abs=1e-9)


def test_metrics_time_to_goal_jerk_and_lists():
    times = np.arange(0.0, 2.01, 0.05)
    xy = np.column_stack((times ** 3, np.zeros_like(times)))  # x = t^3: jerk 6 m/s^3
    goal = (xy[30, 0], 0.1)
    m = episode_metrics(times, xy, [np.zeros((0, 5))] * len(times), None, "success", goal)
    assert m["jerk"] == pytest.approx(6.0, rel=1e-6)
    first = np.flatnonzero(np.hypot(xy[:, 0] - goal[0], xy[:, 1] - goal[1]) <= 0.2)[0]
    assert m["time"] == pytest.approx(times[first])
    assert m["min_pedestrian_distance"] is None and m["min_obstacle_distance"] is None
    short = episode_metrics([0.0, 0.1], [[0.0, 0.0], [0.0, 0.1]], None, None, Outcome.COLLISION, (0, 1))
    assert short["jerk"] == 0.0 and short["outcome"] == "collision"


def test_overlap_distance_is_clamped_at_zero():
    m = episode_metrics([0.0], [[0.0, 0.0]], [[[0.3, 0.0, 0.3, 0.0, 0.0]]], None, Outcome.COLLISION, (0, 5))
    assert m["min_pedestrian_distance"] == 0.0


def test_summarize():
    episodes = [
        {"scenario": "a", "planner": "p", "outcome": "success", "time": 10.0, "path_length": 5.0,
         "min_pedestrian_distance": None, "min_obstacle_distance": 0.5, "personal_space_time": 0.0, "jerk": 1.0},
        {"scenario": "b", "planner": "p", "outcome": "success", "time": 20.0, "path_length": 7.0,
         "min_pedestrian_distance": 0.4, "min_obstacle_distance": 0.3, "personal_space_time": 2.0, "jerk": 3.0},
        {"scenario": "c", "planner": "p", "outcome": "collision", "time": 3.0, "path_length": 1.0,
         "min_pedestrian_distance": 0.0, "min_obstacle_distance": None, "personal_space_time": 1.0, "jerk": 2.0},
        {"scenario": "d", "planner": "p", "outcome": "timeout", "time": 40.0, "path_length": 3.0,
         "min_pedestrian_distance": 0.8, "min_obstacle_distance": 0.1, "personal_space_time": 1.0, "jerk": 2.0},
        {"scenario": "a", "planner": "other", "outcome": "collision", "time": 1.0, "path_length": 1.0,
         "min_pedestrian_distance": None, "min_obstacle_distance": None, "personal_space_time": 0.0, "jerk": 0.0},
    ]
    summary = summarize(episodes, "p")
    assert list(summary) == ["p"]
    s = summary["p"]
    assert s["episodes"] == 4
    assert (s["success_rate"], s["collision_rate"], s["timeout_rate"]) == (0.5, 0.25, 0.25)
    assert s["mean_time"] == pytest.approx(15.0)
    assert s["mean_path_length"] == pytest.approx(4.0)
    assert s["mean_min_pedestrian_distance"] == pytest.approx(0.4)
    assert s["mean_min_obstacle_distance"] == pytest.approx(0.3)
    assert s["mean_personal_space_time"] == pytest.approx(1.0)
    assert s["mean_jerk"] == pytest.approx(2.0)
    empty = summarize([], "q")["q"]
    assert empty["episodes"] == 0 and empty["mean_time"] is None and empty["success_rate"] == 0.0


def test_run_episode_metrics_match_the_recorded_tracks():
    """The runner's metrics against a per-sample loop over its tracks, written independently of
    shared.metrics."""
    sc = make(time_limit=20.0, robot={"start": [0.0, 0.0], "goal": [0.0, 12.0]},
              obstacles=[{"center": [2.0, 5.0], "radius": 0.4},
                         {"center": [3.0, 2.0], "radius": 0.3, "velocity": [0.0, 0.6]}],
              pedestrians=[{"start": [0.9, 10.0], "goal": [0.9, 0.0], "speed": 1.0},
                           {"start": [-3.0, 11.0], "goal": [-3.0, 2.0], "speed": 1.2}])
    result = run_episode(sc, StraightPlanner(0.8), crowd_factory=StraightCrowd)
    assert result.outcome is Outcome.SUCCESS and result.pedestrians.shape[1] == 2
    assert result.metrics["personal_space_time"] > 0.2, "the scene must pass a pedestrian closely"
    path = personal = 0.0
    min_ped = min_obs = math.inf
    goal_time = None
    for k, t in enumerate(result.times):
        x, y = result.robot[k, :2]
        if k:
            path += math.dist((x, y), result.robot[k - 1, :2])
        gaps = [math.dist((x, y), p[:2]) - p[2] - ROBOT_RADIUS for p in result.pedestrians[k]]
        min_ped = min(min_ped, *gaps)
        min_obs = min(min_obs, *(math.dist((x, y), o[:2]) - o[2] - ROBOT_RADIUS for o in result.obstacles[k]))
        if min(gaps) < 0.5 and k + 1 < len(result.times):
            personal += result.times[k + 1] - t
        if goal_time is None and math.dist((x, y), sc.robot.goal) <= 0.2 + 1e-9:
            goal_time = t
    m = result.metrics
    assert m["outcome"] == "success" and m["time"] == pytest.approx(goal_time, abs=1e-12)
    assert m["path_length"] == pytest.approx(path, rel=1e-12)
    assert m["min_pedestrian_distance"] == pytest.approx(max(0.0, min_ped), abs=1e-12)
    assert m["min_obstacle_distance"] == pytest.approx(max(0.0, min_obs), abs=1e-12)
    assert m["personal_space_time"] == pytest.approx(personal, abs=1e-12)
