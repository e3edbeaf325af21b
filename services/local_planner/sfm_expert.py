"""The SFM expert: the Social Force Model applied to the robot, as a local planner (no I/O).

It is the demonstrator for learning, the fallback when the learned planner is unsure, and the
``sfm`` baseline. Per control tick it sums, for the robot disc (radius ROBOT_RADIUS):

- the driving term ``(v_des e - v) / tau`` towards the goal (or a look-ahead point on the global
  path), with ``v_des = min(max_speed, sqrt(2 stop_decel d))`` at distance d from the goal (a
  constant-deceleration arrival profile: the robot settles on the goal and, unlike a linear
  ramp, still pulls hard enough close to it to beat residual wall repulsion), scaled down when
  a pedestrian's predicted closest approach is a near-collision soon (yielding);
- the 1995 border repulsion from obstacles and walls, and agent repulsion (with field of view and
  collision prediction) from pedestrians, all from :mod:`shared.sfm`;
- a tangential side-step term for each obstacle ahead: a force along the obstacle's tangent,
  growing as the robot closes in. Pure radial repulsion from an obstacle straight ahead balances
  the driving term (a local minimum where the robot stops); the tangential term breaks the
  symmetry so the robot walks around. The side is the one the obstacle's lateral offset from the
  line of travel already favours (ties and a side blocked by a wall go to the side with more
  room) and is kept until the obstacle is no longer ahead, so the choice does not chatter;

and integrates it into a velocity command ``v + a dt`` with |a| <= max_accel and
|v| <= max_speed. Omega is 0: the holonomic robot keeps its heading.

With ``noise_std`` > 0 the desired direction is rotated by a slowly varying random angle (an AR(1)
process with time constant ``noise_time``), drawn from a seeded numpy Generator; near-symmetric
scenes then split between passing left and right, which makes demonstrations two-modal.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from shared.planning import ROBOT_RADIUS, Twist, WorldView
from shared.sfm import DEFAULT_PARAMS, PairTerms, SFMParams, as_complex, repulsion

EXPERT_PARAMS = DEFAULT_PARAMS
"""The robot uses the pedestrians' parameters (1995 values, Zanlungo et al. 2011 collision
prediction over 2 s, so it reacts to where a walker is going)."""


@dataclass(frozen=True)
class ExpertConfig:
    """Controller settings of the SFM expert (SI units).

    max_speed: m/s, speed limit and cruise speed. max_accel: m/s^2, limit on |a|.
    dt_control: s, control period the acceleration is integrated over.
    goal_tolerance: m, the robot counts as arrived inside this radius.
    stop_decel: m/s^2, deceleration of the arrival profile v_des = sqrt(2 stop_decel d).
    lookahead: m, distance of the followed point along a global path.
    side_strength: m/s^2, tangential side-step force at contact with an obstacle ahead.
    side_range: m, decay length of the side-step force (longer than the 0.2 m border range, so
        the robot starts to veer well before the radial repulsion brakes it).
    clearance_margin: m, free space wanted beside an obstacle on top of the robot's diameter
        before passing on that side.
    yield_time: s, the robot slows when a pedestrian's predicted closest approach comes within
        ``yield_gap`` of contact sooner than this (desired speed scaled by t / yield_time).
    yield_gap: m, predicted gap (disc to disc) that counts as a near-collision for yielding.
    noise_std: rad, standard deviation of the desired-direction noise (0: deterministic).
    noise_time: s, correlation time of that noise.
    """

    max_speed: float = 0.8
    max_accel: float = 1.5
    dt_control: float = 0.05
    goal_tolerance: float = 0.2
    stop_decel: float = 0.5
    lookahead: float = 1.0
    side_strength: float = 3.0
    side_range: float = 0.6
    clearance_margin: float = 0.6
    yield_time: float = 1.5
    yield_gap: float = 0.3
    noise_std: float = 0.0
    noise_time: float = 2.0


class SFMExpert:
    """Social-Force local planner (:class:`shared.planning.LocalPlanner`, name ``sfm``)."""

    name = "sfm"

    def __init__(self, params: SFMParams = EXPERT_PARAMS, config: ExpertConfig | None = None, *,
                 seed: int | None = None, **overrides: float):
        """``overrides`` set :class:`ExpertConfig` fields by name (e.g. ``max_speed=0.6``)."""
        self.params = params
        self.config = replace(config or ExpertConfig(), **overrides)
        self._seed = seed
        self.reset()

    @property
    def max_speed(self) -> float:
        return self.config.max_speed

    @property
    def max_accel(self) -> float:
        return self.config.max_accel

    def reset(self, seed: int | None = None) -> None:
        """Start a new episode: forget side choices; restart the noise (re-seeded if ``seed`` is given)."""
        if seed is not None:
            self._seed = seed
        self._rng = np.random.default_rng(self._seed)
        self._sides: dict[int, float] = {}
        self._terms: dict[tuple[str, bytes], PairTerms] = {}
        self._noise = (float(self._rng.normal(0.0, self.config.noise_std))
                       if self.config.noise_std > 0.0 else 0.0)

    def step(self, view: WorldView) -> Twist:
        """One control tick: the world-frame velocity command for ``view``."""
        cfg, p = self.config, self.params
        x, y, vx, vy = (float(view.robot[i]) for i in (0, 1, 3, 4))
        pos = np.array([x, y])
        goal = np.asarray(view.goal, dtype=float).reshape(2)
        goal_dist = math.hypot(goal[0] - x, goal[1] - y)
        target = self._target(pos, goal, view.path)
        hx, hy = target[0] - x, target[1] - y
        norm = math.hypot(hx, hy)
        e = np.array([hx / norm, hy / norm]) if norm > 1e-9 else np.zeros(2)
        if cfg.noise_std > 0.0:
            e = _rotate(e, self._advance_noise())
        v_des = min(cfg.max_speed, math.sqrt(2.0 * cfg.stop_decel * goal_dist))
        z, v = complex(x, y), complex(vx, vy)
        room = np.asarray(view.room, dtype=float)
        force = complex(*_wall_force(x, y, room, p))
        obstacles = np.asarray(view.obstacles, dtype=float).reshape(-1, 5)
        if len(obstacles):
            force += repulsion(np.array([z]), as_complex(obstacles[:, 0:2]),
                               self._pair_terms("obstacles", obstacles[:, 2]), p)[0]
            sx, sy = self._side_step(pos, e, obstacles, room)
            force += complex(sx, sy)
        else:
            self._sides.clear()
        pedestrians = np.asarray(view.pedestrians, dtype=float).reshape(-1, 5)
        if len(pedestrians):
            centres = as_complex(pedestrians[:, 0:2])
            u = v - as_complex(pedestrians[:, 3:5])
            v_des *= self._yield_factor(z - centres, u, pedestrians[:, 2])
            force += repulsion(np.array([z]), centres, self._pair_terms("pedestrians", pedestrians[:, 2]),
                               p, np.array([complex(e[0], e[1])]), u[None, :])[0]
        force += (v_des * complex(e[0], e[1]) - v) / p.tau

        accel = abs(force)
        if accel > cfg.max_accel:
            force *= cfg.max_accel / accel
        cmd = v + force * cfg.dt_control
        speed = abs(cmd)
        if speed > cfg.max_speed:
            cmd *= cfg.max_speed / speed
        if not (math.isfinite(cmd.real) and math.isfinite(cmd.imag)):
            cmd = 0j
        return Twist(float(cmd.real), float(cmd.imag), 0.0)

    def _pair_terms(self, kind: str, radii: np.ndarray) -> PairTerms:
        """Robot-vs-discs constants, cached by the discs' radii (fixed within an episode)."""
        radii = np.ascontiguousarray(radii, dtype=float)
        key = (kind, radii.tobytes())
        terms = self._terms.get(key)
        if terms is None:
            p = self.params
            if kind == "obstacles":
                terms = PairTerms.build([ROBOT_RADIUS], radii, p.obstacle_amplitude, p.obstacle_range,
                                        body=False, params=p)
            else:
                terms = PairTerms.build([ROBOT_RADIUS], radii, p.agent_strength, p.agent_range,
                                        anisotropic=True, params=p)
            if len(self._terms) > 64:
                self._terms.clear()
            self._terms[key] = terms
        return terms

    def _target(self, pos: np.ndarray, goal: np.ndarray, path: np.ndarray | None) -> np.ndarray:
        """The goal, or the first path point after the nearest one that is ``lookahead`` away (then the goal)."""
        if path is None or len(path) < 2:
            return goal
        path = np.asarray(path, dtype=float).reshape(-1, 2)
        dist = np.hypot(path[:, 0] - pos[0], path[:, 1] - pos[1])
        nearest = int(np.argmin(dist))
        ahead = np.nonzero(dist[nearest + 1:] >= self.config.lookahead)[0]
        return path[nearest + 1 + ahead[0]] if len(ahead) else goal

    def _yield_factor(self, rel: np.ndarray, u: np.ndarray, radii: np.ndarray) -> float:
        """Desired-speed scale in [0, 1]: slow down for a walker about to cut across.

        rel: robot minus pedestrian positions, u: robot minus pedestrian velocities (complex, (K,));
        closest approach under constant velocities within ``yield_time``.
        """
        cfg = self.config
        t = np.clip(-(rel * u.conj()).real / np.maximum((u * u.conj()).real, 1e-12), 0.0, cfg.yield_time)
        gap = np.abs(rel + u * t) - radii - ROBOT_RADIUS
        threat = gap < cfg.yield_gap
        if not threat.any():
            return 1.0
        return float(np.min(t[threat])) / cfg.yield_time

    def _advance_noise(self) -> float:
        cfg = self.config
        rho = math.exp(-cfg.dt_control / cfg.noise_time)
        self._noise = rho * self._noise + math.sqrt(1.0 - rho * rho) * cfg.noise_std * float(
            self._rng.standard_normal())
        return self._noise

    def _side_step(self, pos: np.ndarray, e: np.ndarray, obstacles: np.ndarray,
                   room: np.ndarray) -> np.ndarray:
        """Tangential force around each obstacle ahead, on a side kept while it stays ahead."""
        cfg = self.config
        rel = obstacles[:, 0:2] - pos
        dist = np.maximum(np.hypot(rel[:, 0], rel[:, 1]), 1e-9)
        towards = rel / dist[:, None]
        ahead = towards @ e
        gap = dist - obstacles[:, 2] - ROBOT_RADIUS
        lateral = e[0] * rel[:, 1] - e[1] * rel[:, 0]
        total = np.zeros(2)
        for k in range(len(obstacles)):
            if ahead[k] <= 0.0:
                self._sides.pop(k, None)
                continue
            side = self._sides.get(k)
            if side is None:
                side = self._choose_side(k, e, lateral[k], obstacles, room)
                self._sides[k] = side
            left = np.array([-towards[k, 1], towards[k, 0]])
            magnitude = cfg.side_strength * math.exp(-max(gap[k], 0.0) / cfg.side_range) * ahead[k]
            total += side * magnitude * left
        for k in [k for k in self._sides if k >= len(obstacles)]:
            del self._sides[k]
        return total

    def _choose_side(self, k: int, e: np.ndarray, lateral: float, obstacles: np.ndarray,
                     room: np.ndarray) -> float:
        """+1 to pass obstacle k on the robot's left, -1 on its right.

        The preferred side is away from the obstacle's lateral offset (an obstacle left of the
        line of travel is passed on the right); an exact tie, or a preferred side too narrow to
        pass, goes to the side with more room.
        """
        need = 2.0 * ROBOT_RADIUS + self.config.clearance_margin
        normal = np.array([-e[1], e[0]])
        room_left = _free_width(obstacles, k, normal, room)
        room_right = _free_width(obstacles, k, -normal, room)
        if lateral > 0.0:
            preferred = -1.0
        elif lateral < 0.0:
            preferred = 1.0
        else:
            preferred = 1.0 if room_left >= room_right else -1.0
        free = room_left if preferred > 0 else room_right
        other = room_right if preferred > 0 else room_left
        if free < need and other > free:
            return -preferred
        return preferred


def _free_width(obstacles: np.ndarray, k: int, direction: np.ndarray, room: np.ndarray) -> float:
    """Free distance beside obstacle k's edge along ``direction`` to the walls or another obstacle."""
    centre, radius = obstacles[k, 0:2], obstacles[k, 2]
    width = math.inf
    for axis, (low, high) in enumerate(((room[0], room[1]), (room[2], room[3]))):
        d = direction[axis]
        if d > 1e-9 and math.isfinite(high):
            width = min(width, (high - centre[axis]) / d)
        elif d < -1e-9 and math.isfinite(low):
            width = min(width, (low - centre[axis]) / d)
    width -= radius
    for j in range(len(obstacles)):
        if j == k:
            continue
        rel = obstacles[j, 0:2] - centre
        along = rel @ direction
        off = abs(direction[0] * rel[1] - direction[1] * rel[0])
        if along > 0.0 and off < obstacles[j, 2] + ROBOT_RADIUS:
            width = min(width, along - radius - obstacles[j, 2])
    return width


def _wall_force(x: float, y: float, room: np.ndarray, p: SFMParams) -> tuple[float, float]:
    """1995 border repulsion from the four walls (scalar maths; walls at inf vanish)."""
    a, k = p.wall_amplitude, 1.0 / p.wall_range
    x_min, x_max, y_min, y_max = (float(b) for b in room)

    def push(gap: float) -> float:
        return a * math.exp(min(-gap * k, p.max_exponent)) if math.isfinite(gap) else 0.0

    return push(x - x_min) - push(x_max - x), push(y - y_min) - push(y_max - y)


def _rotate(v: np.ndarray, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1]])
