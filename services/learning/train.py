"""The training loop of every model kind, and the base config they share.

One loop (:func:`train`) trains the four kinds: ``global`` (CNP) and ``ffnn-global`` paths
(:mod:`services.learning.train_global`), ``local`` (CNP) and ``ffnn-local`` velocities
(:mod:`services.learning.train_local`). The loop owns what they have in common: loading the
datasets with their provenance, the seeded split into training and held-out episodes, the
model's seeded initial weights, AdamW with a learning rate warmed up linearly over ``warmup``
steps and then decayed on a cosine to ``lr_min``, periodic validation, optionally keeping the
weights of the best validation RMSE, the progress bar and the atomic checkpoint
(:func:`shared.model.save_checkpoint`).

A task (one per module, :class:`Task`) owns what differs: the dataset turned into tensors, the
model, the batches and their loss, the validation metrics and the checkpoint's meta.

Randomness comes from the seed only: a ``numpy`` Generator for the split and the task's own
draws, the torch RNG forked and seeded for the initial weights, and a ``torch.Generator`` for the
batches; the same seed and data give the same weights.
"""

from __future__ import annotations

import copy
import hashlib
import math
import time
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from tqdm import tqdm

from shared.dataset import Demonstrations
from shared.errors import ConfigError
from shared.model import Checkpoint, Normaliser, save_checkpoint


@dataclass(frozen=True)
class TrainConfig:
    """What every kind is trained with; each task's config adds its own fields.

    ``steps`` optimiser steps of ``batch`` targets; ``lr`` after ``warmup`` linear steps, cosine
    down to ``lr_min`` at the last step; ``weight_decay`` of AdamW; ``val_fraction`` of the
    episodes held out; validation every ``eval_every`` steps; ``keep_best`` saves the weights of
    the lowest validation RMSE instead of the last ones; ``threads`` torch threads (0: torch's
    default); ``hidden``/``latent`` the network's layer widths (``latent``: CNP kinds only);
    ``init``: a checkpoint of the same kind and network to start from (fine-tuning, as each DAgger
    round does): its weights and its normalisation are kept, so the network's inputs mean what
    they meant to it.
    """

    steps: int = 6000
    batch: int = 1024
    lr: float = 1e-3
    lr_min: float = 1e-5
    warmup: int = 0
    weight_decay: float = 0.0
    seed: int = 0
    val_fraction: float = 0.1
    eval_every: int = 500
    keep_best: bool = False
    threads: int = 1
    hidden: tuple[int, ...] = (128, 128, 128)
    latent: int = 128
    init: str = ""


class Task(Protocol):
    """One model kind's part of training, built from the split data by ``Task(kind, demos, fit, val, config, rng)``."""

    role: str
    normaliser: Normaliser

    def build(self) -> torch.nn.Module:
        """The untrained model (called with the torch RNG seeded)."""

    def loss(self, model: torch.nn.Module, generator: torch.Generator) -> torch.Tensor:
        """The loss of one random batch drawn with ``generator``."""

    def evaluate(self, model: torch.nn.Module) -> dict[str, float]:
        """Held-out metrics, among them ``rmse`` when there are held-out episodes."""

    def finish(self, checkpoint: Checkpoint) -> dict[str, Any]:
        """Final metrics of the trained model; may add the kind's entries to ``checkpoint.meta``."""


def task_modules() -> tuple:
    """The modules that each own a training task and its kinds (``TASK``, ``DEFAULTS``), imported lazily."""
    from services.learning import train_crowd_candidates, train_global, train_local, train_path_local

    return train_global, train_local, train_path_local, train_crowd_candidates


def kinds() -> list[str]:
    """Every model kind there is a training task for, in lookup order (``socnav train``'s choices)."""
    return [kind for module in task_modules() for kind in module.DEFAULTS]


def task_type(kind: str) -> tuple[type, dict[str, TrainConfig]]:
    """The task class owning ``kind`` and its kinds' default configs."""
    for module in task_modules():
        if kind in module.DEFAULTS:
            return module.TASK, module.DEFAULTS
    raise ConfigError(f"kind: {kind!r} is not a model kind (known: {', '.join(kinds())})")


KINDS = ("global", "ffnn-global", "local", "ffnn-local")
"""The four kinds of the paper's models (``path-local``, the path-conditioned local CNP, and ``crowd-local``, the
same with an agent set, are the others)."""


def configure(defaults: TrainConfig, **overrides: Any) -> TrainConfig:
    """``defaults`` with ``overrides``; an unknown name is a ConfigError naming it."""
    names = {f.name for f in fields(defaults)}
    unknown = sorted(set(overrides) - names)
    if unknown:
        raise ConfigError(f"unknown training option {unknown[0]!r} (known: {', '.join(sorted(names))})")
    for name in ("hidden", "features"):
        if name in overrides:
            overrides[name] = tuple(overrides[name])
    return replace(defaults, **overrides)


def learning_rate(step: int, config: TrainConfig) -> float:
    """Linear warmup to ``lr`` over ``warmup`` steps, then a cosine down to ``lr_min`` at the end."""
    if step < config.warmup:
        return config.lr * (step + 1) / config.warmup
    progress = (step - config.warmup) / max(config.steps - config.warmup, 1)
    return config.lr_min + 0.5 * (config.lr - config.lr_min) * (1 + math.cos(math.pi * progress))


def fit_normaliser(config: TrainConfig, u: torch.Tensor, y: torch.Tensor) -> Normaliser:
    """The normalisation a task trains with: fitted on ``u``, ``y``, or the ``init`` checkpoint's."""
    if not config.init:
        return Normaliser.fit(u, y)
    from shared.checkpoint_file import read_checkpoint
    return Normaliser(**asdict(read_checkpoint(config.init).normaliser))


def start_from(model: torch.nn.Module, role: str, config: TrainConfig) -> dict:
    """Load the ``init`` checkpoint's weights into ``model`` (same role, kind and network, else a
    ConfigError naming ``init``); returns its provenance for the new checkpoint's meta."""
    from shared.model import CheckpointError, load_checkpoint
    try:
        start = load_checkpoint(config.init, role=role, kind=model.kind)
    except CheckpointError as exc:
        raise ConfigError(f"init: {exc}") from None
    if asdict(start.model.config) != asdict(model.config):
        raise ConfigError(f"init: {config.init} holds a network of another shape "
                          f"({asdict(start.model.config)} vs {asdict(model.config)})")
    model.load_state_dict(start.model.state_dict())
    return {"path": str(config.init), "sha256": hashlib.sha256(Path(config.init).read_bytes()).hexdigest(),
            "kind": start.meta.get("kind"), "steps": start.meta.get("metrics", {}).get("steps")}


def split(episodes: int, val_fraction: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Training and held-out episode indices, in a seeded random order.

    ``round(val_fraction * episodes)`` are held out, at least one when ``val_fraction`` > 0 and at
    least one episode is left to train on.
    """
    order = rng.permutation(episodes)
    n_val = round(val_fraction * episodes)
    n_val = min(max(n_val, 1 if val_fraction > 0 else 0), episodes - 1) if episodes > 1 else 0
    return order[n_val:], order[:n_val]


def load_demonstrations(data: str | Path | list) -> tuple[Demonstrations, dict]:
    """One dataset or several joined, and their provenance (``datasets``: path, sha256, episodes, meta)."""
    paths = [Path(p) for p in ([data] if isinstance(data, (str, Path)) else data)]
    if not paths:
        raise ConfigError("data: no dataset given")
    parts = [Demonstrations.load(p) for p in paths]
    provenance = {"datasets": [{"path": str(p), "sha256": hashlib.sha256(p.read_bytes()).hexdigest(),
                                "episodes": len(d), "meta": d.meta} for p, d in zip(paths, parts)]}
    if len(paths) == 1:
        provenance["path"] = str(paths[0])
    joined = parts[0] if len(parts) == 1 else Demonstrations.concatenate(parts, meta={"joined": True})
    return joined, provenance


def train(kind: str, data: str | Path | list, out: str | Path, seed: int = 0, progress: bool = True,
          **overrides: Any) -> dict:
    """Train a ``kind`` model on ``data`` (a dataset path or a list of them), write its checkpoint to ``out``.

    ``overrides`` replace fields of the kind's config. Returns the checkpoint's meta (config, data
    provenance, metrics, validation history).
    """
    task_class, defaults = task_type(kind)
    config = configure(defaults[kind], seed=seed, **overrides)
    threads = torch.get_num_threads()
    if config.threads:
        torch.set_num_threads(config.threads)
    try:
        return _train(kind, task_class, config, data, Path(out), progress)
    finally:
        torch.set_num_threads(threads)


def _train(kind: str, task_class: type, config: TrainConfig, data, out: Path, progress: bool) -> dict:
    began = time.perf_counter()
    demos, provenance = load_demonstrations(data)
    rng = np.random.default_rng(config.seed)
    fit, val = split(len(demos), config.val_fraction, rng)
    task: Task = task_class(kind, demos, fit, val, config, rng)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(config.seed)
        model = task.build()
    init = start_from(model, task.role, config) if config.init else None
    generator = torch.Generator().manual_seed(config.seed)
    optimiser = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    history: list[dict[str, float]] = []
    first = smooth = None
    best: tuple[float, int, dict] | None = None
    with tqdm(range(config.steps), desc=f"train {kind}", unit="step", disable=not progress) as bar:
        for step in bar:
            for group in optimiser.param_groups:
                group["lr"] = learning_rate(step, config)
            model.train()
            loss = task.loss(model, generator)
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            value = loss.item()
            first = value if first is None else first
            smooth = value if smooth is None else 0.98 * smooth + 0.02 * value
            if (step + 1) % config.eval_every == 0 or step + 1 == config.steps:
                model.eval()
                metrics = task.evaluate(model) if len(val) else {}
                history.append({"step": step + 1, "loss": smooth, **{f"val_{k}": v for k, v in metrics.items()}})
                bar.set_postfix(loss=f"{smooth:.4f}", val_rmse=f"{metrics.get('rmse', math.nan):.4f}")
                if config.keep_best and "rmse" in metrics and (best is None or metrics["rmse"] < best[0]):
                    best = (metrics["rmse"], step + 1, copy.deepcopy(model.state_dict()))
            elif step % 50 == 0:
                bar.set_postfix(loss=f"{smooth:.4f}")
    if best is not None:
        model.load_state_dict(best[2])
    model.eval()
    meta: dict[str, Any] = {
        "kind": kind, "seed": config.seed, "train": {**asdict(config), "kind": kind},
        "data": {**provenance, "episodes": len(demos), "samples": demos.samples,
                 "train_episodes": len(fit), "val_episodes": len(val)},
        "metrics": {}, "history": history, **({"init": init} if init else {}),
    }
    checkpoint = Checkpoint(role=task.role, model=model, normaliser=task.normaliser, meta=meta)
    final = task.finish(checkpoint)
    meta["metrics"] = {"first_loss": first, "final_loss": smooth, "steps": config.steps,
                       **({"best_step": best[1]} if best is not None else {}), **final,
                       "train_seconds": round(time.perf_counter() - began, 1)}
    save_checkpoint(out, checkpoint)
    return meta
