"""A sampling velocity-obstacle planner that predicts every agent's motion: the crowd expert ``vo``.

The paper's SFM expert reacts to forces from where people are; in a crowd that crosses its path
it reacts too late and too little (it treats a person walking into it like one standing still).
This planner asks, for each velocity it could drive, *when* it would first touch someone if every
agent kept its velocity, and picks the velocity that trades getting to the target against that
time. It is the sampling form of velocity obstacles (Fiorini & Shiller 1998; the penalty of van
den Berg et al.'s RVO sampling, 2008) with full responsibility: it does not expect anybody to
make room, so it also holds against people who do not see the robot.

Per control tick (period dt from ``view.time``, :class:`shared.planning.ControlPeriod`):

1. **Candidates**: velocities on a polar grid (``headings`` directions x ``speeds`` magnitudes up
   to ``max_speed``), zero, the preferred velocity at four fractions of its speed, and the current
   velocity.
2. **Time to collision** of each candidate with every disc (pedestrians, obstacles; radius plus
   ``margin``) under constant velocities, exactly (the first root of the relative motion's
   quadratic), and with each wall it moves towards; a contact after the candidate would have
   reached the goal does not count (the episode ends there). A candidate whose disc already overlaps one
   (the margin breached) counts as colliding now unless it moves apart.
3. **Cost** ``goal + safety / ttc + personal (1 - t_personal / horizon) + smooth |v - v_now|``,
   times beyond ``horizon`` costing nothing; goal is the speed not made towards the target plus
   ``lateral`` times the speed across it; t_personal is the time until the robot enters a
   pedestrian's personal space (``personal_space`` from the disc), so it passes people wider than
   obstacles; v_pref points at the target (a look-ahead point on ``view.path`` if one
   is given, else the goal) with the arrival profile ``min(max_speed, sqrt(2 stop_decel d))``.
   Among people standing still it points at the first waypoint of the shortest route round all
   of them when the straight line is blocked (``services.local_planner.route``), and at a point
   beside the goal, inside its tolerance, when someone stands too close to it for the robot.
4. The cheapest candidate is the command (limited to ``max_accel`` per period when one is set;
   the soft-argmin of ``temperature`` by default).

All candidates are scored at once in numpy (a few hundred candidates x agents). Omega is 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from services.local_planner import vo_kernel
from services.local_planner.route import first_waypoint
from shared import polyline
from shared.episode import DEFAULT_DT
from shared.errors import ConfigError, require_numbers
from shared.planning import ROBOT_RADIUS, ControlPeriod, Twist, WorldView
from shared.scenarios import GOAL_TOLERANCE

PREFERRED_FRACTIONS = np.array([0.25, 0.5, 0.75, 1.0])
"""The preferred velocity enters the candidates at these fractions of its speed, so a narrow gap on
the wished line can be threaded slowly even where no grid heading fits it."""


ROUTE_MAX_DISCS = 24
"""The route goes round the nearest this many standing discs: its search grows with the square of
the points round them, and a view of 256 people standing (the schema's limit) must not stall a tick."""
GOAL_AIM = GOAL_TOLERANCE - 0.05
"""m: how far from the goal the planner may aim when people standing by it leave no room there
(inside the episode's goal tolerance, with room for the last centimetres of braking)."""
GOAL_AIM_CLEARANCE = 0.01
"""m: the aim keeps this much beyond the standing margin from a standing person."""
GOAL_AIM_ITERATIONS = 8
"""Pushes of the aim out of the nearest crowding person's clearance before giving up on it."""


ARRIVAL_MISS = 0.1
"""m: a candidate whose straight line passes this close to the goal arrives there."""


@dataclass(frozen=True)
class VOConfig:
    """Settings of the velocity-obstacle planner (SI units).

    max_speed: m/s, speed limit. max_accel: m/s^2, limit on the change of the command per second;
        0 (the default) commands the chosen velocity and leaves the ramp to the robot (the Robotino's
        wheels ramp at 2 m/s^2), so the command is a function of the view a model can learn rather
        than a small step from the current velocity, which a model that does not see it cannot.
    dt_control: s, the period of the first step after a reset (later ones come from view.time).
    headings, speeds: the polar candidate grid. horizon: s, collision times beyond it cost nothing.
    margin: m, clearance added to every disc and wall. safety: m/s * s, weight of 1 / ttc.
    smooth: weight of the change from the current velocity.
    personal_space: m, the zone around a pedestrian's disc the robot should keep out of (the
        metric's 0.5 m); personal: the cost of entering it now at full speed, falling linearly to 0
        at ``horizon`` and with the speed (bounded, so a person standing by the goal cannot hold the
        robot off it, and slowly is the way in).
    lateral: weight of the speed across the direction to the target.
    standing_speed: m/s, discs slower than this count as standing: they get ``standing_margin``
        instead of ``margin`` (people who stopped at their goals may ring the robot's, closer than
        the moving margin allows) and the wished direction goes round those within
        ``detour_range`` m, ``detour_clearance`` m wider than their margin.
    route_sides: with people standing, the wished direction heads for the first waypoint of the
        shortest route to the goal round the standing discs (the nearest ``ROUTE_MAX_DISCS``;
        ``services.local_planner.route``, a visibility graph of that many points round each disc,
        kept ``standing_margin + detour_clearance`` from it) when the straight line to the goal is
        blocked; 0 turns it off.
    stop_decel: m/s^2, arrival profile.
    lookahead: m, distance along the global path of the followed point.
    temperature: > 0 (the default 0.1) commands the average of the candidates within
        ``soft_radius`` m/s of the cheapest one, weighted by exp(-cost / temperature), instead of
        the cheapest alone: a smoother function of the view, which a model can fit where the
        cheapest candidate jumps between near-ties from one tick to the next. Only neighbours of the
        cheapest are averaged, so passing left and passing right never blend into straight ahead.
    """

    max_speed: float = 1.0
    max_accel: float = 0.0
    dt_control: float = DEFAULT_DT
    headings: int = 32
    speeds: int = 6
    horizon: float = 4.0
    margin: float = 0.12
    safety: float = 3.0
    smooth: float = 0.1
    personal_space: float = 0.5
    personal: float = 0.5
    lateral: float = 0.25
    standing_speed: float = 0.1
    standing_margin: float = 0.02
    detour_range: float = 3.0
    detour_clearance: float = 0.05
    route_sides: int = 12
    stop_decel: float = 0.5
    lookahead: float = 1.0
    temperature: float = 0.1
    soft_radius: float = 0.35

    def __post_init__(self) -> None:
        require_numbers("vo", {name: getattr(self, name) for name in (
            "max_speed", "dt_control", "horizon", "stop_decel", "lookahead")})
        require_numbers("vo", {name: getattr(self, name) for name in (
            "max_accel", "margin", "safety", "smooth", "personal_space", "personal", "lateral", "standing_speed", "standing_margin",
            "detour_range", "detour_clearance", "temperature", "soft_radius")}, strict=False)
        for name, least in (("headings", 1), ("speeds", 1), ("route_sides", 0)):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= least):
                raise ConfigError(f"vo {name}: must be an integer >= {least}, got {value!r}")
        if 0 < self.route_sides < 3:
            raise ConfigError(f"vo route_sides: must be 0 (off) or at least 3, got {self.route_sides!r}")


class VOPlanner:
    """Sampling velocity obstacles with constant-velocity prediction (:class:`shared.planning.LocalPlanner`)."""

    name = "vo"

    def __init__(self, config: VOConfig | None = None, **overrides: float):
        """``overrides`` set :class:`VOConfig` fields by name (e.g. ``horizon=3.0``)."""
        self.config = cfg = replace(config or VOConfig(), **overrides)
        angles = np.linspace(0.0, 2.0 * math.pi, cfg.headings, endpoint=False)
        magnitudes = np.linspace(cfg.max_speed / cfg.speeds, cfg.max_speed, cfg.speeds)
        grid = magnitudes[:, None, None] * np.stack([np.cos(angles), np.sin(angles)], axis=-1)[None]
        self._grid = np.vstack([np.zeros((1, 2)), grid.reshape(-1, 2)])
        self.reset()

    @property
    def max_speed(self) -> float:
        return self.config.max_speed

    def reset(self) -> None:
        """Start a new episode: forget the previous view's time."""
        self._period = ControlPeriod(self.config.dt_control)
        self._observed: tuple[float, float] | None = None

    def observe(self, view: WorldView) -> None:
        """Take in a view without planning for it: the control period is the only thing ``vo``
        carries from view to view, so a guard may call this every tick and ``step`` only on the
        ticks it drives, with the same commands as stepping every tick."""
        now = float(view.time)
        self._observed = (now, self._period(now))

    def step(self, view: WorldView) -> Twist:
        cfg = self.config
        now = float(view.time)
        observed, self._observed = self._observed, None
        dt = observed[1] if observed is not None and observed[0] == now else self._period(now)
        robot = np.asarray(view.robot, dtype=float).reshape(6)
        position, velocity = robot[:2], robot[3:5]
        goal = self.reachable_goal(np.asarray(view.goal, dtype=float).reshape(2), view)
        preferred = self.preferred(position, goal, view.path, view)
        candidates = np.vstack([self._grid, preferred[None] * PREFERRED_FRACTIONS[:, None], velocity[None]])
        speed = np.hypot(candidates[:, 0], candidates[:, 1])
        over = speed > cfg.max_speed
        candidates[over] *= (cfg.max_speed / speed[over])[:, None]
        speed = np.minimum(speed, cfg.max_speed)
        ttc = self.time_to_collision(position, candidates, view)
        ttc = np.where(ttc > self.arrival_time(position, goal, candidates), np.inf, ttc)
        cost = (self.goal_cost(candidates, preferred)
                + cfg.safety / np.maximum(ttc, 1e-3) * (ttc < cfg.horizon)
                + cfg.smooth * np.hypot(*(candidates - velocity).T))
        pedestrians = np.asarray(view.pedestrians, dtype=float).reshape(-1, 5)
        if cfg.personal > 0.0 and len(pedestrians):
            intrusion = self.personal_space_times(position, candidates, view, ROBOT_RADIUS + cfg.personal_space)
            cost += cfg.personal * np.maximum(0.0, 1.0 - intrusion / cfg.horizon) * speed / cfg.max_speed
        chosen = candidates[int(np.argmin(cost))]
        if cfg.temperature > 0.0:
            near = np.hypot(*(candidates - chosen).T) <= cfg.soft_radius
            weights = np.exp(-(cost[near] - cost.min()) / cfg.temperature)
            chosen = weights @ candidates[near] / weights.sum()
        change = chosen - velocity
        reach = cfg.max_accel * dt
        norm = float(np.hypot(*change))
        if cfg.max_accel > 0.0 and norm > reach:
            chosen = velocity + change * (reach / norm)
        if not np.all(np.isfinite(chosen)):
            return Twist(0.0, 0.0, 0.0)
        return Twist(float(chosen[0]), float(chosen[1]), 0.0)

    def arrival_time(self, position: np.ndarray, goal: np.ndarray, candidates: np.ndarray) -> np.ndarray:
        """Per candidate (S,): when it would reach the goal (its closest approach within
        ``ARRIVAL_MISS`` of it), inf for one that misses. The episode ends there, so a contact
        predicted later (someone standing beyond the goal) is no reason to keep off it."""
        to_goal = goal - position
        speed_sq = (candidates ** 2).sum(axis=1)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(speed_sq > 1e-12, (candidates @ to_goal) / speed_sq, np.inf)
        miss = np.hypot(*(position + candidates * np.where(np.isfinite(t), t, 0.0)[:, None] - goal).T)
        return np.where((t > 0.0) & np.isfinite(t) & (miss < ARRIVAL_MISS), t, np.inf)

    def goal_cost(self, candidates: np.ndarray, preferred: np.ndarray) -> np.ndarray:
        """Speed not made towards the target plus ``lateral`` times the speed across it (m/s).

        Unlike |v - v_pref|, a detour at 45 degrees costs less than stopping, so a person standing
        on the straight line cannot hold the robot still."""
        speed = float(np.hypot(*preferred))
        if speed < 1e-9:
            return np.hypot(*candidates.T)
        direction = preferred / speed
        along = candidates @ direction
        across = np.abs(candidates @ np.array([-direction[1], direction[0]]))
        return np.abs(speed - along) + self.config.lateral * across

    def preferred(self, position: np.ndarray, goal: np.ndarray, path: np.ndarray | None,
                  view: WorldView | None = None) -> np.ndarray:
        """The velocity wanted: towards the target, slowing onto the goal, and round the standing
        discs on the way (:meth:`around_standing`)."""
        cfg = self.config
        to_target = polyline.lookahead_point(path, position, cfg.lookahead, goal) - position
        norm = float(np.hypot(*to_target))
        if norm < 1e-9:
            return np.zeros(2)
        direction = to_target / norm
        if view is not None:
            waypoint = self.route_round_standing(position, goal, view)
            if waypoint is not None and float(np.hypot(*(waypoint - position))) > 1e-9:
                direction = (waypoint - position) / float(np.hypot(*(waypoint - position)))
            else:
                direction = self.around_standing(position, direction, float(np.hypot(*(goal - position))), view)
        goal_dist = float(np.hypot(*(goal - position)))
        return direction * min(cfg.max_speed, math.sqrt(2.0 * cfg.stop_decel * goal_dist))

    def reachable_goal(self, goal: np.ndarray, view: WorldView) -> np.ndarray:
        """The goal, or, when a person standing next to it leaves the robot no room there, the
        nearest point clear of the standing people within ``GOAL_AIM`` of it.

        The episode ends with the robot anywhere within ``GOAL_TOLERANCE`` of the goal; aiming at
        the goal itself when someone stands 0.45 m from it makes every way there a collision, and
        the robot waits 0.3 m short until the time runs out."""
        cfg = self.config
        pedestrians = np.asarray(view.pedestrians, dtype=float).reshape(-1, 5)
        standing = pedestrians[(pedestrians[:, 2] > 0.0) & (np.hypot(pedestrians[:, 3], pedestrians[:, 4]) < cfg.standing_speed)]
        if not len(standing):
            return goal
        clearance = standing[:, 2] + ROBOT_RADIUS + cfg.standing_margin + GOAL_AIM_CLEARANCE
        aim = goal.copy()
        for _ in range(GOAL_AIM_ITERATIONS):
            offset = aim - standing[:, :2]
            distance = np.hypot(offset[:, 0], offset[:, 1])
            inside = distance < clearance
            if not inside.any():
                break
            k = int(np.argmax(np.where(inside, clearance - distance, -np.inf)))
            away = offset[k] / distance[k] if distance[k] > 1e-9 else (goal - np.asarray(view.robot[:2], dtype=float))
            aim = standing[k, :2] + away / max(float(np.hypot(*away)), 1e-9) * clearance[k]
        else:
            return goal
        return aim if float(np.hypot(*(aim - goal))) <= GOAL_AIM else goal

    def route_round_standing(self, position: np.ndarray, goal: np.ndarray, view: WorldView) -> np.ndarray | None:
        """The first waypoint of the shortest route to the goal round the standing discs, when a
        pedestrian stands still and the straight line is blocked (None otherwise, or when no route
        exists: the goal walled in).

        Among people who stopped (a ring of them at their goals), turning round the nearest blocker
        alone leads from one gap to the next and back; the route leads through one that goes
        somewhere. Only with standing people: rooms of obstacles alone keep the local detour."""
        cfg = self.config
        if cfg.route_sides == 0:
            return None
        pedestrians = np.asarray(view.pedestrians, dtype=float).reshape(-1, 5)
        pedestrians = pedestrians[pedestrians[:, 2] > 0.0]
        if not np.any(np.hypot(pedestrians[:, 3], pedestrians[:, 4]) < cfg.standing_speed):
            return None
        discs = view.discs()
        standing = discs[np.hypot(discs[:, 3], discs[:, 4]) < cfg.standing_speed]
        if len(standing) > ROUTE_MAX_DISCS:
            nearest = np.argsort(np.hypot(standing[:, 0] - position[0], standing[:, 1] - position[1]), kind="stable")
            standing = standing[nearest[:ROUTE_MAX_DISCS]]
        reach = standing[:, 2] + ROBOT_RADIUS + cfg.standing_margin + cfg.detour_clearance
        return first_waypoint(position, goal, standing[:, :2], reach, np.asarray(view.room, dtype=float),
                              ROBOT_RADIUS + cfg.margin, cfg.route_sides)

    def around_standing(self, position: np.ndarray, direction: np.ndarray, distance: float,
                        view: WorldView) -> np.ndarray:
        """``direction`` turned to graze the nearest standing disc (speed below ``standing_speed``)
        that blocks it within ``distance`` and ``detour_range``, on the side its centre leaves more
        room; repeated for the next blocker, a few times.

        A cost over velocities alone has a local minimum in front of someone standing on the
        straight line (stopping costs less than stepping sideways). Turning the wish itself, as a
        function of the view only, keeps the planner stateless and so something a model can learn.
        """
        cfg = self.config
        discs = view.discs()
        standing = discs[np.hypot(discs[:, 3], discs[:, 4]) < cfg.standing_speed]
        if not len(standing):
            return direction
        offset = standing[:, :2] - position
        reach = standing[:, 2] + ROBOT_RADIUS + cfg.standing_margin + cfg.detour_clearance
        centre = np.hypot(offset[:, 0], offset[:, 1])
        for _ in range(3):
            along = offset @ direction
            lateral = offset @ np.array([-direction[1], direction[0]])
            blocking = (along > 0.0) & (along < min(distance, cfg.detour_range)) & (np.abs(lateral) < reach)
            if not blocking.any():
                break
            k = int(np.flatnonzero(blocking)[np.argmin(along[blocking])])
            side = -1.0 if lateral[k] > 0.0 else 1.0
            half = math.asin(min(1.0, reach[k] / max(centre[k], 1e-9)))
            angle = math.atan2(offset[k, 1], offset[k, 0]) + side * half
            direction = np.array([math.cos(angle), math.sin(angle)])
        return direction

    def personal_space_times(self, position: np.ndarray, candidates: np.ndarray, view: WorldView,
                             reach: float) -> np.ndarray:
        """Per candidate (S,): when the robot's centre first comes within ``reach`` of a pedestrian's
        disc, every pedestrian keeping its velocity."""
        pedestrians = np.asarray(view.pedestrians, dtype=float).reshape(-1, 5)
        return first_contact_times(position, candidates, pedestrians, np.full(len(pedestrians), reach))

    def time_to_collision(self, position: np.ndarray, candidates: np.ndarray, view: WorldView) -> np.ndarray:
        """Per candidate (S,): the first time (s) the robot disc plus margin touches a disc or wall, inf if never."""
        margin = self.config.margin
        discs = view.discs()
        ttc = np.full(len(candidates), np.inf)
        if len(discs):
            standing = np.hypot(discs[:, 3], discs[:, 4]) < self.config.standing_speed
            reach = ROBOT_RADIUS + np.where(standing, self.config.standing_margin, margin)
            ttc = first_contact_times(position, candidates, discs, reach)
        x_min, x_max, y_min, y_max = np.asarray(view.room, dtype=float).reshape(4)
        reach = ROBOT_RADIUS + margin
        for axis, low, high in ((0, x_min, x_max), (1, y_min, y_max)):
            v = candidates[:, axis]
            with np.errstate(divide="ignore", invalid="ignore"):
                to_high = np.where(v > 1e-9, (high - reach - position[axis]) / v, np.inf)
                to_low = np.where(v < -1e-9, (low + reach - position[axis]) / v, np.inf)
            ttc = np.minimum(ttc, np.maximum(np.minimum(to_high, to_low), 0.0))
        return ttc


def first_contact_times(position: np.ndarray, candidates: np.ndarray, discs: np.ndarray,
                        reach: np.ndarray) -> np.ndarray:
    """(S,): ``disc_collision_times(...).min(axis=1)`` with ``reach`` (N,) the radius to add to each
    disc's, bit for bit, as one compiled loop (:mod:`services.local_planner.vo_kernel`)."""
    return vo_kernel.first_contact_times(
        float(position[0]), float(position[1]), np.ascontiguousarray(candidates, dtype=np.float64),
        np.ascontiguousarray(discs, dtype=np.float64), np.ascontiguousarray(reach, dtype=np.float64))


def disc_collision_times(position: np.ndarray, candidates: np.ndarray, discs: np.ndarray,
                         radius: float | np.ndarray) -> np.ndarray:
    """(S, N): first contact time of a disc of ``radius`` (or one per disc, (N,)) at ``position`` moving at each candidate
    velocity with each disc (rows x, y, r, vx, vy, moving at its velocity); 0 when already
    overlapping and not separating, inf when they never touch."""
    offset = (position - discs[:, :2])[None, :, :]
    relative = candidates[:, None, :] - discs[None, :, 3:5]
    reach = radius + discs[None, :, 2]
    a = (relative ** 2).sum(-1)
    b = (offset * relative).sum(-1)
    c = (offset ** 2).sum(-1) - reach ** 2
    disc = b * b - a * c
    with np.errstate(divide="ignore", invalid="ignore"):
        root = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
    hits = (disc >= 0.0) & (b < 0.0) & (a > 1e-12)
    times = np.where(hits, np.maximum(root, 0.0), np.inf)
    return np.where(c <= 0.0, np.where(b < 0.0, 0.0, np.inf), times)
