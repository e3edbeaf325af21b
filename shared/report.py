"""The comparison of planners across ``socnav evaluate`` results files: one row per planner.

Pure computation (no files written, no plots), used by ``socnav report``. Rates carry 95 % Wilson
score intervals; means carry 95 % percentile-bootstrap intervals (seeded; None below two values). The metrics are
the per-episode ones of :mod:`shared.metrics`; time to goal and path length are over successful
episodes, the distances over the episodes that have them, SPL over all episodes.

The same planner may appear in several results files when their scenes are disjoint (a suite
evaluated in parts): its episodes are merged. The same (planner, scenario) twice is an error
naming both files. The gap to the expert pairs each planner's episodes with the expert's
(``sfm``) on the scenes both ran.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

from shared.errors import SocnavError
from shared.outcomes import Outcome

EXPERT = "sfm"
CONFIDENCE = 0.95
BOOTSTRAP_RESAMPLES = 4000
BOOTSTRAP_SEED = 0
REQUIRED_EPISODE_FIELDS = ("scenario", "planner", "outcome", "time", "path_length", "min_pedestrian_distance",
                           "min_obstacle_distance", "personal_space_time", "jerk")
MEAN_METRICS = (
    ("time_to_goal", "time", True),
    ("path_length", "path_length", True),
    ("spl", "spl", False),
    ("min_pedestrian_distance", "min_pedestrian_distance", False),
    ("mean_pedestrian_distance", "mean_pedestrian_distance", False),
    ("min_obstacle_distance", "min_obstacle_distance", False),
    ("personal_space_time", "personal_space_time", False),
    ("min_time_to_collision", "min_time_to_collision", False),
    ("jerk", "jerk", False),
)
"""(column, episode field, over successes only) of every averaged metric."""
HUMAN_METRICS = (
    ("displacement_mean", "displacement_mean", False),
    ("displacement_final", "displacement_final", False),
    ("human_path_ratio", "human_path_ratio", False),
    ("human_time_ratio", "human_time_ratio", True),
)
"""The same for episodes in a real person's place (``socnav scenarios from-dataset``), beside the
collision rate split by ``collision_by`` (``robot_collision_rate``, ``pedestrian_collision_rate``)."""


class ResultsError(SocnavError, ValueError):
    """A results file is missing or malformed; the message names the file and the field."""


@dataclass(frozen=True)
class Estimate:
    """A value with its 95 % interval (low/high None when the interval is undefined) and sample size."""

    value: float | None
    low: float | None
    high: float | None
    n: int


def wilson(successes: int, trials: int, confidence: float = CONFIDENCE) -> Estimate:
    """The fraction successes / trials with its Wilson score interval (scipy's binomtest)."""
    if trials <= 0:
        return Estimate(None, None, None, 0)
    interval = stats.binomtest(successes, trials).proportion_ci(confidence_level=confidence, method="wilson")
    return Estimate(successes / trials, float(interval.low), float(interval.high), trials)


def mean_interval(values: Iterable[Any], confidence: float = CONFIDENCE, seed: int = BOOTSTRAP_SEED) -> Estimate:
    """The mean of the finite values with its percentile-bootstrap interval (None bounds below two
    values). Percentiles of resampled means stay inside the data's range, so a bounded metric
    (SPL, a distance) keeps a meaningful interval; the seeded generator makes it reproducible."""
    kept = np.array([float(v) for v in values if v is not None and math.isfinite(float(v))])
    if not len(kept):
        return Estimate(None, None, None, 0)
    mean = float(kept.mean())
    if len(kept) < 2:
        return Estimate(mean, None, None, 1)
    rng = np.random.default_rng(seed)
    means = kept[rng.integers(0, len(kept), size=(BOOTSTRAP_RESAMPLES, len(kept)))].mean(axis=1)
    tail = 50.0 * (1.0 - confidence)
    low, high = np.percentile(means, (tail, 100.0 - tail))
    return Estimate(mean, float(low), float(high), len(kept))


def _check_episode(path: Path, index: int, episode: Any) -> None:
    where = f"{path}: episodes[{index}]"
    if not isinstance(episode, dict):
        raise ResultsError(f"{where}: not an object")
    for name in REQUIRED_EPISODE_FIELDS:
        if name not in episode:
            raise ResultsError(f"{where}.{name}: missing")
    try:
        Outcome(episode["outcome"])
    except ValueError:
        raise ResultsError(f"{where}.outcome: {episode['outcome']!r} is not one of "
                           f"{', '.join(o.value for o in Outcome)}") from None
    drivers = episode.get("drivers")
    if drivers is not None and not (isinstance(drivers, dict)
                                    and all(isinstance(t, int) and t >= 0 for t in drivers.values())):
        raise ResultsError(f"{where}.drivers: expected {{source: ticks}}")
    fallback = episode.get("fallback", EXPERT)
    if not isinstance(fallback, str):
        raise ResultsError(f"{where}.fallback: expected the name of the fallback expert, got {fallback!r}")


def load_results(path: str | Path) -> list[dict]:
    """The episodes of one ``socnav evaluate`` results file, checked; ResultsError names the field."""
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ResultsError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ResultsError(f"{path}: not a JSON results file ({exc})") from None
    if not isinstance(data, dict) or "episodes" not in data:
        raise ResultsError(f"{path}: episodes: missing (not a socnav evaluate results file)")
    episodes = data["episodes"]
    if not isinstance(episodes, list):
        raise ResultsError(f"{path}: episodes: expected a list")
    if not episodes:
        raise ResultsError(f"{path}: episodes: empty")
    for index, episode in enumerate(episodes):
        _check_episode(path, index, episode)
    return episodes


def gather(paths: Iterable[str | Path]) -> dict[str, dict[str, dict]]:
    """``{planner: {scenario: episode}}`` over the results files, in first-seen order.

    A planner's episodes from several files are merged; one (planner, scenario) twice is an error
    naming both files (or the one file).
    """
    by_planner: dict[str, dict[str, dict]] = {}
    origin: dict[tuple[str, str], Path] = {}
    for path in paths:
        path = Path(path)
        for episode in load_results(path):
            key = (str(episode["planner"]), str(episode["scenario"]))
            if key in origin:
                raise ResultsError(f"{origin[key]} and {path}: planner {key[0]!r} ran scenario {key[1]!r} in both "
                                   f"(the same planner in several files needs disjoint scenes)"
                                   if origin[key] != path else
                                   f"{path}: planner {key[0]!r} ran scenario {key[1]!r} twice")
            origin[key] = path
            by_planner.setdefault(key[0], {})[key[1]] = episode
    return by_planner


def _drivers(episodes: list[dict]) -> dict[str, int]:
    counts: dict[str, int] = {}
    for episode in episodes:
        for source, ticks in (episode.get("drivers") or {}).items():
            counts[source] = counts.get(source, 0) + int(ticks)
    return counts


def paired_gap(mine: dict[str, dict], expert: dict[str, dict]) -> dict[str, Any]:
    """This planner minus the expert on the scenes both ran: success-rate difference and the mean
    time-to-goal difference (s, bootstrap interval) over the scenes both succeeded."""
    shared_scenes = [s for s in mine if s in expert]
    succeeded = [[Outcome(e[s]["outcome"]) is Outcome.SUCCESS for s in shared_scenes] for e in (mine, expert)]
    both = [s for s, a, b in zip(shared_scenes, *succeeded) if a and b]
    n = len(shared_scenes)
    return {
        "paired_scenes": n,
        "success_rate_difference": (sum(succeeded[0]) - sum(succeeded[1])) / n if n else None,
        "time_difference": mean_interval(float(mine[s]["time"]) - float(expert[s]["time"]) for s in both),
    }


def planner_row(name: str, episodes_by_scene: dict[str, dict], expert: dict[str, dict] | None) -> dict[str, Any]:
    """One planner's figures: counts, rates with Wilson intervals, metric means with bootstrap intervals,
    drivers and the expert share of ticks, and the paired gap to the expert when there is one."""
    episodes = list(episodes_by_scene.values())
    outcomes = [Outcome(e["outcome"]) for e in episodes]
    row: dict[str, Any] = {"planner": name, "episodes": len(episodes)}
    for kind in Outcome:
        row[f"{kind.value}_rate"] = wilson(sum(o is kind for o in outcomes), len(episodes))
    for column, field, successes_only in MEAN_METRICS:
        row[column] = mean_interval(e.get(field) for e, o in zip(episodes, outcomes)
                                    if o is Outcome.SUCCESS or not successes_only)
    if any("displacement_mean" in e for e in episodes):
        for column, field, successes_only in HUMAN_METRICS:
            row[column] = mean_interval(e.get(field) for e, o in zip(episodes, outcomes)
                                        if o is Outcome.SUCCESS or not successes_only)
        for who in ("robot", "pedestrian"):
            row[f"{who}_collision_rate"] = wilson(sum(e.get("collision_by") == who for e in episodes), len(episodes))
    drivers = _drivers(episodes)
    row["drivers"] = drivers
    total = sum(drivers.values())
    expert_ticks = sum(int((e.get("drivers") or {}).get(e.get("fallback", EXPERT), 0)) for e in episodes)
    row["expert_share"] = expert_ticks / total if total else None
    row["gap"] = paired_gap(episodes_by_scene, expert) if expert is not None and name != EXPERT else None
    return row


def compare(by_planner: dict[str, dict[str, dict]]) -> list[dict[str, Any]]:
    """The comparison table: one :func:`planner_row` per planner of :func:`gather`'s result."""
    expert = by_planner.get(EXPERT)
    return [planner_row(name, scenes, expert) for name, scenes in by_planner.items()]
