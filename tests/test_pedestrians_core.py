"""Pedestrian crowd core: routes, arrival, reaction to the robot, determinism, compiled step."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.pedestrians.core import PedestrianCrowd
from services.tools.bench_growth import _crowd_of
from shared.planning import ROBOT_RADIUS
from shared.scenarios import generate, parse
from shared.sfm import DEFAULT_PARAMS

DT = 0.05
NO_OBSTACLES = np.zeros((0, 5))
FAR_ROBOT = np.array([100.0, 100.0, 0.0, 0.0, 0.0, 0.0])


def _scenario(pedestrians, obstacles=()):
    return parse({"name": "t", "robot": {"start": [0.0, 0.0], "goal": [0.0, 13.0]},
                  "pedestrians": list(pedestrians), "obstacles": list(obstacles)})[0]


def _walk(crowd, steps, robot=FAR_ROBOT, obstacles=NO_OBSTACLES, dt=DT):
    return np.array([crowd.step(dt, robot, obstacles) for _ in range(steps)])


def test_states_layout_and_empty_crowd():
    crowd = PedestrianCrowd(_scenario([{"start": [-1.0, 5.0], "goal": [1.0, 5.0], "radius": 0.25}]))
    s = crowd.states()
    assert s.shape == (1, 5) and s.dtype == np.float64
    np.testing.assert_array_equal(s, [[-1.0, 5.0, 0.25, 0.0, 0.0]])
    empty = PedestrianCrowd(_scenario([]))
    assert empty.states().shape == (0, 5)
    assert empty.step(DT, FAR_ROBOT, NO_OBSTACLES).shape == (0, 5)


def test_lone_pedestrian_relaxes_to_desired_speed_with_tau():
    crowd = PedestrianCrowd(_scenario([{"start": [-2.5, 5.0], "goal": [3.5, 5.0], "speed": 1.2}]))
    dt = 0.005
    states = _walk(crowd, round(DEFAULT_PARAMS.tau / dt), dt=dt)
    speed = math.hypot(*states[-1, 0, 3:5])
    assert speed / 1.2 == pytest.approx(1 - math.exp(-1), abs=0.01)
    states = _walk(crowd, round(2.0 / dt), dt=dt)
    assert math.hypot(*states[-1, 0, 3:5]) == pytest.approx(1.2, abs=0.02)
    assert abs(states[-1, 0, 4]) < 1e-6


def test_pedestrian_stops_at_goal_without_loop():
    crowd = PedestrianCrowd(_scenario([{"start": [-2.0, 5.0], "goal": [2.0, 5.0]}]))
    states = _walk(crowd, 200)
    final = states[-1, 0]
    assert math.hypot(final[0] - 2.0, final[1] - 5.0) < 0.6
    assert math.hypot(*final[3:5]) < 0.01
    assert crowd.arrived.tolist() == [True]
    assert np.all(np.isfinite(states))


def test_waypoints_are_followed_in_order():
    waypoints = [[-2.0, 8.0], [2.0, 8.0]]
    crowd = PedestrianCrowd(_scenario([{"start": [-2.0, 2.0], "goal": [2.0, 2.0], "waypoints": waypoints}]))
    states = _walk(crowd, 400)
    xy = states[:, 0, 0:2]
    times = []
    for point in waypoints + [[2.0, 2.0]]:
        d = np.hypot(*(xy - point).T)
        assert d.min() < DEFAULT_PARAMS.waypoint_tolerance + 0.05
        times.append(int(np.argmax(d < DEFAULT_PARAMS.waypoint_tolerance + 0.05)))
    assert times == sorted(times)
    assert crowd.arrived.tolist() == [True]


def test_loop_returns_to_start_and_keeps_walking():
    crowd = PedestrianCrowd(_scenario([{"start": [-2.0, 5.0], "goal": [2.0, 5.0], "loop": True}]))
    xy = _walk(crowd, 600)[:, 0, 0:2]
    near_goal = np.hypot(*(xy - [2.0, 5.0]).T) < 0.35
    near_start = np.hypot(*(xy - [-2.0, 5.0]).T) < 0.35
    first_goal = int(np.argmax(near_goal))
    assert near_goal.any() and near_start[first_goal:].any()
    back_at_start = first_goal + int(np.argmax(near_start[first_goal:]))
    assert near_goal[back_at_start:].any()
    assert crowd.arrived.tolist() == [False]


def test_pedestrian_reacts_to_the_robot():
    """Walking straight at a standing robot it deviates; without the robot it would not."""
    spec = [{"start": [0.05, 10.0], "goal": [0.05, 1.0]}]
    robot = np.array([0.0, 5.0, 0.0, 0.0, 0.0, 0.0])
    with_robot = _walk(PedestrianCrowd(_scenario(spec)), 160, robot=robot)[:, 0]
    without = _walk(PedestrianCrowd(_scenario(spec)), 160, robot=None)[:, 0]
    assert np.max(np.abs(without[:, 0] - 0.05)) < 1e-4
    assert np.max(np.abs(with_robot[:, 0] - 0.05)) > 0.2
    gap = np.hypot(with_robot[:, 0] - 0.0, with_robot[:, 1] - 5.0) - 0.3 - ROBOT_RADIUS
    assert gap.min() > 0.0
    assert with_robot[-1, 1] < 3.0


def test_a_pedestrian_blind_to_the_robot_walks_through_it_unperturbed():
    """sees_robot false: no force from the robot (both paths), so it walks the robot's spot; a seeing one deviates."""
    robot = np.array([0.0, 5.0, 0.0, 0.0, 0.0, 0.0])
    for compiled in (True, False):
        blind, seeing = (PedestrianCrowd(_scenario([{"start": [0.05, 10.0], "goal": [0.05, 1.0], "sees_robot": sees}]),
                                         kernel=compiled) for sees in (False, True))
        alone = PedestrianCrowd(_scenario([{"start": [0.05, 10.0], "goal": [0.05, 1.0]}]), kernel=compiled)
        blind_xy, seeing_xy = _walk(blind, 160, robot=robot)[:, 0], _walk(seeing, 160, robot=robot)[:, 0]
        np.testing.assert_array_equal(blind_xy, _walk(alone, 160, robot=None)[:, 0])
        assert np.hypot(blind_xy[:, 0] - 0.0, blind_xy[:, 1] - 5.0).min() < 0.1
        assert np.max(np.abs(seeing_xy[:, 0] - 0.05)) > 0.2


def test_pedestrians_avoid_each_other_and_obstacles_and_walls():
    spec = [{"start": [-3.0, 5.0], "goal": [3.0, 5.05]}, {"start": [3.0, 5.0], "goal": [-3.0, 4.95]},
            {"start": [-3.5, 9.0], "goal": [3.5, 9.0]}, {"start": [0.0, 13.5], "goal": [0.0, 11.0]}]
    obstacles = np.array([[0.0, 9.0, 0.4, 0.0, 0.0]])
    crowd = PedestrianCrowd(_scenario(spec, [{"center": [0.0, 9.0], "radius": 0.4}]))
    states = _walk(crowd, 300, obstacles=obstacles)
    xy = states[:, :, 0:2]
    pair = np.hypot(*(xy[:, 0] - xy[:, 1]).T)
    assert pair.min() > 0.6
    assert np.hypot(*(xy[:, 2] - [0.0, 9.0]).T).min() > 0.4 + 0.15
    assert np.all(xy[..., 0] > -4.0) and np.all(xy[..., 0] < 4.0)
    assert np.all(xy[..., 1] > -1.0) and np.all(xy[..., 1] < 14.0)


def test_speed_never_exceeds_cap():
    scenario = generate("crowd", 1, 5)[0]
    crowd = PedestrianCrowd(scenario)
    robot = np.array([0.0, 6.0, 0.0, 0.0, 0.0, 0.0])
    states = _walk(crowd, 400, robot=robot)
    speeds = np.hypot(states[..., 3], states[..., 4])
    caps = DEFAULT_PARAMS.max_speed_factor * np.array([p.speed for p in scenario.pedestrians])
    assert np.all(speeds <= caps + 1e-9)
    assert np.all(np.isfinite(states))


def test_coincident_pedestrians_and_robot_stay_finite():
    spec = [{"start": [1.0, 5.0], "goal": [1.0, 5.0 + 0.1]}, {"start": [1.0, 5.0], "goal": [2.0, 5.0]}]
    crowd = PedestrianCrowd(_scenario(spec))
    robot = np.array([1.0, 5.0, 0.0, 0.0, 0.0, 0.0])
    states = _walk(crowd, 20, robot=robot, obstacles=np.array([[1.0, 5.0, 0.3, 0.0, 0.0]]))
    assert np.all(np.isfinite(states))
    assert states[-1, 0, 0] != states[-1, 1, 0]


def test_determinism_bit_identical():
    scenario = generate("crowd", 1, 11)[0]
    runs = []
    for _ in range(2):
        crowd = PedestrianCrowd(scenario)
        robot = np.array([0.0, 0.0, 0.0, 0.0, 0.6, 0.0])
        out = []
        for k in range(300):
            robot[1] = 0.03 * k
            out.append(crowd.step(DT, robot, np.array([[0.5, 6.0, 0.4, 0.1, 0.0]])))
        runs.append(np.array(out))
    assert runs[0].tobytes() == runs[1].tobytes()


def test_parity_crowd_numpy_reference_vs_numba_kernel():
    """services.pedestrians.kernel against the numpy path: routes, arrival, loops, robot, obstacles."""
    suite = generate("crowd", 6, 3) + generate("crowd-blind", 2, 5) + [_scenario(
        [{"start": [-3.0, 2.0], "goal": [3.0, 2.0], "speed": 1.3, "loop": True},
         {"start": [3.0, 2.2], "goal": [-3.0, 2.1], "speed": 1.0, "waypoints": [[0.0, 4.0]],
          "sees_robot": False},
         {"start": [0.0, 6.0], "goal": [0.0, 6.05], "speed": 1.0}],
        [{"center": [0.2, 2.5], "radius": 0.4}, {"center": [1.5, 5.0], "radius": 0.3, "velocity": [0.3, 0.0]}])]
    for scenario in suite:
        compiled, reference = PedestrianCrowd(scenario), PedestrianCrowd(scenario, kernel=False)
        assert compiled.kernel and not reference.kernel
        obstacles = np.array([(*o.center, o.radius, *o.velocity) for o in scenario.obstacles]).reshape(-1, 5)
        robot = np.array([*scenario.robot.start, 0.0, 0.1, 0.6, 0.0])
        for k in range(600):
            robot[:2] += robot[3:5] * DT
            without_robot = k % 50 == 49
            here = compiled.step(DT, None if without_robot else robot, obstacles if k % 7 else None)
            there = reference.step(DT, None if without_robot else robot, obstacles if k % 7 else None)
            np.testing.assert_allclose(here, there, rtol=0, atol=1e-12)
            assert here is not compiled._states  # callers may keep what step returns
        assert (compiled.arrived == reference.arrived).all() and (compiled.targets == reference.targets).all()


def test_nearest_others_is_exactly_a_sort_of_every_distance():
    """The grid search against sorting all distances (the numpy reference): spread and collinear
    points, coincident ones, and grids full of exact ties (resolved to the lower index)."""
    from services.pedestrians.core import nearest_mask
    from services.pedestrians.kernel import nearest_others

    rng = np.random.default_rng(5)
    for trial in range(300):
        m = int(rng.integers(2, 90))
        count = int(rng.integers(1, m))
        z = rng.normal(size=m) * rng.uniform(0.01, 10.0) + 1j * rng.normal(size=m) * rng.uniform(0.0, 10.0)
        if trial % 3 == 0:
            z = np.round(z, 1)  # ties and coincident points
        out = np.empty((m, count), np.int64)
        nearest_others(np.ascontiguousarray(z), count, out)
        expected = np.array([np.flatnonzero(row) for row in nearest_mask(z, count, m)])
        np.testing.assert_array_equal(out, expected, err_msg=f"trial {trial}: {m} points, {count} nearest")


def test_a_crowd_of_at_most_neighbours_plus_one_is_every_pair_bit_for_bit():
    """The cap acts only beyond NEIGHBOURS + 1 pedestrians: up to that, the capped crowd is the
    all-pairs crowd exactly (every scenario family's crowd is smaller)."""
    from services.pedestrians.core import NEIGHBOURS

    scenario = _crowd_of(NEIGHBOURS + 1, 2)
    capped, every_pair = PedestrianCrowd(scenario), PedestrianCrowd(scenario, neighbours=None)
    robot = np.array([0.0, -0.5, 0.0, 0.0, 0.0, 0.0])
    obstacles = np.array([[2.5, -0.3, 0.3, 0.0, 0.0]])
    for _ in range(300):
        assert capped.step(DT, robot, obstacles).tobytes() == every_pair.step(DT, robot, obstacles).tobytes()


def test_capped_kernel_matches_the_capped_numpy_reference_and_differs_from_every_pair():
    """Forty walkers (the cap binds): the compiled grid path against the numpy path that masks all but
    its NEIGHBOURS nearest, within 1e-9 over 400 ticks (the jam amplifies the last-bit differences of
    ``exp`` and of the sums' order; a different choice of neighbours would differ by far more);
    the all-pairs crowd walks measurably apart."""
    scenario = _crowd_of(40, 3)
    compiled, reference = PedestrianCrowd(scenario), PedestrianCrowd(scenario, kernel=False)
    every_pair = PedestrianCrowd(scenario, neighbours=None)
    robot = np.array([0.0, -0.5, 0.0, 0.0, 0.3, 0.0])
    obstacles = np.array([[2.5, -0.3, 0.3, 0.0, 0.0]])
    for k in range(400):
        robot[1] += 0.3 * DT
        here, there = compiled.step(DT, robot, obstacles), reference.step(DT, robot, obstacles)
        np.testing.assert_allclose(here, there, rtol=0, atol=1e-9, err_msg=f"tick {k}")
        apart = np.abs(every_pair.step(DT, robot, obstacles)[:, :2] - here[:, :2]).max()
    assert apart > 1e-3


@pytest.mark.parametrize("neighbours", [-1, 2.5, True, "10"])
def test_neighbours_must_be_a_whole_number(neighbours):
    with pytest.raises(ValueError, match="neighbours"):
        PedestrianCrowd(_crowd_of(3, 0), neighbours=neighbours)
