"""The local planners' training task: the CNP (``local``) and the FFNN (``ffnn-local``).

Every sample of a demonstration is one (input, velocity) pair: the input row of
:func:`services.local_planner.inputs.features` and the expert's world-frame (vx, vy) command.
Inputs and outputs are normalised on the training pairs.

CNP: each batch holds ``tasks`` tasks; a task is 1..``max_context`` context pairs and
``batch / tasks`` target pairs, all drawn at random from the whole training set (not from one
demonstration, so a context says what the expert does anywhere, as at deployment), trained with
the Gaussian NLL. The checkpoint stores ``max_context`` random training pairs as the fixed
deployment context. FFNN: mini-batches of ``batch`` pairs, MSE. The loop and the shared options
are :mod:`services.learning.train`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from services.learning.train import TrainConfig, fit_normaliser
from services.local_planner.inputs import check_features, features, in_dim
from services.local_planner.learned import MAX_SPEED, ROLE, context_digest
from shared.dataset import Demonstrations
from shared.episode import DEFAULT_DT
from shared.model import CNP, FFNN, Checkpoint, CNPConfig, FFNNConfig, gaussian_nll


@dataclass(frozen=True)
class LocalConfig(TrainConfig):
    """``features``: model inputs, in order; CNP: ``tasks`` per batch, 1..``max_context`` context pairs."""

    features: tuple[str, ...] = ("goal", "goal_direction", "obstacle", "walls")
    tasks: int = 16
    max_context: int = 10


DEFAULTS: dict[str, LocalConfig] = {
    "local": LocalConfig(),
    "ffnn-local": LocalConfig(hidden=(256, 256, 256, 256)),
}


PERIOD_DIGITS = 4
"""Decimal digits (0.1 ms) of the training samples' periods."""


def sample_periods(data: Demonstrations) -> np.ndarray:
    """(S,) each sample's control period as a planner measures it (:class:`shared.planning.ControlPeriod`):
    the time since its episode's previous sample, ``DEFAULT_DT`` at the first. Rounded to
    ``PERIOD_DIGITS``: the stored times are float32, a few microseconds off after a minute."""
    periods = np.round(np.diff(data.times.astype(np.float64), prepend=0.0), PERIOD_DIGITS)
    periods[data.offsets[:-1][np.diff(data.offsets) > 0]] = DEFAULT_DT
    return np.where(periods > 0.0, periods, DEFAULT_DT)


def pairs(data: Demonstrations, names: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """All (input, velocity) pairs of a dataset: (S, in_dim), (S, 2), each sample in its episode's room."""
    episode = data.episode_index()
    discs = np.concatenate([data.obstacles, data.pedestrians], axis=1)
    period = sample_periods(data) if "period" in names else DEFAULT_DT
    return (features(data.robot, data.goal[episode], discs, names, data.room[episode], period),
            data.commands[:, :2].astype(np.float64))


class LocalTask:
    """Velocity pairs of the training and held-out episodes, and the CNP's deployment context."""

    role = ROLE
    TRAIN_METRIC_PAIRS = 20000
    """Training-set metrics are taken on the first this many pairs."""

    def __init__(self, kind: str, demos: Demonstrations, fit: np.ndarray, val: np.ndarray,
                 config: LocalConfig, rng: np.random.Generator):
        check_features(config.features)
        self.kind, self.config, self.names = kind, config, tuple(config.features)
        self.cnp = kind == "local"
        u_train, y_train = pairs(demos.select(np.sort(fit)), self.names)
        u_val, y_val = pairs(demos.select(np.sort(val)), self.names) if len(val) else (u_train[:0], y_train[:0])
        self.normaliser = fit_normaliser(config, torch.from_numpy(u_train), torch.from_numpy(y_train))
        self.u, self.y = self._tensors(u_train, y_train)
        self.val_u, self.val_y = self._tensors(u_val, y_val)
        if self.cnp:
            pick = rng.choice(len(u_train), size=config.max_context, replace=False)
            self.context_u, self.context_y = self.u[pick], self.y[pick]

    def _tensors(self, u: np.ndarray, y: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        return (self.normaliser.u(torch.from_numpy(u)).float(), self.normaliser.y(torch.from_numpy(y)).float())

    def build(self) -> torch.nn.Module:
        c, width = self.config, in_dim(self.names)
        if self.cnp:
            return CNP(CNPConfig(in_dim=width, out_dim=2, hidden=c.hidden, latent=c.latent))
        return FFNN(FFNNConfig(in_dim=width, out_dim=2, hidden=c.hidden))

    def loss(self, model: torch.nn.Module, generator: torch.Generator) -> torch.Tensor:
        c = self.config
        if not self.cnp:
            index = torch.randint(len(self.u), (c.batch,), generator=generator)
            return torch.nn.functional.mse_loss(model(self.u[index]), self.y[index])
        k = c.max_context
        index = torch.randint(len(self.u), (c.tasks, k), generator=generator)
        count = torch.randint(1, k + 1, (c.tasks, 1), generator=generator)
        mask = torch.arange(k)[None, :] < count
        targets = torch.randint(len(self.u), (c.tasks, max(1, c.batch // c.tasks)), generator=generator)
        mean, sigma = model(self.u[index], self.y[index], self.u[targets], mask)
        return gaussian_nll(mean, sigma, self.y[targets])

    @torch.no_grad()
    def _metrics(self, model: torch.nn.Module, u: torch.Tensor, y: torch.Tensor) -> dict[str, float]:
        """Velocity RMSE (m/s); for the CNP also the NLL (normalised units) and mean sigma (m/s)."""
        if not len(u):
            return {}
        norm = self.normaliser
        if self.cnp:
            mean, sigma = model.decode(model.encode(self.context_u[None], self.context_y[None]), u[None])
            mean, sigma = mean[0], sigma[0]
        else:
            mean = model(u)
        metrics = {"rmse": torch.sqrt(((norm.y_back(mean) - norm.y_back(y)) ** 2).sum(-1).mean()).item()}
        if self.cnp:
            metrics["nll"] = gaussian_nll(mean, sigma, y).item()
            metrics["sigma"] = norm.sigma_back(sigma).mean().item()
        return metrics

    def evaluate(self, model: torch.nn.Module) -> dict[str, float]:
        return self._metrics(model, self.val_u, self.val_y)

    def finish(self, checkpoint: Checkpoint) -> dict[str, Any]:
        model, norm, meta = checkpoint.model, checkpoint.normaliser, checkpoint.meta
        n = self.TRAIN_METRIC_PAIRS
        metrics = {**{f"train_{k}": v for k, v in self._metrics(model, self.u[:n], self.y[:n]).items()},
                   **{f"val_{k}": v for k, v in self.evaluate(model).items()}}
        meta.update({"planner": "cnp-local" if self.cnp else "ffnn-local", "features": list(self.names),
                     "outputs": ["vx", "vy"], "max_speed": MAX_SPEED})
        if self.cnp:
            u = self.context_u * torch.tensor(norm.u_std) + torch.tensor(norm.u_mean)
            meta["context_u"] = u.double().tolist()
            meta["context_y"] = norm.y_back(self.context_y).double().tolist()
            meta["context_sha256"] = context_digest(meta["context_u"], meta["context_y"])
        return metrics


TASK = LocalTask
