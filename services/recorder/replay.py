"""``socnav replay FILE``: republish a recording on Zenoh with its original timing.

Messages go out in log-time order, each on its recorded key, with the recorded payload bytes
unchanged; the gap between two messages is their log-time (receive-time) gap divided by
``--rate`` (``--max-rate``: no gaps). ``--keys`` selects the recorded keys to replay and
``--exclude`` (repeatable) drops some, e.g. the outputs of the service under test.

For regression tests ``--await-key EXPR`` turns replay into a lockstep driver: before the
recorded lockstep ClockTick k+1 (and at the end) it waits until a message with seq k has arrived on
every awaited key expression (e.g. the local planner's ``cmd_vel``), so a slow service never
misses a tick. (Waiting before the next tick rather than right after tick k lets the inputs of
tick k that the recorder happened to receive after its ClockTick go out first.) It also waits
before the sim's outcome event: what follows it belongs to the next episode (the pedestrians'
seq 0 of their reset, say), and a service still on the last tick must not see it first.
``--wait-for SERVICE`` waits for that service's liveliness token before starting. Prints one JSON
line with the counts on stdout.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import threading
import time
from dataclasses import dataclass
from typing import Iterable

import zenoh
from mcap.exceptions import McapError

from services.recorder.core import NS, Recorded, read_envelope, read_salvaged
from shared import keys
from shared.bus import MSGPACK_ENCODING, RELIABLE, Bus, add_zenoh_arguments, options_from_args, zenoh_reason
from shared.cli import command_parser, warn
from shared.errors import ConfigError, DecodeError, SocnavError
from shared.messages import ClockTick, EpisodeEvent, decode_any
from shared.node import stop_event

log = logging.getLogger("socnav.replay")

DEFAULT_AWAIT_TIMEOUT = 10.0
DEFAULT_WAIT_TIMEOUT = 30.0


class ReplayError(SocnavError):
    """Replay could not go on (an awaited answer or service never came)."""


def key_expr(text: str, flag: str) -> zenoh.KeyExpr:
    try:
        return zenoh.KeyExpr(text)
    except Exception as exc:  # noqa: BLE001 - zenoh raises ZError
        raise ConfigError(f"{flag}: invalid key expression {text!r}: {zenoh_reason(exc)}") from None


def select(records: Iterable[Recorded], include: str = keys.ALL, exclude: Iterable[str] = ()) -> list[Recorded]:
    """The records on keys matching ``include`` and none of ``exclude``, in log-time order."""
    wanted = key_expr(include, "--keys")
    unwanted = [key_expr(e, "--exclude") for e in exclude]
    verdict: dict[str, bool] = {}
    chosen = []
    for record in records:
        keep = verdict.get(record.topic)
        if keep is None:
            topic = zenoh.KeyExpr(record.topic)
            keep = verdict[record.topic] = wanted.intersects(topic) and not any(u.intersects(topic) for u in unwanted)
        if keep:
            chosen.append(record)
    chosen.sort(key=lambda r: r.log_time)
    return chosen


def schedule(records: list[Recorded], rate: float | None) -> list[float]:
    """Send offsets (s from the first message): log-time gaps / rate; all 0 when rate is None."""
    if not records or rate is None:
        return [0.0] * len(records)
    if not rate > 0:
        raise ConfigError(f"--rate: must be positive, got {rate}")
    first = records[0].log_time
    return [(r.log_time - first) / NS / rate for r in records]


def episode_end(record: Recorded) -> bool:
    """Whether a record is the sim's outcome event (an EpisodeEvent other than ``started``)."""
    try:
        envelope = read_envelope(record.payload)
    except DecodeError:
        return False
    return envelope.message_type is EpisodeEvent and decode_any(record.payload).kind != "started"


def lockstep_tick(record: Recorded) -> int | None:
    """The tick of a recorded lockstep ClockTick (None for anything else)."""
    try:
        envelope = read_envelope(record.payload)
    except DecodeError:
        return None
    if envelope.message_type is not ClockTick:
        return None
    message = decode_any(record.payload)
    return message.tick if message.mode == "lockstep" else None


@dataclass
class ReplayStats:
    published: int = 0
    ticks_awaited: int = 0
    wall_time: float = 0.0


class _Answers:
    """Seqs seen on each awaited key expression."""

    def __init__(self, bus: Bus, exprs: list[str]):
        self.cond = threading.Condition()
        self.seen: list[set[int]] = [set() for _ in exprs]
        for index, expr in enumerate(exprs):
            bus.session.declare_subscriber(expr, self._handler(index))

    def _handler(self, index: int):
        def on_sample(sample: zenoh.Sample) -> None:
            try:
                seq = read_envelope(sample.payload.to_bytes()).seq
            except DecodeError:
                return
            with self.cond:
                self.seen[index].add(seq)
                self.cond.notify_all()
        return on_sample

    def wait(self, seq: int, timeout: float, stop: threading.Event) -> bool:
        deadline = time.monotonic() + timeout
        with self.cond:
            while not all(seq in seen for seen in self.seen):
                left = deadline - time.monotonic()
                if left <= 0 or stop.is_set():
                    return False
                self.cond.wait(min(left, 0.1))
            return True


def replay(bus: Bus, records: list[Recorded], rate: float | None, stop: threading.Event, *,
           await_keys: list[str] = (), await_timeout: float = DEFAULT_AWAIT_TIMEOUT) -> ReplayStats:
    """Publish ``records`` (already selected) on the bus; see the module docstring."""
    publishers: dict[str, zenoh.Publisher] = {}
    for topic in dict.fromkeys(r.topic for r in records):
        publishers[topic] = bus.session.declare_publisher(
            topic, encoding=zenoh.Encoding(MSGPACK_ENCODING), congestion_control=RELIABLE.congestion,
            priority=RELIABLE.priority, express=RELIABLE.express)
    answers = _Answers(bus, list(await_keys)) if await_keys else None
    offsets = schedule(records, rate)
    stats = ReplayStats()
    start = base = time.monotonic()
    pending: int | None = None

    def await_answers(tick: int) -> bool:
        nonlocal base
        waited = time.monotonic()
        if not answers.wait(tick, await_timeout, stop):
            if stop.is_set():
                return False
            raise ReplayError(f"tick {tick}: no answer on {', '.join(await_keys)} within {await_timeout:g} s")
        stats.ticks_awaited += 1
        base += time.monotonic() - waited
        return True

    try:
        for offset, record in zip(offsets, records):
            delay = base + offset - time.monotonic()
            if delay > 0 and stop.wait(delay):
                break
            if stop.is_set():
                break
            tick = lockstep_tick(record) if answers is not None else None
            if pending is not None and (tick is not None or episode_end(record)):
                if not await_answers(pending):
                    break
                pending = None
            publishers[record.topic].put(record.payload)
            stats.published += 1
            if tick is not None:
                pending = tick
        else:
            if pending is not None:
                await_answers(pending)
    finally:
        for publisher in publishers.values():
            publisher.undeclare()
    stats.wall_time = time.monotonic() - start
    return stats


def wait_for_services(bus: Bus, services: list[str], timeout: float, stop: threading.Event) -> None:
    """Block until every service's liveliness token exists."""
    alive: set[str] = set()
    cond = threading.Condition()

    def on_change(key: str, is_alive: bool) -> None:
        with cond:
            (alive.add if is_alive else alive.discard)(key.rsplit("/", 1)[-1])
            cond.notify_all()

    bus.watch_liveliness(keys.ALIVE_ALL, on_change)
    deadline = time.monotonic() + timeout
    with cond:
        while not set(services) <= alive:
            left = deadline - time.monotonic()
            if left <= 0 or stop.is_set():
                raise ReplayError(f"--wait-for: not alive after {timeout:g} s: {sorted(set(services) - alive)}")
            cond.wait(min(left, 0.1))


def build_parser(prog: str) -> argparse.ArgumentParser:
    parser = command_parser(prog, __doc__)
    parser.add_argument("file", metavar="FILE", help="MCAP recording")
    speed = parser.add_mutually_exclusive_group()
    speed.add_argument("--rate", type=float, default=1.0, help="time scale: 2 replays twice as fast (default 1)")
    speed.add_argument("--max-rate", action="store_true", help="publish as fast as possible")
    parser.add_argument("--keys", default=keys.ALL, metavar="EXPR", help=f"keys to replay (default {keys.ALL})")
    parser.add_argument("--exclude", action="append", default=[], metavar="EXPR", help="keys not to replay (repeatable)")
    parser.add_argument("--await-key", action="append", default=[], metavar="EXPR",
                        help="lockstep: after ClockTick k wait for seq k on this key expression (repeatable)")
    parser.add_argument("--await-timeout", type=float, default=DEFAULT_AWAIT_TIMEOUT,
                        help=f"give up when an awaited answer takes longer, s (default {DEFAULT_AWAIT_TIMEOUT})")
    parser.add_argument("--wait-for", action="append", default=[], metavar="SERVICE",
                        help="wait for this service's liveliness token before starting (repeatable)")
    parser.add_argument("--wait-timeout", type=float, default=DEFAULT_WAIT_TIMEOUT,
                        help=f"... for at most this long, s (default {DEFAULT_WAIT_TIMEOUT})")
    add_zenoh_arguments(parser)
    return parser


def run(args: argparse.Namespace) -> int:
    rate = None if args.max_rate else args.rate
    if rate is not None and not rate > 0:
        raise ConfigError(f"--rate: must be positive, got {rate}")
    for service in args.wait_for:
        keys.check_segment(service, "--wait-for")
    for expr in args.await_key:
        key_expr(expr, "--await-key")
    key_expr(args.keys, "--keys")
    for expr in args.exclude:
        key_expr(expr, "--exclude")
    for flag, seconds in (("--await-timeout", args.await_timeout), ("--wait-timeout", args.wait_timeout)):
        if not seconds > 0:
            raise ConfigError(f"{flag}: must be a positive number of seconds, got {seconds}")
    try:
        recorded = read_salvaged(args.file, report=warn)
    except OSError as exc:
        raise ConfigError(f"FILE: cannot read {args.file}: {exc.strerror or exc}") from None
    except (McapError, ValueError) as exc:
        raise ConfigError(f"FILE: cannot read {args.file}: {exc}") from None
    records = select(recorded, args.keys, args.exclude)
    stop = stop_event()
    with Bus.open(options_from_args(args)) as bus:
        if args.wait_for:
            wait_for_services(bus, args.wait_for, args.wait_timeout, stop)
        stats = replay(bus, records, rate, stop, await_keys=args.await_key, await_timeout=args.await_timeout)
    log.info("replayed %d messages in %.2f s", stats.published, stats.wall_time)
    sys.stdout.write(json.dumps({"file": args.file, "published": stats.published, "selected": len(records),
                                 "ticks_awaited": stats.ticks_awaited, "wall_time": stats.wall_time}) + "\n")
    sys.stdout.flush()
    return 0
