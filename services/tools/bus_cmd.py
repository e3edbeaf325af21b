"""``socnav bus echo|alive``: look at what is on the bus, decoded and validated."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading

from shared import keys
from shared.bus import Bus, add_zenoh_arguments, options_from_args
from shared.messages import MESSAGE_TYPES_BY_SCHEMA, Message, decode_any
from shared.errors import DecodeError


def build_parser(prog: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=prog, description=__doc__)
    sub = parser.add_subparsers(dest="action", required=True)
    echo = sub.add_parser("echo", help="print every decoded message as a JSON line")
    echo.add_argument("key", nargs="?", default=keys.ALL, help=f"key expression (default {keys.ALL})")
    echo.add_argument("--count", type=int, default=0, help="exit after this many messages (0: never)")
    add_zenoh_arguments(echo)
    alive = sub.add_parser("alive", help="print liveliness changes of services as JSON lines")
    alive.add_argument("--count", type=int, default=0, help="exit after this many changes (0: never)")
    add_zenoh_arguments(alive)
    return parser


def _print_line(record: dict) -> None:
    sys.stdout.write(json.dumps(record) + "\n")
    sys.stdout.flush()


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

    with Bus.open(options_from_args(args)) as bus:
        if args.action == "echo":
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
