"""Robotino kinematics: exact inverse, wheel layout, limits (floats and arrays alike), and motion
through the simulator."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.sim.core import Simulator
from services.sim.kinematics import RobotinoKinematics, limit_change, limit_speed
from shared.scenarios import parse

KIN = RobotinoKinematics()


def test_parameters_are_robotino_like():
    assert KIN.wheel_radius == pytest.approx(0.040)
    assert 0.125 <= KIN.wheel_distance <= 0.135
    gaps = np.diff(np.degrees(KIN.wheel_angles))
    assert gaps == pytest.approx([120.0, 120.0])
    assert KIN.min_top_speed() == pytest.approx(1.0, abs=1e-3)
    assert 1.0 < KIN.max_body_speed() < 1.5


def test_round_trip_twist_wheels_twist():
    rng = np.random.default_rng(3)
    for vx, vy, omega in rng.uniform(-2.0, 2.0, size=(200, 3)):
        back = KIN.twist(KIN.wheel_speeds(vx, vy, omega))
        assert back == pytest.approx((vx, vy, omega), abs=1e-12)


def test_round_trip_wheels_twist_wheels():
    rng = np.random.default_rng(4)
    for wheels in rng.uniform(-30.0, 30.0, size=(200, 3)):
        assert KIN.wheel_speeds(*KIN.twist(wheels)) == pytest.approx(wheels, abs=1e-10)


def test_pure_motions_map_to_expected_wheels():
    spin = KIN.wheel_speeds(0.0, 0.0, 1.0)
    assert spin == pytest.approx([KIN.wheel_distance / KIN.wheel_radius] * 3)
    forward = KIN.wheel_speeds(1.0, 0.0, 0.0)
    assert forward[1] == pytest.approx(0.0, abs=1e-12)  # the rear wheel (180 deg) only rolls sideways
    assert forward[0] == pytest.approx(-forward[2])
    assert forward[2] > 0.0
    left = KIN.wheel_speeds(0.0, 1.0, 0.0)
    assert left[1] == pytest.approx(-1.0 / KIN.wheel_radius)
    assert left[0] == pytest.approx(left[2])


def test_speed_limit_scales_all_wheels_and_keeps_direction():
    target = KIN.wheel_speeds(3.0, 1.0, 0.5)
    limited = KIN.limit(target)
    assert np.abs(limited).max() == pytest.approx(KIN.max_wheel_speed)
    assert limited / np.linalg.norm(limited) == pytest.approx(target / np.linalg.norm(target))
    vx, vy, omega = KIN.twist(limited)
    assert math.atan2(vy, vx) == pytest.approx(math.atan2(1.0, 3.0))
    assert omega / vx == pytest.approx(0.5 / 3.0)
    small = KIN.wheel_speeds(0.3, 0.0, 0.0)
    assert KIN.limit(small) == pytest.approx(small)


def test_acceleration_limit_per_tick():
    dt = 0.05
    current = np.array([1.0, -2.0, 0.5])
    target = KIN.wheel_speeds(1.0, 0.0, 0.0)
    step = KIN.limit(target, current, dt)
    change = step - current
    assert np.abs(change).max() == pytest.approx(KIN.max_wheel_acceleration * dt)
    wanted = KIN.limit(target) - current
    assert change / np.linalg.norm(change) == pytest.approx(wanted / np.linalg.norm(wanted))
    near = current + 0.1
    assert KIN.limit(near, current, dt) == pytest.approx(near)


def test_limits_respected_by_the_simulator():
    scenario = parse({"name": "open", "time_limit": 60.0,
                      "room": {"x_min": -20.0, "x_max": 20.0, "y_min": -20.0, "y_max": 20.0},
                      "robot": {"start": [0.0, 0.0], "goal": [15.0, 15.0]}})[0]
    sim = Simulator(scenario)
    h = sim.dt / sim.substeps
    rng = np.random.default_rng(5)
    previous = sim.wheel_speeds()
    for _ in range(100):
        sim.step(tuple(rng.uniform(-3.0, 3.0, 3)))
        wheels = sim.wheel_speeds()
        assert np.abs(wheels).max() <= KIN.max_wheel_speed + 1e-9
        assert np.abs(wheels - previous).max() <= KIN.max_wheel_acceleration * h * sim.substeps + 1e-9
        previous = wheels


def _open_sim(theta: float = 0.0) -> Simulator:
    scenario = parse({"name": "open", "time_limit": 60.0,
                      "room": {"x_min": -10.0, "x_max": 10.0, "y_min": -10.0, "y_max": 10.0},
                      "robot": {"start": [0.0, 0.0], "goal": [9.0, 9.0], "start_theta": theta}})[0]
    return Simulator(scenario)


def _drive(sim: Simulator, command, seconds: float) -> np.ndarray:
    for _ in range(round(seconds / sim.dt)):
        sim.step(command)
    return sim.robot_state()


def _ramp_loss(speed: float, direction_deg: float) -> float:
    """Distance lost to the acceleration ramp, for a translation starting at rest."""
    unit = KIN.wheel_speeds(math.cos(math.radians(direction_deg)), math.sin(math.radians(direction_deg)), 0.0)
    accel = KIN.max_wheel_acceleration / np.abs(unit).max()
    return 0.5 * speed * speed / accel


def test_pure_vx_moves_forward():
    state = _drive(_open_sim(), (0.5, 0.0, 0.0), 3.0)
    assert state[0] == pytest.approx(1.5 - _ramp_loss(0.5, 0.0), abs=0.01)
    assert state[1] == pytest.approx(0.0, abs=1e-9)
    assert state[2] == pytest.approx(0.0, abs=1e-9)
    assert state[3:6] == pytest.approx([0.5, 0.0, 0.0], abs=1e-9)


def test_pure_vy_moves_left():
    state = _drive(_open_sim(), (0.0, 0.4, 0.0), 3.0)
    assert state[1] == pytest.approx(1.2 - _ramp_loss(0.4, 90.0), abs=0.01)
    assert state[0] == pytest.approx(0.0, abs=1e-9)
    assert state[4] == pytest.approx(0.4, abs=1e-9)


def test_base_frame_command_follows_heading():
    state = _drive(_open_sim(theta=math.pi / 2), (0.5, 0.0, 0.0), 2.0)
    assert state[1] == pytest.approx(1.0 - _ramp_loss(0.5, 0.0), abs=0.01)
    assert state[0] == pytest.approx(0.0, abs=1e-9)
    assert state[3:5] == pytest.approx([0.0, 0.5], abs=1e-9)


def test_pure_omega_turns_in_place():
    sim = _open_sim()
    state = _drive(sim, (0.0, 0.0, 1.0), 1.0)
    ramp = 1.0 / (KIN.max_wheel_acceleration * KIN.wheel_radius / KIN.wheel_distance)
    # The ramp is taken in substeps, so it loses up to half a substep less than a continuous one.
    assert state[2] == pytest.approx(1.0 - 0.5 * ramp, abs=0.5 * sim.dt / sim.substeps + 1e-3)
    assert state[:2] == pytest.approx([0.0, 0.0], abs=1e-9)
    assert state[5] == pytest.approx(1.0)
    state = _drive(sim, (0.0, 0.0, 1.0), 3.0)
    assert -math.pi <= state[2] <= math.pi  # wrapped after more than half a turn
    assert math.cos(state[2]) == pytest.approx(math.cos(4.0 - 0.5 * ramp), abs=0.02)


def test_speed_over_the_limit_keeps_direction():
    state = _drive(_open_sim(), (3.0, 3.0, 0.0), 3.0)
    assert state[0] == pytest.approx(state[1], rel=1e-9)
    assert 1.0 <= math.hypot(state[3], state[4]) <= KIN.max_body_speed() + 1e-9


def test_wheel_limits_give_the_same_bits_on_arrays_as_on_floats():
    """The batch rollout applies the simulator's limits to arrays: element by element the same."""
    rng = np.random.default_rng(6)
    count = 500
    target = rng.normal(scale=20.0, size=(3, count))
    current = target + rng.normal(scale=2.0, size=(3, count))
    current[:, :50] = target[:, :50]  # already there
    top, step = KIN.max_wheel_speed, KIN.max_wheel_acceleration * 0.025
    speed = np.array(limit_speed(tuple(target), top))
    change = np.array(limit_change(tuple(speed), tuple(current), step))
    for b in range(count):
        t, c = tuple(target[:, b].tolist()), tuple(current[:, b].tolist())
        assert np.array(limit_speed(t, top)).tobytes() == speed[:, b].tobytes()
        assert np.array(KIN.limit_of(t, c, 0.025)).tobytes() == change[:, b].tobytes()
    assert (np.abs(speed) <= top * (1 + 1e-12)).all() and (np.abs(change - current) <= step * (1 + 1e-12)).all()
    assert (speed[:, np.abs(target).max(axis=0) <= top] == target[:, np.abs(target).max(axis=0) <= top]).all()
