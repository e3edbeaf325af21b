"""Safety fallback: a learned local planner that hands control to the SFM expert when it
extrapolates or its command would hit something soon (the paper's future work). No I/O.

Every tick the learned planner proposes a twist and three checks judge it:

- input support: the view lies outside what the model was trained on. A planner that knows its
  training inputs' range reports ``last_support_gap`` (standard deviations outside it), checked
  against ``max_support_gap``; otherwise the largest normalised input |z| (``last_input_z``) is
  checked against ``max_input_z``. The range is the better test for inputs with skewed
  distributions (a wall distance that is mostly at its clip value, a third disc mostly still);
- confidence: the predicted |sigma| (``last_sigma``, m/s) above ``max_sigma`` (a CNP only; the
  FFNN has no sigma and this check is skipped);
- a short-horizon collision check: moving at the proposed velocity for ``horizon`` s while
  obstacles and pedestrians keep their current velocities, the robot's disc comes closer than
  ``margin`` m to one of them or to a wall it is approaching. People get their own look ahead,
  ``pedestrian_horizon`` s (0: the same ``horizon``): one who does not see the robot keeps
  walking into it, and in a dense crowd the expert needs the extra time to get out of the way.

Sigma alone is a weak signal (it collapses for inputs far outside the data), which is why the
input-support and geometric checks sit beside it. When any check fails the expert's command is
used. Hand-back has hysteresis, so a learned planner whose signal dithers at a threshold cannot
make the two alternate (which stalled robots short of the goal): once the expert has taken over,
the learned planner gets control back only after its proposals have passed the checks *with
margin* for ``hold`` s in a row, measured on ``view.time`` (seconds, whatever the control
period). With margin means the thresholds of :meth:`FallbackConfig.released`: ``max_support_gap``,
``max_input_z`` and ``max_sigma`` times ``release`` (0.8), and the collision check over
``horizon / release`` s (same ``margin``; a longer look ahead flags everything the shorter one
does). ``release=1`` gives the rule without hysteresis: ``hold`` s after the last failed check.
``periods_in_horizon`` adds that many control periods (from the views' time stamps) to the
collision check's horizon: a command is held for one period before the next decision, which at
4 Hz is half of a 0.5 s horizon.

A fourth check is about progress, not the proposal (off unless ``stall_window`` > 0): the robot,
more than 0.5 m from the goal, came less than ``stall_progress`` m closer to it over the last
``stall_window`` s, as a learned planner does when it stops in front of a person who stopped.
The expert then drives, like Nav2's progress checker calling a recovery, and hands back under
the same hysteresis, once the progress over the window is ``stall_progress / release`` again.

A fifth check is about the loop (off unless ``max_crowd_period`` > 0): with a person in view, the
control period, read from the views' time stamps, is longer than ``max_crowd_period``. A model
trained on demonstrations at 20 Hz has never seen what its command does when held for 0.25 s, and
among people it measured worse than its expert there (README, crowd section), so the expert
drives; in rooms of obstacles alone it was not, and keeps driving. A gap longer than
``MAX_PERIOD`` is a pause, not a period, and does not count.

The expert is stepped every tick, also while the learned planner drives, so its side memory and
heading noise stay current. An expert that carries nothing but the control period from view to
view says so with an ``observe(view)`` method (``vo``): it then observes every view and plans only
on the ticks it drives, with the same commands. ``last_source`` names who drove the last tick, ``takeovers`` counts
hand-overs to the expert and ``reasons`` counts the ticks each check failed (by
:class:`FallbackReason`, whose values are the strings that appear in counters and JSON).
"""

from __future__ import annotations

import math
from collections import Counter, deque
from dataclasses import dataclass, replace
from enum import StrEnum

import numpy as np

from shared.errors import ConfigError, require_numbers
from shared.planning import ROBOT_RADIUS, ControlPeriod, LocalPlanner, Twist, WorldView, people_in_view


class FallbackReason(StrEnum):
    """Why the expert took over a tick; equal to (and serialised as) its string value."""

    INPUT_SUPPORT = "input_support"
    SIGMA = "sigma"
    NON_FINITE = "non_finite"
    COLLISION_AHEAD = "collision_ahead"
    STALL = "stall"
    PERIOD = "period"


@dataclass(frozen=True)
class FallbackConfig:
    """Thresholds of the checks (SI units), ``hold`` (s) and the ``release`` factor in (0, 1] of
    the hand-back thresholds (see the module docstring)."""

    max_input_z: float = 6.0
    max_support_gap: float = 1.0
    max_sigma: float = 0.3
    horizon: float = 1.0
    pedestrian_horizon: float = 0.0
    margin: float = 0.05
    hold: float = 0.5
    release: float = 0.8
    stall_window: float = 0.0
    stall_progress: float = 0.2
    periods_in_horizon: float = 0.0
    max_crowd_period: float = 0.0

    def __post_init__(self) -> None:
        require_numbers("FallbackConfig", {"hold": self.hold, "stall_window": self.stall_window,
                                           "periods_in_horizon": self.periods_in_horizon,
                                           "pedestrian_horizon": self.pedestrian_horizon,
                                           "max_crowd_period": self.max_crowd_period}, strict=False)
        require_numbers("FallbackConfig", {"stall_progress": self.stall_progress})
        require_numbers("FallbackConfig", {"release": self.release})
        if self.release > 1.0:
            raise ConfigError(f"FallbackConfig release: must be a number in (0, 1], got {self.release!r}")

    def released(self) -> FallbackConfig:
        """The stricter thresholds a learned proposal must pass before the expert hands control back."""
        return replace(self, max_input_z=self.max_input_z * self.release,
                       max_support_gap=self.max_support_gap * self.release,
                       max_sigma=self.max_sigma * self.release, horizon=self.horizon / self.release,
                       pedestrian_horizon=self.pedestrian_horizon / self.release,
                       stall_progress=self.stall_progress / self.release)


def collision_ahead(view: WorldView, vx: float, vy: float, horizon: float, margin: float,
                    pedestrian_horizon: float | None = None) -> str | None:
    """What the robot would come within ``margin`` of, moving at (vx, vy) for ``horizon`` s
    (``pedestrian_horizon`` s for pedestrians, default the same), or None.

    Discs (obstacles, pedestrians) move at their own velocities; the closest approach of two
    linear motions is exact. Only approaches count: a disc or wall already close that the motion
    does not bring closer is not a collision ahead.
    """
    x, y = float(view.robot[0]), float(view.robot[1])
    look_ahead = {"obstacle": horizon, "pedestrian": horizon if pedestrian_horizon is None else pedestrian_horizon}
    for kind, discs in (("obstacle", view.obstacles), ("pedestrian", view.pedestrians)):
        horizon_of_kind = look_ahead[kind]
        discs = np.asarray(discs, dtype=float).reshape(-1, 5)
        if not len(discs):
            continue
        dx, dy = x - discs[:, 0], y - discs[:, 1]
        ux, uy = vx - discs[:, 3], vy - discs[:, 4]
        speed_sq = ux * ux + uy * uy
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.clip(np.where(speed_sq > 1e-12, -(dx * ux + dy * uy) / speed_sq, 0.0), 0.0, horizon_of_kind)
        gap = np.hypot(dx + ux * t, dy + uy * t) - discs[:, 2] - ROBOT_RADIUS
        hit = (gap < margin) & (t > 0.0)
        if hit.any():
            return f"{kind}:{int(np.flatnonzero(hit)[0])}"
    x_min, x_max, y_min, y_max = (float(v) for v in view.room)
    end_x, end_y = x + vx * horizon, y + vy * horizon
    for gap_now, gap_end in ((x - x_min, end_x - x_min), (x_max - x, x_max - end_x),
                             (y - y_min, end_y - y_min), (y_max - y, y_max - end_y)):
        if gap_end < gap_now and gap_end - ROBOT_RADIUS < margin:
            return "wall"
    return None


TIME_TOLERANCE = 1e-9
"""s: times equal to the nanosecond count as equal (``k dt`` sums are not exact in floats)."""
MAX_PERIOD = 0.5
"""s: the longest control period added to the horizon (a longer gap between views is a pause)."""
STALL_GOAL_DISTANCE = 0.5
"""m: nearer the goal than this the robot brakes onto it, and slow progress is no stall."""


class FallbackPlanner:
    """A learned local planner guarded by the SFM expert (:class:`shared.planning.LocalPlanner`)."""

    def __init__(self, learned: LocalPlanner, expert: LocalPlanner, config: FallbackConfig | None = None):
        self.learned, self.expert = learned, expert
        self.config = config or FallbackConfig()
        self._release = self.config.released()
        self.name = f"{learned.name}+{expert.name}"
        self._lazy_expert = callable(getattr(expert, "observe", None))
        self.reset()

    def reset(self) -> None:
        self.learned.reset()
        self.expert.reset()
        self.last_source = self.learned.name
        self.last_reason: FallbackReason | None = None
        self.reasons: Counter[FallbackReason] = Counter()
        self.ticks = self.fallback_ticks = self.takeovers = 0
        self._engaged = False
        self._last_doubt = -math.inf
        self._distances: deque[tuple[float, float]] = deque()
        self._periods = ControlPeriod(0.0)
        self._period = self._loop_period = 0.0
        self._progress: float | None = None
        self._goal_distance = math.inf

    def _track_progress(self, view: WorldView) -> None:
        """How much closer to the goal the robot came over the last ``stall_window`` s (None
        until that long has passed)."""
        window = self.config.stall_window
        if window <= 0:
            return
        now = float(view.time)
        self._goal_distance = float(np.hypot(*(np.asarray(view.goal, dtype=float)[:2] - np.asarray(view.robot)[:2])))
        samples = self._distances
        if samples and now < samples[-1][0]:
            samples.clear()
        samples.append((now, self._goal_distance))
        while len(samples) > 1 and samples[1][0] <= now - window + TIME_TOLERANCE:
            samples.popleft()
        oldest_time, oldest_distance = samples[0]
        reached = oldest_time <= now - window + TIME_TOLERANCE
        self._progress = oldest_distance - self._goal_distance if reached else None

    def stalled(self, config: FallbackConfig | None = None) -> bool:
        """Whether the robot, away from the goal, came less than ``stall_progress`` m closer to it
        over the last ``stall_window`` s (never with ``stall_window`` 0)."""
        cfg = config or self.config
        return (cfg.stall_window > 0 and self._progress is not None and self._goal_distance > STALL_GOAL_DISTANCE
                and self._progress < cfg.stall_progress)

    def check(self, view: WorldView, twist: Twist, config: FallbackConfig | None = None) -> FallbackReason | None:
        """Why the learned ``twist`` for ``view`` is not trusted under ``config``'s thresholds
        (default: the planner's own, the hand-over ones), or None."""
        cfg = config or self.config
        if (cfg.max_crowd_period > 0.0 and cfg.max_crowd_period + TIME_TOLERANCE < self._loop_period <= MAX_PERIOD
                and people_in_view(view)):
            return FallbackReason.PERIOD
        support_gap = getattr(self.learned, "last_support_gap", math.nan)
        input_z = getattr(self.learned, "last_input_z", math.nan)
        if not math.isnan(support_gap):
            if support_gap > cfg.max_support_gap:
                return FallbackReason.INPUT_SUPPORT
        elif not math.isnan(input_z) and input_z > cfg.max_input_z:
            return FallbackReason.INPUT_SUPPORT
        sigma = np.asarray(getattr(self.learned, "last_sigma", (math.nan, math.nan)), dtype=float)
        if np.all(np.isfinite(sigma)) and float(np.hypot(*sigma[:2])) > cfg.max_sigma:
            return FallbackReason.SIGMA
        if not twist.is_finite():
            return FallbackReason.NON_FINITE
        period = cfg.periods_in_horizon * self._period
        horizon = cfg.horizon + period
        pedestrian_horizon = (cfg.pedestrian_horizon or cfg.horizon) + period
        if collision_ahead(view, twist.vx, twist.vy, horizon, cfg.margin, pedestrian_horizon) is not None:
            return FallbackReason.COLLISION_AHEAD
        if self.stalled(cfg):
            return FallbackReason.STALL
        return None

    def step(self, view: WorldView) -> Twist:
        self._loop_period = self._periods(float(view.time))
        self._period = min(self._loop_period, MAX_PERIOD)
        self._track_progress(view)
        proposal = self.learned.step(view)
        if self._lazy_expert:
            self.expert.observe(view)
        else:
            fallback = self.expert.step(view)
        reason = self.check(view, proposal)
        self.ticks += 1
        self.last_reason = reason
        if reason is not None:
            self.reasons[reason] += 1
            self.takeovers += not self._engaged
            self._engaged = True
        if self._engaged:
            if reason is not None or self.check(view, proposal, self._release) is not None:
                self._last_doubt = view.time
            elif view.time - self._last_doubt >= self.config.hold - TIME_TOLERANCE:
                self._engaged = False
        if self._engaged:
            self.last_source = self.expert.name
            self.fallback_ticks += 1
            return self.expert.step(view) if self._lazy_expert else fallback
        self.last_source = self.learned.name
        return proposal
