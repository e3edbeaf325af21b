"""The candidate-scoring crowd CNP: its candidates and encounters by exact geometry, in the goal's
frame, trained end to end from a tiny crowd dataset, the numpy planner equal to the torch model."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from services.learning.collect import collect
from services.learning.train import train
from services.local_planner.candidates import (
    CANDIDATES,
    HORIZON,
    CandidateCrowdPlanner,
    candidate_velocities,
    refined_command,
    scene_features,
    soft_targets,
)
from services.local_planner.inputs import view_features
from services.local_planner.learned import CrowdCNPLocalPlanner, path_context
from services.planners import make_local_planner
from shared import scenarios
from shared.checks import check_local_planner, view
from shared.checkpoint_file import CheckpointError
from shared.errors import ConfigError
from shared.model import load_checkpoint
from shared.planning import ROBOT_RADIUS

FEW = {"steps": 12, "batch": 16, "hidden": (16,), "latent": 8, "agent_hidden": (8,), "agent_latent": 4,
       "eval_every": 6, "features": ("goal", "walls")}
ROOM = np.array([-5.0, 5.0, -2.0, 14.0])


def _rotation(angle: float) -> np.ndarray:
    return np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])


def test_the_candidates_hold_standing_still_and_the_preferred_velocity_with_its_arrival_profile():
    robot = np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]])
    goal = np.array([[0.0, 10.0], [0.3, 0.0]])
    velocities = candidate_velocities(robot, goal, 1.0, 1.5)
    assert velocities.shape == (2, CANDIDATES, 2)
    np.testing.assert_allclose(velocities[:, -1], 0.0)
    np.testing.assert_allclose(velocities[0, -2], [0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(velocities[1, -2], [math.sqrt(2 * 1.5 * 0.3), 0.0], atol=1e-12)
    speeds = np.hypot(velocities[..., 0], velocities[..., 1])
    assert speeds.max() <= 1.0 + 1e-12
    np.testing.assert_allclose(velocities[0, 0], [0.0, 1.0 / 3.0], atol=1e-12)


def test_a_head_on_person_is_met_when_the_geometry_says():
    """A person 4 m ahead walking at the robot at 1 m/s, the robot at 1 m/s: they touch when the
    gap between their discs (4 - 0.3 - robot radius) is closed at 2 m/s."""
    robot = np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0]])
    goal = np.array([[0.0, 10.0]])
    person = np.array([[[0.0, 4.0, 0.3, 0.0, -1.0]]])
    velocities, candidates, tokens, pairs, mask = scene_features(robot, goal, ROOM, np.zeros((1, 0, 5)), person,
                                                                 1.0, 1.5)
    assert mask.tolist() == [[True]]
    straight = CANDIDATES - 2  # the full preferred velocity, at the goal
    np.testing.assert_allclose(velocities[0, straight], [0.0, 1.0], atol=1e-12)
    contact = (4.0 - 0.3 - ROBOT_RADIUS) / 2.0
    np.testing.assert_allclose(pairs[0, straight, 0, 4] * HORIZON, contact, atol=1e-9)
    np.testing.assert_allclose(pairs[0, straight, 0, :2], [-2.0, 0.0], atol=1e-12)  # closing at 2 m/s in the goal frame
    standing = CANDIDATES - 1
    np.testing.assert_allclose(pairs[0, standing, 0, 4] * HORIZON, 4.0 - 0.3 - ROBOT_RADIUS, atol=1e-9)
    backwards = 2 * 16 + 8  # the fastest polar candidate pointing away from the goal
    assert pairs[0, backwards, 0, 4] == 1.0, "driving away at its speed, it is never touched"
    np.testing.assert_allclose(tokens[0, 0, :2] * 3.0, [4.0, 0.0], atol=1e-12)  # ahead is +x in the goal frame
    wall = (14.0 - ROBOT_RADIUS) / 1.0
    np.testing.assert_allclose(candidates[0, straight, 4] * HORIZON, min(HORIZON, wall))


def test_the_scene_reads_the_same_from_any_heading():
    rng = np.random.default_rng(3)
    people = np.column_stack([rng.uniform(-2, 2, 6), rng.uniform(1, 5, 6), np.full(6, 0.3),
                              rng.uniform(-1, 1, 6), rng.uniform(-1, 1, 6)])
    robot = np.array([[0.5, -0.5, 0.0, 0.2, 0.1, 0.0]])
    goal = np.array([[1.0, 8.0]])
    open_room = np.array([-np.inf, np.inf, -np.inf, np.inf])
    base = scene_features(robot, goal, open_room, np.zeros((1, 0, 5)), people[None], 1.0, 1.5)
    turn = _rotation(1.1)
    moved = people.copy()
    moved[:, :2] = (people[:, :2] - robot[0, :2]) @ turn.T + robot[0, :2]
    moved[:, 3:5] = people[:, 3:5] @ turn.T
    turned_goal = ((goal[0] - robot[0, :2]) @ turn.T + robot[0, :2])[None]
    rotated = scene_features(robot, turned_goal, open_room, np.zeros((1, 0, 5)), moved[None], 1.0, 1.5)
    for a, b in zip(base[1:], rotated[1:]):
        np.testing.assert_allclose(a, b, atol=1e-9)
    np.testing.assert_allclose(base[0] @ turn.T, rotated[0], atol=1e-12)


def test_the_soft_target_peaks_at_the_nearest_candidate_and_the_command_leaves_the_grid():
    velocities = np.array([[[0.0, 0.0], [1.0, 0.0], [0.8, 0.2], [-1.0, 0.0]]])
    target = soft_targets(velocities, np.array([[0.95, 0.05]]))
    assert target.argmax() == 1 and target.sum() == pytest.approx(1.0)
    command = refined_command(velocities, np.array([[0.0, 2.0, 2.0, 5.0]]))
    np.testing.assert_allclose(command, [[-1.0, 0.0]])
    command = refined_command(velocities, np.array([[0.0, 2.0, 2.0, -5.0]]))
    np.testing.assert_allclose(command, [[0.9, 0.1]])


@pytest.fixture(scope="module")
def crowd_data(tmp_path_factory) -> str:
    path = tmp_path_factory.mktemp("candidates") / "crowd.npz"
    collect(scenarios.generate("crowd", 3, 9), progress=False, workers=1, expert="vo", keep_failures=True).save(path)
    return str(path)


def test_a_tiny_scorer_trains_and_the_planner_scores_as_torch_does(crowd_data, tmp_path):
    out = tmp_path / "scorer.pt"
    meta = train("crowd-candidates", crowd_data, out, seed=1, progress=False, **FEW)
    assert np.isfinite(meta["metrics"]["val_rmse"]) and 0.0 <= meta["metrics"]["val_top1"] <= 1.0
    assert meta["metrics"]["final_loss"] < meta["metrics"]["first_loss"]
    planner = make_local_planner("cnp-crowd", checkpoint=str(out))
    assert isinstance(planner, CandidateCrowdPlanner)
    check_local_planner(lambda: CandidateCrowdPlanner(out))
    pedestrians = np.array([[0.5, 2.0, 0.3, 0.0, -1.0], [-1.0, 3.0, 0.3, 1.0, 0.0]])
    scene = view(pedestrians=pedestrians, obstacles=[(2.0, 4.0, 0.4, 0.0, 0.0)])
    twist = planner.step(scene)
    assert planner.last_agents == 3 and np.all(np.isfinite(planner.last_sigma))
    u = view_features(scene, planner.features)
    cu, _ = path_context(None, scene.robot, scene.goal, scene.discs(), planner.features, scene.room)
    assert len(cu) == 0
    trained = load_checkpoint(out)
    velocities, candidates, tokens, pairs, mask = scene_features(scene.robot[None], scene.goal[None], scene.room,
                                                                 scene.obstacles[None], scene.pedestrians[None],
                                                                 1.0, planner.stop_decel)
    model, norm = trained.model.double(), trained.normaliser
    with torch.no_grad():
        logits = model.score(torch.zeros(1, 1, len(u), dtype=torch.float64), torch.zeros(1, 1, 2, dtype=torch.float64),
                             norm.u(torch.from_numpy(u)[None]), torch.from_numpy(candidates),
                             torch.from_numpy(tokens), torch.from_numpy(pairs), torch.from_numpy(mask),
                             torch.zeros(1, 1, dtype=torch.bool)).numpy()
    _, numpy_logits = planner.scores(scene, u, np.zeros(trained.model.config.latent))
    np.testing.assert_allclose(numpy_logits, logits[0], atol=1e-9)
    expected = refined_command(velocities, logits)[0]
    speed = np.hypot(*expected)
    np.testing.assert_allclose([twist.vx, twist.vy], expected * min(1.0, planner.max_speed / speed), atol=1e-9)


def test_cnp_crowd_drives_a_gaussian_crowd_checkpoint_as_before(crowd_data, tmp_path):
    out = tmp_path / "gaussian.pt"
    train("crowd-local", crowd_data, out, seed=1, progress=False, steps=4, batch=16, hidden=(8,), latent=8,
          eval_every=4, features=("goal", "walls"))
    assert type(make_local_planner("cnp-crowd", checkpoint=str(out))) is CrowdCNPLocalPlanner
    with pytest.raises(CheckpointError, match="meta.head"):
        CandidateCrowdPlanner(out)


def test_a_scorer_refuses_options_it_has_no_use_for(crowd_data, tmp_path):
    with pytest.raises(ConfigError, match="components"):
        train("crowd-candidates", crowd_data, tmp_path / "bad.pt", progress=False, components=3, **FEW)
    with pytest.raises(ConfigError, match="label_width"):
        train("crowd-candidates", crowd_data, tmp_path / "bad.pt", progress=False, label_width=0.0, **FEW)
    assert not (tmp_path / "bad.pt").exists()
