"""The training task of the candidate-scoring crowd CNP (``crowd-candidates``, the ``cnp-crowd`` planner).

The same samples and path contexts as ``crowd-local`` (:mod:`services.learning.train_path_local`),
with another head: each batch's candidate velocities, agent tokens and encounters are built from
the stored discs (:func:`services.local_planner.candidates.scene_features`), the model scores every
candidate, and the loss is the cross-entropy to the soft target round the expert's velocity
(:func:`services.local_planner.candidates.soft_targets`). Validation reports the RMSE (m/s) of the
command the planner would drive (:func:`services.local_planner.candidates.refined_command`) and
how often the best-scored candidate is the target's (``top1``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch.nn import functional as F

from services.learning.train_path_local import PathLocalConfig, PathLocalTask
from services.local_planner.candidates import (
    CANDIDATE,
    CANDIDATES,
    HEAD,
    HEADINGS,
    HORIZON,
    LABEL_WIDTH,
    PAIR,
    PREFERRED_FRACTIONS,
    REFINE_RADIUS,
    SPEED_FRACTIONS,
    TOKEN,
    refined_command,
    scene_features,
    soft_targets,
)
from services.local_planner.inputs import in_dim
from services.local_planner.learned import STOP_DECEL
from shared.dataset import Demonstrations
from shared.errors import ConfigError
from shared.model import CNP, Checkpoint, CNPConfig


@dataclass(frozen=True)
class CandidateConfig(PathLocalConfig):
    """``crowd-local``'s options, and the scorer's: ``agent_hidden``/``agent_latent`` the widths
    of the network each (candidate, agent) pair goes through (it runs candidates x agents times a
    sample, so it is kept small); ``label_width``: m/s, the soft target's kernel width."""

    agent_hidden: tuple[int, ...] = (32,)
    agent_latent: int = 32
    label_width: float = LABEL_WIDTH


DEFAULTS: dict[str, CandidateConfig] = {
    "crowd-candidates": CandidateConfig(features=("goal", "goal_direction", "discs", "walls"), agents=True,
                                        max_speed=1.0, hidden=(128, 128), batch=128, steps=6000)}

METRIC_CHUNK = 1024
"""Validation samples scored at once (each is candidates x agents pairs)."""


class CandidateTask(PathLocalTask):
    """Demonstration samples with their path contexts and scenes, for the candidate scorer."""

    TRAIN_METRIC_PAIRS = 4096
    VAL_METRIC_PAIRS = 20000

    def __init__(self, kind: str, demos: Demonstrations, fit: np.ndarray, val: np.ndarray,
                 config: CandidateConfig, rng: np.random.Generator):
        if not config.agents:
            raise ConfigError("agents: a candidate scorer reads the agent set; it cannot be false")
        if config.components != 1:
            raise ConfigError("components: a candidate scorer has no Gaussian mixture; leave it at 1")
        if not config.label_width > 0:
            raise ConfigError(f"label_width: {config.label_width!r} is not a positive speed")
        super().__init__(kind, demos, fit, val, config, rng)
        self.train_labels = self._labels(self.train)
        self.val_labels = self._labels(self.val) if self.val is not None else None

    def _discs(self, data: Demonstrations) -> tuple[np.ndarray, ...] | None:
        """Robot, obstacle and pedestrian rows, goal and room of every sample."""
        repeats = np.diff(data.offsets)
        return (data.robot, data.obstacles, data.pedestrians, np.repeat(data.goal, repeats, axis=0),
                np.repeat(data.room, repeats, axis=0))

    def _labels(self, tensors) -> np.ndarray:
        return self.normaliser.y_back(tensors[1]).double().numpy()

    def build(self) -> torch.nn.Module:
        c = self.config
        return CNP(CNPConfig(in_dim=in_dim(self.names), out_dim=2, hidden=c.hidden, latent=c.latent,
                             agent_dim=len(TOKEN), agent_hidden=c.agent_hidden, agent_latent=c.agent_latent,
                             candidate_dim=len(CANDIDATE), pair_dim=len(PAIR)))

    def _scores(self, model: CNP, tensors, discs, index: np.ndarray, context_mask: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, np.ndarray]:
        """Logits (B, C) of samples ``index`` and their candidate velocities (B, C, 2)."""
        u, _, cu, cy, mask = tensors
        robot, obstacles, pedestrians, goal, room = (a[index] for a in discs)
        velocities, candidates, tokens, pairs, agent_mask = scene_features(
            robot, goal, room, obstacles, pedestrians, self.config.max_speed, STOP_DECEL)
        rows = torch.from_numpy(index)
        logits = model.score(cu[rows], cy[rows], u[rows], torch.from_numpy(candidates).float(),
                             torch.from_numpy(tokens).float(), torch.from_numpy(pairs).float(),
                             torch.from_numpy(agent_mask), mask[rows] if context_mask is None else context_mask)
        return logits, velocities

    def loss(self, model: torch.nn.Module, generator: torch.Generator) -> torch.Tensor:
        mask = self.train[4]
        index = torch.randint(len(mask), (self.config.batch,), generator=generator)
        keep = torch.rand(len(index), 1, generator=generator) >= self.config.context_drop
        numbers = index.numpy()
        logits, velocities = self._scores(model, self.train, self.train_discs, numbers, mask[index] & keep)
        target = torch.from_numpy(soft_targets(velocities, self.train_labels[numbers], self.config.label_width)).float()
        return -(target * F.log_softmax(logits, dim=-1)).sum(-1).mean()

    @torch.no_grad()
    def _metrics(self, model: torch.nn.Module, tensors, discs, limit: int | None = None) -> dict[str, float]:
        """RMSE (m/s) of the driven command, the target's cross-entropy and the best candidate's agreement."""
        if tensors is None or not len(tensors[0]):
            return {}
        labels = self.train_labels if tensors is self.train else self.val_labels
        count = min(len(tensors[0]), limit or len(tensors[0]))
        squared = entropy = agree = 0.0
        for start in range(0, count, METRIC_CHUNK):
            index = np.arange(start, min(start + METRIC_CHUNK, count))
            logits, velocities = self._scores(model, tensors, discs, index)
            label = labels[index]
            target = soft_targets(velocities, label, self.config.label_width)
            scores = logits.double().numpy()
            command = refined_command(velocities, scores)
            squared += float(((command - label) ** 2).sum())
            entropy += float(-(torch.from_numpy(target) * F.log_softmax(logits.double(), -1)).sum())
            agree += float((scores.argmax(1) == target.argmax(1)).sum())
        return {"rmse": float(np.sqrt(squared / count)), "cross_entropy": entropy / count, "top1": agree / count}

    def finish(self, checkpoint: Checkpoint) -> dict[str, Any]:
        metrics = super().finish(checkpoint)
        c = self.config
        checkpoint.meta.update({"head": HEAD, "candidates": CANDIDATES, "headings": HEADINGS,
                                "speed_fractions": list(SPEED_FRACTIONS),
                                "preferred_fractions": list(PREFERRED_FRACTIONS), "horizon": HORIZON,
                                "label_width": c.label_width, "refine_radius": REFINE_RADIUS,
                                "agent_token": list(TOKEN), "pair": list(PAIR), "candidate": list(CANDIDATE)})
        return metrics


TASK = CandidateTask
