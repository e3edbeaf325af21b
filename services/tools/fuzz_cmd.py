"""``socnav fuzz``: hostile input on every key a service subscribes to, from a process of its own.

For each key (``state``, ``cmd_vel``, ``goal``, ``path``, ``events``, ``world/pedestrians``,
``world/obstacles``, ``clock``) it sends ``--count`` payloads, seeded, interleaved across the keys,
at full speed with congestion control BLOCK (none is lost on the way, so the services' counters
can be compared with what was sent). The categories:

- ``random_bytes``: 0-512 random bytes;
- ``mutated``: a valid message with bytes flipped, cut, inserted or repeated, or re-encoded with
  extreme but valid values (coordinates at the schema's edge, 100 m/s, 256 agents on the robot);
- ``wrong_types``: a valid message with one field (maybe nested) of the wrong type;
- ``non_finite``: one float field NaN, +Inf or -Inf;
- ``huge_arrays``: arrays far over every message's limit, or over the field's limit;
- ``deep_nesting``: lists or maps nested 50-5000 deep, at the top or in a field;
- ``oversized``: a valid message padded past ``MAX_PAYLOAD_BYTES`` (refused before decoding).

Every payload is also decoded here with the key's message type and the recorder's envelope check,
so the line on stdout (JSON), printed once the last payload is sent, says per key what was sent by
category and what each kind of subscriber must have refused (``expected_rejected``,
``expected_kinds``, ``recorder_rejected``).

Then the session stays open for ``--linger`` s (or until SIGINT/SIGTERM): Zenoh discards what is
still queued for a slow peer when a session closes, so a fuzzer that left at once would take the
tail of its flood with it (a local planner stopped for 1.2 s as the flood ended missed 12-13 of
its 2,802 bad payloads). Connect it as a client (``--mode client``): a peer floods its direct links to
the services as soon as they open, before a busy service has caught up with them.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from typing import Any, Callable

import msgpack
import numpy as np
import zenoh

from services.recorder.core import read_envelope
from shared import keys
from shared.bus import Bus, add_zenoh_arguments, options_from_args
from shared.cli import command_parser
from shared.errors import ConfigError, DecodeError
from shared.examples import example_messages
from shared.messages import (
    MAX_AGENTS,
    MAX_COORD,
    MAX_PATH_POINTS,
    MAX_PAYLOAD_BYTES,
    Message,
    Obstacles,
    ObstacleState,
    Pedestrians,
    PedestrianState,
    PlannedPath,
    RobotState,
    Room,
    VelocityCommand,
)
from shared.node import stop_event

CATEGORIES = ("random_bytes", "mutated", "wrong_types", "non_finite", "huge_arrays", "deep_nesting", "oversized")
WEIGHTS = (0.22, 0.27, 0.17, 0.17, 0.05, 0.10, 0.02)
SOURCE = "fuzz"
"""The ``source`` of every command the fuzzer sends, so a test can tell them from the planner's."""
MAX_COUNT = 1_000_000
"""Payloads per key at most: the categories of every payload are drawn up front (8 bytes each per key)."""
DEFAULT_LINGER = 2.0
"""s: how long the session stays open after the last payload (see the module docstring)."""

_WRONG_VALUES: tuple[Any, ...] = ("x", "", True, None, [], [1.0, 2.0], {}, {"a": 1}, b"\x00", 2**64 - 1, -(2**63),
                                  1.5, 7)
_NON_FINITE = (math.nan, math.inf, -math.inf)


def base_messages(robot: str = keys.DEFAULT_ROBOT) -> dict[str, list[Message]]:
    """Valid messages per key: the examples, plus ones at the edges of their schemas."""
    robot_keys = keys.RobotKeys(robot)
    far = MAX_COORD * 0.999
    by_key: dict[str, list[Message]] = {}
    for key, message in example_messages(robot):
        if isinstance(message, VelocityCommand):
            message = message.model_copy(update={"source": SOURCE})
        by_key.setdefault(key, []).append(message)
    by_key.pop(robot_keys.status("sim"), None)
    by_key.pop(robot_keys.notice("local-planner"), None)
    by_key[robot_keys.state].append(RobotState(stamp=1.0, seq=10**9, x=far, y=-far, theta=9.9, vx=99.0, vy=-99.0,
                                               omega=999.0, wheel_speeds=(999.0, -999.0, 999.0)))
    by_key[robot_keys.cmd_vel].append(VelocityCommand(stamp=1.0, seq=7, vx=99.0, vy=-99.0, omega=999.0, source=SOURCE))
    by_key[robot_keys.pedestrians].append(Pedestrians(stamp=1.0, seq=3, pedestrians=tuple(
        PedestrianState(id=i, x=0.0, y=0.0, vx=99.0, vy=-99.0, radius=0.3) for i in range(MAX_AGENTS))))
    by_key[robot_keys.obstacles].append(Obstacles(
        stamp=1.0, seq=4, room=Room(x_min=-far, x_max=far, y_min=-far, y_max=far),
        obstacles=tuple(ObstacleState(id=i, x=0.0, y=float(i), radius=100.0) for i in range(MAX_AGENTS))))
    by_key[robot_keys.path].append(PlannedPath(stamp=1.0, seq=6, points=tuple((far * (-1) ** i, float(i)) for i in
                                                                      range(MAX_PATH_POINTS)),
                                        sigmas=((0.0, 0.0),) * MAX_PATH_POINTS))
    return by_key


class Fuzzer:
    """Makes the hostile payloads of one key from its valid messages (seeded, no global state)."""

    def __init__(self, messages: list[Message], rng: np.random.Generator):
        self.rng = rng
        self.message_type = type(messages[0])
        self.bodies = [m.to_dict() for m in messages]
        self.encoded = [m.to_msgpack() for m in messages]

    def payload(self, category: str) -> bytes:
        return getattr(self, f"_{category}")()

    def _pick(self, items):
        return items[int(self.rng.integers(len(items)))]

    def _random_bytes(self) -> bytes:
        return self.rng.bytes(int(self.rng.integers(0, 513)))

    def _mutated(self) -> bytes:
        rng = self.rng
        data = bytearray(self._pick(self.encoded))
        choice = int(rng.integers(5))
        if choice == 0:
            for _ in range(int(rng.integers(1, 6))):
                data[int(rng.integers(len(data)))] = int(rng.integers(256))
        elif choice == 1:
            del data[int(rng.integers(len(data))):]
        elif choice == 2:
            at = int(rng.integers(len(data) + 1))
            data[at:at] = rng.bytes(int(rng.integers(1, 16)))
        elif choice == 3:
            start = int(rng.integers(len(data)))
            data[start:start] = data[start:start + int(rng.integers(1, 32))]
        else:
            return self._pick(self.encoded)  # a valid message with extreme values, unchanged
        return bytes(data)

    def _paths(self, value: Any, prefix: tuple = ()) -> list[tuple]:
        """Every (path, leaf value) inside a decoded body, nested maps and lists included."""
        if isinstance(value, dict):
            return [leaf for k, v in value.items() for leaf in self._paths(v, (*prefix, k))]
        if isinstance(value, (list, tuple)) and value:
            limit = min(len(value), 4)
            return [(prefix, value)] + [leaf for i in range(limit) for leaf in self._paths(value[i], (*prefix, i))]
        return [(prefix, value)]

    def _replace(self, body: Any, path: tuple, value: Any) -> Any:
        if not path:
            return value
        head, rest = path[0], path[1:]
        if isinstance(body, dict):
            return {**body, head: self._replace(body[head], rest, value)}
        items = list(body)
        items[head] = self._replace(items[head], rest, value)
        return items

    def _pack(self, body: Any) -> bytes:
        return msgpack.packb(body, use_bin_type=True)

    def _wrong_types(self) -> bytes:
        body = self._pick(self.bodies)
        path, old = self._pick(self._paths(body))
        wrong = self._pick([v for v in _WRONG_VALUES if type(v) is not type(old)])
        return self._pack(self._replace(body, path, wrong))

    def _non_finite(self) -> bytes:
        body = self._pick(self.bodies)
        floats = [path for path, value in self._paths(body) if type(value) is float]
        return self._pack(self._replace(body, self._pick(floats), self._pick(_NON_FINITE)))

    def _huge_arrays(self) -> bytes:
        rng = self.rng
        body = self._pick(self.bodies)
        if rng.random() < 0.5:  # over every message's limit: refused while parsing the header
            count = int(rng.integers(MAX_PATH_POINTS + 1, 60_000))
            array = [0.0] * count if rng.random() < 0.5 else list(range(count))
        else:  # within what msgpack takes, over the field's own limit (or a field that is no array)
            scalars = [value for _, value in self._paths(body) if not isinstance(value, (list, tuple, dict))]
            array = [self._pick(scalars)] * int(rng.integers(MAX_AGENTS + 1, MAX_PATH_POINTS + 1))
        lists = [path for path, value in self._paths(body) if isinstance(value, (list, tuple))]
        path = self._pick(lists) if lists and rng.random() < 0.7 else (self._pick(list(body)),)
        return self._pack(self._replace(body, path, array))

    def _deep_nesting(self) -> bytes:
        rng = self.rng
        depth = int(rng.integers(50, 5001))
        if rng.random() < 0.5:
            nested = b"\x91" * depth + b"\xc0"  # [[[...[nil]...]]]
        else:
            nested = b"\x81\xa1k" * depth + b"\xc0"  # {"k": {"k": ... nil}}
        if rng.random() < 0.3:
            return nested
        body = dict(self._pick(self.bodies))
        field = self._pick(list(body))
        body[field] = None
        packed = self._pack(body)
        marker = self._pack(field) + b"\xc0"
        return packed.replace(marker, self._pack(field) + nested, 1)

    def _oversized(self) -> bytes:
        valid = self._pick(self.encoded)
        size = MAX_PAYLOAD_BYTES + int(self.rng.integers(1, 4097))
        return valid + bytes(size - len(valid))


def expected_kind(message_type: type[Message], payload: bytes) -> str | None:
    """The kind a typed subscriber of this type refuses the payload for; None if it takes it."""
    try:
        message_type.from_msgpack(payload)
    except DecodeError as exc:
        return exc.kind
    return None


def recorder_refuses(payload: bytes) -> bool:
    """Whether the recorder (envelope only, no --validate) refuses the payload."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        return True
    try:
        read_envelope(payload)
    except DecodeError:
        return True
    return False


def fuzzed_keys(robot: str, only: list[str] | None) -> list[str]:
    """The keys to fuzz: every key a service reads, or those of ``only`` (a ConfigError names a stranger)."""
    known = list(base_messages(robot))
    if not only:
        return known
    for key in only:
        if key not in known:
            raise ConfigError(f"--keys: {key!r} is not one of {', '.join(known)}")
    return only


def fuzz(session: zenoh.Session, count: int, seed: int, robot: str = keys.DEFAULT_ROBOT,
         only: list[str] | None = None, sent: Callable[[dict], None] | None = None) -> dict:
    """Send ``count`` payloads on every key (or the keys in ``only``); returns the per-key report.
    ``sent`` gets the report once the last payload is out, while the publishers still exist."""
    by_key = base_messages(robot)
    wanted = fuzzed_keys(robot, only)
    root = np.random.default_rng(seed)
    fuzzers = {key: Fuzzer(by_key[key], np.random.default_rng(root.integers(2**63))) for key in wanted}
    publishers = {key: session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                                                 reliability=zenoh.Reliability.RELIABLE) for key in wanted}
    picks = np.random.default_rng(root.integers(2**63)).choice(len(CATEGORIES), size=(count, len(wanted)),
                                                               p=WEIGHTS)
    report = {key: {"type": fuzzers[key].message_type.__name__, "sent": 0, "bytes": 0,
                    "categories": dict.fromkeys(CATEGORIES, 0), "expected_rejected": 0, "expected_kinds": {},
                    "recorder_rejected": 0} for key in wanted}
    started = time.monotonic()
    for row in picks:
        for key, pick in zip(wanted, row):
            category = CATEGORIES[pick]
            fuzzer, entry = fuzzers[key], report[key]
            payload = fuzzer.payload(category)
            kind = expected_kind(fuzzer.message_type, payload)
            if kind is not None:
                entry["expected_rejected"] += 1
                entry["expected_kinds"][kind] = entry["expected_kinds"].get(kind, 0) + 1
            entry["recorder_rejected"] += recorder_refuses(payload)
            entry["categories"][category] += 1
            entry["sent"] += 1
            entry["bytes"] += len(payload)
            publishers[key].put(payload)
    seconds = time.monotonic() - started
    result = {"seed": seed, "count": count, "seconds": seconds,
              "payloads_per_s": count * len(wanted) / seconds if seconds > 0 else None, "keys": report}
    if sent is not None:
        sent(result)
    for publisher in publishers.values():
        publisher.undeclare()
    return result


def build_parser(prog: str) -> argparse.ArgumentParser:
    parser = command_parser(prog, __doc__)
    parser.add_argument("--count", type=int, default=10_000,
                        help=f"payloads per key, 1-{MAX_COUNT} (default 10000)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--robot", default=keys.DEFAULT_ROBOT, help=f"robot id (default {keys.DEFAULT_ROBOT})")
    parser.add_argument("--keys", default=None, metavar="KEY,...", help="only these keys (default: every key)")
    parser.add_argument("--linger", type=float, default=DEFAULT_LINGER, metavar="S",
                        help=f"seconds to stay connected after the last payload, so slow peers get the whole "
                             f"flood (default {DEFAULT_LINGER:g}; inf: until SIGINT/SIGTERM)")
    add_zenoh_arguments(parser)
    return parser


def run(args: argparse.Namespace) -> int:
    if args.count < 1:
        raise ConfigError(f"--count: must be at least 1, got {args.count}")
    if args.seed < 0:
        raise ConfigError(f"--seed: must be >= 0, got {args.seed}")
    if not args.linger >= 0:
        raise ConfigError(f"--linger: must be >= 0 seconds, got {args.linger}")
    if args.count > MAX_COUNT:
        raise ConfigError(f"--count: must be at most {MAX_COUNT:,} payloads per key, got {args.count:,}")
    keys.check_robot(args.robot, "--robot")
    only = None
    if args.keys is not None:
        only = [k.strip() for k in args.keys.split(",") if k.strip()]
        if not only:
            raise ConfigError(f"--keys: no key in {args.keys!r} (leave the flag out for every key)")
    fuzzed_keys(args.robot, only)
    with Bus.open(options_from_args(args)) as bus:
        stop = stop_event()

        def sent(report: dict) -> None:
            sys.stdout.write(json.dumps(report) + "\n")
            sys.stdout.flush()
            stop.wait(None if math.isinf(args.linger) else args.linger)

        fuzz(bus.session, args.count, args.seed, args.robot, only, sent)
    return 0
