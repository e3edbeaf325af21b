"""The SFM safety fallback around the shipped learned local planners: checks, hand-over, closed loop."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from services.local_planner import registry
from services.local_planner.fallback import FallbackConfig, FallbackPlanner, collision_ahead
from services.stack.inprocess import run_episode
from shared import scenarios
from shared.planning import WorldView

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
