"""The crowd CNP that scores candidate velocities (``cnp-crowd`` with a ``crowd-candidates`` checkpoint).

A Gaussian (or mixture) head must put out the expert's velocity from the scene alone; among
people a small error in that one velocity is a collision. This head asks the question the
expert asks: for each velocity the robot could drive (:func:`candidate_velocities`, a fixed polar
set in the goal's frame), what happens to every agent near it? Each agent's token is joined by
its encounter with a robot taking that candidate (:func:`pair_features`: relative velocity, time
and gap of the closest approach, time to contact, all under constant velocities), the network
pools them per candidate and scores the candidate (:meth:`shared.model.CNP.score`). Trained on
``vo``'s demonstrations with a soft target (a Gaussian kernel of width ``LABEL_WIDTH`` round the
expert's velocity over the candidates); the command is the scores' weighted mean of the best
candidate and those within ``REFINE_RADIUS`` of it, so it is not stuck on the grid.

Everything is in the goal's frame (x towards the goal): the scene of a robot heading east is then
the same input as that of one heading north. The path context r and the input row are the
path-conditioned CNP's (:mod:`services.local_planner.learned`).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from services.local_planner.inputs import AGENT_RANGE, MAX_AGENTS
from services.local_planner.learned import (
    ROLE,
    WEIGHTS,
    PathContextPlanner,
    check_path_local,
    limited_twist,
)
from shared.checkpoint_file import CheckpointError, linears, read_checkpoint
from shared.planning import ROBOT_RADIUS, Twist, WorldView

HEAD = "candidates"
"""``meta.head`` of a candidate scorer's checkpoint."""
HEADINGS = 16
"""Directions of the polar candidates, evenly spaced from the goal's direction."""
SPEED_FRACTIONS = (1.0 / 3.0, 2.0 / 3.0, 1.0)
"""The polar candidates' speeds, as fractions of ``max_speed``."""
PREFERRED_FRACTIONS = (0.25, 0.5, 0.75, 1.0)
"""The preferred velocity (at the goal, with the arrival profile) enters at these fractions."""
CANDIDATES = HEADINGS * len(SPEED_FRACTIONS) + len(PREFERRED_FRACTIONS) + 1
"""Candidates per tick: the polar set, the preferred velocity's fractions and standing still."""
HORIZON = 4.0
"""s: times of contact and closest approach later than this read as this (``vo``'s horizon)."""
TOKEN = ("x", "y", "vx", "vy", "radius", "gap", "pedestrian")
"""An agent's token in the goal frame: offset (m / 3), velocity (m/s), radius (m / 0.5), surface
gap (m / 3), 1 for a pedestrian."""
PAIR = ("wx", "wy", "closest_time", "closest_gap", "contact_time")
"""An agent's encounter with one candidate: velocity relative to the robot taking it (m/s), time
(s / HORIZON) and clearance (m / 3, robot radius included) of the closest approach, time to
contact (s / HORIZON; 1 for none within the horizon)."""
CANDIDATE = ("vx", "vy", "speed", "goal_distance", "wall_time")
"""A candidate's own row: its velocity in the goal frame and speed (/ max_speed), the distance to
the goal (m / 5, capped at 1) and the time until the robot would touch a wall taking it (s / HORIZON)."""
LABEL_WIDTH = 0.15
"""m/s: the soft target's kernel width round the expert's velocity."""
REFINE_RADIUS = 0.3
"""m/s: the command averages the candidates this close to the best one by their scores."""
GOAL_SCALE = 5.0


def goal_frame(robot: np.ndarray, goal: np.ndarray) -> np.ndarray:
    """(S, 2) unit vectors from each robot (S, >=2) to its goal (S, 2); +x where they coincide."""
    offset = np.asarray(goal, dtype=np.float64)[:, :2] - np.asarray(robot, dtype=np.float64)[:, :2]
    norm = np.hypot(offset[:, 0], offset[:, 1])
    unit = offset / np.maximum(norm, 1e-9)[:, None]
    return np.where(norm[:, None] > 1e-9, unit, np.array([1.0, 0.0]))


def _to_frame(vectors: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """World-frame vectors (S, ..., 2) in the frames whose x axes are ``axis`` (S, 2)."""
    shape = (len(axis),) + (1,) * (vectors.ndim - 2)
    cos, sin = axis[:, 0].reshape(shape), axis[:, 1].reshape(shape)
    x, y = vectors[..., 0], vectors[..., 1]
    return np.stack([cos * x + sin * y, -sin * x + cos * y], axis=-1)


def candidate_velocities(robot: np.ndarray, goal: np.ndarray, max_speed: float, stop_decel: float) -> np.ndarray:
    """(S, CANDIDATES, 2) world-frame candidate velocities of S robots (S, 6) towards goals (S, 2)."""
    axis = goal_frame(robot, goal)
    angles = np.arange(HEADINGS) * (2.0 * math.pi / HEADINGS)
    polar = np.array([[max_speed * f * math.cos(a), max_speed * f * math.sin(a)]
                      for f in SPEED_FRACTIONS for a in angles])
    distance = np.hypot(*(np.asarray(goal, dtype=np.float64)[:, :2] - np.asarray(robot, dtype=np.float64)[:, :2]).T)
    preferred = np.minimum(max_speed, np.sqrt(2.0 * stop_decel * distance))
    ahead = np.stack([np.outer(preferred, PREFERRED_FRACTIONS), np.zeros((len(axis), len(PREFERRED_FRACTIONS)))], -1)
    local = np.concatenate([np.broadcast_to(polar, (len(axis), *polar.shape)), ahead, np.zeros((len(axis), 1, 2))], 1)
    cos, sin = axis[:, 0, None], axis[:, 1, None]
    return np.stack([cos * local[..., 0] - sin * local[..., 1], sin * local[..., 0] + cos * local[..., 1]], axis=-1)


def nearest_agents(robot: np.ndarray, obstacles: np.ndarray, pedestrians: np.ndarray,
                   count: int = MAX_AGENTS) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The agent sets of S samples (rows x, y, radius, vx, vy; radius <= 0 padding): discs (S, A, 5),
    pedestrian flags (S, A) and mask (S, A), every disc within AGENT_RANGE, nearest first, at most
    ``count``, cut to the most any sample has (at least one column)."""
    samples = len(robot)
    obstacles = np.asarray(obstacles, dtype=np.float64).reshape(samples, -1, 5)
    pedestrians = np.asarray(pedestrians, dtype=np.float64).reshape(samples, -1, 5)
    discs = np.concatenate([obstacles, pedestrians], axis=1)
    kind = np.broadcast_to(np.concatenate([np.zeros(obstacles.shape[1]), np.ones(pedestrians.shape[1])]),
                           discs.shape[:2])
    offset = discs[:, :, :2] - robot[:, None, :2]
    gap = np.hypot(offset[..., 0], offset[..., 1]) - discs[..., 2]
    present = (discs[..., 2] > 0.0) & (gap <= AGENT_RANGE)
    order = np.argsort(np.where(present, gap, np.inf), axis=1, kind="stable")[:, :count]
    rows = np.arange(samples)[:, None]
    mask = present[rows, order]
    width = max(1, int(mask.sum(axis=1).max(initial=0)))
    order, mask = order[:, :width], mask[:, :width]
    return np.where(mask[..., None], discs[rows, order], 0.0), np.where(mask, kind[rows, order], 0.0), mask


def scene_features(robot: np.ndarray, goal: np.ndarray, room: np.ndarray, obstacles: np.ndarray,
                   pedestrians: np.ndarray, max_speed: float, stop_decel: float
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Everything a candidate scorer reads beyond the CNP's row, for S samples: candidate
    velocities (S, C, 2, world frame), candidate rows (S, C, len(CANDIDATE)), agent tokens
    (S, A, len(TOKEN)), encounters (S, C, A, len(PAIR)) and the agent mask (S, A). ``room`` is
    (4,) or (S, 4)."""
    robot = np.asarray(robot, dtype=np.float64).reshape(-1, 6)
    goal = np.asarray(goal, dtype=np.float64).reshape(-1, 2)
    samples = len(robot)
    axis = goal_frame(robot, goal)
    velocities = candidate_velocities(robot, goal, max_speed, stop_decel)
    local = _to_frame(velocities, axis)
    distance = np.hypot(*(goal - robot[:, :2]).T)
    room = np.broadcast_to(np.asarray(room, dtype=np.float64), (samples, 4))
    candidates = np.concatenate([local / max_speed, np.hypot(local[..., 0], local[..., 1])[..., None] / max_speed,
                                 np.broadcast_to(np.minimum(distance / GOAL_SCALE, 1.0)[:, None, None],
                                                 (*local.shape[:2], 1)),
                                 _wall_time(robot, room, velocities)[..., None] / HORIZON], axis=-1)
    discs, kind, mask = nearest_agents(robot, obstacles, pedestrians)
    offset = discs[..., :2] - robot[:, None, :2]
    radius = discs[..., 2]
    gap = np.hypot(offset[..., 0], offset[..., 1]) - radius
    tokens = np.concatenate([_to_frame(offset, axis) / 3.0, _to_frame(discs[..., 3:5], axis),
                             radius[..., None] / 0.5, gap[..., None] / 3.0, kind[..., None]], axis=-1)
    relative = discs[:, None, :, 3:5] - velocities[:, :, None, :]
    pairs = np.concatenate([_to_frame(relative, axis), *(_encounter(offset[:, None], relative,
                                                                    radius[:, None] + ROBOT_RADIUS))], axis=-1)
    tokens = np.where(mask[..., None], tokens, 0.0)
    pairs = np.where(mask[:, None, :, None], pairs, 0.0)
    return velocities, candidates, tokens, pairs, mask


def _encounter(offset: np.ndarray, relative: np.ndarray, reach: np.ndarray) -> tuple[np.ndarray, ...]:
    """Closest-approach time (/ HORIZON), clearance (m / 3) and time to contact (/ HORIZON) of
    agents at ``offset`` moving at ``relative`` to the robot, touching at centre distance ``reach``;
    each (..., 1)."""
    speed2 = np.einsum("...k,...k->...", relative, relative)
    along = np.einsum("...k,...k->...", offset, relative)
    closest_time = np.clip(-along / np.maximum(speed2, 1e-9), 0.0, HORIZON)
    closest = offset + relative * closest_time[..., None]
    clearance = np.hypot(closest[..., 0], closest[..., 1]) - reach
    inside = np.einsum("...k,...k->...", offset, offset) - reach ** 2
    discriminant = along ** 2 - speed2 * inside
    first = (-along - np.sqrt(np.maximum(discriminant, 0.0))) / np.maximum(speed2, 1e-9)
    contact = np.where((along < 0) & (discriminant > 0) & (inside > 0), first, HORIZON)
    contact = np.where(inside <= 0, np.where(along < 0, 0.0, HORIZON), contact)
    return (closest_time[..., None] / HORIZON, clearance[..., None] / 3.0,
            np.clip(contact, 0.0, HORIZON)[..., None] / HORIZON)


def _wall_time(robot: np.ndarray, room: np.ndarray, velocities: np.ndarray) -> np.ndarray:
    """(S, C) s until the robot's disc touches a wall of ``room`` (S, 4) taking each candidate
    (HORIZON at most, and for an open side or a standstill)."""
    times = np.full(velocities.shape[:2], HORIZON)
    with np.errstate(divide="ignore", invalid="ignore"):
        for axis, (low, high) in enumerate(((0, 1), (2, 3))):
            v = velocities[..., axis]
            position = robot[:, axis, None]
            ahead = np.where(v > 0, room[:, high, None] - ROBOT_RADIUS - position,
                             position - room[:, low, None] - ROBOT_RADIUS)
            t = np.where(np.abs(v) > 1e-9, np.maximum(ahead, 0.0) / np.abs(v), HORIZON)
            times = np.minimum(times, np.nan_to_num(t, nan=HORIZON, posinf=HORIZON))
    return np.clip(times, 0.0, HORIZON)


def soft_targets(velocities: np.ndarray, label: np.ndarray, width: float = LABEL_WIDTH) -> np.ndarray:
    """(S, C) target distribution over candidates (S, C, 2): a Gaussian kernel round the expert's
    velocity (S, 2)."""
    distance2 = ((velocities - label[:, None, :]) ** 2).sum(-1)
    logits = -distance2 / (2.0 * width ** 2)
    weights = np.exp(logits - logits.max(axis=1, keepdims=True))
    return weights / weights.sum(axis=1, keepdims=True)


def refined_command(velocities: np.ndarray, logits: np.ndarray, radius: float = REFINE_RADIUS) -> np.ndarray:
    """(S, 2) commands: the softmax-weighted mean of the best candidate and those within ``radius``."""
    best = np.argmax(logits, axis=1)
    rows = np.arange(len(logits))
    near = np.hypot(*(velocities - velocities[rows, best][:, None, :]).transpose(2, 0, 1)) <= radius
    weights = np.where(near, np.exp(logits - logits[rows, best][:, None]), 0.0)
    return (weights[..., None] * velocities).sum(1) / weights.sum(1, keepdims=True)


class CandidateCrowdPlanner(PathContextPlanner):
    """``cnp-crowd`` from a candidate scorer's checkpoint (``crowd-candidates``): each tick scores
    :data:`CANDIDATES` velocities and drives :func:`refined_command` of them. ``last_sigma`` is the
    spread (m/s, per axis) of the candidates under the scores' softmax, so the guard reads a
    scorer torn between ways as uncertain; ``last_input_z``, ``last_support_gap``,
    ``last_context`` and ``last_agents`` as the path-conditioned CNP's."""

    kind = "cnp"
    name = "cnp-crowd"

    def __init__(self, checkpoint: str | Path | None = None, max_speed: float | None = None):
        path = Path(checkpoint) if checkpoint is not None else WEIGHTS / "cnp_crowd.pt"
        self.checkpoint = read_checkpoint(path, role=ROLE, kind=self.kind)
        threadpool_limits(limits=1, user_api="blas")  # products of a few hundred rows: threads only contend
        if self.checkpoint.meta.get("head") != HEAD:
            raise CheckpointError(f"{path}: meta.head is not {HEAD!r}: not a candidate scorer")
        self.features = check_path_local(self.checkpoint, path)
        meta, config = self.checkpoint.meta, self.checkpoint.config
        self.max_speed = float(max_speed if max_speed is not None else meta["max_speed"])
        self.trained_speed = float(meta["max_speed"])
        self._load_inputs(meta)
        width, latent = int(config["in_dim"]), int(config.get("latent", 128))
        agent_dim, pair_dim, candidate_dim = (int(config.get(k, 0)) for k in ("agent_dim", "pair_dim", "candidate_dim"))
        if (agent_dim, pair_dim, candidate_dim) != (len(TOKEN), len(PAIR), len(CANDIDATE)):
            raise CheckpointError(f"{path}: config agent_dim/pair_dim/candidate_dim {agent_dim}/{pair_dim}/"
                                  f"{candidate_dim} are not {len(TOKEN)}/{len(PAIR)}/{len(CANDIDATE)}")
        agent_latent = int(config.get("agent_latent", 64))
        self._latent = latent
        self._encoder = linears(self.checkpoint, "encoder", path, width + int(config["out_dim"]), latent)
        self._agents = linears(self.checkpoint, "agents", path, agent_dim + pair_dim, agent_latent)
        decoder = linears(self.checkpoint, "decoder", path, latent + width + 2 * agent_latent + candidate_dim, 1)
        weight, bias = decoder[0]
        self._shared_in = latent + width
        self._first_shared, self._first_rest = weight[:, :self._shared_in], weight[:, self._shared_in:]
        self._first_bias = bias
        self._decoder_rest = decoder[1:]
        self.reset()

    def scores(self, view: WorldView, u: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Candidate velocities (C, 2) and their logits (C,) for ``view``."""
        robot = np.asarray(view.robot, dtype=np.float64).reshape(1, 6)
        goal = np.asarray(view.goal, dtype=np.float64).reshape(1, 2)
        velocities, candidates, tokens, pairs, mask = scene_features(
            robot, goal, np.asarray(view.room, dtype=np.float64).reshape(4), view.obstacles, view.pedestrians,
            self.trained_speed, self.stop_decel)
        present = mask[0]
        self.last_agents = int(present.sum())
        count = candidates.shape[1]
        if self.last_agents:
            weight, bias = self._agents[0]
            per_pair = pairs[0][:, present].reshape(-1, len(PAIR)) @ weight[:, len(TOKEN):].T
            first = (tokens[0][present] @ weight[:, :len(TOKEN)].T + bias)[None] + per_pair.reshape(
                count, self.last_agents, -1)
            h = first.reshape(count * self.last_agents, -1)
            if len(self._agents) > 1:
                h = self._mlp(self._agents[1:], np.maximum(h, 0.0))
            h = np.maximum(h, 0.0).reshape(count, self.last_agents, -1)
            pooled = np.concatenate([h.max(axis=1), h.mean(axis=1)], axis=1)
        else:
            pooled = np.zeros((count, 2 * self._agents[-1][0].shape[0]))
        shared = self._first_shared @ np.concatenate([r, (u - self._u_mean) / self._u_std]) + self._first_bias
        h = shared + np.concatenate([pooled, candidates[0]], axis=1) @ self._first_rest.T
        if self._decoder_rest:
            h = self._mlp(self._decoder_rest, np.maximum(h, 0.0))
        return velocities[0], h[:, 0]

    def step(self, view: WorldView) -> Twist:
        """One control tick: the world-frame velocity for ``view`` (finite, speed-limited)."""
        observed = self.observe(view, self.trained_speed)
        if observed is None or not np.all(np.isfinite(np.asarray(view.robot, dtype=np.float64))):
            self.last_sigma, self.last_input_z, self.last_support_gap = np.full(2, math.inf), math.inf, math.inf
            return Twist(0.0, 0.0, 0.0)
        u, context_u, context_y = observed
        velocities, logits = self.scores(view, u, self.represent(context_u, context_y))
        if not np.all(np.isfinite(logits)):
            self.last_sigma = np.full(2, math.inf)
            return Twist(0.0, 0.0, 0.0)
        weights = np.exp(logits - logits.max())
        weights /= weights.sum()
        mean = weights @ velocities
        self.last_sigma = np.sqrt(np.maximum(weights @ (velocities - mean) ** 2, 0.0))
        return limited_twist(refined_command(velocities[None], logits[None])[0], self.max_speed)
