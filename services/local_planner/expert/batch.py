"""The SFM expert for B robots at once, in numpy: the maths of :class:`SFMExpert.step` per episode.

:class:`services.local_planner.expert.scalar.SFMExpert` is the reference; this class evaluates the
same terms, in the same order, for B independent episodes with no Python loop over episodes:

- the driving term towards the goal with the square-root arrival profile;
- wall and obstacle border repulsion (``shared.sfm`` parameters);
- the tangential side-step per obstacle ahead, with the side kept per obstacle while it stays
  ahead and chosen by the same rule (lateral offset, then the free width to walls and other
  obstacles);
- the AR(1) heading noise, each episode's sequence drawn up front from its own
  ``np.random.default_rng(seed)`` in the order ``SFMExpert.reset`` and ``step`` draw it (one
  ``normal(0, noise_std)`` then one ``standard_normal()`` per step);
- the acceleration and speed limits, and a zero command for a non-finite one.

Each episode has its own obstacles, padded to K rows; ``mask`` (B, K) marks the real ones.
Not covered (the batch rollout needs neither): pedestrians and following a global path; the
robot drives at the goal. Results agree with the scalar expert to rounding (numpy's ``exp`` and
``hypot`` may differ from ``math``'s in the last bit).
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Sequence

import numpy as np

from services.local_planner.expert.scalar import EXPERT_PARAMS, ExpertConfig
from shared.planning import ROBOT_RADIUS
from shared.sfm import TIE, SFMParams


class BatchSFMExpert:
    """SFM expert commands for B episodes per call (world-frame vx, vy; omega is always 0)."""

    name = "sfm"

    def __init__(self, params: SFMParams = EXPERT_PARAMS, config: ExpertConfig | None = None,
                 **overrides: float):
        """``overrides`` set :class:`ExpertConfig` fields by name, as for :class:`SFMExpert`."""
        self.params = params
        self.config = replace(config or ExpertConfig(), **overrides)
        self.reset([], 0)

    def reset(self, seeds: Sequence[int], slots: int, horizon: int = 1024) -> None:
        """Start len(seeds) episodes with up to ``slots`` obstacles each; noise for ``horizon`` steps.

        Episode b's noise comes from ``np.random.default_rng(seeds[b])``, as ``SFMExpert(seed=...)``;
        more is drawn from the same generators if an episode runs past ``horizon`` steps.
        """
        cfg = self.config
        count = len(seeds)
        self._rows = np.arange(count)
        self._sides = np.zeros((slots, count))
        self._steps = np.zeros(count, dtype=np.int64)
        self._noise = np.zeros(count)
        self._rngs = [np.random.default_rng(seed) for seed in seeds] if cfg.noise_std > 0.0 else []
        self._draws = np.zeros((len(self._rngs), 0))
        if self._rngs:
            self._noise = np.array([float(rng.normal(0.0, cfg.noise_std)) for rng in self._rngs])
            self._draw(horizon)

    def keep(self, rows: np.ndarray) -> None:
        """Go on with only these episodes (indices into the current ones), e.g. when others ended."""
        self._rows = self._rows[rows]
        self._sides = self._sides[:, rows]
        self._steps = self._steps[rows]
        self._noise = self._noise[rows]

    @property
    def sides(self) -> np.ndarray:
        """(B, K) the side kept per obstacle: +1 passing it on the robot's left, -1 on its right, 0 none."""
        return self._sides.T.copy()

    def _draw(self, horizon: int) -> None:
        """Each episode's standard normals for steps up to ``horizon`` (its generator continues)."""
        more = horizon - self._draws.shape[1]
        fresh = np.array([rng.standard_normal(more) for rng in self._rngs]).reshape(-1, more)
        self._draws = np.concatenate([self._draws, fresh], axis=1)

    def step(self, robot: np.ndarray, goal: np.ndarray, obstacles: np.ndarray, mask: np.ndarray,
             room: np.ndarray) -> np.ndarray:
        """(B, 2) world-frame velocity commands.

        robot (B, >=5) x, y, theta, vx, vy; goal (B, 2); obstacles (B, K, 5) x, y, radius, vx, vy;
        mask (B, K) real obstacle rows; room (B, 4) x_min, x_max, y_min, y_max (finite).
        """
        robot, goal, room = (np.asarray(a, dtype=float) for a in (robot, goal, room))
        columns = np.ascontiguousarray(np.asarray(obstacles, dtype=float).transpose(2, 1, 0))
        vx, vy = self.step_columns(robot[:, 0], robot[:, 1], robot[:, 3], robot[:, 4], goal[:, 0], goal[:, 1],
                                   columns, np.ascontiguousarray(np.asarray(mask, dtype=bool).T),
                                   np.ascontiguousarray(room.T))
        return np.stack([vx, vy], axis=1)

    def step_columns(self, x: np.ndarray, y: np.ndarray, vx: np.ndarray, vy: np.ndarray, gx: np.ndarray,
                     gy: np.ndarray, obstacles: np.ndarray, mask: np.ndarray,
                     room: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`step` with episodes along the last axis: (B,) each, obstacles (>=3, K, B) x, y,
        radius, mask (K, B), room (4, B). Returns the commands' (vx, vy). Numpy's inner loops then
        run over B (long) rather than K or the coordinates (short), which is several times faster."""
        cfg, p = self.config, self.params
        hx, hy = gx - x, gy - y
        norm = np.hypot(hx, hy)
        far = norm > 1e-9
        safe = np.where(far, norm, 1.0)
        ex, ey = np.where(far, hx / safe, 0.0), np.where(far, hy / safe, 0.0)
        if cfg.noise_std > 0.0:
            angle = self._advance_noise()
            c, s = np.cos(angle), np.sin(angle)
            ex, ey = c * ex - s * ey, s * ex + c * ey
        v_des = np.minimum(cfg.max_speed, np.sqrt(2.0 * cfg.stop_decel * norm))
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            fx, fy = self._wall_force(x, y, room)
            ox, oy = self._obstacle_force(x, y, obstacles, mask)
            fx, fy = fx + ox, fy + oy
            sx, sy = self._side_step(x, y, ex, ey, obstacles, mask, room)
            fx, fy = fx + sx, fy + sy
            fx = fx + (v_des * ex - vx) / p.tau
            fy = fy + (v_des * ey - vy) / p.tau
            accel = np.hypot(fx, fy)
            scale = np.where(accel > cfg.max_accel, cfg.max_accel / accel, 1.0)
            cx, cy = vx + fx * scale * cfg.dt_control, vy + fy * scale * cfg.dt_control
            speed = np.hypot(cx, cy)
            scale = np.where(speed > cfg.max_speed, cfg.max_speed / speed, 1.0)
            cx, cy = cx * scale, cy * scale
        finite = np.isfinite(cx) & np.isfinite(cy)
        return np.where(finite, cx, 0.0), np.where(finite, cy, 0.0)

    def _advance_noise(self) -> np.ndarray:
        """The AR(1) heading noise of each episode's next step (rad)."""
        cfg = self.config
        if int(self._steps.max(initial=0)) >= self._draws.shape[1]:
            self._draw(2 * self._draws.shape[1] + 1)
        rho = math.exp(-cfg.dt_control / cfg.noise_time)
        gain = math.sqrt(1.0 - rho * rho) * cfg.noise_std
        draws = self._draws[self._rows, self._steps]
        self._noise = rho * self._noise + gain * draws
        self._steps = self._steps + 1
        return self._noise

    def _wall_force(self, x: np.ndarray, y: np.ndarray, room: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """1995 border repulsion from the four walls."""
        p = self.params
        a, k, cap = p.wall_amplitude, 1.0 / p.wall_range, p.max_exponent

        def push(gap: np.ndarray) -> np.ndarray:
            return a * np.exp(np.minimum(-gap * k, cap))

        return push(x - room[0]) - push(room[1] - x), push(y - room[2]) - push(room[3] - y)

    def _obstacle_force(self, x, y, obstacles, mask) -> tuple[np.ndarray, np.ndarray]:
        """1995 border repulsion from the obstacle discs, summed in row order."""
        p = self.params
        amp, nid, cap = p.obstacle_amplitude, -1.0 / p.obstacle_range, p.max_exponent
        dzx, dzy = (x + (-TIE)) - obstacles[0], (y + 0.0) - obstacles[1]
        dist = np.hypot(dzx, dzy)
        mag = np.exp(np.minimum((dist - obstacles[2]) * nid, cap)) * amp
        over = np.where(mask, np.where(dist != 0.0, mag / dist, np.inf), 0.0)
        return _row_sum(dzx * over, mask), _row_sum(dzy * over, mask)

    def _side_step(self, x, y, ex, ey, obstacles, mask, room) -> tuple[np.ndarray, np.ndarray]:
        """Tangential force round each obstacle ahead, on the side remembered while it stays ahead."""
        cfg = self.config
        rx, ry = obstacles[0] - x, obstacles[1] - y
        dist = np.maximum(np.hypot(rx, ry), 1e-9)
        tx, ty = rx / dist, ry / dist
        ahead = tx * ex + ty * ey
        is_ahead = mask & (ahead > 0.0)
        self._sides = np.where(is_ahead, self._sides, 0.0)
        fresh = is_ahead & (self._sides == 0.0)
        if fresh.any():
            b = np.nonzero(fresh.any(axis=0))[0]
            chosen = self._choose_side(ex[b], ey[b], ex[b] * ry[:, b] - ey[b] * rx[:, b], obstacles[:, :, b],
                                       mask[:, b], room[:, b])
            self._sides[:, b] = np.where(fresh[:, b], chosen, self._sides[:, b])
        gap = dist - obstacles[2] - ROBOT_RADIUS
        scale = self._sides * (cfg.side_strength * np.exp(-np.maximum(gap, 0.0) / cfg.side_range) * ahead)
        return _row_sum(scale * -ty, is_ahead), _row_sum(scale * tx, is_ahead)

    def _choose_side(self, ex, ey, lateral, obstacles, mask, room) -> np.ndarray:
        """(K, B): +1 to pass each obstacle on the robot's left, -1 on its right (``SFMExpert._choose_side``)."""
        need = 2.0 * ROBOT_RADIUS + self.config.clearance_margin
        room_left = _free_width(obstacles, mask, -ey, ex, room)
        room_right = _free_width(obstacles, mask, ey, -ex, room)
        preferred = np.where(lateral > 0.0, -1.0,
                             np.where(lateral < 0.0, 1.0, np.where(room_left >= room_right, 1.0, -1.0)))
        free = np.where(preferred > 0, room_left, room_right)
        other = np.where(preferred > 0, room_right, room_left)
        return np.where((free < need) & (other > free), -preferred, preferred)


def _row_sum(terms: np.ndarray, take: np.ndarray) -> np.ndarray:
    """Sum over obstacle rows of (K, B) ``terms`` where ``take``, in row order (as the scalar loop adds)."""
    total = np.zeros(terms.shape[1])
    for k in range(terms.shape[0]):
        total = np.where(take[k], total + terms[k], total)
    return total


def _free_width(obstacles: np.ndarray, mask: np.ndarray, dx: np.ndarray, dy: np.ndarray,
                room: np.ndarray) -> np.ndarray:
    """(K, B) free distance beside each obstacle's edge along (dx, dy) (B,) to the walls or another obstacle."""
    cx, cy, radius = obstacles[0], obstacles[1], obstacles[2]
    width = np.full(cx.shape, np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for d, c, low, high in ((dx, cx, room[0], room[1]), (dy, cy, room[2], room[3])):
            width = np.where((d > 1e-9) & np.isfinite(high), np.minimum(width, (high - c) / d), width)
            width = np.where((d < -1e-9) & np.isfinite(low), np.minimum(width, (low - c) / d), width)
    width = width - radius
    rx, ry = cx[None, :, :] - cx[:, None, :], cy[None, :, :] - cy[:, None, :]
    along = rx * dx + ry * dy
    off = np.abs(dx * ry - dy * rx)
    others = mask[None, :, :] & ~np.eye(len(cx), dtype=bool)[:, :, None]
    blocks = others & (along > 0.0) & (off < radius[None, :, :] + ROBOT_RADIUS)
    candidate = np.where(blocks, along - radius[:, None, :] - radius[None, :, :], np.inf)
    return np.minimum(width, candidate.min(axis=1, initial=np.inf))
