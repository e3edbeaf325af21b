"""Global planner cores: start, goal, obstacles, room in; a path with per-point sigma out. No I/O.

Every planner has ``plan(start, goal, obstacles, room) -> (points (K, 2), sigmas (K, 2))`` in
world metres, with ``obstacles`` (N, 5) rows x, y, radius, vx, vy (rows of radius <= 0 are
padding; the global planner treats obstacles as static) and ``room`` (4,) x_min, x_max, y_min,
y_max. Planners:

- ``cnp``: the global CNP with mode selection. A CNP conditioned on start and goal alone averages
  the two ways round an obstacle near the line; conditioning also on a via-point beside each
  blocking obstacle picks a mode. Every side combination is decoded in one batch and the
  collision-free candidate of lowest cost (length, sigma, clearance) wins. If refinement leaves
  none collision-free, the closest misses are repaired (:func:`repair`, an elastic band).
- ``cnp-plain``: the same CNP conditioned on start (t = 0) and goal (t = 1) only.
- ``ffnn``: the 5-layer baseline, (t, gamma) -> (x, y); its sigma is its validation RMSE.
- ``straight``: the straight line, sigma 0.

:class:`Replanner` decides when to plan (a new goal, a period, stalled progress, leaving the
path's corridor, an unknown static obstacle on the path, a moving one about to cross it;
:class:`ReplanConfig`), plans round moving obstacles where they will be, and which plan to keep
(usable and clear of known static obstacles and walls by ``CLEARANCE_MARGIN``).

Task parameters gamma: start, goal and the ``k`` obstacles nearest the start-goal segment
(centre x, y and radius, nearest first, padded with zero rows), so one model serves one or many
obstacles. Models and their feature layout come from checkpoints (``shared.model``).
"""

from __future__ import annotations

import itertools
from collections import Counter
from dataclasses import dataclass, replace
from enum import StrEnum
from pathlib import Path

import numpy as np
import torch

from shared import scenarios
from shared.errors import ConfigError, require_numbers
from shared.messages import PlannedPath
from shared.model import CNP, FFNN, Checkpoint, CheckpointError, load_checkpoint
from shared.planning import PATH_END_TOLERANCE, ROBOT_RADIUS, WorldView

FEATURES = "t,start,goal,nearest-k-obstacles(x,y,r)"
WEIGHTS = Path(__file__).resolve().parent / "weights"
DEFAULT_ROOM = np.array(scenarios.DEFAULT_ROOM)
CLEARANCE_MARGIN = 0.05
"""m beyond the robot radius a plan keeps from every known static obstacle and wall."""
STATIC_SPEED = 0.05
"""m/s; an obstacle slower than this is static (the global planner's map)."""


def feature_spec(k_obstacles: int) -> dict:
    """The input layout a checkpoint must declare (checked on load)."""
    return {"name": FEATURES, "k_obstacles": int(k_obstacles), "in_dim": 5 + 3 * int(k_obstacles)}


def _real(obstacles: np.ndarray) -> np.ndarray:
    obstacles = np.asarray(obstacles, dtype=np.float64).reshape(-1, 5)
    return obstacles[obstacles[:, 2] > 0]


def segment_distance(a: np.ndarray, b: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Distance from each segment a[i]-b[i] (S, 2) to each centre (N, 2): (S, N)."""
    ab = (b - a)[:, None, :]
    ac = centres[None, :, :] - a[:, None, :]
    length2 = np.maximum((ab ** 2).sum(-1), 1e-12)
    s = np.clip((ac * ab).sum(-1) / length2, 0.0, 1.0)
    return np.linalg.norm(ac - s[..., None] * ab, axis=-1)


def task_parameters(start, goal, obstacles: np.ndarray, k: int) -> np.ndarray:
    """gamma (4 + 3k,): start, goal, then the k obstacles nearest the segment (x, y, r), padded."""
    start, goal = np.asarray(start, float), np.asarray(goal, float)
    real = _real(obstacles)
    rows = np.zeros((k, 3))
    if len(real):
        gap = segment_distance(start[None], goal[None], real[:, :2])[0] - real[:, 2]
        nearest = real[np.argsort(gap, kind="stable")[:k]]
        rows[:len(nearest)] = nearest[:, :3]
    return np.concatenate([start, goal, rows.ravel()])


def clearance(points: np.ndarray, obstacles: np.ndarray, room=DEFAULT_ROOM) -> float:
    """Smallest gap (m) between the robot disc swept along the polyline and any obstacle or wall.

    Exact per segment (the limit of dense interpolation); negative means a collision.
    """
    points = np.asarray(points, dtype=np.float64)
    x_min, x_max, y_min, y_max = np.asarray(room, dtype=np.float64)
    walls = min((points[:, 0] - x_min).min(), (x_max - points[:, 0]).min(),
                (points[:, 1] - y_min).min(), (y_max - points[:, 1]).min()) - ROBOT_RADIUS
    real = _real(obstacles)
    if not len(real):
        return float(walls)
    a, b = points[:-1], points[1:]
    if len(points) == 1:
        a = b = points
    gaps = segment_distance(a, b, real[:, :2]) - real[None, :, 2] - ROBOT_RADIUS
    return float(min(walls, gaps.min()))


def path_length(points: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())


def resample(points: np.ndarray) -> np.ndarray:
    """The polyline's points moved along it to even arc-length spacing (same count, same ends)."""
    points = np.asarray(points, dtype=np.float64)
    along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    if len(points) < 3 or along[-1] <= 1e-9:
        return points.copy()
    even = np.linspace(0.0, along[-1], len(points))
    return np.stack([np.interp(even, along, points[:, 0]), np.interp(even, along, points[:, 1])], axis=1)


def repair(points: np.ndarray, obstacles: np.ndarray, room=DEFAULT_ROOM, margin: float = CLEARANCE_MARGIN,
           extra: float = 0.02, iterations: int = 60, relax: int = 10, smoothing: float = 0.5) -> np.ndarray:
    """An elastic band: the path deformed until its swept clearance exceeds ``margin`` (m).

    Each iteration spaces the points evenly along the path (so pushed points leave no long
    segment), pushes every interior point closer than ROBOT_RADIUS + margin + extra to an
    obstacle disc radially out to that distance (``extra`` covers the chord between two points on
    the arc), keeps it that far inside the room, measures the exact :func:`clearance`, then takes
    a Laplacian step (``smoothing`` of the way to its neighbours' mean) that pulls the interior
    taut. The ends never move. Once clear, up to ``relax`` more iterations smooth the kinks the
    pushes leave, as long as the path stays clear. Returns the last clear iterate; a path already
    clear is returned unchanged; if no iterate is clear within ``iterations`` (a gap too narrow,
    an end too close), the one of most clearance, so the caller checks :func:`clearance`.
    """
    require_numbers("repair", {"margin": margin, "extra": extra, "iterations": iterations, "relax": relax,
                               "smoothing": smoothing}, strict=False)
    points = np.asarray(points, dtype=np.float64)
    real = _real(obstacles)
    best_gap = clearance(points, real, room)
    if best_gap > margin or len(points) < 3:
        return points
    x_min, x_max, y_min, y_max = np.asarray(room, dtype=np.float64)
    keep = ROBOT_RADIUS + margin + extra
    low, high = np.array([x_min + keep, y_min + keep]), np.array([x_max - keep, y_max - keep])
    reach = real[:, 2] + keep
    band, best, clear, relaxed = points.copy(), points, None, 0
    for _ in range(int(iterations)):
        band = resample(band)
        inner = band[1:-1]
        offset = inner[:, None, :] - real[None, :, :2]
        distance = np.linalg.norm(offset, axis=-1)
        tangent = band[2:] - band[:-2]
        normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1)
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-9)
        away = np.where(distance[..., None] > 1e-9, offset / np.maximum(distance, 1e-9)[..., None],
                        normal[:, None, :])
        inner = inner + (np.maximum(reach[None, :] - distance, 0.0)[..., None] * away).sum(axis=1)
        band[1:-1] = np.clip(inner, low, high)
        gap = clearance(band, real, room)
        if gap > margin:
            clear, relaxed = band.copy(), relaxed + 1
            if relaxed > relax:
                break
        elif clear is not None:
            break
        elif gap > best_gap:
            best, best_gap = band.copy(), gap
        band[1:-1] += smoothing * (0.5 * (band[:-2] + band[2:]) - band[1:-1])
    return best if clear is None else clear


class StraightPlanner:
    """The straight start-goal line (the no-learning reference); sigma 0."""

    name = "straight"

    def __init__(self, points: int = 101):
        self.t = np.linspace(0.0, 1.0, points)

    def plan(self, start, goal, obstacles, room=DEFAULT_ROOM) -> tuple[np.ndarray, np.ndarray]:
        start, goal = np.asarray(start, float), np.asarray(goal, float)
        points = start + self.t[:, None] * (goal - start)
        return points, np.zeros_like(points)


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

    def _candidate(self, vias, points, sigmas, obstacles, room) -> Candidate:
        gap, length = clearance(points, obstacles, room), path_length(points)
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
        return decoded + self._repaired(decoded, _real(obstacles), room)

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
        real = _real(obstacles)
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
            margin = ROBOT_RADIUS + self.via_clearances[0] + self.refine_growth * round_
            for i, mean, sigma in zip(todo, means, sigmas):
                candidate = self._candidate(vias_list[i], mean, sigma, real, room)
                if widest[i] is None or candidate.clearance > widest[i].clearance:
                    widest[i] = candidate
                if candidate.collision_free or round_ == self.refine_rounds or found:
                    done[i] = candidate if candidate.collision_free else widest[i]
                    continue
                pushes = self._push_outs(mean, real, room, margin, self.min_clearance)
                vias = [(float(t[k]), float(x), float(y)) for k, (x, y) in pushes]
                contexts[i] = contexts[i] + vias * self.refine_weight
                vias_list[i] = vias_list[i] + vias
        return done

    @staticmethod
    def _push_outs(mean, real, room, margin, within: float = 0.0) -> list[tuple[int, np.ndarray]]:
        """(index, point) per obstacle or wall the path hits (comes within ``within`` m of, beyond
        the robot radius): its deepest point pushed ``margin`` beyond the obstacle's radius
        (radially) or off the wall, kept inside the room."""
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


GOAL_MOVED = 0.05
END_TOLERANCE = PATH_END_TOLERANCE


def static_obstacles(obstacles: np.ndarray) -> np.ndarray:
    """The real obstacle rows (N, 5) moving slower than STATIC_SPEED."""
    real = _real(obstacles)
    return real[np.hypot(real[:, 3], real[:, 4]) < STATIC_SPEED]


def usable(points: np.ndarray, sigmas: np.ndarray, start: np.ndarray, goal: np.ndarray, room) -> bool:
    """Finite, inside the room, and from within END_TOLERANCE of start to within it of goal."""
    if not len(points) or points.shape != sigmas.shape:
        return False
    if not (np.all(np.isfinite(points)) and np.all(np.isfinite(sigmas))):
        return False
    x_min, x_max, y_min, y_max = room
    inside = (points[:, 0] >= x_min) & (points[:, 0] <= x_max) & (points[:, 1] >= y_min) & (points[:, 1] <= y_max)
    return bool(inside.all() and np.hypot(*(points[0] - start)) <= END_TOLERANCE
                and np.hypot(*(points[-1] - goal)) <= END_TOLERANCE)


def project(points: np.ndarray, position: np.ndarray) -> tuple[float, float, int, np.ndarray]:
    """Nearest point of the polyline to ``position``: (distance m, arc length m, segment index, point)."""
    if len(points) == 1:
        return float(np.hypot(*(position - points[0]))), 0.0, 0, points[0]
    a, b = points[:-1], points[1:]
    ab = b - a
    length2 = np.maximum((ab ** 2).sum(-1), 1e-12)
    s = np.clip(((position - a) * ab).sum(-1) / length2, 0.0, 1.0)
    nearest = a + s[:, None] * ab
    distance = np.hypot(*(nearest - position).T)
    i = int(np.argmin(distance))
    along = float(np.linalg.norm(ab[:i], axis=1).sum() + s[i] * np.sqrt(length2[i]))
    return float(distance[i]), along, i, nearest[i]


class ReplanReason(StrEnum):
    """Why the Replanner planned; equal to (and serialised as) its string value."""

    NEW_GOAL = "new_goal"
    PERIOD = "period"
    STALLED = "stalled"
    OFF_CORRIDOR = "off_corridor"
    BLOCKED = "blocked"
    CROSSING = "crossing"


@dataclass(frozen=True)
class ReplanConfig:
    """When a plan stops being useful (SI units, sim time).

    stall_time, stall_distance: replan when progress along the path (arc length of its nearest
    point) has not grown by more than stall_distance for stall_time while the robot is farther
    than goal_radius from the goal. corridor, corridor_sigma: replan when the robot is farther
    from the path than corridor + corridor_sigma * |sigma| of the nearest path point (a path the
    planner is unsure of gets a wider corridor). block_margin: replan when a static obstacle not
    among those planned with (centre and radius within known_tolerance) comes closer than the
    robot radius + block_margin to the path ahead of the robot. min_interval: no replan for these
    triggers sooner than this after the last plan (a new goal or the period are not held back).
    clearance_margin: a plan closer than the robot radius + this to a static obstacle or wall is
    rejected. moving_horizon, moving_speed, moving_sweep: a moving obstacle is planned round where
    it will be when the robot, at moving_speed, could reach it (at most moving_horizon ahead), as
    one disc covering its next moving_sweep seconds, so the path passes behind it
    (:meth:`Replanner.predicted`); moving_margin: replan when that disc comes within the robot
    radius + this of the path ahead. Zero disables a trigger.
    """

    stall_time: float = 3.0
    stall_distance: float = 0.2
    goal_radius: float = 0.3
    corridor: float = 0.6
    corridor_sigma: float = 2.0
    block_margin: float = 0.05
    known_tolerance: float = 0.1
    min_interval: float = 1.0
    clearance_margin: float = CLEARANCE_MARGIN
    moving_horizon: float = 3.0
    moving_speed: float = 0.8
    moving_sweep: float = 1.5
    moving_margin: float = 0.05

    def __post_init__(self):
        require_numbers("ReplanConfig", {name: getattr(self, name) for name in (
            "stall_time", "stall_distance", "goal_radius", "corridor", "corridor_sigma", "block_margin",
            "known_tolerance", "min_interval", "clearance_margin", "moving_horizon", "moving_speed", "moving_sweep",
            "moving_margin")}, strict=False)


class Replanner:
    """When to plan, and the current plan; no I/O. ``planner`` has ``plan(start, goal, obstacles, room)``.

    Every trigger is a pure function of the views given to :meth:`update` (never wall time), so
    the service and the in-process runner replan on the same ticks. ``reasons`` counts the plans
    by :class:`ReplanReason`; ``rejected`` counts plans refused (unusable or too close).
    """

    def __init__(self, planner, replan_period: float = 0.0, fallback=None, config: ReplanConfig | None = None):
        if not (np.isfinite(replan_period) and replan_period >= 0.0):
            raise ConfigError(f"replan_period: must be finite and >= 0, got {replan_period!r}")
        self.planner, self.replan_period = planner, replan_period
        self.fallback = fallback or StraightPlanner()
        self.config = config or ReplanConfig()
        self.reset()

    def reset(self) -> None:
        self.planned_goal: np.ndarray | None = None
        self.planned_at = -np.inf
        self.planned_obstacles = np.zeros((0, 5))
        self.points: np.ndarray | None = None
        self.sigmas: np.ndarray | None = None
        self.source = ""
        self.plans = self.rejected = 0
        self.reasons: Counter[ReplanReason] = Counter()
        self.last_reason: ReplanReason | None = None
        self._progress, self._progress_at = -np.inf, -np.inf

    def stalled(self, view: WorldView) -> bool:
        """Progress along the path has not grown by stall_distance for stall_time, away from the goal.

        Keeps the last time progress grew that much (so call it on every view, as update does)."""
        config = self.config
        if self.points is None or config.stall_time <= 0.0:
            return False
        robot = np.asarray(view.robot[:2], dtype=float)
        _, along, _, _ = project(self.points, robot)
        if along > self._progress + config.stall_distance or self._progress_at == -np.inf:
            self._progress, self._progress_at = along, view.time
            return False
        away = np.hypot(*(np.asarray(view.goal, dtype=float) - robot)) > config.goal_radius
        return bool(away and view.time - self._progress_at >= config.stall_time)

    def off_corridor(self, view: WorldView) -> bool:
        """The robot is farther from the path than corridor + corridor_sigma * |sigma| there."""
        if self.points is None or self.config.corridor <= 0.0:
            return False
        distance, _, i, _ = project(self.points, np.asarray(view.robot[:2], dtype=float))
        sigma = float(np.hypot(*self.sigmas[i:i + 2].T).max())
        return bool(distance > self.config.corridor + self.config.corridor_sigma * sigma)

    def blocked(self, view: WorldView) -> bool:
        """A static obstacle unknown at plan time comes within robot radius + block_margin of the path ahead."""
        if self.points is None or self.config.block_margin <= 0.0:
            return False
        found = static_obstacles(view.obstacles)
        known = self.planned_obstacles
        if len(known) and len(found):
            near = (np.linalg.norm(found[:, None, :2] - known[None, :, :2], axis=-1) <= self.config.known_tolerance) \
                & (np.abs(found[:, None, 2] - known[None, :, 2]) <= self.config.known_tolerance)
            found = found[~near.any(axis=1)]
        return bool(len(found) and self._gap_ahead(view, found) < self.config.block_margin)

    def _gap_ahead(self, view: WorldView, discs: np.ndarray) -> float:
        """The smallest gap (m, beyond the robot radius) between the path ahead of the robot and ``discs``."""
        _, _, i, nearest = project(self.points, np.asarray(view.robot[:2], dtype=float))
        ahead = np.vstack([nearest, self.points[i + 1:]])
        a, b = (ahead[:-1], ahead[1:]) if len(ahead) > 1 else (ahead, ahead)
        return float((segment_distance(a, b, discs[:, :2]) - discs[None, :, 2] - ROBOT_RADIUS).min())

    def predicted(self, view: WorldView) -> np.ndarray:
        """The obstacles (N, 5) to plan with: static ones as they are; each moving one as a disc
        over where it will be from when the robot could reach it (its gap over moving_speed plus
        the closing speed, at most moving_horizon) for moving_sweep seconds, its centre kept in
        the room (obstacles bounce off walls). Without it a path planned round where a crossing
        obstacle is now runs into where it is going."""
        real = _real(view.obstacles)
        horizon = self.config.moving_horizon
        if horizon <= 0.0 or not len(real):
            return real
        speed = np.hypot(real[:, 3], real[:, 4])
        moving = speed >= STATIC_SPEED
        if not moving.any():
            return real
        robot = np.asarray(view.robot[:2], dtype=float)
        offset = real[:, :2] - robot
        distance = np.hypot(offset[:, 0], offset[:, 1])
        gap = np.maximum(distance - real[:, 2] - ROBOT_RADIUS, 0.0)
        closing = np.maximum(-(offset * real[:, 3:5]).sum(1) / np.maximum(distance, 1e-9), 0.0)
        tau = np.minimum(gap / (self.config.moving_speed + closing), horizon)
        out = real.copy()
        x_min, x_max, y_min, y_max = view.room
        sweep = self.config.moving_sweep
        centre = real[:, :2] + real[:, 3:5] * (tau + 0.5 * sweep)[:, None]
        radius = real[:, 2] + 0.5 * sweep * speed
        low = np.stack([x_min + real[:, 2], y_min + real[:, 2]], 1)
        high = np.stack([x_max - real[:, 2], y_max - real[:, 2]], 1)
        out[moving, :2] = np.clip(centre, low, high)[moving]
        out[moving, 2] = radius[moving]
        return out

    def crossing(self, view: WorldView) -> bool:
        """A moving obstacle, where it will be (:meth:`predicted`), comes within robot radius +
        moving_margin of the path ahead."""
        if self.points is None or self.config.moving_horizon <= 0.0 or self.config.moving_margin <= 0.0:
            return False
        predicted = self.predicted(view)
        moving = predicted[np.hypot(predicted[:, 3], predicted[:, 4]) >= STATIC_SPEED]
        return bool(len(moving) and self._gap_ahead(view, moving) < self.config.moving_margin)

    def due(self, view: WorldView) -> ReplanReason | None:
        """Why to plan for ``view`` now, or None: a new goal, the period, then (after min_interval)
        a blocked path, a moving obstacle crossing it, leaving the corridor, stalled progress."""
        goal = np.asarray(view.goal, dtype=float)
        if self.planned_goal is None or np.hypot(*(goal - self.planned_goal)) > GOAL_MOVED:
            return ReplanReason.NEW_GOAL
        stalled = self.stalled(view)
        if self.replan_period > 0.0 and view.time - self.planned_at >= self.replan_period:
            return ReplanReason.PERIOD
        if view.time - self.planned_at < self.config.min_interval:
            return None
        if self.blocked(view):
            return ReplanReason.BLOCKED
        if self.crossing(view):
            return ReplanReason.CROSSING
        if self.off_corridor(view):
            return ReplanReason.OFF_CORRIDOR
        return ReplanReason.STALLED if stalled else None

    def clear(self, points: np.ndarray, obstacles: np.ndarray, room) -> float:
        """The plan's clearance (m) from the static obstacles and walls, beyond the robot radius."""
        return clearance(points, static_obstacles(obstacles), room)

    def update(self, view: WorldView) -> bool:
        """Plan for ``view`` (robot, goal, obstacles, room, time) if due; True if a plan was made.

        The planner's plan is used if usable and clear by clearance_margin, else the fallback's;
        if neither is clear, the usable one with the most clearance (a path is better than none).
        """
        reason = self.due(view)
        if reason is None:
            return False
        goal = np.asarray(view.goal, dtype=float)
        self.planned_goal, self.planned_at = goal.copy(), view.time
        self.planned_obstacles = static_obstacles(view.obstacles)
        self._progress, self._progress_at = -np.inf, -np.inf
        self.reasons[reason] += 1
        self.last_reason = reason
        start = np.asarray(view.robot[:2], dtype=float)
        obstacles = self.predicted(view)
        best = None
        for planner in (self.planner, self.fallback):
            points, sigmas = planner.plan(start, goal, obstacles, view.room)
            points, sigmas = np.asarray(points, dtype=float), np.abs(np.asarray(sigmas, dtype=float))
            if not usable(points, sigmas, start, goal, view.room):
                self.rejected += 1
                continue
            gap = self.clear(points, view.obstacles, view.room)
            if best is None or gap > best[3]:
                best = (points, sigmas, planner.name, gap)
            if gap >= self.config.clearance_margin:
                break
            self.rejected += 1
        if best is None:
            return False
        self.points, self.sigmas, self.source, _ = best
        self.plans += 1
        self.stalled(view)
        return True

    def message(self, stamp: float, seq: int) -> PlannedPath | None:
        """The current plan as a Path message (None before the first usable plan)."""
        if self.points is None:
            return None
        return PlannedPath(stamp=stamp, seq=seq, points=tuple(map(tuple, self.points.tolist())),
                    sigmas=tuple(map(tuple, self.sigmas.tolist())), planner=self.source)

    def with_path(self, view: WorldView) -> WorldView:
        """``view`` with the current plan as its path (after :meth:`update`): what a local planner sees."""
        return replace(view, path=self.points, path_sigma=self.sigmas)
