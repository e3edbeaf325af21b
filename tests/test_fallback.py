"""The SFM safety fallback around the shipped learned local planners: checks, hand-over, closed loop."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from services.local_planner import registry
from services.local_planner.expert.scalar import SFMExpert
from services.local_planner.fallback import FallbackConfig, FallbackPlanner, FallbackReason, collision_ahead
from services.stack.inprocess import run_episode
from shared import scenarios
from shared.errors import ConfigError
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


def test_people_get_their_own_look_ahead():
    """A person 0.8 s of closing away is a collision ahead only with the longer pedestrian horizon;
    an obstacle as far away is judged by the obstacle horizon either way."""
    person = _view(obstacles=(), pedestrians=((0.0, 3.0 + 0.8 * 1.6 + 0.525, 0.3, 0.0, -0.8),))
    assert collision_ahead(person, 0.0, 0.8, 0.6, 0.0) is None
    assert collision_ahead(person, 0.0, 0.8, 0.6, 0.0, pedestrian_horizon=1.0) == "pedestrian:0"
    obstacle = _view(obstacles=((0.0, 3.0 + 0.8 * 1.6 + 0.625, 0.4, 0.0, -0.8),))
    assert collision_ahead(obstacle, 0.0, 0.8, 0.6, 0.0, pedestrian_horizon=1.0) is None
    assert collision_ahead(obstacle, 0.0, 0.8, 1.0, 0.0, pedestrian_horizon=0.6) == "obstacle:0"
    guard = FallbackConfig(horizon=0.6, pedestrian_horizon=1.0)
    assert guard.released().pedestrian_horizon == pytest.approx(1.0 / guard.release)
    planner = FallbackPlanner(registry.make("cnp-local"), SFMExpert(), guard)
    assert planner.check(person, Twist(0.0, 0.8, 0.0)) is FallbackReason.COLLISION_AHEAD
    assert FallbackPlanner(registry.make("cnp-local"), SFMExpert(), replace(guard, pedestrian_horizon=0.0)).check(
        person, Twist(0.0, 0.8, 0.0)) is None
    with pytest.raises(ConfigError, match="pedestrian_horizon"):
        FallbackConfig(pedestrian_horizon=-1.0)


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
    assert sources == ["sfm"] * 9 + ["cnp-local"] * 4   # back at t = 1.5: 0.5 s of clean checks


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
    assert [r.value for r in FallbackReason] == ["input_support", "sigma", "non_finite", "collision_ahead",
                                                "stall", "period"]


class Scripted(RangedProposer):
    """A stand-in whose support gap, |z|, sigma or proposal the test sets before each step."""

    def __init__(self, **kwargs):
        super().__init__(support_gap=math.nan, **kwargs)


def _drive(planner: FallbackPlanner, script, dt: float = 0.05, t0: float = 0.0, view=EMPTY) -> list[str]:
    """Step ``planner`` once per entry of ``script`` (a callable setting the stand-in up for tick i), every
    ``dt`` s from ``t0``; the source of each tick."""
    sources = []
    for i, setup in enumerate(script):
        setup(planner.learned)
        planner.step(replace(view, time=t0 + i * dt))
        sources.append(planner.last_source)
    return sources


def _switches(sources: list[str]) -> int:
    return sum(a != b for a, b in zip(sources, sources[1:]))


def _set(name: str, value):
    return lambda learned: setattr(learned, name, value)


LIMITS = FallbackConfig()
SIGNALS = {  # check -> (attribute of the stand-in, threshold, value of a scalar signal)
    "input_support": ("support_gap", LIMITS.max_support_gap, lambda v: v),
    "input_z": ("input_z", LIMITS.max_input_z, lambda v: v),
    "sigma": ("sigma", LIMITS.max_sigma, lambda v: (v, 0.0)),
}


@pytest.mark.parametrize("signal", list(SIGNALS))
def test_a_signal_dithering_at_its_threshold_hands_over_once_and_back_once_clearly_inside(signal):
    """After 0.25 s clearly inside: one tick just above the threshold, then 0.6 s just below it, ten
    times over (longer than the hold, so without hysteresis the learned planner gets control back in
    between); then clearly inside again. With hysteresis: one takeover, and control back 0.5 s after
    the last tick just below the threshold."""
    name, limit, value = SIGNALS[signal]
    spike, below, clear = value(limit * 1.05), value(limit * 0.95), value(limit * 0.5)
    start, dither = [_set(name, clear)] * 5, ([_set(name, spike)] + [_set(name, below)] * 12) * 10
    script = start + dither + [_set(name, clear)] * 20
    plain = FallbackPlanner(Scripted(), SFMExpert(), FallbackConfig(release=1.0))
    assert _switches(_drive(plain, script)) == 20 and plain.takeovers == 10   # the chatter hysteresis removes
    planner = FallbackPlanner(Scripted(), SFMExpert())
    sources = _drive(planner, script)
    assert planner.takeovers == 1 and _switches(sources) == 2
    assert sources[:5] == ["proposer"] * 5 and sources[5:5 + len(dither)] == ["sfm"] * len(dither)
    assert sources[5 + len(dither):] == ["sfm"] * 9 + ["proposer"] * 11    # back 0.5 s after the last doubt
    assert planner.reasons == {FallbackReason.INPUT_SUPPORT if signal != "sigma" else FallbackReason.SIGMA: 10}


def test_a_signal_inside_the_release_band_does_not_take_over():
    """The trigger is unchanged: below the threshold the learned planner keeps driving."""
    planner = FallbackPlanner(Scripted(), SFMExpert())
    sources = _drive(planner, [_set("support_gap", 0.95 * LIMITS.max_support_gap)] * 40)
    assert sources == ["proposer"] * 40 and planner.takeovers == 0 and planner.fallback_ticks == 0


def test_the_collision_check_hands_back_only_when_clear_over_a_longer_horizon():
    """Straight at an obstacle 0.72 m beyond the margin: at 0.8 m/s contact in 0.9 s (inside the 1 s
    horizon), at 0.64 m/s in 1.125 s (outside it but inside the 1.25 s release horizon), at 0.48 m/s
    in 1.5 s (clear of both)."""
    assert LIMITS.released().horizon == pytest.approx(1.25)
    centre = 3.0 + 0.72 + 0.4 + ROBOT_RADIUS + LIMITS.margin
    view = _view(robot=(0.0, 3.0), obstacles=((0.0, centre, 0.4, 0.0, 0.0),))
    fast, slower, slow = (_set("twist", Twist(0.0, v)) for v in (0.8, 0.64, 0.48))
    assert _reason(Proposer(twist=Twist(0.0, 0.64)), view) is None           # alone, 0.64 m/s is trusted
    planner = FallbackPlanner(Scripted(), SFMExpert())
    sources = _drive(planner, [fast] + [slower] * 30 + [slow] * 20, view=view)
    assert planner.takeovers == 1 and planner.reasons == {FallbackReason.COLLISION_AHEAD: 1}
    assert sources == ["sfm"] * 40 + ["proposer"] * 11                       # back 0.5 s after the last 0.64


@pytest.mark.parametrize("dt", [0.25, 0.1, 0.05])
def test_the_hold_is_in_seconds_whatever_the_control_period(dt):
    """A failed check at t = 1 s, then clean ones: the learned planner drives again from t = 1.5 s at
    4, 10 and 20 Hz alike (2, 5 or 10 expert ticks after the failed one)."""
    ticks = round(3.0 / dt)
    script = [_set("support_gap", 2.0)] + [_set("support_gap", 0.0)] * ticks
    planner = FallbackPlanner(Scripted(), SFMExpert(), FallbackConfig(hold=0.5))
    sources = _drive(planner, script, dt=dt, t0=1.0)
    back = sources.index("proposer")
    assert back * dt == pytest.approx(0.5) and sources[back:] == ["proposer"] * (len(sources) - back)
    assert planner.fallback_ticks == back and planner.takeovers == 1
    every = round(0.75 / dt)                                # 3 s at the threshold: a spike every 0.75 s
    dithering = ([_set("support_gap", 1.05)] + [_set("support_gap", 0.95)] * (every - 1)) * 4
    planner.reset()
    assert set(_drive(planner, dithering, dt=dt)) == {"sfm"} and planner.takeovers == 1


def test_the_release_factor_is_checked():
    assert FallbackConfig(release=1.0).released() == FallbackConfig(release=1.0)
    for bad in (0.0, -0.5, 1.5, math.nan):
        with pytest.raises(ConfigError, match="release"):
            FallbackConfig(release=bad)
    with pytest.raises(ConfigError, match="hold"):
        FallbackConfig(hold=-1.0)


def _drive_along(planner: FallbackPlanner, ys: list[float], goal=(0.0, 13.0), dt: float = 0.05) -> list[str]:
    """Step ``planner`` with the robot at (0, y) for each y in turn, every ``dt`` s; the sources."""
    sources = []
    for i, y in enumerate(ys):
        planner.step(_view(robot=(0.0, y), goal=goal, obstacles=(), time=i * dt))
        sources.append(planner.last_source)
    return sources


def _moving(y0: float, seconds: float, speed: float, dt: float = 0.05) -> list[float]:
    return [y0 + speed * dt * i for i in range(round(seconds / dt))]


def test_a_stall_away_from_the_goal_hands_over_and_progress_hands_back():
    """0.5 m/s for 2 s, stopped for 3 s, then 0.5 m/s again (20 Hz). Over the 2 s window the progress
    falls below 0.21 m 1.6 s after the stop (tick 72: the expert drives) and is back above it 0.45 s
    after the robot moves again (tick 109); the hand-back needs 0.2625 m (0.21 / release), reached at
    tick 111, and the 0.5 s hold after the last doubt (tick 110) gives control back at tick 120."""
    moving = _moving(1.0, 2.0, 0.5)
    stopped = [moving[-1] + 0.025] * 60
    again = _moving(stopped[-1], 3.0, 0.5)
    planner = FallbackPlanner(Scripted(), SFMExpert(), FallbackConfig(stall_window=2.0, stall_progress=0.21))
    sources = _drive_along(planner, moving + stopped + again)
    assert sources.index("sfm") == 72 and planner.reasons == {FallbackReason.STALL: 109 - 72}
    assert sources == ["proposer"] * 72 + ["sfm"] * (120 - 72) + ["proposer"] * (len(sources) - 120)
    assert planner.takeovers == 1


def test_no_stall_near_the_goal_or_without_a_window():
    """Stopped 0.4 m from the goal (braking onto it) is no stall; nor is anything with stall_window 0."""
    near = [12.6] * 100
    planner = FallbackPlanner(Scripted(), SFMExpert(), FallbackConfig(stall_window=2.0))
    assert set(_drive_along(planner, near)) == {"proposer"}
    planner = FallbackPlanner(Scripted(), SFMExpert(), FallbackConfig())
    assert set(_drive_along(planner, [3.0] * 100)) == {"proposer"}
    planner = FallbackPlanner(Scripted(), SFMExpert(), FallbackConfig(stall_window=2.0))
    assert _drive_along(planner, [3.0] * 100).count("sfm") == 100 - 40


def test_the_stall_settings_are_checked():
    for field, bad in (("stall_window", -1.0), ("stall_window", math.inf), ("stall_progress", 0.0),
                       ("stall_progress", math.nan), ("periods_in_horizon", -1.0), ("max_crowd_period", -0.1),
                       ("max_crowd_period", math.nan)):
        with pytest.raises(ConfigError, match=field):
            FallbackConfig(**{field: bad})


def test_the_collision_horizon_grows_by_the_control_period_read_from_the_views():
    """Straight at an obstacle at 0.8 m/s with contact 0.6 s ahead: outside a 0.5 s horizon; at 4 Hz
    with one period added (0.75 s) it is a collision ahead from the second view on (the first has
    no period yet); at 20 Hz (0.55 s) it is not."""
    centre = 3.0 + 0.8 * 0.6 + 0.4 + ROBOT_RADIUS
    view = _view(robot=(0.0, 3.0), obstacles=((0.0, centre, 0.4, 0.0, 0.0),))
    config = FallbackConfig(horizon=0.5, margin=0.0, periods_in_horizon=1.0)
    for dt, expected in ((0.25, ["proposer", "sfm", "sfm"]), (0.05, ["proposer"] * 3)):
        planner = FallbackPlanner(Scripted(twist=Twist(0.0, 0.8)), SFMExpert(), config)
        assert _drive(planner, [_set("support_gap", 0.0)] * 3, dt=dt, view=view) == expected
    plain = FallbackPlanner(Scripted(twist=Twist(0.0, 0.8)), SFMExpert(), replace(config, periods_in_horizon=0.0))
    assert _drive(plain, [_set("support_gap", 0.0)] * 3, dt=0.25, view=view) == ["proposer"] * 3


CROWDED = _view(obstacles=(), pedestrians=((3.0, 9.0, 0.3, 0.0, 0.0),))
"""A person standing well clear of the robot's way: no other check fails."""


@pytest.mark.parametrize("dt, expert_ticks", [(0.25, 5), (0.15, 0), (0.1, 0), (0.05, 0)])
def test_beyond_the_longest_control_period_in_a_crowd_the_expert_drives(dt, expert_ticks):
    """With ``max_crowd_period`` 0.15 s and a person in view the expert drives from the second view
    on at 4 Hz (the first has no period yet) and the reason is ``period``; at 0.15 s and faster the
    model keeps driving."""
    planner = FallbackPlanner(Scripted(), SFMExpert(), FallbackConfig(max_crowd_period=0.15))
    sources = _drive(planner, [_set("support_gap", 0.0)] * 6, dt=dt, view=CROWDED)
    assert sources.count("sfm") == expert_ticks and sources[0] == "proposer"
    assert planner.reasons[FallbackReason.PERIOD] == expert_ticks
    assert str(FallbackReason.PERIOD) == "period"


def test_the_period_check_needs_people_in_view_and_a_period_not_a_pause():
    """Without people (a room of obstacles, where the learner was as good at 4 Hz) the model keeps
    driving at 4 Hz; a gap beyond MAX_PERIOD (a paused loop) does not hand over; after a spell at
    4 Hz among people the model drives again at 20 Hz once its proposals passed for ``hold`` s."""
    ok = _set("support_gap", 0.0)
    config = FallbackConfig(max_crowd_period=0.15, hold=0.5)
    assert _drive(FallbackPlanner(Scripted(), SFMExpert(), config), [ok] * 4, dt=0.25) == ["proposer"] * 4
    planner = FallbackPlanner(Scripted(), SFMExpert(), config)
    assert _drive(planner, [ok] * 2, dt=1.0, view=CROWDED) == ["proposer"] * 2
    slow = _drive(planner, [ok] * 3, dt=0.25, t0=2.0, view=CROWDED)
    fast = _drive(planner, [ok] * 14, dt=0.05, t0=2.55, view=CROWDED)
    assert slow == ["proposer", "sfm", "sfm"]
    assert fast == ["sfm"] * 9 + ["proposer"] * 5  # the last doubt at 2.5 s, handed back at 3.0 s
    unlimited = FallbackPlanner(Scripted(), SFMExpert(), FallbackConfig())
    assert _drive(unlimited, [ok] * 4, dt=0.25, view=CROWDED) == ["proposer"] * 4


class EagerVO:
    """``vo`` without ``observe``: the guard then steps it on every tick, as it does the SFM expert."""

    name = "vo"

    def __init__(self):
        from services.local_planner.vo import VOPlanner
        self.inner = VOPlanner()

    def reset(self):
        self.inner.reset()

    def step(self, view):
        return self.inner.step(view)


def test_an_expert_that_only_observes_while_the_model_drives_gives_the_same_episode():
    """``vo`` carries only the control period between views, so the guard plans with it only on
    the ticks it drives: bit for bit the episode of stepping it on every tick."""
    from services.local_planner.registry import CROWD_FALLBACK
    scenario = scenarios.generate("circle-crossing", 1, 1)[0]  # vo drives 7 of 44 ticks at 4 Hz
    config = FallbackConfig(**{**CROWD_FALLBACK, "max_crowd_period": 0.0})  # else vo drives every tick at 4 Hz
    lazy = FallbackPlanner(registry.make("cnp-crowd"), registry.make("vo"), config)
    eager = FallbackPlanner(registry.make("cnp-crowd"), EagerVO(), config)
    assert lazy._lazy_expert and not eager._lazy_expert
    a, b = run_episode(scenario, lazy, dt=0.25), run_episode(scenario, eager, dt=0.25)
    assert 0 < lazy.fallback_ticks < lazy.ticks  # both drove
    assert np.array_equal(a.robot, b.robot) and np.array_equal(a.commands, b.commands, equal_nan=True)
    assert lazy.fallback_ticks == eager.fallback_ticks


def test_the_command_says_why_the_expert_drove():
    """``fallback_reason`` (what the local planner node puts in each command's ``reason``): the
    failed check's name, ``hold`` while the expert keeps the wheel, empty while the learned one drives."""
    from services.local_planner.node import fallback_reason

    planner = FallbackPlanner(registry.make("cnp-local"), registry.make("sfm"), FallbackConfig(hold=0.5))
    planner.step(_view(time=1.0))
    assert fallback_reason(planner) == ""
    planner.step(_view(goal=(0.0, -1000.0), time=1.05))
    assert fallback_reason(planner) == "input_support"
    planner.step(_view(time=1.1))
    assert planner.last_source == "sfm" and fallback_reason(planner) == "hold"
    assert fallback_reason(registry.make("sfm")) == ""
