"""``socnav bus echo|alive|ping|pong|answer``: look at what is on the bus, decoded and validated,
and measure round trips (``pong`` echoes ``ping``'s probes, as Zenoh's z_ping / z_pong do) and the
transport's own lockstep pace (``answer``: a participant that does nothing but answer each tick
once all its inputs are in; :func:`measure_lockstep_pace` drives it)."""

from __future__ import annotations

import argparse
import json
import math
import signal
import statistics
import sys
import threading
import time

from shared import keys
from shared.bus import CONTROL, RELIABLE, Bus, add_zenoh_arguments, options_from_args
from shared.cli import command_parser
from shared.errors import ConfigError, DecodeError, SocnavError
from shared.messages import MESSAGE_TYPES_BY_SCHEMA, Message, decode_any
from shared.topics import TOPICS

PONG_READS, PONG_WRITES = ("diag/ping",), ("diag/pong",)
"""``pong``'s topics (``shared.topics``): it echoes every probe of ``diag/ping`` on ``diag/pong``."""


def build_parser(prog: str) -> argparse.ArgumentParser:
    parser = command_parser(prog, __doc__)
    sub = parser.add_subparsers(dest="action", required=True)
    echo = sub.add_parser("echo", help="print every decoded message as a JSON line")
    echo.add_argument("key", nargs="?", default=keys.ALL, help=f"key expression (default {keys.ALL})")
    echo.add_argument("--count", type=int, default=0, help="exit after this many messages (0: never)")
    add_zenoh_arguments(echo)
    alive = sub.add_parser("alive", help="print liveliness changes of services as JSON lines")
    alive.add_argument("--count", type=int, default=0, help="exit after this many changes (0: never)")
    alive.add_argument("--check", nargs="*", default=None, metavar="SERVICE",
                       help="a health check instead: exit 0 when the session opens and every SERVICE's "
                            "liveliness token is there, 1 when one is missing (prints one JSON line)")
    alive.add_argument("--timeout", type=float, default=3.0, help="--check: wait this long for the tokens, s")
    add_zenoh_arguments(alive)
    pong = sub.add_parser("pong", help=f"echo every probe on {keys.DIAG_PING} back on {keys.DIAG_PONG}")
    add_zenoh_arguments(pong)
    ping = sub.add_parser("ping", help="send probes to a 'socnav bus pong' and print round-trip times (JSON)")
    ping.add_argument("--count", type=int, default=200, help="probes to send (default 200)")
    ping.add_argument("--size", type=int, default=64, help="probe payload, bytes (default 64)")
    ping.add_argument("--timeout", type=float, default=1.0, help="give up on one probe after this many s")
    ping.add_argument("--interval", type=float, default=0.0, metavar="SECONDS",
                      help="pace the probes this far apart, s (default 0: back to back; 0.05 for a 20 Hz loop)")
    add_zenoh_arguments(ping)
    answer = sub.add_parser("answer", help=f"answer each tick on {keys.DIAG_ANSWER}/NAME once all its inputs "
                                           f"on {keys.DIAG_TICK}/* are in (no decoding, no work)")
    answer.add_argument("--inputs", type=int, default=4, help="inputs per tick (default 4, as the sim sends)")
    answer.add_argument("--name", default="answer", help="this participant's name (default answer)")
    add_zenoh_arguments(answer)
    return parser


WARMUP_TIMEOUT = 0.2
"""s: how long a warm-up probe waits for its answer."""


def measure_round_trips(bus: Bus, count: int, size: int = 64, timeout: float = 1.0,
                        warmup: int = 10, interval: float = 0.0) -> dict:
    """Ping a ``socnav bus pong`` ``count`` times (one probe in flight); RTT stats in ms. The
    ``warmup`` probes before them wait at most ``WARMUP_TIMEOUT`` each: a peer session's first
    probes can be lost while its direct link to the pong is still being set up. ``interval`` s
    between the sends paces the probes (0: back to back). A control loop sends one message per
    period, and each one then finds every thread on its way asleep: paced at 20 Hz, a round trip
    takes several times as long as back to back."""
    import zenoh

    answered = threading.Event()
    expected = {"probe": b""}
    bus.session.declare_subscriber(
        keys.DIAG_PONG, lambda sample: sample.payload.to_bytes() == expected["probe"] and answered.set())
    publisher = bus.session.declare_publisher(keys.DIAG_PING, congestion_control=CONTROL.congestion,
                                              priority=CONTROL.priority, express=CONTROL.express)
    rtts, lost = [], 0
    sent = -math.inf
    for i in range(warmup + count):
        expected["probe"] = i.to_bytes(8, "little") + bytes(max(0, size - 8))
        answered.clear()
        if interval > 0:
            time.sleep(max(0.0, sent + interval - time.perf_counter()))
        sent = time.perf_counter()
        publisher.put(zenoh.ZBytes(expected["probe"]))
        if not answered.wait(timeout if i >= warmup else min(timeout, WARMUP_TIMEOUT)):
            lost += i >= warmup
            continue
        if i >= warmup:
            rtts.append((time.perf_counter() - sent) * 1e3)
    if not rtts:
        return {"probes": count, "lost": lost}
    rtts.sort()
    return {"probes": count, "lost": lost, "median_ms": statistics.median(rtts),
            "p99_ms": rtts[min(len(rtts) - 1, int(0.99 * len(rtts)))], "min_ms": rtts[0], "max_ms": rtts[-1]}


def measure_lockstep_pace(bus: Bus, inputs: int, names: list[str], ticks: int, warmup: int = 100,
                          timeout: float = 5.0) -> dict:
    """Ticks per second of a lockstep loop over bare Zenoh: each tick puts ``inputs`` payloads
    (RELIABLE, as the sim's), and the next starts once every ``socnav bus answer`` in ``names``
    has answered it. The pace the transport allows a lockstep stack whose participants cost
    nothing; the stack's own figure is measured against it (``socnav bench lockstep``)."""
    import zenoh

    lock = threading.Condition()
    answered: dict[int, set[str]] = {}

    def on_answer(sample) -> None:
        tick = int.from_bytes(sample.payload.to_bytes()[:8], "little")
        with lock:
            answered.setdefault(tick, set()).add(str(sample.key_expr).rsplit("/", 1)[-1])
            lock.notify()

    bus.session.declare_subscriber(f"{keys.DIAG_ANSWER}/*", on_answer)
    publishers = [bus.session.declare_publisher(f"{keys.DIAG_TICK}/{i}", congestion_control=RELIABLE.congestion,
                                                priority=RELIABLE.priority) for i in range(inputs)]
    everyone = set(names)
    began = math.nan
    for tick in range(warmup + ticks):
        if tick == warmup:
            began = time.perf_counter()
        payload = zenoh.ZBytes(tick.to_bytes(8, "little") + bytes(120))
        for publisher in publishers:
            publisher.put(payload)
        with lock:
            if not lock.wait_for(lambda t=tick: answered.get(t, set()) >= everyone, timeout):
                missing = sorted(everyone - answered.get(tick, set()))
                raise SocnavError(f"bus lockstep pace: tick {tick} not answered by {', '.join(missing)} "
                                  f"within {timeout} s")
            answered.pop(tick)
    return {"inputs": inputs, "participants": len(names), "ticks": ticks,
            "ticks_per_s": ticks / (time.perf_counter() - began)}


ANSWER_WINDOW = 64
"""``socnav bus answer`` holds the counts of at most this many incomplete ticks (the oldest go)."""


def _answer(bus: Bus, inputs: int, name: str) -> None:
    """``socnav bus answer``: count each tick's inputs; answer once all ``inputs`` are in."""
    if not 1 <= inputs <= 64:
        raise ConfigError(f"--inputs: inputs per tick must be in [1, 64], got {inputs}")
    publisher = bus.session.declare_publisher(f"{keys.DIAG_ANSWER}/{keys.check_segment(name, 'name')}",
                                              congestion_control=RELIABLE.congestion, priority=RELIABLE.priority)
    held: dict[int, int] = {}
    lock = threading.Lock()

    def on_input(sample) -> None:
        head = sample.payload.to_bytes()[:8]
        tick = int.from_bytes(head, "little")
        with lock:
            held[tick] = held.get(tick, 0) + 1
            complete = held[tick] == inputs
            if complete:
                del held[tick]
            elif len(held) > ANSWER_WINDOW:  # ticks that will never complete (fewer inputs sent)
                del held[min(held)]
        if complete:
            publisher.put(head)

    bus.session.declare_subscriber(f"{keys.DIAG_TICK}/*", on_input)
    bus.liveliness_token(keys.alive(f"answer-{name}"))


def _print_line(record: dict) -> None:
    sys.stdout.write(json.dumps(record) + "\n")
    sys.stdout.flush()


def check_alive(args: argparse.Namespace) -> int:
    """``--check``: the container health check of a stack's services (docker-compose.yml): the
    router answers (the session opens) and each named service holds its liveliness token."""
    with Bus.open(options_from_args(args)) as bus:
        alive = [name for name in args.check
                 if any(reply.ok is not None for reply in
                        bus.session.liveliness().get(keys.alive(name), timeout=args.timeout))]
    missing = [name for name in args.check if name not in alive]
    _print_line({"alive": alive, "missing": missing})
    return 1 if missing else 0


def run(args: argparse.Namespace) -> int:
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    signal.signal(signal.SIGINT, lambda *_: done.set())
    counter = {"n": 0, "bad": 0}
    lock = threading.Lock()

    def count_one() -> None:
        with lock:
            counter["n"] += 1
            if args.count and counter["n"] >= args.count:
                done.set()

    if args.action == "alive" and args.check is not None:
        return check_alive(args)
    if args.action == "ping":
        if not (math.isfinite(args.interval) and 0.0 <= args.interval <= 10.0):
            raise ConfigError(f"--interval: the probes' spacing must be in [0, 10] s, got {args.interval!r}")
        with Bus.open(options_from_args(args)) as bus:
            _print_line(measure_round_trips(bus, args.count, args.size, args.timeout, interval=args.interval))
        return 0
    with Bus.open(options_from_args(args)) as bus:
        if args.action == "answer":
            _answer(bus, args.inputs, args.name)
        elif args.action == "pong":
            ping, pong = (TOPICS[name].key() for name in (*PONG_READS, *PONG_WRITES))
            publisher = bus.session.declare_publisher(pong, congestion_control=CONTROL.congestion,
                                                      priority=CONTROL.priority, express=CONTROL.express)
            bus.session.declare_subscriber(ping, lambda sample: publisher.put(sample.payload))
            bus.liveliness_token(keys.alive("pong"))
        elif args.action == "echo":
            def on_sample(sample) -> None:
                try:
                    message: Message = decode_any(sample.payload.to_bytes())
                except DecodeError as exc:
                    counter["bad"] += 1
                    _print_line({"key": str(sample.key_expr), "error": str(exc)})
                    return
                _print_line({"key": str(sample.key_expr), "schema": message.schema_name(),
                             "message": message.model_dump(mode="json")})
                count_one()

            bus.session.declare_subscriber(args.key, on_sample)
        else:
            def on_change(key: str, is_alive: bool) -> None:
                _print_line({"key": key, "alive": is_alive})
                count_one()

            bus.watch_liveliness(keys.ALIVE_ALL, on_change)
        print(f"# listening ({', '.join(sorted(MESSAGE_TYPES_BY_SCHEMA))})", file=sys.stderr, flush=True)
        done.wait()
    return 0
