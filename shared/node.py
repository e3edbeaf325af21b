"""The node runtime every service node is built on: timing flags, scenario loading, signals,
the per-seq input store, and the participant loop that answers the simulator in realtime or
lockstep (array <-> message conversions are in ``shared.wire``).

Lockstep protocol (like CARLA's synchronous mode; deterministic, as fast as the slowest service)
------------------------------------------------------------------------------------------------
Tick k has sim time ``t_k = k * dt`` (:func:`stamp_of`, computed the same way everywhere). Every
message belonging to tick k carries ``seq = k`` (pedestrians: the seq of the state they describe).

1. Participants declare their subscribers first and their liveliness token
   ``socnav/alive/<service>`` last, so a visible token means "ready to receive". The sim waits
   until the token of every name in ``--participants`` exists. Participants also talk to each
   other (pedestrians -> local-planner) over peer links that gossip sets up a little later, so
   pedestrians re-announces its seq 0 every 0.1 s until the first ClockTick, and a lockstep
   local-planner that waits for pedestrians declares its token only once it holds one (at most
   10 s): when the sim starts, every data path is known to work.
2. For tick k the sim publishes ``state_k``, ``obstacles_k``, ``goal_k`` and then
   ``ClockTick(tick=k, mode="lockstep")``, all RELIABLE (congestion BLOCK).
3. Messages from different publishers (and keys) are not ordered relative to each other, so a
   participant never acts on the clock alone: it buffers every input by seq and answers tick k
   only once it holds every input for k.
   - pedestrians answers with ``Pedestrians`` seq k+1 (``crowd.step(dt, robot_k, obstacles_k)``),
     and tick 0 also with seq 0; it also publishes seq 0 at startup. Seq k, which the
     local-planner reads for tick k, is the answer to tick k-1 (one message per answer; what a
     re-send of seq k in every answer cost is in docs/benchmarks.md).
   - local-planner answers with ``VelocityCommand`` seq k computed from
     ``view_from_messages(state_k, goal_k, obstacles_k, pedestrians_k)``.
4. The sim steps once it holds ``cmd_k`` and ``peds_{k+1}`` (and ``peds_0`` at k = 0), of those
   inputs its ``--answers`` names (a stack computes them from what its lockstep nodes write), in the
   in-process runner's order: ``place_pedestrians(peds_0)`` (k = 0 only), record view_k,
   ``set_pedestrians(peds_{k+1})``, ``step(cmd_k)``.
5. Loss recovery: if answers are missing after ``--resend-timeout`` (2 s) the sim re-publishes
   tick k unchanged (logged); a participant that already answered k re-sends its cached answer
   (idempotent: the core is stepped exactly once per tick; pedestrians adds seq k, which its
   answer to tick k-1 carried), so a dropped sample cannot deadlock.
   After ``--answer-timeout`` without answers the sim aborts the episode.
6. A tick 0 after later ticks is a new episode: participants reset their cores.
7. A sim that goes away (its token ``alive/sim`` vanishes: it exited, was killed or lost its link
   for longer than the lease) ends the episode for the participants too, in either timing: they
   drop every buffered input and reset their cores, so a restarted sim starts afresh.

Realtime: the sim steps on the wall clock; participants answer each new ``state`` with the
newest data they hold (same messages, STREAM/CONTROL QoS). Participants started with
``--timing auto`` (the default) follow the ``mode`` of the ClockTicks they receive and do nothing
before the first one.
"""

from __future__ import annotations

import argparse
import contextlib
import gc
import logging
import os
import signal
import struct
import threading
import time
from typing import Callable

from shared import keys
from shared.bus import RELIABLE, SHUTDOWN, STREAM, Bus, QoS, TypedPublisher, options_from_args
from shared.episode import DEFAULT_DT
from shared.errors import ConfigError
from shared.messages import ClockTick, Message
from shared.scenarios import Scenario, load
from shared.status import StatusReporter
from shared.topics import TOPICS

TIMINGS = ("realtime", "lockstep")
RESEND_TIMEOUT = 2.0
KEEP_SEQS = 16
READY_TIMEOUT = 10.0
ANNOUNCE_PERIOD = 0.1
IDLE_PERIOD = 0.1
"""s: how often a participant's worker looks for work left over and calls ``idle``."""

log = logging.getLogger("socnav.node")


def add_timing_arguments(parser: argparse.ArgumentParser, participant: bool) -> None:
    """--timing, --dt and --robot. Participants also accept ``auto`` (follow the sim's clock)."""
    choices = ("auto", *TIMINGS) if participant else TIMINGS
    default = "auto" if participant else "realtime"
    parser.add_argument("--timing", choices=choices, default=default,
                        help=("realtime: step on the wall clock; lockstep: step when every participant "
                              "has answered (deterministic)" + ("; auto: follow the sim's ClockTick mode"
                                                                if participant else "")
                              + f" (default {default}). Not --mode, which is the Zenoh session mode."))
    parser.add_argument("--dt", type=float, default=DEFAULT_DT,
                        help=f"tick period, s (default {DEFAULT_DT}; participants use the sim's ClockTick dt)")
    parser.add_argument("--robot", default=keys.DEFAULT_ROBOT, help=f"robot id (default {keys.DEFAULT_ROBOT})")


def load_scenario(path: str, name: str | None) -> Scenario:
    """One scenario from a file; a suite needs ``name`` (or holds a single scenario)."""
    scenarios = load(path)
    if name is None:
        if len(scenarios) != 1:
            raise ConfigError(f"--scenario: {path} holds {len(scenarios)} scenarios; pick one with --scenario-name")
        return scenarios[0]
    for scenario in scenarios:
        if scenario.name == name:
            return scenario
    raise ConfigError(f"--scenario-name: no scenario {name!r} in {path}")


def settle() -> None:
    """Move everything built at start-up (modules, models) out of the garbage collector's view
    (``gc.freeze``), so a collection during the run scans only what the run allocates: a full
    collection over a loaded torch costs milliseconds, the tail of the control latency."""
    gc.collect()
    gc.freeze()


CPU_LATENCY_DEVICE = "/dev/cpu_dma_latency"
"""Linux's PM QoS interface: while a process holds it open with a value written, no CPU enters an
idle state whose wake-up takes longer (microseconds)."""


@contextlib.contextmanager
def cpu_latency_request(max_us: int | None, device: str = CPU_LATENCY_DEVICE):
    """Hold a PM QoS request of at most ``max_us`` of CPU wake-up latency while the block runs
    (None: none), as real-time tuning does (tuned's latency-performance profile, cyclictest): a
    loop that sleeps between ticks otherwise wakes on a cold, halted CPU each tick. The request
    applies to the whole machine and ends when the file is closed. Without the right to it (not
    root, no such device) the block runs without, and says so."""
    if max_us is None:
        yield False
        return
    if max_us < 0:
        raise ConfigError(f"--cpu-latency: must be >= 0 microseconds, got {max_us}")
    try:
        handle = os.open(device, os.O_WRONLY)
    except OSError as exc:
        log.warning("--cpu-latency: cannot open %s (%s): running without the request", device, exc.strerror)
        yield False
        return
    try:
        os.write(handle, struct.pack("i", int(max_us)))
        log.info("holding a CPU wake-up latency request of %d us", max_us)
        yield True
    finally:
        os.close(handle)


@contextlib.contextmanager
def node_bus(args: argparse.Namespace, bus: Bus | None = None):
    """The bus a service runs on: ``bus`` when it shares a process with others (``socnav compose``,
    which opened it and closes it), else its own session opened from its Zenoh flags."""
    if bus is not None:
        yield bus
        return
    with Bus.open(options_from_args(args)) as own:
        yield own


def stop_event() -> threading.Event:
    """An event set by SIGINT or SIGTERM, for a clean shutdown (main thread only)."""
    event = threading.Event()

    def handler(signum, _frame) -> None:
        log.info("signal %d: shutting down", signum)
        event.set()
        SHUTDOWN.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
    return event


# ----------------------------------------------------------------------------------------------
# Buffers


class SeqStore:
    """Messages of several named inputs kept by seq (a window around the newest), plus the newest
    arrival of each with its receive time (monotonic). Shares one condition variable.

    A waiter in :meth:`wait_for` is woken only once everything it waits for is held (not by every
    message: each wake-up is a thread switch on the control path); ``notify=False`` wakes no one.
    """

    def __init__(self, names, condition: threading.Condition | None = None, keep: int = KEEP_SEQS,
                 notify: bool = True):
        self.cond = condition or threading.Condition()
        self._keep = keep
        self._notify = notify
        self._by_seq: dict[str, dict[int, Message]] = {name: {} for name in names}
        self._newest: dict[str, tuple[Message, float]] = {}
        self._awaited: list[tuple[str, int]] | None = None

    def put(self, name: str, message: Message) -> None:
        with self.cond:
            table = self._by_seq[name]
            table[message.seq] = message
            if len(table) > self._keep:
                for seq in [s for s in table if abs(s - message.seq) > self._keep]:
                    del table[seq]
            self._newest[name] = (message, time.monotonic())
            if self._notify and (self._awaited is None or self._holds(self._awaited)):
                self.cond.notify_all()

    def _holds(self, wanted: list[tuple[str, int]]) -> bool:
        by_seq = self._by_seq
        for name, seq in wanted:
            if seq not in by_seq[name]:
                return False
        return True

    def wait_for(self, wanted: list[tuple[str, int]], timeout: float, stop: threading.Event | None = None) -> bool:
        """Block until every (name, seq) is held, ``stop`` is set or ``timeout`` passes (stop is
        checked every 0.1 s); returns whether they are held."""
        deadline = time.monotonic() + timeout
        with self.cond:
            self._awaited = wanted
            try:
                while not self._holds(wanted):
                    left = deadline - time.monotonic()
                    if left <= 0 or (stop is not None and stop.is_set()):
                        return False
                    self.cond.wait(min(left, 0.1))
                return True
            finally:
                self._awaited = None

    def get(self, name: str, seq: int) -> Message | None:
        with self.cond:
            return self._by_seq[name].get(seq)

    def newest(self, name: str) -> tuple[Message | None, float]:
        """The newest arrival and its receive time (monotonic; -inf if none)."""
        with self.cond:
            return self._newest.get(name, (None, float("-inf")))

    def clear(self) -> None:
        """Forget every message (a new episode: the old seqs mean nothing)."""
        with self.cond:
            for table in self._by_seq.values():
                table.clear()
            self._newest.clear()

    def has(self, wanted: list[tuple[str, int]]) -> bool:
        with self.cond:
            return self._holds(wanted)

    def missing(self, wanted: list[tuple[str, int]]) -> list[str]:
        with self.cond:
            return [f"{name}[{seq}]" for name, seq in wanted if seq not in self._by_seq[name]]


Answer = list[tuple[TypedPublisher, Message]]


class Participant:
    """A service answering the simulator: per new state in realtime, per clock tick in lockstep.

    Subclasses set ``service``, ``reads`` and ``writes`` and implement :meth:`needs`,
    :meth:`answer_tick`, :meth:`answer_state` and :meth:`reset`; they are never called
    concurrently. The answer is
    computed in the Zenoh callback that stored the message completing it (a hand-off to another
    thread cost a thread switch, about a tenth of a millisecond, on every command); a callback
    that finds another answering leaves it a note to look again, so none waits. A worker thread
    calls :meth:`idle` every 0.1 s and picks up anything left. Inputs must include ``state`` and
    ``clock``.

    A service whose answer can take long sets ``answers_in_callback = False``: its callbacks only
    store and wake the worker, which answers. A callback that computes holds the Zenoh link it
    came on, and with congestion control BLOCK the router holds the sender behind it.
    """

    service = "participant"
    reads: tuple[str, ...] = ("state", "clock")
    writes: tuple[str, ...] = ()
    answers_in_callback = True
    """False: the worker answers (woken by every stored input), the callbacks only store."""

    def __init__(self, bus: Bus, timing: str, dt: float, stop: threading.Event, robot: str = keys.DEFAULT_ROBOT):
        self.bus = bus
        self.robot = robot
        self.alive_key = keys.RobotKeys(robot).alive(self.service)
        self.sim_key = keys.RobotKeys(robot).alive("sim")
        self._sim_seen = False
        self.timing = timing
        self.mode: str | None = None if timing == "auto" else timing
        self.default_dt = dt
        self.stop = stop
        self.store = SeqStore(self.reads, notify=False)
        self._answering = threading.Lock()
        self._wake = threading.Event()
        self._pending = False
        self._started = False
        self._requested: int | None = None
        self._answered: int | None = None
        self._cached: Answer = []
        self._waiting_since: tuple[int, float] | None = None
        self._last_state_msg: Message | None = None
        self._publishers: dict[tuple[str, str], TypedPublisher] = {}
        self.stats = {"ticks": 0, "resends": 0, "realtime_answers": 0, "sim_resets": 0}
        robot_keys = keys.RobotKeys(robot)
        for name in self.reads:
            topic = TOPICS[name]
            bus.subscribe(topic.key(robot_keys, self.service), topic.message, self._storer(name))

    def _storer(self, name: str) -> Callable[[str, Message], None]:
        def store(_key: str, message: Message) -> None:
            self.store.put(name, message)
            if name == "clock":
                with self.store.cond:
                    if self.timing == "auto":
                        self.mode = message.mode
                    if message.mode == "lockstep":
                        self._requested = message.tick
            if self._started:
                if self.answers_in_callback:
                    self._answer()
                else:
                    self._wake.set()
        return store

    # Hooks --------------------------------------------------------------------------------------

    def needs(self, k: int) -> list[tuple[str, int]]:
        """(input name, seq) pairs required to answer tick k."""
        raise NotImplementedError

    def answer_tick(self, k: int, inputs: dict[str, Message]) -> Answer:
        raise NotImplementedError

    def answer_state(self, state: Message) -> Answer:
        """Realtime: the answer to a new state from the newest data held ([] to skip)."""
        raise NotImplementedError

    def reset(self) -> None:
        raise NotImplementedError

    def resend(self, answer: Answer) -> Answer:
        """What to send when tick k is asked for again: by default the cached answer to it."""
        return answer

    def on_ready(self) -> None:
        """Called once after the liveliness token is declared."""

    def ready(self) -> bool:
        """Whether to declare the liveliness token yet (checked until READY_TIMEOUT passes)."""
        return True

    def idle(self) -> None:
        """Called by the worker about every 0.1 s when there is nothing to answer."""

    # Helpers -----------------------------------------------------------------------------------

    def publisher(self, key: str, message_type: type[Message], realtime_qos: QoS = STREAM) -> TypedPublisher:
        """A publisher on key with the QoS of the current mode (RELIABLE in lockstep)."""
        qos = RELIABLE if self.mode == "lockstep" else realtime_qos
        slot = (key, "lockstep" if qos is RELIABLE else "realtime")
        publisher = self._publishers.get(slot)
        if publisher is None:
            publisher = self._publishers[slot] = self.bus.publisher(key, message_type, qos)
        return publisher

    def dt_of(self, tick: ClockTick | None) -> float:
        return tick.dt if tick is not None else self.default_dt

    # Loop --------------------------------------------------------------------------------------

    def run(self) -> int:
        """Declare the token, answer until SIGINT/SIGTERM, return the exit code (0)."""
        deadline = time.monotonic() + READY_TIMEOUT
        while not self.ready():
            if self.stop.wait(0.02):
                return 0
            if time.monotonic() > deadline:
                log.warning("%s: not ready after %.0f s, declaring the token anyway", self.service, READY_TIMEOUT)
                break
        settle()
        self.bus.liveliness_token(self.alive_key)
        self.bus.watch_liveliness(self.sim_key, self._on_sim)
        status = StatusReporter(self.bus, self.service, self.robot)
        log.info("%s ready (timing %s)", self.service, self.timing)
        self.on_ready()
        self._started = True
        worker = threading.Thread(target=self._work, name=f"{self.service}-worker", daemon=True)
        worker.start()
        while not self.stop.wait(0.5):
            if not worker.is_alive():
                log.error("%s worker died", self.service)
                status.close()
                return 1
        worker.join(timeout=2.0)
        status.close()
        log.info("%s stopping: %s", self.service, self.stats)
        return 0

    def _on_sim(self, _key: str, alive: bool) -> None:
        """The sim's token: when it vanishes, forget the episode (see the protocol, 7)."""
        if alive:
            if self._sim_seen:
                log.info("%s: the sim is back", self.service)
            self._sim_seen = True
            return
        with self._answering:
            log.warning("%s: the sim is gone: dropping its inputs and resetting", self.service)
            self.store.clear()
            self._requested, self._answered, self._cached = None, None, []
            self._waiting_since, self._last_state_msg = None, None
            self.stats["sim_resets"] += 1
            try:
                self.reset()
            except Exception:  # noqa: BLE001 - a failed reset must not kill the service
                log.exception("%s reset failed", self.service)

    def _next_job(self):
        """Under the lock: ('resend', answer) | ('tick', k, inputs) | ('state', msg) | None."""
        if self.mode == "lockstep" and self._requested is not None:
            k = self._requested
            if k == self._answered:
                self._requested = None
                return ("resend", self.resend(list(self._cached)))
            if self._answered is not None and k < self._answered and k != 0:
                self._requested = None
                return None
            wanted = self.needs(k)
            if not self.store.has(wanted):
                now = time.monotonic()
                if self._waiting_since is None or self._waiting_since[0] != k:
                    self._waiting_since = (k, now)
                elif now - self._waiting_since[1] > 1.0:
                    log.warning("%s: tick %d still waits for %s", self.service, k, self.store.missing(wanted))
                    self._waiting_since = (k, now)
                return None
            self._requested = None
            return ("tick", k, {name: self.store.get(name, seq) for name, seq in wanted})
        if self.mode == "realtime":
            state, _ = self.store.newest("state")
            if state is not None and state is not self._last_state_msg:
                self._last_state_msg = state
                return ("state", state)
        return None

    def _answer(self) -> None:
        """Answer whatever can be answered now, unless another thread is answering (it is told
        to look again, and does once it finishes)."""
        while True:
            self._pending = True
            if not self._answering.acquire(blocking=False):
                return
            try:
                while self._pending and not self.stop.is_set():
                    self._pending = False
                    with self.store.cond:
                        job = self._next_job()
                    if job is not None:
                        self._pending = True
                        self._run_job(job)
            finally:
                self._answering.release()
            if not self._pending or self.stop.is_set():
                return

    def _run_job(self, job) -> None:
        try:
            self._do(job)
        except Exception:  # noqa: BLE001 - a bad tick must not kill the service
            log.exception("%s failed to answer %s", self.service, job[0])

    def _work(self) -> None:
        """What is left to answer (a tick still waiting is logged) whenever woken and at least
        every 0.1 s, and :meth:`idle` every 0.1 s."""
        self._answer()
        next_idle = time.monotonic() + IDLE_PERIOD
        while not self.stop.is_set():
            self._wake.wait(max(0.0, next_idle - time.monotonic()))
            self._wake.clear()
            self._answer()
            if time.monotonic() >= next_idle:
                next_idle = time.monotonic() + IDLE_PERIOD
                with self._answering:
                    try:
                        self.idle()
                    except Exception:  # noqa: BLE001
                        log.exception("%s idle failed", self.service)

    def _do(self, job) -> None:
        kind = job[0]
        if kind == "resend":
            self.stats["resends"] += 1
            log.info("%s re-sends its answer to tick %s", self.service, self._answered)
            for publisher, message in job[1]:
                publisher.put(message)
            return
        if kind == "tick":
            k, inputs = job[1], job[2]
            if k == 0 and self._answered is not None:
                log.info("%s: tick 0 again, new episode: reset", self.service)
                self.reset()
            elif k != (0 if self._answered is None else self._answered + 1):
                log.warning("%s joined at tick %d (expected %s): not deterministic", self.service, k,
                            0 if self._answered is None else self._answered + 1)
            answer = self.answer_tick(k, inputs)
            self._answered, self._cached = k, answer
            self.stats["ticks"] += 1
            for publisher, message in answer:
                publisher.put(message)
            return
        answer = self.answer_state(job[1])
        self.stats["realtime_answers"] += 1
        for publisher, message in answer:
            publisher.put(message)
