"""The path-conditioned local CNP (``cnp-path``): its context from hand-made paths, train and run
building that context by the same maths, a tiny model trained end to end and kept to the planner
contract, clear errors, and the shipped model steering to the side its path takes."""

from __future__ import annotations

import numpy as np
import pytest

from services.learning.collect import collect
from services.learning.train import train
from services.learning.train_path_local import trajectory_context
from services.local_planner import registry
from services.local_planner.inputs import features, view_features
from services.local_planner.learned import (
    PATH_CONTEXT_POINTS,
    WEIGHTS,
    TANGENT_CHORD,
    PathCNPLocalPlanner,
    path_context,
)
from shared import scenarios
from shared.polyline import along, arc_length, tangents
from shared.checks import check_local_planner, view
from shared.errors import ConfigError
from shared.model import CheckpointError, load_checkpoint, save_checkpoint

NAMES = ("goal", "goal_direction", "obstacle", "walls")
ROOM = np.array([-4.0, 4.0, -1.0, 14.0])
OBSTACLE = np.array([[0.0, 4.0, 0.4, 0.0, 0.0]])
FEW = {"steps": 12, "batch": 64, "hidden": (16, 16), "latent": 16, "eval_every": 5, "path_blend": 0.5}


def straight(y_end: float = 10.0) -> np.ndarray:
    return np.stack([np.zeros(101), np.linspace(0.0, y_end, 101)], axis=1)


def bow(side: float) -> np.ndarray:
    """A path from (0, 0) to (0, 8) bowing 1 m to ``side`` (+1 right of travel, -1 left)."""
    y = np.linspace(0.0, 8.0, 101)
    return np.stack([side * np.sin(np.pi * y / 8.0), y], axis=1)


@pytest.fixture(scope="module")
def expert_data(tmp_path_factory) -> str:
    path = tmp_path_factory.mktemp("expert") / "paper.npz"
    collect(scenarios.generate("paper", 8, 4), engine="batch", progress=False).save(path)
    return str(path)


def test_a_straight_path_gives_points_every_half_metre_ahead_at_cruise_speed():
    robot = np.array([0.1, 1.0, 0.0, 0.0, 0.0, 0.0])
    u, y = path_context(straight(), robot, np.array([0.0, 10.0]), OBSTACLE, NAMES, ROOM)
    assert u.shape == (PATH_CONTEXT_POINTS, 10)
    ahead = np.stack([np.zeros(6), 1.0 + 0.5 * np.arange(1, 7)], axis=1)
    rows = np.zeros((6, 6))
    rows[:, :2] = ahead
    np.testing.assert_allclose(u, features(rows, np.tile([0.0, 10.0], (6, 1)), np.tile(OBSTACLE, (6, 1, 1)),
                                           NAMES, ROOM))
    np.testing.assert_allclose(y, np.tile([0.0, 0.8], (6, 1)), atol=1e-12)


def test_near_the_end_fewer_points_slower_and_without_a_path_none():
    robot = np.array([0.0, 9.0, 0.0, 0.0, 0.0, 0.0])
    u, y = path_context(straight(), robot, np.array([0.0, 10.0]), OBSTACLE, NAMES, ROOM)
    assert len(u) == 2
    np.testing.assert_allclose(y[:, 1], np.sqrt(2 * 0.5 * np.array([0.5, 0.0])), atol=1e-9)
    for path in (None, np.zeros((1, 2))):
        u, y = path_context(path, robot, np.array([0.0, 10.0]), OBSTACLE, NAMES, ROOM)
        assert u.shape == (0, 10) and y.shape == (0, 2)


def test_the_two_ways_round_give_mirrored_contexts():
    robot = np.zeros(6)
    (_, left), (_, right) = (path_context(bow(s), robot, np.array([0.0, 8.0]), OBSTACLE, NAMES, ROOM)
                             for s in (-1.0, 1.0))
    assert np.all(left[:, 0] < 0) and np.all(right[:, 0] > 0)
    np.testing.assert_allclose(left * [-1, 1], right, atol=1e-12)


def test_along_an_l_shaped_path_follows_each_leg():
    path = np.array([[0.0, 0.0], [0.0, 1.0], [0.0, 1.0], [1.0, 1.0]])
    s, query = arc_length(path), np.array([0.5, 1.5, 9.0])
    np.testing.assert_allclose(along(path, s, query), [[0.0, 0.5], [0.5, 1.0], [1.0, 1.0]])
    np.testing.assert_allclose(tangents(path, s, query, TANGENT_CHORD), [[0.0, 1.0], [1.0, 0.0], [1.0, 0.0]])


def test_tangents_turn_smoothly_along_a_coarse_path():
    """On a 101-point arc (0.13 m segments) a segment's direction jumps 0.9 degrees at every vertex;
    the chord tangent turns by at most its share of the curvature between nearby queries."""
    angle = np.linspace(0.0, np.pi / 2, 101)
    path = np.column_stack([8.0 * np.sin(angle), 8.0 * (1.0 - np.cos(angle))])
    s = arc_length(path)
    query = np.arange(1.0, s[-1] - 1.0, 0.005)
    chord = tangents(path, s, query, TANGENT_CHORD)
    heading = np.unwrap(np.arctan2(chord[:, 1], chord[:, 0]))
    assert np.abs(np.diff(heading)).max() < 3 * 0.005 / 8.0
    segment_heading = np.arctan2(*np.diff(path, axis=0).T[::-1])
    assert np.abs(np.diff(segment_heading)).min() > 0.015


def test_training_context_is_the_run_time_context_of_the_demonstrated_path(expert_data):
    from shared.dataset import Demonstrations

    data = Demonstrations.load(expert_data)
    cu, cy, mask = trajectory_context(data, NAMES, 0.5, PATH_CONTEXT_POINTS)
    e, i = 2, 30
    a, b = int(data.offsets[e]), int(data.offsets[e + 1])
    discs = np.concatenate([data.obstacles, data.pedestrians], axis=1)[a + i]
    u, y = path_context(data.robot[a:b, :2], data.robot[a + i], data.goal[e], discs[discs[:, 2] > 0], NAMES,
                        data.room[e])
    assert mask[a + i].sum() == len(u) == PATH_CONTEXT_POINTS
    np.testing.assert_allclose(cu[a + i], u, atol=1e-4)
    np.testing.assert_allclose(cy[a + i], y, atol=1e-4)
    assert not mask[b - 1].any()


def test_a_tiny_model_trains_loads_and_keeps_the_planner_contract(expert_data, tmp_path):
    out = tmp_path / "path.pt"
    meta = train("path-local", expert_data, out, seed=1, progress=False, **FEW)
    assert meta["history"][-1]["step"] == 12
    for key in ("val_rmse", "val_rmse_no_context", "val_nll"):
        assert np.isfinite(meta["metrics"][key])
    planner = PathCNPLocalPlanner(out)
    assert planner.checkpoint.meta["context_points"] == PATH_CONTEXT_POINTS
    check_local_planner(lambda: PathCNPLocalPlanner(out))
    planner.step(view(obstacles=[[0.0, 4.0, 0.4, 0.0, 0.0]], path=bow(1.0), path_sigma=np.zeros((101, 2))))
    assert planner.last_context == PATH_CONTEXT_POINTS
    planner.step(view())
    assert planner.last_context == 0


def test_the_checkpoint_carries_its_input_support_and_the_planner_measures_against_it(expert_data, tmp_path):
    """The range is the training inputs' 0.1-99.9 % quantiles; inside it the gap is 0, a wall-hugging
    view far outside it is several standard deviations out, and a corrupt range is refused."""
    out = tmp_path / "path.pt"
    train("path-local", expert_data, out, seed=1, progress=False, **FEW)
    planner = PathCNPLocalPlanner(out)
    low, high = np.array(planner.checkpoint.meta["input_low"]), np.array(planner.checkpoint.meta["input_high"])
    assert low.shape == high.shape == (len(planner._u_mean),) and np.all(low < high)
    assert planner.support_gap((low + high) / 2) == 0.0
    outside = high.copy()
    outside[0] += 3.0 * planner._u_std[0]
    assert planner.support_gap(outside) == pytest.approx(3.0)
    planner.step(view())
    assert planner.last_support_gap == planner.support_gap(view_features(view(), planner.features)) > 0.0
    broken = load_checkpoint(out)
    broken.meta["input_low"] = broken.meta["input_low"][:-1]
    save_checkpoint(tmp_path / "broken.pt", broken)
    with pytest.raises(CheckpointError, match="input_low/input_high"):
        PathCNPLocalPlanner(tmp_path / "broken.pt")


def test_bad_options_and_other_checkpoints_are_clear_errors(expert_data, tmp_path):
    with pytest.raises(ConfigError, match="path_blend"):
        train("path-local", expert_data, tmp_path / "x.pt", progress=False, **{**FEW, "path_blend": 1.0})
    with pytest.raises(ConfigError, match="context_drop"):
        train("path-local", expert_data, tmp_path / "x.pt", progress=False, **{**FEW, "context_drop": 1.0})
    with pytest.raises(ConfigError, match="skip_start"):
        train("path-local", expert_data, tmp_path / "x.pt", progress=False, **{**FEW, "skip_start": -1.0})
    with pytest.raises(CheckpointError, match="meta.planner"):
        PathCNPLocalPlanner(WEIGHTS / "cnp.pt")


@pytest.mark.parametrize("name", ["cnp-path", "cnp-path-fallback"])
def test_the_shipped_model_keeps_the_contract(name):
    check_local_planner(lambda: registry.make(name))


def test_the_shipped_model_goes_the_way_round_its_path_goes():
    planner = registry.make("cnp-path")
    scene = {"robot": (0.0, 0.5), "goal": (0.0, 8.0), "obstacles": [[0.0, 2.0, 0.4, 0.0, 0.0]]}
    left, right = (planner.step(view(**scene, path=bow(side) + [0.0, 0.5])).vx for side in (-1.0, 1.0))
    assert left < -0.1 and right > 0.1
