"""The global planners' training task: the CNP (``global``) and the FFNN (``ffnn-global``).

Each demonstration is resampled on a phase grid t in [0, 1], with task parameters gamma = start,
goal, nearest-k obstacles (``core.task_parameters``).

CNP batch: ``batch`` demonstrations; each context holds the start (t = 0) and goal (t = 1)
observations plus 0..``max_extra_context`` points of the same demonstration (the via-points mode
selection adds at inference): each is, with probability ``passing_fraction``, where the path
passes an obstacle closest (within ``passing_jitter`` grid steps), else anywhere, so the decoder
learns to follow an observation beside an obstacle; ``targets`` random points per
demonstration; Gaussian NLL. FFNN batch: the same (t, gamma) -> (x, y) targets with MSE.

Validation: the NLL/RMSE of the start+goal decoding on the held-out demonstrations during
training, and at the end also the planner itself on their scenes (collision-free rate, endpoint
error). The loop and the shared options are :mod:`services.learning.train`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from services.global_planner import core
from services.learning.train import TrainConfig, fit_normaliser
from shared.dataset import Demonstrations
from shared.model import CNP, FFNN, Checkpoint, CNPConfig, FFNNConfig, gaussian_nll


@dataclass(frozen=True)
class GlobalConfig(TrainConfig):
    """``targets`` phase points per demonstration; CNP context: 0..``max_extra_context`` extra points,
    ``passing_fraction`` of them within ``passing_jitter`` grid steps of an obstacle's closest pass;
    gamma holds the ``k_obstacles`` nearest obstacles; paths on ``phase_points`` phases."""

    steps: int = 8000
    batch: int = 64
    threads: int = 0
    targets: int = 32
    max_extra_context: int = 6
    passing_fraction: float = 0.5
    passing_jitter: int = 6
    k_obstacles: int = 3
    phase_points: int = 201


DEFAULTS: dict[str, GlobalConfig] = {
    "global": GlobalConfig(),
    "ffnn-global": GlobalConfig(steps=6000, hidden=(256, 256, 256, 256)),
}


def scenes(data: Demonstrations) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(start, goal, obstacles (N, 5)) of each demonstration, obstacles as at its first sample."""
    return [(data.start[e].astype(float), data.goal[e].astype(float),
             data.obstacles[data.offsets[e]].astype(float)) for e in range(len(data))]


def tensors(data: Demonstrations, k: int, points: int) -> tuple[torch.Tensor, torch.Tensor]:
    """gamma (E, 4 + 3k) and positions (E, points, 2) on the phase grid linspace(0, 1, points).

    The expert stops within the goal tolerance (0.2 m), so each path is completed to the goal
    itself at its last speed: a path conditioned on the goal at t = 1 then ends there.
    """
    grid = np.linspace(0.0, 1.0, points)
    gammas, paths = [], []
    for e, (start, goal, obstacles) in enumerate(scenes(data)):
        a, b = data.offsets[e], data.offsets[e + 1]
        times, xy = data.times[a:b].astype(float), data.robot[a:b, :2].astype(float)
        speed = np.linalg.norm(xy[-1] - xy[max(0, len(xy) - 6)]) / max(times[-1] - times[max(0, len(xy) - 6)], 1e-6)
        rest = np.linalg.norm(goal - xy[-1])
        times = np.append(times, times[-1] + rest / max(speed, 0.1))
        xy = np.vstack([xy, goal])
        phase = (times - times[0]) / max(times[-1] - times[0], 1e-6)
        gammas.append(core.task_parameters(start, goal, obstacles, k))
        paths.append(np.stack([np.interp(grid, phase, xy[:, i]) for i in (0, 1)], -1))
    return torch.tensor(np.array(gammas), dtype=torch.float32), torch.tensor(np.array(paths), dtype=torch.float32)


def _inputs(t: torch.Tensor, gamma: torch.Tensor) -> torch.Tensor:
    """(B, T) phases and (B, G) gamma -> (B, T, 1 + G)."""
    return torch.cat([t.unsqueeze(-1), gamma.unsqueeze(1).expand(-1, t.shape[1], -1)], dim=-1)


def passing_points(gamma: torch.Tensor, paths: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(E, k) phase index where each path passes each obstacle slot closest, and (E, k) slot is real."""
    obstacles = gamma[:, 4:].reshape(len(gamma), k, 3)
    distance = torch.linalg.norm(paths[:, :, None, :] - obstacles[:, None, :, :2], dim=-1)
    return distance.argmin(dim=1), obstacles[..., 2] > 0


class _Batches:
    """Seeded random batches of (demonstration, phase index) for both models."""

    def __init__(self, gamma: torch.Tensor, paths: torch.Tensor, config: GlobalConfig):
        self.gamma, self.paths, self.config = gamma, paths, config
        self.grid = torch.linspace(0.0, 1.0, paths.shape[1])
        self.passing, self.real = passing_points(gamma, paths, config.k_obstacles)

    def _gather(self, episodes, index):
        rows = episodes[:, None].expand_as(index)
        return _inputs(self.grid[index], self.gamma[episodes]), self.paths[rows, index]

    def targets(self, gen: torch.Generator):
        c, points = self.config, self.paths.shape[1]
        episodes = torch.randint(len(self.gamma), (c.batch,), generator=gen)
        index = torch.randint(points, (c.batch, c.targets), generator=gen)
        return episodes, self._gather(episodes, index)

    def context(self, episodes: torch.Tensor, gen: torch.Generator):
        """Start, goal and 0..max_extra_context random points of each demonstration, masked."""
        c, points, n = self.config, self.paths.shape[1], len(episodes)
        extra = torch.randint(points, (n, c.max_extra_context), generator=gen)
        slot = torch.randint(c.k_obstacles, (n, c.max_extra_context), generator=gen)
        jitter = torch.randint(-c.passing_jitter, c.passing_jitter + 1, (n, c.max_extra_context), generator=gen)
        near = (self.passing[episodes[:, None], slot] + jitter).clamp(0, points - 1)
        use = ((torch.rand(n, c.max_extra_context, generator=gen) < c.passing_fraction)
               & self.real[episodes[:, None], slot])
        extra = torch.where(use, near, extra)
        ends = torch.tensor([0, points - 1]).expand(len(episodes), 2)
        index = torch.cat([ends, extra], dim=1)
        count = torch.randint(c.max_extra_context + 1, (len(episodes), 1), generator=gen)
        mask = torch.cat([torch.ones(len(episodes), 2, dtype=torch.bool),
                          torch.arange(c.max_extra_context)[None] < count], dim=1)
        u, y = self._gather(episodes, index)
        return u, y, mask



class GlobalTask:
    """Phase-grid paths of the training and held-out demonstrations, and their scenes."""

    role = "global"

    def __init__(self, kind: str, demos: Demonstrations, fit: np.ndarray, val: np.ndarray,
                 config: GlobalConfig, rng: np.random.Generator):
        self.kind, self.config, self.cnp = kind, config, kind == "global"
        gamma, paths = tensors(demos, config.k_obstacles, config.phase_points)
        grid = torch.linspace(0.0, 1.0, config.phase_points).expand(len(fit), -1)
        self.normaliser = fit_normaliser(config, _inputs(grid, gamma[fit]), paths[fit])
        self.batches = _Batches(gamma[fit], paths[fit], config)
        self.val_gamma, self.val_paths = gamma[val], paths[val]
        every = scenes(demos)
        self.val_scenes = [every[e] for e in val]

    def build(self) -> torch.nn.Module:
        c, width = self.config, self.batches.gamma.shape[1] + 1
        if self.cnp:
            return CNP(CNPConfig(in_dim=width, out_dim=2, hidden=c.hidden, latent=c.latent))
        return FFNN(FFNNConfig(in_dim=width, out_dim=2, hidden=c.hidden))

    def loss(self, model: torch.nn.Module, generator: torch.Generator) -> torch.Tensor:
        norm = self.normaliser
        episodes, (u, y) = self.batches.targets(generator)
        if self.cnp:
            cu, cy, mask = self.batches.context(episodes, generator)
            mean, sigma = model(norm.u(cu), norm.y(cy), norm.u(u), mask)
            return gaussian_nll(mean, sigma, norm.y(y))
        return torch.nn.functional.mse_loss(model(norm.u(u)), norm.y(y))

    @torch.inference_mode()
    def _decoded(self, model: torch.nn.Module) -> tuple[torch.Tensor, dict[str, Any]]:
        """The held-out paths decoded from start and goal alone, and their NLL (CNP) and RMSE (m)."""
        norm, gamma, paths = self.normaliser, self.val_gamma, self.val_paths
        u = _inputs(torch.linspace(0.0, 1.0, paths.shape[1]).expand(len(gamma), -1), gamma)
        metrics: dict[str, Any] = {}
        if self.cnp:
            mean, sigma = model(norm.u(u[:, [0, -1]]), norm.y(paths[:, [0, -1]]), norm.u(u))
            metrics["nll_plain"] = float(gaussian_nll(mean, sigma, norm.y(paths)))
        else:
            mean = model(norm.u(u))
        error = norm.y_back(mean) - paths
        metrics["rmse_xy"] = error.pow(2).mean(dim=(0, 1)).sqrt().tolist()
        metrics["rmse"] = float(error.pow(2).sum(-1).mean().sqrt())
        return mean, metrics

    def evaluate(self, model: torch.nn.Module) -> dict[str, float]:
        _, metrics = self._decoded(model)
        return {k: v for k, v in metrics.items() if k != "rmse_xy"}

    def finish(self, checkpoint: Checkpoint) -> dict[str, Any]:
        checkpoint.meta.update({"planner": "cnp" if self.cnp else "ffnn",
                                "features": core.feature_spec(self.config.k_obstacles)})
        if not len(self.val_scenes):
            return {}
        _, decoded = self._decoded(checkpoint.model)
        metrics = {f"val_{k}": v for k, v in decoded.items()}
        checkpoint.meta["metrics"] = metrics  # the FFNN planner's sigma is its val_rmse_xy
        planner = (core.CNPPlanner if self.cnp else core.FFNNPlanner)(checkpoint)
        free, endpoint = [], []
        with torch.inference_mode():
            for start, goal, obstacles in self.val_scenes:
                points, _ = planner.plan(start, goal, obstacles)
                free.append(core.clearance(points, obstacles) > 0)
                endpoint.append(float(np.linalg.norm(points[-1] - goal)))
        metrics["val_collision_free_rate"] = float(np.mean(free))
        metrics["val_endpoint_error_median"] = float(np.median(endpoint))
        return metrics


TASK = GlobalTask
