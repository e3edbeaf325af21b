"""``vo-privileged``: the crowd's rolled tracks, contact times along them, and the planner's use of them."""

from __future__ import annotations

import numpy as np
import pytest

from services.local_planner.vo import VOPlanner, first_contact_times
from services.local_planner.vo_privileged import PrivilegedVO, track_contact_times
from services.stack.inprocess import Episode, roll_crowd, run_episode
from shared import scenarios
from shared.errors import ConfigError


def _scene(humans: int = 8, visible: bool = False, seed: int = 11):
    return scenarios.generate("circle-crossing", 1, seed, scenarios.FamilyOptions(humans=humans, visible=visible))[0]


def test_the_rolled_crowd_is_what_people_who_do_not_see_the_robot_do():
    """Invisible people: the roll without the robot equals the episode's people tick for tick,
    whatever the robot does; people who see the robot part from it once it is near them."""
    scenario, dt = _scene(), 0.25
    tracks = roll_crowd(scenario, dt, 40)
    episode = Episode(scenario, dt=dt)
    planner = VOPlanner()
    planner.reset()
    for tick in range(40):
        assert np.array_equal(episode.view.pedestrians[:, :2], tracks[tick, :, :2]), tick
        if episode.done:
            break
        episode.advance(planner.step(episode.view))
    seen = _scene(visible=True)
    tracks = roll_crowd(seen, dt, 80)
    episode = Episode(seen, dt=dt)
    planner.reset()
    while not episode.done and episode.tick < 80:
        episode.advance(planner.step(episode.view))
    assert not np.allclose(episode.view.pedestrians[:, :2], tracks[episode.tick, :, :2])


def test_straight_tracks_give_the_constant_velocity_contact_times():
    rng = np.random.default_rng(3)
    people = np.column_stack([rng.uniform(-4, 4, (12, 2)), np.full(12, 0.3), rng.uniform(-1, 1, (12, 2))])
    candidates = rng.uniform(-1, 1, (40, 2))
    period, steps = 0.25, 24
    tracks = people[None, :, :2] + np.arange(steps + 1)[:, None, None] * period * people[None, :, 3:5]
    reach = np.full(12, 0.5)
    along = track_contact_times(np.zeros(2), candidates, tracks, period, reach + people[:, 2])
    straight = first_contact_times(np.zeros(2), candidates, people, reach)
    horizon = steps * period
    assert np.isfinite(straight).sum() > 5 and np.isfinite(along).any()
    np.testing.assert_allclose(np.where(straight <= horizon, straight, np.inf), along, atol=1e-9)


def test_a_person_who_turns_is_met_where_the_straight_line_misses_them():
    """A person 2 m ahead walks across at 1 m/s for 1 s, then turns towards the robot's line: the
    straight prediction never meets them, the track does, at the hand-computed time."""
    period = 0.25
    times = np.arange(0, 4.01, period)
    person = np.array([[1.0 + min(t, 1.0) * 1.0 - max(t - 1.0, 0.0) * 1.0, 2.0] for t in times])  # out, then back
    tracks = person[:, None, :]
    robot_still = np.zeros((1, 2))
    reach = np.array([0.5])
    along = track_contact_times(np.array([0.0, 2.0]), robot_still, tracks, period, reach)
    # from x = 2 at t = 1 back at 1 m/s: the gap reaches 0.5 m at x = 0.5, t = 2.5 s
    assert along[0] == pytest.approx(2.5)
    straight = first_contact_times(np.array([0.0, 2.0]), robot_still, np.array([[1.0, 2.0, 0.0, 1.0, 0.0]]), reach)
    assert np.isinf(straight[0])


def test_unprepared_or_unmatched_views_are_planned_as_vo_plans_them():
    scenario = _scene()
    episode = Episode(scenario, dt=0.25)
    vo, privileged = VOPlanner(), PrivilegedVO()
    for planner in (vo, privileged):
        planner.reset()
    assert vo.step(episode.view) == privileged.step(episode.view)
    privileged.foresee(roll_crowd(_scene(seed=12), 0.25, 40), 0.25)  # another scene's crowd
    vo.reset()
    privileged.reset()
    assert vo.step(episode.view) == privileged.step(episode.view)


def test_it_is_a_teacher_in_process_and_refused_as_a_service(tmp_path):
    """The runner rolls the crowd for it (the same seed, the same episode) and it plans from the
    tracks; the local planner service refuses it, naming the flag."""
    scenario = _scene(humans=10)
    first = run_episode(scenario, PrivilegedVO(), dt=0.25)
    again = run_episode(scenario, PrivilegedVO(), dt=0.25)
    plain = run_episode(scenario, VOPlanner(), dt=0.25)
    assert np.array_equal(first.robot, again.robot)
    assert not np.array_equal(first.robot, plain.robot)
    from services.local_planner import node

    args = node.build_parser("socnav local-planner").parse_args(["--planner", "vo-privileged"])
    with pytest.raises(ConfigError, match="--planner vo-privileged: .*runs only in process"):
        node.run(args)


def test_it_demonstrates_and_labels_dagger_states():
    """``socnav collect --expert vo-privileged``: its demonstrations are its own episode (not
    ``vo``'s); as a DAgger labeller the runner rolls the crowd for it too."""
    from services.learning.collect import demonstrate
    from services.learning.dagger import ExpertLabels

    scenario = _scene(humans=10)
    own = demonstrate(scenario, expert="vo-privileged", dt=0.25)
    plain = demonstrate(scenario, expert="vo", dt=0.25)
    assert len(own.commands) and not np.array_equal(own.commands, plain.commands)
    labels = ExpertLabels(VOPlanner(), PrivilegedVO())
    assert labels.privileged and labels.foresight == PrivilegedVO().foresight
    run_episode(scenario, labels, dt=0.25)
    driven = run_episode(scenario, PrivilegedVO(), dt=0.25)
    assert len(labels.labels) > 1
    assert labels.labels[0] == pytest.approx(tuple(driven.twists[0])), "the first view is the same"


def test_the_compiled_contact_times_are_the_numpy_ones_bit_for_bit():
    """Random tracks that turn, people overlapping the robot at the start or later, still ones."""
    from services.local_planner.vo_privileged import track_contact_times_numpy

    rng = np.random.default_rng(5)
    for trial in range(20):
        people, steps = int(rng.integers(1, 15)), int(rng.integers(1, 20))
        period = float(rng.choice([0.05, 0.1, 0.25]))
        start = rng.uniform(-3, 3, (people, 2))
        tracks = start[None] + np.cumsum(rng.uniform(-1, 1, (steps + 1, people, 2)) * period, axis=0)
        tracks[:, : people // 3] = tracks[:1, : people // 3]  # some stand still
        candidates = np.vstack([np.zeros((1, 2)), rng.uniform(-1, 1, (30, 2))])
        reach = rng.uniform(0.3, 1.0, people)
        position = rng.uniform(-1, 1, 2)
        compiled = track_contact_times(position, candidates, tracks, period, reach)
        reference = track_contact_times_numpy(position, candidates, tracks, period, reach)
        assert np.array_equal(compiled, reference), trial
