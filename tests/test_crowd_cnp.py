"""The crowd-aware local CNP: the agent set (every disc near the robot with its velocity), pooled
permutation-invariantly, trained end to end from a tiny crowd dataset, same in numpy and torch."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from services.learning.collect import collect
from services.learning.train import train
from services.learning.train_path_local import trajectory_context
from services.local_planner.inputs import (
    AGENT_DIM,
    AGENT_RANGE,
    AGENT_SCALE,
    APPROACH_HORIZON,
    APPROACH_TOKEN,
    agent_tokens,
    view_features,
)
from services.local_planner.learned import PathCNPLocalPlanner, path_context
from shared import scenarios
from shared.checks import check_local_planner, view
from shared.dataset import Demonstrations
from shared.errors import ConfigError
from shared.model import CNP, CNPConfig, gaussian_nll, load_checkpoint, mixture_nll

FEW = {"steps": 12, "batch": 64, "hidden": (16, 16), "latent": 16, "eval_every": 5, "path_blend": 0.5}
ROBOT = np.array([[0.0, 0.0, 0.0, 0.3, 0.1, 0.0]])


def test_tokens_hold_every_near_disc_with_its_velocity_and_kind():
    obstacles = np.array([[[2.0, 0.0, 0.4, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0]]])
    pedestrians = np.array([[[0.0, 1.0, 0.3, 1.0, -0.5], [0.0, AGENT_RANGE + 1.0, 0.3, 0.0, 0.0]]])
    tokens, mask = agent_tokens(ROBOT, obstacles, pedestrians, count=4)
    assert tokens.shape == (1, 4, AGENT_DIM) and mask.tolist() == [[True, True, False, False]]
    np.testing.assert_allclose(tokens[0, 0] * AGENT_SCALE, [0.0, 1.0, 1.0, -0.5, 0.3, 0.7, 1.0])
    np.testing.assert_allclose(tokens[0, 1] * AGENT_SCALE, [2.0, 0.0, 0.0, 0.0, 0.4, 1.6, 0.0])
    assert not tokens[0, 2:].any()
    kept, kept_mask = agent_tokens(ROBOT, obstacles, pedestrians, count=1)
    assert kept_mask.tolist() == [[True]] and kept[0, 0, 1] * AGENT_SCALE[1] == 1.0


def test_the_pooled_set_ignores_order_and_padding():
    torch.manual_seed(0)
    model = CNP(CNPConfig(in_dim=3, out_dim=2, hidden=(8,), latent=4, agent_dim=AGENT_DIM, agent_hidden=(8,),
                          agent_latent=5))
    agents = torch.randn(1, 6, AGENT_DIM)
    mask = torch.tensor([[True, True, True, False, False, False]])
    pooled = model.encode_agents(agents, mask)
    shuffled = model.encode_agents(agents[:, [2, 0, 1, 5, 4, 3]], mask[:, [2, 0, 1, 5, 4, 3]])
    torch.testing.assert_close(pooled, shuffled)
    garbage = agents.clone()
    garbage[:, 3:] = 100.0
    torch.testing.assert_close(model.encode_agents(garbage, mask), pooled)
    assert not model.encode_agents(agents, torch.zeros_like(mask)).any()
    with pytest.raises(ValueError, match="agent set"):
        model(torch.zeros(1, 1, 3), torch.zeros(1, 1, 2), torch.zeros(1, 1, 3))


@pytest.fixture(scope="module")
def crowd_data(tmp_path_factory) -> str:
    path = tmp_path_factory.mktemp("crowd") / "crowd.npz"
    suite = scenarios.generate("crowd", 4, 9)
    collect(suite, progress=False, workers=1, expert="vo", keep_failures=True).save(path)
    return str(path)


def test_a_crowd_episode_is_conditioned_on_its_start_goal_line_not_its_detours(crowd_data):
    """The global planner does not see people, so the context path of an episode with pedestrians
    is the straight line, whichever way round them the demonstration went."""
    data = Demonstrations.load(crowd_data)
    cu, cy, mask = trajectory_context(data, ("goal", "walls"), 0.5, 6)
    for e in range(len(data)):
        a, b = int(data.offsets[e]), int(data.offsets[e + 1])
        line = (data.goal[e] - data.start[e]) / np.hypot(*(data.goal[e] - data.start[e]))
        heading = cy[a:b][mask[a:b]]
        heading = heading / np.hypot(heading[:, 0], heading[:, 1])[:, None]
        np.testing.assert_allclose(heading, np.broadcast_to(line, heading.shape), atol=1e-5)
    e = 0
    a, b = int(data.offsets[e]), int(data.offsets[e + 1])
    line = (data.goal[e] - data.start[e]) / np.hypot(*(data.goal[e] - data.start[e]))
    lateral = (data.robot[a:b, :2] - data.start[e]) @ np.array([-line[1], line[0]])
    assert np.abs(lateral).max() > 0.05, "the demonstration itself left the line"


def test_a_tiny_crowd_model_trains_and_the_planner_matches_torch(crowd_data, tmp_path):
    out = tmp_path / "crowd.pt"
    meta = train("crowd-local", crowd_data, out, seed=2, progress=False, features=("goal", "walls"), **FEW)
    assert np.isfinite(meta["metrics"]["val_rmse"])
    planner = PathCNPLocalPlanner(out)
    trained = load_checkpoint(out)
    assert planner.checkpoint.meta["agents"] is True and trained.model.config.agent_dim == AGENT_DIM
    check_local_planner(lambda: PathCNPLocalPlanner(out))
    pedestrians = np.array([[0.5, 2.0, 0.3, 0.0, -1.0], [-1.0, 3.0, 0.3, 1.0, 0.0]])
    scene = view(pedestrians=pedestrians)
    twist = planner.step(scene)
    assert planner.last_agents == 2
    tokens, mask = agent_tokens(scene.robot, scene.obstacles, scene.pedestrians)
    u = view_features(scene, planner.features)
    cu, cy = path_context(None, scene.robot, scene.goal, pedestrians, planner.features, scene.room)
    norm = trained.normaliser
    model = trained.model.double()
    with torch.no_grad():
        mean, _ = model(
            torch.zeros(1, 1, len(u), dtype=torch.float64), torch.zeros(1, 1, 2, dtype=torch.float64),
            norm.u(torch.from_numpy(u)[None, None]),
            torch.zeros(1, 1, dtype=torch.bool), torch.from_numpy(tokens), torch.from_numpy(mask))
        expected = norm.y_back(mean)[0, 0].numpy()
    assert len(cu) == 0
    speed = np.hypot(*expected)
    np.testing.assert_allclose([twist.vx, twist.vy], expected * min(1.0, planner.max_speed / speed), atol=1e-9)


def test_the_crowd_expert_is_named_where_data_is_collected():
    with pytest.raises(ConfigError, match="--expert"):
        collect(scenarios.generate("crowd", 1, 1), progress=False, expert="oracle")
    with pytest.raises(ConfigError, match="--engine batch"):
        collect(scenarios.generate("paper", 1, 1), progress=False, expert="vo", engine="batch")


def test_fine_tuning_starts_from_the_init_checkpoint_and_keeps_its_normalisation(crowd_data, tmp_path):
    """``init`` (each DAgger round's warm start): the network starts at the given weights, with
    the normaliser they were trained with, whatever the new data's statistics."""
    base, tuned, frozen = tmp_path / "base.pt", tmp_path / "tuned.pt", tmp_path / "frozen.pt"
    train("crowd-local", crowd_data, base, seed=2, progress=False, features=("goal", "walls"), **FEW)
    other = tmp_path / "other.npz"
    data = Demonstrations.load(crowd_data)
    data.select(np.arange(2)).save(other)
    options = {**FEW, "features": ("goal", "walls"), "init": str(base)}
    meta = train("crowd-local", str(other), frozen, seed=5, progress=False, **{**options, "lr": 0.0, "lr_min": 0.0})
    assert meta["init"]["path"] == str(base) and meta["init"]["steps"] == FEW["steps"]
    start, still = load_checkpoint(base), load_checkpoint(frozen)
    assert still.normaliser == start.normaliser
    for name, tensor in start.model.state_dict().items():
        torch.testing.assert_close(still.model.state_dict()[name], tensor, rtol=0, atol=0)
    train("crowd-local", str(other), tuned, seed=5, progress=False, **options)
    moved = load_checkpoint(tuned).model.state_dict()
    assert any(not torch.equal(moved[name], tensor) for name, tensor in start.model.state_dict().items())
    with pytest.raises(ConfigError, match="init"):
        train("crowd-local", str(other), tmp_path / "bad.pt", seed=5, progress=False,
              **{**options, "hidden": (8, 8)})


def test_approach_tokens_say_who_walks_into_the_robots_way():
    """The robot heads for a goal 10 m up at 1 m/s. A person 4 m up walking down at 1 m/s meets
    it in 2 s head on; one 2 m to the right walking right never comes closer; one far to the
    left crossing at 1 m/s reaches the robot's line in 3 s, 3 m up, as the robot does."""
    robot = np.zeros((1, 6))
    goal = np.array([[0.0, 10.0]])
    people = np.array([[[0.0, 4.0, 0.3, 0.0, -1.0], [2.0, 0.0, 0.3, 1.0, 0.0], [-3.0, 3.0, 0.3, 1.0, 0.0]]])
    tokens, mask = agent_tokens(robot, np.zeros((1, 0, 5)), people, count=3, goal=goal, names=APPROACH_TOKEN)
    assert mask.all() and tokens.shape == (1, 3, len(APPROACH_TOKEN))
    scale = np.array([4.0, 3.0])
    approach = {round(float(t[1] * 3.0), 3): t[-2:] * scale for t in tokens[0]}
    np.testing.assert_allclose(approach[4.0], [2.0, -0.3], atol=1e-9)
    np.testing.assert_allclose(approach[0.0], [0.0, 1.7], atol=1e-9)
    np.testing.assert_allclose(approach[3.0], [3.0, -0.3], atol=1e-9)
    still = np.array([[[0.0, -30.0, 0.3, 0.0, 0.0]]])
    far, _ = agent_tokens(robot, still, np.zeros((1, 0, 5)), count=1, goal=goal, names=APPROACH_TOKEN)
    assert far[0, 0, -2] * 4.0 == 0.0
    with pytest.raises(ValueError, match="goal"):
        agent_tokens(robot, still, people, names=APPROACH_TOKEN)
    assert APPROACH_HORIZON == 4.0


def test_a_model_with_approach_tokens_trains_and_the_planner_matches_torch(crowd_data, tmp_path):
    out = tmp_path / "approach.pt"
    train("crowd-local", crowd_data, out, seed=2, progress=False, features=("goal", "walls"),
          agent_token="approach", **FEW)
    planner = PathCNPLocalPlanner(out)
    trained = load_checkpoint(out)
    assert planner.agent_token == APPROACH_TOKEN and trained.model.config.agent_dim == len(APPROACH_TOKEN)
    check_local_planner(lambda: PathCNPLocalPlanner(out))
    scene = view(pedestrians=np.array([[0.5, 2.0, 0.3, 0.0, -1.0], [-1.0, 3.0, 0.3, 1.0, 0.0]]))
    twist = planner.step(scene)
    tokens, mask = agent_tokens(scene.robot, scene.obstacles, scene.pedestrians, goal=scene.goal[None],
                                names=APPROACH_TOKEN, max_speed=planner.max_speed)
    expected, _ = _torch_answer(trained, view_features(scene, planner.features), tokens, mask)
    speed = np.hypot(*expected)
    np.testing.assert_allclose([twist.vx, twist.vy], expected * min(1.0, planner.max_speed / speed), atol=1e-9)
    with pytest.raises(ConfigError, match="agent_token"):
        train("crowd-local", crowd_data, tmp_path / "bad.pt", progress=False, agent_token="gossip", **FEW)


def test_the_period_is_an_input_measured_as_the_planner_measures_it(tmp_path):
    """``period``: a sample's time since the episode's previous one (the default at its first),
    and at run time the same from consecutive view times; a model trained on demonstrations at
    several rates reads it."""
    from services.learning.train_local import sample_periods
    from shared.episode import DEFAULT_DT

    fast = collect(scenarios.generate("crowd", 1, 9), progress=False, workers=1, expert="vo", keep_failures=True)
    slow = collect(scenarios.generate("crowd", 1, 9), progress=False, workers=1, expert="vo", keep_failures=True,
                   dt=0.25)
    both = Demonstrations.concatenate([fast, slow])
    periods = sample_periods(both)
    assert periods[0] == DEFAULT_DT and periods[fast.samples] == DEFAULT_DT
    np.testing.assert_allclose(periods[1:fast.samples - 1], 0.05)  # the last sample: where the episode ended
    np.testing.assert_allclose(periods[fast.samples + 1:-1], 0.25)
    names = ("goal", "walls", "period")
    cu, _cy, mask = trajectory_context(both, names, 0.5, 6)
    np.testing.assert_allclose(cu[mask][:, -1], np.repeat(periods, 6)[mask.reshape(-1)])
    data = tmp_path / "rates.npz"
    both.save(data)
    out = tmp_path / "period.pt"
    train("crowd-local", str(data), out, seed=2, progress=False, features=names, **FEW)
    planner = PathCNPLocalPlanner(out)
    scene = view(pedestrians=np.array([[0.5, 2.0, 0.3, 0.0, -1.0]]))
    later = dataclasses.replace(scene, time=scene.time + 0.25)
    planner.step(scene)
    planner.step(later)
    u = view_features(later, names, 0.25)
    assert u[-1] == 0.25 and planner.period(later.time + 0.1) == pytest.approx(0.1)
    planner.reset()
    planner.step(later)
    assert planner.period(later.time + 0.05) == pytest.approx(0.05)


def test_a_mixture_keeps_both_ways_round_where_one_gaussian_averages_them():
    """Half the targets go left at 1 m/s, half right, for the same input: one Gaussian learns the
    mean (straight on, into the person); a mixture learns both, and the answer is one of them."""
    torch.manual_seed(0)
    u = torch.zeros(512, 1, 3)
    y = torch.where(torch.arange(512)[:, None, None] % 2 == 0, torch.tensor([[[-1.0, 0.0]]]),
                    torch.tensor([[[1.0, 0.0]]]))
    answers = {}
    for components in (1, 3):
        model = CNP(CNPConfig(in_dim=3, out_dim=2, hidden=(32,), latent=8, components=components))
        optimiser = torch.optim.Adam(model.parameters(), lr=0.003)
        empty = torch.zeros(512, 1, 3), torch.zeros(512, 1, 2), u, torch.zeros(512, 1, dtype=torch.bool)
        for _ in range(600):
            loss = mixture_nll(*model.mixture(*empty), y)
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
        with torch.no_grad():
            answers[components] = model(*(t[:1] for t in empty))[0][0, 0]
    assert abs(float(answers[1][0])) < 0.2
    assert abs(abs(float(answers[3][0])) - 1.0) < 0.1
    assert mixture_nll(torch.zeros(1, 1, 1, 2), torch.ones(1, 1, 1, 2), torch.zeros(1, 1, 1),
                       torch.ones(1, 1, 2)).item() == pytest.approx(
        gaussian_nll(torch.zeros(1, 1, 2), torch.ones(1, 1, 2), torch.ones(1, 1, 2)).item())


def test_a_mixture_crowd_model_trains_and_the_planner_matches_torch(crowd_data, tmp_path):
    out = tmp_path / "mixture.pt"
    train("crowd-local", crowd_data, out, seed=2, progress=False, features=("goal", "walls"), components=3, **FEW)
    planner = PathCNPLocalPlanner(out)
    trained = load_checkpoint(out)
    assert planner.components == 3 == trained.model.config.components
    check_local_planner(lambda: PathCNPLocalPlanner(out))
    scene = view(pedestrians=np.array([[0.5, 2.0, 0.3, 0.0, -1.0], [-1.0, 3.0, 0.3, 1.0, 0.0]]))
    twist = planner.step(scene)
    tokens, mask = agent_tokens(scene.robot, scene.obstacles, scene.pedestrians)
    expected, sigma = _torch_answer(trained, view_features(scene, planner.features), tokens, mask)
    speed = np.hypot(*expected)
    np.testing.assert_allclose([twist.vx, twist.vy], expected * min(1.0, planner.max_speed / speed), atol=1e-9)
    np.testing.assert_allclose(planner.last_sigma, sigma, atol=1e-9)
    with pytest.raises(ConfigError, match="components"):
        train("crowd-local", crowd_data, tmp_path / "bad.pt", progress=False, components=0, **FEW)


def _torch_answer(trained, u: np.ndarray, tokens: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The torch model's mean and sigma (m/s) for one input row with an empty context and the agent set."""
    norm, model = trained.normaliser, trained.model.double()
    with torch.no_grad():
        mean, sigma = model(torch.zeros(1, 1, len(u), dtype=torch.float64), torch.zeros(1, 1, 2, dtype=torch.float64),
                            norm.u(torch.from_numpy(u)[None, None]), torch.zeros(1, 1, dtype=torch.bool),
                            torch.from_numpy(tokens), torch.from_numpy(mask))
    return norm.y_back(mean)[0, 0].numpy(), norm.sigma_back(sigma)[0, 0].numpy()
