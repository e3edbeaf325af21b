"""DAgger collection: a driver navigator drives, the SFM expert labels every state it visits."""

from __future__ import annotations

import numpy as np
import pytest

from helpers import socnav
from services.learning.collect import collect
from services.learning.dagger import ExpertLabels, collect_dagger
from services.local_planner.expert.scalar import SFMExpert
from services.local_planner.learned import WEIGHTS, PathCNPLocalPlanner
from services.stack.inprocess import run_episode
from shared import scenarios
from shared.checkpoint_file import CheckpointError
from shared.dataset import Demonstrations
from shared.planning import WorldView


def test_an_expert_driver_labels_its_own_demonstrations():
    """With the noise-free expert as driver and no path, the labels are the commands it applied,
    so the DAgger set equals the expert's own demonstrations, sample for sample."""
    suite = scenarios.generate("paper", 3, 41)
    labelled = collect_dagger(suite, "sfm", workers=1, progress=False)
    demos = collect(suite, noise_std=0.0, workers=1, progress=False, engine="sim")
    assert labelled.samples == demos.samples and len(labelled) == 3
    np.testing.assert_array_equal(labelled.robot, demos.robot)
    np.testing.assert_allclose(labelled.commands[:, :2], demos.commands[:, :2], atol=1e-12)
    assert labelled.meta["source"] == "dagger" and labelled.meta["driver_success_rate"] == 1.0


def test_learned_driver_states_get_the_experts_answers():
    """A learned driver's episode: the states are the driver's, each label is what a fresh
    expert commands when replayed on those views without the path, and they differ from what the
    driver applied."""
    scenario = scenarios.generate("multi", 1, 43)[0]
    labels = ExpertLabels(PathCNPLocalPlanner(), SFMExpert(seed=scenario.seed))
    result = run_episode(scenario, labels)
    assert len(labels.labels) == len(result.times) - 1
    applied = result.twists[:-1, :2]
    label = np.array(labels.labels)[:, :2]
    assert np.all(np.isfinite(label)) and np.abs(applied - label).max() > 0.05
    replay = SFMExpert(seed=scenario.seed)
    replay.reset()
    for k in (0, 1, 2):
        view = view_at(result, k, scenario)
        twist = replay.step(view)
        assert np.allclose((twist.vx, twist.vy), label[k], atol=1e-12)


def view_at(result, k: int, scenario: scenarios.Scenario) -> WorldView:
    """The view of tick ``k`` of a recorded episode, without a path."""
    room = scenario.room
    return WorldView(time=float(result.times[k]), robot=result.robot[k], goal=np.array(scenario.robot.goal),
                     obstacles=result.obstacles[k], pedestrians=result.pedestrians[k],
                     room=np.array([room.x_min, room.x_max, room.y_min, room.y_max]))


def test_workers_do_not_change_the_labels():
    suite = scenarios.generate("multi", 4, 47)
    one = collect_dagger(suite, "cnp-path", "cnp", workers=1, progress=False)
    two = collect_dagger(suite, "cnp-path", "cnp", workers=2, progress=False)
    for name in ("robot", "commands", "obstacles", "offsets"):
        np.testing.assert_array_equal(getattr(one, name), getattr(two, name))


def test_collect_driver_cli(tmp_path):
    out = tmp_path / "dagger.npz"
    done = socnav("collect", "--family", "paper", "--count", "2", "--seed", "49", "--out", str(out),
                  "--driver", "cnp-path", "--global-planner", "cnp", "--no-progress")
    assert done.returncode == 0, done.stderr
    data = Demonstrations.load(out)
    assert len(data) == 2 and data.meta["driver"] == "cnp-path" and data.meta["global_planner"] == "cnp"
    for args, flag in ((("--driver", "teleport"), "--driver: unknown navigator 'teleport'"),
                       (("--driver", "cnp-path", "--global-planner", "warp"), "--global-planner: unknown"),
                       (("--global-planner", "cnp"), "--driver-weights/--global-planner: only with --driver"),
                       (("--driver", "sfm", "--engine", "batch"), "--engine batch")):
        done = socnav("collect", "--family", "paper", "--count", "1", "--seed", "1", "--out", str(out), *args)
        assert done.returncode != 0 and flag in done.stderr, done.stderr


def test_a_scene_switch_driver_drives_with_the_given_crowd_model(tmp_path):
    """``--driver-weights`` of ``cnp-nofallback`` is its crowd model (the one DAgger retrains):
    a copy of the shipped file gives the shipped episodes, a different model other ones."""
    suite = scenarios.generate("circle-crossing", 2, 51)
    shipped = collect_dagger(suite, "cnp-nofallback", workers=1, progress=False, expert="vo")
    copy = tmp_path / "copy.pt"
    copy.write_bytes((WEIGHTS / "cnp_crowd.pt").read_bytes())
    same = collect_dagger(suite, "cnp-nofallback", driver_weights=copy, workers=1, progress=False, expert="vo")
    np.testing.assert_array_equal(same.robot, shipped.robot)
    other = tmp_path / "other.pt"
    other.write_bytes((WEIGHTS / "cnp_path.pt").read_bytes())
    with pytest.raises(CheckpointError, match="agent set"):
        collect_dagger(suite[:1], "cnp-nofallback", driver_weights=other, workers=1, progress=False, expert="vo")


def test_demonstrations_and_labels_at_another_control_period(tmp_path):
    """``--dt``: the expert (or the driver) commands every dt s, and the dataset says so."""
    suite = scenarios.generate("crowd", 1, 53)
    demos = collect(suite, workers=1, progress=False, expert="vo", dt=0.25, keep_failures=True)
    np.testing.assert_allclose(np.diff(demos.times)[:-1], 0.25)  # the last: where the episode ended
    assert demos.meta["dt"] == 0.25
    labelled = collect_dagger(suite, "cnp-nofallback", workers=1, progress=False, expert="vo", dt=0.1)
    np.testing.assert_allclose(np.diff(labelled.times)[:-1], 0.1)  # the last: where the episode ended
    assert labelled.meta["dt"] == 0.1
    out = tmp_path / "slow.npz"
    done = socnav("collect", "--family", "crowd", "--count", "1", "--seed", "53", "--expert", "vo",
                  "--keep-failures", "--dt", "0.25", "--out", str(out), "--no-progress")
    assert done.returncode == 0, done.stderr
    np.testing.assert_allclose(Demonstrations.load(out).robot, demos.robot, atol=1e-5)  # stored as float32
    for args, flag in ((("--dt", "0"), "--dt"), (("--dt", "0.1", "--engine", "batch"), "--dt")):
        done = socnav("collect", "--family", "paper", "--count", "1", "--seed", "1", "--out", str(out), *args)
        assert done.returncode == 2 and flag in done.stderr, done.stderr
