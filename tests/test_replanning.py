"""The Replanner keeps the plan useful: each trigger (stalled, off corridor, blocked, crossing) fires
exactly when its condition holds, never sooner than the minimum interval, moving obstacles are
planned round where they will be, plans that pass too close are rejected, sigma reaches the local
planner, and closed-loop runs replan reproducibly."""

from __future__ import annotations

import numpy as np
import pytest

from services.global_planner import core, registry
from services.global_planner.core import Candidate, ReplanConfig, Replanner, ReplanReason, StraightPlanner
from services.global_planner.registry import make_replanner
from services.local_planner.registry import make
from services.stack.inprocess import run_episode
from shared.errors import SocnavError
from shared.messages import Goal, Obstacles, ObstacleState, PlannedPath, RobotState, Room
from shared.planning import ROBOT_RADIUS, WorldView, view_from_messages
from shared.scenarios import generate

GOAL = (0.0, 13.0)
DT = 0.05


def _view(robot=(0.0, 0.0), time=0.0, obstacles=(), goal=GOAL) -> WorldView:
    return WorldView(time=time, robot=np.array([*robot, 0.0, 0.0, 0.0, 0.0]), goal=np.array(goal, float),
                     obstacles=np.array(obstacles, float).reshape(-1, 5), pedestrians=np.zeros((0, 5)),
                     room=core.DEFAULT_ROOM)


class _Sigma(StraightPlanner):
    """The straight line with a fixed per-axis sigma (a stand-in for an unsure planner)."""

    name = "sigma"

    def __init__(self, sigma: float):
        super().__init__()
        self.sigma = sigma

    def plan(self, start, goal, obstacles, room=core.DEFAULT_ROOM):
        points, _ = super().plan(start, goal, obstacles, room)
        return points, np.full_like(points, self.sigma)


class _Bent:
    """A path from start to goal through ``via`` (to pass an obstacle at a chosen distance)."""

    name = "bent"

    def __init__(self, via):
        self.via = np.asarray(via, float)

    def plan(self, start, goal, obstacles, room=core.DEFAULT_ROOM):
        t = np.linspace(0.0, 1.0, 51)[:, None]
        points = np.vstack([start + t * (self.via - start), self.via + t[1:] * (np.asarray(goal) - self.via)])
        return points, np.zeros_like(points)


def _drive(replanner, positions, start=0.0, obstacles=()) -> list[ReplanReason | None]:
    """Feed one view per tick (robot at each position); the reason of each tick's plan or None."""
    reasons = []
    for k, robot in enumerate(positions):
        planned = replanner.update(_view(robot, start + k * DT, obstacles))
        reasons.append(replanner.last_reason if planned else None)
    return reasons


def test_a_new_goal_plans_at_once_and_the_same_goal_does_not():
    replanner = Replanner(StraightPlanner())
    assert replanner.update(_view()) and replanner.last_reason is ReplanReason.NEW_GOAL
    assert not replanner.update(_view(robot=(0.0, 0.1), time=0.1, goal=(0.03, 13.0)))
    assert replanner.update(_view(robot=(0.0, 0.1), time=0.2, goal=(1.0, 13.0)))
    assert replanner.reasons == {ReplanReason.NEW_GOAL: 2} and str(ReplanReason.NEW_GOAL) == "new_goal"


def test_a_period_plans_when_it_has_passed():
    replanner = Replanner(StraightPlanner(), replan_period=2.0)
    reasons = _drive(replanner, [(0.0, 0.1 * k) for k in range(41)])
    assert [k for k, r in enumerate(reasons) if r] == [0, 40] and reasons[40] is ReplanReason.PERIOD


def test_stalled_fires_after_stall_time_without_progress_and_again_only_after_another():
    replanner = Replanner(StraightPlanner())
    reasons = _drive(replanner, [(0.0, 0.0)] * 121)
    assert [k for k, r in enumerate(reasons) if r] == [0, 60, 120]
    assert replanner.reasons == {ReplanReason.NEW_GOAL: 1, ReplanReason.STALLED: 2}


def test_slow_progress_and_waiting_at_the_goal_are_not_stalled():
    slow = Replanner(StraightPlanner())
    assert _drive(slow, [(0.0, 0.1 * k * DT) for k in range(400)]).count(None) == 399
    at_goal = Replanner(StraightPlanner())
    assert _drive(at_goal, [(0.0, 12.8)] * 200).count(None) == 199


def test_progress_is_arc_length_along_the_path_not_distance_to_the_goal():
    """Going round a bend moves away from the goal's line but along the path: not stalled."""
    replanner = Replanner(_Bent((3.0, 0.0)), config=ReplanConfig(corridor=0.0))
    assert replanner.update(_view())
    reasons = _drive(replanner, [(0.02 * k, 0.0) for k in range(1, 140)], start=DT)
    assert reasons.count(None) == len(reasons)


@pytest.mark.parametrize("sigma, inside, outside", [(0.0, 0.59, 0.61), (0.1, 0.88, 0.89)])
def test_off_corridor_fires_beyond_the_half_width_plus_k_sigma(sigma, inside, outside):
    """Half-width = corridor (0.6 m) + corridor_sigma (2) * |sigma| (0.1 m per axis: 0.141 m)."""
    for offset, fires in ((inside, False), (outside, True)):
        replanner = Replanner(_Sigma(sigma))
        assert replanner.update(_view())
        planned = replanner.update(_view(robot=(offset, 2.0), time=1.5))
        assert planned is fires and replanner.reasons[ReplanReason.OFF_CORRIDOR] == int(fires)
    assert np.allclose(replanner.points[0], [outside, 2.0]), "plans from the robot's position"


def test_no_trigger_fires_sooner_than_the_minimum_interval():
    replanner = Replanner(StraightPlanner())
    assert replanner.update(_view())
    reasons = _drive(replanner, [(1.0, 0.0)] * 30, start=DT)
    assert [k for k, r in enumerate(reasons) if r] == [19] and reasons[19] is ReplanReason.OFF_CORRIDOR
    assert replanner.planned_at == pytest.approx(1.0)


ON_PATH = (0.0, 6.0, 0.3, 0.0, 0.0)


@pytest.mark.parametrize("obstacle, fires", [
    (ON_PATH, True),                                                   # appeared on the path ahead
    ((0.3 + ROBOT_RADIUS + 0.04, 6.0, 0.3, 0.0, 0.0), True),           # within the margin
    ((0.3 + ROBOT_RADIUS + 0.06, 6.0, 0.3, 0.0, 0.0), False),          # beyond it
    ((0.0, 1.0, 0.3, 0.0, 0.0), False),                                # behind the robot
    ((0.0, 6.0, 0.3, 0.0, 0.5), False),                                # moving: the crossing trigger's
])
def test_blocked_fires_for_a_new_static_obstacle_on_the_path_ahead(obstacle, fires):
    replanner = Replanner(StraightPlanner(), config=ReplanConfig(moving_horizon=0.0))
    assert replanner.update(_view())
    planned = replanner.update(_view(robot=(0.0, 3.0), time=1.5, obstacles=(obstacle,)))
    assert planned is fires and replanner.reasons[ReplanReason.BLOCKED] == int(fires)


def test_blocked_compares_with_the_obstacles_planned_with():
    known = Replanner(_Bent((1.2, 6.0)))
    assert known.update(_view(obstacles=(ON_PATH,)))
    assert known.points[50].tolist() == [1.2, 6.0]
    moved = (1.2, 6.0, 0.3, 0.0, 0.0)
    assert not known.update(_view(robot=(0.5, 3.0), time=1.5, obstacles=(ON_PATH,)))
    assert known.update(_view(robot=(0.5, 3.0), time=1.6, obstacles=(moved,)))
    assert known.last_reason is ReplanReason.BLOCKED


def test_a_moving_obstacle_is_planned_where_it_will_be_as_a_disc_over_its_next_seconds():
    config = ReplanConfig()
    replanner = Replanner(StraightPlanner())
    static, crossing = (2.0, 4.0, 0.3, 0.0, 0.0), (-1.0, 2.0, 0.4, 0.5, 0.0)
    planned = replanner.predicted(_view(obstacles=(static, crossing)))
    assert planned[0].tolist() == list(static)
    gap = np.hypot(-1.0, 2.0) - 0.4 - ROBOT_RADIUS
    closing = 0.5 * 1.0 / np.hypot(-1.0, 2.0)                          # it comes 0.22 m/s nearer
    tau = gap / (config.moving_speed + closing)
    assert 0.0 < tau < config.moving_horizon
    x = -1.0 + 0.5 * (tau + 0.5 * config.moving_sweep)
    assert planned[1].tolist() == pytest.approx([x, 2.0, 0.4 + 0.25 * config.moving_sweep, 0.5, 0.0])
    distant = replanner.predicted(_view(obstacles=((-3.0, 9.0, 0.4, 0.5, 0.0),)))
    assert distant[0, 0] == pytest.approx(-3.0 + 0.5 * (config.moving_horizon + 0.5 * config.moving_sweep))
    far = replanner.predicted(_view(obstacles=((3.0, 12.0, 0.4, 0.5, 0.0),)))
    assert far[0, 0] == pytest.approx(core.DEFAULT_ROOM[1] - 0.4)        # kept in the room
    off = Replanner(StraightPlanner(), config=ReplanConfig(moving_horizon=0.0))
    assert off.predicted(_view(obstacles=(crossing,))).tolist() == [list(crossing)]


@pytest.mark.parametrize("obstacle, fires", [
    ((-2.5, 6.0, 0.3, 0.5, 0.0), True),                                # crossing the path ahead
    ((2.5, 6.0, 0.3, 0.5, 0.0), False),                                # moving away from it
    ((-2.5, 1.0, 0.3, 0.5, 0.0), False),                               # crossing behind the robot
    ((-2.5, 6.0, 0.3, 0.03, 0.0), False),                              # too slow: the blocked trigger's
])
def test_crossing_fires_when_a_moving_obstacle_will_be_on_the_path_ahead(obstacle, fires):
    replanner = Replanner(StraightPlanner())
    assert replanner.update(_view())
    planned = replanner.update(_view(robot=(0.0, 3.0), time=1.5, obstacles=(obstacle,)))
    assert planned is fires and replanner.reasons[ReplanReason.CROSSING] == int(fires)
    early = Replanner(StraightPlanner())
    assert early.update(_view()) and not early.update(_view(robot=(0.0, 3.0), time=0.5, obstacles=(obstacle,)))
    off = Replanner(StraightPlanner(), config=ReplanConfig(moving_horizon=0.0))
    assert off.update(_view()) and not off.update(_view(robot=(0.0, 3.0), time=1.5, obstacles=(obstacle,)))


def test_the_shipped_cnp_passes_behind_an_obstacle_crossing_its_line():
    """An obstacle left of the line at y = 4 moves right at 0.4 m/s: planned round where it is now,
    the path passes it on the right, into where it is going; planned round where it will be, on
    the left, behind it."""
    crossing = (-0.8, 4.0, 0.4, 0.4, 0.0)
    now = Replanner(make_replanner("cnp").planner, config=ReplanConfig(moving_horizon=0.0))
    ahead = make_replanner("cnp")
    for replanner in (now, ahead):
        assert replanner.update(_view(obstacles=(crossing,))) and replanner.source == "cnp"
    beside = [np.interp(4.0, r.points[:, 1], r.points[:, 0]) for r in (now, ahead)]
    assert beside[0] > 0.4 and beside[1] < -0.8, beside


def test_a_plan_too_close_to_a_static_obstacle_is_rejected_for_the_fallback():
    obstacle = (1.0, 6.0, 0.3, 0.0, 0.0)
    edge = 1.0 - 0.3 - ROBOT_RADIUS
    close = Replanner(_Bent((edge - 0.03, 6.0)))
    assert close.update(_view(obstacles=(obstacle,)))
    assert close.source == "straight" and close.rejected == 1
    clear = Replanner(_Bent((edge - 0.06, 6.0)))
    assert clear.update(_view(obstacles=(obstacle,))) and clear.source == "bent" and clear.rejected == 0
    moving = Replanner(_Bent((edge - 0.03, 6.0)))
    assert moving.update(_view(obstacles=((1.0, 6.0, 0.3, 0.4, 0.0),))) and moving.source == "bent"


def test_when_no_plan_is_clear_the_one_with_most_clearance_is_kept():
    on_line = (0.0, 6.0, 0.3, 0.0, 0.0)
    replanner = Replanner(_Bent((0.3 + ROBOT_RADIUS + 0.02, 6.0)))
    assert replanner.update(_view(obstacles=(on_line,)))
    assert replanner.source == "bent" and replanner.rejected == 2


def test_a_cnp_candidate_too_close_is_not_collision_free_and_loses_to_a_clear_one():
    def candidate(gap, cost):
        return Candidate([], np.zeros((2, 2)), np.zeros((2, 2)), gap, 1.0, cost, core.CLEARANCE_MARGIN)
    grazing, clear = candidate(0.03, 10.0), candidate(0.08, 12.0)
    assert not grazing.collision_free and clear.collision_free
    planner = make_replanner("cnp").planner
    assert planner.choose([grazing, clear]) is clear
    assert planner.choose([grazing, candidate(-0.1, 1.0)]) is grazing


def test_the_shipped_cnp_keeps_the_margin_round_a_blocking_obstacle():
    replanner = make_replanner("cnp")
    assert replanner.update(_view(obstacles=((0.05, 6.0, 0.45, 0.0, 0.0),)))
    assert replanner.source == "cnp"
    assert core.clearance(replanner.points, np.array([[0.05, 6.0, 0.45, 0.0, 0.0]])) > core.CLEARANCE_MARGIN


def test_config_errors_name_the_field():
    with pytest.raises(SocnavError, match="ReplanConfig.corridor"):
        ReplanConfig(corridor=-1.0)
    with pytest.raises(SocnavError, match="replan_period"):
        Replanner(StraightPlanner(), replan_period=float("nan"))


def test_sigma_travels_with_the_path_to_the_local_planner():
    """The chosen plan's per-point sigma: in the in-process view and through the PlannedPath message."""
    replanner = make_replanner("cnp")
    view = _view(obstacles=((0.05, 6.0, 0.45, 0.0, 0.0),))
    assert replanner.update(view) and replanner.sigmas.max() > 0.0
    assert np.array_equal(replanner.with_path(view).path_sigma, replanner.sigmas)
    message = PlannedPath.from_msgpack(replanner.message(0.0, 0).to_msgpack())
    room = Room(x_min=-4.0, x_max=4.0, y_min=-1.0, y_max=14.0)
    seen = view_from_messages(RobotState(stamp=0.0, seq=0, x=0.0, y=0.0, theta=0.0, vx=0.0, vy=0.0, omega=0.0),
                              Goal(stamp=0.0, seq=0, x=0.0, y=13.0),
                              Obstacles(stamp=0.0, seq=0, room=room,
                                        obstacles=(ObstacleState(id=0, x=0.05, y=6.0, radius=0.45),)),
                              None, message)
    assert np.array_equal(seen.path, replanner.points) and np.array_equal(seen.path_sigma, replanner.sigmas)


def test_the_same_views_give_the_same_plans():
    positions = [(0.0, 0.0)] * 70 + [(0.9, 2.0)] * 30
    obstacles = ((0.05, 6.0, 0.45, 0.0, 0.0),)
    runs = []
    for _ in range(2):
        replanner = make_replanner("cnp")
        reasons = _drive(replanner, positions, obstacles=obstacles)
        runs.append((reasons, replanner.points.copy(), replanner.sigmas.copy()))
    assert runs[0][0] == runs[1][0] and ReplanReason.STALLED in runs[0][0]
    assert np.array_equal(runs[0][1], runs[1][1]) and np.array_equal(runs[0][2], runs[1][2])


class _Timed(Replanner):
    """A Replanner that also keeps the sim times it planned at."""

    def reset(self) -> None:
        super().reset()
        self.times: list[float] = []

    def update(self, view: WorldView) -> bool:
        planned = super().update(view)
        if planned:
            self.times.append(view.time)
        return planned


def _multi_static(index: int):
    return generate("multi-static", 20, 2026)[index]


def test_replanning_rescues_a_run_the_first_plan_leaves_stuck():
    """multi-static 2026 #11: the expert following the first CNP plan times out; replanning on
    stalled progress and leaving the corridor reaches the goal, reproducibly."""
    scenario = _multi_static(11)
    never = ReplanConfig(stall_time=0.0, corridor=0.0, block_margin=0.0)
    first_plan_only = make_replanner("cnp")
    first_plan_only.config = never
    assert run_episode(scenario, make("sfm"), global_planner=first_plan_only).outcome.value == "timeout"
    results = []
    for _ in range(2):
        replanner = make_replanner("cnp")
        results.append((run_episode(scenario, make("sfm"), global_planner=replanner), dict(replanner.reasons)))
    (first, reasons), (again, reasons_again) = results
    assert first.outcome.value == "success" and reasons == reasons_again
    assert reasons[ReplanReason.NEW_GOAL] == 1 and sum(reasons.values()) > 1
    assert np.array_equal(first.robot, again.robot)


def test_where_the_expert_alone_times_out_replanning_on_the_stall_is_spaced():
    """multi-static 2026 #2 (the expert alone times out): the CNP's plans miss the start, so the
    straight line is kept; the robot stalls and is replanned for every stall_time, no faster."""
    scenario = _multi_static(2)
    assert run_episode(scenario, make("sfm")).outcome.value == "timeout"
    replanner = _Timed(registry.make("cnp"), fallback=StraightPlanner())
    result = run_episode(scenario, make("sfm"), global_planner=replanner)
    assert result.outcome.value == "timeout" and replanner.reasons[ReplanReason.STALLED] >= 2
    assert np.diff(replanner.times[1:]).min() >= replanner.config.stall_time - 1e-9
