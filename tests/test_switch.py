"""``cnp-switch``: the path CNP where only obstacles are in view, the crowd CNP where people are;
the chosen planner's answers and readings, resets when the choice changes, and the guarded one
reporting which network or expert drove."""

from __future__ import annotations

import numpy as np
import pytest

from services.local_planner import registry
from services.local_planner.switch import SceneSwitch, people_in_view
from shared.checks import view
from shared.planning import Twist

PATH = np.column_stack([np.zeros(41), np.linspace(0.5, 12.0, 41)])
OBSTACLE = [(0.2, 4.0, 0.4, 0.0, 0.0)]
PERSON = [(1.5, 5.0, 0.3, -0.8, 0.0)]


def _scene(pedestrians=(), time=0.0):
    return view(robot=(0.0, 0.5), obstacles=OBSTACLE, pedestrians=pedestrians, path=PATH, time=time)


def test_people_in_view_ignores_padding_rows():
    assert not people_in_view(_scene())
    assert not people_in_view(_scene([(0.0, 0.0, 0.0, 0.0, 0.0)]))
    assert people_in_view(_scene(PERSON))


def test_it_answers_as_the_planner_it_chose_and_says_which():
    switch = registry.make("cnp-switch")
    path_cnp, crowd_cnp = registry.make("cnp-path"), registry.make("cnp-crowd")
    for scene, alone in ((_scene(), path_cnp), (_scene(PERSON, 0.05), crowd_cnp)):
        expected = alone.step(scene)
        got = switch.step(scene)
        assert (got.vx, got.vy, got.omega) == (expected.vx, expected.vy, expected.omega)
        assert switch.name == alone.name
        assert np.array_equal(switch.last_sigma, alone.last_sigma)
        assert switch.last_support_gap == alone.last_support_gap and switch.last_context == alone.last_context
    assert switch.switches == 1
    assert registry.make("cnp-path").step(_scene(PERSON)) != crowd_cnp.step(_scene(PERSON))


class Counting:
    """A planner that counts its resets and steps (to see when the switch resets it)."""

    def __init__(self, name):
        self.name, self.resets, self.steps = name, 0, 0

    def reset(self):
        self.resets += 1
        self.steps = 0

    def step(self, view):
        self.steps += 1
        return Twist(0.0, 0.1, 0.0)


def test_a_planner_chosen_again_starts_afresh_and_reset_starts_with_no_switch():
    obstacles, crowd = Counting("obstacles"), Counting("crowd")
    switch = SceneSwitch(obstacles, crowd)
    assert (obstacles.resets, crowd.resets) == (1, 1)
    switch.step(_scene(PERSON))  # the first view chooses without a reset: reset() just ran
    assert (switch.name, switch.switches, crowd.resets) == ("crowd", 0, 1)
    switch.step(_scene())
    switch.step(_scene(PERSON))
    assert (switch.switches, obstacles.resets, crowd.resets, crowd.steps) == (2, 2, 2, 1)
    switch.reset()
    assert (switch.switches, switch.name) == (0, "obstacles")
    with pytest.raises(AttributeError):
        switch.no_such_reading  # noqa: B018


def test_the_guarded_switch_reports_the_network_or_vo_as_the_driver():
    guarded = registry.make("cnp-switch-fallback")
    assert guarded.expert.name == "vo"
    guarded.step(_scene())
    assert guarded.last_source == "cnp-path"
    guarded.reset()
    guarded.step(_scene(PERSON))
    assert guarded.last_source == "cnp-crowd"
    rushing = view(robot=(0.0, 0.5), obstacles=[(0.0, 3.0, 0.4, 0.0, -5.0)], path=PATH, time=0.1)
    guarded.step(rushing)  # an obstacle at 5 m/s: far outside what cnp-path saw
    assert guarded.last_source == "vo" and guarded.last_reason is not None


def test_the_guards_expert_is_named_without_building_the_planner():
    from services.planners import guard_expert
    assert (guard_expert("cnp-switch-fallback"), guard_expert("cnp-path-fallback"), guard_expert("sfm")) == ("vo", "sfm", None)
