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
|v| <= max_speed. The period dt is the time since the previous view (``view.time`` deltas,
rounded to the nanosecond so a 20 Hz run integrates with exactly 0.05 s); the first step after a
reset, or a view whose time does not advance, uses ``dt_control``. Omega is 0: the holonomic robot
keeps its heading.

With ``noise_std`` > 0 the desired direction is rotated by a slowly varying random angle (an AR(1)
process with time constant ``noise_time``), drawn from a seeded numpy Generator; near-symmetric
scenes then split between passing left and right, which makes demonstrations two-modal.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from services.local_planner.expert.kernel import pedestrian_term
from shared import polyline
from shared.episode import DEFAULT_DT
from shared.planning import ROBOT_RADIUS, ControlPeriod, Twist, WorldView
from shared.sfm import DEFAULT_PARAMS, TIE, TINY, SFMParams

EXPERT_PARAMS = DEFAULT_PARAMS
"""The robot uses the pedestrians' parameters (1995 values, Zanlungo et al. 2011 collision
prediction over 2 s, so it reacts to where a walker is going)."""


@dataclass(frozen=True)
class ExpertConfig:
    """Controller settings of the SFM expert (SI units).

    max_speed: m/s, speed limit and cruise speed. max_accel: m/s^2, limit on |a|.
    dt_control: s, control period of the first step after a reset (later steps measure it from
        the views' time stamps).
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
    dt_control: float = DEFAULT_DT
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
        self._period = ControlPeriod(self.config.dt_control)
        self._noise = (float(self._rng.normal(0.0, self.config.noise_std))
                       if self.config.noise_std > 0.0 else 0.0)
        self._constants()

    def _constants(self) -> None:
        """Per-episode scalars of the robot's force terms (the same values PairTerms would hold)."""
        p = self.params
        self._tie = complex(-TIE, 0.0)
        self._obstacle_amp = p.obstacle_amplitude
        self._obstacle_nid = -1.0 / p.obstacle_range
        self._agent_amp = p.agent_strength
        self._agent_nid = -1.0 / p.agent_range
        self._agent_behind = p.agent_strength * p.fov_outside_weight
        lam = 1.0 if p.fov_lambda is None else p.fov_lambda
        self._agent_slope = p.agent_strength * 0.5 * (1.0 - lam)
        self._agent_front = p.agent_strength - self._agent_slope
        self._fov_cos = -math.cos(p.fov_half_angle)

    def step(self, view: WorldView) -> Twist:
        """One control tick: the world-frame velocity command for ``view``.

        Single-agent maths in plain Python floats and complex numbers (x + iy): for one robot
        numpy's per-call overhead would dominate. The sum over pedestrians, which grows with the
        crowd, is one compiled call (:mod:`services.local_planner.expert.kernel`).
        """
        cfg, p = self.config, self.params
        dt = self._period(float(view.time))
        x, y, _, vx, vy = np.asarray(view.robot, dtype=float).reshape(6)[:5].tolist()
        gx, gy = np.asarray(view.goal, dtype=float).reshape(2).tolist()
        goal_dist = math.hypot(gx - x, gy - y)
        tx, ty = self._target(x, y, gx, gy, view.path)
        hx, hy = tx - x, ty - y
        norm = math.hypot(hx, hy)
        ex, ey = (hx / norm, hy / norm) if norm > 1e-9 else (0.0, 0.0)
        if cfg.noise_std > 0.0:
            ex, ey = _rotate(ex, ey, self._advance_noise(dt))
        v_des = min(cfg.max_speed, math.sqrt(2.0 * cfg.stop_decel * goal_dist))
        z, v = complex(x, y), complex(vx, vy)
        room = np.asarray(view.room, dtype=float).reshape(4).tolist()
        force = complex(*_wall_force(x, y, room, p))
        obstacles = np.asarray(view.obstacles, dtype=float).reshape(-1, 5).tolist()
        if obstacles:
            force += self._obstacle_force(z, obstacles)
            sx, sy = self._side_step(x, y, ex, ey, obstacles, room)
            force += complex(sx, sy)
        else:
            self._sides.clear()
        pedestrians = np.ascontiguousarray(view.pedestrians, dtype=float).reshape(-1, 5)
        if len(pedestrians):
            factor, repulsion = self._pedestrians(z, v, complex(ex, -ey), pedestrians)
            v_des *= factor
            force += repulsion
        force += (v_des * complex(ex, ey) - v) / p.tau

        accel = abs(force)
        if accel > cfg.max_accel:
            force *= cfg.max_accel / accel
        cmd = v + force * dt
        speed = abs(cmd)
        if speed > cfg.max_speed:
            cmd *= cfg.max_speed / speed
        if not (math.isfinite(cmd.real) and math.isfinite(cmd.imag)):
            cmd = 0j
        return Twist(float(cmd.real), float(cmd.imag), 0.0)

    def _obstacle_force(self, z: complex, obstacles: list) -> complex:
        """1995 border repulsion from the obstacle discs (rows x, y, radius, vx, vy)."""
        zt, amp, nid, cap = z + self._tie, self._obstacle_amp, self._obstacle_nid, self.params.max_exponent
        total = 0j
        for ox, oy, r, _, _ in obstacles:
            dz = zt - complex(ox, oy)
            dist = abs(dz)
            total += dz * _over(math.exp(min((dist - r) * nid, cap)) * amp, dist)
        return total

    def _pedestrians(self, z: complex, v: complex, e_conj: complex,
                     pedestrians: np.ndarray) -> tuple[float, complex]:
        """The yield factor and repulsion of the pedestrians ((M, 5) rows x, y, radius, vx, vy),
        by the compiled :func:`services.local_planner.expert.kernel.pedestrian_term`."""
        cfg, p = self.config, self.params
        factor, fx, fy = pedestrian_term(
            z, v, e_conj, pedestrians, self._tie.real, self._agent_nid, p.max_exponent, p.prediction_horizon,
            self._agent_amp, self._agent_behind, self._agent_front, self._agent_slope, self._fov_cos,
            cfg.yield_time, cfg.yield_gap, p.fov_lambda is None, ROBOT_RADIUS, TINY)
        return factor, complex(fx, fy)

    def _pedestrians_reference(self, z: complex, v: complex, e_conj: complex,
                               pedestrians: list) -> tuple[float, complex]:
        """The yield factor and the agent repulsion of the pedestrians (rows x, y, radius, vx, vy).

        Yield factor in [0, 1]: the earliest predicted near-collision within ``yield_time``
        (closest approach under constant velocities closer than ``yield_gap``) scales the
        desired speed by t / yield_time. Repulsion as ``shared.sfm.repulsion`` (field of view,
        collision prediction); e_conj is the conjugate of the desired direction.
        """
        cfg, p = self.config, self.params
        yield_time, yield_gap = cfg.yield_time, cfg.yield_gap
        zt, nid, cap, horizon = z + self._tie, self._agent_nid, p.max_exponent, p.prediction_horizon
        amp, behind, front, slope, fov_cos = (self._agent_amp, self._agent_behind, self._agent_front,
                                              self._agent_slope, self._fov_cos)
        step_fov = p.fov_lambda is None
        robot_radius, tiny, exp = ROBOT_RADIUS, TINY, math.exp
        first, total = math.inf, 0j
        for qx, qy, r, qvx, qvy in pedestrians:
            q = complex(qx, qy)
            u = v - complex(qvx, qvy)
            uc = u.conjugate()
            den = (u * uc).real
            if den < tiny:
                den = tiny
            rel = z - q
            t = -(rel * uc).real / den
            t = 0.0 if t < 0.0 else (yield_time if t > yield_time else t)
            if t < first and abs(rel + u * t) - r - robot_radius < yield_gap:
                first = t
            dz = zt - q
            if horizon > 0.0:
                t = (dz * uc).real / den
                if t < 0.0:
                    dz = dz - u * (t if t > -horizon else -horizon)
            dist = abs(dz)
            exponent = (dist - (robot_radius + r)) * nid
            mag = exp(cap if cap < exponent else exponent)
            along = (dz * e_conj).real
            if step_fov:
                mag *= behind if along > fov_cos * dist else amp
            else:
                mag *= front - slope * (along / dist if dist else math.nan)
            total += dz * (mag / dist if dist else math.inf)
        return (1.0 if first == math.inf else first / yield_time), total

    def _target(self, x: float, y: float, gx: float, gy: float,
                path: np.ndarray | None) -> tuple[float, float]:
        """The goal, or the first path point after the nearest one that is ``lookahead`` away
        (:func:`shared.polyline.lookahead_vertex`; then the goal)."""
        vertex = polyline.lookahead_vertex(path, (x, y), self.config.lookahead)
        if vertex is None:
            return gx, gy
        tx, ty = vertex.tolist()
        return tx, ty

    def _advance_noise(self, dt: float) -> float:
        cfg = self.config
        rho = math.exp(-dt / cfg.noise_time)
        self._noise = rho * self._noise + math.sqrt(1.0 - rho * rho) * cfg.noise_std * float(
            self._rng.standard_normal())
        return self._noise

    def _side_step(self, x: float, y: float, ex: float, ey: float, obstacles: list,
                   room: list) -> tuple[float, float]:
        """Tangential force around each obstacle ahead, on a side kept while it stays ahead."""
        cfg = self.config
        total_x = total_y = 0.0
        for k, (ox, oy, r, _, _) in enumerate(obstacles):
            rx, ry = ox - x, oy - y
            dist = max(abs(complex(rx, ry)), 1e-9)
            tx, ty = rx / dist, ry / dist
            ahead = tx * ex + ty * ey
            if ahead <= 0.0:
                self._sides.pop(k, None)
                continue
            side = self._sides.get(k)
            if side is None:
                side = self._choose_side(k, ex, ey, ex * ry - ey * rx, obstacles, room)
                self._sides[k] = side
            gap = dist - r - ROBOT_RADIUS
            scale = side * (cfg.side_strength * math.exp(-max(gap, 0.0) / cfg.side_range) * ahead)
            total_x += scale * -ty
            total_y += scale * tx
        for k in [k for k in self._sides if k >= len(obstacles)]:
            del self._sides[k]
        return total_x, total_y

    def _choose_side(self, k: int, ex: float, ey: float, lateral: float, obstacles: list,
                     room: list) -> float:
        """+1 to pass obstacle k on the robot's left, -1 on its right.

        The preferred side is away from the obstacle's lateral offset (an obstacle left of the
        line of travel is passed on the right); an exact tie, or a preferred side too narrow to
        pass, goes to the side with more room.
        """
        need = 2.0 * ROBOT_RADIUS + self.config.clearance_margin
        room_left = _free_width(obstacles, k, -ey, ex, room)
        room_right = _free_width(obstacles, k, ey, -ex, room)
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


def _over(value: float, dist: float) -> float:
    """value / dist, inf for a zero distance (as numpy would give: the force becomes NaN)."""
    return value / dist if dist else math.inf


def _free_width(obstacles: list, k: int, dx: float, dy: float, room: list) -> float:
    """Free distance beside obstacle k's edge along (dx, dy) to the walls or another obstacle."""
    cx, cy, radius = obstacles[k][0], obstacles[k][1], obstacles[k][2]
    width = math.inf
    for d, c, low, high in ((dx, cx, room[0], room[1]), (dy, cy, room[2], room[3])):
        if d > 1e-9 and math.isfinite(high):
            width = min(width, (high - c) / d)
        elif d < -1e-9 and math.isfinite(low):
            width = min(width, (low - c) / d)
    width -= radius
    for j, (qx, qy, r, _, _) in enumerate(obstacles):
        if j == k:
            continue
        rx, ry = qx - cx, qy - cy
        along = rx * dx + ry * dy
        off = abs(dx * ry - dy * rx)
        if along > 0.0 and off < r + ROBOT_RADIUS:
            width = min(width, along - radius - r)
    return width


def _wall_force(x: float, y: float, room: list, p: SFMParams) -> tuple[float, float]:
    """1995 border repulsion from the four walls (scalar maths; walls at inf vanish)."""
    a, k = p.wall_amplitude, 1.0 / p.wall_range
    x_min, x_max, y_min, y_max = room

    def push(gap: float) -> float:
        return a * math.exp(min(-gap * k, p.max_exponent)) if math.isfinite(gap) else 0.0

    return push(x - x_min) - push(x_max - x), push(y - y_min) - push(y_max - y)


def _rotate(x: float, y: float, angle: float) -> tuple[float, float]:
    c, s = math.cos(angle), math.sin(angle)
    return c * x - s * y, s * x + c * y
