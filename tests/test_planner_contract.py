"""The planner plug-in contract: every registered planner passes its checker, and the checkers
catch a planner breaking each rule."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services import planners
from services.global_planner import registry as global_registry
from services.local_planner import registry as local_registry
from shared.checks import PlannerContractError, check_global_planner, check_local_planner
from shared.errors import ConfigError, SocnavError
from shared.planning import Twist, WorldView
from shared.registry import Registry


@pytest.mark.parametrize("name", local_registry.names())
def test_every_registered_local_planner_keeps_the_contract(name):
    check_local_planner(lambda: local_registry.make(name))


@pytest.mark.parametrize("name", global_registry.names())
def test_every_registered_global_planner_keeps_the_contract(name):
    check_global_planner(lambda: global_registry.make(name))


class ToGoal:
    """Heads for the goal at ``speed``; the base of the broken planners below."""

    name = "to-goal"
    speed = 0.5

    def reset(self) -> None:
        pass

    def step(self, view: WorldView) -> Twist:
        dx, dy = np.asarray(view.goal) - np.asarray(view.robot[:2])
        distance = math.hypot(dx, dy)
        scale = self.speed / distance if distance > 1e-9 else 0.0
        return Twist(dx * scale, dy * scale)


class NonFinite(ToGoal):
    """Divides by the goal distance unguarded: NaN on the goal."""

    def step(self, view):
        dx, dy = np.asarray(view.goal) - np.asarray(view.robot[:2])
        with np.errstate(invalid="ignore", divide="ignore"):
            return Twist(*(np.array([dx, dy]) / np.hypot(dx, dy) * self.speed).tolist())


class TooFast(ToGoal):
    speed = 2.0


class SharedCounter(ToGoal):
    """Its output depends on a count shared by every instance: two fresh ones differ."""

    steps = 0

    def step(self, view):
        SharedCounter.steps += 1
        twist = super().step(view)
        return Twist(twist.vx, twist.vy + 1e-3 * (SharedCounter.steps % 7))


class ForgetfulReset(ToGoal):
    """Slows down with its step count, which ``reset`` forgets to clear."""

    def __init__(self):
        self.count = 0

    def step(self, view):
        self.count += 1
        twist = super().step(view)
        return Twist(twist.vx / (1 + 1e-3 * self.count), twist.vy / (1 + 1e-3 * self.count))


class Integrator(ToGoal):
    """Accelerates towards the goal at up to 1.5 m/s^2 from the view's velocity."""

    max_speed, accel = 0.8, 1.5

    def __init__(self):
        self.last_time = None

    def reset(self):
        self.last_time = None

    def period(self, view) -> float:
        last, self.last_time = self.last_time, view.time
        return 0.05 if last is None else view.time - last

    def step(self, view):
        dt = self.period(view)
        want = np.array([super().step(view).vx, super().step(view).vy]) * (self.max_speed / self.speed)
        v = np.asarray(view.robot[3:5], dtype=float)
        change = want - v
        norm = np.hypot(*change)
        change = change * min(1.0, self.accel * dt / norm) if norm > 0 else change
        return Twist(*(v + change).tolist())


class FixedPeriod(Integrator):
    """The same integrator assuming 20 Hz."""

    def period(self, view) -> float:
        return 0.05


@pytest.mark.parametrize("planner, rule, words", [
    (NonFinite, "finite", "goal reached"),
    (TooFast, "speed_limit", "above 1.2 m/s"),
    (SharedCounter, "deterministic", "two fresh planners"),
    (ForgetfulReset, "reset", "after reset()"),
    (FixedPeriod, "period", "not taken from view.time"),
])
def test_the_local_checker_catches_each_broken_rule(planner, rule, words):
    with pytest.raises(PlannerContractError) as error:
        check_local_planner(planner)
    assert error.value.rule == rule and words in str(error.value)
    assert isinstance(error.value, SocnavError)


def test_the_period_aware_integrator_and_a_plain_planner_pass():
    check_local_planner(Integrator)
    check_local_planner(ToGoal)
    check_local_planner(ToGoal())          # one instance: "fresh" is that instance after reset()


def test_a_planner_without_a_name_or_a_twist_is_refused():
    nameless = type("Nameless", (ToGoal,), {"name": ""})
    with pytest.raises(PlannerContractError, match="'name'"):
        check_local_planner(nameless)
    tuple_out = type("TupleOut", (ToGoal,), {"step": lambda self, view: (0.0, 0.0, 0.0)})
    with pytest.raises(PlannerContractError, match="not shared.planning.Twist"):
        check_local_planner(tuple_out)


class Line:
    """The straight line; the base of the broken global planners below."""

    name = "line"

    def plan(self, start, goal, obstacles, room):
        t = np.linspace(0.0, 1.0, 21)[:, None]
        points = np.asarray(start) + t * (np.asarray(goal) - np.asarray(start))
        return points, np.full_like(points, 0.1)


class ShortOfGoal(Line):
    def plan(self, start, goal, obstacles, room):
        points, sigmas = super().plan(start, goal, obstacles, room)
        return points[:-3], sigmas[:-3]


class NegativeSigma(Line):
    def plan(self, start, goal, obstacles, room):
        points, sigmas = super().plan(start, goal, obstacles, room)
        return points, -sigmas


class ThroughTheWall(Line):
    def plan(self, start, goal, obstacles, room):
        points, sigmas = super().plan(start, goal, obstacles, room)
        points[10, 0] = room[1] + 1.0
        return points, sigmas


class Drifting(Line):
    def __init__(self):
        self.calls = 0

    def plan(self, start, goal, obstacles, room):
        self.calls += 1
        points, sigmas = super().plan(start, goal, obstacles, room)
        points[5:15, 0] += 0.01 * self.calls
        return points, sigmas


@pytest.mark.parametrize("planner, rule", [
    (ShortOfGoal, "ends"), (NegativeSigma, "sigma"), (ThroughTheWall, "inside_room"), (Drifting, "deterministic"),
])
def test_the_global_checker_catches_each_broken_rule(planner, rule):
    check_global_planner(Line)
    with pytest.raises(PlannerContractError) as error:
        check_global_planner(planner)
    assert error.value.rule == rule


def test_a_registered_planner_is_built_by_name_and_an_unknown_name_lists_the_known_ones(monkeypatch):
    monkeypatch.setitem(local_registry.PLANNERS, "to-goal", ToGoal)
    assert "to-goal" in planners.local_planner_names()
    assert isinstance(planners.make_planner("local", "to-goal"), ToGoal)
    with pytest.raises(ConfigError, match=r"--planner: unknown global planner 'nope' \(known: astar, cnp, cnp-plain"):
        planners.make_planner("global", "nope")
    with pytest.raises(ConfigError, match="kind"):
        planners.make_planner("sideways", "sfm")
    registry = Registry("widget", option="--widget")
    with pytest.raises(ConfigError, match="--widget: a widget name must be a non-empty string"):
        registry.register("", ToGoal)
