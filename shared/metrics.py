"""Per-episode metrics and their summary over a planner's episodes (the evaluation contract of ARCHITECTURE.md).

Distances are edge to edge: robot disc (radius 0.225 m) to the other disc, clamped at 0 (touching
or overlapping). Time-weighted quantities use each sample's interval to the next sample. The
metrics follow Francis et al. 2023, "Principles and Guidelines for Evaluating Social Robot
Navigation Algorithms": outcome, time to goal, path length, SPL, distances to people and
obstacles, personal-space time, minimum time-to-collision and jerk.
"""

from __future__ import annotations

import math
from typing import Any, Iterable

import numpy as np

from shared.outcomes import Outcome
from shared.planning import ROBOT_RADIUS
from shared.scenarios import GOAL_TOLERANCE

PERSONAL_SPACE = 0.5
EPISODE_KEYS = ("outcome", "time", "path_length", "min_pedestrian_distance", "min_obstacle_distance",
                "personal_space_time", "jerk")
EXTRA_KEYS = ("spl", "mean_pedestrian_distance", "min_time_to_collision")
_MEAN_KEYS = ("path_length", "min_pedestrian_distance", "min_obstacle_distance", "personal_space_time", "jerk")
HUMAN_KEYS = ("displacement_mean", "displacement_final", "human_path_ratio", "human_time_ratio")
"""The metrics of an episode in a real person's place (:func:`human_metrics`), averaged in the summary
beside ``collision_by_robot_rate`` and ``collision_by_pedestrian_rate``."""


def _tracks(tracks, steps: int) -> np.ndarray:
    """(T, K, 5) float array from an array or a list of per-step (K, 5) arrays."""
    if tracks is None:
        return np.zeros((steps, 0, 5))
    if isinstance(tracks, np.ndarray):
        array = tracks.astype(float, copy=False)
    else:
        rows = list(tracks)
        array = (np.stack([np.asarray(r, dtype=float).reshape(-1, 5) for r in rows])
                 if rows else np.zeros((0, 0, 5)))
    if array.size == 0:
        return np.zeros((steps, 0, 5))
    if array.ndim != 3 or array.shape[0] != steps or array.shape[2] != 5:
        raise ValueError(f"expected tracks of shape ({steps}, K, 5), got {array.shape}")
    return array


def _edge_gaps(robot_xy: np.ndarray, discs: np.ndarray) -> np.ndarray:
    """(T, K) robot-disc edge-to-edge gaps (negative when overlapping; inf for a row of radius 0,
    a disc not in the scene)."""
    delta = discs[:, :, :2] - robot_xy[:, None, :]
    gaps = np.hypot(delta[..., 0], delta[..., 1]) - discs[:, :, 2] - ROBOT_RADIUS
    return np.where(discs[:, :, 2] > 0.0, gaps, np.inf)


def _mean_jerk(times: np.ndarray, xy: np.ndarray) -> float:
    """Mean |d^3 p / dt^3| (m/s^3) by finite differences on the (possibly uneven) samples."""
    if len(times) < 4:
        return 0.0
    t, p = times, xy
    for _ in range(3):
        dt = np.diff(t)
        keep = dt > 0.0
        p = np.diff(p, axis=0)[keep] / dt[keep, None]
        t = 0.5 * (t[1:] + t[:-1])[keep]
        if len(t) == 0:
            return 0.0
    return float(np.mean(np.hypot(p[:, 0], p[:, 1])))


def _spl(success: bool, start, goal, path_length: float) -> float:
    """Success weighted by path length, s * l / max(l, p), with l the straight start-goal distance
    minus the goal tolerance (the shortest path that ends within the tolerance, ignoring obstacles)."""
    if not success:
        return 0.0
    shortest = max(0.0, math.dist(start, goal) - GOAL_TOLERANCE)
    longest = max(shortest, path_length)
    return shortest / longest if longest > 0.0 else 1.0


def _min_time_to_collision(times: np.ndarray, xy: np.ndarray, discs: np.ndarray) -> float | None:
    """Smallest constant-velocity time (s) until the robot disc touches one of ``discs`` (T, K, 5).

    At each sample but the last the robot moves at its velocity over the next interval (forward
    difference of the positions) and every disc at its own (vx, vy); 0 when already touching; None
    when no pair is ever on a collision course.
    """
    if len(times) < 2 or discs.shape[1] == 0:
        return None
    dt = np.diff(times)
    keep = dt > 0.0
    if not keep.any():
        return None
    robot_v = np.diff(xy, axis=0)[keep] / dt[keep, None]
    rel_p = discs[:-1][keep, :, :2] - xy[:-1][keep, None, :]
    rel_v = discs[:-1][keep, :, 3:5] - robot_v[:, None, :]
    reach = discs[:-1][keep, :, 2] + ROBOT_RADIUS
    a = (rel_v ** 2).sum(axis=-1)
    b = 2.0 * (rel_p * rel_v).sum(axis=-1)
    c = (rel_p ** 2).sum(axis=-1) - reach ** 2
    disc = b * b - 4.0 * a * c
    ttc = np.full(a.shape, np.inf)
    there = discs[:-1][keep, :, 2] > 0.0
    ttc[(c <= 0.0) & there] = 0.0
    course = (c > 0.0) & (a > 0.0) & (b < 0.0) & (disc >= 0.0) & there
    ttc[course] = (-b[course] - np.sqrt(disc[course])) / (2.0 * a[course])
    best = float(ttc.min())
    return best if math.isfinite(best) else None


def episode_metrics(times, robot_xy, pedestrians, obstacles, outcome: Outcome | str, goal) -> dict[str, Any]:
    """The per-episode metrics from sampled tracks.

    times (T,) s; robot_xy (T, 2) (extra columns are ignored); pedestrians (T, M, 5) or a list of
    (M, 5); obstacles (T, N, 5) or a list; outcome; goal (2,). ``time`` is the episode's end, and
    on success the first sample within the goal tolerance (the time to goal); ``min_*_distance``
    is None when there is nothing of that kind. ``spl`` uses the first sample as the start (see
    :func:`_spl`); ``mean_pedestrian_distance`` is the mean over samples of the nearest
    pedestrian's gap over the samples with one in the scene (None without pedestrians; a row of
    radius 0 is one not in the scene and counts nowhere); ``min_time_to_collision`` covers
    pedestrians and obstacles that move at some sample (see :func:`_min_time_to_collision`).
    """
    times = np.asarray(times, dtype=float).reshape(-1)
    steps = len(times)
    if steps == 0:
        raise ValueError("an episode needs at least one sample")
    xy = np.asarray(robot_xy, dtype=float).reshape(steps, -1)[:, :2]
    peds = _tracks(pedestrians, steps)
    obs = _tracks(obstacles, steps)
    intervals = np.append(np.diff(times), 0.0)

    min_ped = min_obs = mean_ped = None
    personal = 0.0
    if peds.shape[1] and (peds[..., 2] > 0.0).any():
        gaps = _edge_gaps(xy, peds)
        nearest = gaps.min(axis=1)
        seen = np.isfinite(nearest)
        min_ped = max(0.0, float(nearest[seen].min()))
        mean_ped = float(np.maximum(nearest[seen], 0.0).mean())
        inside = (gaps < PERSONAL_SPACE).any(axis=1)
        personal = float(intervals[inside].sum())
    if obs.shape[1]:
        min_obs = max(0.0, float(_edge_gaps(xy, obs).min()))

    outcome = Outcome(outcome)
    end = times[-1]
    if outcome is Outcome.SUCCESS:
        at_goal = np.flatnonzero(np.hypot(*(xy - np.asarray(goal, dtype=float)[:2]).T) <= GOAL_TOLERANCE + 1e-9)
        if len(at_goal):
            end = times[at_goal[0]]
    steps_xy = np.diff(xy, axis=0)
    path_length = float(np.hypot(steps_xy[:, 0], steps_xy[:, 1]).sum()) if steps > 1 else 0.0
    moving = np.hypot(obs[..., 3], obs[..., 4]).max(axis=0) > 0.0 if obs.shape[1] else np.zeros(0, bool)
    return {
        "outcome": outcome.value,
        "time": float(end - times[0]),
        "path_length": path_length,
        "min_pedestrian_distance": min_ped,
        "min_obstacle_distance": min_obs,
        "personal_space_time": personal,
        "jerk": _mean_jerk(times, xy),
        "spl": _spl(outcome is Outcome.SUCCESS, xy[0], np.asarray(goal, dtype=float)[:2], path_length),
        "mean_pedestrian_distance": mean_ped,
        "min_time_to_collision": _min_time_to_collision(times, xy, np.concatenate((peds, obs[:, moving]), axis=1)),
    }


def _mean(values: Iterable[Any]) -> float | None:
    kept = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    return float(np.mean(kept)) if kept else None


def summarize(episodes: list[dict], planner: str) -> dict[str, dict[str, Any]]:
    """``{planner: {...}}``, the summary entry, over the episodes of that planner.

    Episodes carrying a ``planner`` field for another planner are left out. Rates are fractions
    of the episodes; ``mean_time`` is over successes only; ``mean_<metric>`` averages the other
    metrics over the episodes that have them (None when none does).
    """
    mine = [e for e in episodes if e.get("planner", planner) == planner]
    count = len(mine)
    outcomes = [Outcome(e["outcome"]) for e in mine]

    def rate(kind: Outcome) -> float:
        return sum(o is kind for o in outcomes) / count if count else 0.0

    summary: dict[str, Any] = {
        "episodes": count,
        "success_rate": rate(Outcome.SUCCESS),
        "collision_rate": rate(Outcome.COLLISION),
        "timeout_rate": rate(Outcome.TIMEOUT),
        "mean_time": _mean(e.get("time") for e, o in zip(mine, outcomes) if o is Outcome.SUCCESS),
    }
    for key in _MEAN_KEYS:
        summary[f"mean_{key}"] = _mean(e.get(key) for e in mine)
    if any("displacement_mean" in e for e in mine):
        for key in HUMAN_KEYS:
            summary[f"mean_{key}"] = _mean(e.get(key) for e in mine)
        for who in ("robot", "pedestrian"):
            summary[f"collision_by_{who}_rate"] = sum(e.get("collision_by") == who for e in mine) / count
    return {planner: summary}


STANDING_SPEED = 0.05
"""m/s: a robot slower than this at a collision was standing."""


def collision_by(robot: np.ndarray, pedestrian: np.ndarray) -> str:
    """Who walked into whom at a collision with a pedestrian: ``pedestrian`` when the robot
    (x, y, theta, vx, vy, ...) was standing or moving away from the pedestrian (x, y, ...), so a
    replayed person who cannot react walked into it; ``robot`` otherwise."""
    velocity = np.asarray(robot[3:5], dtype=float)
    towards = np.asarray(pedestrian[:2], dtype=float) - np.asarray(robot[:2], dtype=float)
    if np.hypot(*velocity) < STANDING_SPEED or float(velocity @ towards) <= 0.0:
        return "pedestrian"
    return "robot"


def collision_cause(collided_with: str | None, robot: np.ndarray, pedestrians: np.ndarray) -> str | None:
    """:func:`collision_by` for the sim's ``collided_with`` label (``pedestrian:j``, ``obstacle:i``,
    ``wall``) at the episode's last state (robot (6,), pedestrians (M, 5)); ``robot`` for anything
    but a pedestrian, None without a collision."""
    if not collided_with:
        return None
    kind, _, index = collided_with.partition(":")
    return collision_by(robot, pedestrians[int(index)]) if kind == "pedestrian" else "robot"


def human_metrics(times, robot_xy, reference, outcome: Outcome | str, time: float, path_length: float
                  ) -> dict[str, float | None]:
    """The episode against the person whose place the robot took (``reference`` (K, 3) t, x, y):
    ``displacement_mean`` the mean distance (m) from the person at the same time over the samples
    up to the person's end (after its end, from its last point), ``displacement_final`` the
    distance at the person's end (the robot's last sample if the episode ended earlier),
    ``human_path_ratio`` the path length over the person's, ``human_time_ratio`` the time to goal
    over the person's (None unless the robot reached the goal)."""
    times = np.asarray(times, dtype=float).reshape(-1)
    xy = np.asarray(robot_xy, dtype=float).reshape(len(times), -1)[:, :2]
    reference = np.asarray(reference, dtype=float).reshape(-1, 3)
    start, end = reference[0, 0], reference[-1, 0]
    person = np.stack([np.interp(times, reference[:, 0], reference[:, 1]),
                       np.interp(times, reference[:, 0], reference[:, 2])], axis=1)
    distance = np.hypot(*(xy - person).T)
    within = times <= end + 1e-9
    final = int(np.flatnonzero(within)[-1]) if within.any() else 0
    human_length = float(np.hypot(*np.diff(reference[:, 1:], axis=0).T).sum())
    return {"displacement_mean": float(distance[within].mean()) if within.any() else float(distance[0]),
            "displacement_final": float(np.hypot(*(xy[final] - reference[-1, 1:]))),
            "human_path_ratio": path_length / human_length if human_length > 0 else None,
            "human_time_ratio": float(time / (end - start)) if Outcome(outcome) is Outcome.SUCCESS and end > start
            else None}
