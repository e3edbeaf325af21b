"""The training task of the path-conditioned local CNP (``path-local``, the ``cnp-path`` planner).

A task is one demonstration sample (the target: its input row of
:func:`services.local_planner.inputs.features` and the expert's (vx, vy)) with the context the
planner builds at run time from a global path, here built from the same demonstration's own
future trajectory: the points ``context_spacing``, 2 ``context_spacing``, ... (up to
``context_points``, none past the trajectory's end) ahead of the sample along it, each with the
observation the robot would have there (the sample's discs and room) and the velocity along the
trajectory there with the expert's speed profile
(:func:`services.local_planner.learned.path_velocities`). The targets' recorded velocities never
enter the context, so train and run build it by the same maths from a path alone.

Each sample's context path is its trajectory pulled towards the start-goal line by a random
fraction up to ``path_blend``, keeping its side: the global CNP's paths cut closer to obstacles
than the expert drives (some pass through them), and a model trained only on the exact
trajectory follows such a path into the obstacle. With probability ``context_drop`` a task's
context is empty (r = 0), as at run time without a path, so the model also learns to drive
towards the goal. Batches of ``batch`` tasks, Gaussian NLL. Validation reports the RMSE with the
path context and without any (``rmse_no_context``): the gap is what the conditioning buys offline.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from services.learning.train import TrainConfig, fit_normaliser
from services.learning.train_local import pairs, sample_periods
from services.local_planner.inputs import AGENT_TOKENS, MAX_AGENTS, agent_tokens, check_features, features, in_dim
from services.local_planner.learned import MAX_SPEED, ROLE, STOP_DECEL, TANGENT_CHORD, path_velocities
from shared import polyline
from shared.dataset import Demonstrations
from shared.errors import ConfigError
from shared.model import CNP, Checkpoint, CNPConfig, gaussian_nll, mixture_nll


@dataclass(frozen=True)
class PathLocalConfig(TrainConfig):
    """``features``: model inputs; the path context: ``context_points`` points ``context_spacing``
    m apart; ``context_drop``: probability of an empty context; ``path_blend``: largest fraction
    by which a context path is pulled towards the start-goal line; ``skip_start``: s at the start
    of each training episode whose samples are no targets (the expert is still accelerating from
    rest there, and without the velocity as input those small commands make the model creep);
    ``agents``: the CNP also reads the agent set (every disc near the robot with its velocity,
    :func:`services.local_planner.inputs.agent_tokens`), built per batch from the stored discs;
    ``max_speed``: m/s, the planner's speed limit and the cruise speed of the path velocities in
    the context (the demonstrator's: 0.8 for the SFM expert, 1.0 for ``vo``); ``agent_token``: the
    agent token layout (:data:`services.local_planner.inputs.AGENT_TOKENS`: ``agent`` or
    ``approach``, the same with each agent's closest approach to the robot's way); ``components``:
    Gaussians in the output mixture (1: one Gaussian, :class:`shared.model.CNPConfig`)."""

    features: tuple[str, ...] = ("goal", "goal_direction", "obstacle", "walls")
    context_spacing: float = 0.5
    context_points: int = 6
    context_drop: float = 0.1
    path_blend: float = 0.9
    skip_start: float = 1.0
    agents: bool = False
    max_speed: float = MAX_SPEED
    agent_token: str = "agent"
    components: int = 1


INPUT_QUANTILE = 0.001
"""The training inputs' support is taken between this quantile and its complement, per input, over
every state of the training episodes (those of the first ``skip_start`` s too: the robot is there
at run time, and the model does well there)."""

DEFAULTS: dict[str, PathLocalConfig] = {
    "path-local": PathLocalConfig(),
    "crowd-local": PathLocalConfig(features=("goal", "goal_direction", "discs", "walls"), agents=True, max_speed=1.0)}


def trajectory_context(data: Demonstrations, names: tuple[str, ...], spacing: float, count: int,
                       blend: np.ndarray | None = None, max_speed: float = MAX_SPEED
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every sample's context from its own episode's future path: u (S, count, in_dim), y (S, count, 2),
    mask (S, count) (False past the trajectory's end).

    ``blend`` (S,) in [0, 1) pulls each sample's context points that fraction of the way towards
    the episode's start-goal line, keeping the side they pass on: a global path cuts closer to
    obstacles than the expert drives, and the model must not follow it into them. An episode with
    pedestrians takes the start-goal line itself: the global planner does not see people, and a
    context from the trajectory, which went round them, would hand the model its answer (it then
    follows the context and ignores the crowd).
    """
    samples, width = data.samples, in_dim(names)
    context_u = np.zeros((samples, count, width), dtype=np.float32)
    context_y = np.zeros((samples, count, 2), dtype=np.float32)
    mask = np.zeros((samples, count), dtype=bool)
    discs_all = np.concatenate([data.obstacles, data.pedestrians], axis=1).astype(np.float64)
    crowded = [bool((data.pedestrians[int(data.offsets[e]):int(data.offsets[e + 1]), :, 2] > 0).any())
               for e in range(len(data))]
    offsets = spacing * np.arange(1, count + 1)
    periods = sample_periods(data)
    for e in range(len(data)):
        a, b = int(data.offsets[e]), int(data.offsets[e + 1])
        path = data.robot[a:b, :2].astype(np.float64)
        s = polyline.arc_length(path)
        query = s[:, None] + offsets[None, :]
        points, tangents = polyline.along(path, s, query), polyline.tangents(path, s, query, TANGENT_CHORD)
        goal = data.goal[e].astype(np.float64)
        if crowded[e]:
            start = data.start[e].astype(np.float64)
            line = (goal - start) / max(float(np.hypot(*(goal - start))), 1e-9)
            points = start + np.maximum((points - start) @ line, 0.0)[..., None] * line
            tangents = np.broadcast_to(line, tangents.shape).copy()
        elif blend is not None:
            start = data.start[e].astype(np.float64)
            line = (goal - start) / max(float(np.hypot(*(goal - start))), 1e-9)
            rel = points - start
            lateral = rel - (rel @ line)[..., None] * line
            points = points - blend[a:b, None, None] * lateral
            sideways = tangents - (tangents @ line)[..., None] * line
            tangents = tangents - blend[a:b, None, None] * sideways
            tangents = tangents / np.maximum(np.hypot(tangents[..., 0], tangents[..., 1]), 1e-9)[..., None]
        rows = np.zeros(((b - a) * count, 6))
        rows[:, :2] = points.reshape(-1, 2)
        discs = np.repeat(discs_all[a:b], count, axis=0)
        u = features(rows, np.broadcast_to(goal, (len(rows), 2)), discs, names, data.room[e],
                     np.repeat(periods[a:b], count))
        context_u[a:b] = u.reshape(b - a, count, width)
        context_y[a:b] = path_velocities(points, tangents, goal, max_speed, STOP_DECEL)
        mask[a:b] = query <= s[-1]
    return context_u, context_y, mask


class PathLocalTask:
    """Demonstration samples with their path contexts, for the ``path-local`` CNP."""

    role = ROLE
    TRAIN_METRIC_PAIRS = 20000
    """Training-set metrics are taken on the first this many samples."""
    VAL_METRIC_PAIRS = 200000
    """Validation metrics are taken on at most this many samples (agent sets are built for them at once)."""

    def __init__(self, kind: str, demos: Demonstrations, fit: np.ndarray, val: np.ndarray,
                 config: PathLocalConfig, rng: np.random.Generator):
        check_features(config.features)
        if not (isinstance(config.components, int) and config.components >= 1):
            raise ConfigError(f"components: {config.components!r} is not a whole number of Gaussians >= 1")
        if config.agent_token not in AGENT_TOKENS:
            raise ConfigError(f"agent_token: {config.agent_token!r} is not a token layout "
                              f"(known: {', '.join(AGENT_TOKENS)})")
        self.token = AGENT_TOKENS[config.agent_token]
        if config.context_points < 1 or not config.context_spacing > 0:
            raise ConfigError("context_points/context_spacing: need at least one point a positive distance apart")
        if not 0.0 <= config.context_drop < 1.0:
            raise ConfigError(f"context_drop: {config.context_drop!r} is not a probability below 1")
        if not config.skip_start >= 0:
            raise ConfigError(f"skip_start: {config.skip_start!r} is not a non-negative time")
        if not 0.0 <= config.path_blend < 1.0:
            raise ConfigError(f"path_blend: {config.path_blend!r} is not a fraction in [0, 1)")
        self.kind, self.config, self.names = kind, config, tuple(config.features)
        train, held = demos.select(np.sort(fit)), demos.select(np.sort(val)) if len(val) else None
        u, y = pairs(train, self.names)
        self.normaliser = fit_normaliser(config, torch.from_numpy(u), torch.from_numpy(y))
        low, high = np.quantile(u, [INPUT_QUANTILE, 1.0 - INPUT_QUANTILE], axis=0)
        self.input_range = (low.tolist(), high.tolist())
        self.rng = rng
        self.train = self._tensors(train, config.path_blend)
        self.train_discs = self._discs(train)
        if config.skip_start > 0:
            keep = train.times >= config.skip_start
            self.train = tuple(t[torch.from_numpy(keep)] for t in self.train)
            self.train_discs = tuple(a[keep] for a in self.train_discs) if self.train_discs else None
        self.val = self._tensors(held) if held is not None else None
        self.val_discs = self._discs(held) if held is not None else None

    def _discs(self, data: Demonstrations) -> tuple[np.ndarray, ...] | None:
        """Robot, obstacle and pedestrian rows and the goal of every sample, for agent sets built per batch."""
        if not self.config.agents:
            return None
        goal = np.repeat(data.goal, np.diff(data.offsets), axis=0)
        return data.robot, data.obstacles, data.pedestrians, goal

    def agents(self, discs: tuple[np.ndarray, ...] | None, index) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """The agent tokens and mask of the samples ``index`` (None, None for a model without agents).

        Cut to the most agents any of the samples has (padding comes last and pools to nothing), so
        a batch of five people costs five tokens a sample, not ``MAX_AGENTS``."""
        if discs is None:
            return None, None
        index = np.asarray(index)
        robot, obstacles, pedestrians, goal = (a[index] for a in discs)
        tokens, mask = agent_tokens(robot, obstacles, pedestrians, MAX_AGENTS, goal, self.token, self.config.max_speed)
        width = max(1, int(mask.sum(axis=1).max(initial=0)))
        return torch.from_numpy(tokens[:, :width]).float(), torch.from_numpy(mask[:, :width])

    def _tensors(self, data: Demonstrations, blend: float = 0.0) -> tuple[torch.Tensor, ...]:
        """Normalised query u, target y, context u, context y and mask of every sample."""
        norm, c = self.normaliser, self.config
        u, y = pairs(data, self.names)
        fractions = self.rng.uniform(0.0, blend, data.samples) if blend > 0 else None
        cu, cy, mask = trajectory_context(data, self.names, c.context_spacing, c.context_points, fractions,
                                          c.max_speed)
        return (norm.u(torch.from_numpy(u)).float(), norm.y(torch.from_numpy(y)).float(),
                norm.u(torch.from_numpy(cu)).float(), norm.y(torch.from_numpy(cy)).float(), torch.from_numpy(mask))

    def build(self) -> torch.nn.Module:
        c = self.config
        return CNP(CNPConfig(in_dim=in_dim(self.names), out_dim=2, hidden=c.hidden, latent=c.latent,
                             agent_dim=len(self.token) if c.agents else 0, components=c.components))

    def loss(self, model: torch.nn.Module, generator: torch.Generator) -> torch.Tensor:
        u, y, cu, cy, mask = self.train
        index = torch.randint(len(u), (self.config.batch,), generator=generator)
        keep = torch.rand(len(index), 1, generator=generator) >= self.config.context_drop
        agents, agent_mask = self.agents(self.train_discs, index.numpy())
        if self.config.components > 1:
            return mixture_nll(*model.mixture(cu[index], cy[index], u[index, None], mask[index] & keep, agents,
                                              agent_mask), y[index, None])
        mean, sigma = model(cu[index], cy[index], u[index, None], mask[index] & keep, agents, agent_mask)
        return gaussian_nll(mean, sigma, y[index, None])

    @torch.no_grad()
    def _metrics(self, model: torch.nn.Module, tensors, discs, limit: int | None = None) -> dict[str, float]:
        """Velocity RMSE (m/s) with the path context and without, NLL and mean sigma (m/s) with it."""
        u, y, cu, cy, mask = (t[:limit] for t in tensors)
        if not len(u):
            return {}
        agents, agent_mask = self.agents(discs, np.arange(len(u)))
        norm, metrics = self.normaliser, {}
        for label, m in (("", mask), ("_no_context", torch.zeros_like(mask))):
            mean, sigma = model(cu, cy, u[:, None], m, agents, agent_mask)
            mean, sigma = mean[:, 0], sigma[:, 0]
            metrics[f"rmse{label}"] = torch.sqrt(((norm.y_back(mean) - norm.y_back(y)) ** 2).sum(-1).mean()).item()
            if not label:
                metrics["nll"] = gaussian_nll(mean, sigma, y).item()
                metrics["sigma"] = norm.sigma_back(sigma).mean().item()
        return metrics

    def evaluate(self, model: torch.nn.Module) -> dict[str, float]:
        return self._metrics(model, self.val, self.val_discs, self.VAL_METRIC_PAIRS) if self.val is not None else {}

    def finish(self, checkpoint: Checkpoint) -> dict[str, Any]:
        c = self.config
        metrics = {**{f"train_{k}": v for k, v in self._metrics(checkpoint.model, self.train, self.train_discs,
                                                                self.TRAIN_METRIC_PAIRS).items()},
                   **{f"val_{k}": v for k, v in self.evaluate(checkpoint.model).items()}}
        low, high = self.input_range
        checkpoint.meta.update({"input_low": low, "input_high": high, "input_quantile": INPUT_QUANTILE})
        checkpoint.meta.update({"planner": "cnp-path", "features": list(self.names), "outputs": ["vx", "vy"],
                                "max_speed": c.max_speed, "context": "path", "context_spacing": c.context_spacing,
                                "context_points": c.context_points, "context_drop": c.context_drop,
                                "path_blend": c.path_blend, "skip_start": c.skip_start,
                                "stop_decel": STOP_DECEL, "agents": c.agents,
                                **({"agent_token": list(self.token)} if c.agents else {})})
        return metrics


TASK = PathLocalTask
