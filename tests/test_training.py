"""The one training loop: every kind trains and saves a loadable checkpoint, runs are seeded, the
schedule and split are as documented, the global CNP learns, bad options are clear errors, and
``socnav train`` and ``socnav models rebuild`` work."""

from __future__ import annotations

import math
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from services.global_planner import core
from services.learning.collect import DEFAULT_DATA, collect
from services.learning.train import KINDS, TrainConfig, learning_rate, split, task_type, train
from services.local_planner.learned import CNPLocalPlanner, FFNNLocalPlanner
from services.tools import models_cmd, train_cmd
from shared import scenarios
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


@pytest.fixture(scope="module")
def expert_data(tmp_path_factory) -> str:
    """Ten real SFM expert demonstrations of paper scenes (the batch engine: a fraction of a second)."""
    path = tmp_path_factory.mktemp("expert") / "paper.npz"
    collect(scenarios.generate("paper", 10, 4), engine="batch", progress=False).save(path)
    return str(path)


FEW = {"global": dict(steps=12, batch=8, hidden=(16, 16), latent=16, phase_points=21, eval_every=5),
       "ffnn-global": dict(steps=12, batch=8, hidden=(16, 16), phase_points=21, eval_every=5),
       "local": dict(steps=12, batch=64, tasks=4, hidden=(16, 16), latent=16, eval_every=5),
       "ffnn-local": dict(steps=12, batch=64, hidden=(16, 16), eval_every=5)}
"""A few steps of small models, per kind."""


def _weights(path) -> dict[str, torch.Tensor]:
    return load_checkpoint(path).model.state_dict()


@pytest.mark.parametrize("kind", KINDS)
def test_every_kind_trains_and_saves_a_loadable_checkpoint(expert_data, tmp_path, kind):
    out = tmp_path / f"{kind}.pt"
    meta = train(kind, expert_data, out, seed=2, progress=False, **FEW[kind])
    role = "global" if "global" in kind else "local"
    checkpoint = load_checkpoint(out, role=role, kind="ffnn" if kind.startswith("ffnn") else "cnp")
    assert checkpoint.meta["kind"] == kind and checkpoint.meta["train"]["seed"] == 2
    assert checkpoint.meta["metrics"] == meta["metrics"]
    assert [h["step"] for h in meta["history"]] == [5, 10, 12]
    assert all(math.isfinite(h["val_rmse"]) for h in meta["history"])
    assert meta["data"]["train_episodes"] + meta["data"]["val_episodes"] == meta["data"]["episodes"] == 10
    assert meta["data"]["datasets"][0]["path"] == expert_data
    if role == "global":
        (core.CNPPlanner if kind == "global" else core.FFNNPlanner)(out)
        assert "val_collision_free_rate" in meta["metrics"]
    else:
        (CNPLocalPlanner if kind == "local" else FFNNLocalPlanner)(checkpoint=out)
        assert "train_rmse" in meta["metrics"]


@pytest.mark.parametrize("kind", KINDS)
def test_the_loop_is_deterministic_under_a_seed(expert_data, tmp_path, kind):
    for name, seed in (("a", 7), ("b", 7), ("c", 8)):
        train(kind, expert_data, tmp_path / f"{name}.pt", seed=seed, progress=False, **FEW[kind])
    a, b, c = (_weights(tmp_path / f"{n}.pt") for n in "abc")
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not all(torch.equal(a[k], c[k]) for k in a)


def test_the_learning_rate_warms_up_then_decays_on_a_cosine_to_the_floor():
    config = replace(TrainConfig(), steps=110, warmup=10, lr=1e-3, lr_min=1e-5)
    rates = [learning_rate(step, config) for step in range(config.steps)]
    assert rates[0] == pytest.approx(1e-4) and rates[9] == pytest.approx(1e-3)
    assert rates[10] == pytest.approx(1e-3)
    assert rates[60] == pytest.approx((1e-3 + 1e-5) / 2)
    assert all(later < earlier for earlier, later in zip(rates[10:], rates[11:]))
    assert 1e-5 < rates[-1] < 1.05e-5 and learning_rate(config.steps, config) == pytest.approx(1e-5)
    no_warmup = replace(config, warmup=0)
    assert learning_rate(0, no_warmup) == 1e-3


def test_split_holds_out_the_fraction_and_keeps_something_to_train_on():
    for episodes, fraction, held in ((40, 0.1, 4), (5, 0.1, 1), (5, 0.0, 0), (2, 0.9, 1), (1, 0.5, 0)):
        fit, val = split(episodes, fraction, np.random.default_rng(0))
        assert len(val) == held, (episodes, fraction)
        assert sorted([*fit, *val]) == list(range(episodes))


def test_keep_best_saves_the_weights_of_the_lowest_validation_rmse(expert_data, tmp_path):
    options = dict(FEW["ffnn-local"], steps=30, eval_every=3, lr=0.3)
    meta = train("ffnn-local", expert_data, tmp_path / "best.pt", seed=0, progress=False, keep_best=True, **options)
    best = min(meta["history"], key=lambda h: h["val_rmse"])
    assert meta["metrics"]["best_step"] == best["step"]
    assert meta["metrics"]["val_rmse"] == pytest.approx(best["val_rmse"], rel=1e-6)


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
    assert metrics["final_loss"] < metrics["first_loss"] - 2.0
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
    assert result["metrics"]["final_loss"] < 0.5 * result["metrics"]["first_loss"]
    planner = core.FFNNPlanner(out)
    data = Demonstrations.load(tiny_data)
    start, goal = data.start[0].astype(float), data.goal[0].astype(float)
    points, sigmas = planner.plan(start, goal, data.episode(0)["obstacles"][0])
    assert np.linalg.norm(points[0] - start) < 0.3 and np.linalg.norm(points[-1] - goal) < 0.3
    assert sigmas.shape == points.shape


def test_bad_options_are_clear_errors(tiny_data, tmp_path):
    with pytest.raises(ConfigError, match="unknown training option 'stepz'"):
        train("global", tiny_data, tmp_path / "x.pt", progress=False, stepz=3)
    with pytest.raises(ConfigError, match="not a model kind"):
        train("local-ish", tiny_data, tmp_path / "x.pt", progress=False)
    with pytest.raises(ConfigError, match="unknown training option 'phase_points'"):
        train("local", tiny_data, tmp_path / "x.pt", progress=False, phase_points=3)
    with pytest.raises(ConfigError, match="features: unknown feature 'smell'"):
        train("local", tiny_data, tmp_path / "x.pt", progress=False, features=("goal", "smell"))


def test_the_train_commands_kinds_are_the_training_codes_and_the_docs_name_them_all():
    """One list of kinds: the command's choices are the tasks' kinds, each one trains through
    task_type, and the README's synopsis and docs/learning.md name exactly these."""
    choices = next(a.choices for a in train_cmd.build_parser("socnav train")._actions if a.dest == "kind")
    assert list(choices) == train_cmd.kinds() and set(KINDS) < set(choices)
    for kind in choices:
        assert kind in task_type(kind)[1]
    with pytest.raises(ConfigError, match="not a model kind") as refused:
        task_type("local-ish")
    assert str(refused.value).rsplit("(known: ", 1)[1].rstrip(")").split(", ") == list(choices)
    root = Path(__file__).resolve().parents[1]
    synopsis = re.search(r"socnav train \{([^}]*)\}", (root / "README.md").read_text()).group(1)
    assert set(synopsis.split(",")) == set(choices)
    named = re.search(r"`socnav train` takes the kinds (.*?);", (root / "docs" / "learning.md").read_text(), re.S)
    assert set(re.findall(r"`([a-z-]+)`", named.group(1))) == set(choices)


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


def test_models_rebuild_trains_every_shipped_model_from_the_datasets_in_its_work_directory(expert_data, tmp_path):
    work, root = tmp_path / "work", tmp_path / "root"
    work.mkdir()
    specs = {spec for specs in DEFAULT_DATA.values() for spec in specs}
    for spec in specs:
        (work / spec.file_name).write_bytes(open(expert_data, "rb").read())
    parser = models_cmd.build_parser("socnav models")
    args = parser.parse_args(["rebuild", "--work", str(work), "--weights-root", str(root), "--no-progress",
                              "--set", "steps=3", "--set", "hidden=(8, 8)", "--set", "latent=8",
                              "--set", "batch=16"])
    assert models_cmd.run(args) == 0
    assert sorted(p.name for p in work.iterdir()) == sorted(spec.file_name for spec in specs)
    for kind, role, target in models_cmd.SHIPPED:
        checkpoint = load_checkpoint(root / target, role=role)
        assert checkpoint.meta["kind"] == kind and checkpoint.model.config.hidden == (8, 8)
        assert [d["path"] for d in checkpoint.meta["data"]["datasets"]] == [
            str(work / spec.file_name) for spec in DEFAULT_DATA[role]]
