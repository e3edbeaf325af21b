"""The learning models, self-contained: Conditional Neural Process and the feed-forward baseline.

CNP (Garnelo et al. 2018; CNMP, Seker et al. 2019). An observation is an input row ``u`` (the
query variable X and the task parameters gamma, concatenated) with its output ``y``. The encoder
maps each observation (u, y) to a representation; their masked mean ``r`` summarises the context;
the decoder maps (r, u_query) to a Gaussian over y: mean and sigma = floor + softplus(.). Trained
with the Gaussian negative log-likelihood.

FFNN: the paper's 5-layer baseline (4 hidden layers + output), same inputs, no context, MSE.

Checkpoints carry the model kind, its config, the input/output normalisation and training
metadata, and are written atomically (temp file + ``os.replace``). Loading checks all of it and
raises :class:`CheckpointError` with a clear message. ``shared.checkpoint_file`` reads the same
files without torch, for the planners whose networks run in numpy.
"""

from __future__ import annotations

import hashlib
import math
import os
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.nn import functional as F

from shared.checkpoint_file import CHECKPOINT_VERSION, KINDS, CheckpointError, read_checkpoint

__all__ = [
    "CHECKPOINT_VERSION",
    "CNP",
    "FFNN",
    "MODEL_TYPES",
    "CNPConfig",
    "Checkpoint",
    "CheckpointError",
    "FFNNConfig",
    "Normaliser",
    "gaussian_nll",
    "load_checkpoint",
    "mixture_nll",
    "save_checkpoint",
    "weights_digest",
]


@dataclass(frozen=True)
class CNPConfig:
    """``agent_dim`` > 0 gives the CNP a second, permutation-invariant set: agent tokens of that
    width, each through ``agent_hidden`` to ``agent_latent`` features, pooled by max and mean.
    ``components`` > 1 makes the output a mixture of that many Gaussians with weights (a mixture
    density network's head): where the expert either passes in front of a person or behind, one
    Gaussian averages the two into the person, a mixture keeps both, and the most probable one is
    the answer.

    ``candidate_dim`` > 0 makes the head a scorer of candidate actions instead (the
    one-step look-ahead of CrowdNav's value networks, as a CNP decoder queried at each candidate):
    every candidate (a row of ``candidate_dim`` features) is scored from r, the query row and the
    agent set pooled *for that candidate*, each agent's token joined by ``pair_dim`` features of
    its encounter with a robot taking that candidate (the cross-attention of an attentive NP from a
    target to its context, here by learned pooling). The output is one logit per candidate."""

    in_dim: int
    out_dim: int
    hidden: tuple[int, ...] = (128, 128, 128)
    latent: int = 128
    sigma_floor: float = 0.01
    agent_dim: int = 0
    agent_hidden: tuple[int, ...] = (64, 64)
    agent_latent: int = 64
    components: int = 1
    candidate_dim: int = 0
    pair_dim: int = 0

    @property
    def output_width(self) -> int:
        """The decoder's outputs: means and raw sigmas per component, then the components' logits
        (one logit for a candidate scorer)."""
        if self.candidate_dim:
            return 1
        return 2 * self.out_dim * self.components + (self.components if self.components > 1 else 0)

    @property
    def agent_width(self) -> int:
        """Width of the pooled agent representation the decoder reads (0 without agents)."""
        return 2 * self.agent_latent if self.agent_dim else 0


@dataclass(frozen=True)
class FFNNConfig:
    in_dim: int
    out_dim: int
    hidden: tuple[int, ...] = (256, 256, 256, 256)


def _mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class CNP(nn.Module):
    kind = "cnp"

    def __init__(self, config: CNPConfig):
        super().__init__()
        self.config = config
        self.encoder = _mlp([config.in_dim + config.out_dim, *config.hidden, config.latent])
        if config.components < 1:
            raise ValueError(f"components: {config.components!r}, need at least one")
        self.decoder = _mlp([config.latent + config.agent_width + config.in_dim + config.candidate_dim, *config.hidden,
                             config.output_width])
        if config.candidate_dim and not config.agent_dim:
            raise ValueError("a candidate scorer needs an agent set (agent_dim)")
        if config.agent_dim:
            self.agents = _mlp([config.agent_dim + config.pair_dim, *config.agent_hidden, config.agent_latent])

    def encode(self, context_u: torch.Tensor, context_y: torch.Tensor,
               context_mask: torch.Tensor | None = None) -> torch.Tensor:
        """(B, N, in), (B, N, out), (B, N) bool -> r (B, latent), the masked mean."""
        h = self.encoder(torch.cat([context_u, context_y], dim=-1))
        if context_mask is None:
            return h.mean(dim=1)
        weights = context_mask.to(h.dtype).unsqueeze(-1)
        return (h * weights).sum(dim=1) / weights.sum(dim=1).clamp_min(1.0)

    def encode_agents(self, agents: torch.Tensor, agent_mask: torch.Tensor) -> torch.Tensor:
        """(B, A, agent_dim), (B, A) bool -> (B, 2 agent_latent): max and mean of the present
        agents' features (ReLU, so an empty set pools to zeros), whatever their order. Only the
        present agents go through the network (a batch of mixed crowds is mostly padding)."""
        present = F.relu(self.agents(agents[agent_mask]))
        h = present.new_zeros((*agent_mask.shape, present.shape[-1])).index_put((*agent_mask.nonzero(as_tuple=True),),
                                                                               present)
        count = agent_mask.to(agents.dtype).sum(dim=1, keepdim=True).clamp_min(1.0)
        return torch.cat([h.amax(dim=1), h.sum(dim=1) / count], dim=-1)

    def decode_mixture(self, r: torch.Tensor, query_u: torch.Tensor, agents_r: torch.Tensor | None = None
                       ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """r (B, latent), query (B, T, in), pooled agents (B, agent_width) -> means, sigmas (B, T, K, out)
        and the components' log weights (B, T, K) (zeros for one component)."""
        if agents_r is not None:
            r = torch.cat([r, agents_r], dim=-1)
        r = r.unsqueeze(1).expand(-1, query_u.shape[1], -1)
        out = self.decoder(torch.cat([r, query_u], dim=-1))
        k, width = self.config.components, self.config.out_dim * self.config.components
        means = out[..., :width].unflatten(-1, (k, self.config.out_dim))
        sigmas = self.config.sigma_floor + F.softplus(out[..., width:2 * width].unflatten(-1, (k, self.config.out_dim)))
        logits = out[..., 2 * width:] if k > 1 else out.new_zeros((*out.shape[:-1], 1))
        return means, sigmas, F.log_softmax(logits, dim=-1)

    def decode(self, r: torch.Tensor, query_u: torch.Tensor,
               agents_r: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """r (B, latent), query (B, T, in), pooled agents (B, agent_width) -> mean, sigma (B, T, out):
        the most probable component's."""
        means, sigmas, log_weights = self.decode_mixture(r, query_u, agents_r)
        best = log_weights.argmax(dim=-1)[..., None, None].expand(*means.shape[:-2], 1, means.shape[-1])
        return means.gather(-2, best).squeeze(-2), sigmas.gather(-2, best).squeeze(-2)

    def score(self, context_u: torch.Tensor, context_y: torch.Tensor, query_u: torch.Tensor,
              candidates: torch.Tensor, agents: torch.Tensor, pairs: torch.Tensor, agent_mask: torch.Tensor,
              context_mask: torch.Tensor | None = None) -> torch.Tensor:
        """A candidate scorer's logits (B, C): query (B, in), candidates (B, C, candidate_dim),
        agents (B, A, agent_dim), their encounters with each candidate (B, C, A, pair_dim), mask (B, A).

        Each (candidate, agent) pair goes through the agent network; a candidate's agents pool by
        max and mean over the present ones (an empty set pools to zeros)."""
        if not self.config.candidate_dim:
            raise ValueError("this CNP has a Gaussian head; score() is for candidate scorers")
        r = self.encode(context_u, context_y, context_mask)
        count = candidates.shape[1]
        tokens = agents.unsqueeze(1).expand(-1, count, -1, -1)
        weights = agent_mask.to(agents.dtype)[:, None, :, None]
        h = F.relu(self.agents(torch.cat([tokens, pairs], dim=-1))) * weights
        pooled = torch.cat([h.amax(dim=2), h.sum(dim=2) / weights.sum(dim=2).clamp_min(1.0)], dim=-1)
        shared = torch.cat([r, query_u], dim=-1).unsqueeze(1).expand(-1, count, -1)
        return self.decoder(torch.cat([shared, pooled, candidates], dim=-1)).squeeze(-1)

    def _agents_r(self, agents, agent_mask) -> torch.Tensor | None:
        if not self.config.agent_dim:
            return None
        if agents is None:
            raise ValueError("this CNP reads an agent set: pass agents and agent_mask")
        return self.encode_agents(agents, agent_mask)

    def forward(self, context_u, context_y, query_u, context_mask=None, agents=None, agent_mask=None):
        """Mean and sigma (B, T, out) at the queries: the most probable component's."""
        return self.decode(self.encode(context_u, context_y, context_mask), query_u, self._agents_r(agents, agent_mask))

    def mixture(self, context_u, context_y, query_u, context_mask=None, agents=None, agent_mask=None):
        """Every component at the queries: means, sigmas (B, T, K, out), log weights (B, T, K)."""
        return self.decode_mixture(self.encode(context_u, context_y, context_mask), query_u,
                                   self._agents_r(agents, agent_mask))


class FFNN(nn.Module):
    kind = "ffnn"

    def __init__(self, config: FFNNConfig):
        super().__init__()
        self.config = config
        self.net = _mlp([config.in_dim, *config.hidden, config.out_dim])

    def forward(self, u: torch.Tensor) -> torch.Tensor:
        return self.net(u)


def mixture_nll(means: torch.Tensor, sigmas: torch.Tensor, log_weights: torch.Tensor,
                target: torch.Tensor) -> torch.Tensor:
    """Mean negative log-likelihood of ``target`` (B, T, out) under Gaussian mixtures: means and
    sigmas (B, T, K, out), log weights (B, T, K). With one component, :func:`gaussian_nll`."""
    z = (target.unsqueeze(-2) - means) / sigmas
    log_p = -(torch.log(sigmas) + 0.5 * z**2 + 0.5 * math.log(2 * math.pi)).sum(dim=-1)
    return -torch.logsumexp(log_weights + log_p, dim=-1).mean()


def gaussian_nll(mean: torch.Tensor, sigma: torch.Tensor, target: torch.Tensor,
                 mask: torch.Tensor | None = None) -> torch.Tensor:
    """Mean negative log-likelihood of ``target`` under independent Gaussians (masked)."""
    nll = torch.log(sigma) + 0.5 * ((target - mean) / sigma) ** 2 + 0.5 * math.log(2 * math.pi)
    nll = nll.sum(dim=-1)
    if mask is None:
        return nll.mean()
    weights = mask.to(nll.dtype)
    return (nll * weights).sum() / weights.sum().clamp_min(1.0)


@dataclass
class Normaliser:
    """Per-dimension affine normalisation of inputs and outputs, fitted on training data."""

    u_mean: list[float]
    u_std: list[float]
    y_mean: list[float]
    y_std: list[float]

    @classmethod
    def fit(cls, u: torch.Tensor, y: torch.Tensor, min_std: float = 1e-3) -> "Normaliser":
        u, y = u.reshape(-1, u.shape[-1]).double(), y.reshape(-1, y.shape[-1]).double()
        return cls(u.mean(0).tolist(), u.std(0).clamp_min(min_std).tolist(),
                   y.mean(0).tolist(), y.std(0).clamp_min(min_std).tolist())

    def _t(self, values: list[float], like: torch.Tensor) -> torch.Tensor:
        return torch.tensor(values, dtype=like.dtype, device=like.device)

    def u(self, u: torch.Tensor) -> torch.Tensor:
        return (u - self._t(self.u_mean, u)) / self._t(self.u_std, u)

    def y(self, y: torch.Tensor) -> torch.Tensor:
        return (y - self._t(self.y_mean, y)) / self._t(self.y_std, y)

    def y_back(self, y: torch.Tensor) -> torch.Tensor:
        return y * self._t(self.y_std, y) + self._t(self.y_mean, y)

    def sigma_back(self, sigma: torch.Tensor) -> torch.Tensor:
        return sigma * self._t(self.y_std, sigma)


MODEL_TYPES: dict[str, tuple[type[nn.Module], type]] = {"cnp": (CNP, CNPConfig), "ffnn": (FFNN, FFNNConfig)}
assert tuple(MODEL_TYPES) == KINDS, "shared.checkpoint_file.KINDS lists the model kinds"


@dataclass
class Checkpoint:
    """A trained model with what is needed to use and trust it."""

    role: str
    model: nn.Module
    normaliser: Normaliser
    meta: dict[str, Any] = field(default_factory=dict)


def weights_digest(state_dict: dict[str, torch.Tensor]) -> str:
    """SHA-256 over the weights (names, shapes, bytes), so corrupted tensor data is detected."""
    digest = hashlib.sha256()
    for name in sorted(state_dict):
        tensor = state_dict[name].detach().cpu().contiguous()
        digest.update(f"{name}:{tuple(tensor.shape)}:{tensor.dtype}".encode())
        digest.update(tensor.numpy().tobytes())
    return digest.hexdigest()


def save_checkpoint(path: str | Path, checkpoint: Checkpoint) -> None:
    """Write atomically: a temp file in the same directory, then ``os.replace``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "checkpoint_version": CHECKPOINT_VERSION,
        "role": checkpoint.role,
        "kind": checkpoint.model.kind,
        "config": asdict(checkpoint.model.config),
        "normaliser": asdict(checkpoint.normaliser),
        "meta": checkpoint.meta,
        "state_dict": {k: v.detach().cpu() for k, v in checkpoint.model.state_dict().items()},
    }
    payload["weights_sha256"] = weights_digest(payload["state_dict"])
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        torch.save(payload, tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def load_checkpoint(path: str | Path, role: str | None = None, kind: str | None = None) -> Checkpoint:
    """Load and check a checkpoint; ``role``/``kind`` (e.g. "global", "cnp") must match if given.
    The file is read and checked by :func:`shared.checkpoint_file.read_checkpoint`; here the
    network is built from its config and must take the weights exactly."""
    data = read_checkpoint(path, role, kind)
    model_type, config_type = MODEL_TYPES[data.kind]
    try:
        raw = dict(data.config)
        names = {f.name for f in fields(config_type)}
        if set(raw) - names:
            raise TypeError(f"unknown config field {sorted(set(raw) - names)[0]!r}")
        for key in ("hidden", "agent_hidden"):
            if key in raw:
                raw[key] = tuple(raw[key])
        model = model_type(config_type(**raw))
        model.load_state_dict({name: torch.from_numpy(array) for name, array in data.arrays.items()}, strict=True)
    except (TypeError, RuntimeError, ValueError) as exc:
        raise CheckpointError(f"{path}: weights do not match the config: {str(exc)[:300]}") from None
    model.eval()
    return Checkpoint(role=data.role, model=model, normaliser=Normaliser(**asdict(data.normaliser)), meta=data.meta)
