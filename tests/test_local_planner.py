"""Learned local planners: features, a real learning check, checkpoints, shipped weights, safety."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from services.learning.collect import collect
from services.learning.train import train
from services.learning.train_local import pairs
from services.local_planner import registry
from services.local_planner.inputs import FEATURES, features, view_features
from services.local_planner.learned import DEFAULT_WEIGHTS, CNPLocalPlanner, FFNNLocalPlanner
from services.stack.inprocess import run_episode
from shared import scenarios
from shared.dataset import Demonstrations
from shared.model import (
    CNP,
    FFNN,
    Checkpoint,
    CheckpointError,
    CNPConfig,
    FFNNConfig,
    Normaliser,
    load_checkpoint,
    save_checkpoint,
)
from shared.planning import WorldView

ALL = tuple(FEATURES)
FIT = ("goal", "goal_direction", "obstacle", "velocity", "walls")
TINY = dict(steps=300, eval_every=100, batch=512, lr=3e-3, hidden=(64, 64, 64), val_fraction=0.2, features=FIT)
"""With the current velocity as an input the expert's next command is nearly determined, so a
small model must fit it closely: a learning check of train() (the shipped models leave velocity
out, see services.local_planner.learned)."""


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> str:
    """Ten real expert demonstrations of paper scenes."""
    path = tmp_path_factory.mktemp("data") / "tiny.npz"
    collect(scenarios.generate("paper", 10, 3), workers=1, progress=False).save(path)
    return str(path)


@pytest.fixture(scope="module")
def tiny_models(tiny, tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("models")
    result = {}
    for kind, overrides in (("local", {"latent": 64}), ("ffnn-local", {})):
        path = out / f"{kind}.pt"
        result[kind] = (path, train(kind, tiny, str(path), seed=0, progress=False, **TINY, **overrides))
    return result


def _view(robot=(0.0, 0.0, 0.0, 0.0, 0.0, 0.0), goal=(0.0, 13.0), obstacles=((0.5, 6.0, 0.4, 0.0, 0.0),),
          pedestrians=()) -> WorldView:
    return WorldView(time=0.0, robot=np.array(robot, float), goal=np.array(goal, float),
                     obstacles=np.array(obstacles, float).reshape(-1, 5),
                     pedestrians=np.array(pedestrians, float).reshape(-1, 5),
                     room=np.array([-4.0, 4.0, -1.0, 14.0]))


def test_view_features_match_the_vectorised_features():
    rng = np.random.default_rng(0)
    for discs in (0, 1, 3):
        for _ in range(20):
            robot = rng.normal(size=6)
            goal = rng.normal(size=2) * 10
            rows = np.column_stack([rng.normal(size=(discs, 2)) * 3, rng.uniform(0.2, 0.5, discs),
                                    rng.normal(size=(discs, 2))])
            view = _view(robot, goal, rows[:1], rows[1:])
            batch = features(robot[None], goal[None], rows[None], ALL, view.room)[0]
            np.testing.assert_allclose(view_features(view, ALL), batch, atol=1e-12)


def test_no_obstacle_is_a_far_disc_behind():
    u = view_features(_view(obstacles=()), ("goal", "obstacle", "radius", "obstacle_velocity"))
    np.testing.assert_allclose(u, [0.0, 13.0, 0.0, -10.0, 0.4, 0.0, 0.0])


def test_discs_are_the_nearest_first_padded_with_virtual_ones():
    view = _view(obstacles=((0.5, 6.0, 0.4, 0.3, -0.2), (0.0, 2.0, 0.5, 0.0, 0.0)),
                 pedestrians=((0.0, 1.0, 0.3, -0.5, 0.1),))
    np.testing.assert_allclose(view_features(view, ("discs",)), [0.0, 1.0, 0.3, -0.5, 0.1, 0.0, 2.0, 0.5, 0.0, 0.0,
                                                                  0.5, 6.0, 0.4, 0.3, -0.2])
    one = view_features(_view(obstacles=((0.0, 2.0, 0.5, 0.0, 0.0),)), ("discs",))
    np.testing.assert_allclose(one, [0.0, 2.0, 0.5, 0.0, 0.0, 0.0, -10.0, 0.4, 0.0, 0.0, 0.0, -10.0, 0.4, 0.0, 0.0])


def test_obstacle_velocity_is_the_nearest_discs():
    view = _view(obstacles=((0.5, 6.0, 0.4, 0.3, -0.2),), pedestrians=((0.0, 1.0, 0.3, -0.5, 0.1),))
    np.testing.assert_allclose(view_features(view, ("obstacle", "obstacle_velocity")), [0.0, 1.0, -0.5, 0.1])


@pytest.mark.parametrize("kind", ["local", "ffnn-local"])
def test_train_overfits_a_tiny_dataset(tiny, tiny_models, kind):
    """A real learning check: the loss falls clearly and predictions fit the training velocities."""
    path, meta = tiny_models[kind]
    metrics = meta["metrics"]
    first, final = metrics["first_loss"], metrics["final_loss"]
    if kind == "local":
        assert final < first - 3.0  # Gaussian NLL (normalised units, two outputs)
    else:
        assert final < 0.1 * first  # MSE (normalised units)
    data = Demonstrations.load(tiny)
    _, y = pairs(data, ALL)
    spread = np.sqrt(((y - y.mean(0)) ** 2).sum(1).mean())
    assert metrics["train_rmse"] < 0.2 * spread
    planner = (CNPLocalPlanner if kind == "local" else FFNNLocalPlanner)(checkpoint=path)
    episode = data.episode(0)
    errors = []
    for k in range(0, len(episode["times"]) - 1, 10):
        view = _view(episode["robot"][k], data.goal[0], episode["obstacles"][k])
        twist = planner.step(view)
        errors.append(math.hypot(twist.vx - episode["commands"][k, 0], twist.vy - episode["commands"][k, 1]))
    assert np.mean(errors) < 0.2 * spread


def test_train_records_provenance_and_is_seeded(tiny, tiny_models, tmp_path):
    path, meta = tiny_models["local"]
    assert meta["data"]["path"] == tiny and meta["data"]["episodes"] == 10
    assert meta["train"]["seed"] == 0 and meta["features"] == list(FIT)
    assert meta["data"]["val_episodes"] == 2 and "val_rmse" in meta["metrics"]
    again = train("local", tiny, str(tmp_path / "again.pt"), seed=0, progress=False, **{**TINY, "steps": 20},
                  latent=64)
    twice = train("local", tiny, str(tmp_path / "twice.pt"), seed=0, progress=False, **{**TINY, "steps": 20},
                  latent=64)
    assert again["metrics"]["final_loss"] == twice["metrics"]["final_loss"]


@pytest.mark.parametrize("kind", ["local", "ffnn-local"])
def test_checkpoint_round_trips_through_the_planner(tiny_models, tmp_path, kind):
    """The planner's folded numpy forward pass equals the torch model with its normalisation."""
    path, _ = tiny_models[kind]
    checkpoint = load_checkpoint(path)
    planner = (CNPLocalPlanner if kind == "local" else FFNNLocalPlanner)(checkpoint=path)
    copy = tmp_path / "copy.pt"
    save_checkpoint(copy, checkpoint)
    reloaded = (CNPLocalPlanner if kind == "local" else FFNNLocalPlanner)(checkpoint=copy)
    norm, model = checkpoint.normaliser, checkpoint.model
    rng = np.random.default_rng(1)
    for _ in range(10):
        view = _view((rng.uniform(-3, 3), rng.uniform(0, 12), 0, *rng.normal(0, 0.3, 2), 0),
                     (rng.uniform(-3, 3), 13.0), ((rng.uniform(-3, 3), rng.uniform(2, 10), 0.4, 0, 0),))
        u = torch.tensor(view_features(view, planner.features))[None]
        with torch.no_grad():
            if kind == "local":
                cu = torch.tensor(checkpoint.meta["context_u"], dtype=torch.float64)
                cy = torch.tensor(checkpoint.meta["context_y"], dtype=torch.float64)
                model.double()
                mean, sigma = model(norm.u(cu)[None], norm.y(cy)[None], norm.u(u)[None])
                expected, expected_sigma = norm.y_back(mean)[0, 0], norm.sigma_back(sigma)[0, 0]
            else:
                model.double()
                expected = norm.y_back(model(norm.u(u)))[0]
        mean, sigma = planner.predict(view_features(view, planner.features))
        np.testing.assert_allclose(mean, expected.numpy(), atol=1e-5)
        if kind == "local":
            np.testing.assert_allclose(sigma, expected_sigma.numpy(), rtol=1e-4)
        assert planner.step(view) == reloaded.step(view)


def test_bad_checkpoints_are_refused_clearly(tiny_models, tmp_path):
    cnp_path, _ = tiny_models["local"]
    ffnn_path, _ = tiny_models["ffnn-local"]
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(cnp_path.read_bytes()[: 5000])
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        CNPLocalPlanner(checkpoint=corrupt)
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        CNPLocalPlanner(checkpoint=tmp_path / "missing.pt")
    with pytest.raises(CheckpointError, match="model kind 'ffnn'"):
        CNPLocalPlanner(checkpoint=ffnn_path)

    config = CNPConfig(in_dim=4, out_dim=2, hidden=(8,), latent=8)
    norm = Normaliser([0.0] * 4, [1.0] * 4, [0.0] * 2, [1.0] * 2)
    global_path = tmp_path / "global.pt"
    save_checkpoint(global_path, Checkpoint(role="global", model=CNP(config), normaliser=norm))
    with pytest.raises(CheckpointError, match="is a 'global' model, expected 'local'"):
        CNPLocalPlanner(checkpoint=global_path)

    wrong_dim = tmp_path / "wrong_dim.pt"
    save_checkpoint(wrong_dim, Checkpoint(role="local", model=FFNN(FFNNConfig(in_dim=4, out_dim=2, hidden=(8,))),
                                          normaliser=norm, meta={"features": list(ALL)}))
    with pytest.raises(CheckpointError, match="in_dim 4 does not match features"):
        FFNNLocalPlanner(checkpoint=wrong_dim)

    checkpoint = load_checkpoint(cnp_path)
    checkpoint.meta["context_u"][0][0] += 1.0
    tampered = tmp_path / "tampered.pt"
    save_checkpoint(tampered, checkpoint)
    with pytest.raises(CheckpointError, match="context set checksum"):
        CNPLocalPlanner(checkpoint=tampered)


def test_registry_makes_the_shipped_planners():
    for name in ("cnp-local", "ffnn-local"):
        planner = registry.make(name)
        assert planner.name == name
        assert planner.step(_view()).is_finite()
    assert DEFAULT_WEIGHTS["cnp"].stat().st_size < 5e6 and DEFAULT_WEIGHTS["ffnn"].stat().st_size < 5e6


def test_shipped_cnp_drives_to_the_goal():
    """Closed loop on fixed paper scenes (disjoint from the training seed)."""
    planner = registry.make("cnp-local")
    for scenario in scenarios.generate("paper", 4, 90210):
        result = run_episode(scenario, planner)
        assert result.outcome.value == "success", (scenario.name, result.outcome, result.collided_with)


@pytest.mark.parametrize("name", ["cnp-local", "ffnn-local"])
def test_step_is_finite_and_speed_limited_for_absurd_inputs(name):
    planner = registry.make(name)
    views = [
        _view(robot=(0.5, 6.0, 0, 0, 0, 0)),
        _view(goal=(0.0, 1000.0)),
        _view(goal=(-1000.0, -1000.0), robot=(0, 0, 0, 50.0, -50.0, 0)),
        _view(robot=(0, 0, 0, 0.3, 0.5, 0), goal=(0, 0)),
        _view(obstacles=()),
        _view(obstacles=(), pedestrians=((0.2, 0.3, 0.3, 1.0, 0.0),)),
    ]
    rng = np.random.default_rng(2)
    for _ in range(50):
        base = _view((rng.uniform(-3, 3), rng.uniform(0, 12), 0, *rng.normal(0, 0.3, 2), 0),
                     (rng.uniform(-3, 3), 13.0), ((rng.uniform(-3, 3), rng.uniform(2, 10), 0.4, 0, 0),))
        scale = 10.0 ** rng.uniform(-3, 4)
        views.append(_view(base.robot * scale, base.goal * scale, base.obstacles * scale))
    for view in views:
        twist = planner.step(view)
        assert twist.is_finite() and math.hypot(twist.vx, twist.vy) <= planner.max_speed + 1e-9
        assert twist.omega == 0.0
        if name == "cnp-local":
            assert np.all(np.isfinite(planner.last_sigma)) and np.all(planner.last_sigma > 0)
    nan_view = _view(robot=(math.nan, 0, 0, 0, 0, 0))
    assert planner.step(nan_view) == planner.step(nan_view).__class__(0.0, 0.0, 0.0)
