"""Recordings -> episodes: the per-tick inputs and outputs of each episode in a recording.

A recording may hold several episodes; one ends at the sim's outcome event (anything but
``started``), and what is logged after it belongs to the next, except the ended episode's last
ticks arriving late (no later than the outcome and past its seqs: keys of different QoS are not
ordered with each other). Within an episode every message of
tick k carries seq k (shared.node), so the view of tick k is rebuilt from
``state_k``, ``goal_k``, ``obstacles_k`` and ``pedestrians_k`` and the planner's answer is
``cmd_vel`` seq k. Sample k of an episode is the sim's state_k; the last one is the final state
(published after the last step, with no command). Realtime recordings use the same seqs; a
missing pedestrians seq falls back to the newest earlier one.

Used by ``socnav demos-from-recordings`` (training data from your sessions), the golden replay
tests, ``socnav export`` and ``socnav demo`` (its pictures: :func:`episode_result` with the paths
and who drove each tick).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from services.recorder.core import Recorded
from shared import keys
from shared.dataset import DEFAULT_ROOM, Demonstrations, from_episode
from shared.episode import EpisodeRecorder, EpisodeResult
from shared.errors import SocnavError
from shared.messages import (
    ClockTick,
    EpisodeEvent,
    Goal,
    Message,
    Obstacles,
    Pedestrians,
    PlannedPath,
    RobotState,
    VelocityCommand,
)
from shared.outcomes import STOPPED, Outcome
from shared.planning import (
    DEFAULT_MAX_OMEGA,
    DEFAULT_MAX_SPEED,
    LocalPlanner,
    base_to_world,
    safe_twist,
    twist_to_command,
    view_from_messages,
)
from shared.scenarios import REPLAY, initial_pedestrian_states
from shared.wire import pedestrian_slots


class RecordingError(SocnavError):
    """A recording holds no usable episode (names the file and what is missing)."""


@dataclass
class RecordedEpisode:
    """One episode's messages by seq (first arrival of each seq wins; re-sends are identical)."""

    scenario: str = ""
    outcome: str = STOPPED
    detail: str = ""
    dt: float | None = None
    states: dict[int, RobotState] = field(default_factory=dict)
    goals: dict[int, Goal] = field(default_factory=dict)
    obstacles: dict[int, Obstacles] = field(default_factory=dict)
    pedestrians: dict[int, Pedestrians] = field(default_factory=dict)
    commands: dict[int, VelocityCommand] = field(default_factory=dict)
    clock: dict[int, ClockTick] = field(default_factory=dict)
    paths: dict[int, PlannedPath] = field(default_factory=dict)

    @property
    def seqs(self) -> list[int]:
        """Sample seqs (the sim's states), ascending."""
        return sorted(self.states)

    def ticks(self) -> list[int]:
        """Seqs that have a command (every tick of a complete lockstep episode)."""
        return [k for k in self.seqs if k in self.commands]

    def goal_at(self, k: int) -> Goal:
        goal = self._at(self.goals, k) or (self.goals[min(self.goals)] if self.goals else None)
        if goal is None:
            raise RecordingError(f"episode {self.scenario!r}: no goal message")
        return goal

    def obstacles_at(self, k: int) -> Obstacles | None:
        return self._at(self.obstacles, k)

    def pedestrians_at(self, k: int) -> Pedestrians | None:
        return self._at(self.pedestrians, k)

    @staticmethod
    def _at(table: dict[int, Message], k: int):
        if k in table:
            return table[k]
        earlier = [s for s in table if s <= k]
        return table[max(earlier)] if earlier else None

    def view(self, k: int):
        """The planner's WorldView at tick k, rebuilt from the recorded messages."""
        return view_from_messages(self.states[k], self.goal_at(k), self.obstacles_at(k), self.pedestrians_at(k))


_TABLES = {RobotState: "states", Goal: "goals", Obstacles: "obstacles", Pedestrians: "pedestrians",
           VelocityCommand: "commands", ClockTick: "clock", PlannedPath: "paths"}


def _late(table: dict[int, Message], message: Message, outcome_stamp: float) -> bool:
    """Whether ``message``, logged after an episode's outcome, is that episode's: no later than the
    outcome and past the episode's seqs of its kind. Keys of different QoS are not ordered with
    each other (the sim publishes its final state before the outcome; it can arrive after it)."""
    return message.stamp <= outcome_stamp and (not table or message.seq > max(table))


def split_episodes(records: list[Recorded], robot: str = keys.DEFAULT_ROBOT) -> list[RecordedEpisode]:
    """The episodes of one robot in a recording (log-time order), each with at least one state."""
    robot_keys = keys.RobotKeys(robot)
    wanted = {robot_keys.state, robot_keys.goal, robot_keys.cmd_vel, robot_keys.events, robot_keys.path,
              robot_keys.obstacles, robot_keys.pedestrians, robot_keys.clock}
    episodes: list[RecordedEpisode] = []
    current = RecordedEpisode()
    closed: tuple[RecordedEpisode, float] | None = None  # the episode just ended and its outcome's stamp
    for record in sorted(records, key=lambda r: r.log_time):
        if record.topic not in wanted:
            continue
        message = record.decode()
        if isinstance(message, EpisodeEvent):
            current.scenario = message.scenario or current.scenario
            if message.kind == "started":
                closed = None
            else:
                current.outcome, current.detail = message.kind, message.detail
                episodes.append(current)
                closed = (current, message.stamp)
                current = RecordedEpisode()
            continue
        name = _TABLES[type(message)]
        table = getattr(current, name)
        if closed is not None and _late(getattr(closed[0], name), message, closed[1]):
            table = getattr(closed[0], name)
        table.setdefault(message.seq, message)
        if isinstance(message, ClockTick):
            current.dt = message.dt
    if current.states:
        episodes.append(current)
    return [e for e in episodes if e.states]


def episode_arrays(episode: RecordedEpisode) -> dict[str, np.ndarray]:
    """times (T,), robot (T, 6), commands (T, 3) world-frame twist (last row NaN when no command),
    obstacles (T, K, 5) and pedestrians (T, M, 5): the layout of services.stack.inprocess.EpisodeResult."""
    seqs = episode.seqs
    times = np.array([episode.states[k].stamp for k in seqs])
    robot = np.array([[s.x, s.y, s.theta, s.vx, s.vy, s.omega] for s in (episode.states[k] for k in seqs)])
    commands = np.full((len(seqs), 3), np.nan)
    for row, k in enumerate(seqs):
        command = episode.commands.get(k)
        if command is not None:
            wx, wy = base_to_world(command.vx, command.vy, episode.states[k].theta)
            commands[row] = (wx, wy, command.omega)
    views = [episode.view(k) for k in seqs]
    obstacles = _stack([v.obstacles for v in views])
    pedestrians = _stack([v.pedestrians for v in views])
    return {"times": times, "robot": robot, "commands": commands, "obstacles": obstacles,
            "pedestrians": pedestrians}


def episode_result(episode: RecordedEpisode, scenario, outcome: Outcome, collided_with: str | None = None,
                   fallback_source: str | None = None) -> EpisodeResult:
    """The episode as the in-process runner records it (shared.episode.EpisodeResult), with who
    drove each tick (the commands' ``source``) and each new path from the tick it came with.
    ``scenario`` (shared.scenarios.Scenario) fixes the obstacle and pedestrian layout."""
    recorder = EpisodeRecorder(scenario, len(episode.seqs))
    replayed = scenario.pedestrian_model == REPLAY
    rows = initial_pedestrian_states(scenario)
    for k in episode.seqs:
        view = episode.view(k)
        if replayed:
            message = episode.pedestrians_at(k)
            try:
                rows = rows if message is None else pedestrian_slots(message, rows)
            except ValueError as exc:
                raise RecordingError(f"episode {episode.scenario!r}: tick {k}: {exc}") from None
        if view.obstacles.shape[0] != len(scenario.obstacles) or (
                not replayed and view.pedestrians.shape[0] != len(scenario.pedestrians)):
            raise RecordingError(f"episode {episode.scenario!r}: tick {k} has {view.obstacles.shape[0]} obstacles and "
                                 f"{view.pedestrians.shape[0]} pedestrians; scenario {scenario.name!r} has "
                                 f"{len(scenario.obstacles)} and {len(scenario.pedestrians)}")
        row = recorder.add(view, rows if replayed else None)
        path = episode.paths.get(k)
        if path is not None and path.points:
            recorder.path(row, np.array(path.points, dtype=float), np.array(path.sigmas, dtype=float))
        command = episode.commands.get(k)
        if command is not None:
            wx, wy = base_to_world(command.vx, command.vy, episode.states[k].theta)
            recorder.command(row, (command.vx, command.vy, command.omega), (wx, wy, command.omega))
            if command.source:
                recorder.source(row, command.source)
    return recorder.result(outcome, collided_with, fallback_source=fallback_source)


def _stack(rows: list[np.ndarray]) -> np.ndarray:
    """(T, K, 5) from per-sample (K_t, 5), padded with zero rows (radius 0) to the widest."""
    width = max((len(r) for r in rows), default=0)
    out = np.zeros((len(rows), width, 5))
    for t, r in enumerate(rows):
        out[t, :len(r)] = r
    return out


def to_demonstrations(episodes: list[RecordedEpisode], meta: dict | None = None,
                      outcomes: tuple[str, ...] | None = None) -> Demonstrations:
    """Episodes as a shared.dataset.Demonstrations (world-frame commands); ``outcomes`` filters."""
    parts = []
    for episode in episodes:
        if outcomes is not None and episode.outcome not in outcomes:
            continue
        arrays = episode_arrays(episode)
        if len(arrays["times"]) < 2 or not np.isfinite(arrays["commands"][0]).all():
            continue
        goal = episode.goal_at(episode.seqs[0])
        world = episode.obstacles_at(episode.seqs[0])
        room = DEFAULT_ROOM if world is None else (world.room.x_min, world.room.x_max, world.room.y_min,
                                                    world.room.y_max)
        parts.append(from_episode(arrays["times"], arrays["robot"], _fill_commands(arrays["commands"]),
                                  arrays["obstacles"], arrays["pedestrians"], start=arrays["robot"][0, :2],
                                  goal=(goal.x, goal.y), outcome=episode.outcome, scenario=episode.scenario,
                                  room=room))
    if not parts:
        raise RecordingError("no episode with commands (and the wanted outcome) in the recordings")
    return Demonstrations.concatenate(parts, meta=dict(meta or {}))


def _fill_commands(commands: np.ndarray) -> np.ndarray:
    """Rows without a command (other than the last) take the previous command."""
    filled = commands.copy()
    for row in range(1, len(filled) - 1):
        if not np.isfinite(filled[row]).all():
            filled[row] = filled[row - 1]
    return filled


def planner_commands(episode: RecordedEpisode, planner: LocalPlanner, max_speed: float | None = None,
                     max_omega: float | None = None) -> dict[int, tuple[float, float, float]]:
    """Feed the recorded inputs of every tick with a command to a planner core (reset first).

    Returns the base-frame (vx, vy, omega) the local-planner node would publish for each tick,
    with its safety limits (``shared.planning.safe_twist``; default: the local planner node's) applied.
    """

    max_speed = DEFAULT_MAX_SPEED if max_speed is None else max_speed
    max_omega = DEFAULT_MAX_OMEGA if max_omega is None else max_omega
    planner.reset()
    out = {}
    for k in episode.ticks():
        state = episode.states[k]
        twist = safe_twist(planner.step(episode.view(k)), max_speed, max_omega)
        command = twist_to_command(twist, state.theta, state.stamp, k, planner.name)
        out[k] = (command.vx, command.vy, command.omega)
    return out
