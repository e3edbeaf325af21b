"""The robot-side safe controller: what drives when no fresh planner command holds (the sim's
watchdog), like Nav2's collision monitor running on the robot rather than with the planner.

Standing still is not always safe: a moving obstacle or a person walking into the robot's spot
hits it anyway. Each tick the controller asks, for the robot at rest and for a few escape
velocities, when it would first touch a disc (obstacle or pedestrian, radius plus ``margin``)
or a wall if every disc kept its velocity (the sim's own view: positions and velocities, no
planner needed). If standing still stays clear for ``horizon`` s it stops (:data:`STOP`, the
sim brakes at once); otherwise it drives the slowest escape velocity that stays clear longest.
Re-decided every tick, so it stops again as soon as the way is clear. Pure: no I/O, no state.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from shared.errors import ConfigError
from shared.planning import ROBOT_RADIUS, Twist, WorldView, world_to_base

log = logging.getLogger("socnav.sim.safety")

STOP = None
"""What :meth:`SafeController.command` returns when standing still is safe (brake)."""


@dataclass(frozen=True)
class SafetyConfig:
    """horizon: s, how far ahead a contact counts; margin: m, clearance added to every disc and
    wall; speeds: m/s, escape speeds tried in ``headings`` directions (omega is always 0)."""

    horizon: float = 4.0
    margin: float = 0.1
    speeds: tuple[float, ...] = (0.25, 0.5, 0.8)
    headings: int = 16

    def __post_init__(self) -> None:
        for name in ("horizon", "margin"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ConfigError(f"SafetyConfig.{name}: must be a finite number >= 0, got {value}")
        if not self.speeds or not all(math.isfinite(s) and s > 0.0 for s in self.speeds):
            raise ConfigError(f"SafetyConfig.speeds: must be positive finite speeds, got {self.speeds}")
        if self.headings < 1:
            raise ConfigError(f"SafetyConfig.headings: must be >= 1, got {self.headings}")


def time_to_contact(robot_xy: np.ndarray, velocities: np.ndarray, discs: np.ndarray, room: np.ndarray,
                    radius: float, margin: float) -> np.ndarray:
    """(C,) the first time each velocity (C, 2) from ``robot_xy`` touches a disc (K, 5: x, y, r,
    vx, vy, each keeping its velocity) or a wall, inflated by ``margin``; 0 if already touching and
    not moving apart; inf if never."""
    velocities = np.asarray(velocities, dtype=np.float64).reshape(-1, 2)
    ttc = np.full(len(velocities), np.inf)
    if len(discs):
        p = discs[None, :, :2] - robot_xy[None, None, :]
        w = discs[None, :, 3:5] - velocities[:, None, :]
        reach = discs[None, :, 2] + radius + margin
        a = (w * w).sum(-1)
        b = (p * w).sum(-1)
        c = (p * p).sum(-1) - reach * reach
        disc = b * b - a * c
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
        hit = (c > 0.0) & (b < 0.0) & (a > 0.0) & (disc >= 0.0)
        times = np.where(hit, t, np.inf)
        times = np.where((c <= 0.0) & (b <= 0.0), 0.0, times)
        ttc = np.minimum(ttc, times.min(axis=1))
    x_min, x_max, y_min, y_max = (float(v) for v in room)
    edge = radius + margin
    for axis, low, high in ((0, x_min + edge, x_max - edge), (1, y_min + edge, y_max - edge)):
        pos, vel = float(robot_xy[axis]), velocities[:, axis]
        with np.errstate(divide="ignore", invalid="ignore"):
            to_low = np.where(vel < 0.0, np.maximum(pos - low, 0.0) / -vel, np.inf)
            to_high = np.where(vel > 0.0, np.maximum(high - pos, 0.0) / vel, np.inf)
        ttc = np.minimum(ttc, np.minimum(to_low, to_high))
    return ttc


class SafeController:
    """Stop where stopping is safe, else step out of the way of what moves (see the module)."""

    name = "safety"

    def __init__(self, config: SafetyConfig | None = None):
        self.config = config or SafetyConfig()
        c = self.config
        angles = np.arange(c.headings) * (2.0 * math.pi / c.headings)
        unit = np.stack([np.cos(angles), np.sin(angles)], axis=1)
        self.candidates = np.concatenate([np.zeros((1, 2))] + [s * unit for s in c.speeds])
        self.last_threat = math.inf

    def command(self, view: WorldView) -> Twist | None:
        """:data:`STOP` when standing still stays clear for the horizon, else a world-frame twist."""
        c = self.config
        robot = np.asarray(view.robot, dtype=np.float64)
        ttc = time_to_contact(robot[:2], self.candidates, view.discs(), view.room, ROBOT_RADIUS, c.margin)
        self.last_threat = float(ttc[0])
        if ttc[0] >= c.horizon:
            return STOP
        clear = np.minimum(ttc, c.horizon)
        speed = np.hypot(self.candidates[:, 0], self.candidates[:, 1])
        change = np.hypot(self.candidates[:, 0] - robot[3], self.candidates[:, 1] - robot[4])
        best = np.lexsort((change, speed, -clear))[0]
        if best == 0:
            return STOP
        vx, vy = self.candidates[best]
        return Twist(float(vx), float(vy), 0.0)


class Takeover:
    """The safe controller behind the sim's watchdog: drives each tick without a fresh command
    and keeps what a test or an operator wants to know about it: ``spans`` ([start, end] sim
    times under the controller; end None while it drives), ``ticks`` and ``evasions`` (ticks it
    moved rather than stopped)."""

    def __init__(self, controller: SafeController | None = None):
        self.controller = controller or SafeController()
        self.spans: list[list[float | None]] = []
        self.ticks = 0
        self.evasions = 0
        self._evading = False

    @property
    def active(self) -> bool:
        return bool(self.spans) and self.spans[-1][1] is None

    def drive(self, view: WorldView) -> tuple[float, float, float] | None:
        """The base-frame command for this tick, or None: brake (standing still is safe)."""
        if not self.active:
            self.spans.append([float(view.time), None])
            log.warning("safe controller takes over at %.2f s", view.time)
        self.ticks += 1
        twist = self.controller.command(view)
        if (twist is not STOP) != self._evading:
            self._evading = twist is not STOP
            if self._evading:
                log.warning("safe controller evades at %.2f s: standing still is hit in %.2f s", view.time,
                            self.controller.last_threat)
            else:
                log.info("safe controller stops at %.2f s: standing still is clear", view.time)
        if twist is STOP:
            return None
        self.evasions += 1
        vx, vy = world_to_base(twist.vx, twist.vy, float(view.robot[2]))
        return (vx, vy, 0.0)

    def release(self, time: float) -> None:
        """A fresh planner command holds again at sim time ``time``."""
        if self.active:
            self.spans[-1][1] = float(time)
            self._evading = False
            log.warning("planner back at %.2f s: the safe controller hands over", time)

    def report(self) -> dict:
        return {"spans": [list(span) for span in self.spans], "ticks": self.ticks, "evasions": self.evasions}
