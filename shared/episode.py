"""One episode's record: tick timing, the samples of every tick, metrics, and the files an
episode writes (trajectory.npz, metrics.json, trajectory.png).

The in-process runner and the sim node both record through :class:`EpisodeRecorder`, so they
record and score episodes the same way.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path as FilePath
from typing import Any

import numpy as np

from shared.metrics import episode_metrics
from shared.outcomes import Outcome
from shared.planning import ROBOT_RADIUS
from shared.scenarios import Scenario

DEFAULT_DT = 0.05
"""s: the tick period (control at 20 Hz) unless a command says otherwise."""


def stamp_of(k: int, dt: float) -> float:
    """Sim time of tick k, as the simulator core computes it (``tick * dt``)."""
    return k * dt


@dataclass
class EpisodeResult:
    """One episode's record. T samples (state_0 ... state_end); arrays are float64.

    times (T,); robot (T, 6) x, y, theta, vx, vy, omega; pedestrians (T, M, 5); obstacles
    (T, N, 5); commands (T, 3) the base-frame command sent at each state and twists (T, 3) the
    planner's world-frame twist (the last row of both is NaN: no command follows the last state).
    """

    scenario: str
    outcome: Outcome
    metrics: dict[str, Any]
    times: np.ndarray
    robot: np.ndarray
    pedestrians: np.ndarray
    obstacles: np.ndarray
    commands: np.ndarray
    twists: np.ndarray
    collided_with: str | None = None
    rejected_commands: int = 0
    info: dict[str, Any] = field(default_factory=dict)


class EpisodeRecorder:
    """Collects one episode's samples (state_k and the command sent at it) into an EpisodeResult.

    Shared by the in-process runner and the sim node, so both record and score episodes the same
    way. ``capacity`` bounds the number of samples (the runner's tick limit + 1).
    """

    def __init__(self, scenario: Scenario, capacity: int):
        m, n = len(scenario.pedestrians), len(scenario.obstacles)
        self.scenario = scenario
        self.count = 0
        self._times = np.empty(capacity)
        self._robot = np.empty((capacity, 6))
        self._peds = np.empty((capacity, m, 5))
        self._obs = np.empty((capacity, n, 5))
        self._commands = np.full((capacity, 3), np.nan)
        self._twists = np.full((capacity, 3), np.nan)

    @property
    def capacity(self) -> int:
        return len(self._times)

    def add(self, view) -> int:
        """Record state_k from a WorldView; returns k. Grows the buffers when full."""
        k = self.count
        if k >= self.capacity:
            self._grow()
        self._times[k], self._robot[k] = view.time, view.robot
        self._peds[k], self._obs[k] = view.pedestrians, view.obstacles
        self.count = k + 1
        return k

    def command(self, k: int, command, twist) -> None:
        """The base-frame command and world-frame twist sent at state_k."""
        self._commands[k] = command
        self._twists[k] = twist

    def _grow(self) -> None:
        extra = max(16, self.capacity)
        self._times = np.concatenate((self._times, np.empty(extra)))
        for name in ("_robot", "_peds", "_obs"):
            array = getattr(self, name)
            setattr(self, name, np.concatenate((array, np.empty((extra, *array.shape[1:])))))
        for name in ("_commands", "_twists"):
            setattr(self, name, np.concatenate((getattr(self, name), np.full((extra, 3), np.nan))))

    def result(self, outcome: Outcome, collided_with: str | None = None, rejected_commands: int = 0,
               info: dict[str, Any] | None = None) -> EpisodeResult:
        """The record so far with its metrics (shared.metrics.episode_metrics)."""
        steps = self.count
        goal = np.asarray(self.scenario.robot.goal, dtype=float)
        metrics = episode_metrics(self._times[:steps], self._robot[:steps, :2], self._peds[:steps],
                                  self._obs[:steps], outcome, goal)
        return EpisodeResult(scenario=self.scenario.name, outcome=outcome, metrics=metrics,
                             times=self._times[:steps].copy(), robot=self._robot[:steps].copy(),
                             pedestrians=self._peds[:steps].copy(), obstacles=self._obs[:steps].copy(),
                             commands=self._commands[:steps].copy(), twists=self._twists[:steps].copy(),
                             collided_with=collided_with, rejected_commands=rejected_commands,
                             info=dict(info or {}))


def tick_limit(scenario: Scenario, dt: float) -> int:
    """The last tick index an episode may reach (a guard beyond the simulator's own timeout)."""
    return int(math.ceil(scenario.time_limit / dt)) + 2


def write_episode(result: EpisodeResult, scenario: Scenario, out_dir, planner: str,
                  extra: dict[str, Any] | None = None, plot: bool = True) -> dict[str, Any]:
    """Write trajectory.npz, metrics.json and (optionally) trajectory.png into ``out_dir``.

    metrics.json holds the per-episode metric fields plus scenario, planner, outcome, ticks and
    ``extra``; the same dict is returned.
    """
    out = FilePath(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    np.savez(out / "trajectory.npz", times=result.times, robot=result.robot, pedestrians=result.pedestrians,
             obstacles=result.obstacles, commands=result.commands, twists=result.twists)
    metrics = {"scenario": result.scenario, "planner": planner, **result.metrics,
               "outcome": result.outcome.value, "ticks": int(len(result.times)) - 1,
               "collided_with": result.collided_with, "rejected_commands": result.rejected_commands,
               **(extra or {})}
    tmp = out / "metrics.json.tmp"
    tmp.write_text(json.dumps(metrics, indent=1) + "\n", encoding="utf-8")
    tmp.replace(out / "metrics.json")
    if plot:
        plot_episode(result, scenario, out / "trajectory.png")
    return metrics


def plot_episode(result: EpisodeResult, scenario: Scenario, out_png) -> None:
    """Draw an episode: room, obstacles (with moving ones' tracks), pedestrians' tracks, the robot's
    track coloured by time (colour bar), start and goal, and the outcome in the title."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection
    from matplotlib.patches import Circle, Rectangle

    room = scenario.room
    fig, ax = plt.subplots(figsize=(5.5, 8.0))
    ax.add_patch(Rectangle((room.x_min, room.y_min), room.x_max - room.x_min, room.y_max - room.y_min,
                           fill=False, lw=2.0, ec="black"))
    for i, spec in enumerate(scenario.obstacles):
        track = result.obstacles[:, i, :2]
        if spec.moving:
            ax.plot(track[:, 0], track[:, 1], ls=":", c="dimgray", lw=1.0)
            ax.add_patch(Circle(tuple(spec.center), spec.radius, fc="none", ec="dimgray", ls="--"))
        ax.add_patch(Circle(tuple(track[-1]), spec.radius, fc="gray", ec="black", alpha=0.8))
    for j in range(result.pedestrians.shape[1]):
        track = result.pedestrians[:, j, :2]
        line, = ax.plot(track[:, 0], track[:, 1], lw=1.0, alpha=0.8)
        ax.plot(*track[0], marker="x", ms=5, c=line.get_color(), ls="none")
        ax.add_patch(Circle(tuple(track[-1]), result.pedestrians[-1, j, 2], fc=line.get_color(), alpha=0.4))
    xy = result.robot[:, :2]
    if len(xy) > 1:
        segments = np.stack([xy[:-1], xy[1:]], axis=1)
        lines = LineCollection(segments, cmap="viridis", lw=2.5)
        lines.set_array(result.times[:-1])
        ax.add_collection(lines)
        fig.colorbar(lines, ax=ax, label="time (s)", shrink=0.7)
    ax.add_patch(Circle(tuple(xy[-1]), ROBOT_RADIUS, fc="none", ec="tab:blue"))
    ax.plot(*scenario.robot.start, marker="o", ms=9, c="tab:green", ls="none", label="start")
    ax.plot(*scenario.robot.goal, marker="*", ms=14, c="tab:red", ls="none", label="goal")
    detail = f" ({result.collided_with})" if result.collided_with else ""
    ax.set_title(f"{result.scenario}: {result.outcome.value}{detail} at {result.metrics['time']:.2f} s")
    ax.set_xlim(room.x_min - 0.3, room.x_max + 0.3)
    ax.set_ylim(room.y_min - 0.3, room.y_max + 0.3)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
