"""One episode's record: tick timing, the samples of every tick, metrics, and the files an
episode writes (trajectory.npz, metrics.json, trajectory.png, and trajectory.gif on request).

The in-process runner and the sim node both record through :class:`EpisodeRecorder`, so they
record and score episodes the same way. Who drove each tick (``sources``) and the global paths
(``paths``, kept from the tick each was planned) are recorded by whoever sees them: the
in-process runner, or ``socnav demo`` from its recording; the sim node sees neither.
"""

from __future__ import annotations

import json
import math
import tempfile
from dataclasses import dataclass, field
from pathlib import Path as FilePath
from typing import Any

import numpy as np

from shared.errors import ConfigError
from shared.metrics import collision_cause, episode_metrics, human_metrics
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
    sources: np.ndarray | None = None
    source_names: tuple[str, ...] = ()
    fallback_source: str | None = None
    path_ticks: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    paths: tuple[np.ndarray, ...] = ()
    path_sigmas: tuple[np.ndarray, ...] = ()

    def fallback_ticks(self) -> np.ndarray:
        """Sample indices where the fallback drove (empty without sources or a fallback)."""
        if self.sources is None or self.fallback_source not in self.source_names:
            return np.zeros(0, dtype=np.int64)
        return np.flatnonzero(self.sources == self.source_names.index(self.fallback_source))

    def path_at(self, k: int) -> int | None:
        """Index into ``paths`` of the path in use at sample k (None before the first)."""
        index = int(np.searchsorted(self.path_ticks, k, side="right")) - 1
        return index if index >= 0 else None


class EpisodeRecorder:
    """Collects one episode's samples (state_k and the command sent at it) into an EpisodeResult.

    Shared by the in-process runner and the sim node, so both record and score episodes the same
    way. ``capacity`` is the number of samples expected (the runner's tick limit + 1); the buffers
    grow past it. With ``spill`` (the sim node, which may run for hours) at most two chunks of
    ``SPILL_CHUNK`` ticks stay in memory: older ones go to an anonymous temporary file, read back
    only by :meth:`result`, so the service's memory does not grow with the episode's length.
    """

    SPILL_CHUNK = 1024

    def __init__(self, scenario: Scenario, capacity: int, spill: bool = False):
        m, n = len(scenario.pedestrians), len(scenario.obstacles)
        self.scenario = scenario
        self.count = 0
        self._base = 0  # the tick held in row 0 of the buffers (> 0 once chunks were spilled)
        self._spill = spill
        self._spilled: dict[str, Any] = {}
        rows = 2 * self.SPILL_CHUNK if spill else capacity
        self._arrays = {"times": np.empty(rows), "robot": np.empty((rows, 6)), "peds": np.empty((rows, m, 5)),
                        "obs": np.empty((rows, n, 5)), "commands": np.full((rows, 3), np.nan),
                        "twists": np.full((rows, 3), np.nan), "sources": np.full(rows, -1, dtype=np.int64)}
        self._source_names: dict[str, int] = {}
        self._paths: list[tuple[int, np.ndarray, np.ndarray]] = []

    @property
    def capacity(self) -> int:
        return self._base + len(self._arrays["times"])

    def _row(self, k: int) -> int:
        row = k - self._base
        if row < 0:
            raise IndexError(f"tick {k} was already spilled to disk (ticks from {self._base} are in memory)")
        return row

    def add(self, view, pedestrians=None) -> int:
        """Record state_k from a WorldView; returns k. Grows (or spills) the buffers when full.
        ``pedestrians`` (M, 5), every row of the scenario's pedestrians (radius 0 for one not in the
        scene), replaces the view's, which holds only those in it."""
        k = self.count
        if k >= self.capacity:
            self._spill_chunk() if self._spill else self._grow()
        row, arrays = k - self._base, self._arrays
        arrays["times"][row], arrays["robot"][row] = view.time, view.robot
        arrays["peds"][row] = view.pedestrians if pedestrians is None else pedestrians
        arrays["obs"][row] = view.obstacles
        self.count = k + 1
        return k

    def command(self, k: int, command, twist) -> None:
        """The base-frame command and world-frame twist sent at state_k."""
        row = self._row(k)
        self._arrays["commands"][row] = command
        self._arrays["twists"][row] = twist

    def source(self, k: int, name: str) -> None:
        """Who drove at state_k (a guarded planner's ``last_source``)."""
        self._arrays["sources"][self._row(k)] = self._source_names.setdefault(name, len(self._source_names))

    def path(self, k: int, points, sigmas) -> None:
        """The global path in use from state_k on; kept only when it differs from the last one."""
        points, sigmas = np.array(points, dtype=float), np.array(sigmas, dtype=float)
        if self._paths:
            _, last_points, last_sigmas = self._paths[-1]
            if np.array_equal(points, last_points) and np.array_equal(sigmas, last_sigmas):
                return
        self._paths.append((k, points, sigmas))

    def _grow(self) -> None:
        extra = max(16, len(self._arrays["times"]))
        for name, array in self._arrays.items():
            fill = np.full((extra, *array.shape[1:]), -1 if name == "sources" else np.nan, dtype=array.dtype)
            self._arrays[name] = np.concatenate((array, fill))

    def _spill_chunk(self) -> None:
        """Write the older of the two chunks in memory to the spill file and move the newer down."""
        chunk = self.SPILL_CHUNK
        for name, array in self._arrays.items():
            if name not in self._spilled:
                self._spilled[name] = tempfile.TemporaryFile(prefix=f"socnav-episode-{name}-")
            self._spilled[name].write(np.ascontiguousarray(array[:chunk]).tobytes())
            array[:chunk] = array[chunk:]
            array[chunk:] = -1 if name == "sources" else np.nan
        self._base += chunk

    def _column(self, name: str) -> np.ndarray:
        """One per-tick array of the whole episode so far (spilled chunks read back)."""
        array = self._arrays[name]
        held = array[:self.count - self._base]
        if name not in self._spilled:
            return held.copy()
        handle = self._spilled[name]
        handle.seek(0)
        spilled = np.frombuffer(handle.read(), dtype=array.dtype).reshape(self._base, *array.shape[1:])
        handle.seek(0, 2)
        return np.concatenate((spilled, held))

    def result(self, outcome: Outcome, collided_with: str | None = None, rejected_commands: int = 0,
               info: dict[str, Any] | None = None, fallback_source: str | None = None) -> EpisodeResult:
        """The record so far with its metrics (shared.metrics.episode_metrics)."""
        columns = {name: self._column(name) for name in self._arrays}
        names = tuple(self._source_names)
        sources = columns["sources"] if self._source_names else None
        goal = np.asarray(self.scenario.robot.goal, dtype=float)
        metrics = episode_metrics(columns["times"], columns["robot"][:, :2], columns["peds"], columns["obs"],
                                  outcome, goal)
        if self.scenario.reference:
            metrics |= human_metrics(columns["times"], columns["robot"], self.scenario.reference, outcome,
                                     metrics["time"], metrics["path_length"])
            metrics["collision_by"] = collision_cause(collided_with if outcome is Outcome.COLLISION else None,
                                                      columns["robot"][-1], columns["peds"][-1])
        return EpisodeResult(scenario=self.scenario.name, outcome=outcome, metrics=metrics,
                             times=columns["times"], robot=columns["robot"], pedestrians=columns["peds"],
                             obstacles=columns["obs"], commands=columns["commands"], twists=columns["twists"],
                             collided_with=collided_with, rejected_commands=rejected_commands,
                             info=dict(info or {}), sources=sources, source_names=names,
                             fallback_source=fallback_source,
                             path_ticks=np.array([k for k, _, _ in self._paths], dtype=np.int64),
                             paths=tuple(p for _, p, _ in self._paths),
                             path_sigmas=tuple(s for _, _, s in self._paths))


def tick_limit(scenario: Scenario, dt: float) -> int:
    """The last tick index an episode may reach (a guard beyond the simulator's own timeout)."""
    return int(math.ceil(scenario.time_limit / dt)) + 2


def write_episode(result: EpisodeResult, scenario: Scenario, out_dir, planner: str,
                  extra: dict[str, Any] | None = None, plot: bool = True, gif: bool = False) -> dict[str, Any]:
    """Write trajectory.npz, metrics.json and (optionally) trajectory.png and trajectory.gif into ``out_dir``.

    metrics.json holds the per-episode metric fields plus scenario, planner, outcome, ticks and
    ``extra``; the same dict is returned. trajectory.npz holds the arrays of :class:`EpisodeResult`,
    with the paths padded with NaN to the longest (``path_lengths`` says how long each is).
    """
    out = FilePath(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    np.savez(out / "trajectory.npz", times=result.times, robot=result.robot, pedestrians=result.pedestrians,
             obstacles=result.obstacles, commands=result.commands, twists=result.twists, **path_arrays(result))
    metrics = {"scenario": result.scenario, "planner": planner, **result.metrics,
               "outcome": result.outcome.value, "ticks": len(result.times) - 1,
               "collided_with": result.collided_with, "rejected_commands": result.rejected_commands,
               **(extra or {})}
    tmp = out / "metrics.json.tmp"
    tmp.write_text(json.dumps(metrics, indent=1) + "\n", encoding="utf-8")
    tmp.replace(out / "metrics.json")
    if plot:
        plot_episode(result, scenario, out / "trajectory.png")
    if gif:
        animate_episode(result, scenario, out / "trajectory.gif")
    return metrics


def path_arrays(result: EpisodeResult) -> dict[str, np.ndarray]:
    """The sources and paths of ``result`` as the fixed-shape arrays trajectory.npz stores."""
    steps = len(result.times)
    sources = result.sources if result.sources is not None else np.full(steps, -1, dtype=np.int64)
    width = max((len(points) for points in result.paths), default=0)
    paths = np.full((len(result.paths), width, 2), np.nan)
    sigmas = np.full_like(paths, np.nan)
    for i, (points, sigma) in enumerate(zip(result.paths, result.path_sigmas)):
        paths[i, :len(points)], sigmas[i, :len(sigma)] = points, sigma
    return {"sources": sources, "source_names": np.array(result.source_names, dtype=str),
            "fallback_source": np.array(result.fallback_source or "", dtype=str),
            "path_ticks": result.path_ticks, "path_lengths": np.array([len(p) for p in result.paths], dtype=np.int64),
            "paths": paths, "path_sigmas": sigmas}


def sigma_band(points: np.ndarray, sigmas: np.ndarray, n_sigma: float = 2.0) -> np.ndarray | None:
    """The polygon (2K, 2) of a path's ``n_sigma`` band: each point offset both ways along the
    path's normal by n_sigma times the sigma ellipse's extent in that direction. None below 2 points."""
    points, sigmas = np.asarray(points, dtype=float), np.abs(np.asarray(sigmas, dtype=float))
    if len(points) < 2:
        return None
    tangent = np.gradient(points, axis=0)
    normal = np.column_stack((-tangent[:, 1], tangent[:, 0]))
    normal /= np.maximum(np.hypot(normal[:, 0], normal[:, 1]), 1e-12)[:, None]
    width = n_sigma * np.hypot(normal[:, 0] * sigmas[:, 0], normal[:, 1] * sigmas[:, 1])
    return np.vstack((points + normal * width[:, None], (points - normal * width[:, None])[::-1]))


PATH_COLOR = "tab:orange"
FALLBACK_COLOR = "crimson"
ROBOT_COLOR = "tab:blue"
PEDESTRIAN_COLORS = ("tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan", "tab:green")
TRAIL = 2.0
"""s: how much of each pedestrian's past the animation shows."""


def _room(ax, scenario: Scenario) -> None:
    from matplotlib.patches import Rectangle

    room = scenario.room
    ax.add_patch(Rectangle((room.x_min, room.y_min), room.x_max - room.x_min, room.y_max - room.y_min,
                           fill=False, lw=2.0, ec="black"))
    ax.plot(*scenario.robot.start, marker="o", ms=8, c="tab:green", ls="none", label="start")
    ax.plot(*scenario.robot.goal, marker="*", ms=13, c="tab:red", ls="none", label="goal")
    ax.set_xlim(room.x_min - 0.3, room.x_max + 0.3)
    ax.set_ylim(room.y_min - 0.3, room.y_max + 0.3)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def _fallback_label(result: EpisodeResult, count: int) -> str:
    return f"{result.fallback_source} fallback drove ({count} ticks)"


def draw_episode(ax, result: EpisodeResult, scenario: Scenario) -> dict[str, Any]:
    """Draw an episode on ``ax``: room, obstacles (with moving ones' tracks), pedestrians' tracks,
    the global paths (earlier ones faint, the last with its 2-sigma band), the track of the person
    whose place the robot took (a scenario's ``reference``, dashed), the robot's track coloured by
    time, the ticks the fallback drove (dots), start and goal. Returns the artists by role
    (``track``, ``fallback``, ``path``, ``band``, ``reference``) for a colour bar or a check."""
    from matplotlib.collections import LineCollection
    from matplotlib.patches import Circle, Polygon

    _room(ax, scenario)
    artists: dict[str, Any] = {}
    for i, spec in enumerate(scenario.obstacles):
        track = result.obstacles[:, i, :2]
        if spec.moving:
            ax.plot(track[:, 0], track[:, 1], ls=":", c="dimgray", lw=1.0)
            ax.add_patch(Circle(tuple(spec.center), spec.radius, fc="none", ec="dimgray", ls="--"))
        ax.add_patch(Circle(tuple(track[-1]), spec.radius, fc="gray", ec="black", alpha=0.8))
    for points in result.paths[:-1]:
        ax.plot(points[:, 0], points[:, 1], c=PATH_COLOR, lw=0.8, alpha=0.35)
    if result.paths:
        band = sigma_band(result.paths[-1], result.path_sigmas[-1])
        if band is not None:
            artists["band"] = ax.add_patch(Polygon(band, closed=True, fc=PATH_COLOR, ec="none", alpha=0.25))
        points = result.paths[-1]
        label = "global path (±2σ)" if len(result.paths) == 1 else f"global path (±2σ), {len(result.paths)} plans"
        artists["path"], = ax.plot(points[:, 0], points[:, 1], c=PATH_COLOR, lw=1.5, ls="--", label=label)
    for j in range(result.pedestrians.shape[1]):
        there = result.pedestrians[:, j, 2] > 0.0   # a replayed person only while in the scene
        if not there.any():
            continue
        track = result.pedestrians[there, j, :2]
        color = PEDESTRIAN_COLORS[j % len(PEDESTRIAN_COLORS)]
        ax.plot(track[:, 0], track[:, 1], lw=1.0, alpha=0.8, c=color)
        ax.plot(*track[0], marker="x", ms=5, c=color, ls="none")
        ax.add_patch(Circle(tuple(track[-1]), result.pedestrians[there, j, 2][-1], fc=color, alpha=0.4))
    if scenario.reference:
        person = np.asarray(scenario.reference, dtype=float)
        artists["reference"], = ax.plot(person[:, 1], person[:, 2], c="black", lw=1.5, ls="--",
                                        label="the person it replaced")
    xy = result.robot[:, :2]
    if len(xy) > 1:
        segments = np.stack([xy[:-1], xy[1:]], axis=1)
        artists["track"] = LineCollection(segments, cmap="viridis", lw=2.5)
        artists["track"].set_array(result.times[:-1])
        ax.add_collection(artists["track"])
    fallback = result.fallback_ticks()
    if result.fallback_source is not None:
        artists["fallback"] = ax.scatter(xy[fallback, 0], xy[fallback, 1], s=9, c=FALLBACK_COLOR, zorder=4,
                                         label=_fallback_label(result, len(fallback)))
    ax.add_patch(Circle(tuple(xy[-1]), ROBOT_RADIUS, fc="none", ec=ROBOT_COLOR))
    return artists


COMPARISON_COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink",
                     "tab:olive", "tab:cyan")
OUTCOME_MARKERS = {Outcome.SUCCESS: "o", Outcome.COLLISION: "X", Outcome.TIMEOUT: "s"}


def plot_comparison(results: dict[str, EpisodeResult], scenario: Scenario, out_png) -> None:
    """Several planners' episodes of one scenario on one figure: the room and obstacles, the
    people's tracks (thin grey: a replayed crowd walks the same whoever drives; otherwise those of
    the first episode), the person whose place the robot took (dashed, where there is one), and each
    planner's track in its own colour, its end marked by the outcome (o success, X collision,
    square timeout)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    if not results:
        raise ConfigError("plot_comparison: no episode to draw")
    fig, ax = plt.subplots(figsize=(6.5, 7.5))
    _room(ax, scenario)
    first = next(iter(results.values()))
    for i, spec in enumerate(scenario.obstacles):
        ax.add_patch(Circle(tuple(first.obstacles[-1, i, :2]), spec.radius, fc="gray", ec="black", alpha=0.8))
    for j in range(first.pedestrians.shape[1]):
        there = first.pedestrians[:, j, 2] > 0.0
        if there.any():
            track = first.pedestrians[there, j, :2]
            ax.plot(track[:, 0], track[:, 1], lw=0.7, c="0.6", alpha=0.7,
                    label="the other people" if j == 0 else None)
    if scenario.reference:
        person = np.asarray(scenario.reference, dtype=float)
        ax.plot(person[:, 1], person[:, 2], c="black", lw=2.0, ls="--", label="the person it replaced")
    for k, (name, result) in enumerate(results.items()):
        color = COMPARISON_COLORS[k % len(COMPARISON_COLORS)]
        xy = result.robot[:, :2]
        ax.plot(xy[:, 0], xy[:, 1], c=color, lw=1.8, label=f"{name}: {result.outcome.value} at {result.metrics['time']:.1f} s")
        ax.plot(*xy[-1], marker=OUTCOME_MARKERS.get(result.outcome, "o"), ms=9, c=color, mec="black", ls="none")
    ax.set_title(scenario.name, fontsize=10)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7)
    fig.tight_layout()
    fig.savefig(out_png, dpi=110, bbox_inches="tight")
    plt.close(fig)


def _title(result: EpisodeResult) -> str:
    detail = f" ({result.collided_with})" if result.collided_with else ""
    return f"{result.scenario}: {result.outcome.value}{detail} at {result.metrics['time']:.2f} s"


def plot_episode(result: EpisodeResult, scenario: Scenario, out_png) -> None:
    """Draw an episode (:func:`draw_episode`) with a time colour bar and the outcome in the title."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 8.0))
    artists = draw_episode(ax, result, scenario)
    if "track" in artists:
        fig.colorbar(artists["track"], ax=ax, label="time (s)", shrink=0.7)
    ax.set_title(_title(result), fontsize=10)
    ax.legend(loc="upper right", fontsize=7)
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)


def frame_ticks(samples: int, every: int) -> list[int]:
    """The samples an animation shows: every ``every``-th one, and always the last."""
    if every < 1:
        raise ConfigError(f"every: must be at least 1, got {every}")
    ticks = list(range(0, samples, every))
    if samples and ticks[-1] != samples - 1:
        ticks.append(samples - 1)
    return ticks


def animate_episode(result: EpisodeResult, scenario: Scenario, out_gif, fps: float = 10.0, every: int = 4,
                    size: tuple[float, float] = (5.0, 7.0), dpi: int = 64) -> int:
    """Write an animated GIF of the episode; returns its frame count (:func:`frame_ticks`).

    Each frame shows the obstacles where they are, the pedestrians with their last ``TRAIL`` s,
    the robot disc (red while the fallback drives) and its track, the path in use with its
    2-sigma band, and the time and driver in a corner. The static parts are drawn once and
    each frame draws only what moves, so writing takes about as long as the episode's frames. The default (every 4th tick at 10 fps)
    plays at twice real time; ``size`` (in) and ``dpi`` set the pixel size (320 x 448 by default).
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import to_rgb
    from matplotlib.patches import Circle, Polygon
    from PIL import Image

    if not fps > 0:
        raise ConfigError(f"fps: must be positive, got {fps}")
    ticks = frame_ticks(len(result.times), every)
    dt = float(result.times[1] - result.times[0]) if len(result.times) > 1 else DEFAULT_DT
    trail = max(1, round(TRAIL / dt))
    fig, ax = plt.subplots(figsize=size, dpi=dpi)
    _room(ax, scenario)
    moving: list[Any] = []

    def dynamic(artist):
        artist.set_animated(True)
        moving.append(artist)
        return artist

    obstacles = [dynamic(ax.add_patch(Circle((0.0, 0.0), spec.radius, fc="gray", ec="black", alpha=0.8)))
                 for spec in scenario.obstacles]
    band = dynamic(ax.add_patch(Polygon(np.zeros((3, 2)), closed=True, fc=PATH_COLOR, ec="none", alpha=0.25)))
    path = dynamic(ax.plot([], [], c=PATH_COLOR, lw=1.5, ls="--", label="global path (±2σ)" if result.paths else None)[0])
    walkers = []
    for j in range(result.pedestrians.shape[1]):
        color = PEDESTRIAN_COLORS[j % len(PEDESTRIAN_COLORS)]
        walkers.append((dynamic(ax.plot([], [], lw=1.2, c=color, alpha=0.8)[0]),
                        dynamic(ax.add_patch(Circle((0.0, 0.0), 0.3, fc=color, alpha=0.5)))))
    track = dynamic(ax.plot([], [], c=ROBOT_COLOR, lw=1.8)[0])
    fallback = result.fallback_ticks()
    fallback_set = set(fallback.tolist())
    marks = dynamic(ax.scatter(np.zeros(0), np.zeros(0), s=7, c=FALLBACK_COLOR, zorder=4,
                               label=f"{result.fallback_source} fallback" if result.fallback_source else None))
    robot = dynamic(ax.add_patch(Circle((0.0, 0.0), ROBOT_RADIUS, fc=ROBOT_COLOR, ec="black", zorder=5)))
    clock = dynamic(ax.text(0.05, 0.955, "", transform=ax.transAxes, va="top", ha="left", fontsize=8))
    ax.set_title(result.scenario, fontsize=9)
    ax.legend(loc="lower right", fontsize=7, framealpha=0.9)
    fig.tight_layout()
    fig.canvas.draw()
    background = fig.canvas.copy_from_bbox(fig.bbox)
    frames: list[np.ndarray] = []
    shown: int | None = None
    for k in ticks:
        for i, patch in enumerate(obstacles):
            patch.center = tuple(result.obstacles[k, i, :2])
        for j, (line, disc) in enumerate(walkers):
            window = result.pedestrians[max(0, k - trail):k + 1, j]
            past = window[window[:, 2] > 0.0, :2] if result.pedestrians[k, j, 2] > 0.0 else window[-1:, :2]
            line.set_data(past[:, 0], past[:, 1])
            disc.center, disc.radius = tuple(past[-1]), float(result.pedestrians[k, j, 2])
        index = result.path_at(k)
        if index != shown or k == ticks[0]:
            shown = index
            points = result.paths[index] if index is not None else np.zeros((0, 2))
            path.set_data(points[:, 0], points[:, 1])
            polygon = sigma_band(points, result.path_sigmas[index]) if index is not None else None
            band.set_visible(polygon is not None)
            if polygon is not None:
                band.set_xy(polygon)
        xy = result.robot[:k + 1, :2]
        track.set_data(xy[:, 0], xy[:, 1])
        marks.set_offsets(result.robot[fallback[fallback <= k], :2].reshape(-1, 2))
        robot.center = tuple(xy[-1])
        robot.set_facecolor(FALLBACK_COLOR if k in fallback_set else ROBOT_COLOR)
        text = f"t = {result.times[k]:.1f} s"
        if result.sources is not None and result.sources[k] >= 0:
            text += f"\ndriver: {result.source_names[result.sources[k]]}"
        if k == len(result.times) - 1:
            detail = f" ({result.collided_with})" if result.collided_with else ""
            text += f"\n{result.outcome.value}{detail}"
        clock.set_text(text)
        fig.canvas.restore_region(background)
        for artist in moving:
            ax.draw_artist(artist)
        frames.append(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy())
    plt.close(fig)
    swatch = np.zeros((8, frames[0].shape[1], 3), dtype=np.uint8)
    for i, color in enumerate((FALLBACK_COLOR, ROBOT_COLOR, PATH_COLOR)):
        swatch[:, i::3] = np.round(np.array(to_rgb(color)) * 255).astype(np.uint8)
    palette = Image.fromarray(np.vstack((frames[0], frames[len(frames) // 2], frames[-1], swatch))).quantize(colors=64)
    images = [Image.fromarray(frame).quantize(palette=palette, dither=Image.Dither.NONE) for frame in frames]
    images[0].save(str(out_gif), save_all=True, append_images=images[1:], duration=round(1000.0 / fps), loop=0)
    return len(ticks)
