"""Global planner training: it learns a tiny dataset, is seeded, refuses bad options, and the CLI works."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from services.global_planner import core
from services.learning.train_global import train
from services.tools import train_cmd
from shared.dataset import Demonstrations, from_episode
from shared.errors import ConfigError
from shared.model import load_checkpoint

TINY = dict(steps=800, batch=20, targets=51, hidden=(64, 64), latent=64, phase_points=51, lr=5e-3)


def synthetic(count: int, seed: int) -> Demonstrations:
    """Scenes demonstrated twice, bowing 1 m round an obstacle on the line to the left and the right."""
    rng = np.random.default_rng(seed)
    parts = []
    times = np.linspace(0.0, 15.0, 76)
    phase = times / times[-1]
    for e in range(count):
        if e % 2 == 0:
            start, goal = np.array([rng.uniform(-2, 2), 0.0]), np.array([rng.uniform(-2, 2), 13.0])
        side = 1.0 if e % 2 else -1.0
        line = start + phase[:, None] * (goal - start)
        xy = line + np.array([side * 1.0, 0.0]) * np.sin(np.pi * phase)[:, None]
        robot = np.zeros((len(times), 6))
        robot[:, :2] = xy
        centre = (start + goal) / 2
        obstacles = np.tile([centre[0], centre[1], 0.4, 0.0, 0.0], (len(times), 1, 1))
        parts.append(from_episode(times, robot, np.zeros((len(times), 3)), obstacles,
                                  np.zeros((len(times), 0, 5)), start, goal, "success", f"syn-{e}"))
    return Demonstrations.concatenate(parts, meta={"source": "synthetic", "seed": seed})


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory) -> str:
    path = tmp_path_factory.mktemp("data") / "tiny.npz"
    synthetic(20, seed=3).save(path)
    return str(path)


def _fit_error(planner, data: Demonstrations, via: bool) -> float:
    """Mean distance (m) between the planned path and each demonstration, on its phase grid."""
    errors = []
    for e in range(len(data)):
        demo = data.episode(e)
        xy = demo["robot"][:, :2].astype(float)
        t = np.linspace(0, 1, len(xy))
        context = [(0.0, *data.start[e]), (1.0, *data.goal[e])]
        if via:
            context.append((0.5, *xy[len(xy) // 2]))
        gamma = core.task_parameters(data.start[e], data.goal[e], demo["obstacles"][0], planner.k)
        mean, _ = planner.decode(gamma, [context])
        grid = np.linspace(0, 1, len(mean[0]))
        path = np.stack([np.interp(t, grid, mean[0][:, i]) for i in (0, 1)], -1)
        errors.append(np.linalg.norm(path - xy, axis=1).mean())
    return float(np.mean(errors))


def test_cnp_overfits_tiny_dataset_and_reads_the_side_from_a_via_point(tiny_data, tmp_path):
    torch.set_num_threads(1)
    out = tmp_path / "cnp.pt"
    result = train("global", tiny_data, out, seed=0, progress=False, val_fraction=0.0, **TINY)
    metrics = result["metrics"]
    assert metrics["loss_final"] < metrics["loss_first"] - 2.0
    planner = core.CNPPlanner(out)
    data = Demonstrations.load(tiny_data)
    with_via, without = _fit_error(planner, data, via=True), _fit_error(planner, data, via=False)
    assert without > 0.5, without  # start + goal alone cannot tell left from right: it averages
    assert with_via < 0.6 * without, (with_via, without)  # one observation picks the side
    meta = load_checkpoint(out).meta
    assert meta["data"]["datasets"][0]["meta"]["source"] == "synthetic"
    assert meta["features"] == core.feature_spec(3) and meta["seed"] == 0


def test_ffnn_overfits_the_average_of_a_tiny_dataset(tiny_data, tmp_path):
    torch.set_num_threads(1)
    out = tmp_path / "ffnn.pt"
    options = dict(TINY, steps=300, hidden=(64, 64, 64, 64))
    result = train("ffnn-global", tiny_data, out, seed=0, progress=False, val_fraction=0.0, **options)
    assert result["metrics"]["loss_final"] < 0.5 * result["metrics"]["loss_first"]
    planner = core.FFNNPlanner(out)
    data = Demonstrations.load(tiny_data)
    start, goal = data.start[0].astype(float), data.goal[0].astype(float)
    points, sigmas = planner.plan(start, goal, data.episode(0)["obstacles"][0])
    assert np.linalg.norm(points[0] - start) < 0.3 and np.linalg.norm(points[-1] - goal) < 0.3
    assert sigmas.shape == points.shape


def test_training_is_seeded(tiny_data, tmp_path):
    options = dict(TINY, steps=20)
    for name in ("a", "b"):
        train("global", tiny_data, tmp_path / f"{name}.pt", seed=5, progress=False, **options)
    a, b = (load_checkpoint(tmp_path / f"{n}.pt").model.state_dict() for n in ("a", "b"))
    assert all(torch.equal(a[k], b[k]) for k in a)
    train("global", tiny_data, tmp_path / "c.pt", seed=6, progress=False, **options)
    c = load_checkpoint(tmp_path / "c.pt").model.state_dict()
    assert not all(torch.equal(a[k], c[k]) for k in a)


def test_bad_options_are_clear_errors(tiny_data, tmp_path):
    with pytest.raises(ConfigError, match="unknown training option 'stepz'"):
        train("global", tiny_data, tmp_path / "x.pt", progress=False, stepz=3)
    with pytest.raises(ConfigError, match="not a global model"):
        train("local-ish", tiny_data, tmp_path / "x.pt", progress=False)


def test_train_command_writes_a_checkpoint_with_provenance(tiny_data, tmp_path, capsys):
    out = tmp_path / "cli.pt"
    parser = train_cmd.build_parser("socnav train")
    args = parser.parse_args(["global", "--data", tiny_data, tiny_data, "--out", str(out), "--steps", "5",
                              "--set", "hidden=(32, 32)", "--set", "phase_points=21", "--no-progress"])
    assert train_cmd.run(args) == 0
    checkpoint = load_checkpoint(out, role="global", kind="cnp")
    assert checkpoint.model.config.hidden == (32, 32)
    assert [d["path"] for d in checkpoint.meta["data"]["datasets"]] == [tiny_data, tiny_data]
    assert {"val_collision_free_rate", "val_endpoint_error_median", "train_seconds"} <= set(checkpoint.meta["metrics"])
    assert "val_collision_free_rate" in capsys.readouterr().out
