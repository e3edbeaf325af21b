"""The velocity-obstacle crowd expert ``vo``: exact collision times, avoidance, limits."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.local_planner.vo import VOConfig, VOPlanner, disc_collision_times, first_contact_times
from services.stack.inprocess import run_episode
from shared import scenarios
from shared.errors import ConfigError
from shared.planning import ROBOT_RADIUS, WorldView

ROOM = np.array([-6.0, 6.0, -6.0, 6.0])


def _view(time, robot, pedestrians=(), obstacles=(), goal=(0.0, 4.0)) -> WorldView:
    return WorldView(time=time, robot=np.asarray(robot, dtype=float), goal=np.asarray(goal, dtype=float),
                     obstacles=np.asarray(obstacles, dtype=float).reshape(-1, 5),
                     pedestrians=np.asarray(pedestrians, dtype=float).reshape(-1, 5), room=ROOM)


def test_the_compiled_first_contact_times_are_the_numpy_minimum_bit_for_bit():
    """services.local_planner.vo_kernel against ``disc_collision_times(...).min(axis=1)``: random scenes,
    standing candidates, a disc moving with a candidate (no relative motion), an overlap, a NaN disc."""
    rng = np.random.default_rng(11)
    for trial in range(400):
        count, discs_count = int(rng.integers(1, 250)), int(rng.integers(1, 60))
        candidates = rng.uniform(-1.2, 1.2, (count, 2))
        candidates[rng.random(count) < 0.05] = 0.0
        discs = np.column_stack([rng.uniform(-3, 3, (discs_count, 2)), rng.uniform(0.05, 0.5, discs_count),
                                 rng.uniform(-1.3, 1.3, (discs_count, 2))])
        if trial % 5 == 0:
            discs[:, 3:5] = candidates[0]
        position = rng.uniform(-1.0, 1.0, 2)
        reach = ROBOT_RADIUS + np.where(rng.random(discs_count) < 0.3, 0.05, 0.1)
        reference = disc_collision_times(position, candidates, discs, reach).min(axis=1)
        assert np.array_equal(first_contact_times(position, candidates, discs, reach), reference), trial
    discs = np.array([[0.5, 0.0, 0.3, 0.0, 0.0], [np.nan, 0.0, 0.3, 0.0, 0.0]])
    candidates = np.array([[1.0, 0.0], [0.0, 1.0]])
    reference = disc_collision_times(np.zeros(2), candidates, discs, np.full(2, 0.3)).min(axis=1)
    assert np.array_equal(first_contact_times(np.zeros(2), candidates, discs, np.full(2, 0.3)), reference)
    assert reference[0] == 0.0 and math.isinf(reference[1]), "overlapping and closing; clear of both"


def test_collision_times_are_the_first_contact_of_the_linear_motions():
    rng = np.random.default_rng(5)
    position = np.array([0.3, -0.2])
    candidates = rng.uniform(-1.0, 1.0, (40, 2))
    discs = np.column_stack([rng.uniform(-3, 3, (25, 2)), rng.uniform(0.1, 0.5, 25), rng.uniform(-1, 1, (25, 2))])
    times = disc_collision_times(position, candidates, discs, 0.2)
    grid = np.linspace(0.0, 20.0, 20001)
    for i in range(len(candidates)):
        for j in range(len(discs)):
            gap = np.hypot(*((position - discs[j, :2])[:, None]
                             + (candidates[i] - discs[j, 3:5])[:, None] * grid)) - 0.2 - discs[j, 2]
            touching = np.flatnonzero(gap <= 0.0)
            if gap[0] <= 0.0:
                assert times[i, j] == 0.0 or (math.isinf(times[i, j]) and gap[1] > gap[0])
            elif len(touching):
                assert abs(times[i, j] - grid[touching[0]]) <= 2e-3
            else:
                assert math.isinf(times[i, j]) or times[i, j] > 19.99


def _roll(planner, pedestrians, ticks=300, dt=0.05, goal=(0.0, 4.0)):
    """Kinematic rollout: the robot takes the command, pedestrians keep their velocities."""
    robot = np.array([0.0, -4.0, math.pi / 2, 0.0, 0.0, 0.0])
    peds = np.asarray(pedestrians, dtype=float).reshape(-1, 5).copy()
    planner.reset()
    closest = math.inf
    for k in range(ticks):
        twist = planner.step(_view(k * dt, robot, peds, goal=goal))
        assert twist.is_finite() and math.hypot(twist.vx, twist.vy) <= planner.max_speed + 1e-9
        robot[3:5] = (twist.vx, twist.vy)
        robot[:2] += robot[3:5] * dt
        peds[:, :2] += peds[:, 3:5] * dt
        gaps = np.hypot(*(peds[:, :2] - robot[:2]).T) - peds[:, 2] - ROBOT_RADIUS
        closest = min(closest, float(gaps.min()))
    return robot, closest


def test_it_gets_out_of_the_way_of_a_walker_who_does_not_see_it():
    head_on = [(0.0, 2.0, 0.3, 0.0, -1.0)]
    crossing = [(-3.5, -1.0, 0.3, 1.0, 0.0)]
    for walkers in (head_on, crossing, head_on + crossing):
        robot, closest = _roll(VOPlanner(), walkers)
        assert closest > 0.05, walkers
        assert math.hypot(robot[0], robot[1] - 4.0) < 0.5


def test_it_drives_straight_when_nobody_is_near():
    planner = VOPlanner()
    twist = planner.step(_view(0.0, [0.0, -4.0, 0.0, 1.0, 0.0, 0.0]))
    assert twist.vx < 1.0 and twist.vy > 0.0
    robot, _ = _roll(VOPlanner(), [(5.0, 5.0, 0.3, 0.0, 0.0)])
    assert math.hypot(robot[0], robot[1] - 4.0) < 0.3


def test_a_person_standing_on_the_way_is_walked_round_not_waited_for():
    robot, closest = _roll(VOPlanner(), [(0.0, 0.0, 0.3, 0.0, 0.0)])
    assert closest > 0.0 and math.hypot(robot[0], robot[1] - 4.0) < 0.3
    planner = VOPlanner()
    wish = planner.preferred(np.array([0.0, -4.0]), np.array([0.0, 4.0]), None,
                             _view(0.0, [0.0, -4.0, 0.0, 0.0, 0.0, 0.0], [(0.0, -2.0, 0.3, 0.0, 0.0)]))
    assert abs(wish[0]) > 0.1, "the wish turns to graze the standing person"
    walking = planner.preferred(np.array([0.0, -4.0]), np.array([0.0, 4.0]), None,
                                _view(0.0, [0.0, -4.0, 0.0, 0.0, 0.0, 0.0], [(0.0, -2.0, 0.3, 0.0, -1.0)]))
    assert walking[0] == 0.0, "a walking person is left to the velocity obstacles"


def test_people_standing_round_the_goal_do_not_keep_the_robot_off_it():
    ring = [(0.7 * math.cos(a), 4.0 + 0.7 * math.sin(a), 0.3, 0.0, 0.0) for a in (0.0, 2.1, 4.2)]
    robot, closest = _roll(VOPlanner(), ring, ticks=600)
    assert closest > 0.0 and math.hypot(robot[0], robot[1] - 4.0) < 0.2


def _cup():
    """People standing in a U round the robot's start, closed towards its goal: the way out is back."""
    bottom = [(x, -2.0, 0.3, 0.0, 0.0) for x in np.arange(-1.95, 1.96, 0.65)]
    sides = [(side, y, 0.3, 0.0, 0.0) for side in (-2.3, 2.3) for y in np.arange(-2.0, -4.0, -0.65)]
    return bottom + sides


def test_people_standing_in_a_cup_are_left_by_its_opening():
    """Turning round the nearest standing blocker keeps the robot in the cup; the route round all of
    them leads out by the opening behind it and round to the goal."""
    robot, closest = _roll(VOPlanner(), _cup(), ticks=600)
    assert math.hypot(robot[0], robot[1] - 4.0) < 0.2 and closest > 0.0
    robot, _ = _roll(VOPlanner(route_sides=0), _cup(), ticks=600)
    assert math.hypot(robot[0], robot[1] - 4.0) > 5.0


def test_the_route_is_asked_only_among_standing_people_blocking_the_line():
    planner = VOPlanner()
    inside = [0.0, -4.0, math.pi / 2, 0.0, 0.0, 0.0]
    assert planner.route_round_standing(np.array([0.0, -4.0]), np.array([0.0, 4.0]), _view(0.0, inside, _cup())) is not None
    walking = [(x, y, r, 0.0, -0.5) for x, y, r, _, _ in _cup()]
    assert planner.route_round_standing(np.array([0.0, -4.0]), np.array([0.0, 4.0]), _view(0.0, inside, walking)) is None
    aside = [(3.0, 0.0, 0.3, 0.0, 0.0)]
    assert planner.route_round_standing(np.array([0.0, -4.0]), np.array([0.0, 4.0]), _view(0.0, inside, aside)) is None
    obstacles_only = _view(0.0, inside, (), obstacles=[(0.0, 0.0, 0.4, 0.0, 0.0)])
    assert planner.route_round_standing(np.array([0.0, -4.0]), np.array([0.0, 4.0]), obstacles_only) is None


def test_the_route_goes_round_the_nearest_standing_discs_only(monkeypatch):
    """A view at the schema's limit (256 people standing) routes round the nearest ROUTE_MAX_DISCS,
    so the search stays bounded, and the step still answers."""
    from services.local_planner import vo
    rng = np.random.default_rng(3)
    crowd = np.column_stack([rng.uniform(-5.5, 5.5, (256, 2)), np.full(256, 0.3), np.zeros((256, 2))])
    crowd[0, :2] = (0.0, -2.0)
    robot = [0.0, -4.0, 0.0, 0.0, 0.0, 0.0]
    nearest = np.argsort(np.hypot(crowd[:, 0], crowd[:, 1] + 4.0), kind="stable")[:vo.ROUTE_MAX_DISCS]
    seen = []
    monkeypatch.setattr(vo, "first_waypoint", lambda start, goal, centres, *rest: seen.append(centres) or None)
    vo.VOPlanner().route_round_standing(np.array([0.0, -4.0]), np.array([0.0, 4.0]), _view(0.0, robot, crowd))
    assert len(seen) == 1 and np.array_equal(seen[0], crowd[nearest, :2])
    monkeypatch.undo()
    assert vo.VOPlanner().step(_view(0.0, robot, crowd)).is_finite()


def test_a_goal_someone_stands_next_to_is_aimed_at_beside_them():
    """A person 0.45 m from the goal leaves no room for the robot on it; the planner aims at the
    nearest clear point inside the goal tolerance instead and arrives there."""
    person = [(0.0, 4.45, 0.3, 0.0, 0.0)]
    planner = VOPlanner()
    aim = planner.reachable_goal(np.array([0.0, 4.0]), _view(0.0, [0.0, 0.0, 0.0, 0.0, 0.0, 0.0], person))
    assert 0.0 < 4.0 - aim[1] <= 0.15 and abs(aim[0]) < 1e-9
    assert math.hypot(aim[0], aim[1] - 4.45) >= 0.3 + ROBOT_RADIUS + planner.config.standing_margin
    free = planner.reachable_goal(np.array([0.0, 4.0]), _view(0.0, [0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [(2.0, 4.0, 0.3, 0.0, 0.0)]))
    assert np.array_equal(free, [0.0, 4.0])
    walled = [(0.0, 4.0 + dy, 0.3, 0.0, 0.0) for dy in (-0.3, 0.3)]
    assert np.array_equal(planner.reachable_goal(np.array([0.0, 4.0]), _view(0.0, [0.0, 0.0, 0.0, 0.0, 0.0, 0.0], walled)),
                          [0.0, 4.0])
    robot, closest = _roll(planner, person, ticks=300)
    assert math.hypot(robot[0], robot[1] - 4.0) < 0.2 and closest > 0.0


def test_the_acceleration_limit_is_per_second_at_any_control_period():
    for dt in (0.05, 0.25):
        planner = VOPlanner(max_accel=2.0)
        planner.step(_view(0.0, [0.0, -4.0, 0.0, 0.0, 0.0, 0.0]))
        twist = planner.step(_view(dt, [0.0, -4.0, 0.0, 0.0, 0.0, 0.0]))
        assert math.hypot(twist.vx, twist.vy) == pytest.approx(min(1.0, 2.0 * dt))
    assert math.hypot(*VOPlanner().preferred(np.zeros(2), np.array([0.0, 4.0]), None)) == VOConfig().max_speed


def test_bad_settings_name_the_field():
    for sides in (1, 2, -1, 2.5):
        with pytest.raises(ConfigError, match="route_sides"):
            VOConfig(route_sides=sides)
    with pytest.raises(ConfigError, match="horizon"):
        VOPlanner(horizon=-1.0)
    with pytest.raises(ConfigError, match="headings"):
        VOPlanner(headings=0)


@pytest.mark.parametrize("family", ["crowd", "multi"])
def test_episodes_of_the_families_succeed(family):
    for scenario in scenarios.generate(family, 3, 17):
        assert run_episode(scenario, VOPlanner()).outcome.value == "success", scenario.name
