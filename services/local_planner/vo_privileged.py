"""``vo-privileged``: the crowd expert told where people will walk, a teacher for slow control rates.

``vo`` predicts every person at constant velocity. At 20 Hz that costs it little, since a new view
corrects the prediction 0.05 s later; at 4 Hz it commits to a velocity for 0.25 s while people
who do not see the robot turn round each other, and it loses 5-9 points with 20 of them
(docs/crowds.md). This planner is ``vo`` with one change: its contact and personal-space times for
people come from their actual tracks over the horizon, not from straight lines. Before an episode
the in-process runner rolls a copy of the scenario's crowd forward without the robot, at the
episode's period (``services.stack.inprocess.roll_crowd``), and hands the tracks over
(:meth:`PrivilegedVO.foresee`): for people who do not see the robot (``circle-crossing`` and
``square-crossing`` by default) they are exactly what those people will do; for people who see
it, what they would do without it. Between two rolled states each person moves in a straight line
(a crowd step moves each at one velocity), so each contact time is exact per segment. Obstacles
and walls stay as ``vo`` has them.

It is privileged (the future is not observable), so it runs only in process (``socnav evaluate``,
``socnav collect --expert vo-privileged``, a DAgger labeller), a teacher and a measure of what
prediction costs ``vo`` at slow rates. A view whose people are not where the tracks have them
(another scenario, people who saw the robot, no tracks yet) is planned as ``vo`` plans it.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from services.local_planner import vo_kernel
from services.local_planner.vo import VOPlanner
from shared.planning import ROBOT_RADIUS, WorldView


def track_contact_times(position: np.ndarray, candidates: np.ndarray, tracks: np.ndarray, period: float,
                        reach: np.ndarray) -> np.ndarray:
    """:func:`track_contact_times_numpy`, bit for bit, as one compiled loop
    (:func:`services.local_planner.vo_kernel.track_contact_times`)."""
    return vo_kernel.track_contact_times(
        float(position[0]), float(position[1]), np.ascontiguousarray(candidates, dtype=np.float64),
        np.ascontiguousarray(tracks, dtype=np.float64), float(period), np.ascontiguousarray(reach, dtype=np.float64))


def track_contact_times_numpy(position: np.ndarray, candidates: np.ndarray, tracks: np.ndarray, period: float,
                              reach: np.ndarray) -> np.ndarray:
    """(S,): the first time the robot's centre, from ``position`` at each candidate velocity, comes
    within ``reach`` (N,) of a person's centre, each person moving in a straight line between the
    rows of ``tracks`` (T + 1, N, 2), ``period`` s apart. Overlapping at the start counts as 0
    unless moving apart (as :func:`services.local_planner.vo.disc_collision_times`); inf if never."""
    segments = len(tracks) - 1
    if segments < 1 or not tracks.shape[1]:
        return np.full(len(candidates), np.inf)
    starts = np.arange(segments) * period
    velocity = (tracks[1:] - tracks[:-1]) / period                                   # (T, N, 2)
    robot = position[None, None, :] + candidates[:, None, :] * starts[None, :, None]  # (S, T, 2)
    offset = robot[:, :, None, :] - tracks[None, :-1]                                 # (S, T, N, 2)
    relative = candidates[:, None, None, :] - velocity[None]                          # (S, T, N, 2)
    a = (relative ** 2).sum(-1)
    b = (offset * relative).sum(-1)
    c = (offset ** 2).sum(-1) - reach[None, None, :] ** 2
    disc = b * b - a * c
    with np.errstate(divide="ignore", invalid="ignore"):
        root = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
    hits = (disc >= 0.0) & (b < 0.0) & (a > 1e-12) & (root <= period)
    times = np.where(hits, np.maximum(root, 0.0), np.inf)
    times = np.where(c <= 0.0, np.where(b < 0.0, 0.0, np.inf), times)
    return (times + starts[None, :, None]).min(axis=(1, 2))


class PrivilegedVO(VOPlanner):
    """``vo`` whose people's contact times come from their rolled tracks (module docstring)."""

    name = "vo-privileged"
    privileged = True
    """Needs the episode's future: runs only in process, never as a service."""

    def __init__(self, config=None, **overrides):
        super().__init__(config, **overrides)
        self._tracks: np.ndarray | None = None
        self._track_dt = 0.0

    @property
    def foresight(self) -> float:
        """s: how far past a view's time the tracks must reach (the contact horizon)."""
        return self.config.horizon

    def foresee(self, tracks: np.ndarray | None, dt: float) -> None:
        """The crowd's states (T, M, 5) at every tick of the coming episode and ``foresight`` beyond
        (rows x, y, radius, vx, vy; tick k at ``k dt`` s), or None for none."""
        self._tracks = None if tracks is None else np.asarray(tracks, dtype=float)
        self._track_dt = float(dt)

    def _ahead(self, view: WorldView) -> np.ndarray | None:
        """(T + 1, M, 2) the people's tracks from the view's tick over the horizon, or None when the
        view does not match the rolled crowd (then ``vo``'s straight lines are used)."""
        tracks = self._tracks
        if tracks is None:
            return None
        tick = int(round(float(view.time) / self._track_dt))
        pedestrians = np.asarray(view.pedestrians, dtype=float).reshape(-1, 5)
        if tick + 1 >= len(tracks) or len(pedestrians) != tracks.shape[1]:
            return None
        if not np.allclose(pedestrians[:, :2], tracks[tick, :, :2], atol=1e-6):
            return None
        steps = int(np.ceil(self.config.horizon / self._track_dt))
        return tracks[tick:tick + steps + 1, :, :2]

    def personal_space_times(self, position, candidates, view, reach):
        ahead = self._ahead(view)
        if ahead is None:
            return super().personal_space_times(position, candidates, view, reach)
        radii = np.asarray(view.pedestrians, dtype=float).reshape(-1, 5)[:, 2]
        return track_contact_times(position, candidates, ahead, self._track_dt, reach + radii)

    def time_to_collision(self, position, candidates, view):
        ahead = self._ahead(view)
        if ahead is None:
            return super().time_to_collision(position, candidates, view)
        pedestrians = np.asarray(view.pedestrians, dtype=float).reshape(-1, 5)
        ttc = super().time_to_collision(position, candidates, replace(view, pedestrians=np.zeros((0, 5))))
        present = pedestrians[:, 2] > 0.0
        if not present.any():
            return ttc
        standing = np.hypot(pedestrians[:, 3], pedestrians[:, 4]) < self.config.standing_speed
        reach = ROBOT_RADIUS + np.where(standing, self.config.standing_margin, self.config.margin) + pedestrians[:, 2]
        people = track_contact_times(position, candidates, ahead[:, present], self._track_dt, reach[present])
        return np.minimum(ttc, people)
