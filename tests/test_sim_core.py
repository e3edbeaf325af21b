"""Simulator core: state and API, outcomes, exact contact detection, pedestrians, determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.sim.core import Simulator, closest_sq
from shared.outcomes import Outcome
from shared.planning import ROBOT_RADIUS, WorldView
from shared.scenarios import parse


def scenario(**fields):
    body = {"name": "t", "time_limit": 20.0, "robot": {"start": [0.0, 0.0], "goal": [0.0, 10.0]}}
    body.update(fields)
    return parse(body)[0]


def drive(sim: Simulator, command, ticks: int) -> None:
    for _ in range(ticks):
        sim.step(command)


def test_initial_state_and_shapes():
    sc = scenario(obstacles=[{"center": [2.0, 5.0], "radius": 0.4},
                             {"center": [-2.0, 3.0], "radius": 0.3, "velocity": [0.2, 0.0]}],
                  pedestrians=[{"start": [3.0, 8.0], "goal": [-3.0, 8.0], "radius": 0.25}])
    sim = Simulator(sc)
    assert sim.time == 0.0 and sim.tick == 0 and not sim.done and sim.outcome is None
    assert sim.robot_state().shape == (6,) and sim.robot_state().tolist() == [0.0] * 6
    assert sim.wheel_speeds().tolist() == [0.0, 0.0, 0.0]
    assert sim.obstacles().tolist() == [[2.0, 5.0, 0.4, 0.0, 0.0], [-2.0, 3.0, 0.3, 0.2, 0.0]]
    assert sim.pedestrians().tolist() == [[3.0, 8.0, 0.25, 0.0, 0.0]]
    assert sim.room().tolist() == [-4.0, 4.0, -1.0, 14.0]
    view = sim.view()
    assert isinstance(view, WorldView)
    assert view.goal.tolist() == [0.0, 10.0] and view.path is None
    view.obstacles[0, 0] = 99.0  # the view is a copy
    assert sim.obstacles()[0, 0] == 2.0
    path = np.zeros((5, 2))
    assert sim.view(path, path + 0.1).path is path


def test_empty_world_arrays_have_zero_rows():
    sim = Simulator(scenario())
    assert sim.obstacles().shape == (0, 5) and sim.pedestrians().shape == (0, 5)
    sim.set_pedestrians(np.zeros((0, 5)))
    sim.step((0.1, 0.0, 0.0))
    assert sim.tick == 1 and sim.time == pytest.approx(0.05)


def test_success_at_goal():
    sim = Simulator(scenario(robot={"start": [0.0, 0.0], "goal": [0.0, 2.0]}))
    while not sim.done:
        sim.step((0.0, 0.8, 0.0))
    assert sim.outcome is Outcome.SUCCESS and sim.collided_with is None
    assert math.hypot(*(sim.robot_state()[:2] - [0.0, 2.0])) <= 0.2 + 1e-9
    assert 2.0 < sim.time < 3.0


def test_success_is_tested_over_the_substep():
    """A goal crossed between two samples still counts (the centre's path meets the 0.2 m disc)."""
    sim = Simulator(scenario(robot={"start": [0.0, 0.0], "goal": [3.0, 0.19]},
                             room={"x_min": -1.0, "x_max": 6.0, "y_min": -1.0, "y_max": 2.0}), substeps=1)
    while not sim.done:
        sim.step((1.5, 0.0, 0.0))
    assert sim.outcome is Outcome.SUCCESS


def test_timeout_with_zero_command():
    sim = Simulator(scenario(time_limit=3.0))
    ticks = 0
    while not sim.done:
        sim.step((0.0, 0.0, 0.0))
        ticks += 1
    assert sim.outcome is Outcome.TIMEOUT
    assert ticks == 60 and sim.time == pytest.approx(3.0)


def test_done_simulator_ignores_steps():
    sim = Simulator(scenario(time_limit=0.1))
    drive(sim, (0.5, 0.0, 0.0), 2)
    assert sim.done
    before = (sim.robot_state().copy(), sim.time, sim.tick)
    sim.step((1.0, 0.0, 0.0))
    assert np.array_equal(sim.robot_state(), before[0]) and (sim.time, sim.tick) == before[1:]


def test_collision_with_static_obstacle():
    sim = Simulator(scenario(obstacles=[{"center": [0.0, 3.0], "radius": 0.4}]))
    while not sim.done:
        sim.step((0.0, 0.8, 0.0))
    assert sim.outcome is Outcome.COLLISION and sim.collided_with == "obstacle:0"
    gap = 3.0 - sim.robot_state()[1] - 0.4 - ROBOT_RADIUS
    assert -0.03 < gap <= 0.0


def test_collision_with_wall():
    sim = Simulator(scenario())
    while not sim.done:
        sim.step((0.8, 0.0, 0.0))
    assert sim.outcome is Outcome.COLLISION and sim.collided_with == "wall"
    assert 4.0 - ROBOT_RADIUS <= sim.robot_state()[0] < 4.0 - ROBOT_RADIUS + 0.03


@pytest.mark.parametrize("offset, hit", [(-0.001, True), (0.001, False)])
def test_grazing_an_obstacle(offset, hit):
    """Driving past an obstacle 1 mm inside / outside the contact distance."""
    clearance = 0.4 + ROBOT_RADIUS + offset
    sim = Simulator(scenario(obstacles=[{"center": [clearance, 4.0], "radius": 0.4}],
                             robot={"start": [0.0, 0.0], "goal": [0.0, 10.0]}))
    while not sim.done and sim.robot_state()[1] < 6.0:
        sim.step((0.0, 1.0, 0.0))
    assert (sim.outcome is Outcome.COLLISION) is hit
    if hit:
        assert sim.collided_with == "obstacle:0"


def test_contact_between_samples_is_not_missed():
    """A pedestrian crossing the robot's disc within one tick (both ends clear) is a collision."""
    sc = scenario(pedestrians=[{"start": [-2.0, 0.5], "goal": [2.0, 0.5]}])
    sim = Simulator(sc)
    sim.set_pedestrians([[2.0, 0.5, 0.3, 80.0, 0.0]])
    sim.step(None)
    assert sim.outcome is Outcome.COLLISION and sim.collided_with == "pedestrian:0"

    clear = Simulator(sc)
    clear.place_pedestrians([[-2.0, 0.53, 0.3, 0.0, 0.0]])
    clear.set_pedestrians([[2.0, 0.53, 0.3, 80.0, 0.0]])
    clear.step(None)
    assert not clear.done


def test_pedestrians_move_to_their_targets():
    sc = scenario(pedestrians=[{"start": [-3.0, 5.0], "goal": [3.0, 5.0]},
                               {"start": [3.0, 7.0], "goal": [-3.0, 7.0]}])
    sim = Simulator(sc)
    target = np.array([[-2.95, 5.0, 0.3, 1.0, 0.0], [2.94, 7.01, 0.3, -1.2, 0.2]])
    sim.set_pedestrians(target)
    sim.step(None)
    assert np.array_equal(sim.pedestrians(), target)
    body = sim._ped_shapes[1].body
    assert tuple(body.position) == pytest.approx((2.94, 7.01), abs=1e-12)
    sim.step(None)  # no new states: dead reckoning at the last velocity
    assert sim.pedestrians()[:, :2] == pytest.approx(target[:, :2] + target[:, 3:5] * sim.dt)


def test_bad_pedestrian_states_are_errors():
    sim = Simulator(scenario(pedestrians=[{"start": [-3.0, 5.0], "goal": [3.0, 5.0]}]))
    with pytest.raises(ValueError, match="expected 1 pedestrian"):
        sim.set_pedestrians(np.zeros((2, 5)))
    with pytest.raises(ValueError, match="finite"):
        sim.set_pedestrians([[np.nan, 5.0, 0.3, 0.0, 0.0]])
    with pytest.raises(ValueError, match="radii"):
        sim.set_pedestrians([[0.0, 5.0, 0.0, 0.0, 0.0]])


def test_place_pedestrians_and_radius_change():
    sim = Simulator(scenario(pedestrians=[{"start": [-3.0, 5.0], "goal": [3.0, 5.0]}]))
    sim.place_pedestrians([[0.0, 1.0, 0.5, 0.0, 0.0]])
    assert sim.pedestrians().tolist() == [[0.0, 1.0, 0.5, 0.0, 0.0]]
    assert sim._ped_shapes[0].radius == 0.5
    sim.step(None)  # gap 1.0 - 0.725 > 0: no contact
    assert not sim.done
    sim.set_pedestrians([[0.0, 0.7, 0.5, 0.0, -6.0]])
    sim.step(None)
    assert sim.outcome is Outcome.COLLISION and sim.collided_with == "pedestrian:0"


def test_watchdog_none_and_rejected_commands():
    sim = Simulator(scenario())
    drive(sim, (0.0, 0.5, 0.0), 20)
    assert sim.robot_state()[4] == pytest.approx(0.5)
    drive(sim, None, 20)
    assert sim.robot_state()[3:6] == pytest.approx([0.0, 0.0, 0.0], abs=1e-12)
    still = sim.robot_state().copy()
    for bad in [(math.nan, 0.0, 0.0), (0.0, math.inf, 0.0), (0.0, 0.0, -math.inf), (1e308, 1e308, 0.0), (1.0, 2.0)]:
        sim.step(bad)
    assert sim.rejected_commands == 5
    assert sim.robot_state() == pytest.approx(still, abs=1e-12)


def test_moving_obstacle_bounces_off_walls():
    sim = Simulator(scenario(time_limit=60.0, robot={"start": [0.0, 0.0], "goal": [0.0, 1.0]},
                             obstacles=[{"center": [2.0, 8.0], "radius": 0.5, "velocity": [1.5, 0.7]}]))
    h = sim.dt / sim.substeps
    xs, vxs = [], []
    for _ in range(400):
        sim.step(None)
        x, y, r, vx, vy = sim.obstacles()[0]
        assert -4.0 - 1.5 * h <= x - r and x + r <= 4.0 + 1.5 * h
        assert -1.0 - 0.7 * h <= y - r and y + r <= 14.0 + 0.7 * h
        assert (abs(vx), abs(vy)) == (1.5, 0.7)
        xs.append(x)
        vxs.append(vx)
    assert min(vxs) < 0.0 < max(vxs)
    assert max(xs) > 3.4 and min(xs) < -3.4
    assert not sim.done


def test_robot_does_not_tunnel_at_top_speed():
    """At full speed straight at a thin-walled room corner the robot stops at the wall."""
    sim = Simulator(scenario(robot={"start": [0.0, 0.0], "goal": [0.0, 10.0]}), substeps=1)
    while not sim.done:
        sim.step((5.0, 5.0, 0.0))
    assert sim.collided_with == "wall"
    x, y = sim.robot_state()[:2]
    assert x + ROBOT_RADIUS <= 4.0 + 0.06 and y - ROBOT_RADIUS > -1.0


def _random_run(seed: int, substeps: int = 2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    sc = scenario(time_limit=30.0,
                  obstacles=[{"center": [2.0, 5.0], "radius": 0.4},
                             {"center": [-2.0, 3.0], "radius": 0.3, "velocity": [0.4, -0.3]}],
                  pedestrians=[{"start": [-3.0 + 1.5 * i, 9.0], "goal": [3.0, 9.0]} for i in range(4)])
    sim = Simulator(sc, substeps=substeps)
    rng = np.random.default_rng(seed)
    robot, obstacles, peds = [], [], []
    for _ in range(300):
        states = sim.pedestrians()
        states[:, 3:5] = rng.normal(0.0, 0.5, (len(states), 2))
        states[:, :2] += states[:, 3:5] * sim.dt
        sim.set_pedestrians(states)
        sim.step(tuple(rng.normal(0.0, 0.5, 3)))
        robot.append(sim.robot_state())
        obstacles.append(sim.obstacles())
        peds.append(sim.pedestrians())
    return np.array(robot), np.array(obstacles), np.array(peds)


def test_same_commands_give_bit_identical_trajectories():
    first, second = _random_run(11), _random_run(11)
    for a, b in zip(first, second):
        assert a.tobytes() == b.tobytes()
    other = _random_run(12)
    assert first[0].tobytes() != other[0].tobytes()


def test_pymunk_contacts_are_a_second_detector(monkeypatch):
    """With the geometric test blinded, pymunk's contact callback still ends the episode."""
    sim = Simulator(scenario(obstacles=[{"center": [0.0, 3.0], "radius": 0.4}]), substeps=1)
    monkeypatch.setattr(sim, "_nearby", lambda peds, disp: ([], [], []))
    while not sim.done:
        sim.step((0.0, 0.8, 0.0))
    assert sim.outcome is Outcome.COLLISION and sim.collided_with == "obstacle:0"
    assert 3.0 - sim.robot_state()[1] - 0.4 - ROBOT_RADIUS < 0.0


def test_events_after_an_uneven_time_limit_are_timeouts():
    """A goal reached inside the tick that crosses time_limit, but after it, is a timeout."""
    def run(limit: float) -> Simulator:
        sim = Simulator(scenario(time_limit=limit, robot={"start": [0.0, 0.0], "goal": [0.0, 1.0]}))
        while not sim.done:
            sim.step((0.0, 0.5, 0.0))
        return sim

    reached = run(20.0)
    assert reached.outcome is Outcome.SUCCESS
    assert run(reached.time + 0.001).outcome is Outcome.SUCCESS
    late = run(reached.time - 0.01)
    assert late.outcome is Outcome.TIMEOUT and late.collided_with is None


def _approaches(rng: np.random.Generator, count: int) -> np.ndarray:
    """(4, count) offsets at a substep's start and end: random, standing still, and passing the centre."""
    d = rng.normal(size=(4, count))
    d[2:, : count // 4] = d[:2, : count // 4]  # no relative motion
    d[2:, count // 4: count // 2] = -d[:2, count // 4: count // 2]  # straight through the centre
    return d


def test_closest_approach_is_the_minimum_over_the_substep():
    rng = np.random.default_rng(3)
    s = np.linspace(0.0, 1.0, 2001)
    for dx0, dy0, dx1, dy1 in _approaches(rng, 200).T.tolist():
        sampled = ((dx0 + s * (dx1 - dx0)) ** 2 + (dy0 + s * (dy1 - dy0)) ** 2).min()
        assert closest_sq(dx0, dy0, dx1, dy1) == pytest.approx(sampled, abs=1e-5)
        assert closest_sq(dx0, dy0, dx1, dy1) <= min(dx0 * dx0 + dy0 * dy0, dx1 * dx1 + dy1 * dy1) + 1e-12


def test_closest_approach_gives_the_same_bits_on_arrays_as_on_floats():
    """The batch rollout calls the simulator's contact test on arrays: element by element the same."""
    d = _approaches(np.random.default_rng(4), 400)
    batch = closest_sq(*d)
    one_by_one = np.array([closest_sq(*column) for column in d.T.tolist()])
    assert batch.tobytes() == one_by_one.tobytes()
