"""The SFM safety fallback around the shipped learned local planners: checks, hand-over, closed loop."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from services.local_planner import registry
from services.local_planner.expert.scalar import SFMExpert
from services.local_planner.fallback import FallbackConfig, FallbackPlanner, FallbackReason, collision_ahead
from services.stack.inprocess import run_episode
from shared import scenarios
from shared.planning import ROBOT_RADIUS, Twist, WorldView

ROOM = np.array([-4.0, 4.0, -1.0, 14.0])
EXAMPLE = Path(__file__).resolve().parents[1] / "deploy" / "scenarios" / "one-obstacle.json"


def _view(robot=(0.0, 3.0), goal=(0.0, 13.0), obstacles=((0.3, 5.0, 0.4, 0.0, 0.0),), pedestrians=(),
          time=0.0, velocity=(0.0, 0.0)) -> WorldView:
    return WorldView(time=time, robot=np.array([*robot, 0.0, *velocity, 0.0]), goal=np.array(goal, float),
                     obstacles=np.array(obstacles, float).reshape(-1, 5),
                     pedestrians=np.array(pedestrians, float).reshape(-1, 5), room=ROOM)


def test_collision_ahead_sees_approaching_discs_and_walls_only():
    ahead = _view(obstacles=((0.0, 4.0, 0.4, 0.0, 0.0),))
    assert collision_ahead(ahead, 0.0, 0.8, 1.0, 0.05) == "obstacle:0"
    assert collision_ahead(ahead, 0.0, 0.8, 0.3, 0.05) is None          # beyond the horizon
    assert collision_ahead(ahead, 0.0, -0.8, 1.0, 0.05) is None         # moving away
    crossing = _view(obstacles=(), pedestrians=((-1.2, 3.6, 0.3, 1.2, 0.0),))
    assert collision_ahead(crossing, 0.0, 0.6, 1.0, 0.05) == "pedestrian:0"
    assert collision_ahead(crossing, 0.0, -0.6, 1.0, 0.05) is None
    near_wall = _view(robot=(3.6, 3.0), obstacles=())
    assert collision_ahead(near_wall, 0.5, 0.0, 1.0, 0.05) == "wall"
    assert collision_ahead(near_wall, 0.0, 0.8, 1.0, 0.05) is None      # along the wall
    assert collision_ahead(near_wall, -0.5, 0.0, 1.0, 0.05) is None     # away from it


@pytest.fixture(scope="module")
def guarded() -> FallbackPlanner:
    return registry.make("cnp-local-fallback")


def test_a_typical_view_is_driven_by_the_learned_planner(guarded):
    guarded.reset()
    twist = guarded.step(_view())
    assert guarded.last_source == "cnp-local" and guarded.last_reason is None
    learned = registry.make("cnp-local")
    alone = learned.step(_view())
    assert (twist.vx, twist.vy) == pytest.approx((alone.vx, alone.vy))


@pytest.mark.parametrize("view, reason", [
    (_view(goal=(0.0, -1000.0)), "input_support"),                      # far outside the data
    (_view(robot=(0.0, 5.0), obstacles=((0.0, 5.05, 0.4, 0.0, 0.0),)), "sigma"),  # obstacle on the robot
    (_view(obstacles=((-1.5, 4.2, 0.4, 1.5, 0.0),)), "collision_ahead"),  # a fast crossing obstacle
])
def test_each_check_hands_control_to_the_expert(guarded, view, reason):
    guarded.reset()
    twist = guarded.step(view)
    assert guarded.last_reason == reason and guarded.last_source == "sfm"
    expert = registry.make("sfm")
    alone = expert.step(view)
    assert (twist.vx, twist.vy) == pytest.approx((alone.vx, alone.vy))
    assert guarded.reasons[reason] == 1 and guarded.fallback_ticks == 1


def test_the_expert_keeps_control_for_the_hold_time():
    planner = FallbackPlanner(registry.make("cnp-local"), registry.make("sfm"), FallbackConfig(hold=0.5))
    planner.step(_view(goal=(0.0, -1000.0), time=1.0))
    sources = []
    for k in range(1, 14):
        planner.step(_view(time=1.0 + 0.05 * k))
        sources.append(planner.last_source)
    assert sources[:9] == ["sfm"] * 9 and sources[10:] == ["cnp-local"] * 3


def test_the_fallback_turns_the_moving_obstacle_collision_into_a_success():
    scenario = scenarios.load(EXAMPLE)[0]
    alone = run_episode(scenario, registry.make("cnp-local"))
    guarded = registry.make("cnp-local-fallback")
    result = run_episode(scenario, guarded)
    assert alone.outcome.value == "collision"
    assert result.outcome.value == "success"
    assert 0 < guarded.fallback_ticks < guarded.ticks // 2  # the learned planner still drives most of it


class Proposer:
    """A learned planner stand-in whose proposal, input |z| and sigma the test sets."""

    name = "proposer"

    def __init__(self, twist=Twist(0.0, 0.5), input_z=1.0, sigma=(0.1, 0.0)):
        self.twist, self.input_z, self.sigma = twist, input_z, sigma

    def reset(self):
        pass

    def step(self, view):
        self.last_input_z, self.last_sigma = self.input_z, self.sigma
        return self.twist


def _reason(learned: Proposer, view: WorldView) -> FallbackReason | None:
    planner = FallbackPlanner(learned, SFMExpert())
    planner.step(view)
    assert planner.last_source == ("sfm" if planner.last_reason else "proposer")
    return planner.last_reason


EMPTY = _view(obstacles=())
AT_6 = FallbackConfig().max_input_z
AT_SIGMA = FallbackConfig().max_sigma


@pytest.mark.parametrize("input_z, reason", [
    (AT_6, None), (np.nextafter(AT_6, 0.0), None), (np.nextafter(AT_6, np.inf), FallbackReason.INPUT_SUPPORT),
])
def test_input_support_switches_exactly_above_its_threshold(input_z, reason):
    assert AT_6 == 6.0
    assert _reason(Proposer(input_z=input_z), EMPTY) == reason


class RangedProposer(Proposer):
    """A stand-in that knows its training range: it reports a support gap besides |z|."""

    def __init__(self, support_gap: float, **kwargs):
        super().__init__(**kwargs)
        self.support_gap = support_gap

    def step(self, view):
        self.last_support_gap = self.support_gap
        return super().step(view)


def test_a_planner_with_a_training_range_is_judged_by_its_support_gap_not_by_z():
    limit = FallbackConfig().max_support_gap
    assert _reason(RangedProposer(limit, input_z=50.0), EMPTY) is None
    assert _reason(RangedProposer(np.nextafter(limit, np.inf)), EMPTY) == FallbackReason.INPUT_SUPPORT
    assert _reason(RangedProposer(math.nan, input_z=50.0), EMPTY) == FallbackReason.INPUT_SUPPORT


@pytest.mark.parametrize("sigma, reason", [
    ((AT_SIGMA, 0.0), None), ((0.18, 0.24 - 1e-9), None), ((0.18, 0.24 + 1e-9), FallbackReason.SIGMA),
    ((np.nextafter(AT_SIGMA, np.inf), 0.0), FallbackReason.SIGMA),
])
def test_sigma_switches_exactly_above_its_threshold(sigma, reason):
    assert AT_SIGMA == 0.3                   # |(0.18, 0.24)| = 0.3: the norm of both components counts
    assert _reason(Proposer(sigma=sigma), EMPTY) == reason


@pytest.mark.parametrize("offset, reason", [
    (1e-6, None), (-1e-6, FallbackReason.COLLISION_AHEAD),
])
def test_collision_ahead_switches_at_the_margin(offset, reason):
    """Straight at an obstacle whose closest approach within the horizon is margin + offset."""
    config = FallbackConfig()
    robot_y, speed, radius = 3.0, 0.5, 0.4
    centre = robot_y + speed * config.horizon + radius + ROBOT_RADIUS + config.margin + offset
    view = _view(robot=(0.0, robot_y), obstacles=((0.0, centre, radius, 0.0, 0.0),))
    assert _reason(Proposer(twist=Twist(0.0, speed)), view) == reason


def test_reasons_are_counted_and_serialised_as_their_strings():
    planner = FallbackPlanner(Proposer(input_z=50.0), SFMExpert())
    planner.step(EMPTY)
    assert planner.reasons == {"input_support": 1}
    assert json.dumps(planner.reasons) == '{"input_support": 1}'
    assert [r.value for r in FallbackReason] == ["input_support", "sigma", "non_finite", "collision_ahead"]
