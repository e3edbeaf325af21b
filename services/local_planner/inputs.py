"""What the learned local planners see: their input features and the agent set, by one maths for
training (vectorised over samples) and for the control tick (one view).

The model input is a row of named features, listed in the checkpoint:

- ``goal``: goal - robot position (X in the paper), m, its length capped at ``GOAL_RANGE`` (beyond
  the longest offset in the demonstrations, 14.3 m, so training is unaffected and a far goal
  reads as a goal at that range in its direction instead of an extrapolation);
- ``goal_direction``: that offset as a unit vector (sharp near the goal, where the raw offset is
  tiny in normalised units);
- ``obstacle``: nearest disc centre - robot position (gamma), m. "Nearest" is by surface distance
  over obstacles and pedestrians; with none in view, a virtual disc ``NO_OBSTACLE_DISTANCE``
  behind the robot (where a passed obstacle ends up in the demonstrations);
- ``radius``: that disc's radius, m;
- ``obstacle_velocity``: that disc's world-frame velocity, m/s (zero with none in view): which way
  a moving obstacle or a pedestrian is going;
- ``discs``: the ``NEAREST_DISCS`` nearest discs (by surface distance), nearest first, each as
  offset x, y, radius and velocity x, y (the rows of ``obstacle``, ``radius`` and
  ``obstacle_velocity``); missing ones are virtual still discs where ``obstacle`` puts one;
- ``velocity``: the robot's current world-frame velocity, m/s;
- ``walls``: distance from the robot centre to the walls x_min, x_max, y_min, y_max, each clipped
  at ``WALL_RANGE`` (a wall further away does not matter; an open side reads as that range);
- ``period``: the control period, s, from consecutive view times as
  :class:`shared.planning.ControlPeriod` measures it (``DEFAULT_DT`` on the first view): a command
  is held that long, so a model shown demonstrations at several rates can act for the one it runs at.

The shipped ``cnp-local`` and ``ffnn-local`` use ``goal, goal_direction, obstacle, walls`` (the
training default of services.learning.train_local); the shipped ``cnp-path`` uses ``goal,
goal_direction, discs, walls``. The current velocity is left out although it makes the offline
fit far better: the next command is nearly the current velocity, so a model given it copies its
own velocity in closed loop (the copycat problem) and drives into the obstacle. ``goal_direction`` keeps the robot from
overshooting the goal into states never demonstrated; ``walls`` lets it see a wall beside an
obstacle, which the expert's wall repulsion handles. The README says how the shipped features were chosen.


Crowd models also read an agent set: every disc within ``AGENT_RANGE`` as a token
(:data:`AGENT_TOKENS` lists the layouts), which the CNP pools permutation-invariantly.
"""

from __future__ import annotations

import math

import numpy as np

from shared.episode import DEFAULT_DT
from shared.errors import ConfigError
from shared.planning import WorldView

NEAREST_DISCS = 3
FEATURES: dict[str, int] = {"goal": 2, "goal_direction": 2, "obstacle": 2, "radius": 1, "obstacle_velocity": 2,
                            "discs": 5 * NEAREST_DISCS, "velocity": 2, "walls": 4, "period": 1}
NO_OBSTACLE_DISTANCE = 10.0
NO_OBSTACLE_RADIUS = 0.4
WALL_RANGE = 2.0
GOAL_RANGE = 15.0


def in_dim(names: tuple[str, ...] | list[str]) -> int:
    return sum(FEATURES[n] for n in names)


def wall_distances(x, y, room) -> np.ndarray:
    """(..., 4) distances to the walls x_min, x_max, y_min, y_max, clipped to [0, WALL_RANGE].

    ``room`` is (4,) for all points, or (..., 4) one room per point.
    """
    room = np.asarray(room, dtype=np.float64)
    x_min, x_max, y_min, y_max = (room[..., i] for i in range(4))
    gaps = np.stack(np.broadcast_arrays(x - x_min, x_max - x, y - y_min, y_max - y), axis=-1)
    return np.clip(np.nan_to_num(gaps, nan=WALL_RANGE), 0.0, WALL_RANGE)


def features(robot: np.ndarray, goal: np.ndarray, discs: np.ndarray,
             names: tuple[str, ...] | list[str], room=(-np.inf, np.inf, -np.inf, np.inf),
             period=DEFAULT_DT) -> np.ndarray:
    """Model inputs for S samples: robot (S, 6), goal (S, 2), discs (S, K, 5), room (4,) or (S, 4),
    period (s; scalar or (S,)) -> (S, in_dim).

    Disc rows with radius <= 0 are padding. Vectorised: used to build training sets.
    """
    robot = np.asarray(robot, dtype=np.float64)
    goal = np.asarray(goal, dtype=np.float64)
    discs = np.asarray(discs, dtype=np.float64).reshape(len(robot), -1, 5)
    if not discs.shape[1]:
        discs = np.zeros((len(robot), 1, 5))
    pos = robot[:, :2]
    to_goal = goal - pos
    distance = np.hypot(to_goal[:, 0], to_goal[:, 1])
    heading = to_goal / np.maximum(distance, 1e-9)[:, None]
    to_goal = heading * np.minimum(distance, GOAL_RANGE)[:, None]
    offset = discs[:, :, :2] - pos[:, None, :]
    radius = discs[:, :, 2]
    gap = np.where(radius > 0, np.hypot(offset[..., 0], offset[..., 1]) - radius, np.inf)
    rows, nearest = np.arange(len(robot)), np.argmin(gap, axis=1)
    present = np.isfinite(gap[rows, nearest])
    obstacle = np.where(present[:, None], offset[rows, nearest], -NO_OBSTACLE_DISTANCE * heading)
    obstacle_radius = np.where(present, radius[rows, nearest], NO_OBSTACLE_RADIUS)
    obstacle_velocity = np.where(present[:, None], discs[rows, nearest, 3:5], 0.0)
    parts = {"goal": to_goal, "goal_direction": heading, "obstacle": obstacle,
             "radius": obstacle_radius[:, None], "obstacle_velocity": obstacle_velocity, "velocity": robot[:, 3:5]}
    if "discs" in names:
        parts["discs"] = _nearest_discs(offset, discs, gap, heading)
    if "walls" in names:
        parts["walls"] = wall_distances(pos[:, 0], pos[:, 1], room)
    if "period" in names:
        parts["period"] = np.broadcast_to(np.asarray(period, dtype=np.float64), (len(robot),))[:, None]
    return np.concatenate([parts[n] for n in names], axis=1)


def _nearest_discs(offset: np.ndarray, discs: np.ndarray, gap: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """(S, 5 NEAREST_DISCS): offset, radius, velocity of the nearest discs by ``gap`` (inf: padding),
    virtual still discs ``NO_OBSTACLE_DISTANCE`` behind along ``heading`` where there are fewer."""
    samples = len(gap)
    if gap.shape[1] < NEAREST_DISCS:
        pad = NEAREST_DISCS - gap.shape[1]
        offset = np.concatenate([offset, np.zeros((samples, pad, 2))], axis=1)
        discs = np.concatenate([discs, np.zeros((samples, pad, 5))], axis=1)
        gap = np.concatenate([gap, np.full((samples, pad), np.inf)], axis=1)
    order = np.argsort(gap, axis=1, kind="stable")[:, :NEAREST_DISCS]
    rows = np.arange(samples)[:, None]
    present = np.isfinite(gap[rows, order])[..., None]
    virtual = np.concatenate([np.broadcast_to(-NO_OBSTACLE_DISTANCE * heading[:, None, :], (samples, NEAREST_DISCS, 2)),
                              np.full((samples, NEAREST_DISCS, 1), NO_OBSTACLE_RADIUS),
                              np.zeros((samples, NEAREST_DISCS, 2))], axis=2)
    real = np.concatenate([offset[rows, order], discs[rows, order, 2:5]], axis=2)
    return np.where(present, real, virtual).reshape(samples, -1)


AGENT_RANGE = 6.0
"""m of surface gap within which a disc enters the agent set of a crowd-aware ``cnp-path``."""
MAX_AGENTS = 24
"""The agent set holds at most this many discs, the nearest."""
AGENT_TOKEN = ("x", "y", "vx", "vy", "radius", "gap", "pedestrian")
"""One agent token: offset from the robot (m), world-frame velocity (m/s), radius (m), surface gap
(m), 1 for a pedestrian and 0 for an obstacle; each divided by its :data:`AGENT_SCALES` entry."""
APPROACH_TOKEN = (*AGENT_TOKEN, "approach_time", "approach_gap")
"""The token with the agent's relevance to the robot's way (as SARL's attention weighs people):
the time (s, up to :data:`APPROACH_HORIZON`) until the agent is closest to a robot driving
straight at the goal at ``max_speed``, and the surface gap then (m). An agent walking into the
robot's way reads near; one walking away, or behind, reads far."""
AGENT_TOKENS = {"agent": AGENT_TOKEN, "approach": APPROACH_TOKEN}
"""The token layouts a crowd model may be trained with (its checkpoint's ``agent_token``)."""
AGENT_SCALES = {"x": 3.0, "y": 3.0, "vx": 1.0, "vy": 1.0, "radius": 0.5, "gap": 3.0, "pedestrian": 1.0,
                "approach_time": 4.0, "approach_gap": 3.0}
AGENT_SCALE = np.array([AGENT_SCALES[n] for n in AGENT_TOKEN])
AGENT_DIM = len(AGENT_TOKEN)
APPROACH_HORIZON = 4.0
"""s: closest approaches later than this read as at this time (``vo``'s horizon)."""


def agent_tokens(robot: np.ndarray, obstacles: np.ndarray, pedestrians: np.ndarray,
                 count: int = MAX_AGENTS, goal: np.ndarray | None = None,
                 names: tuple[str, ...] = AGENT_TOKEN, max_speed: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """The agent sets of S samples: robot (S, 6), obstacles (S, K, 5), pedestrians (S, M, 5) (rows
    x, y, radius, vx, vy; radius <= 0 is padding) -> tokens (S, count, len(names)), mask (S, count).

    Every disc within :data:`AGENT_RANGE` is a token, nearest first, up to ``count``. The CNP
    pools them by max and mean, so their order does not matter to it; it matters only for which
    are kept when more than ``count`` are near. ``goal`` (S, 2) is needed by the approach entries
    (:data:`APPROACH_TOKEN`), the robot's straight course to it at ``max_speed``.
    """
    robot = np.asarray(robot, dtype=np.float64).reshape(-1, 6)
    samples = len(robot)
    obstacles = np.asarray(obstacles, dtype=np.float64).reshape(samples, -1, 5)
    pedestrians = np.asarray(pedestrians, dtype=np.float64).reshape(samples, -1, 5)
    discs = np.concatenate([obstacles, pedestrians], axis=1)
    kind = np.concatenate([np.zeros(obstacles.shape[1]), np.ones(pedestrians.shape[1])])
    offset = discs[:, :, :2] - robot[:, None, :2]
    radius = discs[:, :, 2]
    gap = np.hypot(offset[..., 0], offset[..., 1]) - radius
    present = (radius > 0.0) & (gap <= AGENT_RANGE)
    order = np.argsort(np.where(present, gap, np.inf), axis=1, kind="stable")[:, :count]
    rows = np.arange(samples)[:, None]
    columns = {"x": offset[..., 0], "y": offset[..., 1], "vx": discs[..., 3], "vy": discs[..., 4],
               "radius": radius, "gap": gap, "pedestrian": np.broadcast_to(kind, radius.shape)}
    if "approach_time" in names or "approach_gap" in names:
        if goal is None:
            raise ValueError("approach tokens need the goal")
        columns["approach_time"], columns["approach_gap"] = closest_approach(robot, np.asarray(goal, dtype=np.float64)
                                                                             .reshape(samples, 2), offset, discs,
                                                                             max_speed)
    scale = np.array([AGENT_SCALES[n] for n in names])
    raw = np.stack([columns[n] for n in names], axis=2)[rows, order]
    mask = present[rows, order]
    tokens = np.where(mask[..., None], raw / scale, 0.0)
    if tokens.shape[1] < count:
        pad = count - tokens.shape[1]
        tokens = np.concatenate([tokens, np.zeros((samples, pad, len(names)))], axis=1)
        mask = np.concatenate([mask, np.zeros((samples, pad), dtype=bool)], axis=1)
    return tokens, mask


def closest_approach(robot: np.ndarray, goal: np.ndarray, offset: np.ndarray, discs: np.ndarray,
                     max_speed: float) -> tuple[np.ndarray, np.ndarray]:
    """Time (s, in [0, APPROACH_HORIZON]) and surface gap (m) of each disc's closest approach to
    the robot driving straight at ``goal`` at ``max_speed``, each keeping its velocity: (S, N) each."""
    heading = goal - robot[:, :2]
    heading = heading / np.maximum(np.hypot(heading[:, 0], heading[:, 1]), 1e-9)[:, None]
    relative = discs[..., 3:5] - max_speed * heading[:, None, :]
    speed2 = np.einsum("snk,snk->sn", relative, relative)
    time = np.clip(-np.einsum("snk,snk->sn", offset, relative) / np.maximum(speed2, 1e-9), 0.0, APPROACH_HORIZON)
    closest = offset + relative * time[..., None]
    return time, np.hypot(closest[..., 0], closest[..., 1]) - discs[..., 2]


def _clip_wall(gap: float) -> float:
    return WALL_RANGE if gap != gap else min(max(gap, 0.0), WALL_RANGE)  # NaN (inf - inf): out of range


def view_features(view: WorldView, names: tuple[str, ...] | list[str], period: float = DEFAULT_DT) -> np.ndarray:
    """Model inputs (in_dim,) for one world view at control period ``period`` (same maths as
    :func:`features`, one sample).

    Plain Python floats: for one sample, numpy's per-call overhead (and the code it runs, which
    a control loop that sleeps between ticks finds cold in the caches each tick) would dominate.
    """
    x, y, _, vx, vy, _ = np.asarray(view.robot, dtype=np.float64).reshape(6).tolist()
    goal_x, goal_y = np.asarray(view.goal, dtype=np.float64).reshape(2).tolist()
    gx, gy = goal_x - x, goal_y - y
    discs = [row for rows in (view.obstacles, view.pedestrians) for row in np.asarray(rows, dtype=np.float64)
             .reshape(-1, 5).tolist() if row[2] > 0.0]  # as WorldView.discs(): padding rows left out
    norm = max(math.hypot(gx, gy), 1e-9)
    ux, uy = gx / norm, gy / norm
    if norm > GOAL_RANGE:
        gx, gy = ux * GOAL_RANGE, uy * GOAL_RANGE
    ranked = sorted(((math.hypot(d[0] - x, d[1] - y) - d[2], i) for i, d in enumerate(discs)))
    if ranked:
        k = ranked[0][1]
        ox, oy, radius, ovx, ovy = discs[k][0] - x, discs[k][1] - y, discs[k][2], discs[k][3], discs[k][4]
    else:
        ox, oy, radius = -NO_OBSTACLE_DISTANCE * ux, -NO_OBSTACLE_DISTANCE * uy, NO_OBSTACLE_RADIUS
        ovx = ovy = 0.0
    parts = {"goal": (gx, gy), "goal_direction": (ux, uy), "obstacle": (ox, oy),
             "radius": (radius,), "obstacle_velocity": (ovx, ovy), "velocity": (vx, vy), "period": (period,)}
    if "walls" in names:
        x_min, x_max, y_min, y_max = np.asarray(view.room, dtype=np.float64).reshape(4).tolist()
        parts["walls"] = (_clip_wall(x - x_min), _clip_wall(x_max - x), _clip_wall(y - y_min), _clip_wall(y_max - y))
    if "discs" in names:
        nearest = []
        for _, i in ranked[:NEAREST_DISCS]:
            d = discs[i]
            nearest += (d[0] - x, d[1] - y, d[2], d[3], d[4])
        for _ in range(NEAREST_DISCS - min(len(ranked), NEAREST_DISCS)):
            nearest += (-NO_OBSTACLE_DISTANCE * ux, -NO_OBSTACLE_DISTANCE * uy, NO_OBSTACLE_RADIUS, 0.0, 0.0)
        parts["discs"] = nearest
    return np.array([v for n in names for v in parts[n]], dtype=np.float64)


def check_features(names) -> None:
    """A ConfigError naming the first unknown feature of a model's input list."""
    unknown = [n for n in names if n not in FEATURES]
    if unknown:
        raise ConfigError(f"features: unknown feature {unknown[0]!r} (known: {', '.join(FEATURES)})")
