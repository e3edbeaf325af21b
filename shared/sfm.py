"""Social Force Model core (Helbing & Molnar 1995), vectorised over agents with numpy.

Every public function takes arrays for N agents at once (positions ``(N, 2)``, velocities
``(N, 2)``, radii ``(N,)``) and returns accelerations ``(N, 2)`` in m/s^2 (forces per unit mass),
world frame. Nothing loops over agents in Python and nothing returns NaN or inf: coincident agents
repel along a deterministic direction (+x for the one with the larger index), an agent on its
target has a zero desired direction, and exponents are clipped.

Model, for agent a:

- driving term ``(v0 e_a - v_a) / tau`` towards the current target (HM1995 eq. 2);
- agent repulsion ``w * A exp((r_ab - d_ab) / B) n_ab``: the circular specification of Helbing,
  Farkas & Vicsek 2000 (without their body-compression and friction terms) weighted by the 1995
  field of view ``w`` (HM1995 eq. 8): 1 inside +/-phi around the desired direction, ``c`` outside,
  so an agent behind feels less;
- obstacle and wall repulsion from the 1995 border potential ``U(g) = U0 exp(-g / R)``, i.e. a
  force ``(U0 / R) exp(-g / R)`` along the outward normal, where, as in HM1995 eq. 5, ``g`` is the
  distance from the agent's position (its centre) to the nearest border point: the obstacle
  disc's edge or the wall;
- speed capped at ``max_speed_factor * v0`` (HM1995 eq. 6 with v_max = 1.3 v0);
- by default agent pairs are evaluated at their predicted closest approach (Zanlungo et al. 2011);
  ``prediction_horizon=0`` gives the plain 1995 interaction.

Internally 2-D vectors are complex numbers (x + iy), which halves the number of numpy calls: at
10-20 agents the cost is numpy's per-call overhead, not arithmetic. :class:`PairTerms` holds the
per-pair constants so a crowd that steps many times builds them once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared.errors import require_numbers

TINY = 1e-12
TIE = 1e-9
"""m: coincident agents are treated as this far apart along x (sign by index) to pick a direction."""


@dataclass(frozen=True)
class SFMParams:
    """Every parameter of the model, SI units, with its source.

    tau: relaxation time, s (HM1995: 0.5 s).
    agent_strength: A, m/s^2, agent repulsion at contact (circular form of Helbing, Farkas &
        Vicsek 2000). 2 m/s^2 is of the order of HM1995's V0/sigma exp(-d/sigma) at the contact
        distance of two walkers (V0 = 2.1 m^2/s^2, sigma = 0.3 m give 1-7 m/s^2).
    agent_range: B, m, decay length of agent repulsion (HM1995: sigma = 0.3 m).
    fov_half_angle: phi, rad, half-angle of the field of view (HM1995: 100 deg).
    fov_outside_weight: c, weight of an agent outside the field of view (HM1995: 0.5).
    fov_lambda: if set, the smooth weight w = lambda + (1 - lambda)(1 + cos)/2 (Helbing &
        Johansson 2009; Moussaid et al. 2009 report lambda ~ 0.2-0.35) replaces the 1995 step.
    obstacle_strength: U0, m^2/s^2, border potential of circular obstacles (HM1995: 10).
    obstacle_range: R, m, its decay length (HM1995: 0.2 m).
    wall_strength, wall_range: the same for the room's four walls (HM1995: 10 m^2/s^2, 0.2 m).
    max_speed_factor: v_max / v0 (HM1995: 1.3).
    prediction_horizon: s; if > 0 agent repulsion is evaluated at the predicted time of closest
        approach (constant velocities), capped at this horizon (Zanlungo, Ikeda & Kanda 2011,
        "Social force model with explicit collision prediction"; 2 s). 0 is the 1995 model
        (current positions), under which two walkers meeting head-on at 1.2 m/s overlap (closest
        centre distance 0.28 m for radii 0.3 m); with 2 s they keep 0.9 m.
    goal_tolerance: m, a walker within this distance of its final goal has arrived and stops.
    waypoint_tolerance: m, a walker within this distance of a waypoint heads for the next one.
    max_exponent: clip of the repulsion exponents (numerical guard for deep overlaps).
    """

    tau: float = 0.5
    agent_strength: float = 2.0
    agent_range: float = 0.3
    fov_half_angle: float = math.radians(100.0)
    fov_outside_weight: float = 0.5
    fov_lambda: float | None = None
    obstacle_strength: float = 10.0
    obstacle_range: float = 0.2
    wall_strength: float = 10.0
    wall_range: float = 0.2
    max_speed_factor: float = 1.3
    prediction_horizon: float = 2.0
    goal_tolerance: float = 0.3
    waypoint_tolerance: float = 0.5
    max_exponent: float = 30.0

    def __post_init__(self) -> None:
        require_numbers("SFMParams", {name: getattr(self, name) for name in (
            "tau", "agent_range", "obstacle_range", "wall_range", "max_speed_factor")})
        if not 0.0 <= self.fov_outside_weight <= 1.0:
            raise ValueError(f"SFMParams.fov_outside_weight must be in [0, 1], got {self.fov_outside_weight}")
        if self.fov_lambda is not None and not 0.0 <= self.fov_lambda <= 1.0:
            raise ValueError(f"SFMParams.fov_lambda must be in [0, 1], got {self.fov_lambda}")

    @property
    def obstacle_amplitude(self) -> float:
        """U0 / R, m/s^2: obstacle force at contact."""
        return self.obstacle_strength / self.obstacle_range

    @property
    def wall_amplitude(self) -> float:
        """U0 / R, m/s^2: wall force at contact."""
        return self.wall_strength / self.wall_range


DEFAULT_PARAMS = SFMParams()


def as_complex(xy: np.ndarray) -> np.ndarray:
    """(N, 2) float -> (N,) complex x + iy (a view when the input is C-contiguous float64)."""
    xy = np.ascontiguousarray(xy, dtype=np.float64).reshape(-1, 2)
    return xy.view(np.complex128)[:, 0]


def as_xy(z: np.ndarray) -> np.ndarray:
    """(N,) complex -> (N, 2) float (a view)."""
    return np.ascontiguousarray(z, dtype=np.complex128).view(np.float64).reshape(-1, 2)


def unit_towards(pos: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit vectors (N, 2) from ``pos`` to ``target`` (zero where they coincide) and distances (N,)."""
    delta = np.asarray(target, dtype=float) - pos
    dist = np.hypot(delta[:, 0], delta[:, 1])
    return delta / np.maximum(dist, TINY)[:, None], dist


def desired_force(pos: np.ndarray, vel: np.ndarray, target: np.ndarray, speed: np.ndarray | float,
                  params: SFMParams = DEFAULT_PARAMS) -> np.ndarray:
    """Driving term ``(v0 e - v) / tau`` towards ``target`` (HM1995 eq. 2); ``e = 0`` on the target."""
    e, _ = unit_towards(pos, target)
    return (np.asarray(speed, dtype=float).reshape(-1, 1) * e - vel) / params.tau


def fov_weight(direction: np.ndarray, to_other: np.ndarray, params: SFMParams = DEFAULT_PARAMS) -> np.ndarray:
    """Field-of-view weight: ``direction`` (..., 2) of motion, ``to_other`` unit (..., 2).

    1995 step: 1 when the other is within ``fov_half_angle`` of the direction of motion, else
    ``fov_outside_weight``; a zero direction (standing agent) sees all around (weight 1). Lambda
    form: ``lambda + (1 - lambda)(1 + cos)/2`` (a standing agent weighs all at (1 + lambda)/2).
    """
    cos = direction[..., 0] * to_other[..., 0] + direction[..., 1] * to_other[..., 1]
    if params.fov_lambda is not None:
        lam = params.fov_lambda
        return lam + (1.0 - lam) * 0.5 * (1.0 + cos)
    return np.where(cos >= math.cos(params.fov_half_angle), 1.0, params.fov_outside_weight)


@dataclass(frozen=True)
class PairTerms:
    """Per-pair constants of a repulsion sum between N agents (rows) and K discs (columns).

    rsum: r_a + r_k (just r_k for columns where the agent's body does not count). neg_inv_decay: -1 / decay_k. amplitude: force at contact (0 for self
    pairs). amplitude_behind: amplitude times ``fov_outside_weight`` on anisotropic columns (1995
    step form). fov_slope: amplitude (1 - lambda) / 2 on anisotropic columns (lambda form). tie:
    complex offset that separates coincident centres along x by :data:`TIE`, sign by index.
    peak: the largest exponent ``(d - rsum) / -decay`` can reach (d >= 0); when it is at most
    ``params.max_exponent`` the exponent clip is a no-op and :func:`repulsion` skips it.
    """

    rsum: np.ndarray
    neg_inv_decay: np.ndarray
    amplitude: np.ndarray
    amplitude_behind: np.ndarray
    fov_slope: np.ndarray
    tie: np.ndarray
    anisotropic: bool
    peak: float = math.inf

    @classmethod
    def build(cls, radius: np.ndarray, other_radius: np.ndarray, amplitude, decay, *,
              anisotropic=False, body=True, skip_self: bool = False,
              params: SFMParams = DEFAULT_PARAMS) -> "PairTerms":
        """Constants for rows of ``radius`` against columns of ``other_radius``.

        amplitude, decay, anisotropic, body: scalars or (K,) per column; ``body`` False measures
        the gap from the agent's centre (1995 borders) instead of its disc (agent pairs). With
        ``skip_self`` the first N columns are the agents themselves and contribute nothing.
        """
        radius = np.asarray(radius, dtype=float).reshape(-1)
        other_radius = np.asarray(other_radius, dtype=float).reshape(-1)
        n, k = radius.size, other_radius.size
        amp = np.broadcast_to(np.asarray(amplitude, dtype=float), (k,)) * np.ones((n, k))
        if skip_self:
            np.fill_diagonal(amp, 0.0)
        aniso = np.broadcast_to(np.asarray(anisotropic, dtype=bool), (k,))
        lam = 1.0 if params.fov_lambda is None else params.fov_lambda
        decay = np.broadcast_to(np.asarray(decay, dtype=float), (k,))
        rows, cols = np.arange(n)[:, None], np.arange(k)[None, :]
        body = np.broadcast_to(np.asarray(body, dtype=bool), (k,))
        rsum = radius[:, None] * body + other_radius[None, :]
        neg_inv_decay = np.broadcast_to(-1.0 / decay, (n, k)).copy()
        bounded = (neg_inv_decay < 0.0) & (rsum >= 0.0)
        peak = float(np.max(np.where(bounded, -rsum * neg_inv_decay, np.inf), initial=-np.inf))
        return cls(rsum=rsum, neg_inv_decay=neg_inv_decay,
                   amplitude=amp,
                   amplitude_behind=np.where(aniso, amp * params.fov_outside_weight, amp),
                   fov_slope=np.where(aniso, amp * 0.5 * (1.0 - lam), 0.0),
                   tie=np.where(rows > cols, TIE, -TIE).astype(np.complex128),
                   anisotropic=bool(aniso.any()), peak=peak)


def repulsion(z: np.ndarray, zc: np.ndarray, terms: PairTerms, params: SFMParams = DEFAULT_PARAMS,
              direction: np.ndarray | None = None, relative_velocity: np.ndarray | None = None) -> np.ndarray:
    """Complex (N,) sum over discs of ``w * amplitude * exp(-gap / decay)`` along the normal away from each.

    z: (N,) agent centres, zc: (K,) disc centres (complex). direction: (N,) complex desired
    directions for the field-of-view weight w (None: w = 1). relative_velocity: (N, K) complex
    v_a - v_k for collision prediction (used when ``params.prediction_horizon`` > 0).
    """
    dz = z[:, None] + terms.tie
    dz -= zc
    if relative_velocity is not None and params.prediction_horizon > 0.0:
        u = relative_velocity
        speed_sq = np.abs(u)
        speed_sq *= speed_sq
        t = (dz * u.conj()).real / np.maximum(speed_sq, TINY, out=speed_sq)
        np.maximum(t, -params.prediction_horizon, out=t)
        np.minimum(t, 0.0, out=t)
        dz -= u * t
    dist = np.abs(dz)
    mag = dist - terms.rsum
    mag *= terms.neg_inv_decay
    if terms.peak > params.max_exponent:
        np.minimum(mag, params.max_exponent, out=mag)
    np.exp(mag, out=mag)
    if direction is None or not terms.anisotropic:
        mag *= terms.amplitude
    else:
        along = (dz * direction.conj()[:, None]).real
        if params.fov_lambda is None:
            mag *= np.where(along > -math.cos(params.fov_half_angle) * dist,
                            terms.amplitude_behind, terms.amplitude)
        else:
            mag *= (terms.amplitude - terms.fov_slope) - terms.fov_slope * (along / dist)
    mag /= dist
    dz *= mag
    return np.add.reduce(dz, axis=1)


def circle_repulsion(pos: np.ndarray, radius: np.ndarray | float, centres: np.ndarray, radii: np.ndarray,
                     amplitude, decay, *, direction: np.ndarray | None = None,
                     params: SFMParams = DEFAULT_PARAMS, skip_self: bool = False,
                     vel: np.ndarray | None = None, other_vel: np.ndarray | None = None) -> np.ndarray:
    """(N, 2) sum over discs k of ``w * amplitude_k * exp(-gap / decay_k)`` along the normal away from k.

    ``gap`` is the distance between the discs' edges (negative when they overlap); pass
    ``radius`` 0 to measure it from the agents' centres. With
    ``direction`` (N, 2) the field-of-view weight applies; with ``skip_self`` the first N discs
    are the agents themselves and are ignored; with ``vel`` and ``other_vel`` and a positive
    ``params.prediction_horizon`` the geometry is taken at the predicted closest approach.
    """
    n, k = len(pos), len(centres)
    if n == 0 or k == 0:
        return np.zeros((n, 2))
    radius = np.broadcast_to(np.asarray(radius, dtype=float), (n,))
    terms = PairTerms.build(radius, radii, amplitude, decay, anisotropic=direction is not None,
                            skip_self=skip_self, params=params)
    u = None
    if vel is not None and other_vel is not None and params.prediction_horizon > 0.0:
        u = as_complex(vel)[:, None] - as_complex(other_vel)[None, :]
    force = repulsion(as_complex(pos), as_complex(centres), terms, params,
                      None if direction is None else as_complex(direction), u)
    return as_xy(force).copy()


def agent_repulsion(pos: np.ndarray, radius: np.ndarray, direction: np.ndarray,
                    other_pos: np.ndarray, other_radius: np.ndarray,
                    params: SFMParams = DEFAULT_PARAMS, *, skip_self: bool = False,
                    vel: np.ndarray | None = None, other_vel: np.ndarray | None = None) -> np.ndarray:
    """Repulsion (N, 2) from other agents, ``w * A exp((r_ab - d_ab) / B)``, w the field of view.

    ``direction`` (N, 2) is each agent's desired direction of motion (unit, or zero when standing).
    With ``skip_self`` the first N others are the agents themselves (a crowd with itself).
    """
    return circle_repulsion(pos, radius, other_pos, other_radius, params.agent_strength,
                            params.agent_range, direction=direction, params=params,
                            skip_self=skip_self, vel=vel, other_vel=other_vel)


def obstacle_repulsion(pos: np.ndarray, obstacles: np.ndarray,
                       params: SFMParams = DEFAULT_PARAMS) -> np.ndarray:
    """Repulsion (N, 2) from circular obstacles (rows x, y, radius, ...), isotropic.

    ``(U0/R) exp(-g/R)`` with g the distance from each agent's centre to the obstacle's edge.
    """
    obstacles = np.atleast_2d(np.asarray(obstacles, dtype=float))
    return circle_repulsion(pos, 0.0, obstacles[:, 0:2], obstacles[:, 2],
                            params.obstacle_amplitude, params.obstacle_range, params=params)


@dataclass(frozen=True)
class WallTerms:
    """The four walls' repulsion as two matrix products (few numpy calls for repeated use).

    Wall j's exponent ``-g_j / R`` (g_j: distance from the agent's centre to wall j) is linear
    in the position: ``pos @ gain + offset`` with gain (2, 4), offset (4,); the forces are ``exp(.) @ push`` with push (4, 2)
    holding +/- U0/R along each wall's inward normal. Walls at infinity give offset -inf (no force).
    """

    gain: np.ndarray
    offset: np.ndarray
    push: np.ndarray

    @classmethod
    def build(cls, room: np.ndarray, params: SFMParams = DEFAULT_PARAMS) -> "WallTerms":
        x_min, x_max, y_min, y_max = (float(v) for v in np.asarray(room, dtype=float).reshape(4))
        k = 1.0 / params.wall_range
        gain = np.array([[-k, k, 0.0, 0.0], [0.0, 0.0, -k, k]])
        offset = np.array([x_min, -x_max, y_min, -y_max]) * k
        a = params.wall_amplitude
        push = np.array([[a, 0.0], [-a, 0.0], [0.0, a], [0.0, -a]])
        return cls(gain=gain, offset=offset, push=push)

    def force(self, pos: np.ndarray, params: SFMParams = DEFAULT_PARAMS) -> np.ndarray:
        """(N, 2) wall force on agents at ``pos``."""
        exponent = np.dot(pos, self.gain)
        exponent += self.offset
        np.minimum(exponent, params.max_exponent, out=exponent)
        return np.dot(np.exp(exponent, out=exponent), self.push)


def wall_repulsion(pos: np.ndarray, room: np.ndarray, params: SFMParams = DEFAULT_PARAMS) -> np.ndarray:
    """Repulsion (N, 2) from the walls of ``room`` = (x_min, x_max, y_min, y_max); infinite ones are absent.

    Each wall pushes along its inward normal with ``(U0/R) exp(-g/R)``, g = distance from the
    agent's centre to the wall (HM1995; negative when it is through the wall).
    """
    return WallTerms.build(room, params).force(np.asarray(pos, dtype=float), params)


def total_force(pos: np.ndarray, vel: np.ndarray, radius: np.ndarray, target: np.ndarray,
                speed: np.ndarray | float, params: SFMParams = DEFAULT_PARAMS, *,
                others: np.ndarray | None = None, others_include_self: bool = False,
                obstacles: np.ndarray | None = None, room: np.ndarray | None = None) -> np.ndarray:
    """Total SFM acceleration (N, 2): driving term plus agent, obstacle and wall repulsion.

    others: (K, 5) agent states x, y, radius, vx, vy; with ``others_include_self`` their first N
    rows are the agents themselves. obstacles: (L, >=3) x, y, radius. room: (4,) or None.
    """
    e, _ = unit_towards(pos, target)
    force = (np.asarray(speed, dtype=float).reshape(-1, 1) * e - vel) / params.tau
    if others is not None and len(others):
        force += agent_repulsion(pos, radius, e, others[:, 0:2], others[:, 2], params,
                                 skip_self=others_include_self, vel=vel, other_vel=others[:, 3:5])
    if obstacles is not None and len(obstacles):
        force += obstacle_repulsion(pos, obstacles, params)
    if room is not None:
        force += wall_repulsion(pos, room, params)
    return force


def cap_speed(vel: np.ndarray, max_speed: np.ndarray | float) -> np.ndarray:
    """Velocities (N, 2) scaled down to at most ``max_speed`` (scalar or (N,)), direction kept (HM1995 eq. 6)."""
    speed = np.hypot(vel[:, 0], vel[:, 1])
    scale = np.minimum(1.0, np.asarray(max_speed, dtype=float) / np.maximum(speed, TINY))
    return vel * scale[:, None]
