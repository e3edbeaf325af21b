"""Festo Robotino 4 omni-drive kinematics: base-frame twist <-> wheel angular speeds, and limits.

Geometry (base frame, REP-103: x forward, y left, angles CCW from +x):

- three omni wheels 120 deg apart. Wheel *i* sits at angle ``beta_i`` on a circle of radius
  ``wheel_distance`` about the centre; it drives along the CCW tangent, direction
  ``beta_i + 90 deg``. We use beta = 60, 180, 300 deg: the layout of the openrobotino
  ``OmniDrive`` (its wheel drive directions are (-sqrt3/2, 1/2), (0, -1), (sqrt3/2, 1/2), i.e.
  150, 270 and 30 deg), with one wheel at the rear and the front (+x) between the two others.
  The alternative 30/150/270 layout only rotates the model by 30 deg; what matters to the
  simulator is that body x is the robot's front.
- ``wheel_radius`` 0.040 m (80 mm omniwheels) and ``wheel_distance`` 0.125 m (wheel contact to
  centre), the openrobotino ``OmniDrive`` defaults ``rw`` and ``rb``. The chassis disc is
  0.225 m in radius (shared.planning.ROBOT_RADIUS).

Wheel speed (rad/s, positive = rim moving along the CCW tangent) for a base twist (vx, vy, omega):
``w_i = (-sin(beta_i) vx + cos(beta_i) vy + wheel_distance omega) / wheel_radius``.
The matrix is invertible for any three distinct angles; its inverse is precomputed.

Limits (chosen for the simulator, not from a datasheet):

- ``max_wheel_speed`` 25 rad/s, a rim speed of 1.0 m/s. The fastest wheel carries
  ``max_i |cos(heading - drive_i)|`` of the body speed, between cos 30 deg and 1, so the body
  reaches at least 1.0 m/s in every direction (up to 1.155 m/s between wheel axes) and
  8 rad/s in pure rotation. Over the limit, all three wheels are scaled by one factor, which
  keeps the direction of motion (and the ratio of turning to translation).
- ``max_wheel_acceleration`` 50 rad/s^2, a rim acceleration of 2.0 m/s^2 (about 0.2 g for the
  20 kg robot): 0 -> 1 m/s in about 0.5 s. The change per tick is scaled the same way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from itertools import product

import numpy as np

from services.sim.elementwise import shrink3

WheelTriple = tuple[float, float, float]


def limit_speed(wheels, max_speed):
    """Wheel speeds scaled by one factor so that none exceeds ``max_speed`` (the direction is kept).

    ``wheels``: three floats, or three arrays of one entry per episode (the batch rollout).
    """
    w0, w1, w2 = wheels
    k = shrink3(w0, w1, w2, max_speed)
    return (w0 * k, w1 * k, w2 * k)


def limit_change(target, current, max_change):
    """``current`` moved towards ``target``, the change scaled by one factor to at most ``max_change`` per wheel.

    Floats or arrays, as :func:`limit_speed`.
    """
    (t0, t1, t2), (c0, c1, c2) = target, current
    d0, d1, d2 = t0 - c0, t1 - c1, t2 - c2
    k = shrink3(d0, d1, d2, max_change)
    return (c0 + d0 * k, c1 + d1 * k, c2 + d2 * k)


@dataclass(frozen=True)
class RobotinoKinematics:
    """Three-wheel omni drive; lengths in m, angles in rad, speeds in rad/s."""

    wheel_radius: float = 0.040
    wheel_distance: float = 0.125
    wheel_angles: WheelTriple = (math.pi / 3.0, math.pi, 5.0 * math.pi / 3.0)
    max_wheel_speed: float = 25.0
    max_wheel_acceleration: float = 50.0
    _forward: tuple[WheelTriple, WheelTriple, WheelTriple] = field(init=False, repr=False, compare=False)
    _inverse: tuple[WheelTriple, WheelTriple, WheelTriple] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not (self.wheel_radius > 0.0 and self.wheel_distance > 0.0):
            raise ValueError("wheel_radius and wheel_distance must be positive")
        if not (self.max_wheel_speed > 0.0 and self.max_wheel_acceleration > 0.0):
            raise ValueError("max_wheel_speed and max_wheel_acceleration must be positive")
        r, d = self.wheel_radius, self.wheel_distance
        forward = np.array([[-math.sin(b) / r, math.cos(b) / r, d / r] for b in self.wheel_angles])
        inverse = np.linalg.inv(forward)
        object.__setattr__(self, "_forward", tuple(tuple(float(v) for v in row) for row in forward))
        object.__setattr__(self, "_inverse", tuple(tuple(float(v) for v in row) for row in inverse))

    # Plain-float cores, used by the simulator's inner loop (numpy is slow on 3-vectors).

    def wheels_of(self, vx: float, vy: float, omega: float) -> WheelTriple:
        (a0, a1, a2), (b0, b1, b2), (c0, c1, c2) = self._forward
        return (a0 * vx + a1 * vy + a2 * omega,
                b0 * vx + b1 * vy + b2 * omega,
                c0 * vx + c1 * vy + c2 * omega)

    def twist_of(self, w0: float, w1: float, w2: float) -> WheelTriple:
        (a0, a1, a2), (b0, b1, b2), (c0, c1, c2) = self._inverse
        return (a0 * w0 + a1 * w1 + a2 * w2,
                b0 * w0 + b1 * w1 + b2 * w2,
                c0 * w0 + c1 * w1 + c2 * w2)

    def limit_of(self, target: WheelTriple, current: WheelTriple | None, dt: float | None) -> WheelTriple:
        limited = limit_speed(target, self.max_wheel_speed)
        if current is None or dt is None:
            return limited
        return limit_change(limited, current, self.max_wheel_acceleration * dt)

    # Public numpy API.

    def wheel_speeds(self, vx: float, vy: float, omega: float) -> np.ndarray:
        """Base-frame twist (m/s, m/s, rad/s) -> the three wheel angular speeds (rad/s)."""
        return np.array(self.wheels_of(float(vx), float(vy), float(omega)))

    def twist(self, wheel_speeds) -> tuple[float, float, float]:
        """Wheel angular speeds (rad/s) -> base-frame twist (vx, vy, omega); inverse of wheel_speeds."""
        w0, w1, w2 = (float(w) for w in wheel_speeds)
        return self.twist_of(w0, w1, w2)

    def limit(self, target, current=None, dt: float | None = None) -> np.ndarray:
        """Wheel speeds within the limits, keeping the direction of motion.

        The speed limit scales ``target`` so that no wheel exceeds ``max_wheel_speed``. With
        ``current`` and ``dt`` the change from ``current`` is also scaled so that no wheel
        changes by more than ``max_wheel_acceleration * dt``.
        """
        t = tuple(float(v) for v in target)
        c = None if current is None else tuple(float(v) for v in current)
        return np.array(self.limit_of(t, c, dt))

    def max_body_speed(self) -> float:
        """Largest translation speed (m/s) any wheel speeds within the limit can give."""
        w = self.max_wheel_speed
        return max(math.hypot(*self.twist_of(*signs)[:2])
                   for signs in product((-w, w), repeat=3))

    def min_top_speed(self) -> float:
        """Top speed (m/s) reachable in every direction: the worst heading's maximum."""
        headings = np.linspace(0.0, 2.0 * math.pi, 3601)
        worst = max(max(abs(x) for x in self.wheels_of(math.cos(h), math.sin(h), 0.0)) for h in headings)
        return self.max_wheel_speed / worst
