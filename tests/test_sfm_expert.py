"""SFM expert planner, checked in a point-mass kinematic loop (no simulator needed).

The loop integrates the commanded world-frame velocity with dt = 0.05 s for up to 40 s; success is
the robot centre within 0.2 m of the goal, collision any overlap of the robot disc with an obstacle
or pedestrian disc or a wall.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from services.local_planner.expert.scalar import EXPERT_PARAMS, SFMExpert
from services.pedestrians.core import PedestrianCrowd
from shared.planning import ROBOT_RADIUS, Twist, WorldView
from shared.scenarios import Scenario, generate, parse

DT = 0.05
GOAL_TOLERANCE = 0.2


def _room(scenario: Scenario) -> np.ndarray:
    r = scenario.room
    return np.array([r.x_min, r.x_max, r.y_min, r.y_max])


def rollout(scenario: Scenario, planner: SFMExpert, time_limit: float = 40.0, path=None):
    """Run one episode; returns (outcome, time, robot trajectory (T, 2), commands (T, 2))."""
    room = _room(scenario)
    obstacles = np.array([[*o.center, o.radius, *o.velocity] for o in scenario.obstacles],
                         dtype=float).reshape(-1, 5)
    crowd = PedestrianCrowd(scenario)
    robot = np.array([*scenario.robot.start, 0.0, 0.0, 0.0, 0.0])
    goal = np.array(scenario.robot.goal, dtype=float)
    planner.reset()
    trajectory, commands = [robot[0:2].copy()], []
    for k in range(int(round(time_limit / DT))):
        view = WorldView(time=k * DT, robot=robot.copy(), goal=goal, obstacles=obstacles.copy(),
                         pedestrians=crowd.states(), room=room, path=path)
        twist = planner.step(view)
        assert isinstance(twist, Twist) and twist.is_finite() and twist.omega == 0.0
        crowd.step(DT, robot, obstacles)
        robot[3:5] = (twist.vx, twist.vy)
        robot[0:2] += robot[3:5] * DT
        trajectory.append(robot[0:2].copy())
        commands.append(robot[3:5].copy())
        if len(obstacles):
            gap = np.hypot(*(obstacles[:, 0:2] - robot[0:2]).T) - obstacles[:, 2] - ROBOT_RADIUS
            if gap.min() <= 0.0:
                return "collision", k * DT, np.array(trajectory), np.array(commands)
        peds = crowd.states()
        if len(peds):
            gap = np.hypot(*(peds[:, 0:2] - robot[0:2]).T) - peds[:, 2] - ROBOT_RADIUS
            if gap.min() <= 0.0:
                return "collision", k * DT, np.array(trajectory), np.array(commands)
        x, y = robot[0:2]
        if (x - ROBOT_RADIUS <= room[0] or x + ROBOT_RADIUS >= room[1]
                or y - ROBOT_RADIUS <= room[2] or y + ROBOT_RADIUS >= room[3]):
            return "collision", k * DT, np.array(trajectory), np.array(commands)
        if math.hypot(*(robot[0:2] - goal)) < GOAL_TOLERANCE:
            return "success", k * DT, np.array(trajectory), np.array(commands)
    return "timeout", time_limit, np.array(trajectory), np.array(commands)


def _one(start, goal, obstacles=(), pedestrians=()):
    return parse({"name": "t", "robot": {"start": list(start), "goal": list(goal)},
                  "obstacles": [{"center": list(c), "radius": r} for c, r in obstacles],
                  "pedestrians": list(pedestrians)})[0]


def _family_outcomes(family: str, count: int, seed: int):
    planner = SFMExpert()
    return [rollout(s, planner)[0] for s in generate(family, count, seed)]


def test_planner_interface():
    planner = SFMExpert(max_speed=0.6, max_accel=1.0, dt_control=0.1)
    assert planner.name == "sfm"
    assert planner.max_speed == 0.6 and planner.max_accel == 1.0
    assert planner.config.dt_control == 0.1
    planner.reset()
    with pytest.raises(TypeError):
        SFMExpert(no_such_setting=1.0)


def test_drives_to_goal_in_an_empty_room_and_stops_there():
    scenario = _one((0.0, 0.0), (1.0, 8.0))
    planner = SFMExpert()
    outcome, _, trajectory, commands = rollout(scenario, planner)
    assert outcome == "success"
    speeds = np.hypot(*commands.T)
    assert speeds.max() <= planner.max_speed + 1e-9
    assert speeds.max() > 0.95 * planner.max_speed
    accel = np.hypot(*np.diff(np.vstack(([0.0, 0.0], commands)), axis=0).T) / DT
    assert accel.max() <= planner.max_accel + 1e-6
    robot = np.array([*trajectory[-1], 0.0, *commands[-1], 0.0])
    for _ in range(200):
        view = WorldView(time=0.0, robot=robot.copy(), goal=np.array([1.0, 8.0]),
                         obstacles=np.zeros((0, 5)), pedestrians=np.zeros((0, 5)), room=_room(scenario))
        twist = planner.step(view)
        robot[3:5] = (twist.vx, twist.vy)
        robot[0:2] += robot[3:5] * DT
    assert math.hypot(robot[0] - 1.0, robot[1] - 8.0) < GOAL_TOLERANCE
    assert math.hypot(*robot[3:5]) < 0.02


def test_goal_in_a_corner_is_reached_despite_wall_repulsion():
    outcome, *_ = rollout(_one((-3.0, 0.0), (3.0, 13.0)), SFMExpert())
    assert outcome == "success"


@pytest.mark.parametrize("offset", [0.0, 1e-3, -1e-3])
def test_obstacle_exactly_ahead_is_passed_not_a_local_minimum(offset):
    """Straight behind a disc on the start-goal line pure radial repulsion stalls; side-stepping must not."""
    scenario = _one((0.0, 0.0), (0.0, 13.0), obstacles=[((offset, 6.0), 0.5)])
    outcome, _, trajectory, _ = rollout(scenario, SFMExpert())
    assert outcome == "success"
    gap = np.hypot(trajectory[:, 0] - offset, trajectory[:, 1] - 6.0) - 0.5 - ROBOT_RADIUS
    assert gap.min() > 0.1


@pytest.mark.parametrize("offset, side", [(0.2, -1.0), (-0.2, 1.0)])
def test_side_follows_the_lateral_offset(offset, side):
    """Heading +y, an obstacle right of the line (+x) is passed on the left (-x), and vice versa."""
    scenario = _one((0.0, 0.0), (0.0, 13.0), obstacles=[((offset, 6.0), 0.4)])
    outcome, _, trajectory, _ = rollout(scenario, SFMExpert())
    assert outcome == "success"
    beside = trajectory[np.argmin(np.abs(trajectory[:, 1] - 6.0)), 0]
    assert np.sign(beside - offset) == side


def test_side_blocked_by_a_wall_is_avoided():
    """Obstacle offset towards the wall but too close to it to pass there: go round the open side."""
    scenario = _one((-3.0, 0.0), (-3.0, 13.0), obstacles=[((-3.1, 6.0), 0.45)])
    outcome, _, trajectory, _ = rollout(scenario, SFMExpert())
    assert outcome == "success"
    assert trajectory[np.argmin(np.abs(trajectory[:, 1] - 6.0)), 0] > -3.1


def test_robot_on_goal_or_on_obstacle_centre_gives_finite_command():
    planner = SFMExpert()
    for robot_xy, goal in (((1.0, 1.0), (1.0, 1.0)), ((0.0, 5.0), (0.0, 10.0))):
        view = WorldView(time=0.0, robot=np.array([*robot_xy, 0.0, 0.0, 0.0, 0.0]), goal=np.array(goal),
                         obstacles=np.array([[0.0, 5.0, 0.4, 0.0, 0.0]]),
                         pedestrians=np.array([[*robot_xy, 0.3, 0.0, 0.0]]),
                         room=np.array([-np.inf, np.inf, -np.inf, np.inf]))
        assert planner.step(view).is_finite()


def test_follows_a_global_path_through_a_detour_point():
    path = np.array([[0.0, 0.0], [2.5, 3.0], [2.5, 6.0], [0.0, 9.0], [0.0, 12.0]])
    scenario = _one((0.0, 0.0), (0.0, 12.0))
    outcome, _, trajectory, _ = rollout(scenario, SFMExpert(), path=path)
    assert outcome == "success"
    assert trajectory[:, 0].max() > 2.0
    _, _, straight, _ = rollout(scenario, SFMExpert())
    assert np.abs(straight[:, 0]).max() < 0.05


def test_deterministic_without_noise_and_seeded_with_noise():
    scenario = generate("paper", 1, 3)[0]
    a = rollout(scenario, SFMExpert())[2]
    b = rollout(scenario, SFMExpert())[2]
    assert a.tobytes() == b.tobytes()
    c = rollout(scenario, SFMExpert(noise_std=0.2, seed=5))[2]
    d = rollout(scenario, SFMExpert(noise_std=0.2, seed=5))[2]
    e = rollout(scenario, SFMExpert(noise_std=0.2, seed=6))[2]
    assert c.tobytes() == d.tobytes()
    assert c.shape != e.shape or c.tobytes() != e.tobytes()


def test_noise_makes_a_symmetric_scene_two_modal():
    scenario = _one((0.0, 0.0), (0.0, 13.0), obstacles=[((0.0, 6.0), 0.45)])
    sides = []
    for seed in range(12):
        outcome, _, trajectory, _ = rollout(scenario, SFMExpert(noise_std=0.15, seed=seed))
        assert outcome == "success"
        sides.append(np.sign(trajectory[np.argmin(np.abs(trajectory[:, 1] - 6.0)), 0]))
    assert 1.0 in sides and -1.0 in sides


def test_paper_family_fast():
    outcomes = _family_outcomes("paper", 20, 2024)
    assert outcomes.count("collision") == 0
    assert outcomes.count("success") >= 19


def test_crossing_pedestrians_fast():
    outcomes = _family_outcomes("crowd", 10, 2024)
    assert outcomes.count("success") >= 9


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_paper_family_200(seed):
    """Acceptance figure: >= 98 % success and no collision over 200 paper scenarios."""
    outcomes = _family_outcomes("paper", 200, seed)
    assert outcomes.count("collision") == 0
    assert outcomes.count("success") >= 196


@pytest.mark.slow
def test_crowd_family_100():
    outcomes = _family_outcomes("crowd", 100, 0)
    assert outcomes.count("success") >= 95


def test_the_compiled_pedestrian_term_equals_the_python_reference():
    """services.local_planner.expert.kernel against the scalar loop, coincident agents included."""
    rng = np.random.default_rng(5)
    for fov_lambda in (None, 0.3):
        expert = SFMExpert(replace(EXPERT_PARAMS, fov_lambda=fov_lambda))
        for trial in range(3000):
            m = int(rng.integers(1, 12))
            peds = np.column_stack([rng.uniform(-3, 3, (m, 2)), rng.uniform(0.2, 0.4, m), rng.normal(0, 1, (m, 2))])
            z = complex(*rng.uniform(-0.5, 0.5, 2))
            if trial % 50 == 0:
                peds[0] = (z.real, z.imag, 0.3, 0.0, 0.0)
            v, angle = complex(*rng.normal(0, 0.5, 2)), rng.uniform(-3, 3)
            e_conj = complex(math.cos(angle), -math.sin(angle))
            factor, force = expert._pedestrians(z, v, e_conj, np.ascontiguousarray(peds))
            want_factor, want_force = expert._pedestrians_reference(z, v, e_conj, peds.tolist())
            assert factor == pytest.approx(want_factor, abs=1e-12)
            if math.isfinite(abs(want_force)):
                assert abs(force - want_force) <= 1e-12 * max(1.0, abs(want_force))
            else:
                assert not math.isfinite(abs(force))


def _commands_at(planner: SFMExpert, times) -> np.ndarray:
    """Commands of a closed loop in an empty room (the robot moves at the last command) at ``times``."""
    planner.reset()
    velocity, out = np.zeros(2), []
    for t in times:
        view = WorldView(time=t, robot=np.array([0.0, 0.0, 0.0, *velocity, 0.0]), goal=np.array([0.0, 10.0]),
                         obstacles=np.zeros((0, 5)), pedestrians=np.zeros((0, 5)),
                         room=np.array([-4.0, 4.0, -1.0, 14.0]))
        twist = planner.step(view)
        velocity = np.array([twist.vx, twist.vy])
        out.append(velocity)
    return np.array(out)


@pytest.mark.parametrize("hz", [20, 10, 4])
def test_the_control_period_comes_from_the_view_time_stamps(hz):
    """Stepped at k / hz, the expert integrates bit for bit as one whose every step uses
    dt_control = 1 / hz (a view that does not advance in time uses dt_control): measured periods are
    rounded to the nanosecond, so k dt - (k - 1) dt gives back dt exactly."""
    dt = 1.0 / hz
    measured = _commands_at(SFMExpert(dt_control=dt), [k * dt for k in range(400)])
    told = _commands_at(SFMExpert(dt_control=dt), [0.0] * 400)
    assert np.array_equal(measured, told)


def test_the_period_changes_the_integration():
    at_20hz = _commands_at(SFMExpert(), [0.05 * k for k in range(3)])
    at_4hz = _commands_at(SFMExpert(), [0.25 * k for k in range(3)])
    assert np.array_equal(at_20hz[0], at_4hz[0])                    # first step: dt_control
    assert np.hypot(*at_4hz[1]) > 2 * np.hypot(*at_20hz[1])         # then 0.25 s of acceleration, not 0.05 s
