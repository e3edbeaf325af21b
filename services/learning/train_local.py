"""Training of the local planners from SFM demonstrations: the CNP (``local``) and the FFNN (``ffnn-local``).

Every sample of a demonstration is one (input, velocity) pair: the input row of
:func:`services.local_planner.learned.features` and the expert's world-frame (vx, vy) command.
Demonstrations are split into training and held-out validation episodes.

CNP: each batch holds ``tasks`` tasks; a task is 1..``max_context`` context pairs and ``targets``
target pairs, all drawn at random from the whole training set (not from one demonstration: see
issue 5), trained with the Gaussian NLL. The checkpoint stores ``max_context`` random training
pairs as the fixed deployment context. FFNN: mini-batches of pairs, MSE. Both: Adam with a cosine
learning-rate decay, inputs and outputs normalised, seeded through a torch.Generator and a numpy
Generator only (no global RNG state).

Defaults (:data:`DEFAULTS`): 6000 steps of 1024 targets, Adam(W) 1e-3 -> 1e-5 cosine, one thread;
CNP 3 x 128 hidden, latent 128, 16 tasks of 64 targets and 1..10 context pairs (about 4 min on
the shared 2-core CPU); FFNN 4 x 256 hidden + output (about 6 min). On :data:`DEFAULT_DATA`
they give 100 % success on 200 held-out paper scenes for the CNP with seeds 0 and 1.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from services.local_planner.learned import FEATURES, MAX_SPEED, ROLE, context_digest, features, in_dim
from shared.dataset import Demonstrations
from shared.model import CNP, FFNN, Checkpoint, CNPConfig, FFNNConfig, Normaliser, gaussian_nll, save_checkpoint

DEFAULT_DATA = dict(family="paper", count=1000, seed=1, noise_std=0.15)
"""The default demonstrations (``socnav collect --family paper --count 1000 --seed 1 --engine sim``)."""


@dataclass(frozen=True)
class TrainConfig:
    """Hyper-parameters (SI units where they have any). ``features``: model inputs, in order."""

    features: tuple[str, ...] = ("goal", "goal_direction", "obstacle", "walls")
    hidden: tuple[int, ...] = (128, 128, 128)
    latent: int = 128
    steps: int = 6000
    batch: int = 1024
    tasks: int = 16
    max_context: int = 10
    lr: float = 1e-3
    lr_min: float = 1e-5
    weight_decay: float = 0.0
    val_fraction: float = 0.1
    eval_every: int = 500
    threads: int = 1


DEFAULTS: dict[str, TrainConfig] = {
    "local": TrainConfig(),
    "ffnn-local": TrainConfig(hidden=(256, 256, 256, 256)),
}
KINDS = tuple(DEFAULTS)


def pairs(data: Demonstrations, names: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """All (input, velocity) pairs of a dataset: (S, in_dim), (S, 2), each sample in its episode's room."""
    episode = data.episode_index()
    discs = np.concatenate([data.obstacles, data.pedestrians], axis=1)
    return (features(data.robot, data.goal[episode], discs, names, data.room[episode]),
            data.commands[:, :2].astype(np.float64))


def split(episodes: int, val_fraction: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Shuffled episode indices: training, validation (at least one of each when possible)."""
    order = rng.permutation(episodes)
    n_val = min(max(1, round(val_fraction * episodes)), episodes - 1) if episodes > 1 else 0
    return np.sort(order[n_val:]), np.sort(order[:n_val])


def _lr(step: int, config: TrainConfig) -> float:
    return config.lr_min + 0.5 * (config.lr - config.lr_min) * (1 + math.cos(math.pi * step / max(config.steps, 1)))


class _CNPTask:
    """Batches for the CNP: context and targets drawn from all training pairs."""

    def __init__(self, model: CNP, u: torch.Tensor, y: torch.Tensor, config: TrainConfig, generator: torch.Generator):
        self.model, self.u, self.y, self.config, self.generator = model, u, y, config, generator
        self.per_task = max(1, config.batch // config.tasks)

    def _context(self, tasks: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        k = self.config.max_context
        index = torch.randint(len(self.u), (tasks, k), generator=self.generator)
        count = torch.randint(1, k + 1, (tasks, 1), generator=self.generator)
        mask = torch.arange(k)[None, :] < count
        return self.u[index], self.y[index], mask

    def loss(self) -> torch.Tensor:
        tasks = self.config.tasks
        cu, cy, mask = self._context(tasks)
        index = torch.randint(len(self.u), (tasks, self.per_task), generator=self.generator)
        mean, sigma = self.model(cu, cy, self.u[index], mask)
        return gaussian_nll(mean, sigma, self.y[index])

    @torch.no_grad()
    def predict(self, u: torch.Tensor, context_u: torch.Tensor, context_y: torch.Tensor):
        r = self.model.encode(context_u[None], context_y[None])
        return self.model.decode(r, u[None])


def _metrics(kind: str, predictor, u: torch.Tensor, y: torch.Tensor, normaliser: Normaliser) -> dict[str, float]:
    """Velocity RMSE (m/s) on a set; for the CNP also the NLL (normalised units) and mean sigma (m/s)."""
    if not len(u):
        return {}
    out = predictor(u)
    mean = out[0][0] if kind == "local" else out
    rmse = torch.sqrt(((normaliser.y_back(mean) - normaliser.y_back(y)) ** 2).sum(-1).mean()).item()
    metrics = {"rmse": rmse}
    if kind == "local":
        sigma = out[1][0]
        metrics["nll"] = gaussian_nll(mean, sigma, y).item()
        metrics["sigma"] = normaliser.sigma_back(sigma).mean().item()
    return metrics


def train(kind: str, data: str, out: str, seed: int = 0, progress: bool = True, **overrides: Any) -> dict:
    """Train a local planner model on a dataset file and write its checkpoint to ``out``.

    ``kind``: "local" (CNP) or "ffnn-local" (FFNN). ``overrides`` set :class:`TrainConfig` fields.
    Returns the checkpoint's meta (config, data provenance, metrics, timing).
    """
    if kind not in DEFAULTS:
        raise ValueError(f"unknown local model kind {kind!r} (known: {', '.join(KINDS)})")
    config = replace(DEFAULTS[kind], **overrides)
    names = tuple(config.features)
    unknown = [n for n in names if n not in FEATURES]
    if unknown:
        raise ValueError(f"unknown feature {unknown[0]!r} (known: {', '.join(FEATURES)})")
    started = time.perf_counter()
    threads = torch.get_num_threads()
    torch.set_num_threads(config.threads)
    try:
        rng = np.random.default_rng(seed)
        generator = torch.Generator().manual_seed(seed)
        demos = Demonstrations.load(data)
        train_ep, val_ep = split(len(demos), config.val_fraction, rng)
        u_train, y_train = pairs(demos.select(train_ep), names)
        u_val, y_val = pairs(demos.select(val_ep), names) if len(val_ep) else (u_train[:0], y_train[:0])
        normaliser = Normaliser.fit(torch.from_numpy(u_train), torch.from_numpy(y_train))

        def tensors(u, y):
            return (normaliser.u(torch.from_numpy(u)).float(), normaliser.y(torch.from_numpy(y)).float())

        tu, ty = tensors(u_train, y_train)
        vu, vy = tensors(u_val, y_val)
        torch.manual_seed(seed)  # initial weights only; sampling uses `generator`
        if kind == "local":
            model = CNP(CNPConfig(in_dim=in_dim(names), out_dim=2, hidden=config.hidden, latent=config.latent))
            task = _CNPTask(model, tu, ty, config, generator)
            pick = rng.choice(len(u_train), size=config.max_context, replace=False)
            context_u, context_y = tu[pick], ty[pick]

            def step_loss():
                return task.loss()

            def predictor(u):
                return task.predict(u, context_u, context_y)
        else:
            model = FFNN(FFNNConfig(in_dim=in_dim(names), out_dim=2, hidden=config.hidden))

            def step_loss():
                index = torch.randint(len(tu), (config.batch,), generator=generator)
                return torch.nn.functional.mse_loss(model(tu[index]), ty[index])

            @torch.no_grad()
            def predictor(u):
                return model(u)

        optimiser = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
        history, first_loss, smooth = [], None, None
        bar = tqdm(range(config.steps), desc=f"train {kind}", unit="step", disable=not progress)
        for step in bar:
            for group in optimiser.param_groups:
                group["lr"] = _lr(step, config)
            model.train()
            loss = step_loss()
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            value = loss.item()
            first_loss = value if first_loss is None else first_loss
            smooth = value if smooth is None else 0.98 * smooth + 0.02 * value
            if (step + 1) % config.eval_every == 0 or step + 1 == config.steps:
                model.eval()
                val = _metrics(kind, predictor, vu, vy, normaliser)
                history.append({"step": step + 1, "loss": smooth, **{f"val_{k}": v for k, v in val.items()}})
                bar.set_postfix(loss=f"{smooth:.4f}", val_rmse=f"{val.get('rmse', math.nan):.4f}")
            elif step % 50 == 0:
                bar.set_postfix(loss=f"{smooth:.4f}")
        bar.close()
        model.eval()
        train_metrics = _metrics(kind, predictor, tu[:20000], ty[:20000], normaliser)
        val_metrics = _metrics(kind, predictor, vu, vy, normaliser)
        meta: dict[str, Any] = {
            "planner": "cnp-local" if kind == "local" else "ffnn-local",
            "features": list(names),
            "outputs": ["vx", "vy"],
            "max_speed": MAX_SPEED,
            "train": {**asdict(config), "kind": kind, "seed": seed},
            "data": {"path": str(data), "episodes": len(demos), "samples": demos.samples,
                     "train_episodes": len(train_ep), "val_episodes": len(val_ep), **demos.meta},
            "metrics": {"first_loss": first_loss, "final_loss": smooth,
                        **{f"train_{k}": v for k, v in train_metrics.items()},
                        **{f"val_{k}": v for k, v in val_metrics.items()}},
            "history": history,
            "train_seconds": time.perf_counter() - started,
        }
        if kind == "local":
            meta["context_u"] = _u_back(normaliser, context_u).double().tolist()
            meta["context_y"] = normaliser.y_back(context_y).double().tolist()
            meta["context_sha256"] = context_digest(meta["context_u"], meta["context_y"])
        save_checkpoint(out, Checkpoint(role=ROLE, model=model, normaliser=normaliser, meta=meta))
        return meta
    finally:
        torch.set_num_threads(threads)


def _u_back(normaliser: Normaliser, u: torch.Tensor) -> torch.Tensor:
    return u * torch.tensor(normaliser.u_std, dtype=u.dtype) + torch.tensor(normaliser.u_mean, dtype=u.dtype)


def collect_default(out: str | Path, progress: bool = True, workers: int | None = None) -> Path:
    """Collect :data:`DEFAULT_DATA` into ``out`` (the dataset the shipped weights were trained on)."""
    from services.learning.collect import collect
    from shared import scenarios

    spec = DEFAULT_DATA
    suite = scenarios.generate(spec["family"], spec["count"], spec["seed"])
    meta = {"family": spec["family"], "count": spec["count"], "seed": spec["seed"]}
    collect(suite, spec["noise_std"], workers, progress=progress, meta=meta, engine="sim").save(out)
    return Path(out)
