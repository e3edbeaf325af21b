"""Train the global planner models from demonstrations: the CNP (``global``) and the FFNN (``ffnn-global``).

Each demonstration is resampled on a phase grid t in [0, 1] (``Demonstrations.phase``), with
task parameters gamma = start, goal, nearest-k obstacles (``core.task_parameters``). A seeded
split holds out ``val_fraction`` of the demonstrations.

CNP step: a batch of demonstrations; each context holds the start (t = 0) and goal (t = 1)
observations plus 0..``max_extra_context`` points of the same demonstration (the via-points mode
selection adds at inference): each is, with probability ``passing_fraction``, where the path
passes an obstacle closest (within ``passing_jitter`` grid steps), else anywhere, so the decoder
learns to follow an observation beside an obstacle; targets are random points; Gaussian NLL. FFNN step: the same
(t, gamma) -> (x, y) targets with MSE. Adam with a cosine learning-rate decay.

Validation reports the NLL/RMSE of the start+goal decoding and the planner itself on the
held-out scenes (collision-free rate, endpoint error), all stored in the checkpoint with the
config, normalisation and data provenance. Randomness comes from the seed only (a
``torch.Generator`` and ``np.random.default_rng``), so a re-run gives the same model.
"""

from __future__ import annotations

import hashlib
import math
import time
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from services.global_planner import core
from shared.dataset import Demonstrations
from shared.errors import ConfigError
from shared.model import (CNP, FFNN, Checkpoint, CNPConfig, FFNNConfig, Normaliser, gaussian_nll,
                          save_checkpoint)

KINDS = ("global", "ffnn-global")
DEFAULT_DATA = (dict(family="paper", count=1000, seed=1, noise_std=0.15),
                dict(family="multi-static", count=1000, seed=2, noise_std=0.15))
"""The datasets the shipped global weights are trained on (``socnav models rebuild``)."""


@dataclass(frozen=True)
class TrainConfig:
    """Hyper-parameters; ``train(..., **overrides)`` replaces any of them."""

    steps: int = 8000
    batch: int = 64
    targets: int = 32
    max_extra_context: int = 6
    lr: float = 1e-3
    min_lr: float = 1e-5
    hidden: tuple[int, ...] = (128, 128, 128)
    latent: int = 128
    passing_fraction: float = 0.5
    passing_jitter: int = 6
    k_obstacles: int = 3
    phase_points: int = 201
    val_fraction: float = 0.1
    threads: int = 0


DEFAULTS = {
    "global": TrainConfig(),
    "ffnn-global": TrainConfig(steps=6000, hidden=(256, 256, 256, 256)),
}


def load_demonstrations(data: str | Path | list) -> tuple[Demonstrations, dict]:
    """One dataset or several joined, and their provenance (paths, sha256, meta)."""
    paths = [Path(p) for p in ([data] if isinstance(data, (str, Path)) else data)]
    parts = [Demonstrations.load(p) for p in paths]
    provenance = {"datasets": [{"path": str(p), "sha256": hashlib.sha256(p.read_bytes()).hexdigest(),
                                "episodes": len(d), "meta": d.meta} for p, d in zip(paths, parts)]}
    joined = parts[0] if len(parts) == 1 else Demonstrations.concatenate(parts, meta={"joined": True})
    return joined, provenance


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

    def __init__(self, gamma, paths, config: TrainConfig, generator: torch.Generator):
        self.gamma, self.paths, self.config, self.gen = gamma, paths, config, generator
        self.grid = torch.linspace(0.0, 1.0, paths.shape[1])
        self.passing, self.real = passing_points(gamma, paths, config.k_obstacles)

    def _gather(self, episodes, index):
        rows = episodes[:, None].expand_as(index)
        return _inputs(self.grid[index], self.gamma[episodes]), self.paths[rows, index]

    def targets(self):
        c, points = self.config, self.paths.shape[1]
        episodes = torch.randint(len(self.gamma), (c.batch,), generator=self.gen)
        index = torch.randint(points, (c.batch, c.targets), generator=self.gen)
        return episodes, self._gather(episodes, index)

    def context(self, episodes):
        """Start, goal and 0..max_extra_context random points of each demonstration, masked."""
        c, points, n = self.config, self.paths.shape[1], len(episodes)
        extra = torch.randint(points, (n, c.max_extra_context), generator=self.gen)
        slot = torch.randint(c.k_obstacles, (n, c.max_extra_context), generator=self.gen)
        jitter = torch.randint(-c.passing_jitter, c.passing_jitter + 1, (n, c.max_extra_context), generator=self.gen)
        near = (self.passing[episodes[:, None], slot] + jitter).clamp(0, points - 1)
        use = (torch.rand(n, c.max_extra_context, generator=self.gen) < c.passing_fraction) & self.real[episodes[:, None], slot]
        extra = torch.where(use, near, extra)
        ends = torch.tensor([0, points - 1]).expand(len(episodes), 2)
        index = torch.cat([ends, extra], dim=1)
        count = torch.randint(c.max_extra_context + 1, (len(episodes), 1), generator=self.gen)
        mask = torch.cat([torch.ones(len(episodes), 2, dtype=torch.bool),
                          torch.arange(c.max_extra_context)[None] < count], dim=1)
        u, y = self._gather(episodes, index)
        return u, y, mask


def _build(kind: str, config: TrainConfig, in_dim: int, seed: int) -> torch.nn.Module:
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        if kind == "global":
            return CNP(CNPConfig(in_dim=in_dim, out_dim=2, hidden=config.hidden, latent=config.latent))
        return FFNN(FFNNConfig(in_dim=in_dim, out_dim=2, hidden=config.hidden))


def _loss(kind, model, norm: Normaliser, batches: _Batches):
    episodes, (u, y) = batches.targets()
    if kind == "global":
        cu, cy, mask = batches.context(episodes)
        mean, sigma = model(norm.u(cu), norm.y(cy), norm.u(u), mask)
        return gaussian_nll(mean, sigma, norm.y(y))
    return torch.nn.functional.mse_loss(model(norm.u(u)), norm.y(y))


@torch.inference_mode()
def validate(kind: str, checkpoint: Checkpoint, gamma, paths, val_scenes) -> dict:
    """Held-out figures: the start+goal decoding (NLL, RMSE) and the planner on the val scenes."""
    model, norm = checkpoint.model, checkpoint.normaliser
    grid = torch.linspace(0.0, 1.0, paths.shape[1]).expand(len(gamma), -1)
    u = _inputs(grid, gamma)
    metrics = {}
    if kind == "global":
        ends = u[:, [0, -1]], paths[:, [0, -1]]
        mean, sigma = model(norm.u(ends[0]), norm.y(ends[1]), norm.u(u))
        metrics["val_nll_plain"] = float(gaussian_nll(mean, sigma, norm.y(paths)))
        planner = core.CNPPlanner(checkpoint)
    else:
        mean = model(norm.u(u))
        planner = None
    error = norm.y_back(mean) - paths
    metrics["val_rmse_xy"] = error.pow(2).mean(dim=(0, 1)).sqrt().tolist()
    metrics["val_rmse"] = float(error.pow(2).sum(-1).mean().sqrt())
    if planner is None:
        checkpoint.meta["metrics"] = metrics
        planner = core.FFNNPlanner(checkpoint)
    free, endpoint = [], []
    for start, goal, obstacles in val_scenes:
        points, _ = planner.plan(start, goal, obstacles)
        free.append(core.clearance(points, obstacles) > 0)
        endpoint.append(float(np.linalg.norm(points[-1] - goal)))
    metrics["val_collision_free_rate"] = float(np.mean(free))
    metrics["val_endpoint_error_median"] = float(np.median(endpoint))
    return metrics


def train(kind: str, data, out: str | Path, seed: int = 0, progress: bool = True, **overrides) -> dict:
    """Train one global model on ``data`` (a dataset path or a list of them), write ``out``.

    Returns ``{"out", "kind", "seed", "config", "metrics"}``; the metrics are also in the checkpoint.
    """
    if kind not in KINDS:
        raise ConfigError(f"kind: {kind!r} is not a global model (known: {', '.join(KINDS)})")
    names = {f.name for f in fields(TrainConfig)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ConfigError(f"unknown training option {unknown[0]!r} (known: {', '.join(sorted(names))})")
    if "hidden" in overrides:
        overrides["hidden"] = tuple(overrides["hidden"])
    config = replace(DEFAULTS[kind], **overrides)
    if config.threads:
        torch.set_num_threads(config.threads)
    began = time.perf_counter()
    demos, provenance = load_demonstrations(data)
    gamma, paths = tensors(demos, config.k_obstacles, config.phase_points)
    order = np.random.default_rng(seed).permutation(len(demos))
    n_val = int(round(config.val_fraction * len(demos))) if len(demos) > 1 else 0
    val, fit = order[:n_val], order[n_val:]
    grid = torch.linspace(0.0, 1.0, config.phase_points).expand(len(fit), -1)
    norm = Normaliser.fit(_inputs(grid, gamma[fit]), paths[fit])
    model = _build(kind, config, gamma.shape[1] + 1, seed)
    optimiser = torch.optim.Adam(model.parameters(), lr=config.lr)
    schedule = torch.optim.lr_scheduler.LambdaLR(optimiser, lambda step: (
        config.min_lr + 0.5 * (config.lr - config.min_lr) * (1 + math.cos(math.pi * step / config.steps))) / config.lr)
    batches = _Batches(gamma[fit], paths[fit], config, torch.Generator().manual_seed(seed))
    smoothed, first = None, None
    model.train()
    with tqdm(range(config.steps), desc=f"train {kind}", unit="step", disable=not progress) as bar:
        for step in bar:
            loss = _loss(kind, model, norm, batches)
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            schedule.step()
            value = loss.item()
            first = value if first is None else first
            smoothed = value if smoothed is None else 0.98 * smoothed + 0.02 * value
            if step % 20 == 0:
                bar.set_postfix(loss=f"{smoothed:.4f}")
    model.eval()
    train_seconds = time.perf_counter() - began
    meta = {"planner": "cnp" if kind == "global" else "ffnn", "kind": kind, "seed": seed,
            "features": core.feature_spec(config.k_obstacles), "train": asdict(config),
            "data": {**provenance, "train_episodes": len(fit), "val_episodes": len(val)},
            "metrics": {}}
    checkpoint = Checkpoint(role="global", model=model, normaliser=norm, meta=meta)
    metrics = {"loss_first": first, "loss_final": smoothed, "train_seconds": round(train_seconds, 1),
               "steps": config.steps}
    if len(val):
        every = scenes(demos)
        val_scenes = [every[e] for e in val]
        metrics.update(validate(kind, checkpoint, gamma[val], paths[val], val_scenes))
    meta["metrics"] = metrics
    save_checkpoint(out, checkpoint)
    return {"out": str(out), "kind": kind, "seed": seed, "config": asdict(config), "metrics": metrics}
