"""The classical baseline: grid A* (``astar``) on the inflated static map and the Dynamic Window
Approach (``dwa``), alone and together in closed loop."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.global_planner.astar import AStarPlanner
from services.global_planner.core import StraightPlanner, clearance
from services.global_planner.registry import make_replanner
from services.local_planner import registry as local_registry
from services.local_planner.dwa import DWAConfig, DWAPlanner
from services.stack.inprocess import run_episode
from shared.checks import view
from shared.errors import ConfigError, SocnavError
from shared.outcomes import Outcome
from shared.planning import ROBOT_RADIUS
from shared.scenarios import DEFAULT_ROOM, generate

ROOM = np.array(DEFAULT_ROOM)
START, GOAL = np.array([0.0, 0.0]), np.array([0.0, 13.0])


def plan(obstacles, start=START, goal=GOAL, room=ROOM, **options):
    return AStarPlanner(**options).plan(np.asarray(start, float), np.asarray(goal, float),
                                        np.asarray(obstacles, float).reshape(-1, 5), np.asarray(room, float))


def test_astar_goes_around_a_blocking_obstacle_with_the_robot_clear():
    obstacles = np.array([[0.1, 6.5, 0.6, 0.0, 0.0]])
    straight, _ = StraightPlanner(101).plan(START, GOAL, obstacles, ROOM)
    assert clearance(straight, obstacles, ROOM) < 0.0
    points, sigmas = plan(obstacles)
    assert points.shape == sigmas.shape == (101, 2) and not sigmas.any()
    np.testing.assert_array_equal(points[[0, -1]], [START, GOAL])
    assert clearance(points, obstacles, ROOM) >= 0.1        # the robot disc stays 0.1 m off the obstacle
    steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
    np.testing.assert_allclose(steps, steps.max(), rtol=0.02)  # even along the length (chords cut corners)
    assert steps.sum() < 13.0 * 1.05                           # shortcut: close to the straight length


def test_astar_ignores_moving_obstacles_and_passes_a_narrow_gap_without_the_margin():
    moving = [[0.0, 6.5, 0.6, 0.5, 0.0]]
    np.testing.assert_allclose(plan(moving)[0], StraightPlanner(101).plan(START, GOAL, moving, ROOM)[0])
    room = np.array([-1.0, 1.0, -1.0, 14.0])      # a 2 m corridor, 0.6 m beside the disc: under 2 (0.225 + 0.15) m
    obstacles = [[0.15, 6.5, 0.55, 0.0, 0.0]]
    points, _ = plan(obstacles, room=room)
    assert 0.0 <= clearance(points, obstacles, room) < 0.15
    assert points[:, 0].min() < -0.6


def test_astar_falls_back_to_the_straight_line_when_the_room_is_blocked():
    wall = [[x, 6.5, 0.6, 0.0, 0.0] for x in np.arange(-3.5, 4.0, 1.0)]
    points, sigmas = plan(wall)
    np.testing.assert_allclose(points, StraightPlanner(101).plan(START, GOAL, wall, ROOM)[0])
    assert not sigmas.any()
    unbounded, _ = plan([], room=[-np.inf, np.inf, -np.inf, np.inf])
    np.testing.assert_allclose(unbounded, StraightPlanner(101).plan(START, GOAL, [], ROOM)[0])


@pytest.mark.parametrize("obstacle", [(0.0, 0.45, 0.15, 0.0, 0.0), (0.0, 12.55, 0.15, 0.0, 0.0)],
                         ids=["start inside the inflation", "goal inside the inflation"])
def test_astar_joins_a_start_or_goal_inside_the_inflation_to_the_nearest_free_cell(obstacle):
    points, _ = plan([obstacle])
    np.testing.assert_array_equal(points[[0, -1]], [START, GOAL])
    assert clearance(points, [obstacle], ROOM) >= 0.0
    assert clearance(points[10:-10], [obstacle], ROOM) >= 0.15


def test_the_astar_replanner_gives_the_local_planner_its_path():
    replanner = make_replanner("astar")
    v = view(robot=START, goal=GOAL, obstacles=[(0.1, 6.5, 0.6, 0.0, 0.0)])
    assert replanner.update(v) and replanner.source == "astar"
    assert clearance(replanner.with_path(v).path, v.obstacles, ROOM) >= 0.1


def test_bad_settings_are_errors_naming_the_field():
    for options, field in (({"resolution": 0.0}, "resolution"), ({"clearance": -0.1}, "clearance"),
                           ({"points": 1}, "points")):
        with pytest.raises(ConfigError, match=field):
            AStarPlanner(**options)
    for options, field in (({"horizon": -1.0}, "horizon"), ({"samples": 1}, "samples"),
                           ({"margin": math.nan}, "margin")):
        with pytest.raises(SocnavError, match=field):
            DWAConfig(**options)


def loop(planner, obstacles, room, steps=200, dt=0.05, goal=GOAL):
    """A point-mass closed loop (the robot moves at each command); returns positions and speeds."""
    position, velocity, positions, speeds = START.copy(), np.zeros(2), [], []
    for k in range(steps):
        twist = planner.step(view(position, goal, obstacles, room=room, time=round(k * dt, 9), velocity=velocity))
        velocity = np.array([twist.vx, twist.vy])
        position = position + velocity * dt
        positions.append(position)
        speeds.append(float(np.hypot(*velocity)))
    return np.array(positions), np.array(speeds)


def test_dwa_stops_before_an_obstacle_that_blocks_the_corridor():
    room = np.array([-0.6, 0.6, -1.0, 14.0])
    obstacle = np.array([0.0, 3.0, 0.5, 0.0, 0.0])
    positions, speeds = loop(DWAPlanner(), [obstacle], room)
    gaps = np.hypot(*(positions - obstacle[:2]).T) - obstacle[2] - ROBOT_RADIUS
    assert gaps.min() >= DWAConfig().margin - 1e-9
    assert speeds.max() > 0.5 and speeds[-20:].max() < 0.05
    assert positions[:, 1].max() < 3.0


def test_dwa_slows_or_turns_for_an_obstacle_straight_ahead():
    ahead = DWAPlanner().step(view(robot=(0.0, 3.0), velocity=(0.0, 0.8), obstacles=[(0.0, 4.4, 0.4, 0.0, 0.0)]))
    free = DWAPlanner().step(view(robot=(0.0, 3.0), velocity=(0.0, 0.8)))
    assert free.vy == pytest.approx(0.8) and free.vx == pytest.approx(0.0)
    assert ahead.vy < 0.8 - 1e-3 and abs(ahead.vx) > 1e-3


def test_dwa_stays_finite_and_under_its_speed_limit_on_random_views():
    rng = np.random.default_rng(7)
    planner = DWAPlanner()
    for k in range(200):
        discs = np.column_stack([rng.uniform(-3, 3, 6), rng.uniform(0, 12, 6), rng.uniform(0.1, 0.6, 6),
                                 rng.uniform(-1.5, 1.5, 6), rng.uniform(-1.5, 1.5, 6)])
        twist = planner.step(view(robot=rng.uniform([-3, 0], [3, 12]), velocity=rng.uniform(-2, 2, 2),
                                  obstacles=discs[:3], pedestrians=discs[3:], time=0.05 * k,
                                  goal=rng.uniform([-3, 0], [3, 13])))
        assert twist.is_finite() and math.hypot(twist.vx, twist.vy) <= DWAConfig().max_speed + 1e-9


def test_dwa_follows_the_astar_path_past_a_static_obstacle_in_closed_loop():
    blocked = [s for s in generate("paper", 20, 2026)
               if clearance(np.array([s.robot.start, s.robot.goal]),
                            np.array([[*o.center, o.radius, 0.0, 0.0] for o in s.obstacles]), ROOM) < 0.0]
    scenario = blocked[0]
    result = run_episode(scenario, local_registry.make("dwa"), global_planner=make_replanner("astar"))
    assert result.outcome == Outcome.SUCCESS
    assert result.metrics["min_obstacle_distance"] > 0.05
    assert np.nanmax(np.hypot(result.twists[:, 0], result.twists[:, 1])) <= DWAConfig().max_speed + 1e-9
