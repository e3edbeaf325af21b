"""``socnav sim``: the simulator core (services.sim.core) as a Zenoh service.

Publishes the robot ``state``, ``goal`` (so planners know it), ``obstacles`` (with the room), the
``clock`` (ClockTick) and ``events`` (EpisodeEvent started / success / collision / timeout /
stopped); reads ``cmd_vel`` and ``pedestrians``. Writes the episode into ``--out DIR``
(trajectory.npz, metrics.json, trajectory.png) when the episode ends, on ``--max-ticks`` and on
SIGINT/SIGTERM.

Timing (``--timing``; ``--mode`` is the Zenoh session mode):

- ``realtime``: one tick every ``--dt`` s of wall time on a monotonic schedule (absolute tick
  times, no sleep drift; a tick more than one period late re-bases the schedule and is counted
  as an overrun). Each tick applies the newest ``cmd_vel`` and the newest pedestrian states, steps
  and publishes (STREAM QoS). Watchdog: a command is applied over a tick only if it will still be
  younger than 0.5 s (by receive time) at the tick's end; otherwise, or with no command, the
  robot-side safe controller (services.sim.safety) drives from the sim's own view: it brakes to a
  stop at once (wheel speeds zeroed, an emergency stop) where standing still stays clear, and
  steps out of the predicted path of a moving obstacle or person where it does not. No stale
  command ever moves the robot; a fresh command hands back at once. ``metrics.json`` keeps the
  spans under the controller (``safety``) and the oldest command applied (``max_command_age``).
- ``lockstep``: see shared.node for the protocol; reproduces services.stack.inprocess.run_episode's
  tick order exactly, so a distributed run gives the in-process trajectory bit for bit.

Both modes first wait (``--start-timeout``) for the liveliness tokens of ``--participants``. The
sim's own token ``alive/sim`` lets the participants notice a restarted sim (shared.node).
``--answers`` names which of its inputs the participants answer each tick with (``cmd_vel``: the
command of tick k; ``world/pedestrians``: the crowd of tick k+1, and of tick 0 first): lockstep
waits for each, and the crowd is taken from the bus only when it is one. A stack computes both
from its nodes' ``lockstep`` flags and ``writes`` (``shared.stack``), so the sim names no other
service; the defaults are the episode stack's (``deploy/stacks/episode.yaml``, held equal by a test).
"""

from __future__ import annotations

import argparse
import logging
import math
import threading
import time
from pathlib import Path

from services.sim.core import Simulator
from services.sim.safety import Takeover
from shared import keys
from shared.bus import RELIABLE, STREAM, Bus, add_zenoh_arguments, resolve_timing_alias
from shared.cli import add_scenario_arguments, command_parser, known_names
from shared.episode import EpisodeRecorder, tick_limit, write_episode
from shared.errors import ConfigError, SocnavError
from shared.messages import ClockTick, EpisodeEvent, Goal, Obstacles, RobotState
from shared.node import (
    RESEND_TIMEOUT,
    TIMINGS,
    SeqStore,
    add_timing_arguments,
    load_scenario,
    node_bus,
    settle,
    stop_event,
)
from shared.outcomes import STOPPED, Outcome
from shared.planning import base_to_world
from shared.scenarios import REPLAY
from shared.status import StatusReporter
from shared.topics import TOPICS
from shared.wire import obstacles_message, pedestrian_slots, pedestrians_array, robot_message

log = logging.getLogger("socnav.sim")

WATCHDOG = 0.5
ANSWER_TIMEOUT = 30.0
START_TIMEOUT = 30.0
READS = ("cmd_vel", "world/pedestrians")
"""The sim's inputs (``shared.topics``)."""
WRITES = ("state", "goal", "world/obstacles", "clock", "events")
DEFAULT_PARTICIPANTS = ("pedestrians", "local-planner")
"""Whose liveliness a sim started by hand waits for: the episode stack's participants."""
DEFAULT_ANSWERS = READS
ANSWER_SEQS = {"cmd_vel": lambda k: [k], "world/pedestrians": lambda k: [k + 1, 0] if k == 0 else [k + 1]}
"""The seqs of tick k's answer on each input: the command of tick k; the crowd after the tick
(and at k = 0 the crowd it starts from)."""


class LockstepAborted(SocnavError):
    """A participant did not answer a tick within the answer timeout."""


class SimNode:
    """One episode of a scenario, stepped in realtime or lockstep and published on the bus.

    ``participants`` are the names whose liveliness it waits for; ``answers`` the inputs (of
    :data:`READS`) they answer every tick with."""

    service = "sim"
    reads, writes = READS, WRITES

    def __init__(self, bus: Bus, scenario, *, dt: float, timing: str, participants: list[str], robot: str,
                 stop: threading.Event, answers: tuple[str, ...] = DEFAULT_ANSWERS, max_ticks: int | None = None,
                 resend_timeout: float = RESEND_TIMEOUT, answer_timeout: float = ANSWER_TIMEOUT,
                 start_timeout: float = START_TIMEOUT):
        self.bus, self.scenario, self.dt, self.timing = bus, scenario, dt, timing
        self.participants = participants
        self.answers = [name for name in READS if name in answers]
        self.stop = stop
        self.max_ticks = max_ticks
        self.resend_timeout, self.answer_timeout, self.start_timeout = resend_timeout, answer_timeout, start_timeout
        self.keys = keys.RobotKeys(robot)
        self.sim = Simulator(scenario, dt=dt)
        self.recorder = EpisodeRecorder(scenario, tick_limit(scenario, dt) + 1, spill=True)
        self.has_crowd = bool(scenario.pedestrians) and "world/pedestrians" in self.answers
        self.planner_name = "unknown"
        self.stats = {"ticks": 0, "resends": 0, "overruns": 0, "watchdog_stops": 0, "bad_pedestrians": 0,
                      "max_command_age": 0.0}
        self.safety = Takeover()
        self.outcome_kind = STOPPED

        world_qos = RELIABLE if timing == "lockstep" else STREAM
        self.pub_state = bus.publisher(self.keys.state, RobotState, world_qos)
        self.pub_obstacles = bus.publisher(self.keys.obstacles, Obstacles, world_qos)
        self.pub_goal = bus.publisher(self.keys.goal, Goal, world_qos)
        self.pub_clock = bus.publisher(self.keys.clock, ClockTick, world_qos)
        self.pub_events = bus.publisher(self.keys.events, EpisodeEvent, RELIABLE)
        self.store = SeqStore(READS)
        for name in READS:
            topic = TOPICS[name]
            bus.subscribe(topic.key(self.keys, self.service), topic.message,
                          lambda _k, m, name=name: self.store.put(name, m))
        self._alive: set[str] = set()
        bus.watch_liveliness(self.keys.alive_all, self._on_alive)
        self.status = StatusReporter(bus, self.service, robot, stamp=lambda: self.sim.time)
        bus.liveliness_token(self.keys.alive(self.service))

    # Bus ---------------------------------------------------------------------------------------

    def _on_alive(self, key: str, alive: bool) -> None:
        name = key.rsplit("/", 1)[-1]
        with self.store.cond:
            (self._alive.add if alive else self._alive.discard)(name)
            self.store.cond.notify_all()
        if name in self.participants:
            log.info("participant %s %s", name, "alive" if alive else "GONE")

    def _publish_world(self, k: int, clock: bool = True) -> None:
        """Tick k's world. Lockstep: state, obstacles, goal, clock (shared.node). Realtime: the
        state last, as the participants answer each new state at once: the rest of the tick is
        then decoded already (not competing with the answer) and the answer uses it."""
        sim = self.sim
        stamp = sim.time
        state = robot_message(sim.robot_state(), sim.wheel_speeds(), stamp, k)
        if self.timing == "lockstep":
            self.pub_state.put(state)
        self.pub_obstacles.put(obstacles_message(sim.obstacles(), sim.room(), stamp, k))
        goal = self.scenario.robot.goal
        self.pub_goal.put(Goal(stamp=stamp, seq=k, x=float(goal[0]), y=float(goal[1])))
        if clock:
            self.pub_clock.put(ClockTick(stamp=stamp, seq=k, tick=k, dt=self.dt, mode=self.timing))
        if self.timing != "lockstep":
            self.pub_state.put(state)

    def _event(self, kind: str, detail: str = "") -> None:
        self.pub_events.put(EpisodeEvent(stamp=self.sim.time, seq=self.pub_events.next_seq(), kind=kind,
                                         scenario=self.scenario.name, detail=detail[:256]))

    def _wait_for_participants(self) -> bool:
        deadline = time.monotonic() + self.start_timeout
        with self.store.cond:
            while not set(self.participants) <= self._alive:
                left = deadline - time.monotonic()
                if self.stop.is_set() or left <= 0:
                    missing = sorted(set(self.participants) - self._alive)
                    if not self.stop.is_set():
                        log.error("participants not alive after %.1f s: %s", self.start_timeout, missing)
                    return False
                self.store.cond.wait(min(left, 0.2))
        log.info("participants alive: %s", self.participants)
        return True

    # Episode -----------------------------------------------------------------------------------

    def run(self) -> int:
        """Run the episode; 0 when it ended (outcome, max ticks or signal), 1 when aborted."""
        if not self._wait_for_participants():
            return 0 if self.stop.is_set() else 1
        settle()
        self._event("started")
        self._wall_start = time.monotonic()
        try:
            (self._run_lockstep if self.timing == "lockstep" else self._run_realtime)()
        except LockstepAborted as exc:
            log.error("lockstep aborted: %s", exc)
            self.outcome_kind = STOPPED
            self._finish(str(exc))
            return 1
        self._finish()
        return 0

    def _finish(self, detail: str = "") -> None:
        sim = self.sim
        self._wall_time = time.monotonic() - self._wall_start
        if sim.outcome is not None:
            self.outcome_kind = sim.outcome.value
            detail = detail or (sim.collided_with or "")
        self._publish_world(self.stats["ticks"], clock=False)
        self._event(self.outcome_kind, detail)
        log.info("episode %s: %s after %d ticks in %.2f s (%s)", self.scenario.name, self.outcome_kind,
                 self.stats["ticks"], self._wall_time, self.stats)

    def result(self):
        """The EpisodeResult so far (outcome TIMEOUT for the metrics if none yet)."""
        sim = self.sim
        outcome = sim.outcome if sim.outcome is not None else Outcome.TIMEOUT
        return self.recorder.result(outcome, sim.collided_with, sim.rejected_commands)

    def write(self, out_dir) -> dict:
        if self.recorder.count == 0:
            self.recorder.add(self.sim.view(), self.sim.pedestrians())
        wall = getattr(self, "_wall_time", 0.0)
        extra = {"outcome": self.outcome_kind, "timing": self.timing, "dt": self.dt,
                 "wall_time": wall, "ticks_per_s": self.stats["ticks"] / wall if wall > 0 else None,
                 "stats": dict(self.stats), "safety": self.safety.report()}
        return write_episode(self.result(), self.scenario, out_dir, self.planner_name, extra)

    def _record_command(self, k: int, command, theta: float) -> None:
        if command is None:
            self.recorder.command(k, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
            return
        wx, wy = base_to_world(command[0], command[1], theta)
        self.recorder.command(k, command, (wx, wy, command[2]))

    def _limit(self) -> int:
        limit = tick_limit(self.scenario, self.dt)
        return limit if self.max_ticks is None else min(limit, self.max_ticks)

    def _pedestrian_rows(self, message):
        """The crowd's message as the sim's rows: in order for a generated crowd (the sim checks
        the count), by id for replayed people, who come and go."""
        if self.scenario.pedestrian_model == REPLAY:
            return pedestrian_slots(message, self.sim.pedestrians())
        return pedestrians_array(message)

    def _run_lockstep(self) -> None:
        sim, limit = self.sim, self._limit()
        k = 0
        while not (sim.done or k >= limit or self.stop.is_set()):
            self._publish_world(k)
            answers = self._await_answers(k)
            if answers is None:
                break
            command_msg, peds_now, peds_next = answers
            if k == 0 and self.has_crowd:
                sim.place_pedestrians(self._pedestrian_rows(peds_now))
            view = sim.view()
            self.recorder.add(view, sim.pedestrians())
            command = None
            if command_msg is not None:
                command = (command_msg.vx, command_msg.vy, command_msg.omega)
                self.planner_name = command_msg.source or self.planner_name
            self._record_command(k, command, float(view.robot[2]))
            if self.has_crowd:
                sim.set_pedestrians(self._pedestrian_rows(peds_next))
            sim.step(command)
            k += 1
            self.stats["ticks"] = k
        self.recorder.add(sim.view(), sim.pedestrians())

    def _wanted(self, k: int) -> list[tuple[str, int]]:
        return [(name, seq) for name in self.answers for seq in ANSWER_SEQS[name](k)]

    def _await_answers(self, k: int):
        """(cmd_k | None, peds_k | None, peds_{k+1} | None) once held; None when stopped."""
        wanted = self._wanted(k)
        started = time.monotonic()
        resend_at = started + self.resend_timeout
        while True:
            if self.store.wait_for(wanted, max(0.0, resend_at - time.monotonic()), self.stop):
                break
            if self.stop.is_set():
                return None
            now = time.monotonic()
            missing = self.store.missing(wanted)
            if now - started > self.answer_timeout:
                raise LockstepAborted(f"tick {k}: no answer within {self.answer_timeout:.0f} s (missing {missing})")
            with self.store.cond:
                alive = sorted(self._alive)
            log.warning("tick %d: missing %s after %.1f s, re-publishing (alive: %s)", k, missing,
                        now - started, alive)
            self.stats["resends"] += 1
            self._publish_world(k)
            resend_at = now + self.resend_timeout
        peds_now, peds_next = self.store.get("world/pedestrians", k), self.store.get("world/pedestrians", k + 1)
        if self.has_crowd:
            count = len(self.scenario.pedestrians)
            replayed = self.scenario.pedestrian_model == REPLAY
            for message in (peds_now, peds_next):
                if message is None:
                    continue
                if replayed:
                    unknown = [p.id for p in message.pedestrians if p.id >= count]
                    if unknown:
                        raise LockstepAborted(f"tick {k}: pedestrians carries id {unknown[0]}, the scenario has "
                                              f"{count} (different scenario?)")
                elif len(message.pedestrians) != count:
                    raise LockstepAborted(f"tick {k}: pedestrians carries {len(message.pedestrians)} states, "
                                          f"the scenario has {count} (different scenario?)")
        return self.store.get("cmd_vel", k), peds_now, peds_next

    def _run_realtime(self) -> None:
        sim, dt, limit = self.sim, self.dt, self._limit()
        applied_peds = -1
        stale = True
        k = 0
        self.recorder.add(sim.view(), sim.pedestrians())
        self._publish_world(0)
        base = time.monotonic()
        while not (sim.done or k >= limit):
            due = base + (k + 1) * dt
            if self.stop.wait(max(0.0, due - time.monotonic())):
                break
            now = time.monotonic()
            if now - due > dt:
                self.stats["overruns"] += 1
                base = now - (k + 1) * dt
            message, received = self.store.newest("cmd_vel")
            fresh = message is not None and (now - received) + dt <= WATCHDOG
            command = (message.vx, message.vy, message.omega) if fresh else None
            if fresh:
                self.planner_name = message.source or self.planner_name
                self.stats["max_command_age"] = max(self.stats["max_command_age"], now - received + dt)
                self.safety.release(sim.time)
            elif not stale:
                self.stats["watchdog_stops"] += 1
                log.warning("watchdog: no cmd_vel for %.2f s, the safe controller drives", now - received)
            if fresh and stale:
                log.info("cmd_vel from %s: driving", message.source or "?")
            stale = not fresh
            if command is None:
                command = self.safety.drive(sim.view())
                if command is None:
                    sim.brake()
            self._record_command(k, command, float(sim.robot_state()[2]))
            peds, _ = self.store.newest("world/pedestrians")
            if peds is not None and self.has_crowd and peds.seq > applied_peds:
                try:
                    sim.set_pedestrians(self._pedestrian_rows(peds))
                    applied_peds = peds.seq
                except ValueError as exc:
                    self.stats["bad_pedestrians"] += 1
                    log.warning("ignored pedestrians seq %d: %s", peds.seq, exc)
            sim.step(command)
            k += 1
            self.stats["ticks"] = k
            self.recorder.add(sim.view(), sim.pedestrians())
            if not sim.done:
                self._publish_world(k)


def build_parser(prog: str) -> argparse.ArgumentParser:
    parser = command_parser(prog, __doc__)
    add_scenario_arguments(parser)
    add_timing_arguments(parser, participant=False)
    parser.add_argument("--participants", default=",".join(DEFAULT_PARTICIPANTS),
                        help="comma-separated services whose liveliness to wait for before the first tick "
                             f"(default {','.join(DEFAULT_PARTICIPANTS)}; '' for none)")
    parser.add_argument("--answers", default=",".join(DEFAULT_ANSWERS),
                        help="comma-separated inputs the participants answer every tick with: lockstep waits "
                             "for each, and the crowd comes from the bus only when world/pedestrians is one "
                             f"(of {', '.join(READS)}; default {','.join(DEFAULT_ANSWERS)}; '' for none)")
    parser.add_argument("--out", default=None, metavar="DIR", help="write trajectory.npz, metrics.json, trajectory.png")
    parser.add_argument("--planner", default=None, metavar="NAME",
                        help="the driving planner's name for metrics.json (default: the newest command's source)")
    parser.add_argument("--max-ticks", type=int, default=None, metavar="N", help="stop after N ticks")
    for flag, default, what in (
            ("--resend-timeout", RESEND_TIMEOUT, "lockstep: re-publish a tick not answered within this"),
            ("--answer-timeout", ANSWER_TIMEOUT, "lockstep: abort when a tick is not answered within this"),
            ("--start-timeout", START_TIMEOUT, "wait this long for the participants' liveliness")):
        parser.add_argument(flag, type=float, default=default, help=f"{what}, s (default {default})")
    add_zenoh_arguments(parser, timing_aliases=TIMINGS)
    return parser


def run(args: argparse.Namespace, bus: Bus | None = None, stop: threading.Event | None = None) -> int:
    """The service; ``bus`` and ``stop`` are given when it shares a process (``socnav compose``)."""
    resolve_timing_alias(args)
    scenario = load_scenario(args.scenario, args.scenario_name)
    if not (math.isfinite(args.dt) and args.dt > 0.0):
        raise ConfigError(f"--dt: must be a positive number of seconds, got {args.dt}")
    if args.max_ticks is not None and args.max_ticks < 0:
        raise ConfigError("--max-ticks: must be >= 0")
    participants = [p.strip() for p in args.participants.split(",") if p.strip()]
    for name in participants:
        keys.check_segment(name, "--participants")
    answers = tuple(known_names([a.strip() for a in args.answers.split(",") if a.strip()], READS, "input",
                                "--answers"))
    stop = stop or stop_event()
    with node_bus(args, bus) as session:
        node = SimNode(session, scenario, dt=args.dt, timing=args.timing, participants=participants,
                       answers=answers, robot=args.robot, stop=stop, max_ticks=args.max_ticks,
                       resend_timeout=args.resend_timeout, answer_timeout=args.answer_timeout,
                       start_timeout=args.start_timeout)
        code = node.run()
        node.status.close()
        if args.planner:
            node.planner_name = args.planner
        if args.out:
            metrics = node.write(Path(args.out))
            log.info("wrote %s (%s)", args.out, metrics["outcome"])
    return code
