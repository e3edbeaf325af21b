"""The sim's safe controller (services/sim/safety.py) as a pure core: where it stops, where it steps
aside, and the one-obstacle scene where braking alone is hit (its process tests: test_faults.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.local_planner.registry import make
from services.sim.core import Simulator
from services.sim.safety import STOP, SafeController, SafetyConfig, Takeover, time_to_contact
from services.stack.inprocess import default_crowd
from services.stack.launch import REPO
from shared import scenarios
from shared.errors import ConfigError
from shared.planning import ROBOT_RADIUS, WorldView, world_to_base

ROOM = np.array([-4.0, 4.0, -1.0, 14.0])
ONE_OBSTACLE = REPO / "deploy" / "scenarios" / "one-obstacle.json"


def _view(robot_xy, obstacles=(), pedestrians=(), velocity=(0.0, 0.0)) -> WorldView:
    return WorldView(time=1.0, robot=np.array([*robot_xy, 0.0, *velocity, 0.0]), goal=np.array([0.0, 13.0]),
                     obstacles=np.array(obstacles, dtype=float).reshape(-1, 5),
                     pedestrians=np.array(pedestrians, dtype=float).reshape(-1, 5), room=ROOM)


def test_time_to_contact_is_exact_head_on_and_zero_when_touching():
    discs = np.array([[3.0, 0.0, 0.3, -0.5, 0.0]])
    ttc = time_to_contact(np.zeros(2), np.array([[0.0, 0.0], [0.5, 0.0], [0.0, 1.0]]), discs,
                          np.array([-10.0, 10.0, -10.0, 10.0]), ROBOT_RADIUS, 0.0)
    gap = 3.0 - 0.3 - ROBOT_RADIUS
    assert ttc[0] == pytest.approx(gap / 0.5) and ttc[1] == pytest.approx(gap / 1.0)
    assert ttc[2] == pytest.approx(9.775, abs=1e-9), "sideways at 1 m/s: only the wall at y = 10 ends it"
    touching = np.array([[0.4, 0.0, 0.3, 0.0, 0.0]])
    away = time_to_contact(np.zeros(2), np.array([[0.0, 0.0], [-0.5, 0.0]]), touching, ROOM, ROBOT_RADIUS, 0.0)
    assert away[0] == 0.0, "touching and not moving apart is a contact now"
    assert away[1] == pytest.approx((4.0 - ROBOT_RADIUS) / 0.5), "moving apart: only the wall at x = -4 ahead"


def test_it_stops_where_standing_still_is_clear():
    """Static obstacle beside, a person walking away: nothing reaches a robot at rest."""
    view = _view((0.0, 5.0), obstacles=[[0.8, 5.0, 0.3, 0.0, 0.0]], pedestrians=[[0.0, 7.0, 0.3, 0.0, 1.2]],
                 velocity=(0.0, 0.9))
    assert SafeController().command(view) is STOP


def test_it_steps_out_of_the_lane_of_a_moving_obstacle_and_stays_clear():
    view = _view((0.0, 4.0), obstacles=[[1.5, 4.0, 0.3, -0.4, 0.0]])
    controller = SafeController()
    twist = controller.command(view)
    assert twist is not STOP and controller.last_threat < controller.config.horizon
    assert abs(twist.vy) > abs(twist.vx), "out of the lane (across the obstacle's motion), not along it"
    ttc = time_to_contact(view.robot[:2], np.array([[twist.vx, twist.vy]]), view.discs(), ROOM, ROBOT_RADIUS,
                          controller.config.margin)
    assert ttc[0] >= controller.config.horizon


def test_it_does_not_escape_into_a_wall_or_a_standing_obstacle():
    """Against the left wall with a static obstacle above: the only way out is down."""
    view = _view((-3.65, 4.0), obstacles=[[-2.0, 4.0, 0.3, -0.6, 0.0], [-3.65, 4.8, 0.3, 0.0, 0.0]])
    twist = SafeController().command(view)
    assert twist is not STOP and twist.vy < 0.0


def test_a_person_walking_at_the_robot_is_avoided_too():
    view = _view((0.0, 9.0), pedestrians=[[-2.0, 9.0, 0.3, 1.2, 0.0]])
    assert SafeController().command(view) is not STOP


@pytest.mark.parametrize("field, value", [("horizon", -1.0), ("margin", math.nan), ("speeds", ()),
                                          ("speeds", (0.5, -0.1)), ("headings", 0)])
def test_bad_settings_are_errors_naming_the_field(field, value):
    with pytest.raises(ConfigError, match=f"SafetyConfig.{field}"):
        SafetyConfig(**{field: value})


def _one_obstacle(fault_from: float, fault_for: float, fallback: str):
    """sfm drives one-obstacle in process; from ``fault_from`` for ``fault_for`` s of sim time no
    planner command: ``brake`` stands still, ``safety`` is the sim's Takeover. (sim, takeover)."""
    scenario = scenarios.load(ONE_OBSTACLE)[0]
    sim, crowd, planner, takeover = Simulator(scenario), default_crowd(scenario), make("sfm"), Takeover()
    sim.place_pedestrians(crowd.states())
    planner.reset()
    while not sim.done and sim.time < scenario.time_limit:
        view = sim.view()
        if fault_from <= sim.time < fault_from + fault_for:
            command = takeover.drive(view) if fallback == "safety" else None
            if command is None:
                sim.brake()
        else:
            takeover.release(sim.time)
            twist = planner.step(view)
            command = (*world_to_base(twist.vx, twist.vy, float(view.robot[2])), twist.omega)
        sim.set_pedestrians(crowd.step(sim.dt, view.robot, view.obstacles))
        sim.step(command)
    return sim, takeover


def test_one_obstacle_standing_still_at_7_s_is_hit_and_the_safe_controller_is_not():
    """Braking at 7 s leaves the robot in the moving obstacle's lane; the safe controller steps
    aside, stops once clear, hands back, and the planner still reaches the goal."""
    braked, _ = _one_obstacle(7.0, 30.0, "brake")
    assert braked.outcome.value == "collision" and braked.collided_with == "obstacle:1"
    safe, takeover = _one_obstacle(7.0, 30.0, "safety")
    assert safe.outcome.value == "timeout", "kept clear until the time limit (no planner ever came back)"
    assert takeover.evasions > 0 and takeover.evasions < takeover.ticks, "stepped aside, then stopped"
    resumed, takeover = _one_obstacle(7.0, 4.0, "safety")
    assert resumed.outcome.value == "success"
    assert takeover.spans == [[7.0, pytest.approx(11.0)]]
