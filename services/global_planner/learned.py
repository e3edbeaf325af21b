"""The learned global planners: the global CNP with mode selection (``cnp``, ``cnp-plain``) and
the FFNN baseline (``ffnn``), loaded from checkpoints (``shared.model``) and run in torch.

A CNP conditioned on start and goal alone averages the two ways round an obstacle near the line;
conditioning also on a via-point beside each blocking obstacle picks a mode. Every side
combination is decoded in one batch and the collision-free candidate of lowest cost (length,
sigma, clearance) wins. If refinement leaves none collision-free, the closest misses are repaired
(:func:`~services.global_planner.geometry.repair`, an elastic band). The FFNN maps (t, gamma) to
(x, y); its sigma is its validation RMSE.

Task parameters gamma: start, goal and the ``k`` obstacles nearest the start-goal segment
(centre x, y and radius, nearest first, padded with zero rows), so one model serves one or many
obstacles. A checkpoint declares that layout (:func:`feature_spec`, checked on load).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from services.global_planner.geometry import (
    CLEARANCE_MARGIN,
    DEFAULT_ROOM,
    clearance,
    clearances,
    real_obstacles,
    repair,
    segment_distance,
)
from shared import polyline
from shared.errors import require_numbers
from shared.model import CNP, FFNN, Checkpoint, CheckpointError, load_checkpoint
from shared.planning import ROBOT_RADIUS

FEATURES = "t,start,goal,nearest-k-obstacles(x,y,r)"
WEIGHTS = Path(__file__).resolve().parent / "weights"


def feature_spec(k_obstacles: int) -> dict:
    """The input layout a checkpoint must declare (checked on load)."""
    return {"name": FEATURES, "k_obstacles": int(k_obstacles), "in_dim": 5 + 3 * int(k_obstacles)}


def task_parameters(start, goal, obstacles: np.ndarray, k: int) -> np.ndarray:
    """gamma (4 + 3k,): start, goal, then the k obstacles nearest the segment (x, y, r), padded."""
    start, goal = np.asarray(start, float), np.asarray(goal, float)
    real = real_obstacles(obstacles)
    rows = np.zeros((k, 3))
    if len(real):
        gap = segment_distance(start[None], goal[None], real[:, :2])[0] - real[:, 2]
        nearest = real[np.argsort(gap, kind="stable")[:k]]
        rows[:len(nearest)] = nearest[:, :3]
    return np.concatenate([start, goal, rows.ravel()])


def _check(checkpoint: Checkpoint, kind: str, source: str) -> int:
    """The checkpoint is a global model of this kind with a feature layout we know; returns k."""
    if checkpoint.role != "global":
        raise CheckpointError(f"{source}: is a {checkpoint.role!r} model, expected 'global'")
    if checkpoint.model.kind != kind:
        raise CheckpointError(f"{source}: model kind {checkpoint.model.kind!r}, expected {kind!r}")
    spec = checkpoint.meta.get("features")
    if not isinstance(spec, dict) or spec.get("name") != FEATURES or not isinstance(spec.get("k_obstacles"), int):
        raise CheckpointError(f"{source}: meta.features {spec!r} is not the global planner's layout {FEATURES!r}")
    if spec != feature_spec(spec["k_obstacles"]) or checkpoint.model.config.in_dim != spec["in_dim"]:
        raise CheckpointError(f"{source}: in_dim {checkpoint.model.config.in_dim} does not match "
                              f"meta.features {spec!r}")
    if checkpoint.model.config.out_dim != 2:
        raise CheckpointError(f"{source}: out_dim {checkpoint.model.config.out_dim}, expected 2 (x, y)")
    return spec["k_obstacles"]


def _as_checkpoint(source: str | Path | Checkpoint) -> tuple[Checkpoint, str]:
    if isinstance(source, Checkpoint):
        return source, "checkpoint"
    return load_checkpoint(source), str(source)


class FFNNPlanner:
    """The paper's baseline: one deterministic path per (start, goal, obstacles)."""

    name = "ffnn"

    def __init__(self, checkpoint: str | Path | Checkpoint, points: int = 101):
        self.checkpoint, source = _as_checkpoint(checkpoint)
        self.k = _check(self.checkpoint, "ffnn", source)
        self.model: FFNN = self.checkpoint.model
        self.norm = self.checkpoint.normaliser
        self.t = torch.linspace(0.0, 1.0, points, dtype=torch.float32)
        self.sigma = np.asarray(self.checkpoint.meta.get("metrics", {}).get("val_rmse_xy", [0.0, 0.0]), float)

    @torch.inference_mode()
    def plan(self, start, goal, obstacles, room=DEFAULT_ROOM) -> tuple[np.ndarray, np.ndarray]:
        gamma = torch.as_tensor(task_parameters(start, goal, obstacles, self.k), dtype=torch.float32)
        u = torch.cat([self.t[:, None], gamma.expand(len(self.t), -1)], dim=-1)
        points = self.norm.y_back(self.model(self.norm.u(u))).double().numpy()
        return points, np.broadcast_to(self.sigma, points.shape).copy()


@dataclass
class Candidate:
    """One conditioned decoding: its via-points, path, sigma, and the figures that rank it."""

    vias: list[tuple[float, float, float]]
    points: np.ndarray
    sigmas: np.ndarray
    clearance: float
    length: float
    cost: float
    margin: float = 0.0
    repaired: bool = False
    """Its points are a :func:`repair` of the decoding (sigma kept per index)."""

    @property
    def collision_free(self) -> bool:
        """Clear of every obstacle and wall by more than ``margin`` beyond the robot radius."""
        return self.clearance > self.margin


class CNPPlanner:
    """The global CNP; with ``mode_selection`` it conditions on via-points and picks a side.

    Blocking obstacles are those within ``block_margin`` (m, beyond both radii) of the straight
    line or of the plain (start + goal) path; at most ``max_blocking`` (nearest first), so at
    most 2**max_blocking * len(via_clearances) candidates are decoded, in one batch. Via-points
    sit beside the obstacle, ``via_clearance`` beyond both radii perpendicular to the start-goal
    line, at along-line shifts ``via_along`` (m) from its centre; a via-point's phase t is where
    the plain path reaches its along-line position (the expert's own timing). Cost = length + sigma_weight * mean |sigma| + clearance_weight *
    max(0, preferred_clearance - clearance), all in metres; collision-free candidates first.
    A via-point within ``via_free`` (m) of another obstacle's inflated disc is left out (it would
    pull the path into that obstacle). While no candidate is collision-free, each colliding one
    is refined (up to ``refine_rounds`` times): per obstacle it hits, one more observation where
    it hits deepest, pushed clear on the side it passes, ``refine_growth`` further each round
    and repeated ``refine_weight`` times (the CNP averages its context, so repetition weighs).
    A candidate closer than ``min_clearance`` (m, beyond the robot radius) to an obstacle or wall
    counts as colliding, so it is refined and ranked after every clear one. With ``repair``, when
    no candidate is collision-free after refinement, the ``repair_candidates`` of most clearance
    are deformed by :func:`repair` (the learned path, pushed just clear; sigma stays with its
    index) and those that became collision-free join the ranking; if none did, the candidate of
    most clearance is planned as without repair. ``repairs`` counts the plans that chose a
    repaired candidate.
    """

    def __init__(self, checkpoint: str | Path | Checkpoint, mode_selection: bool = True,
                 points: int = 101, via_clearances: tuple[float, ...] = (0.45, 0.7, 1.0, 1.3),
                 block_margin: float = 0.3, max_blocking: int = 3, sigma_weight: float = 5.0,
                 clearance_weight: float = 5.0, preferred_clearance: float = 0.3, refine_rounds: int = 4,
                 refine_growth: float = 0.3, refine_weight: int = 4, via_free: float = 0.15,
                 via_along: tuple[float, ...] = (-0.5, 0.0, 0.5), min_clearance: float = CLEARANCE_MARGIN,
                 repair: bool = True, repair_candidates: int = 4):
        self.checkpoint, source = _as_checkpoint(checkpoint)
        self.k = _check(self.checkpoint, "cnp", source)
        self.model: CNP = self.checkpoint.model
        self.norm = self.checkpoint.normaliser
        self.mode_selection = mode_selection
        self.name = "cnp" if mode_selection else "cnp-plain"
        self.t = torch.linspace(0.0, 1.0, points, dtype=torch.float32)
        self.via_clearances = tuple(via_clearances)
        self.block_margin, self.max_blocking = block_margin, max_blocking
        self.sigma_weight, self.clearance_weight = sigma_weight, clearance_weight
        self.preferred_clearance = preferred_clearance
        self.refine_rounds, self.refine_growth, self.refine_weight = refine_rounds, refine_growth, refine_weight
        self.via_along = tuple(via_along)
        self.via_free = via_free
        self.min_clearance = min_clearance
        require_numbers("CNPPlanner", {"repair_candidates": repair_candidates})
        self.repair, self.repair_candidates = repair, int(repair_candidates)
        self.repairs = 0

    @torch.inference_mode()
    def decode(self, gamma: np.ndarray, contexts: list[list[tuple[float, float, float]]]
               ) -> tuple[np.ndarray, np.ndarray]:
        """Paths for several contexts of (t, x, y) observations, one batch: (C, K, 2) twice."""
        count, width = len(contexts), max(len(c) for c in contexts)
        obs = torch.zeros(count, width, 3)
        mask = torch.zeros(count, width, dtype=torch.bool)
        for i, context in enumerate(contexts):
            obs[i, :len(context)] = torch.tensor(context, dtype=torch.float32)
            mask[i, :len(context)] = True
        g = torch.as_tensor(gamma, dtype=torch.float32)
        context_u = self.norm.u(torch.cat([obs[..., :1], g.expand(count, width, -1)], dim=-1))
        context_y = self.norm.y(obs[..., 1:])
        query = self.norm.u(torch.cat([self.t[:, None], g.expand(len(self.t), -1)], dim=-1))
        mean, sigma = self.model(context_u, context_y, query.expand(count, -1, -1), mask)
        return self.norm.y_back(mean).double().numpy(), self.norm.sigma_back(sigma).double().numpy()

    def _candidate(self, vias, points, sigmas, obstacles, room, gap: float | None = None) -> Candidate:
        """``gap``: the path's :func:`clearance` when already known (a batch's :func:`clearances`)."""
        gap = clearance(points, obstacles, room) if gap is None else float(gap)
        length = polyline.length(points)
        spread = float(np.linalg.norm(sigmas, axis=-1).mean())
        cost = (length + self.sigma_weight * spread
                + self.clearance_weight * max(0.0, self.preferred_clearance - gap))
        return Candidate(vias, points, sigmas, gap, length, cost, self.min_clearance)

    def candidates(self, start, goal, obstacles, room=DEFAULT_ROOM) -> list[Candidate]:
        """The decoded candidates, then (with ``repair``, when none is collision-free) the repaired
        ones that became collision-free."""
        decoded = self._decoded(start, goal, obstacles, room)
        if not (self.repair and self.mode_selection) or any(c.collision_free for c in decoded):
            return decoded
        return decoded + self._repaired(decoded, real_obstacles(obstacles), room)

    def _repaired(self, candidates: list[Candidate], real: np.ndarray, room) -> list[Candidate]:
        """The ``repair_candidates`` of most clearance, repaired; those now collision-free."""
        widest = sorted(candidates, key=lambda c: c.clearance, reverse=True)[:self.repair_candidates]
        repaired = []
        for candidate in widest:
            points = repair(candidate.points, real, room, self.min_clearance)
            fixed = replace(self._candidate(candidate.vias, points, candidate.sigmas, real, room), repaired=True)
            if fixed.collision_free:
                repaired.append(fixed)
        return repaired

    def _decoded(self, start, goal, obstacles, room) -> list[Candidate]:
        """The plain decoding first, then one per side combination and via clearance."""
        start, goal = np.asarray(start, float), np.asarray(goal, float)
        real = real_obstacles(obstacles)
        gamma = task_parameters(start, goal, real, self.k)
        ends = [(0.0, *start), (1.0, *goal)]
        mean, sigma = self.decode(gamma, [ends])
        plain = self._candidate([], mean[0], sigma[0], real, room)
        if not self.mode_selection or not len(real):
            return [plain]
        span = np.linalg.norm(goal - start)
        along_unit = (goal - start) / max(span, 1e-9)
        normal = np.array([-along_unit[1], along_unit[0]])
        line_gap = segment_distance(start[None], goal[None], real[:, :2])[0] - real[:, 2] - ROBOT_RADIUS
        path_gap = segment_distance(plain.points[:-1], plain.points[1:], real[:, :2]).min(0) - real[:, 2] - ROBOT_RADIUS
        gap = np.minimum(line_gap, path_gap)
        blocking = [i for i in np.argsort(gap, kind="stable") if gap[i] < self.block_margin][:self.max_blocking]
        if not blocking:
            return [plain]
        plain_along = (plain.points - start) @ along_unit
        plain_along = np.maximum.accumulate(plain_along)
        t = self.t.double().numpy()
        x_min, x_max, y_min, y_max = room
        contexts, vias_list = [], []
        for sides in itertools.product((-1.0, 1.0), repeat=len(blocking)):
            for via_clearance in self.via_clearances:
                vias = []
                for side, i in zip(sides, blocking):
                    centre, radius = real[i, :2], real[i, 2]
                    for shift in self.via_along:
                        via = centre + side * (radius + ROBOT_RADIUS + via_clearance) * normal + shift * along_unit
                        if self.via_free and (np.linalg.norm(real[:, :2] - via, axis=1) - real[:, 2]
                                              - ROBOT_RADIUS).min() < self.via_free:
                            continue
                        phase = float(np.interp((via - start) @ along_unit, plain_along, t))
                        vias.append((min(max(phase, 0.02), 0.98), float(via[0]), float(via[1])))
                if all(x_min + ROBOT_RADIUS <= x <= x_max - ROBOT_RADIUS
                       and y_min + ROBOT_RADIUS <= y <= y_max - ROBOT_RADIUS for _, x, y in vias):
                    contexts.append(ends + vias)
                    vias_list.append(vias)
        if not contexts:
            return [plain]
        return [plain] + self._refine(gamma, contexts, vias_list, real, room)

    def _refine(self, gamma, contexts, vias_list, real, room) -> list[Candidate]:
        """Decode the candidates; while none is collision-free, each colliding one gets, per round,
        one more via-point for each obstacle (and wall) it hits, where it hits deepest, pushed out
        on the side it already passes, ``refine_growth`` (m) further each round. A candidate that
        never becomes collision-free keeps its round of most clearance."""
        done: list[Candidate | None] = [None] * len(contexts)
        widest: list[Candidate | None] = [None] * len(contexts)
        t = self.t.double().numpy()
        for round_ in range(self.refine_rounds + 1):
            todo = [i for i, c in enumerate(done) if c is None]
            if not todo:
                break
            found = any(c is not None and c.collision_free for c in done)
            means, sigmas = self.decode(gamma, [contexts[i] for i in todo])
            gaps = clearances(means, real, room)
            margin = ROBOT_RADIUS + self.via_clearances[0] + self.refine_growth * round_
            refine = []
            for row, (i, mean, sigma, gap) in enumerate(zip(todo, means, sigmas, gaps)):
                candidate = self._candidate(vias_list[i], mean, sigma, real, room, gap)
                if widest[i] is None or candidate.clearance > widest[i].clearance:
                    widest[i] = candidate
                if candidate.collision_free or round_ == self.refine_rounds or found:
                    done[i] = candidate if candidate.collision_free else widest[i]
                    continue
                refine.append((i, row))
            if not refine:
                continue
            batch = self._push_outs_batch(means[[row for _, row in refine]], real, room, margin, self.min_clearance)
            for (i, _), pushes in zip(refine, batch):
                vias = [(float(t[k]), float(x), float(y)) for k, (x, y) in pushes]
                contexts[i] = contexts[i] + vias * self.refine_weight
                vias_list[i] = vias_list[i] + vias
        return done

    @staticmethod
    def _push_outs(mean, real, room, margin, within: float = 0.0) -> list[tuple[int, np.ndarray]]:
        """(index, point) per obstacle or wall the path hits (comes within ``within`` m of, beyond
        the robot radius): its deepest point pushed ``margin`` beyond the obstacle's radius
        (radially) or off the wall, kept inside the room. Refinement runs the batch form,
        :meth:`_push_outs_batch`; this one path at a time is its reference in tests."""
        x_min, x_max, y_min, y_max = room
        offset = mean[:, None, :] - real[None, :, :2]
        distance = np.linalg.norm(offset, axis=-1)
        gap = distance - real[None, :, 2] - ROBOT_RADIUS
        pushes = []
        for n in np.where(gap.min(0) <= within)[0]:
            k = int(np.argmin(gap[:, n]))
            pushes.append((k, real[n, :2] + offset[k, n] / max(distance[k, n], 1e-6) * (real[n, 2] + margin)))
        walls = np.minimum(np.minimum(mean[:, 0] - x_min, x_max - mean[:, 0]),
                           np.minimum(mean[:, 1] - y_min, y_max - mean[:, 1])) - ROBOT_RADIUS
        if walls.min() <= within:
            k = int(np.argmin(walls))
            pushes.append((k, mean[k]))
        low, high = [x_min + margin, y_min + margin], [x_max - margin, y_max - margin]
        return [(k, np.clip(point, low, high)) for k, point in pushes]

    @staticmethod
    def _push_outs_batch(means, real, room, margin, within: float = 0.0) -> list[list[tuple[int, np.ndarray]]]:
        """:meth:`_push_outs` of each path of a batch (C, K, 2), the distances in one set of array
        operations (the same per element, so the same pushes bit for bit)."""
        x_min, x_max, y_min, y_max = room
        offset = means[:, :, None, :] - real[None, None, :, :2]
        distance = np.linalg.norm(offset, axis=-1)
        gap = distance - real[None, None, :, 2] - ROBOT_RADIUS
        walls = np.minimum(np.minimum(means[..., 0] - x_min, x_max - means[..., 0]),
                           np.minimum(means[..., 1] - y_min, y_max - means[..., 1])) - ROBOT_RADIUS
        hit = gap.min(axis=1) <= within
        deepest = np.argmin(gap, axis=1)
        wall_hit, wall_deepest = walls.min(axis=1) <= within, np.argmin(walls, axis=1)
        low, high = [x_min + margin, y_min + margin], [x_max - margin, y_max - margin]
        batch = []
        for c in range(len(means)):
            pushes = []
            for n in np.where(hit[c])[0]:
                k = int(deepest[c, n])
                pushes.append((k, real[n, :2] + offset[c, k, n] / max(distance[c, k, n], 1e-6) * (real[n, 2] + margin)))
            if wall_hit[c]:
                k = int(wall_deepest[c])
                pushes.append((k, means[c, k]))
            batch.append([(k, np.clip(point, low, high)) for k, point in pushes])
        return batch

    def choose(self, candidates: list[Candidate]) -> Candidate:
        """Lowest cost among the collision-free (clear by ``min_clearance``); if none is, the one
        with the most clearance."""
        free = [c for c in candidates if c.collision_free]
        if free:
            return min(free, key=lambda c: c.cost)
        return max(candidates, key=lambda c: c.clearance)

    def plan(self, start, goal, obstacles, room=DEFAULT_ROOM) -> tuple[np.ndarray, np.ndarray]:
        best = self.choose(self.candidates(start, goal, obstacles, room))
        self.repairs += best.repaired
        return best.points, best.sigmas
